<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>needle_viz</name>
  <version>0.1.0</version>
  <description>The viz node of the needle-steering graph: RViz/Foxglove markers and the annotated ultrasound image, a listener on the contract topics, drawing in the ROS-free viz module.</description>
  <maintainer email="needle-steering@example.org">Needle steering developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>needle_common</exec_depend>
  <exec_depend>needle_tracking</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
