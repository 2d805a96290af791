<?xml version="1.0"?>
<!--
  cosim autopilot for the Aerosonde model; runs inside JSBSim at the FDM rate.

  Setpoints (what users and cosim write):
    ap/enabled                 1 = the autopilot flies, 0 = fcs/*-cmd-norm fly (manual)
    ap/altitude-setpoint-m     altitude, metres above mean sea level (position/h-sl-meters)
    ap/heading-setpoint-deg    true heading, degrees clockwise from north
    ap/airspeed-setpoint-mps   true airspeed, m/s
  Trim feed-forward (set by cosim after its trim; zero is legal, the integrators then
  find the trim in a few seconds):
    ap/elevator-trim-rad, ap/throttle-trim-norm
  Limits (writable, defaults below): ap/bank-limit-rad, ap/climb-rate-limit-mps.

  Structure (successive loop closure, as in [B&M] ch. 6, with a TECS-like throttle
  feed-forward):
    lateral:      heading error -> bank command (gain 2.5, clipped inside the bank limit)
                  -> roll-rate command (first order, rate-limited) -> aileron (P on
                  roll-rate error, I on bank error);
                  rudder = sideslip hold + yaw damper about the coordinated turn rate.
    longitudinal: altitude error -> climb-rate command (clipped) -> flight-path-angle
                  command gamma_c = hdot_c / V -> elevator (PI on gamma error, pitch-rate
                  damping, load-factor feed-forward in turns);
                  airspeed error -> throttle (PI) plus W sin(gamma_c) / (dT/d throttle),
                  so a climb asks for the power it needs before the speed drops (energy
                  coupling of large combined altitude and speed changes).
  Integrators stop while their output saturates (anti-windup via the PID trigger) and
  reset while ap/enabled = 0. Gains were tuned with tools/envelope.py on this model;
  the measured responses are in README.md.
-->
<system name="aerosonde-autopilot">
  <property value="1">ap/enabled</property>
  <property value="0">ap/altitude-setpoint-m</property>
  <property value="0">ap/heading-setpoint-deg</property>
  <property value="22">ap/airspeed-setpoint-mps</property>
  <property value="0">ap/elevator-trim-rad</property>
  <property value="0.5">ap/throttle-trim-norm</property>
  <property value="0.6109">ap/bank-limit-rad</property>       <!-- 35 deg -->
  <property value="3.0">ap/climb-rate-limit-mps</property>
  <!-- outputs read by the anti-windup switches before the components that compute them -->
  <property>ap/elevator-unclipped-rad</property>
  <property>ap/throttle-unclipped-norm</property>
  <property>ap/aileron-cmd-rad</property>

  <channel name="ap-common">
    <fcs_function name="ap/va-mps">
      <function> <max> <value> 5 </value>
        <product> <property>velocities/vt-fps</property> <value> 0.3048 </value> </product>
      </max> </function>
    </fcs_function>
    <switch name="ap/integrator-reset">
      <default value="0"/>
      <test value="-1"> ap/enabled LT 0.5 </test>
    </switch>
  </channel>

  <channel name="ap-lateral">
    <fcs_function name="ap/heading-error-rad">
      <!-- wrapped to (-pi, pi]: commands behind the aircraft turn the short way -->
      <function>
        <atan2>
          <sin> <difference>
            <product> <property>ap/heading-setpoint-deg</property> <value> 0.01745329 </value> </product>
            <property>attitude/psi-rad</property> </difference> </sin>
          <cos> <difference>
            <product> <property>ap/heading-setpoint-deg</property> <value> 0.01745329 </value> </product>
            <property>attitude/psi-rad</property> </difference> </cos>
        </atan2>
      </function>
    </fcs_function>
    <fcs_function name="ap/bank-cmd-max-rad">
      <!-- the roll loop overshoots a bank step by up to 0.6 deg: command at most 1.15 deg
           (0.02 rad) inside the limit so that the achieved bank never exceeds it -->
      <function> <difference> <property>ap/bank-limit-rad</property> <value> 0.02 </value>
      </difference> </function>
    </fcs_function>
    <fcs_function name="ap/bank-cmd-rad">
      <function>
        <max>
          <product> <value> -1 </value> <property>ap/bank-cmd-max-rad</property> </product>
          <min>
            <property>ap/bank-cmd-max-rad</property>
            <product> <value> 2.5 </value> <property>ap/heading-error-rad</property> </product>
          </min>
        </max>
      </function>
    </fcs_function>
    <fcs_function name="ap/roll-error-rad">
      <function> <difference> <property>ap/bank-cmd-rad</property>
        <property>attitude/phi-rad</property> </difference> </function>
    </fcs_function>
    <switch name="ap/aileron-windup">
      <!-- the bank integrator only trims small errors (gated, not wound up while rolling
           in); large ones are the P path's job -->
      <default value="0"/>
      <test value="-1"> ap/enabled LT 0.5 </test>
      <test logic="OR" value="1">
        ap/roll-error-rad GT 0.015
        ap/roll-error-rad LT -0.015
        ap/aileron-cmd-rad GE 0.4363
        ap/aileron-cmd-rad LE -0.4363
      </test>
    </switch>
    <pid name="ap/aileron-integral-rad">
      <!-- removes the steady bank error of a turn (roll moment of yaw rate, C_lr) -->
      <input>ap/roll-error-rad</input>
      <kp>0</kp>
      <ki type="rect">1.5</ki>
      <kd>0</kd>
      <trigger>ap/aileron-windup</trigger>
    </pid>
    <fcs_function name="ap/roll-rate-cmd-rad_sec">
      <!-- first-order bank response (time constant 1/3 s), at most 60 deg/s: the bank
           approaches its command without overshooting the bank limit -->
      <function> <product> <value> 3.0 </value> <property>ap/roll-error-rad</property> </product> </function>
      <clipto> <min>-1.05</min> <max>1.05</max> </clipto>
    </fcs_function>
    <fcs_function name="ap/aileron-cmd-rad">
      <function>
        <sum>
          <property>ap/aileron-integral-rad</property>
          <!-- cancel the rolling moments of yaw rate and sideslip in a turn:
               -(C_lr b/(2V) r + C_lbeta beta) / C_ldelta_a, [B&M] derivatives -->
          <product> <value> -1.4706 </value> <property>aero/bi2vel</property>
            <property>velocities/r-rad_sec</property> </product>
          <product> <value> 0.7647 </value> <property>aero/beta-rad</property> </product>
          <product> <value> 0.5 </value>
            <difference> <property>ap/roll-rate-cmd-rad_sec</property>
              <property>velocities/p-rad_sec</property> </difference>
          </product>
        </sum>
      </function>
      <clipto> <min>-0.4363</min> <max>0.4363</max> </clipto>
    </fcs_function>
    <fcs_function name="ap/turn-rate-rad_sec">
      <!-- body yaw rate of a coordinated level turn: (g / V) sin(phi) -->
      <function>
        <product>
          <quotient> <value> 9.80665 </value> <property>ap/va-mps</property> </quotient>
          <sin> <property>attitude/phi-rad</property> </sin>
        </product>
      </function>
    </fcs_function>
    <fcs_function name="ap/rudder-cmd-rad">
      <function>
        <sum>
          <product> <value> -1.0 </value> <property>aero/beta-rad</property> </product>
          <product> <value> 0.15 </value>
            <difference> <property>velocities/r-rad_sec</property>
              <property>ap/turn-rate-rad_sec</property> </difference>
          </product>
        </sum>
      </function>
      <clipto> <min>-0.4363</min> <max>0.4363</max> </clipto>
    </fcs_function>
  </channel>

  <channel name="ap-longitudinal">
    <fcs_function name="ap/climb-rate-cmd-mps">
      <function>
        <max>
          <product> <value> -1 </value> <property>ap/climb-rate-limit-mps</property> </product>
          <min>
            <property>ap/climb-rate-limit-mps</property>
            <product> <value> 0.25 </value>
              <difference> <property>ap/altitude-setpoint-m</property>
                <property>position/h-sl-meters</property> </difference>
            </product>
          </min>
        </max>
      </function>
    </fcs_function>
    <fcs_function name="ap/gamma-cmd-rad">
      <function> <quotient> <property>ap/climb-rate-cmd-mps</property>
        <property>ap/va-mps</property> </quotient> </function>
    </fcs_function>
    <fcs_function name="ap/gamma-error-rad">
      <!-- gamma = hdot / V (air-relative with no vertical wind) -->
      <function>
        <difference>
          <property>ap/gamma-cmd-rad</property>
          <quotient>
            <product> <property>velocities/h-dot-fps</property> <value> 0.3048 </value> </product>
            <property>ap/va-mps</property>
          </quotient>
        </difference>
      </function>
    </fcs_function>
    <switch name="ap/elevator-windup">
      <default value="0"/>
      <test value="-1"> ap/enabled LT 0.5 </test>
      <test logic="OR" value="1">
        ap/elevator-unclipped-rad GT 0.5236
        ap/elevator-unclipped-rad LT -0.5236
      </test>
    </switch>
    <pid name="ap/elevator-integral-rad">
      <!-- positive elevator is nose down: a positive gamma error needs negative elevator -->
      <input>ap/gamma-error-rad</input>
      <kp>0</kp>
      <ki type="rect">-1.5</ki>
      <kd>0</kd>
      <trigger>ap/elevator-windup</trigger>
    </pid>
    <fcs_function name="ap/elevator-unclipped-rad">
      <function>
        <sum>
          <property>ap/elevator-trim-rad</property>
          <property>ap/elevator-integral-rad</property>
          <product> <value> -2.0 </value> <property>ap/gamma-error-rad</property> </product>
          <product> <value> 0.15 </value> <property>velocities/q-rad_sec</property> </product>
          <!-- more lift in a banked turn: (1/cos(phi) - 1), gain from C_Lalpha / C_mdelta_e -->
          <product> <value> -0.05 </value>
            <difference>
              <quotient> <value> 1 </value>
                <max> <value> 0.5 </value> <cos> <property>attitude/phi-rad</property> </cos> </max>
              </quotient>
              <value> 1 </value>
            </difference>
          </product>
        </sum>
      </function>
    </fcs_function>
    <pure_gain name="ap/elevator-cmd-rad">
      <input>ap/elevator-unclipped-rad</input>
      <gain>1</gain>
      <clipto> <min>-0.5236</min> <max>0.5236</max> </clipto>
    </pure_gain>

    <fcs_function name="ap/airspeed-error-mps">
      <function> <difference> <property>ap/airspeed-setpoint-mps</property>
        <property>ap/va-mps</property> </difference> </function>
    </fcs_function>
    <switch name="ap/throttle-windup">
      <default value="0"/>
      <test value="-1"> ap/enabled LT 0.5 </test>
      <test logic="OR" value="1">
        ap/throttle-unclipped-norm GT 1
        ap/throttle-unclipped-norm LT 0
      </test>
    </switch>
    <pid name="ap/throttle-integral-norm">
      <input>ap/airspeed-error-mps</input>
      <kp>0</kp>
      <ki type="rect">0.03</ki>
      <kd>0</kd>
      <trigger>ap/throttle-windup</trigger>
    </pid>
    <fcs_function name="ap/throttle-unclipped-norm">
      <function>
        <sum>
          <property>ap/throttle-trim-norm</property>
          <property>ap/throttle-integral-norm</property>
          <product> <value> 0.1 </value> <property>ap/airspeed-error-mps</property> </product>
          <!-- W sin(gamma_c) / (dT/d throttle ~ 100 N) -->
          <product> <value> 1.0 </value> <property>ap/gamma-cmd-rad</property> </product>
        </sum>
      </function>
    </fcs_function>
    <pure_gain name="ap/throttle-cmd-norm">
      <input>ap/throttle-unclipped-norm</input>
      <gain>1</gain>
      <clipto> <min>0</min> <max>1</max> </clipto>
    </pure_gain>
  </channel>
</system>
