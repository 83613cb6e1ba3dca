<?xml version="1.0"?>
<!-- The arm of Hu, Wang, Chen (2020), Table 1, read as Peter Corke's mdl_puma560 (standard DH,
     Paul twists) with the table's lengths, masses and inertias, Corke's centres of mass, motor
     inertias, gear ratios, friction and joint limits. This file is the single source of truth for
     the arm: the controller loads it with Pinocchio and the FMU build compiles it in.
     Frames: link_i is DH frame i-1 rotated by q_i about its z axis; the fixed joint "flange"
     gives DH frame 6 (tool point = wrist centre, FK(q=0) = (1.1003, -0.1505, 0.645), R = I).
     Inertial origins are DH frame i (rpy = (alpha_i,0,0) from link_i) shifted to the centre of mass.
     Joint <dynamics>: joint-side viscous damping (N m s/rad) = B_motor G^2 and Coulomb friction
     (N m) = Tc_motor |G| from Corke (positive direction). <transmission>: gear ratio G and motor
     inertia Jm (kg m^2, motor side); reflected armature is Jm G^2. Effort limits are the drives peak torques
     (N m), chosen here (the paper gives none) at about twice the static gravity load of
     joint 2 at q=0 (187 N m for this scaled arm); velocity limits are nominal. -->
<robot name="puma560_paper">
  <link name="base_link"/>
  <link name="link_1">
    <inertial>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="0" iyy="0.35" izz="0" ixy="0" iyz="0" ixz="0"/>
    </inertial>
  </link>
  <link name="link_2">
    <inertial>
      <origin xyz="0.7162 0.006 0.2275" rpy="0 0 0"/>
      <mass value="17.4"/>
      <inertia ixx="0.13" iyy="0.524" izz="0.539" ixy="0" iyz="0" ixz="0"/>
    </inertial>
  </link>
  <link name="link_3">
    <inertial>
      <origin xyz="0 0.07 0.1646" rpy="-1.5707963267948966 0 0"/>
      <mass value="4.8"/>
      <inertia ixx="0.066" iyy="0.086" izz="0.0125" ixy="0" iyz="0" ixz="0"/>
    </inertial>
  </link>
  <link name="link_4">
    <inertial>
      <origin xyz="0 0 0.664" rpy="1.5707963267948966 0 0"/>
      <mass value="0.82"/>
      <inertia ixx="0.0018" iyy="0.0013" izz="0.0018" ixy="0" iyz="0" ixz="0"/>
    </inertial>
  </link>
  <link name="link_5">
    <inertial>
      <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
      <mass value="0.34"/>
      <inertia ixx="0.0003" iyy="0.0004" izz="0.0003" ixy="0" iyz="0" ixz="0"/>
    </inertial>
  </link>
  <link name="link_6">
    <inertial>
      <origin xyz="0 0 0.032" rpy="0 0 0"/>
      <mass value="0.09"/>
      <inertia ixx="0.00015" iyy="0.00015" izz="4e-05" ixy="0" iyz="0" ixz="0"/>
    </inertial>
  </link>
  <joint name="joint_1" type="revolute">
    <parent link="base_link"/>
    <child link="link_1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.792526803" upper="2.792526803" effort="300.0" velocity="3.0"/>
    <dynamics damping="5.80182" friction="24.7314"/>
  </joint>
  <joint name="joint_2" type="revolute">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.7853981634" upper="3.926990817" effort="400.0" velocity="3.0"/>
    <dynamics damping="9.49687" friction="13.5847"/>
  </joint>
  <joint name="joint_3" type="revolute">
    <parent link="link_2"/>
    <child link="link_3"/>
    <origin xyz="1.08 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.926990817" upper="0.7853981634" effort="200.0" velocity="3.0"/>
    <dynamics damping="3.98043" friction="7.08923"/>
  </joint>
  <joint name="joint_4" type="revolute">
    <parent link="link_3"/>
    <child link="link_4"/>
    <origin xyz="0.0203 0 0.1505" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.919862177" upper="2.967059728" effort="50.0" velocity="3.0"/>
    <dynamics damping="0.411645" friction="0.851608"/>
  </joint>
  <joint name="joint_5" type="revolute">
    <parent link="link_4"/>
    <child link="link_5"/>
    <origin xyz="0 0 0.645" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.745329252" upper="1.745329252" effort="50.0" velocity="3.0"/>
    <dynamics damping="0.427283" friction="0.666007"/>
  </joint>
  <joint name="joint_6" type="revolute">
    <parent link="link_5"/>
    <child link="link_6"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-4.64257581" upper="4.64257581" effort="50.0" velocity="3.0"/>
    <dynamics damping="0.215823" friction="0.303677"/>
  </joint>
  <link name="tool"/>
  <joint name="flange" type="fixed">
    <parent link="link_6"/>
    <child link="tool"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <transmission name="trans_1">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="joint_1"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="motor_1">
      <mechanicalReduction>-62.6111</mechanicalReduction>
      <motorInertia>0.0002</motorInertia>
    </actuator>
  </transmission>
  <transmission name="trans_2">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="joint_2"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="motor_2">
      <mechanicalReduction>107.815</mechanicalReduction>
      <motorInertia>0.0002</motorInertia>
    </actuator>
  </transmission>
  <transmission name="trans_3">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="joint_3"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="motor_3">
      <mechanicalReduction>-53.7063</mechanicalReduction>
      <motorInertia>0.0002</motorInertia>
    </actuator>
  </transmission>
  <transmission name="trans_4">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="joint_4"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="motor_4">
      <mechanicalReduction>76.0364</mechanicalReduction>
      <motorInertia>3.3e-05</motorInertia>
    </actuator>
  </transmission>
  <transmission name="trans_5">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="joint_5"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="motor_5">
      <mechanicalReduction>71.923</mechanicalReduction>
      <motorInertia>3.3e-05</motorInertia>
    </actuator>
  </transmission>
  <transmission name="trans_6">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="joint_6"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="motor_6">
      <mechanicalReduction>76.686</mechanicalReduction>
      <motorInertia>3.3e-05</motorInertia>
    </actuator>
  </transmission>
</robot>
