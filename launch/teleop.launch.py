"""Both sites, the recorder and the viewer: ``ros2 launch pd_teleop teleop.launch.py``.

Arguments: ``device`` (both sites', default ``mujoco``), ``robot_state_publisher``
(``true``), ``record`` (the recording's path; default ``session-<time>.mcap`` in the
working folder), ``port`` (the viewer's, 8765: open ``ws://localhost:8765`` in Foxglove with
the layout ``config/foxglove_layout.json``), ``rviz`` (``true``: RViz with
``rviz/teleop.rviz``). Each site is ``site.launch.py``, disengaged until ``~/engage``.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription, OpaqueFunction
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from pd_teleop.defaults import ROLES

PACKAGE = 'pd_teleop'
ARGUMENTS = {'device': 'mujoco', 'robot_state_publisher': 'true', 'record': '', 'port': '8765',
             'rviz': 'false'}


def teleop(context):
    arg = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    share = get_package_share_directory(PACKAGE)
    out = [IncludeLaunchDescription(
        PythonLaunchDescriptionSource(os.path.join(share, 'launch', 'site.launch.py')),
        launch_arguments={'role': role, 'device': arg['device'],
                          'robot_state_publisher': arg['robot_state_publisher']}.items())
        for role in ROLES]
    out += [Node(package=PACKAGE, executable='recorder', output='screen',
                 arguments=['-o', arg['record']] if arg['record'] else []),
            Node(package=PACKAGE, executable='viewer', output='screen',
                 parameters=[{'port': int(arg['port'])}])]
    if arg['rviz'] == 'true':
        out.append(Node(package='rviz2', executable='rviz2', output='screen',
                        arguments=['-d', os.path.join(share, 'rviz', 'teleop.rviz')]))
    return out


def generate_launch_description():
    return LaunchDescription([DeclareLaunchArgument(name, default_value=value)
                              for name, value in ARGUMENTS.items()] + [OpaqueFunction(function=teleop)])
