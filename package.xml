<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>mpemda_ros</name>
  <version>0.1.0</version>
  <description>
    MPE-MDA path planning for hyper-redundant, cable-driven manipulators that move
    follow-the-leader: minimum-potential paths that keep every joint deflection below its
    limit and a clearance from the obstacles, with per-link yaw/pitch setpoints and cable
    commands for the slider drives.
  </description>
  <maintainer email="mpemda-ros@example.com">mpemda_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Run: the node (mpemda_ros.node, mpemda_ros.conversions) and the planning core. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <!-- The compiled hot paths (mpemda_ros/kernels.py); without it the numpy path runs. -->
  <exec_depend>python3-numba</exec_depend>
  <!-- The plots of mpemda-plan and of the refinement (imported only when used). -->
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- Launch: launch/planner.launch.py. -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <!-- Test: test/ (lint as ament runs it, the launch test, the soak helper's psutil).
       pytransform3d (test_urdf's independent URDF chain) has no rosdep key: it is in
       setup.py's 'test' extra, and test_urdf skips without it. -->
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-psutil</test_depend>
  <test_depend>python3-flake8</test_depend>
  <test_depend>python3-flake8-quotes</test_depend>
  <test_depend>python3-pydocstyle</test_depend>
  <test_depend>launch_testing</test_depend>
  <test_depend>launch_testing_ros</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
