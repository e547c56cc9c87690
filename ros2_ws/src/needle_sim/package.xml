<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>needle_sim</name>
  <version>0.1.0</version>
  <description>The simulator of the robot and its world: the simulated joint stages (an Actuators backend of needle_robot), the independent finite-element needle-tissue plant and the transverse B-mode ultrasound simulator, with their nodes.</description>
  <maintainer email="needle-steering@example.org">Needle steering developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>needle_common</exec_depend>
  <exec_depend>needle_model</exec_depend>
  <exec_depend>needle_robot</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
