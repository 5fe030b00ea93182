"""Start vpr_node with the installed params/vpr_node.yaml (or your own).

    ros2 launch dad_ros vpr.launch.py params_file:=/path/to/params.yaml \
        base_checkpoint:=/path/to/dino_salad.ckpt dad_checkpoint:=/path/to/dad.pt

Two robots on one host, one params file (keyed /**), each with its own topics and map:

    ros2 launch dad_ros vpr.launch.py namespace:=robot1
    ros2 launch dad_ros vpr.launch.py namespace:=robot2

Launch arguments left empty keep the values from the params file. `log_level` sets the node's
severity, `use_respawn:=true` restarts a crashed node after 2 s. To feed LIO-SAM, remap the
node's loop output onto LIO-SAM's input with `loop_topic:=/lio_loop/loop_closure_detection`.
The argument logic is dad_ros.ros.launch_args (unit-tested without `launch`).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from dad_ros.ros.launch_args import OVERRIDES, node_settings

ARGUMENTS = ('params_file', 'namespace', 'log_level', 'use_respawn', 'use_sim_time',
             'loop_topic', *OVERRIDES)


def _node(context, *args, **kwargs):
    """Build the node with only the overrides the user actually gave."""
    del args, kwargs
    values = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    settings = node_settings(values)
    params = [values['params_file'], settings.overrides, {'use_sim_time': settings.use_sim_time}]
    return [Node(package='dad_ros', executable='vpr_node', name='vpr_node', output='screen',
                 namespace=settings.namespace, parameters=params,
                 remappings=settings.remappings, ros_arguments=settings.ros_arguments,
                 respawn=settings.respawn, respawn_delay=settings.respawn_delay)]


def generate_launch_description():
    """Launch description: params file, namespace, log level, respawn, overrides, remaps."""
    default_params = os.path.join(get_package_share_directory('dad_ros'), 'params',
                                  'vpr_node.yaml')
    arguments = [
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='vpr_node parameters YAML (keyed /**)'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='node namespace (robot1): relative topics and the '
                              'default map path follow it'),
        DeclareLaunchArgument('log_level', default_value='info',
                              description='debug, info, warn, error or fatal'),
        DeclareLaunchArgument('use_respawn', default_value='false',
                              description='restart the node if it crashes'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='follow /clock (bag replay)'),
        DeclareLaunchArgument('loop_topic', default_value='',
                              description='remap ~/loop_closure, e.g. '
                              '/lio_loop/loop_closure_detection'),
    ]
    arguments += [DeclareLaunchArgument(name, default_value='',
                                        description=f'override {name} (empty: params file)')
                  for name in OVERRIDES]
    return LaunchDescription([*arguments, OpaqueFunction(function=_node)])
