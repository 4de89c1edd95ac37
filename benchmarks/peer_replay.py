"""A stand-in peer for benchmarks: publishes a site's pose at 1 kHz from a servo thread.

    .venv/bin/python benchmarks/peer_replay.py --role remote [--rate 1000]

Publishes ``/<role>/pose`` (PoseStamped, ``QOS_LATEST``, stamped with the node clock at each
sample, as a controller does) with the pose of that site's arm at its initial joint
positions (``Q0``): what the other site's controller sees of a peer at rest. The loop is a
``ServoLoop`` (the controllers' own), no executor work at 1 kHz. ``benchmarks/bench.py``
runs it pinned to the other core for the "one site alone" figures.
"""
import argparse
import sys
from pathlib import Path

import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.executors import ExternalShutdownException

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pd_teleop.defaults import URDF  # noqa: E402
from pd_teleop.kinematics import ArmKinematics  # noqa: E402
from pd_teleop.resources import data_path  # noqa: E402
from pd_teleop.ros.conversions import pose_to_msg  # noqa: E402
from pd_teleop.ros.qos import QOS_LATEST  # noqa: E402
from pd_teleop.servo import ServoLoop  # noqa: E402
from pd_teleop_sim.models import Q0  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--role', default='remote', choices=('local', 'remote'))
    ap.add_argument('--rate', type=float, default=1000.0, help='[Hz]')
    args, ros_args = ap.parse_known_args(argv)
    rclpy.init(args=['peer_replay', *ros_args])
    node = rclpy.create_node('peer_replay', namespace=f'/{args.role}')
    pub = node.create_publisher(PoseStamped, 'pose', QOS_LATEST)
    p, xi = ArmKinematics(data_path('urdf', URDF[args.role])).pose(Q0[args.role])
    clock = node.get_clock()

    def tick(n, t_ns):
        pub.publish(pose_to_msg(p, xi, clock.now().to_msg(), 'world'))
    loop = ServoLoop(1.0 / args.rate, tick, name='peer-replay', priority=50)
    loop.start()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        loop.stop()
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
