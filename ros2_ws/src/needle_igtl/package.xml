<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>needle_igtl</name>
  <version>0.1.0</version>
  <description>A real lab's way in and out: ultrasound frames and the probe pose from an OpenIGTLink server (PLUS Server), the tracked needle to 3D Slicer over OpenIGTLink (OpenIGTLinkIF), frames from a video file or a frame grabber (OpenCV), and a recorded bag served over OpenIGTLink as a PLUS Server would.</description>
  <maintainer email="needle-steering@example.org">Needle steering developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>needle_common</exec_depend>
  <!-- the bag reader of needle_igtl_serve -->
  <exec_depend>needle_tools</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <!-- pyigtl is on PyPI only (no distribution package): the pip rosdep key -->
  <exec_depend>python3-pyigtl-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
