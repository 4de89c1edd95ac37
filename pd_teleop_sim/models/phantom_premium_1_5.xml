<!--
  PHANTOM Premium 1.5 (6DOF): the LOCAL device of pd_teleop, robot only.
  Include it from a scene (scene_local.xml) with <include file="phantom_premium_1_5.xml"/>;
  it also compiles on its own.

  Twin of urdf/phantom_premium_1_5.urdf: every URDF link is a body here with the same frame
  (body frame = child-link frame of the URDF joint; base_link is a static body at the world
  origin), every URDF joint is a hinge joint and a motor actuator of the same name, and the
  URDF's fixed links `ee` and `stylus_tip` are sites on body `stylus`.
  test/test_models.py checks masses, inertias, frames, limits, friction, damping, actuator
  ranges, site poses and gravity torques against the URDF (via Pinocchio).
  Conventions (docs/models.md): world z up, x toward the user (= HD device +z),
  y = HD device +x; origin = the wrist point at the home pose. The elbow angle is RELATIVE:
  q3_mjcf = q3_device - q2_device (pd_teleop_sim/models.py: device_to_urdf / urdf_to_device).

  "Table I" = Table I of the paper ("Control of Bilateral Teleoperators in the Operational Space without Velocity Measurements"); other sources are named next to
  each number, or the number is marked as an estimate.
  Lengths: l1 = l2 = 0.21 m, l3 = 0.1 m (Table I, local robot).
-->
<mujoco model="phantom_premium_1_5">
  <!-- Angles in radians. Masses and inertias come from the <inertial> elements only: the
       capsules are visual and never contribute mass. -->
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>

  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"/>

  <default>
    <default class="phantom">
      <joint type="hinge" limited="true"/>
      <!-- Visual only: no contacts, no mass (inertiafromgeom="false" anyway). -->
      <geom type="capsule" contype="0" conaffinity="0" group="2" density="0" material="phantom_grey"/>
      <site type="sphere" size="0.003" group="3" rgba="1 0.5 0 1"/>
      <motor gear="1" ctrllimited="true" forcelimited="true"/>
      <!-- Joints 1-3 (cable-capstan drives).
           damping: 0.01 N.m.s/rad, estimate.
           frictionloss: 0.0084 N.m = Premium 1.5 backdrive friction 0.04 N at the tip (spec)
           x 0.21 m lever.
           armature (reflected rotor inertia) is set per joint below. -->
      <default class="capstan_joint">
        <joint damping="0.01" frictionloss="0.0084"/>
      </default>
      <!-- Gimbal joints 4-6.
           damping: 0.005 N.m.s/rad, estimate: of the order of the sampled-data spring k dt / 2
           of the controller (k ~ 20 N.m/rad, dt = 1 ms -> 0.01 N.m.s/rad) so that the light
           gimbal is not destabilised by the 1 kHz discrete-time P action (docs/models.md).
           frictionloss: 0.0005 N.m, estimate.
           armature: 1.0e-5 kg.m^2, estimate (small gimbal motors). -->
      <default class="gimbal_joint">
        <joint damping="0.005" frictionloss="0.0005" armature="1.0e-5"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="phantom_grey" rgba="0.55 0.55 0.58 1"/>
    <material name="phantom_dark" rgba="0.15 0.15 0.17 1"/>
    <material name="phantom_blue" rgba="0.25 0.40 0.75 1"/>
  </asset>

  <worldbody>
    <!-- base_link = the world frame (static). -->
    <body name="base_link" childclass="phantom">
      <!-- Visual: base column under the waist axis, from the table top (z = -0.30 m, estimate)
           to the bottom of the turret (z = 0.185 m). -->
      <geom name="base_column" type="cylinder" pos="-0.21 0 -0.0575" size="0.04 0.2425" material="phantom_dark"/>

      <!-- (-l1, 0, l2): the shoulder lies l1 behind and l2 above the home wrist point. -->
      <body name="turret" pos="-0.21 0 0.21">
        <!-- 0.05 kg, estimate; COM on the waist axis; solid cylinder r = 0.03 m, h = 0.05 m:
             Ixx = Iyy = m (3 r^2 + h^2) / 12, Izz = m r^2 / 2. -->
        <inertial pos="0 0 0" mass="0.05" diaginertia="2.166667e-05 2.166667e-05 2.25e-05"/>
        <!-- range: +-1.0 rad, estimate from the 381 mm workspace width.
             armature: RE25 rotor 10.8 g.cm^2 x capstan ratio 13.3^2 = 1.08e-6 x 176.89. -->
        <joint name="waist" class="capstan_joint" axis="0 0 -1" range="-1.0 1.0" armature="1.910412e-04"/>
        <geom name="turret_visual" type="cylinder" size="0.03 0.025"/>

        <body name="upper_arm">
          <!-- m1 = 0.0056 kg, COM at (lc1, 0, 0), lc1 = 0.105 m (Table I). Rod of length
               l1 = 0.21 m along x: Iyy = Izz = m l1^2 / 12, Ixx = m (0.005 m)^2 / 2. -->
          <inertial pos="0.105 0 0" mass="0.0056" diaginertia="7.0e-08 2.058e-05 2.058e-05"/>
          <!-- range: [-0.6, 1.2] rad, estimate.
               armature: RE25 rotor 10.8 g.cm^2 x capstan ratio 11.2^2 = 1.08e-6 x 125.44. -->
          <joint name="shoulder" class="capstan_joint" axis="0 -1 0" range="-0.6 1.2" armature="1.354752e-04"/>
          <geom name="upper_arm_visual" fromto="0 0 0 0.21 0 0" size="0.006"/>

          <!-- Elbow at (l1, 0, 0). RELATIVE angle q3_mjcf = q3_device - q2_device. -->
          <body name="forearm" pos="0.21 0 0">
            <!-- m2 = 0.005 kg, COM at (0, 0, -lc2), lc2 = 0.21 m (Table I). Rod of length
                 l2 = 0.21 m along z: Ixx = Iyy = m l2^2 / 12, Izz = m (0.005 m)^2 / 2. -->
            <inertial pos="0 0 -0.21" mass="0.005" diaginertia="1.8375e-05 1.8375e-05 6.25e-08"/>
            <!-- range: [-65 deg, +55 deg] from the parallelogram limits q2 - q3 <= 65 deg,
                 q3 - q2 <= 55 deg (public PHANTOM driver notes).
                 armature: RE25 rotor 10.8 g.cm^2 x capstan ratio 11.2^2. -->
            <joint name="elbow" class="capstan_joint" axis="0 -1 0" range="-1.134464014 0.959931089" armature="1.354752e-04"/>
            <geom name="forearm_visual" fromto="0 0 0 0 0 -0.21" size="0.005"/>

            <!-- The wrist point (gimbal centre), (0, 0, -l2). -->
            <body name="gimbal_yaw_link" pos="0 0 -0.21">
              <!-- 0.001 kg, estimate; COM at the wrist point; sphere r = 0.01 m: I = 2/5 m r^2. -->
              <inertial pos="0 0 0" mass="0.001" diaginertia="4.0e-08 4.0e-08 4.0e-08"/>
              <!-- range: +-148.5 deg (297 deg range as quoted for the Premium 6DOF gimbal; not
                   checked against a vendor sheet). -->
              <joint name="gimbal_yaw" class="gimbal_joint" axis="0 0 -1" range="-2.591813939 2.591813939"/>
              <geom name="gimbal_yaw_visual" type="sphere" size="0.01" material="phantom_dark"/>

              <body name="gimbal_pitch_link">
                <!-- 0.001 kg, estimate; COM at the wrist point; sphere r = 0.01 m: I = 2/5 m r^2. -->
                <inertial pos="0 0 0" mass="0.001" diaginertia="4.0e-08 4.0e-08 4.0e-08"/>
                <!-- range: +-130 deg (260 deg range as quoted for the Premium 6DOF gimbal; not
                     checked against a vendor sheet). -->
                <joint name="gimbal_pitch" class="gimbal_joint" axis="0 -1 0" range="-2.268928028 2.268928028"/>
                <geom name="gimbal_pitch_visual" fromto="0 -0.015 0 0 0.015 0" size="0.004" material="phantom_dark"/>

                <body name="stylus">
                  <!-- m3 = 0.09 kg, COM at (lc3, 0, 0), lc3 = 0.1 m (Table I): the whole gimbal
                       assembly. Cylinder r = 0.03 m (estimate), L = l3 = 0.1 m along x:
                       Iyy = Izz = m L^2 / 12 + m r^2 / 4, Ixx = m r^2 / 2. -->
                  <inertial pos="0.1 0 0" mass="0.09" diaginertia="4.05e-05 9.525e-05 9.525e-05"/>
                  <!-- range: +-167.5 deg (335 deg range as quoted for the Premium 6DOF gimbal; not
                       checked against a vendor sheet). -->
                  <joint name="gimbal_roll" class="gimbal_joint" axis="1 0 0" range="-2.923426497 2.923426497"/>
                  <geom name="stylus_visual" fromto="0 0 0 0.1 0 0" size="0.006" material="phantom_blue"/>
                  <!-- End-effector frame used by the controller: the wrist point, stylus orientation. -->
                  <site name="ee" pos="0 0 0"/>
                  <!-- Stylus tip (l3, 0, 0), l3 = 0.1 m (Table I). -->
                  <site name="stylus_tip" pos="0.1 0 0"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- Joint torques [N.m]; ctrlrange = forcerange = +-limit, gear 1. -->
  <actuator>
    <!-- 1.72 = Maxon RE25 stall torque 129 mN.m x capstan ratio 13.3 (peak; mahilab/Phantom);
         continuous 0.38 = nominal 28.6 mN.m x 13.3. -->
    <motor name="waist" class="phantom" joint="waist" ctrlrange="-1.72 1.72" forcerange="-1.72 1.72"/>
    <!-- 1.44 = RE25 stall torque 129 mN.m x capstan ratio 11.2 (peak); continuous 0.32. -->
    <motor name="shoulder" class="phantom" joint="shoulder" ctrlrange="-1.44 1.44" forcerange="-1.44 1.44"/>
    <motor name="elbow" class="phantom" joint="elbow" ctrlrange="-1.44 1.44" forcerange="-1.44 1.44"/>
    <!-- 0.188 / 0.188 / 0.048: quoted Premium 1.5 6DOF gimbal torques (CHAI3D spec table gives 0.188). -->
    <motor name="gimbal_yaw" class="phantom" joint="gimbal_yaw" ctrlrange="-0.188 0.188" forcerange="-0.188 0.188"/>
    <motor name="gimbal_pitch" class="phantom" joint="gimbal_pitch" ctrlrange="-0.188 0.188" forcerange="-0.188 0.188"/>
    <motor name="gimbal_roll" class="phantom" joint="gimbal_roll" ctrlrange="-0.048 0.048" forcerange="-0.048 0.048"/>
  </actuator>

  <keyframe>
    <!-- All joint angles zero: `ee` at the world origin with identity orientation. -->
    <key name="home" qpos="0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
