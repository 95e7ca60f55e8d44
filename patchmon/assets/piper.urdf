<?xml version="1.0" encoding="utf-8"?>
<!--
  patchmon's own AgileX Piper description: 6 revolute arm joints + 2 prismatic gripper fingers.

  Kinematics (joint origins, axes, limits) are AgileX's published numbers: the joint chain of
  piper_ros `piper_description` (the same numbers the piper-planner wheel ships as
  assets/piper_kinematics.urdf, MIT licence, commit ac41fcbc), which agree with piper_sdk's DH
  forward kinematics (C_PiperForwardKinematics, dh_is_offset=1) to better than 0.2 mm; the gripper
  finger joints follow piper_description's joint7/joint8 (origin 0 0 0.1358 on link6, 35 mm travel
  each). Arm link masses and inertias are AgileX's. Everything visual/collision is ours: primitive
  shapes (cylinders, boxes) sized to the real arm's envelope, since no Piper meshes are available
  offline. The sim turns long link cylinders into capsules of the same radius and axis.

  Frames: base_link at the arm's mounting point on the table, x forward, z up. `tcp` is the
  grasp point between the fingers (joint7's origin); `wrist_cam_mount` is where the wrist camera
  sits on the gripper housing.
-->
<robot name="piper">
  <link name="base_link">
    <inertial>
      <origin xyz="-0.00473641 0.0000256829 0.0414515" rpy="0 0 0"/>
      <mass value="1.02"/>
      <inertia ixx="0.00267433" ixy="-0.00000073" ixz="-0.00017389" iyy="0.00282612" iyz="0.0000004" izz="0.00089624"/>
    </inertial>
    <visual name="base_body">
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.10"/></geometry>
      <material name="piper_dark"><color rgba="0.16 0.16 0.18 1"/></material>
    </visual>
    <collision name="base_body">
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.10"/></geometry>
    </collision>
  </link>

  <joint name="joint1" type="revolute">
    <origin xyz="0 0 0.123" rpy="0 0 0"/>
    <parent link="base_link"/>
    <child link="link1"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.618" upper="2.168" effort="100" velocity="5"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0.000121505 0.000104632 -0.00438597" rpy="0 0 0"/>
      <mass value="0.71"/>
      <inertia ixx="0.00048916" ixy="-0.00000036" ixz="-0.00000224" iyy="0.00040472" iyz="-0.00000242" izz="0.00043982"/>
    </inertial>
    <visual name="shoulder_yaw">
      <origin xyz="0 0 -0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.05"/></geometry>
      <material name="piper_light"><color rgba="0.82 0.84 0.90 1"/></material>
    </visual>
    <collision name="shoulder_yaw">
      <origin xyz="0 0 -0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.05"/></geometry>
    </collision>
  </link>

  <joint name="joint2" type="revolute">
    <origin xyz="0 0 0" rpy="1.5708 -0.1359 -3.1416"/>
    <parent link="link1"/>
    <child link="link2"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="3.14" effort="100" velocity="5"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.198666 -0.0109269 0.00142122" rpy="0 0 0"/>
      <mass value="1.17"/>
      <inertia ixx="0.00116918" ixy="-0.00180037" ixz="0.00025146" iyy="0.06785384" iyz="-0.00000455" izz="0.06774489"/>
    </inertial>
    <visual name="shoulder_pitch">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.09"/></geometry>
      <material name="piper_dark"><color rgba="0.16 0.16 0.18 1"/></material>
    </visual>
    <collision name="shoulder_pitch">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.09"/></geometry>
    </collision>
    <visual name="upper_arm">
      <origin xyz="0.1425 0 0" rpy="0 1.5708 0"/>
      <geometry><cylinder radius="0.032" length="0.285"/></geometry>
      <material name="piper_light"><color rgba="0.82 0.84 0.90 1"/></material>
    </visual>
    <collision name="upper_arm">
      <origin xyz="0.1425 0 0" rpy="0 1.5708 0"/>
      <geometry><cylinder radius="0.032" length="0.285"/></geometry>
    </collision>
  </link>

  <joint name="joint3" type="revolute">
    <origin xyz="0.28503 0 0" rpy="0 0 -1.7939"/>
    <parent link="link2"/>
    <child link="link3"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967" upper="0" effort="100" velocity="5"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="-0.0202738 -0.133915 -0.000458683" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.01361711" ixy="0.00165794" ixz="-0.00000048" iyy="0.00045024" iyz="-0.00000045" izz="0.01380322"/>
    </inertial>
    <visual name="elbow">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.038" length="0.08"/></geometry>
      <material name="piper_dark"><color rgba="0.16 0.16 0.18 1"/></material>
    </visual>
    <collision name="elbow">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.038" length="0.08"/></geometry>
    </collision>
    <!-- forearm: from the elbow to joint4 at (-0.021984, -0.25075, 0); axis tilted 5.0 deg off -y -->
    <visual name="forearm">
      <origin xyz="-0.010992 -0.125375 0" rpy="1.5708 0 -0.0874"/>
      <geometry><cylinder radius="0.028" length="0.2517"/></geometry>
      <material name="piper_light"><color rgba="0.82 0.84 0.90 1"/></material>
    </visual>
    <collision name="forearm">
      <origin xyz="-0.010992 -0.125375 0" rpy="1.5708 0 -0.0874"/>
      <geometry><cylinder radius="0.028" length="0.2517"/></geometry>
    </collision>
  </link>

  <joint name="joint4" type="revolute">
    <origin xyz="-0.021984 -0.25075 0" rpy="1.5708 0 0"/>
    <parent link="link3"/>
    <child link="link4"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.745" upper="1.745" effort="100" velocity="5"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="-0.0000966636 0.000876064 -0.00496881" rpy="0 0 0"/>
      <mass value="0.38"/>
      <inertia ixx="0.00018501" ixy="0.00000054" ixz="0.00000120" iyy="0.00018965" iyz="-0.00000841" izz="0.00015484"/>
    </inertial>
    <visual name="wrist_roll">
      <origin xyz="0 0 -0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.032" length="0.05"/></geometry>
      <material name="piper_dark"><color rgba="0.16 0.16 0.18 1"/></material>
    </visual>
    <collision name="wrist_roll">
      <origin xyz="0 0 -0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.032" length="0.05"/></geometry>
    </collision>
  </link>

  <joint name="joint5" type="revolute">
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/>
    <parent link="link4"/>
    <child link="link5"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.22" upper="1.22" effort="100" velocity="5"/>
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="-0.0000410554 -0.0566487 -0.00372058" rpy="0 0 0"/>
      <mass value="0.383"/>
      <inertia ixx="0.00166169" ixy="0.00000006" ixz="-0.00000007" iyy="0.00018510" iyz="0.00001026" izz="0.00164321"/>
    </inertial>
    <visual name="wrist_pitch">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.07"/></geometry>
      <material name="piper_light"><color rgba="0.82 0.84 0.90 1"/></material>
    </visual>
    <collision name="wrist_pitch">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.07"/></geometry>
    </collision>
    <visual name="wrist_link">
      <origin xyz="0 -0.05 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.026" length="0.06"/></geometry>
      <material name="piper_light"><color rgba="0.82 0.84 0.90 1"/></material>
    </visual>
    <collision name="wrist_link">
      <origin xyz="0 -0.05 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.026" length="0.06"/></geometry>
    </collision>
  </link>

  <joint name="joint6" type="revolute">
    <origin xyz="0.000088259 -0.091 0" rpy="1.5708 0 0"/>
    <parent link="link5"/>
    <child link="link6"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0944" upper="2.0944" effort="100" velocity="3"/>
  </joint>
  <!-- link6: flange plus the gripper housing (fingers slide along this link's y axis) -->
  <link name="link6">
    <inertial>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <mass value="0.35"/>
      <inertia ixx="0.00030" ixy="0" ixz="0" iyy="0.00025" iyz="0" izz="0.00030"/>
    </inertial>
    <visual name="flange">
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.02"/></geometry>
      <material name="piper_dark"><color rgba="0.16 0.16 0.18 1"/></material>
    </visual>
    <collision name="flange">
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.02"/></geometry>
    </collision>
    <visual name="gripper_housing">
      <origin xyz="0 0 0.062" rpy="0 0 0"/>
      <geometry><box size="0.05 0.10 0.084"/></geometry>
      <material name="piper_dark"><color rgba="0.16 0.16 0.18 1"/></material>
    </visual>
    <collision name="gripper_housing">
      <origin xyz="0 0 0.062" rpy="0 0 0"/>
      <geometry><box size="0.05 0.10 0.084"/></geometry>
    </collision>
  </link>

  <joint name="joint7" type="prismatic">
    <origin xyz="0 0 0.1358" rpy="1.5708 0 0"/>
    <parent link="link6"/>
    <child link="link7"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="0.035" effort="10" velocity="1"/>
  </joint>
  <link name="link7">
    <inertial>
      <origin xyz="0 0 0.004" rpy="0 0 0"/>
      <mass value="0.025"/>
      <inertia ixx="0.00001" ixy="0" ixz="0" iyy="0.00001" iyz="0" izz="0.00001"/>
    </inertial>
    <!-- finger: inner face on the joint plane when closed; spans 30 mm behind to 35 mm beyond the tcp -->
    <visual name="finger">
      <origin xyz="0 0.0025 0.004" rpy="0 0 0"/>
      <geometry><box size="0.02 0.065 0.008"/></geometry>
      <material name="piper_finger"><color rgba="0.30 0.30 0.32 1"/></material>
    </visual>
    <collision name="finger">
      <origin xyz="0 0.0025 0.004" rpy="0 0 0"/>
      <geometry><box size="0.02 0.065 0.008"/></geometry>
    </collision>
  </link>

  <joint name="joint8" type="prismatic">
    <origin xyz="0 0 0.1358" rpy="1.5708 0 -3.1416"/>
    <parent link="link6"/>
    <child link="link8"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.035" upper="0" effort="10" velocity="1"/>
  </joint>
  <link name="link8">
    <inertial>
      <origin xyz="0 0 0.004" rpy="0 0 0"/>
      <mass value="0.025"/>
      <inertia ixx="0.00001" ixy="0" ixz="0" iyy="0.00001" iyz="0" izz="0.00001"/>
    </inertial>
    <visual name="finger">
      <origin xyz="0 0.0025 0.004" rpy="0 0 0"/>
      <geometry><box size="0.02 0.065 0.008"/></geometry>
      <material name="piper_finger"><color rgba="0.30 0.30 0.32 1"/></material>
    </visual>
    <collision name="finger">
      <origin xyz="0 0.0025 0.004" rpy="0 0 0"/>
      <geometry><box size="0.02 0.065 0.008"/></geometry>
    </collision>
  </link>

  <joint name="tcp_joint" type="fixed">
    <origin xyz="0 0 0.1358" rpy="0 0 0"/>
    <parent link="link6"/>
    <child link="tcp"/>
  </joint>
  <link name="tcp"/>

  <joint name="wrist_cam_joint" type="fixed">
    <origin xyz="-0.045 0 0.105" rpy="0 0 0"/>
    <parent link="link6"/>
    <child link="wrist_cam_mount"/>
  </joint>
  <link name="wrist_cam_mount"/>
</robot>
