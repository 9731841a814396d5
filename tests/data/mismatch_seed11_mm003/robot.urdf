<?xml version="1.0"?>
<!--
  omni: PHANToM Omni (SensAble; later Geomagic / 3D Systems Touch) haptic arm, featloc bundled robot.

  Kinematics follow Silva, Monteiro, Pires, "Phantom Omni haptic device: kinematic and
  manipulability", CERMA 2009 (upper arm L1 = forearm L2 = 0.13335 m, shoulder axis intersecting
  the waist axis, three intersecting gimbal axes), expressed in a z-up world frame:

    world/base: x forward (towards the user), y to the left, z up; gravity along -z.

    joint     parent     -> child       origin (in parent)        axis
    waist     base       -> turret      (0, 0, 0.1)               (0, 0, 1)   vertical
    shoulder  turret     -> upper_arm   (0, 0, 0)                 (0, -1, 0)  horizontal
    elbow     upper_arm  -> forearm     (L1, 0, 0)                (0, -1, 0)  horizontal
    yaw       forearm    -> yaw_link    (0, 0, -L2) gimbal centre (0, 0, 1)   along the forearm
    pitch     yaw_link   -> pitch_link  (0, 0, 0)                 (0, -1, 0)
    roll      pitch_link -> stylus      (0, 0, 0)                 (1, 0, 0)   along the stylus
    tip_joint stylus     -> tip         (0.03, 0, 0)  fixed

  * The 0.1 m waist height is a nominal base offset (the real device's shoulder is roughly
    0.1 m above its base plate); there is no shoulder offset above the waist (as in Silva 2009).
  * Zero pose (all joints 0): upper arm horizontal along +x, forearm vertical pointing down (-z),
    stylus horizontal along +x: this is Silva's theta = 0 configuration. Gimbal centre at
    (L1, 0, 0.1 - L2) = (0.13335, 0, -0.03335); tip at (0.16335, 0, -0.03335).
  * Sign convention (same as Silva 2009 for shoulder/elbow): positive shoulder lifts the upper
    arm, positive elbow swings the forearm forward (+x); both are counter-clockwise in the x-z
    plane drawn with x right and z up (seen from -y). Positive waist / yaw rotate +x towards +y.
    Positive pitch lifts the stylus tip (+x towards +z).
  * With waist = yaw = pitch = roll = 0 every remaining axis is along y, so shoulder and elbow move
    the tip in the world x-z plane (y = 0).
  * `tip` is 0.03 m past the gimbal centre along the stylus axis (featloc's choice; the real pen
    tip is further out and a user-specific contact point can be set with another frame).

  Parallel actuation: on the real Omni the elbow is driven through a parallelogram, so its encoder
  reports the forearm angle relative to the base (Silva's theta3, absolute), whereas this model's
  `elbow` joint is serial/relative: q_elbow = theta3 - theta2. Use
  featloc.robot.load_robot("omni", measured_relative_to={"elbow": "shoulder"}) to map recorded
  angles to model angles.

  Joint limits are approximate device ranges (elbow limit is on the relative angle) and are not
  enforced by featloc's kinematics.

  Inertial parameters are ESTIMATES (aluminium arm tubes, plastic stylus), not measured:
    turret     0.20 kg   solid cylinder r 35 mm, h 60 mm, axis z, COM on the waist axis
    upper_arm  0.040 kg  rod r 8 mm, L = L1, COM at L1/2
    forearm    0.050 kg  rod r 8 mm, L = L2, COM at L2/2 (parallelogram drive link lumped in)
    yaw_link   0.020 kg  gimbal bracket as rod r 6 mm, L 50 mm across y, COM at gimbal centre
    pitch_link 0.010 kg  axle as cylinder r 10 mm, L 20 mm along y, COM at gimbal centre
    stylus     0.030 kg  pen as rod r 6 mm, L 0.12 m along x from -0.09 to +0.03, COM at x = -0.03
    base       1.0 kg    box 0.16 x 0.17 x 0.08 m (fixed, irrelevant for the dynamics)
  Cylinder/rod inertias: axial m r^2/2, transverse m (3 r^2 + L^2)/12; box: m (b^2 + c^2)/12.
  Visuals are simple primitives with colours; no collision geometry.
-->
<robot name="omni">
  <material name="omni_base_grey">
    <color rgba="0.30 0.30 0.33 1.0"/>
  </material>
  <material name="omni_metal">
    <color rgba="0.70 0.72 0.75 1.0"/>
  </material>
  <material name="omni_blue">
    <color rgba="0.15 0.35 0.75 1.0"/>
  </material>
  <material name="omni_dark">
    <color rgba="0.15 0.15 0.15 1.0"/>
  </material>
  <material name="omni_tip_red">
    <color rgba="0.85 0.15 0.15 1.0"/>
  </material>

  <link name="base">
    <inertial>
      <origin xyz="-0.02 0 0.04" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.00294167" ixy="0" ixz="0" iyy="0.00266667" iyz="0" izz="0.00454167"/>
    </inertial>
    <visual>
      <origin xyz="-0.02 0 0.04" rpy="0 0 0"/>
      <geometry>
        <box size="0.16 0.17 0.08"/>
      </geometry>
      <material name="omni_base_grey"/>
    </visual>
  </link>

  <link name="turret">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.20"/>
      <inertia ixx="0.00012125" ixy="0" ixz="0" iyy="0.00012125" iyz="0" izz="0.0001225"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.035" length="0.06"/>
      </geometry>
      <material name="omni_blue"/>
    </visual>
  </link>

  <link name="upper_arm">
    <inertial>
      <origin xyz="0.066675 0 0" rpy="0 0 0"/>
      <mass value="0.040"/>
      <inertia ixx="1.28e-06" ixy="0" ixz="0" iyy="5.99141e-05" iyz="0" izz="5.99141e-05"/>
    </inertial>
    <visual>
      <origin xyz="0.066675 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry>
        <cylinder radius="0.008" length="0.13335"/>
      </geometry>
      <material name="omni_metal"/>
    </visual>
  </link>

  <link name="forearm">
    <inertial>
      <origin xyz="0 0 -0.066675" rpy="0 0 0"/>
      <mass value="0.050"/>
      <inertia ixx="7.48926e-05" ixy="0" ixz="0" iyy="7.48926e-05" iyz="0" izz="1.6e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.066675" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.008" length="0.13335"/>
      </geometry>
      <material name="omni_metal"/>
    </visual>
  </link>

  <link name="yaw_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.020"/>
      <inertia ixx="4.34667e-06" ixy="0" ixz="0" iyy="3.6e-07" iyz="0" izz="4.34667e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.006" length="0.05"/>
      </geometry>
      <material name="omni_dark"/>
    </visual>
  </link>

  <link name="pitch_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.010"/>
      <inertia ixx="5.83333e-07" ixy="0" ixz="0" iyy="5e-07" iyz="0" izz="5.83333e-07"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.01" length="0.02"/>
      </geometry>
      <material name="omni_dark"/>
    </visual>
  </link>

  <link name="stylus">
    <inertial>
      <origin xyz="-0.03 0 0" rpy="0 0 0"/>
      <mass value="0.030"/>
      <inertia ixx="5.4e-07" ixy="0" ixz="0" iyy="3.627e-05" iyz="0" izz="3.627e-05"/>
    </inertial>
    <visual>
      <origin xyz="-0.03 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry>
        <cylinder radius="0.006" length="0.12"/>
      </geometry>
      <material name="omni_blue"/>
    </visual>
  </link>

  <!-- Massless end-effector frame 0.03 m past the gimbal centre along the stylus. -->
  <link name="tip">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.004"/>
      </geometry>
      <material name="omni_tip_red"/>
    </visual>
  </link>

  <joint name="waist" type="revolute">
    <parent link="base"/>
    <child link="turret"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.05" upper="1.05" effort="0.5" velocity="10.0"/>
  </joint>

  <joint name="shoulder" type="revolute">
    <parent link="turret"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.5" upper="1.9" effort="0.5" velocity="10.0"/>
  </joint>

  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0.13335 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.8" upper="1.6" effort="0.5" velocity="10.0"/>
  </joint>

  <joint name="yaw" type="revolute">
    <parent link="forearm"/>
    <child link="yaw_link"/>
    <origin xyz="0 0 -0.13335" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.6" upper="2.6" effort="0.1" velocity="20.0"/>
  </joint>

  <joint name="pitch" type="revolute">
    <parent link="yaw_link"/>
    <child link="pitch_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-1.75" upper="1.75" effort="0.1" velocity="20.0"/>
  </joint>

  <joint name="roll" type="revolute">
    <parent link="pitch_link"/>
    <child link="stylus"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-2.6" upper="2.6" effort="0.1" velocity="20.0"/>
  </joint>

  <joint name="tip_joint" type="fixed">
    <parent link="stylus"/>
    <child link="tip"/>
    <origin xyz="0.03 0 0" rpy="0 0 0"/>
  </joint>
</robot>
