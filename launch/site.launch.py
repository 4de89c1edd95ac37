"""One site: ``ros2 launch pd_teleop site.launch.py role:=local``.

Arguments: ``role`` (``local`` or ``remote``: the namespace), ``device`` (``mujoco``,
``topic`` or ``phantom``; ``topic`` also starts ``sim_device``), ``params_file`` (default the
package's ``config/<role>.yaml``), ``urdf`` (default the role's, ``pd_teleop.defaults.URDF``),
``robot_state_publisher`` (``true``: also ``robot_state_publisher`` with the URDF, frame
prefix ``<role>/`` and the controller's ``~/joint_state`` as its ``joint_states``, and a
``static_transform_publisher`` placing ``<role>/base_link`` in ``world`` where
``pd_teleop.defaults.BASE_IN_WORLD`` puts it: the TF tree the recorder and the viewer make).
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from pd_teleop.defaults import BASE_IN_WORLD, URDF, check_role

PACKAGE = 'pd_teleop'
ARGUMENTS = {'role': 'local', 'device': 'mujoco', 'params_file': '', 'urdf': '',
             'robot_state_publisher': 'true'}


def site(context):
    arg = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    role = check_role(arg['role'])
    share = get_package_share_directory(PACKAGE)
    urdf = arg['urdf'] or URDF[role]
    params = arg['params_file'] or os.path.join(share, 'config', f'{role}.yaml')
    nodes = [Node(package=PACKAGE, executable='controller', namespace=role, output='screen',
                  parameters=[params, {'device': arg['device'], 'urdf': urdf}])]
    if arg['device'] == 'topic':
        nodes.append(Node(package=PACKAGE, executable='sim_device', namespace=role,
                          output='screen'))
    if arg['robot_state_publisher'] == 'true':
        path = urdf if os.path.isabs(urdf) else os.path.join(share, 'urdf', urdf)
        with open(path) as f:
            description = f.read()
        x, y, z = BASE_IN_WORLD[role]
        nodes += [
            Node(package='robot_state_publisher', executable='robot_state_publisher',
                 namespace=role, parameters=[{'robot_description': description,
                                              'frame_prefix': f'{role}/'}],
                 remappings=[('joint_states', 'controller/joint_state')]),
            Node(package='tf2_ros', executable='static_transform_publisher', namespace=role,
                 arguments=['--x', str(x), '--y', str(y), '--z', str(z), '--frame-id', 'world',
                            '--child-frame-id', f'{role}/base_link'])]
    return nodes


def generate_launch_description():
    return LaunchDescription([DeclareLaunchArgument(name, default_value=value)
                              for name, value in ARGUMENTS.items()] + [OpaqueFunction(function=site)])
