<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>needle_evaluation</name>
  <version>0.1.0</version>
  <description>The in-process closed-loop harness (scenarios, plants, sensing, controller factory, bag export) and the seeded evaluation of the needle-steering stack, on local processes or a Dask cluster.</description>
  <maintainer email="needle-steering@example.org">Needle steering developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>needle_bringup</exec_depend>
  <exec_depend>needle_common</exec_depend>
  <exec_depend>needle_model</exec_depend>
  <exec_depend>needle_tracking</exec_depend>
  <exec_depend>needle_mpc</exec_depend>
  <exec_depend>needle_robot</exec_depend>
  <exec_depend>needle_sim</exec_depend>
  <exec_depend>needle_tools</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-distributed</exec_depend>
  <exec_depend>python3-rosbags</exec_depend>
  <!-- from pip (requirements.txt): rosbags (bag export), dask[distributed] (the Dask executor,
       imported only with a scheduler address) -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
