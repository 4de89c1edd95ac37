"""take_latest(with_info=True): the sender's GID as the graph lists it (the rmw layout the
ctypes take assumes is checked here against rclpy's own endpoint GIDs)."""
import time

import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node

from pd_teleop.ros.servo_io import servo_subscription, take_latest


def test_each_message_carries_the_gid_of_its_publisher():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=99)
    nodes = [Node(name, context=ctx) for name in ('site', 'peer', 'intruder')]
    try:
        sub = servo_subscription(nodes[0], PoseStamped, '/gid_test', lambda m: None, 10)
        pubs = [n.create_publisher(PoseStamped, '/gid_test', 10) for n in nodes[1:]]
        deadline = time.monotonic() + 10
        while sub.handle.get_publisher_count() < 2:
            assert time.monotonic() < deadline, 'publishers not matched'
            time.sleep(0.01)
        graph = {bytes(i.endpoint_gid): i.node_name
                 for i in nodes[0].get_publishers_info_by_topic('/gid_test')}
        for k, pub in enumerate(pubs):
            m = PoseStamped()
            m.header.frame_id = f'from{k}'
            m.pose.position.x = float(k)
            pub.publish(m)
        got = []
        deadline = time.monotonic() + 10
        while len(got) < 2:
            assert time.monotonic() < deadline, got
            take_latest(sub, lambda msg, info: got.append((msg, info)), with_info=True)
            time.sleep(0.01)
        names = {msg.header.frame_id: graph.get(info['publisher_gid']) for msg, info in got}
        assert names == {'from0': 'peer', 'from1': 'intruder'}
        assert all(info['source_timestamp'] > 0 for _, info in got)
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)
