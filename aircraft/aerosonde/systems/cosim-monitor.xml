<?xml version="1.0"?>
<!--
  cosim failure monitor: one property, cosim/failure-flags, that cosim.aircraft reads after
  every FDM step (one property read per step instead of several keeps the Python layer's
  cost low). Bits: 1 = ground contact (CG within cosim/agl-min-ft of the terrain),
  2 = stall (|alpha| beyond cosim/alpha-limit-rad), 4 = overspeed (true airspeed beyond
  cosim/vne-fps). Any NaN in the state makes the whole value NaN (0 * NaN = NaN).
  The limits are written by cosim.aircraft from the model's envelope.toml.
  Systems run before JSBSim's Auxiliary model, so alpha and airspeed here are one FDM step
  old (8 ms at 120 Hz).
-->
<system name="cosim-monitor">
  <property value="1.0">cosim/agl-min-ft</property>
  <property value="0.5">cosim/alpha-limit-rad</property>
  <property value="100">cosim/vne-fps</property>

  <channel name="cosim-monitor">
    <fcs_function name="cosim/failure-flags">
      <function>
        <sum>
          <lt> <property>position/h-agl-ft</property> <property>cosim/agl-min-ft</property> </lt>
          <product> <value> 2 </value>
            <gt> <abs> <property>aero/alpha-rad</property> </abs>
              <property>cosim/alpha-limit-rad</property> </gt> </product>
          <product> <value> 4 </value>
            <gt> <property>velocities/vt-fps</property> <property>cosim/vne-fps</property> </gt>
          </product>
          <!-- NaN poisoning -->
          <product> <value> 0 </value>
            <sum> <property>aero/alpha-rad</property> <property>velocities/vt-fps</property>
              <property>position/h-agl-ft</property> <property>attitude/phi-rad</property>
              <property>attitude/theta-rad</property> </sum>
          </product>
        </sum>
      </function>
    </fcs_function>
  </channel>
</system>
