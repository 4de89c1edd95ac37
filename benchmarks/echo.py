"""Plain rclpy echo for the round-trip baseline: /bench/ping -> /bench/pong, unchanged.

    .venv/bin/python benchmarks/echo.py

A subscription callback in a ``SingleThreadedExecutor`` republishes every PoseStamped it
receives (QoS ``QOS_LATEST``, as the pose exchange): the round trip a plain rclpy node
gives, measured by ``benchmarks/bench.py`` beside the controllers.
"""
import sys
from pathlib import Path

import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.executors import ExternalShutdownException

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pd_teleop.ros.qos import QOS_LATEST  # noqa: E402


def main(argv=None):
    rclpy.init(args=argv)
    node = rclpy.create_node('bench_echo')
    pub = node.create_publisher(PoseStamped, '/bench/pong', QOS_LATEST)
    node.create_subscription(PoseStamped, '/bench/ping', pub.publish, QOS_LATEST)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
