<?xml version="1.0"?>
<!--
  finger3r: a planar three-revolute-joint finger (featloc bundled robot).

  Kinematics
    * Base link `base` is the root (fixed at the world origin).
    * joint1, joint2, joint3 are revolute with axis (0 -1 0), i.e. along the world y axis, so the
      finger moves in the world x-z plane (gravity is along -z).
      Sign convention: a positive joint angle rotates the distal links counter-clockwise in the
      x-z plane drawn with x to the right and z up (seen from -y). A link pointing down (-z)
      therefore swings towards +x (forward) for a positive angle.
    * Zero pose: all links straight along -z (finger pointing down), tip at (0, 0, -0.12).
    * Link lengths 0.05, 0.04, 0.03 m (total reach 0.12 m); a fixed joint `tip_joint` puts the
      frame/link `tip` at the distal end of link3.

  Dynamics (estimates for a human-finger-sized robot finger)
    * masses 0.03, 0.02, 0.01 kg; COM at the middle of each link;
    * inertias of solid cylinders of radius 8 mm about the COM:
        axial   = m r^2 / 2
        transv. = m (3 r^2 + L^2) / 12
  Visuals are simple primitives with colours; no collision geometry.
-->
<robot name="finger3r">
  <material name="finger_base_grey">
    <color rgba="0.35 0.35 0.38 1.0"/>
  </material>
  <material name="finger_link_blue">
    <color rgba="0.20 0.45 0.80 1.0"/>
  </material>
  <material name="finger_link_orange">
    <color rgba="0.90 0.55 0.15 1.0"/>
  </material>
  <material name="finger_tip_red">
    <color rgba="0.85 0.15 0.15 1.0"/>
  </material>

  <link name="base">
    <visual>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry>
        <box size="0.03 0.03 0.02"/>
      </geometry>
      <material name="finger_base_grey"/>
    </visual>
  </link>

  <link name="link1">
    <inertial>
      <origin xyz="0 0 -0.025" rpy="0 0 0"/>
      <mass value="0.03"/>
      <inertia ixx="6.73e-06" ixy="0" ixz="0" iyy="6.73e-06" iyz="0" izz="9.6e-07"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.025" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.008" length="0.05"/>
      </geometry>
      <material name="finger_link_blue"/>
    </visual>
  </link>

  <link name="link2">
    <inertial>
      <origin xyz="0 0 -0.02" rpy="0 0 0"/>
      <mass value="0.02"/>
      <inertia ixx="2.98667e-06" ixy="0" ixz="0" iyy="2.98667e-06" iyz="0" izz="6.4e-07"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.02" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.008" length="0.04"/>
      </geometry>
      <material name="finger_link_orange"/>
    </visual>
  </link>

  <link name="link3">
    <inertial>
      <origin xyz="0 0 -0.015" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="9.1e-07" ixy="0" ixz="0" iyy="9.1e-07" iyz="0" izz="3.2e-07"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.015" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.008" length="0.03"/>
      </geometry>
      <material name="finger_link_blue"/>
    </visual>
  </link>

  <!-- Massless end-effector frame at the distal end of link3. -->
  <link name="tip">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.008"/>
      </geometry>
      <material name="finger_tip_red"/>
    </visual>
  </link>

  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="2.0" velocity="10.0"/>
  </joint>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 -0.05" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="1.0" velocity="10.0"/>
  </joint>

  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 -0.04" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="0.5" velocity="10.0"/>
  </joint>

  <joint name="tip_joint" type="fixed">
    <parent link="link3"/>
    <child link="tip"/>
    <origin xyz="0 0 -0.03" rpy="0 0 0"/>
  </joint>
</robot>
