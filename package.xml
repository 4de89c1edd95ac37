<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pd_teleop</name>
  <version>0.1.0</version>
  <description>
    Bilateral teleoperation of two 6-DoF arms in the operational space with a P+d
    controller on position and unit-quaternion orientation errors and no velocity
    measurement (passivity-based first-order filter). PHANTOM Premium 1.5 models and
    their MuJoCo simulation.
  </description>
  <maintainer email="maintainers@pd-teleop.invalid">pd_teleop maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every run-time import of pd_teleop/ and pd_teleop_sim/ (test/test_packaging.py checks). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>pinocchio</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- yaml: nodes/demo.py and recording/mcap_session.py -->
  <exec_depend>python3-yaml</exec_depend>
  <!-- No Ubuntu package behind a rosdep key: mujoco (import mujoco), mcap (import mcap) and
       mcap-ros2-support (import mcap_ros2) come from PyPI at the versions requirements.txt
       pins (docs/install.md). Nor foxglove-sdk (import foxglove, the viewer). -->
  <!-- The launch files: launch/site.launch.py, launch/teleop.launch.py. -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>robot_state_publisher</exec_depend>
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>rviz2</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <!-- The tests also read recordings with rosbags (PyPI only, pinned in requirements.txt). -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
