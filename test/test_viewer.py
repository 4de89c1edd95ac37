"""The ``viewer`` node with a WebSocket client: what Foxglove would receive, decoded and checked.

Two site stand-ins (``interop/site_publisher.py --description``: each site's URDF on
``robot_description``, ``~/joint_state`` moving) and the viewer on a free port, in processes
of their own; the client (``websockets``, the Foxglove SDK's subprotocol ``foxglove.sdk.v1``)
subscribes to every channel for a few seconds and decodes each message with the advertised
ros2msg schema (``mcap_ros2``'s decoder, Foxglove's Python one). The transforms composed
from ``/tf_static`` and ``/tf`` equal the arms' forward kinematics (``ArmKinematics``, from
the URDF files) at the joint states sent with them.
"""
import asyncio
import json
import os
import re
import struct
import time

import numpy as np
import pytest

from interop.sites import site
from pd_teleop.defaults import BASE_IN_WORLD, ROLES, URDF
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.resources import data_path
from ros_helpers import NodeProcess

SECONDS = 4.0          #: how long the client listens after the first transforms of both sites


@pytest.fixture(scope='module')
def received(tmp_path_factory):
    """{topic: [(log_time_ns, decoded message)]} the client received, and the viewer's log."""
    tmp = tmp_path_factory.mktemp('viewer')
    domain = 1 + 2 * (os.getpid() % 49)
    sites = [site(domain, tmp, role, '--description', '--rate', '200', '--duration', '120')
             for role in ROLES]
    viewer = NodeProcess('pd_teleop.nodes.viewer', domain, tmp, 'viewer', ['-p', 'port:=0'])
    try:
        end = time.monotonic() + 60
        while not (m := re.search(r'serving ws://([\d.]+):(\d+)', viewer.output())):
            assert viewer.proc.poll() is None and time.monotonic() < end, viewer.output()
            time.sleep(0.1)
        got = asyncio.run(listen(f'ws://{m.group(1)}:{m.group(2)}'))
    finally:
        for p in sites + [viewer]:
            p.stop()
    return got, viewer.output()


async def listen(url):
    """Subscribe to every channel advertised; decode what arrives for SECONDS once both sites'
    transforms flow (a hang guard of 60 s before that)."""
    import websockets
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory
    factory, decode, subs, out = DecoderFactory(), {}, {}, {}
    async with websockets.connect(url, subprotocols=['foxglove.sdk.v1'], max_size=None) as ws:
        assert ws.subprotocol == 'foxglove.sdk.v1'
        start, flowing = time.monotonic(), None
        while time.monotonic() - (flowing or start) < (SECONDS if flowing else 60):
            try:
                frame = await asyncio.wait_for(ws.recv(), 1.0)
            except asyncio.TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg['op'] == 'advertise':
                    new = []
                    for ch in msg['channels']:
                        assert (ch['encoding'], ch['schemaEncoding']) == ('cdr', 'ros2msg'), ch
                        sid = len(subs) + 1
                        subs[sid] = ch['topic']
                        decode[sid] = factory.decoder_for('cdr', Schema(
                            id=ch['id'], name=ch['schemaName'], encoding='ros2msg',
                            data=ch['schema'].encode()))
                        new.append({'id': sid, 'channelId': ch['id']})
                    await ws.send(json.dumps({'op': 'subscribe', 'subscriptions': new}))
                continue
            assert frame[0] == 1, frame[:1]                  # message data
            sid, log_time = struct.unpack_from('<IQ', frame, 1)
            out.setdefault(subs[sid], []).append((log_time, decode[sid](frame[13:])))
            if flowing is None and len({m.transforms[0].header.frame_id.split('/')[0]
                                        for _, m in out.get('/tf', [])}) == 2:
                flowing = time.monotonic()
        assert flowing, f'no transforms of both sites within 60 s: {sorted(out)}'
    return out


def matrix(t, q_xyzw):
    """4x4 of a translation and a unit quaternion (x, y, z, w), by the textbook formula."""
    x, y, z, w = q_xyzw
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = t
    return T


def chain(transforms, child):
    """world -> child composed from {child: (parent, 4x4)}."""
    T = np.eye(4)
    while child != 'world':
        parent, M = transforms[child]
        T, child = M @ T, parent
    return T


def as_dict(msg):
    return {t.child_frame_id: (t.header.frame_id, matrix(
        [t.transform.translation.x, t.transform.translation.y, t.transform.translation.z],
        [t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z,
         t.transform.rotation.w])) for t in msg.transforms}


def test_both_urdfs_and_the_static_frames_arrive(received):
    got, _ = received
    for role in ROLES:
        (_, desc), *_ = got[f'/{role}/robot_description']
        assert desc.data == data_path('urdf', URDF[role]).read_text()
    static = as_dict(got['/tf_static'][-1][1])
    for role in ROLES:
        parent, T = static[f'{role}/base_link']
        assert parent == 'world'
        np.testing.assert_allclose(T, matrix(BASE_IN_WORLD[role], (0, 0, 0, 1)), atol=1e-15)
        assert static[f'{role}/ee'][0] == f'{role}/stylus'


def test_transforms_equal_the_forward_kinematics_at_the_joint_states_sent(received):
    """Each /tf message: the site's six joints, stamped as a joint state the client received;
    world -> <site>/ee composed from the messages equals base + FK(q) to 1e-9 m and 1e-9."""
    got, _ = received
    static = as_dict(got['/tf_static'][-1][1])
    checked = {r: 0 for r in ROLES}
    for role in ROLES:
        kin = ArmKinematics(data_path('urdf', URDF[role]))
        q_at = {(m.header.stamp.sec, m.header.stamp.nanosec): np.array(m.position)
                for _, m in got[f'/{role}/controller/joint_state']}
        for _, msg in got['/tf']:
            if not msg.transforms[0].header.frame_id.startswith(f'{role}/'):
                continue
            assert len(msg.transforms) == 6
            stamp = msg.transforms[0].header.stamp
            q = q_at[(stamp.sec, stamp.nanosec)]
            T = chain(static | as_dict(msg), f'{role}/ee')
            p, xi = kin.pose(q)
            np.testing.assert_allclose(T[:3, 3], np.add(BASE_IN_WORLD[role], p), rtol=0, atol=1e-9)
            np.testing.assert_allclose(T[:3, :3], matrix(p, (*xi[1:], xi[0]))[:3, :3], rtol=0,
                                       atol=1e-9)
            checked[role] += 1
    assert min(checked.values()) >= 20, checked


def test_transforms_come_at_most_at_the_rate_and_keep_up(received):
    """Per site, over the listening window: no more transforms than the 60 Hz ticks allow (the
    newest joint state only, no backlog), stamps increasing, and at least 20 per second."""
    got, _ = received
    for role in ROLES:
        rows = [(t, m.transforms[0].header.stamp) for t, m in got['/tf']
                if m.transforms[0].header.frame_id.startswith(f'{role}/')]
        log = np.array([t for t, _ in rows]) * 1e-9
        stamps = np.array([s.sec + s.nanosec * 1e-9 for _, s in rows])
        span = log[-1] - log[0]
        assert np.all(np.diff(stamps) > 0), role
        assert len(rows) - 1 <= 60.0 * span + 2, (role, len(rows), span)
        assert len(rows) >= 20 * span, (role, len(rows), span)


def test_markers_of_the_peer_poses_and_the_state_topics(received):
    got, _ = received
    for role in ROLES:
        _, marker = got[f'/{role}/peer_pose_marker'][-1]
        assert marker.header.frame_id == f'{role}/base_link' and marker.type == 0   # ARROW
    for topic in ('/local/controller/pose_error', '/local/controller/energy', '/diagnostics'):
        assert len(got.get(topic, [])) > 5, (topic, sorted(got))
