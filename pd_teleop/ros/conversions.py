"""Message <-> array conversions: the one place ROS messages meet the math.

Poses travel as ``geometry_msgs/PoseStamped`` (position in metres, orientation with named
fields x, y, z, w); inside the package they are ``p`` (3,) and ``xi = [eta, bx, by, bz]``.
Twists and wrenches are ``[v; omega]`` and ``[f; m]`` (6,); joint states are read by joint
name. A non-finite value or a missing joint in a wrench or joint state raises ValueError
naming the field (nothing normalised silently); peer poses are judged by the site
(``pd_teleop.plausibility``).

The servo thread skips the message objects: ``PoseCdr`` packs a PoseStamped in CDR (which
``Publisher.publish`` also takes) and ``pose_from_cdr`` reads one, each well under a
microsecond against about 20 and 30 µs with the Python message; a ``CdrTemplate`` packs its
other messages in 2-3 µs against 20-60 µs, and the transforms of ``tf2_msgs/TFMessage`` (no
wheel has its Python class) for the recorder and the viewer. Tests check them byte for byte against
``rclpy.serialization``.
"""
import struct

import numpy as np
from geometry_msgs.msg import PoseStamped


def pose_to_msg(p, xi, stamp, frame_id):
    """PoseStamped from position p (3,) [m] and unit quaternion xi (4,); stamp a Time msg."""
    msg = PoseStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    pos, ori = msg.pose.position, msg.pose.orientation
    pos.x, pos.y, pos.z = (float(v) for v in p)
    ori.w, ori.x, ori.y, ori.z = (float(v) for v in xi)
    return msg


def msg_to_wrench(msg):
    """[f; m] (6,) [N, N m] from a WrenchStamped; ValueError on a non-finite value."""
    f, m = msg.wrench.force, msg.wrench.torque
    w = np.array([f.x, f.y, f.z, m.x, m.y, m.z], dtype=float)
    if not np.all(np.isfinite(w)):
        raise ValueError(f'non-finite values {w}')
    return w


def stamp_ns(stamp):
    """A ``builtin_interfaces/Time`` as integer nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def joint_values(msg, field, names):
    """A JointState field ('position' or 'effort') as an array in the order ``names``, matched
    by name (any order, extra joints ignored). ValueError with the reason if the field and
    the names differ in length, a joint is missing or a value is not finite."""
    values = getattr(msg, field)
    if len(values) != len(msg.name):
        raise ValueError(f'{len(msg.name)} names but {len(values)} {field} values')
    index = {n: i for i, n in enumerate(msg.name)}
    missing = [n for n in names if n not in index]
    if missing:
        raise ValueError(f'joints {missing} missing (got {list(msg.name)})')
    out = np.array([values[index[n]] for n in names], dtype=float)
    if not np.all(np.isfinite(out)):
        raise ValueError(f'non-finite {field} {out}')
    return out


# --- PoseStamped in CDR (XCDR1), for the servo thread ------------------------------------------
#: encapsulation header of plain CDR, little endian (the two options bytes are zero)
CDR_LE = b'\x00\x01\x00\x00'
_CDR_HEAD = {0: '>', 1: '<'}       # representation identifier (second byte): CDR_BE, CDR_LE
_POSE_TAIL = struct.Struct('<7d')   # position x, y, z; orientation x, y, z, w
_STAMP = object()                   # a CdrTemplate slot: the stamp's sec and nanosec


class CdrTemplate:
    """CDR bytes (XCDR1, little endian) of a message type whose strings and sequence lengths
    are fixed per publisher: the fixed bytes laid out once, ``pack`` fills in the stamp and
    the float64 values. Built field by field in the message's order: ``stamp()`` (int32 sec,
    uint32 nanosec), ``u32(v)``, ``string(s)`` (uint32 length with the NUL, the UTF-8 bytes,
    the NUL), ``f64(n)`` (n float64 per message; a sequence is ``u32(n)`` then ``f64(n)``),
    then ``finish()``. Alignment counts from the end of the 4-byte encapsulation header; an
    empty ``f64(0)`` adds no padding (as Fast CDR). Padding is zeros, its byte offsets in
    ``padding`` (rclpy leaves them uninitialised).
    """

    def __init__(self):
        self._fmt, self._slots, self._fixed = ['<'], [], bytearray(CDR_LE)
        self._off = 0                  # offset after the encapsulation header
        self.padding = set()           # byte offsets (in the whole buffer) of the padding
        self.stamped, self.n_values, self._struct = False, 0, None

    def _align(self, n):
        pad = -self._off % n
        self.padding.update(range(4 + self._off, 4 + self._off + pad))
        self._fixed += bytes(pad)
        self._off += pad

    def _flush(self):
        if self._fixed:
            self._fmt.append(f'{len(self._fixed)}s')
            self._slots.append(bytes(self._fixed))
            self._fixed = bytearray()

    def stamp(self):
        self._align(4)
        self._flush()
        self._fmt.append('iI')
        self._slots.append(_STAMP)
        self._off += 8
        self.stamped = True
        return self

    def u32(self, value):
        self._align(4)
        self._fixed += struct.pack('<I', value)
        self._off += 4
        return self

    def string(self, text):
        data = text.encode() + b'\0'
        self.u32(len(data))
        self._fixed += data
        self._off += len(data)
        return self

    def f64(self, n):
        if n:
            self._align(8)
            self._flush()
            self._fmt.append(f'{n}d')
            self._slots.append(int(n))          # a run of n values
            self._off += 8 * n
            self.n_values += n
        return self

    def finish(self):
        self._flush()
        self._struct = struct.Struct(''.join(self._fmt))
        self.size = self._struct.size
        return self

    def pack(self, values, stamp_ns=None):
        """CDR bytes with ``values`` (``n_values`` floats, a sequence or an array) in order,
        stamped ``stamp_ns`` [ns] (required with a stamp, ignored without)."""
        if isinstance(values, np.ndarray):
            values = values.tolist()                 # Python floats pack fastest
        if len(values) != self.n_values:
            raise ValueError(f'{len(values)} values for a message of {self.n_values}')
        args, i = [], 0
        for slot in self._slots:
            if slot is _STAMP:
                if stamp_ns is None:
                    raise ValueError('this message has a header: pack needs its stamp_ns')
                args += divmod(int(stamp_ns), 1_000_000_000)
            elif slot.__class__ is int:
                args += values[i:i + slot]
                i += slot
            else:
                args.append(slot)
        return self._struct.pack(*args)


class PoseCdr:
    """``geometry_msgs/PoseStamped`` with one fixed ``frame_id``, packed as CDR bytes: after
    the 4-byte encapsulation header, stamp sec int32, nanosec uint32, frame_id (uint32 length
    with the NUL, the bytes, NUL), zero padding to 8, then seven float64: position x, y, z and
    orientation x, y, z, w."""

    def __init__(self, frame_id):
        fid = frame_id.encode() + b'\0'
        pad = -(12 + len(fid)) % 8
        self.frame_id = frame_id
        self._struct = struct.Struct(f'<4siI I{len(fid)}s{pad}x 7d')
        self._fid = fid

    def pack(self, p, xi, stamp_ns):
        """CDR bytes of the pose p (3,) [m], xi = [eta, bx, by, bz], stamped stamp_ns [ns]."""
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        px, py, pz = p.tolist() if isinstance(p, np.ndarray) else p      # floats pack fastest
        w, x, y, z = xi.tolist() if isinstance(xi, np.ndarray) else xi
        return self._struct.pack(CDR_LE, sec, nanosec, len(self._fid), self._fid,
                                 px, py, pz, x, y, z, w)


def twist_cdr(frame_id):
    """``CdrTemplate`` of ``geometry_msgs/TwistStamped``: values [v; omega] (6) [m/s, rad/s]."""
    return CdrTemplate().stamp().string(frame_id).f64(6).finish()


def joint_state_cdr(names, fields, frame_id=''):
    """``CdrTemplate`` of ``sensor_msgs/JointState`` with ``names`` and the ``fields`` filled
    (of 'position', 'velocity', 'effort'; the others empty): values, one per joint in the
    order names, field after field in that order."""
    order = ('position', 'velocity', 'effort')
    if not fields or tuple(fields) != tuple(f for f in order if f in fields):
        raise ValueError(f"fields must be some of 'position', 'velocity', 'effort', in that "
                         f"order, got {fields!r}")
    t = CdrTemplate().stamp().string(frame_id).u32(len(names))
    for name in names:
        t.string(name)
    for field in order:
        count = len(names) if field in fields else 0
        t.u32(count).f64(count)
    return t.finish()


def float64_array_cdr(label, size):
    """``CdrTemplate`` of ``std_msgs/Float64MultiArray`` with one dimension (``label``,
    ``size``, stride ``size``, data_offset 0) and ``size`` values; no header, no stamp."""
    return (CdrTemplate().u32(1).string(label).u32(size).u32(size).u32(0).u32(size)
            .f64(size).finish())


def tf_message_cdr(pairs):
    """``CdrTemplate`` of ``tf2_msgs/TFMessage``: one ``TransformStamped`` per (parent, child)
    of ``pairs``, all with the one stamp; values ``tf_values``."""
    t = CdrTemplate().u32(len(pairs))
    for parent, child in pairs:
        t.stamp().string(parent).string(child).f64(7)
    return t.finish()


def tf_values(transforms):
    """``tf_message_cdr``'s values of [(parent, child, [t; xi])]: per transform the
    translation x, y, z [m] and the rotation x, y, z, w (xi = [eta, beta] reordered)."""
    return [float(v) for _, _, x in transforms for v in (x[0], x[1], x[2], x[4], x[5], x[6], x[3])]


def arrow_marker_cdr(p, xi, stamp_ns, frame_id, ns, rgba):
    """CDR of a ``visualization_msgs/Marker``: an arrow (6 cm, along x) at the pose p (3,) [m],
    xi = [eta, beta] in ``frame_id``, namespace ``ns``, colour rgba (4,) in [0, 1]."""
    from builtin_interfaces.msg import Time
    from rclpy.serialization import serialize_message
    from visualization_msgs.msg import Marker
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    pose = pose_to_msg(p, xi, Time(sec=sec, nanosec=nanosec), frame_id)
    m = Marker(header=pose.header, ns=ns, type=Marker.ARROW, action=Marker.ADD, pose=pose.pose)
    m.scale.x, m.scale.y, m.scale.z = 0.06, 0.006, 0.012
    m.color.r, m.color.g, m.color.b, m.color.a = (float(c) for c in rgba)
    return serialize_message(m)


def pose_from_cdr(data):
    """(stamp_ns, frame_id, p (px, py, pz), xi (eta, bx, by, bz)) of CDR PoseStamped bytes.

    ValueError naming what is wrong with a buffer that is not one: too short, an unknown
    encapsulation, a frame_id that runs past the end or lacks its NUL, bytes left over, a
    nanosec of 1e9 or more. The values are judged by the site (``plausibility.PoseCheck``).
    """
    n = len(data)
    if n < 16 or data[0] != 0 or data[1] not in _CDR_HEAD:
        raise ValueError(f'not a CDR PoseStamped ({n} bytes, header {bytes(data[:4]).hex()})')
    order = _CDR_HEAD[data[1]]
    sec, nanosec, length = struct.unpack_from(order + 'iII', data, 4)
    end = 16 + length
    if length < 1 or end > n or data[end - 1] != 0:
        raise ValueError(f'PoseStamped frame_id of length {length} does not fit {n} bytes')
    start = end + (-(end - 4) % 8)
    if n != start + 56:
        raise ValueError(f'PoseStamped of {n} bytes, expected {start + 56} for a frame_id of '
                         f'length {length}')
    if nanosec >= 1_000_000_000:
        raise ValueError(f'PoseStamped stamp nanosec {nanosec} is not below 1e9')
    try:
        frame_id = bytes(data[16:end - 1]).decode()
    except UnicodeDecodeError as exc:
        raise ValueError(f'PoseStamped frame_id is not UTF-8: {exc}') from None
    px, py, pz, x, y, z, w = (_POSE_TAIL if order == '<' else struct.Struct('>7d')).unpack_from(
        data, start)
    return sec * 1_000_000_000 + nanosec, frame_id, (px, py, pz), (w, x, y, z)
