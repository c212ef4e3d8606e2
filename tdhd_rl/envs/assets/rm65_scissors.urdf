<!--
  rm65_scissors.urdf - rm65_instrument.urdf with curved-scissors blades instead of grasper jaws
  (tissue suite, right arm): blades 0.0008 x 0.0035 x 0.012 m, darker steel, the TCP at the
  blades' midpoint (0.006 beyond the hinge). Everything else is the same as rm65_instrument.urdf:

  one RealMan RM65-class 6-DoF arm carrying a motorized, dVRK-style
  surgical instrument (shaft + wrist + two jaws). Project-made approximation, NOT the vendor
  model: primitive shapes only (boxes, cylinders), one shape per link where possible, so that
  software rendering stays cheap. Metric units (m, kg, rad), true scale; the scene loads it with
  globalScaling (5x) and useFixedBase=True.

  Arm kinematics: approximation of the RM65-B from its public (standard) DH parameters
      d1 = 0.2405, a2 = 0.256, a3 = 0, d4 = 0.210, d5 = 0, d6 = 0.144   (metres)
  i.e. a classic 6R arm with a spherical wrist. The lateral link offsets of the real arm (which
  cancel in the DH table) and its real link shapes/masses are not modelled.
  Zero configuration: the whole arm stands straight up along base +z.
      joint1  base  +z at z = 0.060 (top of the base pedestal)      limit +-178 deg
      joint2  +y    0.2405 above the base bottom (shoulder)         limit +-130 deg
      joint3  +y    a2 = 0.256 above joint2 (elbow)                 limit +-135 deg
      joint4  +z    0.100 above joint3 (forearm roll)               limit +-178 deg
      joint5  +y    0.110 above joint4, d4 = 0.210 (wrist centre)   limit +-128 deg
      joint6  +z    d6 = 0.144 beyond the wrist centre (flange)     limit +-360 deg
  A positive joint2/joint3 angle leans the arm toward base +x ("forward").
  Arm joints: effort 60, velocity 3. Masses 0.3 - 2 kg, solid-cylinder inertias.

  Instrument (all along the flange z axis = tool axis, pointing away from the arm):
      shaft         cylinder r 0.004, length 0.200 (flange z 0 .. 0.200), plus a coarse
                    motor pack cylinder r 0.025, length 0.060 at the flange; 0.05 kg
      wrist         box 0.008 x 0.008 x 0.010 at the distal end of the shaft (0.05 kg); the
                    jaw hinge is on its distal face, 0.210 beyond the flange
      jaw1, jaw2    boxes 0.0015 (x, thickness) x 0.004 (y, width) x 0.010 (z, length),
                    0.005 kg each, revolute about the wrist y axis, limits [0, 0.7] rad,
                    effort 2, velocity 4. At 0 rad the jaws are closed: jaw1 fills
                    x in [0, 0.0015], jaw2 x in [-0.0015, 0], inner faces touching at x = 0.
                    jaw1_joint axis +y (positive opens jaw1 toward +x), jaw2_joint axis -y
                    (positive opens jaw2 toward -x). The closed jaws touch each other: do not
                    enable self-collision between jaw1 and jaw2 (PyBullet leaves
                    self-collision off unless URDF_USE_SELF_COLLISION is passed).
      tcp           frame (no geometry, 1e-4 kg) at the middle of the jaws, 0.005 beyond the
                    hinge = 0.215 beyond the flange = 0.359 beyond the wrist centre.
                    z = tool axis outward (shaft -> jaw tips), x = jaw1 opening direction,
                    y = z cross x. Same orientation as the wrist / shaft / flange frames.
      wrist_camera  frame (no geometry, 1e-4 kg) fixed to the shaft 0.010 before the wrist
                    (flange z = 0.190), offset 0.020 along +y, rotated +30 deg about x so that
                    its z axis looks along the tool axis toward the jaws, tilted inward (it
                    crosses the tool axis about 0.035 beyond the camera, ~0.01 beyond the tcp),
                    so both jaws and the grasp point are in view; its x axis is parallel to the
                    tool x axis.
                    CAMERA CONVENTION (optical frame, as OpenCV / ROS REP-103 "_optical"):
                    view direction = link +z, image right = link +x, image down = link +y,
                    i.e. camera UP vector = link -y.
  Colours: arm light grey, instrument dark grey / black, jaws silver.
-->
<robot name="rm65_instrument">
  <material name="arm_grey"><color rgba="0.82 0.82 0.84 1"/></material>
  <material name="tool_dark"><color rgba="0.12 0.12 0.13 1"/></material>
  <material name="jaw_silver"><color rgba="0.93 0.93 0.97 1"/></material>
  <material name="blade_steel"><color rgba="0.55 0.58 0.66 1"/></material>

  <link name="base">
    <inertial>
      <origin xyz="0 0 0.03"/>
      <mass value="2.0"/>
      <inertia ixx="1.85e-3" ixy="0" ixz="0" iyy="1.85e-3" iyz="0" izz="2.5e-3"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.03"/>
      <geometry><cylinder radius="0.05" length="0.06"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.03"/>
      <geometry><cylinder radius="0.05" length="0.06"/></geometry>
    </collision>
  </link>

  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0.06" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.106686" upper="3.106686" effort="60" velocity="3"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0 0 0.09025"/>
      <mass value="1.5"/>
      <inertia ixx="4.832e-3" ixy="0" ixz="0" iyy="4.832e-3" iyz="0" izz="1.519e-3"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.09025"/>
      <geometry><cylinder radius="0.045" length="0.1805"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.09025"/>
      <geometry><cylinder radius="0.045" length="0.1805"/></geometry>
    </collision>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.1805" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.268928" upper="2.268928" effort="60" velocity="3"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0 0 0.128"/>
      <mass value="2.0"/>
      <inertia ixx="1.172e-2" ixy="0" ixz="0" iyy="1.172e-2" iyz="0" izz="1.6e-3"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.128"/>
      <geometry><cylinder radius="0.04" length="0.256"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.128"/>
      <geometry><cylinder radius="0.04" length="0.256"/></geometry>
    </collision>
  </link>

  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 0.256" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.356194" upper="2.356194" effort="60" velocity="3"/>
  </joint>

  <link name="link3">
    <inertial>
      <origin xyz="0 0 0.05"/>
      <mass value="1.0"/>
      <inertia ixx="1.14e-3" ixy="0" ixz="0" iyy="1.14e-3" iyz="0" izz="6.125e-4"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05"/>
      <geometry><cylinder radius="0.035" length="0.10"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.05"/>
      <geometry><cylinder radius="0.035" length="0.10"/></geometry>
    </collision>
  </link>

  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0 0 0.10" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.106686" upper="3.106686" effort="60" velocity="3"/>
  </joint>

  <link name="link4">
    <inertial>
      <origin xyz="0 0 0.055"/>
      <mass value="0.8"/>
      <inertia ixx="1.011e-3" ixy="0" ixz="0" iyy="1.011e-3" iyz="0" izz="4.096e-4"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.055"/>
      <geometry><cylinder radius="0.032" length="0.11"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.055"/>
      <geometry><cylinder radius="0.032" length="0.11"/></geometry>
    </collision>
  </link>

  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0.11" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.234021" upper="2.234021" effort="60" velocity="3"/>
  </joint>

  <link name="link5">
    <inertial>
      <origin xyz="0 0 0.062"/>
      <mass value="0.6"/>
      <inertia ixx="9.038e-4" ixy="0" ixz="0" iyy="9.038e-4" iyz="0" izz="2.7e-4"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.062"/>
      <geometry><cylinder radius="0.03" length="0.124"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.062"/>
      <geometry><cylinder radius="0.03" length="0.124"/></geometry>
    </collision>
  </link>

  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0 0.144" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" effort="60" velocity="3"/>
  </joint>

  <!-- link6 frame = the flange (z = tool axis). Its disc sits just before the flange. -->
  <link name="link6">
    <inertial>
      <origin xyz="0 0 -0.01"/>
      <mass value="0.3"/>
      <inertia ixx="7.75e-5" ixy="0" ixz="0" iyy="7.75e-5" iyz="0" izz="1.35e-4"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.01"/>
      <geometry><cylinder radius="0.03" length="0.02"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.01"/>
      <geometry><cylinder radius="0.03" length="0.02"/></geometry>
    </collision>
  </link>

  <joint name="shaft_joint" type="fixed">
    <parent link="link6"/>
    <child link="shaft"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <link name="shaft">
    <inertial>
      <origin xyz="0 0 0.1"/>
      <mass value="0.05"/>
      <inertia ixx="1.669e-4" ixy="0" ixz="0" iyy="1.669e-4" iyz="0" izz="4.0e-7"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.1"/>
      <geometry><cylinder radius="0.004" length="0.2"/></geometry>
      <material name="tool_dark"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.03"/>
      <geometry><cylinder radius="0.025" length="0.06"/></geometry>
      <material name="tool_dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.1"/>
      <geometry><cylinder radius="0.004" length="0.2"/></geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.03"/>
      <geometry><cylinder radius="0.025" length="0.06"/></geometry>
    </collision>
  </link>

  <joint name="wrist_joint" type="fixed">
    <parent link="shaft"/>
    <child link="wrist"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
  </joint>

  <link name="wrist">
    <inertial>
      <origin xyz="0 0 0.005"/>
      <mass value="0.05"/>
      <inertia ixx="6.833e-7" ixy="0" ixz="0" iyy="6.833e-7" iyz="0" izz="5.333e-7"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.005"/>
      <geometry><box size="0.008 0.008 0.010"/></geometry>
      <material name="tool_dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.005"/>
      <geometry><box size="0.008 0.008 0.010"/></geometry>
    </collision>
  </link>

  <joint name="jaw1_joint" type="revolute">
    <parent link="wrist"/>
    <child link="jaw1"/>
    <origin xyz="0 0 0.010" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.7" effort="2" velocity="4"/>
  </joint>

  <link name="jaw1">  <!-- blade 1 -->
    <inertial>
      <origin xyz="0.0004 0 0.006"/>
      <mass value="0.005"/>
      <inertia ixx="6.510e-08" ixy="0" ixz="0" iyy="6.027e-08" iyz="0" izz="5.371e-09"/>
    </inertial>
    <visual>
      <origin xyz="0.0004 0 0.006"/>
      <geometry><box size="0.0008 0.0035 0.012"/></geometry>
      <material name="blade_steel"/>
    </visual>
    <collision>
      <origin xyz="0.0004 0 0.006"/>
      <geometry><box size="0.0008 0.0035 0.012"/></geometry>
    </collision>
  </link>

  <joint name="jaw2_joint" type="revolute">
    <parent link="wrist"/>
    <child link="jaw2"/>
    <origin xyz="0 0 0.010" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.7" effort="2" velocity="4"/>
  </joint>

  <link name="jaw2">  <!-- blade 2 -->
    <inertial>
      <origin xyz="-0.0004 0 0.006"/>
      <mass value="0.005"/>
      <inertia ixx="6.510e-08" ixy="0" ixz="0" iyy="6.027e-08" iyz="0" izz="5.371e-09"/>
    </inertial>
    <visual>
      <origin xyz="-0.0004 0 0.006"/>
      <geometry><box size="0.0008 0.0035 0.012"/></geometry>
      <material name="blade_steel"/>
    </visual>
    <collision>
      <origin xyz="-0.0004 0 0.006"/>
      <geometry><box size="0.0008 0.0035 0.012"/></geometry>
    </collision>
  </link>

  <joint name="tcp_joint" type="fixed">
    <parent link="wrist"/>
    <child link="tcp"/>
    <origin xyz="0 0 0.016" rpy="0 0 0"/>
  </joint>

  <link name="tcp">
    <inertial>
      <origin xyz="0 0 0"/>
      <mass value="1e-4"/>
      <inertia ixx="1e-9" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="1e-9"/>
    </inertial>
  </link>

  <joint name="wrist_camera_joint" type="fixed">
    <parent link="shaft"/>
    <child link="wrist_camera"/>
    <origin xyz="0 0.02 0.19" rpy="0.519146 0 0"/>
  </joint>

  <link name="wrist_camera">
    <inertial>
      <origin xyz="0 0 0"/>
      <mass value="1e-4"/>
      <inertia ixx="1e-9" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="1e-9"/>
    </inertial>
  </link>
</robot>
