"""Is a peer pose plausible? The checks a pose passes before a site couples to it.

Every pose from the network is untrusted: a site couples only to a pose that is

    finite        p (3,) [m] and xi (4,) all finite                      cause 'non_finite'
    unit          | |xi| - 1 | <= unit_tolerance (never normalised)    cause 'not_unit'
    in its frame  frame_id equal to the expected one ('world')           cause 'frame'
    within reach  |p - c| <= r + margin, c and r of the peer arm's URDF  cause 'reach'
    reachable     |p - p_last| <= v_max dt + slack and
                  angle(xi_last* (x) xi) <= omega_max dt + slack,
                  dt the time since the last accepted pose               cause 'speed'
    in order      stamp >= the last accepted stamp                       cause 'reordered'
    not ahead     stamp <= the local clock + future_tolerance, and ahead of
                  the stream's own recent lead by at most STREAM_SLACK   cause 'future'

``PoseCheck.check`` returns None (accepted: it becomes the reference of the next checks) or
the cause. A refused pose changes nothing, so it never poisons the acceptance of genuine
ones: a far-future stamp is refused before it could become the reference of the order
check, and a jump is measured from the last *accepted* pose. The reference expires after
``expiry`` seconds (the site's ``peer_timeout``): a peer silent that long may be anywhere
in its reach, or restarted with its clock behind.

dt of the speed check is the reception interval (own monotonic clock [s]), never the stamp
interval, which the sender writes: a stamp cannot widen what a pose may jump (delivery
bunching two poses together is covered by the jump's slack: at the fastest plausible speed
a 1 kHz stream moves 3 mm a sample, the slack is 5 mm). Stamps are the peer's wall clock
[ns] and the future check compares them with the local wall clock: the two sites' clocks
must agree within ``future_tolerance`` (NTP, chrony). Within that tolerance a pose must not
run ahead of its own stream either: its lead (stamp minus the local clock at reception) may
exceed the median lead of the stream's recent accepted poses by at most ``STREAM_SLACK``
(delivery only delays a pose, it never makes one early), so a run of poses stamped ahead,
even from the pinned sender, is refused and cannot push the genuine stream out as
"reordered". A peer whose clock steps forward further than that is refused until its
reference expires (``expiry``: the site decouples, then couples again through its ramp).

The reach of a serial arm from its first joint is at most the sum of the lengths of the
joint placements after it and of the end-effector frame's (``reach_of``). Pure numpy and
pinocchio model data; no ROS.
"""
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from . import quaternion as quat

#: refusal causes, in the order the checks run
CAUSES = ('non_finite', 'not_unit', 'frame', 'reach', 'speed', 'reordered', 'future')

UNIT_TOLERANCE = quat.UNIT_TOLERANCE   #: | |xi| - 1 | accepted [-] (as the law's check)
REACH_MARGIN = 0.05        #: added to the URDF's reach [m]
MAX_SPEED = 3.0            #: fastest plausible end-effector speed [m/s]
MAX_RATE = 30.0            #: fastest plausible end-effector rotation [rad/s]
JUMP_SLACK = 0.005         #: position jump accepted regardless of dt [m] (and /0.1 m as rad)
FUTURE_TOLERANCE = 0.1     #: a stamp this far ahead of the local clock is still accepted [s]
STREAM_SLACK = 0.01        #: a stamp this far ahead of its stream's median lead is accepted [s]
STREAM_WINDOW = 256        #: accepted poses the stream's median lead is taken over


@dataclass(frozen=True)
class Reach:
    """A sphere the end-effector cannot leave: centre (3 floats) [m] in the arm's world frame,
    radius [m]."""

    centre: tuple
    radius: float


def reach_of(kin, margin=REACH_MARGIN):
    """The ``Reach`` of an ``ArmKinematics`` arm (its URDF) plus ``margin`` [m].

    Centre: the first joint of the chain to the end-effector frame, in the world frame (the
    URDF's base_link); radius: the sum of |translation| of every later joint placement and
    of the end-effector frame's placement in its joint, an upper bound of |p(q) - centre|
    for every q of a serial chain. For the PHANTOM URDFs: centre (-0.21, 0, 0.21) m,
    radius 0.42 m (+ margin).
    """
    model = kin.model
    frame = model.frames[kin.ee_id]
    chain, j = [], frame.parentJoint
    while j > 0:
        chain.append(j)
        j = model.parents[j]
    chain.reverse()
    if not chain:
        raise ValueError('the end-effector frame is not moved by any joint')
    centre = model.jointPlacements[chain[0]].translation.copy()   # its parent is the world
    radius = sum(float(np.linalg.norm(model.jointPlacements[k].translation)) for k in chain[1:])
    radius += float(np.linalg.norm(frame.placement.translation))
    return Reach(tuple(float(c) for c in centre), radius + float(margin))


@dataclass(frozen=True)
class Accepted:
    """The reference of the next checks: p (3,) [m], xi (4,) (float tuples), received [s],
    stamp [ns]."""

    p: tuple
    xi: tuple
    received: float
    stamp_ns: int


def turn_angle(xi, xi_ref):
    """``quat.angle(quat.disparity(xi, xi_ref))`` on two 4-tuples [rad], in [0, pi].

    For xi (x) xi_ref* the scalar part is eta eta_r + beta . beta_r and the vector part
    eta_r beta - eta beta_r - beta x beta_r, whose two terms are orthogonal: its norm needs
    no product to be formed.
    """
    w, x, y, z = xi
    a, b, c, d = xi_ref
    s = w * a + x * b + y * c + z * d
    u, v, r = a * x - w * b, a * y - w * c, a * z - w * d
    cx, cy, cz = y * d - z * c, z * b - x * d, x * c - y * b
    return 2.0 * math.atan2(math.sqrt(u * u + v * v + r * r + cx * cx + cy * cy + cz * cz), abs(s))


class PoseCheck:
    """The plausibility checks of the module docstring, with the last accepted pose.

    Parameters
    ----------
    frame_id : expected frame of the poses (None: not checked, e.g. the offline experiment).
    reach : a ``Reach`` (None: not checked).
    max_speed [m/s], max_rate [rad/s], slack [m]: the speed check (max_speed None: off).
    future_tolerance [s]: the stamp check against the local clock (None: off).
    unit_tolerance [-]; expiry [s]: the reference is forgotten after this long.
    """

    def __init__(self, frame_id=None, reach=None, max_speed=MAX_SPEED, max_rate=MAX_RATE,
                 slack=JUMP_SLACK, future_tolerance=FUTURE_TOLERANCE,
                 unit_tolerance=UNIT_TOLERANCE, expiry=0.25):
        self.frame_id = frame_id
        self.reach = reach
        self.max_speed = max_speed
        self.max_rate = max_rate
        self.slack = float(slack)
        self.future_tolerance = future_tolerance
        self.unit_tolerance = float(unit_tolerance)
        self.expiry = float(expiry)
        self.last = None           #: the last accepted pose (``Accepted``) or None
        self.detail = ''           #: the numbers behind the last refusal (for the log)
        self._leads = deque(maxlen=STREAM_WINDOW)   # stamp - local clock of accepted poses [ns]
        self._lead_ref = None      # their median, refreshed every 64 accepted poses [ns]
        self._accepted = 0

    def forget(self):
        """Drop the reference (the next pose is checked on its own) and the stream's lead."""
        self.last = None
        self._leads.clear()
        self._lead_ref = None

    def check(self, p, xi, stamp_ns, t, frame_id=None, now_ns=None):
        """None if the pose is plausible (it becomes the reference), else its cause.

        p (3,) [m], xi (4,) [eta, bx, by, bz] as received (not normalised), stamp_ns the
        pose's stamp [ns], t its reception time [s] (owner's monotonic clock), frame_id its
        header frame, now_ns the local wall clock [ns] (None: the stamp is not compared).
        ``detail`` then says what was wrong, with plain numbers.
        """
        # scalars throughout: this runs in the servo thread for every peer pose
        try:
            if len(p) != 3 or len(xi) != 4:
                raise TypeError
            px, py, pz = map(float, p)
            w, x, y, z = map(float, xi)
        except (TypeError, ValueError):
            return self._refuse('non_finite', f'p {p!r}, xi {xi!r} (expected 3 and 4 numbers)')
        # a NaN or an infinity makes the sum non-finite; a finite sum needs no other test
        if not math.isfinite(px + py + pz + w + x + y + z) and not all(
                map(math.isfinite, (px, py, pz, w, x, y, z))):
            return self._refuse('non_finite', f'p {[px, py, pz]}, xi {[w, x, y, z]}')
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        if abs(norm - 1.0) > self.unit_tolerance:
            return self._refuse('not_unit', f'|xi| = {norm:.6g} (tolerance {self.unit_tolerance:g})')
        if self.frame_id is not None and frame_id != self.frame_id:
            return self._refuse('frame', f'frame_id {frame_id!r}, expected {self.frame_id!r}')
        pt = (px, py, pz)
        if self.reach is not None:
            dist = math.dist(pt, self.reach.centre)
            if dist > self.reach.radius:
                return self._refuse('reach', f'{dist:.4g} m from the arm\'s base, reach '
                                    f'{self.reach.radius:.4g} m')
        stamp_ns = int(stamp_ns)
        last = self.last
        if last is not None and t - last.received > self.expiry:
            self.forget()
            last = None
        lead = None
        if self.future_tolerance is not None and now_ns is not None:
            lead = stamp_ns - int(now_ns)
            if lead * 1e-9 > self.future_tolerance:
                return self._refuse('future', f'stamp {lead * 1e-9:.4g} s ahead of the local clock '
                                    f'(tolerance {self.future_tolerance:g} s)')
            ref = self._lead_ref
            if ref is not None and (lead - ref) * 1e-9 > STREAM_SLACK:
                return self._refuse('future', f'stamp {(lead - ref) * 1e-9:.4g} s ahead of its '
                                    f"stream's recent median (tolerance {STREAM_SLACK:g} s)")
        if last is not None:
            if stamp_ns < last.stamp_ns:
                return self._refuse('reordered', f'stamp {(last.stamp_ns - stamp_ns) * 1e-9:.4g} s '
                                    'older than the last accepted')
            if self.max_speed is not None:
                dt = max(t - last.received, 0.0)
                jump = math.dist(pt, last.p)
                allowed = self.max_speed * dt + self.slack
                turn = turn_angle((w, x, y, z), last.xi)
                allowed_turn = self.max_rate * dt + self.slack / 0.1
                if jump > allowed or turn > allowed_turn:
                    return self._refuse('speed', f'jump {jump:.4g} m, {turn:.4g} rad in {dt:.4g} s '
                                        f'(at most {allowed:.4g} m, {allowed_turn:.4g} rad)')
        self.last = Accepted(pt, (w, x, y, z), t, stamp_ns)
        if lead is not None:
            leads = self._leads
            leads.append(lead)
            self._accepted += 1
            if len(leads) >= 16 and (self._lead_ref is None or self._accepted % 64 == 0):
                self._lead_ref = sorted(leads)[len(leads) // 2]
        return None

    def _refuse(self, cause, detail):
        self.detail = detail
        return cause
