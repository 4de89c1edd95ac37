"""The servo thread's own subscriptions: on the node, but never run by its executor.

A servo loop takes its peer's pose (and, with ``device:=topic``, its joint states) itself,
each sample, so its inputs never wait behind the executor's other work, and the executor
is never woken at 1 kHz for them (a woken executor holds the GIL the servo thread needs).

``servo_subscription`` puts a subscription in a ``ServoThreadGroup``: a callback group whose
``can_execute`` is always false, so every rclpy executor leaves it out of its wait set
(``Executor._wait_for_ready_callbacks`` filters entities by their group's ``can_execute``).
The servo thread then takes the waiting messages with ``take_latest``. The endpoints stay on
the node itself: one node per site in the ROS graph, with its parameter services, and
command-line remappings apply to these topics as to the others.

``take_latest`` takes with the subscription handle's ``take_message``, the call rclpy's own
executors make to take a message (``Executor._take_subscription``): rclpy has no public
non-blocking take. The public alternative, a dedicated executor's ``spin_once(timeout_sec=0)``,
costs about four times as much per sample (measured here: 121 µs against 30 µs median for
one PoseStamped), a tenth of the servo period. ``servo_subscription`` checks at start-up
that the call exists, so an rclpy without it fails at once with a clear error, never in
the loop.

Who sent a message: rclpy 7 (Jazzy) hands a message info without the publisher's GID
(``take_message`` returns ``source_timestamp``, ``received_timestamp``,
``publication_sequence_number``, ``reception_sequence_number`` only), although rmw's
``rmw_message_info_t`` has it. ``take_latest(..., with_info=True)`` therefore takes through
rcl itself, ``rcl_take_serialized_message`` from the ``librcl.so`` rclpy has loaded
(ctypes), and deserialises with ``rclpy.serialization``; the info then has
``publisher_gid`` (bytes, the GID ``Node.get_publishers_info_by_topic`` lists as
``endpoint_gid``). A layout mistake there cannot couple a site to the wrong publisher: a
GID that matches no publisher of the graph is an unknown sender (the site stays
decoupled).
"""
import ctypes

from rclpy.callback_groups import CallbackGroup
from rclpy.qos import HistoryPolicy
from rclpy.serialization import deserialize_message


class ServoThreadGroup(CallbackGroup):
    """A callback group no executor runs: its entities are served by the servo thread."""

    def can_execute(self, entity):
        return False

    def beginning_execution(self, entity):
        return False

    def ending_execution(self, entity):
        pass


def servo_subscription(node, msg_type, topic, callback, qos, raw=False):
    """A subscription of ``node`` that no executor runs: only ``take_latest`` takes from it
    (the servo thread, or a timer of the node that needs each message's sender: the peer
    model, ``pd_teleop.ros.peer_model``)."""
    group = getattr(node, '_servo_thread_group', None)
    if group is None:
        group = node._servo_thread_group = ServoThreadGroup()
    sub = node.create_subscription(msg_type, topic, callback, qos, callback_group=group, raw=raw)
    if not callable(getattr(sub.handle, 'take_message', None)):
        raise RuntimeError('this rclpy has no Subscription.handle.take_message (the take of '
                           "rclpy's executors); pd_teleop needs rclpy 7 (ROS 2 Jazzy)")
    return sub


def take_latest(sub, handle=None, with_info=False):
    """Take every message waiting on ``sub`` now (non-blocking), each to handle(msg) (default:
    the subscription's callback), in arrival order. Returns how many were taken.

    A subscription that keeps the last sample only (``KEEP_LAST``, depth 1: ``QOS_LATEST``)
    holds at most one: one take gives the newest, and the empty take that would confirm it
    (about 5 µs) is skipped; a sample arriving after the take is taken next time.

    with_info: handle(msg, info) with info a dict: ``publisher_gid`` (bytes),
    ``source_timestamp`` and ``received_timestamp`` [ns, the rmw's clock],
    ``publication_sequence_number`` (``GidTaker``).
    """
    handle = handle or sub.callback
    limit = getattr(sub, '_take_limit', None)
    if limit is None:
        qos = sub.qos_profile
        limit = sub._take_limit = (1 if qos.history == HistoryPolicy.KEEP_LAST and qos.depth == 1
                                   else float('inf'))
    n = 0
    if with_info:
        taker = getattr(sub, '_gid_taker', None)
        if taker is None:
            taker = sub._gid_taker = GidTaker(sub)
        while n < limit:
            taken = taker.take()
            if taken is None:
                return n
            handle(*taken)
            n += 1
        return n
    while n < limit:
        with sub.handle:
            taken = sub.handle.take_message(sub.msg_type, sub.raw)
        if taken is None:
            return n
        handle(taken[0])
        n += 1
    return n


#: RMW_GID_STORAGE_SIZE of rmw 7 (Jazzy); checked against the graph's endpoint GIDs in tests
GID_SIZE = 16
RCL_RET_OK, RCL_RET_SUBSCRIPTION_TAKE_FAILED = 0, 401


class _Allocator(ctypes.Structure):          # rcutils_allocator_t
    _fields_ = [('allocate', ctypes.c_void_p), ('deallocate', ctypes.c_void_p),
                ('reallocate', ctypes.c_void_p), ('zero_allocate', ctypes.c_void_p),
                ('state', ctypes.c_void_p)]


class _Uint8Array(ctypes.Structure):         # rcutils_uint8_array_t = rcl_serialized_message_t
    _fields_ = [('buffer', ctypes.POINTER(ctypes.c_uint8)), ('buffer_length', ctypes.c_size_t),
                ('buffer_capacity', ctypes.c_size_t), ('allocator', _Allocator)]


class _Gid(ctypes.Structure):                # rmw_gid_t
    _fields_ = [('implementation_identifier', ctypes.c_char_p),
                ('data', ctypes.c_uint8 * GID_SIZE)]


class _MessageInfo(ctypes.Structure):        # rmw_message_info_t
    _fields_ = [('source_timestamp', ctypes.c_int64), ('received_timestamp', ctypes.c_int64),
                ('publication_sequence_number', ctypes.c_uint64),
                ('reception_sequence_number', ctypes.c_uint64),
                ('publisher_gid', _Gid), ('from_intra_process', ctypes.c_bool)]


def _loaded_library(name):
    """The path of ``name`` as this process loaded it (rclpy's own copy), else ``name``."""
    try:
        with open('/proc/self/maps') as maps:
            for line in maps:
                path = line.split()[-1]
                if path.endswith('/' + name):
                    return path
    except OSError:
        pass
    return name


_RCL = None


def _rcl():
    global _RCL
    if _RCL is None:
        rcl = ctypes.CDLL(_loaded_library('librcl.so'))
        rcutils = ctypes.CDLL(_loaded_library('librcutils.so'))
        rcl.rcl_take_serialized_message.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Uint8Array),
                                                    ctypes.POINTER(_MessageInfo), ctypes.c_void_p]
        rcl.rcl_take_serialized_message.restype = ctypes.c_int
        rcutils.rcutils_get_default_allocator.restype = _Allocator
        rcutils.rcutils_uint8_array_init.argtypes = [ctypes.POINTER(_Uint8Array), ctypes.c_size_t,
                                                     ctypes.POINTER(_Allocator)]
        rcutils.rcutils_uint8_array_init.restype = ctypes.c_int
        rcutils.rcutils_uint8_array_fini.argtypes = [ctypes.POINTER(_Uint8Array)]
        rcutils.rcutils_uint8_array_fini.restype = ctypes.c_int
        _RCL = (rcl, rcutils)
    return _RCL


class GidTaker:
    """Takes from a subscription with the sender's GID: ``rcl_take_serialized_message``.

    One reused serialised buffer (rcl grows it as needed); ``take()`` returns
    (msg, info) or None when nothing waits. RuntimeError if rcl reports an error.
    """

    def __init__(self, sub, capacity=1024):
        self.sub = sub
        self.rcl, self.rcutils = _rcl()
        self.buffer = _Uint8Array()
        allocator = self.rcutils.rcutils_get_default_allocator()
        if self.rcutils.rcutils_uint8_array_init(ctypes.byref(self.buffer), capacity,
                                                 ctypes.byref(allocator)) != RCL_RET_OK:
            raise RuntimeError('rcutils_uint8_array_init failed')
        self.info = _MessageInfo()
        self._args = (ctypes.byref(self.buffer), ctypes.byref(self.info), None)

    def take(self):
        with self.sub.handle:
            ret = self.rcl.rcl_take_serialized_message(self.sub.handle.pointer, *self._args)
        if ret == RCL_RET_SUBSCRIPTION_TAKE_FAILED:
            return None
        if ret != RCL_RET_OK:
            raise RuntimeError(f'rcl_take_serialized_message failed on {self.sub.topic_name} '
                               f'(rcl_ret_t {ret})')
        data = ctypes.string_at(self.buffer.buffer, self.buffer.buffer_length)
        info = self.info
        msg = data if self.sub.raw else deserialize_message(data, self.sub.msg_type)
        return msg, {
            'publisher_gid': bytes(info.publisher_gid.data),
            'source_timestamp': info.source_timestamp,
            'received_timestamp': info.received_timestamp,
            'publication_sequence_number': info.publication_sequence_number}

    def __del__(self):
        try:
            self.rcutils.rcutils_uint8_array_fini(ctypes.byref(self.buffer))
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
