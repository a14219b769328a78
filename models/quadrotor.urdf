<?xml version="1.0"?>
<!-- Planar-flight quadrotor for blind_planner's simulator: one rigid body, "+" configuration.
     Mass 1.0 kg; arm length 0.2 m (centre to rotor axis); rotors 0.1 m radius.
     Inertia: hub (0.5 kg, 0.12 x 0.12 x 0.05 m box) plus four 0.125 kg rotor/motor point masses at
     0.2 m, i.e. Ixx = Iyy = 0.5(0.12^2 + 0.05^2)/12 + 2 * 0.125 * 0.2^2 = 0.0107 kg m^2,
     Izz = 0.5(2 * 0.12^2)/12 + 4 * 0.125 * 0.2^2 = 0.0212 kg m^2. -->
<robot name="blind_planner_quadrotor">
  <material name="hub"><color rgba="0.15 0.15 0.18 1"/></material>
  <material name="arm"><color rgba="0.55 0.55 0.6 1"/></material>
  <material name="front"><color rgba="0.85 0.2 0.15 0.8"/></material>
  <material name="rotor"><color rgba="0.2 0.45 0.85 0.8"/></material>
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0107" ixy="0" ixz="0" iyy="0.0107" iyz="0" izz="0.0212"/>
    </inertial>
    <visual>
      <geometry><box size="0.12 0.12 0.05"/></geometry>
      <material name="hub"/>
    </visual>
    <visual>
      <geometry><box size="0.4 0.02 0.02"/></geometry>
      <material name="arm"/>
    </visual>
    <visual>
      <geometry><box size="0.02 0.4 0.02"/></geometry>
      <material name="arm"/>
    </visual>
    <visual>
      <origin xyz="0.2 0 0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.1" length="0.005"/></geometry>
      <material name="front"/>
    </visual>
    <visual>
      <origin xyz="-0.2 0 0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.1" length="0.005"/></geometry>
      <material name="rotor"/>
    </visual>
    <visual>
      <origin xyz="0 0.2 0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.1" length="0.005"/></geometry>
      <material name="rotor"/>
    </visual>
    <visual>
      <origin xyz="0 -0.2 0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.1" length="0.005"/></geometry>
      <material name="rotor"/>
    </visual>
    <collision>
      <geometry><box size="0.6 0.6 0.06"/></geometry>
    </collision>
  </link>
</robot>
