"""ament_python package pd_teleop (also installable with pip)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'pd_teleop'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['pd_teleop', 'pd_teleop.*', 'pd_teleop_sim', 'pd_teleop_sim.*']),
    package_data={'pd_teleop_sim': ['models/*.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml') + glob('config/*.json')),
        ('share/' + PACKAGE + '/urdf', glob('urdf/*.urdf')),
        ('share/' + PACKAGE + '/models', glob('pd_teleop_sim/models/*.xml')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.launch.py')),
        ('share/' + PACKAGE + '/rviz', glob('rviz/*.rviz')),
    ],
    # Only what every install has: ROS installs provide pinocchio under another name than
    # PyPI's `pin`, so the simulation stack is an extra (pinned in requirements.txt).
    install_requires=['setuptools', 'numpy'],
    extras_require={'test': ['pytest', 'pyyaml', 'rosbags'], 'sim': ['pin', 'mujoco', 'matplotlib'],
                    'record': ['mcap', 'mcap-ros2-support', 'pyyaml', 'matplotlib'],
                    'viewer': ['foxglove-sdk']},
    zip_safe=True,
    maintainer='pd_teleop maintainers',
    maintainer_email='maintainers@pd-teleop.invalid',
    description='Operational-space P+d bilateral teleoperation without velocity measurement',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'controller = pd_teleop.nodes.controller:main',
            'sim_device = pd_teleop.nodes.sim_device:main',
            'phantom_device = pd_teleop.nodes.phantom_device:main',
            'demo = pd_teleop.nodes.demo:main',
            'recorder = pd_teleop.nodes.recorder:main',
            'plot_session = pd_teleop.recording.plot_session:main',
            'experiment = pd_teleop.experiment:main',
            'stability_map = pd_teleop.stability_map:main',
            'sweep = pd_teleop.sweep:main',
            'viewer = pd_teleop.nodes.viewer:main',
        ],
    },
)
