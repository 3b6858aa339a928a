<?xml version="1.0"?>
<!--
  ClearField's simulated da Vinci PSM with a straight suction tool, written for ClearField
  from the dVRK's modified-DH table (shared/DVRK.md, core/kinematics.py); simple shapes only.

  Frames. `base` is the DH base frame: origin at the remote centre of motion (RCM); at q = 0
  the shaft points along -z. The DH chain rotates the shaft by Ry(-q1) Rx(-q2) about the
  RCM, so here:
    outer_yaw       revolute about -y of `base` through the RCM     (q1, +-1.588 rad)
    outer_pitch     revolute about -x of `yaw_link` through the RCM (q2, +-0.925 rad)
    outer_insertion prismatic along -z of `pitch_link`              (q3, 0 to 0.24 m)
  The `insertion_link` frame is the tool's mounting point, at d3 = q3 - 0.4318 m from the
  RCM along the shaft (the DH insertion offset); the tool runs 0.4162 m (TOOL_LENGTH_M) on
  to `tool_tip`, so the tip lies L = q3 - 0.4318 + 0.4162 m from the RCM:
    p_tip = L [sin q1 cos q2, -sin q2, -cos q1 cos q2] = core.kinematics.fk_tip(q).
  `tool_tip`'s orientation equals core.kinematics.fk(q)'s (z along the shaft, outwards):
  its fixed joint turns the insertion frame by rpy (pi, 0, -pi/2).

  Visual only: the yaw drive, the pitch housing, the insertion rail and the instrument
  carriage above the RCM. Collision: the shaft alone (a 5 mm cylinder).
  Masses are small plausible figures; the sim drives the joints kinematically.
-->
<robot name="clearfield_psm">
  <material name="arm_grey"><color rgba="0.55 0.57 0.60 1"/></material>
  <material name="carriage_blue"><color rgba="0.20 0.35 0.65 1"/></material>
  <material name="shaft_black"><color rgba="0.08 0.08 0.08 1"/></material>
  <material name="tip_silver"><color rgba="0.80 0.80 0.82 1"/></material>

  <link name="base">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>
    </inertial>
    <visual>  <!-- yaw drive housing, above the RCM on the yaw axis's side -->
      <origin xyz="0 0.16 0.42" rpy="0 0 0"/>
      <geometry><box size="0.10 0.10 0.16"/></geometry>
      <material name="arm_grey"/>
    </visual>
  </link>

  <joint name="outer_yaw" type="revolute">
    <parent link="base"/>
    <child link="yaw_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-1.588" upper="1.588" effort="20" velocity="1.5708"/>
  </joint>

  <link name="yaw_link">
    <inertial>
      <origin xyz="0.08 0.10 0.30" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.0014" ixy="0" ixz="0" iyy="0.0012" iyz="0" izz="0.0007"/>
    </inertial>
    <visual>  <!-- pitch housing -->
      <origin xyz="0.08 0.10 0.30" rpy="0 0 0"/>
      <geometry><box size="0.06 0.08 0.12"/></geometry>
      <material name="arm_grey"/>
    </visual>
  </link>

  <joint name="outer_pitch" type="revolute">
    <parent link="yaw_link"/>
    <child link="pitch_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-0.925" upper="0.925" effort="20" velocity="1.5708"/>
  </joint>

  <link name="pitch_link">
    <inertial>
      <origin xyz="0 0.06 0.315" rpy="0 0 0"/>
      <mass value="0.4"/>
      <inertia ixx="0.003" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.00003"/>
    </inertial>
    <visual>  <!-- insertion rail, parallel to the shaft over the insertion stroke -->
      <origin xyz="0 0.06 0.315" rpy="0 0 0"/>
      <geometry><box size="0.02 0.02 0.30"/></geometry>
      <material name="arm_grey"/>
    </visual>
  </link>

  <joint name="outer_insertion" type="prismatic">
    <parent link="pitch_link"/>
    <child link="insertion_link"/>
    <origin xyz="0 0 0.4318" rpy="0 0 0"/>
    <axis xyz="0 0 -1"/>
    <limit lower="0.0" upper="0.24" effort="50" velocity="0.2"/>
  </joint>

  <link name="insertion_link">
    <inertial>  <!-- carriage and shaft together, centred on the shaft's middle -->
      <origin xyz="0 0 -0.2081" rpy="0 0 0"/>
      <mass value="0.15"/>
      <inertia ixx="0.0022" ixy="0" ixz="0" iyy="0.0022" iyz="0" izz="0.00001"/>
    </inertial>
    <visual>  <!-- instrument carriage (sterile adapter) at the mounting point -->
      <origin xyz="0 0.035 0" rpy="0 0 0"/>
      <geometry><box size="0.04 0.05 0.08"/></geometry>
      <material name="carriage_blue"/>
    </visual>
    <visual>  <!-- the straight suction shaft, mounting point to tip -->
      <origin xyz="0 0 -0.2081" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0025" length="0.4162"/></geometry>
      <material name="shaft_black"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.2081" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0025" length="0.4162"/></geometry>
    </collision>
  </link>

  <joint name="tool_tip_joint" type="fixed">
    <parent link="insertion_link"/>
    <child link="tool_tip"/>
    <origin xyz="0 0 -0.4162" rpy="3.141592653589793 0 -1.5707963267948966"/>
  </joint>

  <link name="tool_tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-8" ixy="0" ixz="0" iyy="1e-8" iyz="0" izz="1e-8"/>
    </inertial>
    <visual>  <!-- the suction opening -->
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0028" length="0.003"/></geometry>
      <material name="tip_silver"/>
    </visual>
  </link>
</robot>
