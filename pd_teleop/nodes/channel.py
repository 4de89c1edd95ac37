"""``channel``: a network between the two sites, for the real nodes (``ros2 run pd_teleop channel``).

Relays each site's pose and link packets to the other with a constant delay, a random
jitter and a random loss, as a wide-area link would:

    /local/pose  -> delay, jitter, loss ->  /local/pose_delayed     (read by the remote site)
    /local/link  -> ...                 ->  /local/link_delayed
    /remote/pose -> ...                 ->  /remote/pose_delayed    (read by the local site)
    /remote/link -> ...                 ->  /remote/link_delayed

Point the sites at the relayed topics (``peer_pose_topic:=/local/pose_delayed`` on the
remote controller, and so on; ``demo --delay-ms D`` does it). Each message is held for
``delay_ms`` + U(0, ``jitter_ms``) ms after it arrived, then published as it came (raw CDR,
stamps untouched) in the order of its release time, so a jittered message can overtake an
older one (the receiving site drops it as reordered). A message is dropped with
probability ``loss``. QoS as the pose exchange (``QOS_LATEST``), but the channel's
subscriptions keep the last ``RELAY_DEPTH`` messages (several arrive between two ticks).
A thread of its own relays every ``tick_ms`` (the release resolution), taking the waiting
messages itself (``rclpy_api.PolledSubscription``: at several kHz an executor's callbacks
would fall behind and drop), timed on this process's monotonic clock.

``/diagnostics`` (1 Hz): relayed, dropped, queued, and the hold (median, max) per direction.
"""
import heapq
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile
from std_msgs.msg import Float64MultiArray

from pd_teleop.defaults import ROLES
from pd_teleop.params import Row, Table
from pd_teleop.ros.diagnostics import diagnostic_array
from pd_teleop.ros.parameters import NodeParameters
from pd_teleop.ros.qos import QOS_LATEST
from pd_teleop.ros.rclpy_api import PolledSubscription
from pd_teleop.ros.startup import spin
from pd_teleop.servo import raise_this_thread

#: messages the relay's subscriptions keep between two of its ticks (20 ms at 1 kHz)
RELAY_DEPTH = 20
QOS_RELAY = QoSProfile(reliability=QOS_LATEST.reliability, durability=QOS_LATEST.durability,
                       history=QOS_LATEST.history, depth=RELAY_DEPTH)
#: relayed per site: (suffix of the site's topic, message type)
STREAMS = (('pose', PoseStamped), ('link', Float64MultiArray))


def channel_table():
    ro = dict(live=False, consumer='node')
    return Table('ChannelParams', [
        Row('delay_ms', 0.0, 'constant delay of every message, each way', 'ms', consumer='node',
            lo=0.0, hi=10000.0),
        Row('jitter_ms', 0.0, 'extra delay, uniform in [0, jitter_ms], each message', 'ms',
            consumer='node', lo=0.0, hi=10000.0),
        Row('loss', 0.0, 'probability that a message is dropped', consumer='node', lo=0.0, hi=1.0),
        Row('seed', 0, 'seed of the jitter and loss draws (0: a random seed)', consumer='node',
            lo=0, hi=2 ** 31 - 1),
        Row('tick_ms', 1.0, 'release timer period (resolution of the delays)', 'ms', lo=0.05,
            hi=100.0, **ro),
        Row('suffix', '_delayed', "appended to a relayed topic's name", **ro),
        Row('sites', ROLES, 'namespaces whose pose and link topics are relayed', **ro),
        Row('priority', 45, 'SCHED_FIFO priority of the relay thread (root or CAP_SYS_NICE, else '
            'normal scheduling), below the servo threads (50) so it never delays them; 0: normal '
            'scheduling', lo=0, hi=99, **ro),
    ])


class Channel(Node):
    def __init__(self, **kwargs):
        super().__init__('channel', **kwargs)
        self.params = NodeParameters(self, channel_table())
        self.params.declare()
        v = self.params.start()
        self._apply(v, ('delay_ms', 'jitter_ms', 'loss', 'seed'))
        self._queue = []          # (release time, n, publisher, raw message, stream)
        self._n = 0
        self.counts, self._holds, self.relays, self._subs = {}, {}, {}, []
        for site in v.sites:
            for suffix, msg_type in STREAMS:
                src = f'/{site}/{suffix}'
                dst = src + v.suffix
                pub = self.create_publisher(msg_type, dst, QOS_LATEST)
                handle = lambda raw, pub=pub, src=src: self._on_message(raw, pub, src)  # noqa: E731
                sub = PolledSubscription(self, msg_type, src, handle, QOS_RELAY, raw=True)
                self._subs.append(sub)
                self.counts[src] = {'relayed': 0, 'dropped': 0}
                self._holds[src] = []
                self.relays[src] = dst
        self.params.on_change(self._apply)
        self._tick = v.tick_ms * 1e-3
        self._priority = v.priority
        self.scheduling = 'SCHED_OTHER'
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._relay, name='channel-relay', daemon=True)
        self._thread.start()
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(1.0, self._diagnostics)
        self.get_logger().info(
            'relaying ' + ', '.join(f'{a} -> {b}' for a, b in self.relays.items())
            + f': delay {v.delay_ms} ms, jitter {v.jitter_ms} ms, loss {v.loss}')

    def _apply(self, p, changes):
        """New delay, jitter, loss or seed: used for the messages arriving from now on."""
        self.delay_ms, self.jitter_ms, self.loss = p.delay_ms, p.jitter_ms, p.loss
        if 'seed' in changes:
            self.rng = np.random.default_rng(p.seed or None)

    def _on_message(self, raw, pub, src):
        now = time.monotonic()
        if self.loss and self.rng.random() < self.loss:
            self.counts[src]['dropped'] += 1
            return
        hold = self.delay_ms + (self.rng.uniform(0.0, self.jitter_ms) if self.jitter_ms else 0.0)
        heapq.heappush(self._queue, (now + hold * 1e-3, self._n, pub, raw, src, now))
        self._n += 1

    def _relay(self):
        """The relay thread: every tick take what arrived, release what is due."""
        # a starved relay adds delay the sites did not ask for
        self.scheduling = raise_this_thread(self._priority)
        if 'refused' in self.scheduling:
            self.get_logger().warn(f'relay thread: {self.scheduling}')
        deadline = time.monotonic()
        while not self._stop.is_set():
            for sub in self._subs:
                sub.take()
            self._release()
            deadline += self._tick
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                deadline = time.monotonic()       # fell behind: no burst to catch up

    def _release(self):
        now = time.monotonic()
        queue = self._queue
        while queue and queue[0][0] <= now:
            _, _, pub, raw, src, received = heapq.heappop(queue)
            pub.publish(raw)
            self.counts[src]['relayed'] += 1
            holds = self._holds[src]
            holds.append(now - received)
            if len(holds) > 2000:
                del holds[:1000]

    def _diagnostics(self):
        values = {'queued': str(len(self._queue)), 'scheduling': self.scheduling}
        for src, c in self.counts.items():
            values[f'{src} relayed'] = str(c['relayed'])
            values[f'{src} dropped'] = str(c['dropped'])
            holds = list(self._holds[src])          # the relay thread appends meanwhile
            if holds:
                values[f'{src} hold_median_ms'] = f'{np.median(holds) * 1e3:.3f}'
                values[f'{src} hold_max_ms'] = f'{np.max(holds) * 1e3:.3f}'
        self.pub_diag.publish(diagnostic_array(
            self, f'pd_teleop: {self.get_fully_qualified_name()}', 'channel', DiagnosticStatus.OK,
            f'delay {self.delay_ms} ms, jitter {self.jitter_ms} ms, loss {self.loss}', values))

    def close(self):
        """Stop the relay thread; queued messages are dropped."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._queue.clear()


def main(args=None):
    return spin(Channel, args)


if __name__ == '__main__':
    raise SystemExit(main())
