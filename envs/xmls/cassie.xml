<!-- Agility Robotics Cassie, authored for rme_jax from the figures in
     shared/reference/cassie_figures.json (kinematics, inertias, joints, springs, armature, motors,
     loop closures; those figures were read from the compiled MuJoCo Menagerie model, MIT-licensed,
     Agility Robotics). No file was copied: the body tree below is the JSON written as MJCF.

     Conventions
     * Every body has an explicit <inertial> (com, principal inertia, principal-axes quat), so the
       geoms carry no mass.
     * Knee and tarsus use `ref` = the figures' qpos0, so body frames are the compiled frames and the
       four connect constraints (anchor in body1, the body2 point implied at qpos0) close there.
     * Collisions: every geom defaults to contype = conaffinity = 0; the only contacts are explicit
       <pair>s: the two foot-floor pairs (two contacts each, capsule-plane, condim 3), then five
       frictionless (condim 1) leg-leg pairs - feet, each foot with the other tarsus, the tarsi and
       the shins - so that crossed legs cannot pass through each other. The other geoms are visual.
     * Motors act on the motor-side torque (ctrl in N*m at the motor, `gear` to the joint), so
       ctrlrange is the motor torque limit and the joint torque limit is gear * ctrlrange.
     * Timestep and integrator: chosen in docs/cassie.md from benchmarks/cassie_physics.py. -->
<mujoco model="rme_cassie">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.0025" integrator="Euler" iterations="4" ls_iterations="8"/>
  <statistic extent="2" center="0 0 0.8"/>

  <visual>
    <headlight ambient=".4 .4 .4" diffuse=".8 .8 .8" specular="0.1 0.1 0.1"/>
    <global offwidth="640" offheight="480"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".1 .2 .3" rgb2=".2 .3 .4" width="300" height="300" mark="edge" markrgb=".2 .3 .4"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance=".2"/>
    <material name="link" rgba=".55 .55 .6 1"/>
    <material name="foot" rgba=".8 .4 .2 1"/>
  </asset>

  <default>
    <geom contype="0" conaffinity="0" group="1" material="link"/>
    <site group="3" size="0.01"/>
    <motor ctrllimited="true"/>
    <!-- Loop closures: a 5 ms time constant and a stiff impedance keep the chains closed to 0.74 mm
         under the standing load; MuJoCo's default 20 ms opened them by 7.5 mm, and by 4.6 cm with
         the default impedance too (docs/cassie.md). -->
    <equality solref="0.005 1" solimp="0.95 0.99 0.001"/>
    <default class="foot">
      <geom type="capsule" size="0.02 0.08" material="foot" friction="1 0.005 0.0001"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" group="0" friction="1 0.005 0.0001"/>
    <body name="cassie-pelvis" pos="0 0 1.1">
      <inertial pos="0.05066 0.000346 0.02841" quat="0.41355 0.418369 -0.574939 0.568674" mass="10.33" diaginertia="0.086317 0.085769 0.049217"/>
      <freejoint name="pelvis"/>
      <geom type="ellipsoid" size="0.15 0.12 0.13" pos="0.03 0 0.03" quat="1 0 0 0"/>
      <geom type="capsule" size="0.095 0.03" pos="-0.01 0.14 0.01" quat="0.707107 0 -0.707107 0"/>
      <geom type="capsule" size="0.095 0.03" pos="-0.01 -0.14 0.01" quat="0.707107 0 -0.707107 0"/>
      <body name="left-hip-roll" pos="0.021 0.135 0" quat="0.707107 0 0.707107 0">
        <inertial pos="-0.01793 0.0001 -0.04428" quat="0.973759 -0.004455 0.226405 -0.022668" mass="1.82" diaginertia="0.003844 0.003793 0.001722"/>
        <joint name="left-hip-roll" type="hinge" range="-0.261799 0.392699" damping="1" armature="0.038125"/>
        <body name="left-hip-yaw" pos="0 0 -0.07" quat="0.707107 0 -0.707107 0">
          <inertial pos="0 -1e-05 -0.034277" quat="0.707067 -5.9e-05 -4.9e-05 0.707146" mass="1.171" diaginertia="0.002803 0.002443 0.000842"/>
          <joint name="left-hip-yaw" type="hinge" range="-0.392699 0.392699" damping="1" armature="0.038125"/>
          <body name="left-hip-pitch" pos="0 0 -0.09" quat="-0.5 -0.5 -0.5 0.5">
            <inertial pos="0.05946 5e-05 -0.03581" quat="0.001528 0.70597 0.011534 0.708146" mass="5.52" diaginertia="0.030257 0.029718 0.010894"/>
            <joint name="left-hip-pitch" type="hinge" range="-0.872665 1.396263" damping="1" armature="0.09344"/>
            <geom type="capsule" size="0.08 0.06" pos="0.06 0 -0.05" quat="0.707107 0 -0.707107 0"/>
            <body name="left-achilles-rod" pos="0 0 0.045" quat="0.946514 -0.014507 0.042981 -0.319458">
              <inertial pos="0.24719 0 0" quat="-3e-06 0.707106 3e-06 0.707108" mass="0.1567" diaginertia="0.004488 0.004487 4e-06"/>
              <joint name="left-achilles-rod" type="ball" damping="0.01"/>
            </body>
            <body name="left-knee" pos="0.12 0 0.0045" quat="0.92388 0 -0 -0.382683">
              <inertial pos="0.023 0.03207 -0.002181" quat="0.605859 0.340689 -0.638782 0.329883" mass="0.7578" diaginertia="0.002167 0.001637 0.000769"/>
              <joint name="left-knee" type="hinge" range="-2.86234 -0.645772" ref="-0.7853981634" damping="1" armature="0.09344"/>
              <body name="left-knee-spring" pos="0.06068 0.08241 0">
                <inertial pos="0.0836 0.0034 0" quat="0.504747 0.504747 0.495207 0.495207" mass="0.186" diaginertia="0.000412 0.000367 5.2e-05"/>
              </body>
              <body name="left-shin" pos="0.06068 0.04741 0">
                <inertial pos="0.18338 0.001169 0.000212" quat="0.500642 0.491981 0.508669 0.498566" mass="0.577" diaginertia="0.014731 0.014707 0.000356"/>
                <joint name="left-shin" type="hinge" range="-0.349066 0.349066" stiffness="1500" springref="0" damping="0.1"/>
                <geom type="capsule" size="0.04 0.115109" pos="0.055 -0.005 0" quat="0.707107 -0.030715 -0.706439 0"/>
                <geom type="capsule" size="0.027 0.105628" pos="0.275 -0.0115 0" quat="0.707107 0.076985 -0.702904 0"/>
                <geom name="left-shin" type="capsule" size="0.025 0.240933" pos="0.19488 0.0225 0" quat="0.707107 -0.066035 -0.704017 0"/>
                <body name="left-tarsus" pos="0.43476 0.02 0" quat="0.87462 0 0 0.48481">
                  <inertial pos="0.11046 -0.03058 -0.00131" quat="-0.020444 0.705009 -0.032995 0.708135" mass="0.782" diaginertia="0.013675 0.013599 0.000388"/>
                  <joint name="left-tarsus" type="hinge" range="0.872665 2.96706" ref="1.012290966" damping="0.1"/>
                  <geom type="capsule" size="0.028 0.110102" pos="0.12 -0.035295 0.00046" quat="0.708582 -0.030154 -0.704984 0"/>
                  <geom type="capsule" size="0.033 0.08533" pos="0.124 -0.055 0.00046" quat="0.70901 0.123967 -0.694217 0"/>
                  <geom name="left-tarsus" type="capsule" size="0.02 0.111" pos="0.319 -0.04 0" quat="0.707107 0 -0.707107 0"/>
                  <body name="left-heel-spring" pos="-0.01269 -0.03059 0.00092" quat="0.209355 0.010861 -0.037556 0.977058">
                    <inertial pos="0.081 0.0022 0" quat="0.509194 0.509145 0.488888 0.492425" mass="0.126" diaginertia="0.000223 0.000201 2.9e-05"/>
                    <joint name="left-heel-spring" type="hinge" stiffness="1250" springref="0" damping="0"/>
                  </body>
                  <body name="left-foot-crank" pos="0.058 -0.034 0.02275">
                    <inertial pos="0.00493 2e-05 -0.00215" quat="-0.000326 0.668237 -0.000198 0.743948" mass="0.1261" diaginertia="6.4e-05 5e-05 2.7e-05"/>
                    <joint name="left-foot-crank" type="hinge" range="-2.443461 -0.523599" damping="1"/>
                    <body name="left-plantar-rod" pos="0.055 0 -0.00791">
                      <inertial pos="0.17792 0 0" quat="-5e-06 0.707105 5e-06 0.707108" mass="0.1186" diaginertia="0.001775 0.001774 3e-06"/>
                      <joint name="left-plantar-rod" type="hinge" damping="0"/>
                    </body>
                  </body>
                  <body name="left-foot" pos="0.408 -0.04 0">
                    <inertial pos="0.00474 0.02748 -0.00014" quat="0.279268 0.655178 -0.270091 0.647921" mass="0.1498" diaginertia="0.000333 0.000289 5.3e-05"/>
                    <joint name="left-foot" type="hinge" range="-2.443461 -0.523599" damping="1" armature="0.01225"/>
                    <geom name="left-foot" class="foot" pos="0.008463 0.041199 0" quat="0.707107 -0.45452 -0.541675 0"/>
                    <site name="left-foot-mid" pos="0.008463 0.041199 0"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="right-hip-roll" pos="0.021 -0.135 0" quat="0.707107 0 0.707107 0">
        <inertial pos="-0.01793 0.0001 -0.04428" quat="0.973759 0.004455 0.226405 0.022668" mass="1.82" diaginertia="0.003844 0.003793 0.001722"/>
        <joint name="right-hip-roll" type="hinge" range="-0.392699 0.261799" damping="1" armature="0.038125"/>
        <body name="right-hip-yaw" pos="0 0 -0.07" quat="0.707107 0 -0.707107 0">
          <inertial pos="0 1e-05 -0.034277" quat="0.707146 -4.9e-05 -5.9e-05 0.707067" mass="1.171" diaginertia="0.002803 0.002443 0.000842"/>
          <joint name="right-hip-yaw" type="hinge" range="-0.392699 0.392699" damping="1" armature="0.038125"/>
          <body name="right-hip-pitch" pos="0 0 -0.09" quat="-0.5 -0.5 -0.5 0.5">
            <inertial pos="0.05946 5e-05 0.03581" quat="-0.011534 0.708146 -0.001528 0.70597" mass="5.52" diaginertia="0.030257 0.029718 0.010894"/>
            <joint name="right-hip-pitch" type="hinge" range="-0.872665 1.396263" damping="1" armature="0.09344"/>
            <geom type="capsule" size="0.08 0.06" pos="0.06 0 0.05" quat="0.707107 0 -0.707107 0"/>
            <body name="right-achilles-rod" pos="0 0 -0.045" quat="0.946514 0.014507 -0.042981 -0.319458">
              <inertial pos="0.24719 0 0" quat="-3e-06 0.707108 3e-06 0.707106" mass="0.1567" diaginertia="0.004488 0.004487 4e-06"/>
              <joint name="right-achilles-rod" type="ball" damping="0.01"/>
            </body>
            <body name="right-knee" pos="0.12 0 -0.0045" quat="0.92388 0 -0 -0.382683">
              <inertial pos="0.023 0.03207 0.002181" quat="0.638782 0.329883 -0.605859 0.340689" mass="0.7578" diaginertia="0.002167 0.001637 0.000769"/>
              <joint name="right-knee" type="hinge" range="-2.86234 -0.645772" ref="-0.7853981634" damping="1" armature="0.09344"/>
              <body name="right-knee-spring" pos="0.06068 0.08241 0">
                <inertial pos="0.0836 0.0034 0" quat="0.504747 0.504747 0.495207 0.495207" mass="0.186" diaginertia="0.000412 0.000367 5.2e-05"/>
              </body>
              <body name="right-shin" pos="0.06068 0.04741 0">
                <inertial pos="0.18338 0.001169 -0.000212" quat="0.491981 0.500642 0.498566 0.508669" mass="0.577" diaginertia="0.014731 0.014707 0.000356"/>
                <joint name="right-shin" type="hinge" range="-0.349066 0.349066" stiffness="1500" springref="0" damping="0.1"/>
                <geom type="capsule" size="0.04 0.115109" pos="0.055 -0.005 0" quat="0.707107 -0.030715 -0.706439 0"/>
                <geom type="capsule" size="0.027 0.105628" pos="0.275 -0.0115 0" quat="0.707107 0.076985 -0.702904 0"/>
                <geom name="right-shin" type="capsule" size="0.025 0.240933" pos="0.19488 0.0225 0" quat="0.707107 -0.066035 -0.704017 0"/>
                <body name="right-tarsus" pos="0.43476 0.02 0" quat="0.87462 0 0 0.48481">
                  <inertial pos="0.11046 -0.03058 0.00131" quat="0.032995 0.708135 0.020444 0.705009" mass="0.782" diaginertia="0.013675 0.013599 0.000388"/>
                  <joint name="right-tarsus" type="hinge" range="0.872665 2.96706" ref="1.012290966" damping="0.1"/>
                  <geom type="capsule" size="0.028 0.110102" pos="0.12 -0.035295 0.00046" quat="0.708582 -0.030154 -0.704984 0"/>
                  <geom type="capsule" size="0.033 0.08533" pos="0.124 -0.055 0.00046" quat="0.70901 0.123967 -0.694217 0"/>
                  <geom name="right-tarsus" type="capsule" size="0.02 0.111" pos="0.319 -0.04 0" quat="0.707107 0 -0.707107 0"/>
                  <body name="right-heel-spring" pos="-0.01269 -0.03059 -0.00092" quat="0.209355 -0.010861 0.037556 0.977058">
                    <inertial pos="0.081 0.0022 0" quat="0.509145 0.509194 0.492425 0.488888" mass="0.126" diaginertia="0.000223 0.000201 2.9e-05"/>
                    <joint name="right-heel-spring" type="hinge" stiffness="1250" springref="0" damping="0"/>
                  </body>
                  <body name="right-foot-crank" pos="0.058 -0.034 -0.02275">
                    <inertial pos="0.00493 2e-05 0.00215" quat="0.000198 0.743948 0.000326 0.668237" mass="0.1261" diaginertia="6.4e-05 5e-05 2.7e-05"/>
                    <joint name="right-foot-crank" type="hinge" range="-2.443461 -0.523599" damping="1"/>
                    <body name="right-plantar-rod" pos="0.055 0 0.00791">
                      <inertial pos="0.17792 0 0" quat="-5e-06 0.707108 5e-06 0.707105" mass="0.1186" diaginertia="0.001775 0.001774 3e-06"/>
                      <joint name="right-plantar-rod" type="hinge" damping="0"/>
                    </body>
                  </body>
                  <body name="right-foot" pos="0.408 -0.04 0">
                    <inertial pos="0.00474 0.02748 0.00014" quat="0.270091 0.647921 -0.279268 0.655178" mass="0.1498" diaginertia="0.000333 0.000289 5.3e-05"/>
                    <joint name="right-foot" type="hinge" range="-2.443461 -0.523599" damping="1" armature="0.01225"/>
                    <geom name="right-foot" class="foot" pos="0.008463 0.041199 0" quat="0.707107 -0.45452 -0.541675 0"/>
                    <site name="right-foot-mid" pos="0.008463 0.041199 0"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- Stiffer than MuJoCo's default contact (20 ms, 0.9..0.95): the stance feet creep ~5x less. -->
    <pair name="left-foot-floor" geom1="left-foot" geom2="floor" solref="0.005 1" solimp="0.95 0.99 0.001"/>
    <pair name="right-foot-floor" geom1="right-foot" geom2="floor" solref="0.005 1" solimp="0.95 0.99 0.001"/>
    <pair name="feet" geom1="left-foot" geom2="right-foot" condim="1" solref="0.005 1" solimp="0.95 0.99 0.001"/>
    <pair name="left-foot-right-tarsus" geom1="left-foot" geom2="right-tarsus" condim="1" solref="0.005 1" solimp="0.95 0.99 0.001"/>
    <pair name="right-foot-left-tarsus" geom1="right-foot" geom2="left-tarsus" condim="1" solref="0.005 1" solimp="0.95 0.99 0.001"/>
    <pair name="tarsi" geom1="left-tarsus" geom2="right-tarsus" condim="1" solref="0.005 1" solimp="0.95 0.99 0.001"/>
    <pair name="shins" geom1="left-shin" geom2="right-shin" condim="1" solref="0.005 1" solimp="0.95 0.99 0.001"/>
  </contact>

  <!-- Loop closures: two per leg (achilles rod to heel spring, plantar rod to foot). -->
  <equality>
    <connect name="left-achilles" body1="left-achilles-rod" body2="left-heel-spring" anchor="0.5012 0 0"/>
    <connect name="left-plantar" body1="left-plantar-rod" body2="left-foot" anchor="0.35012 0 0"/>
    <connect name="right-achilles" body1="right-achilles-rod" body2="right-heel-spring" anchor="0.5012 0 0"/>
    <connect name="right-plantar" body1="right-plantar-rod" body2="right-foot" anchor="0.35012 0 0"/>
  </equality>

  <!-- ctrl = motor torque (N*m); joint torque = gear * ctrl. -->
  <actuator>
    <motor name="left-hip-roll" joint="left-hip-roll" gear="25" ctrlrange="-4.5 4.5"/>
    <motor name="left-hip-yaw" joint="left-hip-yaw" gear="25" ctrlrange="-4.5 4.5"/>
    <motor name="left-hip-pitch" joint="left-hip-pitch" gear="16" ctrlrange="-12.2 12.2"/>
    <motor name="left-knee" joint="left-knee" gear="16" ctrlrange="-12.2 12.2"/>
    <motor name="left-foot" joint="left-foot" gear="50" ctrlrange="-0.9 0.9"/>
    <motor name="right-hip-roll" joint="right-hip-roll" gear="25" ctrlrange="-4.5 4.5"/>
    <motor name="right-hip-yaw" joint="right-hip-yaw" gear="25" ctrlrange="-4.5 4.5"/>
    <motor name="right-hip-pitch" joint="right-hip-pitch" gear="16" ctrlrange="-12.2 12.2"/>
    <motor name="right-knee" joint="right-knee" gear="16" ctrlrange="-12.2 12.2"/>
    <motor name="right-foot" joint="right-foot" gear="50" ctrlrange="-0.9 0.9"/>
  </actuator>

  <sensor>
    <framelinvel name="left-foot-vel" objtype="site" objname="left-foot-mid"/>
    <framelinvel name="right-foot-vel" objtype="site" objname="right-foot-mid"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 1.00593 1 0 0 0 0.0045 0 0.497301 0.97861 -0.01641 0.017777 -0.204298 -1.1997 0 1.42671 -2e-06 -1.52439 1.50645 -1.59681 -0.0045 0 0.497301 0.97874 0.003869 -0.015157 -0.204509 -1.1997 0 1.42671 0 -1.52439 1.50645 -1.59681"/>
  </keyframe>
</mujoco>
