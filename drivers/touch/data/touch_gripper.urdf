<?xml version="1.0"?>
<!--
  Simulated 3D Systems Touch with a gripper at the tip, first three joints (reflexd.drivers.touch_model).

  Device frame (= the world frame of the simulation): +x right, +y up, +z
  toward the user; origin at the tool tip with the upper arm horizontal and
  the lower arm hanging straight down. Link lengths l1 = 0.134 m,
  l2 = 0.1325 m (touch_kinematics.TouchGeometry).

  The third joint is the SERIAL elbow e = q3 - q2 (PyBullet needs a tree);
  the device reports the absolute q3. touch_model converts (q_dev = T q_serial).

  Mass properties are exactly touch_model.DEFAULT_INERTIA (a test parses this
  file and checks): centres of mass on the link axes, inertia tensors diagonal
  in the link axes, so every inertial rpy is 0. Load with
  URDF_USE_INERTIA_FROM_FILE, or PyBullet recomputes the inertia from the
  collision shapes. Only the tip has a collision shape (a 3 mm ball centred on
  the tool point): the arm links are visual only and never touch the board or
  the obstacles. The tip carries the gripper: touch_model's gripper_mass_kg
  and gripper_inertia_kg_m2 (its visual ball is bigger than its 3 mm
  collision ball, which stays the tool point's). Joint damping and friction
  are 0 (the sim adds friction).
-->
<robot name="touch_gripper">
  <link name="base">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="1e-3" ixy="0" ixz="0" iyy="1e-3" iyz="0" izz="1e-3"/>
    </inertial>
    <visual>
      <origin xyz="0 0.02 -0.134" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.05" length="0.02"/></geometry>
    </visual>
  </link>

  <joint name="yaw" type="revolute">
    <parent link="base"/>
    <child link="turret"/>
    <origin xyz="0 0.1325 -0.134" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.98" upper="0.98" effort="0.2" velocity="10"/>
    <dynamics damping="0" friction="0"/>
  </joint>

  <link name="turret">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="5e-05" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="5e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.05 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.02" length="0.1"/></geometry>
    </visual>
  </link>

  <joint name="shoulder" type="revolute">
    <parent link="turret"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0" upper="1.75" effort="0.35" velocity="10"/>
    <dynamics damping="0" friction="0"/>
  </joint>

  <!-- link axes: a = +z (along the link), b = +y, pitch = x -->
  <link name="upper_arm">
    <inertial>
      <origin xyz="0 0 0.067" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="7.5e-05" ixy="0" ixz="0" iyy="7.5e-05" iyz="0" izz="1e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.067" rpy="0 0 0"/>
      <geometry><cylinder radius="0.006" length="0.134"/></geometry>
    </visual>
  </link>

  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/>
    <child link="lower_arm"/>
    <origin xyz="0 0 0.134" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-0.81" upper="1.25" effort="0.2" velocity="10"/>
    <dynamics damping="0" friction="0"/>
  </joint>

  <!-- link axes: a = -y (elbow to tip), b = +z, pitch = x -->
  <link name="lower_arm">
    <inertial>
      <origin xyz="0 -0.075 0" rpy="0 0 0"/>
      <mass value="0.04"/>
      <inertia ixx="6e-05" ixy="0" ixz="0" iyy="2e-06" iyz="0" izz="6e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.06625 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.005" length="0.1325"/></geometry>
    </visual>
  </link>

  <joint name="tip" type="fixed">
    <parent link="lower_arm"/>
    <child link="tip"/>
    <origin xyz="0 -0.1325 0" rpy="0 0 0"/>
  </joint>

  <link name="tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.03"/>
      <inertia ixx="2.7e-06" ixy="0" ixz="0" iyy="2.7e-06" iyz="0" izz="2.7e-06"/>
    </inertial>
    <visual>
      <geometry><sphere radius="0.015"/></geometry>
    </visual>
    <collision>
      <geometry><sphere radius="0.003"/></geometry>
    </collision>
  </link>
</robot>
