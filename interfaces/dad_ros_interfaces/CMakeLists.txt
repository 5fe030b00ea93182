cmake_minimum_required(VERSION 3.16)
project(dad_ros_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/LoopClosure.msg"
  "msg/LoopClosureArray.msg"
  "srv/GetLoopClosures.srv"
  "srv/NewSession.srv"
  "srv/SetMode.srv"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
