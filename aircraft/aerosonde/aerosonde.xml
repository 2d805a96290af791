<?xml version="1.0"?>
<!--
  Aerosonde-class fixed-wing UAV (11 kg, 2.9 m span) for JSBSim, written for cosim.

  Source of the numbers (unless a comment says otherwise):
    [B&M] R. W. Beard and T. W. McLain, "Small Unmanned Aircraft: Theory and Practice",
          Princeton University Press, 2012, and the updated Aerosonde parameter set published
          with the book's companion simulator (mavsim, parameters/aerosonde_parameters.py),
          including T. McLain's propulsion addendum (motor + propeller model).
  That parameter set uses body axes x forward, y right, z down, positive aileron = positive
  (right-wing-down) rolling moment, positive elevator = trailing edge down (nose-down
  moment), the same sense JSBSim uses for its moment axes.

  Model form: [B&M] eqs. 4.6-4.15 (lift with a sigmoid blend to a flat plate past stall,
  quadratic induced drag, linear lateral derivatives); thrust by the quasi-static
  motor + propeller model of the addendum, computed by the system file
  systems/aerosonde-propulsion.xml and applied as an external body force (see README.md).
-->
<fdm_config name="aerosonde" version="2.0" release="BETA"
            xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
            xsi:noNamespaceSchemaLocation="http://jsbsim.sourceforge.net/JSBSim.xsd">

  <fileheader>
    <author>cosim developers</author>
    <filecreationdate>2026-12-14</filecreationdate>
    <version>1.0</version>
    <description>Aerosonde-class small UAV after Beard and McLain (updated parameter set).</description>
    <reference refID="B&amp;M" author="R. W. Beard, T. W. McLain"
               title="Small Unmanned Aircraft: Theory and Practice (and mavsim parameters)"
               date="2012"/>
  </fileheader>

  <!-- Structural frame: x aft, y right, z up (JSBSim). Everything sits at the CG, so the
       aerodynamic moments of [B&M] (taken about the CG) apply unchanged. -->
  <metrics>
    <wingarea unit="M2"> 0.55 </wingarea>      <!-- S_wing [B&M] -->
    <wingspan unit="M"> 2.8956 </wingspan>     <!-- b [B&M] -->
    <chord unit="M"> 0.18994 </chord>          <!-- c [B&M] -->
    <htailarea unit="M2"> 0.0 </htailarea>     <!-- not used: tail is in the derivatives -->
    <htailarm unit="M"> 0.0 </htailarm>
    <vtailarea unit="M2"> 0.0 </vtailarea>
    <vtailarm unit="M"> 0.0 </vtailarm>
    <location name="AERORP" unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
    <location name="EYEPOINT" unit="M"> <x> -0.3 </x> <y> 0 </y> <z> 0.05 </z> </location>
    <location name="VRP" unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
  </metrics>

  <mass_balance>
    <!-- Jx, Jy, Jz, Jxz [B&M]. B&M's Jxz = +integral(x z dm) = 0.120 enters their tensor as
         [[Jx, 0, -Jxz], [0, Jy, 0], [-Jxz, 0, Jz]]. JSBSim puts the XML value in the tensor
         with the opposite (negated) convention, so the same physical tensor needs
         ixz = -Jxz. Checked: with ixz = -0.120 JSBSim's roll and yaw accelerations from an
         aileron moment match B&M's Gamma_3..Gamma_8 (tests/aircraft/test_aircraft_model.py). -->
    <ixx unit="KG*M2"> 0.824 </ixx>
    <iyy unit="KG*M2"> 1.135 </iyy>
    <izz unit="KG*M2"> 1.759 </izz>
    <ixz unit="KG*M2"> -0.120 </ixz>
    <emptywt unit="KG"> 11.0 </emptywt>        <!-- mass [B&M] updated set -->
    <location name="CG" unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
  </mass_balance>

  <!-- Ground contacts: JSBSim needs them even for air starts. cosim stops the flight at
       ground contact (no landing gear is modelled), so these are stiff structure points
       (nose, tail, wing tips, belly); stiffness and damping are our choice. -->
  <ground_reactions>
    <contact type="STRUCTURE" name="NOSE">
      <location unit="M"> <x> -0.6 </x> <y> 0 </y> <z> -0.1 </z> </location>
      <static_friction> 0.8 </static_friction> <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="N/M"> 2000 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 200 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="BELLY">
      <location unit="M"> <x> 0 </x> <y> 0 </y> <z> -0.12 </z> </location>
      <static_friction> 0.8 </static_friction> <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="N/M"> 2000 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 200 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="TAIL">
      <location unit="M"> <x> 1.2 </x> <y> 0 </y> <z> -0.05 </z> </location>
      <static_friction> 0.8 </static_friction> <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="N/M"> 2000 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 200 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="LEFT_TIP">
      <location unit="M"> <x> 0.1 </x> <y> -1.45 </y> <z> 0 </z> </location>
      <static_friction> 0.8 </static_friction> <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="N/M"> 2000 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 200 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="RIGHT_TIP">
      <location unit="M"> <x> 0.1 </x> <y> 1.45 </y> <z> 0 </z> </location>
      <static_friction> 0.8 </static_friction> <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="N/M"> 2000 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 200 </damping_coeff>
    </contact>
  </ground_reactions>

  <!-- Control surfaces (rad) and the autopilot: see systems/. The propulsion system file
       computes prop/thrust-lbs from fcs/throttle-pos-norm; it is applied here. -->
  <system file="aerosonde-autopilot"/>
  <system file="aerosonde-actuators"/>
  <system file="aerosonde-propulsion"/>
  <system file="cosim-monitor"/>

  <external_reactions>
    <!-- Thrust along the body x axis through the CG (frame BODY: x forward). -->
    <force name="propeller" frame="BODY">
      <function>
        <property>prop/thrust-lbs</property>
      </function>
      <location unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
      <direction> <x> 1 </x> <y> 0 </y> <z> 0 </z> </direction>
    </force>
  </external_reactions>

  <aerodynamics>

    <function name="aero/sigma-stall">
      <description>B&amp;M eq. 4.10 blend: 0 below stall, 1 past it (M = 50, alpha0 = 0.47 rad)</description>
      <quotient>
        <sum>
          <value> 1 </value>
          <exp> <product> <value> -50 </value>
            <difference> <property>aero/alpha-rad</property> <value> 0.47 </value> </difference>
          </product> </exp>
          <exp> <product> <value> 50 </value>
            <sum> <property>aero/alpha-rad</property> <value> 0.47 </value> </sum>
          </product> </exp>
        </sum>
        <product>
          <sum> <value> 1 </value>
            <exp> <product> <value> -50 </value>
              <difference> <property>aero/alpha-rad</property> <value> 0.47 </value> </difference>
            </product> </exp>
          </sum>
          <sum> <value> 1 </value>
            <exp> <product> <value> 50 </value>
              <sum> <property>aero/alpha-rad</property> <value> 0.47 </value> </sum>
            </product> </exp>
          </sum>
        </product>
      </quotient>
    </function>

    <function name="aero/CL-linear">
      <description>C_L0 + C_Lalpha alpha, C_L0 = 0.23, C_Lalpha = 5.61 [B&amp;M]</description>
      <sum> <value> 0.23 </value>
        <product> <value> 5.61 </value> <property>aero/alpha-rad</property> </product>
      </sum>
    </function>

    <function name="aero/CL-alpha">
      <description>B&amp;M eq. 4.9: (1 - sigma) CL_linear + sigma 2 sign(a) sin^2(a) cos(a)</description>
      <sum>
        <product>
          <difference> <value> 1 </value> <property>aero/sigma-stall</property> </difference>
          <property>aero/CL-linear</property>
        </product>
        <product>
          <property>aero/sigma-stall</property>
          <value> 2 </value>
          <sign> <property>aero/alpha-rad</property> </sign>
          <pow> <sin> <property>aero/alpha-rad</property> </sin> <value> 2 </value> </pow>
          <cos> <property>aero/alpha-rad</property> </cos>
        </product>
      </sum>
    </function>

    <axis name="LIFT">
      <function name="aero/force/lift-alpha">
        <product> <property>aero/qbar-psf</property> <property>metrics/Sw-sqft</property>
          <property>aero/CL-alpha</property> </product>
      </function>
      <function name="aero/force/lift-q">
        <description>C_Lq = 7.95 [B&amp;M]</description>
        <product> <property>aero/qbar-psf</property> <property>metrics/Sw-sqft</property>
          <property>aero/ci2vel</property> <property>velocities/q-aero-rad_sec</property>
          <value> 7.95 </value> </product>
      </function>
      <function name="aero/force/lift-de">
        <description>C_Ldelta_e = 0.13 [B&amp;M]</description>
        <product> <property>aero/qbar-psf</property> <property>metrics/Sw-sqft</property>
          <property>fcs/elevator-pos-rad</property> <value> 0.13 </value> </product>
      </function>
    </axis>

    <axis name="DRAG">
      <function name="aero/force/drag-basic">
        <description>C_D0 = 0.043 [B&amp;M] plus induced drag CL_linear^2/(pi e AR),
          e = 0.9, AR = b^2/S = 15.245 [B&amp;M eq. 4.11 form]</description>
        <product> <property>aero/qbar-psf</property> <property>metrics/Sw-sqft</property>
          <sum> <value> 0.043 </value>
            <quotient>
              <pow> <property>aero/CL-linear</property> <value> 2 </value> </pow>
              <value> 43.103 </value>  <!-- pi * 0.9 * 15.245 -->
            </quotient>
          </sum>
        </product>
      </function>
      <function name="aero/force/drag-de">
        <description>C_Ddelta_e = 0.0135 [B&amp;M], applied to |delta_e| (a deflection
          in either sense adds drag)</description>
        <product> <property>aero/qbar-psf</property> <property>metrics/Sw-sqft</property>
          <abs> <property>fcs/elevator-pos-rad</property> </abs> <value> 0.0135 </value>
        </product>
      </function>
    </axis>

    <axis name="SIDE">
      <function name="aero/force/side">
        <description>C_Ybeta = -0.98, C_Ydelta_a = 0.075, C_Ydelta_r = 0.19 [B&amp;M]
          (C_Yp = C_Yr = 0)</description>
        <product> <property>aero/qbar-psf</property> <property>metrics/Sw-sqft</property>
          <sum>
            <product> <value> -0.98 </value> <property>aero/beta-rad</property> </product>
            <product> <value> 0.075 </value> <property>fcs/aileron-pos-rad</property> </product>
            <product> <value> 0.19 </value> <property>fcs/rudder-pos-rad</property> </product>
          </sum>
        </product>
      </function>
    </axis>

    <axis name="ROLL">
      <function name="aero/moment/roll">
        <description>C_lbeta = -0.13, C_lp = -0.51, C_lr = 0.25, C_ldelta_a = 0.17,
          C_ldelta_r = 0.0024 [B&amp;M]</description>
        <product> <property>aero/qbar-psf</property> <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <sum>
            <product> <value> -0.13 </value> <property>aero/beta-rad</property> </product>
            <product> <value> -0.51 </value> <property>aero/bi2vel</property>
              <property>velocities/p-aero-rad_sec</property> </product>
            <product> <value> 0.25 </value> <property>aero/bi2vel</property>
              <property>velocities/r-aero-rad_sec</property> </product>
            <product> <value> 0.17 </value> <property>fcs/aileron-pos-rad</property> </product>
            <product> <value> 0.0024 </value> <property>fcs/rudder-pos-rad</property> </product>
          </sum>
        </product>
      </function>
    </axis>

    <axis name="PITCH">
      <function name="aero/moment/pitch">
        <description>C_m0 = 0.0135, C_malpha = -2.74, C_mq = -38.21, C_mdelta_e = -0.99
          [B&amp;M]</description>
        <product> <property>aero/qbar-psf</property> <property>metrics/Sw-sqft</property>
          <property>metrics/cbarw-ft</property>
          <sum>
            <value> 0.0135 </value>
            <product> <value> -2.74 </value> <property>aero/alpha-rad</property> </product>
            <product> <value> -38.21 </value> <property>aero/ci2vel</property>
              <property>velocities/q-aero-rad_sec</property> </product>
            <product> <value> -0.99 </value> <property>fcs/elevator-pos-rad</property> </product>
          </sum>
        </product>
      </function>
    </axis>

    <axis name="YAW">
      <function name="aero/moment/yaw">
        <description>C_nbeta = 0.073, C_np = 0.069, C_nr = -0.095, C_ndelta_a = -0.011,
          C_ndelta_r = -0.069 [B&amp;M]</description>
        <product> <property>aero/qbar-psf</property> <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <sum>
            <product> <value> 0.073 </value> <property>aero/beta-rad</property> </product>
            <product> <value> 0.069 </value> <property>aero/bi2vel</property>
              <property>velocities/p-aero-rad_sec</property> </product>
            <product> <value> -0.095 </value> <property>aero/bi2vel</property>
              <property>velocities/r-aero-rad_sec</property> </product>
            <product> <value> -0.011 </value> <property>fcs/aileron-pos-rad</property> </product>
            <product> <value> -0.069 </value> <property>fcs/rudder-pos-rad</property> </product>
          </sum>
        </product>
      </function>
    </axis>

  </aerodynamics>
</fdm_config>
