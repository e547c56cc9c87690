<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>needle_tools</name>
  <version>0.1.0</version>
  <description>The ros2-style tools of the needle-steering graph as installed verbs: MCAP recorder, bag reader, writer and recovery, bag info, replay, echo, latency, run report, bag export to CSV, archive bags, the param/topic/node/service/lifecycle verbs with their discovery daemon, and the Foxglove live-view bridge.</description>
  <maintainer email="needle-steering@example.org">Needle steering developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>needle_common</exec_depend>
  <exec_depend>needle_model</exec_depend>
  <exec_depend>needle_mpc</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-lz4</exec_depend>
  <exec_depend>python3-mcap</exec_depend>
  <exec_depend>python3-rosbags</exec_depend>
  <exec_depend>python3-zstandard</exec_depend>
  <!-- archive bags (needle_tools.image_archive): the frames' PNG / JPEG codec -->
  <exec_depend>python3-opencv</exec_depend>
  <!-- the live view (foxglove_bridge): the Foxglove SDK's WebSocket server, from PyPI -->
  <exec_depend>python3-foxglove-sdk-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <!-- a Foxglove-protocol client in the bridge test and benchmark -->
  <test_depend>python3-websockets</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
