<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>sim_bridge</name>
  <version>0.1.0</version>
  <description>MuJoCo (Gymnasium) stand-in for a robot: publishes observations, applies actions from ROS 2 topics, in lockstep or real time, with per-episode summaries.</description>
  <maintainer email="dmgdp-maintainers@example.com">DMGDP maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <!-- gymnasium[mujoco] comes from pip. -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
