# Only for building against the ROS 2 wheels from PyPI (`make install`, scripts/build_interfaces.py
# passes it as CMAKE_PROJECT_INCLUDE); a ROS install never needs it.
#
# The message wheels' CMake exports name the wheel builder's Python, e.g.
# INTERFACE_INCLUDE_DIRECTORIES "/opt/python/cp311-cp311/include/python3.11;.../numpy/_core/include",
# and CMake refuses an imported target whose include directory does not exist. At the end of the
# configure step (after rosidl_generate_interfaces imported them), every such path is replaced
# by this interpreter's include directory or its numpy's, so nothing is created under /opt.

execute_process(
  COMMAND "${Python3_EXECUTABLE}" -c
    "import sysconfig, numpy; print(sysconfig.get_paths()['include']); print(numpy.get_include())"
  OUTPUT_VARIABLE _dad_ros_py_paths OUTPUT_STRIP_TRAILING_WHITESPACE
  COMMAND_ERROR_IS_FATAL ANY)
string(REPLACE "\n" ";" _dad_ros_py_paths "${_dad_ros_py_paths}")
list(GET _dad_ros_py_paths 0 DAD_ROS_PYTHON_INCLUDE)
list(GET _dad_ros_py_paths 1 DAD_ROS_NUMPY_INCLUDE)

function(dad_ros_fix_wheel_paths)
  get_property(targets DIRECTORY "${CMAKE_SOURCE_DIR}" PROPERTY IMPORTED_TARGETS)
  set(count 0)
  foreach(target IN LISTS targets)
    get_target_property(dirs ${target} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT dirs OR NOT dirs MATCHES "/opt/python/")
      continue()
    endif()
    set(fixed "")
    foreach(dir IN LISTS dirs)
      if(dir MATCHES "^/opt/python/.*/numpy/")
        list(APPEND fixed "${DAD_ROS_NUMPY_INCLUDE}")
      elseif(dir MATCHES "^/opt/python/")
        list(APPEND fixed "${DAD_ROS_PYTHON_INCLUDE}")
      else()
        list(APPEND fixed "${dir}")
      endif()
    endforeach()
    set_target_properties(${target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${fixed}")
    math(EXPR count "${count} + 1")
  endforeach()
  message(STATUS "dad_ros: ${count} wheel targets now use ${DAD_ROS_PYTHON_INCLUDE}")
endfunction()

cmake_language(DEFER DIRECTORY "${CMAKE_SOURCE_DIR}" CALL dad_ros_fix_wheel_paths)
