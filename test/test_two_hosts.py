"""Two hosts: the local and the remote site in two network namespaces joined by a veth pair,
multicast off, discovery only through ROS_STATIC_PEERS (docs/safety.md, deployment).

Needs root and iproute2 (``ip netns``); skipped with the reason elsewhere. The addresses
(10.211.x.1 and .2) exist only inside the two namespaces, which are removed in a finally.
Fast DDS is limited to UDPv4 (``FASTDDS_BUILTIN_TRANSPORTS``) so that the samples cross the
veth pair rather than shared memory (the two namespaces share /dev/shm); the veth byte
counters show they did.
"""
import os
import shutil
import subprocess
import sys
import textwrap

import pytest

from ros_helpers import ROOT, controller

pytestmark = pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which('ip') is None,
    reason='needs root and iproute2 (ip netns) for two network namespaces')

OBSERVER = textwrap.dedent('''
    # converged: every pose error over the last 2 s within 2 mm and 2 deg (at least 40 of them)
    import collections, math, sys, time
    import rclpy
    from geometry_msgs.msg import PoseStamped
    rclpy.init()
    node = rclpy.create_node('observer')
    best, first, recent = [math.inf], [None], collections.deque()
    def on_error(msg):
        p, o = msg.pose.position, msg.pose.orientation
        e = math.sqrt(p.x ** 2 + p.y ** 2 + p.z ** 2)
        a = 2.0 * math.atan2(math.sqrt(o.x ** 2 + o.y ** 2 + o.z ** 2), abs(o.w))
        now = time.monotonic()
        first[0] = first[0] or now
        best[0] = min(best[0], e)
        recent.append((now, e, a))
        while recent[0][0] < now - 2.0:
            recent.popleft()
        if (now - first[0] > 2.0 and len(recent) >= 40
                and all(e < 2e-3 and a < math.radians(2.0) for _, e, a in recent)):
            worst = max(e for _, e, _ in recent)
            print(f'converged: {len(recent)} pose errors over 2 s, worst {worst * 1e3:.3f} mm, '
                  f'{math.degrees(max(a for _, _, a in recent)):.3f} deg', flush=True)
            sys.exit(0)
    node.create_subscription(PoseStamped, '/local/controller/pose_error', on_error, 10)
    end = time.monotonic() + float(sys.argv[1])
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
    print(f'not converged, best {best[0] * 1e3:.3f} mm', flush=True)
    sys.exit(1)
''')


def ip(*args):
    subprocess.run(['ip', *args], check=True, capture_output=True, text=True)


def rx_bytes(ns, dev):
    out = subprocess.run(['ip', '-n', ns, '-s', 'link', 'show', dev], check=True,
                         capture_output=True, text=True).stdout.split('\n')
    i = next(k for k, line in enumerate(out) if line.strip().startswith('RX:'))
    return int(out[i + 1].split()[0])


def test_two_sites_in_two_network_namespaces_converge_over_static_peers(tmp_path):
    tag = os.getpid() % 10000
    ns = (f'pdt{tag}a', f'pdt{tag}b')
    dev = (f'pdv{tag}a', f'pdv{tag}b')
    net = f'10.211.{os.getpid() % 250}'
    addr = (f'{net}.1', f'{net}.2')
    procs = []
    try:
        for n in ns:
            ip('netns', 'add', n)
        ip('link', 'add', dev[0], 'type', 'veth', 'peer', 'name', dev[1])
        for n, d, a in zip(ns, dev, addr):
            ip('link', 'set', d, 'netns', n)
            ip('-n', n, 'addr', 'add', f'{a}/24', 'dev', d)
            ip('-n', n, 'link', 'set', 'dev', d, 'multicast', 'off')
            ip('-n', n, 'link', 'set', d, 'up')
            ip('-n', n, 'link', 'set', 'lo', 'up')
        domain = 3 + 2 * (os.getpid() % 48)

        def env(peer):
            return {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'ROS_STATIC_PEERS': peer,
                    'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'}
        rx0 = rx_bytes(ns[0], dev[0])
        local = controller(domain, tmp_path, 'local', prefix=('ip', 'netns', 'exec', ns[0]),
                           env=env(addr[1]))
        remote = controller(domain, tmp_path, 'remote', prefix=('ip', 'netns', 'exec', ns[1]),
                            env=env(addr[0]))
        procs += [local, remote]
        script = tmp_path / 'observer.py'
        script.write_text(OBSERVER)
        e = dict(os.environ, ROS_DOMAIN_ID=str(domain), **env(addr[1]),
                 PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get('PYTHONPATH')])))
        # the observer's 240 s only catch a hang
        obs = subprocess.run(['ip', 'netns', 'exec', ns[0], sys.executable, str(script), '240'],
                             env=e, capture_output=True, text=True, timeout=300)
        rx = rx_bytes(ns[0], dev[0]) - rx0
        print(f'\ntwo hosts: {obs.stdout.strip()}; {rx / 1e6:.1f} MB received over the veth')
        assert obs.returncode == 0, (obs.stdout + obs.stderr + local.output()[-2000:]
                                     + remote.output()[-2000:])
        assert 'coupled' in local.output() and 'coupled' in remote.output()
        assert rx > 100_000                      # the poses crossed the veth pair
        for p in procs:
            assert p.stop() == 0, p.output()
    finally:
        for p in procs:
            p.stop()
        for n in ns:
            subprocess.run(['ip', 'netns', 'del', n], capture_output=True)
