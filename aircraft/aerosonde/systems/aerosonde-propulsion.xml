<?xml version="1.0"?>
<!--
  Electric motor + fixed-pitch propeller, quasi-static: the propeller speed is the root of
  the motor/propeller torque balance at each step ([B&M] propulsion addendum, eqs. for
  Omega_p, thrust and torque; mavsim parameters):
    V_in = V_max delta_t,  V_max = 44.4 V
    a Omega^2 + b Omega + c = 0 with
      a = rho D^5 C_Q0 / (2 pi)^2
      b = rho D^4 C_Q1 V_a / (2 pi) + K_Q^2 / R
      c = rho D^3 C_Q2 V_a^2 - K_Q V_in / R + K_Q i0
    T = rho (C_T0 D^4 n^2 + C_T1 D^3 V_a n + C_T2 D^2 V_a^2),  n = Omega / (2 pi)
  D = 0.508 m (20 in), K_Q = K_V = 60 / (2 pi 145 rpm/V) = 0.0658572 V s/rad, R = 0.042 ohm,
  i0 = 1.5 A, C_Q = (C_Q2, C_Q1, C_Q0) = (-0.01664, 0.004970, 0.005230),
  C_T = (C_T2, C_T1, C_T0) = (-0.1079, -0.06044, 0.09357).
  Omega is taken from the cancellation-free form Omega = -2 c / (b + sqrt(b^2 - 4 a c)),
  and clipped at 0 (the prop does not run backwards).

  Why not a JSBSim electric engine + propeller: the real propeller's inertia is tiny, which
  makes JSBSim's RPM integration stiff at the FDM rate (trim fails, NaN). Solving the
  torque balance algebraically has no such state: the same physics, no stiffness.
-->
<system name="aerosonde-propulsion">
  <property>fcs/throttle-pos-norm</property>

  <channel name="propulsion">
    <fcs_function name="prop/rho-kgm3">
      <function> <product> <property>atmosphere/rho-slugs_ft3</property>
        <value> 515.3788 </value> </product> </function>
    </fcs_function>
    <fcs_function name="prop/va-mps">
      <function> <product> <property>velocities/vt-fps</property>
        <value> 0.3048 </value> </product> </function>
    </fcs_function>
    <fcs_function name="prop/a">
      <!-- D^5 C_Q0 / (2 pi)^2 = 0.033946 * 0.005230 / 39.4784 -->
      <function> <product> <property>prop/rho-kgm3</property>
        <value> 4.48188e-06 </value> </product> </function>
    </fcs_function>
    <fcs_function name="prop/b">
      <!-- D^4 C_Q1 / (2 pi) = 0.066597 * 0.004970 / 6.28319 ; K_Q^2 / R = 0.103266 -->
      <function> <sum>
        <product> <property>prop/rho-kgm3</property> <property>prop/va-mps</property>
          <value> 5.26783e-05 </value> </product>
        <value> 0.103266 </value>
      </sum> </function>
    </fcs_function>
    <fcs_function name="prop/c">
      <!-- D^3 C_Q2 = 0.131097 * -0.01664 ; K_Q V_max / R = 0.0658572 * 44.4 / 0.042 ;
           K_Q i0 = 0.0987858 -->
      <function> <sum>
        <product> <property>prop/rho-kgm3</property>
          <pow> <property>prop/va-mps</property> <value> 2 </value> </pow>
          <value> -2.18145e-03 </value> </product>
        <product> <property>fcs/throttle-pos-norm</property> <value> -69.6205 </value> </product>
        <value> 0.0987858 </value>
      </sum> </function>
    </fcs_function>
    <fcs_function name="prop/omega-rad_sec">
      <function>
        <max>
          <value> 0 </value>
          <quotient>
            <product> <value> -2 </value> <property>prop/c</property> </product>
            <sum>
              <property>prop/b</property>
              <pow>
                <max> <value> 0 </value>
                  <difference>
                    <pow> <property>prop/b</property> <value> 2 </value> </pow>
                    <product> <value> 4 </value> <property>prop/a</property>
                      <property>prop/c</property> </product>
                  </difference>
                </max>
                <value> 0.5 </value>
              </pow>
            </sum>
          </quotient>
        </max>
      </function>
    </fcs_function>
    <fcs_function name="prop/thrust-N">
      <!-- C_T0 D^4 = 0.09357 * 0.066595 ; C_T1 D^3 = -0.06044 * 0.131097 ;
           C_T2 D^2 = -0.1079 * 0.258064 ; n = Omega / (2 pi) -->
      <function> <product> <property>prop/rho-kgm3</property> <sum>
        <product> <value> 6.23148e-03 </value>
          <pow> <product> <property>prop/omega-rad_sec</property> <value> 0.159155 </value> </product>
            <value> 2 </value> </pow> </product>
        <product> <value> -7.92350e-03 </value> <property>prop/va-mps</property>
          <property>prop/omega-rad_sec</property> <value> 0.159155 </value> </product>
        <product> <value> -2.78451e-02 </value>
          <pow> <property>prop/va-mps</property> <value> 2 </value> </pow> </product>
      </sum> </product> </function>
    </fcs_function>
    <fcs_function name="prop/thrust-lbs">
      <function> <product> <property>prop/thrust-N</property>
        <value> 0.2248089 </value> </product> </function>
    </fcs_function>
  </channel>
</system>
