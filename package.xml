<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dad_ros</name>
  <version>0.1.0</version>
  <description>Depth-Aware Distillation (DAD) visual place recognition: RGB-D loop-closure candidates for SLAM back ends in forests and other unstructured places.</description>
  <maintainer email="dad-ros@example.org">dad_ros developers</maintainer>
  <license>GPL-3.0-only</license>

  <!-- Every key here resolves in ros/rosdistro (test/test_rosdep_keys.py, against the pinned
       copy test/data/rosdep_keys.yaml), so rosdep install resolves them all. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <!-- interfaces/dad_ros_interfaces in this repository (make install builds it) -->
  <exec_depend>dad_ros_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-faiss</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- optional at run time: camera_to_base from /tf_static when it imports -->
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <!-- Style and types are checked by ruff and mypy (pyproject.toml, `make test`), not by the
       ament linters: the package has no ament_flake8/pep257/copyright/xmllint tests. -->
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
