<?xml version="1.0" encoding="utf-8"?>
<!--
  spinesweep's description of a UFACTORY xArm 6 carrying a Robotiq FT300 force/torque sensor, a probe
  holder and an ultrasound probe.

  Arm: joint origins, axes and limits as in the vendor's xArm ROS description (BSD-3-Clause, UFACTORY);
  inertial parameters are the vendor's current set (mass kg; COM m; inertia kg m^2 about the COM, in
  the link frame). Efforts: 50, 50, 32, 32, 32, 20 N m; velocity limit 3.14 rad/s.

  Tool (fixed links after the flange, all along the flange axis z of link6):
    ft300         Robotiq FT300: 0.300 kg, 37.5 mm thick, COM 17 mm from the flange.
    ft_sensor     the FT300 measuring frame, on its tool-side face (z = 37.5 mm), flange-aligned.
    probe_holder  aluminium clamp between sensor and probe: 0.120 kg, 40 mm long.
    probe         the ultrasound probe, 0.200 kg, 100 mm long; the frame `probe` sits at the centre of
                  the probe face with the probe axes of METHOD.md: x across the spine (image width),
                  y along the spine (sweep direction), z out of the probe face into the back.
  Tool figures are configuration: edit them here, not in code.
-->
<robot name="xarm6_ultrasound">
  <link name="link_base">
    <inertial>
      <origin xyz="0 0 0.09103" rpy="0 0 0"/>
      <mass value="2.7"/>
      <inertia ixx="4.94875e-3" iyy="4.94174e-3" izz="2.219e-3" ixy="-3.5e-6" ixz="1.25e-5" iyz="1.67e-6"/>
    </inertial>
  </link>

  <joint name="joint1" type="revolute">
    <parent link="link_base"/>
    <child link="link1"/>
    <origin xyz="0 0 0.267" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit effort="50.0" lower="-6.28318530718" upper="6.28318530718" velocity="3.14"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0.00022 0.02951 -0.0124" rpy="0 0 0"/>
      <mass value="2.3814"/>
      <inertia ixx="5.8562e-3" iyy="5.0316e-3" izz="3.5367e-3" ixy="-1.79e-5" ixz="3.55e-6" iyz="-8.883e-4"/>
    </inertial>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit effort="50.0" lower="-2.059" upper="2.0944" velocity="3.14"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.03881 -0.22783 0.03496" rpy="0 0 0"/>
      <mass value="2.2675"/>
      <inertia ixx="2.8316e-2" iyy="5.8e-3" izz="2.7345e-2" ixy="5e-3" ixz="6.655e-4" iyz="-4.574e-3"/>
    </inertial>
  </link>

  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.0535 -0.2845 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit effort="32.0" lower="-3.927" upper="0.19198" velocity="3.14"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0.07041 0.11631 0.0107" rpy="0 0 0"/>
      <mass value="1.875"/>
      <inertia ixx="6.348e-3" iyy="3.798e-3" izz="5.958e-3" ixy="-1.540e-3" ixz="9.686e-4" iyz="1.866e-3"/>
    </inertial>
  </link>

  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0.0775 0.3425 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit effort="32.0" lower="-6.28318530718" upper="6.28318530718" velocity="3.14"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="-0.00018 0.01798 -0.02291" rpy="0 0 0"/>
      <mass value="1.3192"/>
      <inertia ixx="4.896e-3" iyy="4.457e-3" izz="1.343e-3" ixy="-6.9e-6" ixz="-1.42e-5" iyz="-2.319e-4"/>
    </inertial>
  </link>

  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit effort="32.0" lower="-1.69297" upper="3.14159265359" velocity="3.14"/>
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="0.0651 0.03096 0.00315" rpy="0 0 0"/>
      <mass value="1.33854"/>
      <inertia ixx="1.464e-3" iyy="1.842e-3" izz="2.334e-3" ixy="-4.506e-4" ixz="2.843e-4" iyz="1.309e-4"/>
    </inertial>
  </link>

  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0.076 0.097 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit effort="20.0" lower="-6.28318530718" upper="6.28318530718" velocity="3.14"/>
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0 -0.00677 -0.01098" rpy="0 0 0"/>
      <mass value="0.17"/>
      <inertia ixx="9.3e-5" iyy="5.87e-5" izz="1.32e-4" ixy="0" ixz="0" iyz="-3.6e-6"/>
    </inertial>
  </link>

  <!-- Tool: Robotiq FT300 on the flange. Inertia: a 75 mm diameter, 37.5 mm tall cylinder. -->
  <joint name="ft300_mount" type="fixed">
    <parent link="link6"/>
    <child link="ft300"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="ft300">
    <inertial>
      <origin xyz="0 0 0.017" rpy="0 0 0"/>
      <mass value="0.300"/>
      <inertia ixx="1.406e-4" iyy="1.406e-4" izz="2.109e-4" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>

  <joint name="ft_sensor_frame" type="fixed">
    <parent link="ft300"/>
    <child link="ft_sensor"/>
    <origin xyz="0 0 0.0375" rpy="0 0 0"/>
  </joint>
  <link name="ft_sensor"/>

  <!-- Probe holder: 0.120 kg, 40 mm long, COM at mid-length. -->
  <joint name="probe_holder_mount" type="fixed">
    <parent link="ft_sensor"/>
    <child link="probe_holder"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="probe_holder">
    <inertial>
      <origin xyz="0 0 0.020" rpy="0 0 0"/>
      <mass value="0.120"/>
      <inertia ixx="6.0e-5" iyy="6.0e-5" izz="9.0e-5" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>

  <!-- Ultrasound probe: 0.200 kg, 100 mm long, face 80 mm x 15 mm; `probe` is the face centre.
       A compliant holder (`[tool.holder]`: stiffness_n_per_mm, travel_mm) makes this joint a passive
       slide along z: the probe is pushed back toward the sensor by d = f / k (0 <= d <= travel).
       It stays `fixed` here, on purpose: the slide has no motor and no encoder, so it is no degree
       of freedom the controller can command or measure. This tree is the slide at rest; the plant
       adds the spring (control/src/sim/plant/holder.rs) and the controller places the face d
       behind `probe` from the measured force and the configured stiffness (control/src/tool.rs).
       A prismatic joint here would give the model a seventh, unactuated coordinate that the QP,
       IK and joint limits would all have to ignore. -->
  <joint name="probe_mount" type="fixed">
    <parent link="probe_holder"/>
    <child link="probe_body"/>
    <origin xyz="0 0 0.040" rpy="0 0 0"/>
  </joint>
  <link name="probe_body">
    <inertial>
      <origin xyz="0 0 0.050" rpy="0 0 0"/>
      <mass value="0.200"/>
      <inertia ixx="2.0e-4" iyy="1.0e-4" izz="1.1e-4" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>

  <joint name="probe_face" type="fixed">
    <parent link="probe_body"/>
    <child link="probe"/>
    <origin xyz="0 0 0.100" rpy="0 0 0"/>
  </joint>
  <link name="probe"/>
</robot>
