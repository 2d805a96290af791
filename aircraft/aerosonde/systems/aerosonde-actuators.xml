<?xml version="1.0"?>
<!--
  Control surfaces and throttle of the Aerosonde model.

  Inputs (what drives the surfaces):
    ap/enabled = 1: the autopilot outputs ap/elevator-cmd-rad, ap/aileron-cmd-rad,
                    ap/rudder-cmd-rad, ap/throttle-cmd-norm (systems/aerosonde-autopilot.xml);
    ap/enabled = 0: the pilot inputs fcs/elevator-cmd-norm, fcs/aileron-cmd-norm,
                    fcs/rudder-cmd-norm (-1..1, times the deflection limit) and
                    fcs/throttle-cmd-norm (0..1).
  Sign convention of [B&M]: positive elevator = trailing edge down (nose down), positive
  aileron = right wing down, positive rudder = nose left.

  Deflection limits (elevator 30 deg, ailerons and rudder 25 deg) and servo model (rate limit 5 rad/s, first-order lag 25 rad/s)
  are our choice for a small-UAV hobby servo; the throttle lag (10 rad/s) stands for the
  motor's spin-up, which the quasi-static propulsion model otherwise omits.
-->
<system name="aerosonde-actuators">
  <property>fcs/throttle-cmd-norm</property>

  <channel name="surfaces">
    <pure_gain name="fcs/elevator-manual-rad">
      <input>fcs/elevator-cmd-norm</input>
      <gain>0.5236</gain>
    </pure_gain>
    <switch name="fcs/elevator-demand-rad">
      <default value="ap/elevator-cmd-rad"/>
      <test value="fcs/elevator-manual-rad"> ap/enabled LT 0.5 </test>
    </switch>
    <actuator name="fcs/elevator-actuator">
      <input>fcs/elevator-demand-rad</input>
      <lag>25</lag>
      <rate_limit>5</rate_limit>
      <clipto> <min>-0.5236</min> <max>0.5236</max> </clipto>
      <output>fcs/elevator-pos-rad</output>
    </actuator>

    <pure_gain name="fcs/aileron-manual-rad">
      <input>fcs/aileron-cmd-norm</input>
      <gain>0.4363</gain>
    </pure_gain>
    <switch name="fcs/aileron-demand-rad">
      <default value="ap/aileron-cmd-rad"/>
      <test value="fcs/aileron-manual-rad"> ap/enabled LT 0.5 </test>
    </switch>
    <actuator name="fcs/aileron-actuator">
      <input>fcs/aileron-demand-rad</input>
      <lag>25</lag>
      <rate_limit>5</rate_limit>
      <clipto> <min>-0.4363</min> <max>0.4363</max> </clipto>
      <output>fcs/aileron-pos-rad</output>
    </actuator>

    <pure_gain name="fcs/rudder-manual-rad">
      <input>fcs/rudder-cmd-norm</input>
      <gain>0.4363</gain>
    </pure_gain>
    <switch name="fcs/rudder-demand-rad">
      <default value="ap/rudder-cmd-rad"/>
      <test value="fcs/rudder-manual-rad"> ap/enabled LT 0.5 </test>
    </switch>
    <actuator name="fcs/rudder-actuator">
      <input>fcs/rudder-demand-rad</input>
      <lag>25</lag>
      <rate_limit>5</rate_limit>
      <clipto> <min>-0.4363</min> <max>0.4363</max> </clipto>
      <output>fcs/rudder-pos-rad</output>
    </actuator>

    <switch name="fcs/throttle-demand-norm">
      <default value="ap/throttle-cmd-norm"/>
      <test value="fcs/throttle-cmd-norm"> ap/enabled LT 0.5 </test>
    </switch>
    <actuator name="fcs/throttle-actuator">
      <input>fcs/throttle-demand-norm</input>
      <lag>10</lag>
      <clipto> <min>0</min> <max>1</max> </clipto>
      <output>fcs/throttle-pos-norm</output>
    </actuator>
  </channel>
</system>
