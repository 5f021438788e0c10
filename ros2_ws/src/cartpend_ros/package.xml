<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>cartpend_ros</name>
  <version>0.1.0</version>
  <description>What the simulator and controller nodes share of ROS: executor, spin and signals, QoS, drained raw subscriptions, realtime scheduling, typed parameters, CDR.</description>
  <maintainer email="dev@cartpend.invalid">cartpend dev</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
