"""A site's servo loop in a process of its own, which no executor shares (optional design).

    python -m pd_teleop.servo_process --role local [--seconds 60] [--warmup 2] [--stats out.json]

The ``controller`` node runs its servo loop in a thread beside the node's executor: both
share one interpreter lock, so every executor wake-up (diagnostics, parameter services,
discovery, the DDS listener's Python callbacks) can delay a servo sample. This module is
the other design, measured by ``benchmarks/bench.py`` (part ``isolated``) beside the
controller in the same run: the core of its per-sample work (``SiteCore`` with the MuJoCo
device at ``PHYSICS_DT`` and the shipped gains: read, step, publish the own
``PoseStamped``, take the newest peer pose, act, physics) in a
process whose only Python thread besides the servo thread sleeps. ROS is used for the pose
exchange only (a node without parameter services or rosout, its peer subscription in the
servo-thread callback group, ``pd_teleop.ros.servo_io``), never spun.

What it does not do (the controller does): parameters, services, diagnostics, the 100 Hz
state topics. How it would be wired into the controller (``servo_process:=true``): the
controller node keeps its parameters, services and diagnostics and starts this process
with the validated structural parameters; the queued changes it now hands to the servo
thread (``_pending``) go through a ``multiprocessing`` queue instead, drained at the start
of each sample exactly as now; the servo process publishes the pose topics itself and
writes its period statistics and the last sample's state into shared memory
(``multiprocessing.shared_memory``: a few float64 rows, replaced whole each sample under
a sequence counter) that the node's 1 Hz diagnostics and decimated topics read. A dead
child (``Process.is_alive`` in the 1 Hz watchdog) is a failed servo loop: the node exits,
and the child, which owns the device, leaves zero torque on its own shutdown path.

On exit (``--seconds`` elapsed, SIGINT or SIGTERM) the device is left at zero torque and
the statistics after the warm-up are written as JSON to ``--stats`` (or printed).
"""
import argparse
import json
import signal
import sys
import threading
import time

import rclpy
from geometry_msgs.msg import PoseStamped

from pd_teleop.defaults import Q0, ROLES, SCENE, SHIPPED_GAINS, SHIPPED_LAMBDA, URDF, peer_of
from pd_teleop.devices.mujoco_sim import MujocoDevice
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.resources import data_path
from pd_teleop.ros.conversions import PoseCdr, pose_from_cdr
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.servo_io import servo_subscription, take_latest
from pd_teleop.servo import LatencyStats, PeriodStats, ServoLoop
from pd_teleop.site import SiteCore


class ServoProcess:
    """One site's servo loop and its pose exchange; no executor, no parameters."""

    def __init__(self, role, rate_hz=1000.0, priority=50, context=None, spin=0.0):
        self.role, self.dt = role, 1.0 / rate_hz
        self.node = rclpy.create_node('servo', namespace=f'/{role}', context=context,
                                      start_parameter_services=False, enable_rosout=False)
        kin = ArmKinematics(data_path('urdf', URDF[role]))
        self.device = MujocoDevice(SCENE[role], Q0[role])   # as the live nodes
        k, d = SHIPPED_GAINS[role]                 # as config/<role>.yaml, the controller's
        self.core = SiteCore(self.device, kin, role, k, d, SHIPPED_LAMBDA, self.dt,
                             self.device.torque_limit)
        self.pub = self.node.create_publisher(PoseStamped, 'pose', QOS_LATEST)
        self.sub = servo_subscription(self.node, PoseStamped, f'/{peer_of(role)}/pose',
                                      self._on_peer, QOS_LATEST, raw=True)
        self.cdr = PoseCdr('world')                # CDR bytes in and out, as the controller
        self.peer_latency = LatencyStats()
        self.rejected = 0
        self.device.start()
        self.loop = ServoLoop(self.dt, self._tick, name=f'{role}-servo-process', priority=priority,
                              spin=spin)

    def _on_peer(self, data):
        try:
            stamp, frame_id, p, xi = pose_from_cdr(data)
        except ValueError:
            self.rejected += 1
            return
        now_ns = time.time_ns()
        if self.core.offer_peer(p, xi, stamp, time.monotonic(), frame_id=frame_id,
                                now_ns=now_ns) is None:
            self.peer_latency.add(now_ns - stamp)
        else:
            self.rejected += 1

    def _tick(self, n, t_ns):
        core = self.core
        now = time.monotonic()
        pose = core.sense(now)
        if pose is not None:
            self.pub.publish(self.cdr.pack(pose[0], pose[1], time.time_ns()))
        take_latest(self.sub)
        core.act(now)
        core.sync()

    def reset_stats(self):
        """Start the statistics afresh (after a warm-up); the servo thread adds to the new ones."""
        self.loop.stats = PeriodStats(self.loop.period_ns)
        self.peer_latency = LatencyStats()

    def summary(self):
        st = self.loop.stats.summary()
        st.update({f'peer_latency_{k}': v for k, v in self.peer_latency.summary().items()},
                  coupled=self.core.coupled, scheduling=self.loop.scheduling,
                  rejected_peer_poses=self.rejected, error=repr(self.loop.error) if self.loop.error else None)
        return st

    def close(self):
        self.loop.stop()
        try:
            self.core.zero_torque()
        finally:
            self.device.stop()
            self.node.destroy_node()


def main(argv=None):
    ap = argparse.ArgumentParser(prog='servo_process', description=__doc__.splitlines()[0])
    ap.add_argument('--role', required=True, choices=ROLES)
    ap.add_argument('--seconds', type=float, default=float('inf'), help='run time after the warm-up')
    ap.add_argument('--warmup', type=float, default=2.0,
                    help='seconds before the statistics start (and, with --wait-coupled, '
                    'until coupled to the peer, at most 60 s more)')
    ap.add_argument('--wait-coupled', action='store_true')
    ap.add_argument('--priority', type=int, default=50, help='SCHED_FIFO priority if permitted')
    ap.add_argument('--spin-us', type=float, default=0.0,
                    help="busy wait before each deadline [µs] (the controller's servo_spin_us)")
    ap.add_argument('--stats', default=None, help='write the statistics (JSON) to this file')
    args, ros_args = ap.parse_known_args(argv)
    rclpy.init(args=['servo_process', *ros_args])
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    sp = ServoProcess(args.role, priority=args.priority, spin=args.spin_us * 1e-6)
    try:
        sp.loop.start()
        print(f'servo_process: {args.role} servo loop running ({sp.loop.scheduling})', flush=True)
        waited = stop.wait(args.warmup)
        end = time.monotonic() + 60.0
        while args.wait_coupled and not waited and not sp.core.coupled and time.monotonic() < end:
            waited = stop.wait(0.05)
        if not waited:
            sp.reset_stats()
            stop.wait(args.seconds if args.seconds != float('inf') else None)
    finally:
        sp.loop.stop()
        text = json.dumps(sp.summary(), indent=2)     # before close() zeroes the coupling
        sp.close()
        if args.stats:
            with open(args.stats, 'w') as f:
                f.write(text + '\n')
        else:
            print(text)
        rclpy.try_shutdown()
    return 1 if sp.loop.error else 0


if __name__ == '__main__':
    sys.exit(main())
