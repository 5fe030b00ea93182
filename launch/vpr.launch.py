"""Start vpr_node with the installed params/vpr_node.yaml (or your own).

    ros2 launch dad_ros vpr.launch.py params_file:=/path/to/params.yaml \
        base_checkpoint:=/path/to/dino_salad.ckpt dad_checkpoint:=/path/to/dad.pt

Launch arguments left empty keep the values from the params file. To feed LIO-SAM, remap the
node's loop output onto LIO-SAM's input with `loop_topic:=/lio_loop/loop_closure_detection`.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

OVERRIDES = ('base_checkpoint', 'dad_checkpoint', 'map_path', 'rgb_topic', 'depth_topic',
             'odom_topic', 'device')


def _node(context, *args, **kwargs):
    """Build the node with only the overrides the user actually gave."""
    del args, kwargs
    overrides = {}
    for name in OVERRIDES:
        value = LaunchConfiguration(name).perform(context)
        if value:
            overrides[name] = value
    use_sim_time = LaunchConfiguration('use_sim_time').perform(context).lower() == 'true'
    params = [LaunchConfiguration('params_file').perform(context), overrides,
              {'use_sim_time': use_sim_time}]
    remappings = []
    loop_topic = LaunchConfiguration('loop_topic').perform(context)
    if loop_topic:
        remappings.append(('~/loop_closure', loop_topic))
    return [Node(package='dad_ros', executable='vpr_node', name='vpr_node', output='screen',
                 parameters=params, remappings=remappings)]


def generate_launch_description():
    """Launch description: params file, optional overrides, sim time, loop-topic remap."""
    default_params = os.path.join(get_package_share_directory('dad_ros'), 'params',
                                  'vpr_node.yaml')
    arguments = [
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='vpr_node parameters YAML'),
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
