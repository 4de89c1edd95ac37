"""Everything of rclpy that is not its public API, in one module (``test/test_rclpy_api.py``).

Three things a real-time site needs that rclpy 7 (Jazzy) has no public call for:

* **A subscription no executor runs** (``PolledSubscription``). A servo loop takes its
  inputs itself each sample, so they never wait behind the executor's other work and the
  executor (holding the GIL the servo thread needs) is never woken at 1 kHz for them. The
  subscription's callback group never ``can_execute`` (``_NeverRun``), so every rclpy
  executor leaves it out of its wait set (``Executor._wait_for_ready_callbacks``), and
  ``take`` calls the handle's ``take_message`` as ``Executor._take_subscription`` does. The
  public alternative, a dedicated executor's ``spin_once(timeout_sec=0)``, measured 121 µs
  against 30 µs median for one PoseStamped. The endpoints stay on the node itself, so
  remappings apply to them as to others.
* **Who sent a message** (``sender=True``). rclpy 7's message info lacks the publisher's
  GID, which rmw's ``rmw_message_info_t`` has: such a subscription takes with
  ``rcl_take_serialized_message`` from rclpy's ``librcl.so`` (ctypes) and deserialises with
  ``rclpy.serialization``; the info then has ``publisher_gid`` (bytes, as
  ``Node.get_publishers_info_by_topic``'s ``endpoint_gid``). A layout mistake cannot couple
  a site to the wrong publisher: a GID no publisher of the graph has is an unknown sender.
* **The parameters given on the command line** (``parameter_overrides``), to refuse a
  misspelt one at start-up.

``check()`` verifies at import of a node that every internal used here exists, and fails
with one clear line naming it otherwise (an rclpy that changed under this module).
"""
import contextlib
import ctypes
import weakref

from rclpy.callback_groups import CallbackGroup
from rclpy.qos import HistoryPolicy
from rclpy.serialization import deserialize_message


class _NeverRun(CallbackGroup):
    """A callback group no executor runs: its subscriptions are taken by their owner."""

    def can_execute(self, entity):
        return False

    def beginning_execution(self, entity):
        return False

    def ending_execution(self, entity):
        pass


_GROUPS = weakref.WeakKeyDictionary()   # node -> its _NeverRun group


def check():
    """RuntimeError naming the first rclpy or rcl internal this module needs that is missing."""
    from rclpy.impl.implementation_singleton import rclpy_implementation as impl
    for name in ('take_message', 'pointer'):
        if not hasattr(impl.Subscription, name):
            raise RuntimeError(f'this rclpy has no Subscription.{name} (pd_teleop needs rclpy 7, '
                               'ROS 2 Jazzy: pd_teleop/ros/rclpy_api.py)')
    rcl, _ = _rcl()
    if not hasattr(rcl, 'rcl_take_serialized_message'):
        raise RuntimeError('librcl.so has no rcl_take_serialized_message')


def parameter_overrides(node):
    """{name: Parameter} given to ``node`` on its command line (``-p``, ``--params-file``)."""
    try:
        return dict(node._parameter_overrides)
    except AttributeError as exc:
        raise RuntimeError('this rclpy has no Node._parameter_overrides (pd_teleop needs rclpy '
                           '7, ROS 2 Jazzy: pd_teleop/ros/rclpy_api.py)') from exc


class PolledSubscription:
    """A subscription of ``node`` that no executor runs: only ``take`` takes from it (module
    docstring). callback(msg) (with ``sender``: callback(msg, info)) is the default handler;
    raw: CDR bytes instead of a message."""

    def __init__(self, node, msg_type, topic, callback, qos, raw=False, sender=False):
        group = _GROUPS.get(node)
        if group is None:
            group = _GROUPS[node] = _NeverRun()
        self.sub = node.create_subscription(msg_type, topic, callback, qos, callback_group=group,
                                            raw=raw)
        self.callback, self.raw, self.msg_type = callback, raw, msg_type
        q = self.sub.qos_profile
        #: a keep-last-1 subscription holds at most one: one take gives the newest, and the
        #: empty take that would confirm it (about 5 µs) is skipped
        self.limit = 1 if q.history == HistoryPolicy.KEEP_LAST and q.depth == 1 else float('inf')
        self._taker = _GidTaker(self) if sender else None

    @property
    def topic_name(self):
        return self.sub.topic_name

    @property
    def qos_profile(self):
        return self.sub.qos_profile

    def publisher_count(self):
        return self.sub.handle.get_publisher_count()

    def take(self, handle=None, limit=None):
        """Take what waits now (non-blocking, at most ``limit``: default all, or the one of a
        keep-last-1 subscription), each to handle(msg) (with ``sender``: handle(msg, info),
        info a dict: ``publisher_gid`` (bytes), ``source_timestamp`` and
        ``received_timestamp`` [ns, the rmw's clock], ``publication_sequence_number``), in
        arrival order. Returns how many were taken."""
        handle = handle or self.callback
        limit = self.limit if limit is None else limit
        take, nargs = (self.take_one, 1) if self._taker is None else (self._taker.take, 2)
        n = 0
        while n < limit:
            taken = take()
            if taken is None:
                break
            handle(*taken[:nargs])
            n += 1
        return n

    def take_one(self):
        """(message, rclpy's info dict: source and received timestamps, sequence numbers) of
        one waiting message, or None."""
        h = self.sub.handle
        with h:
            return h.take_message(self.msg_type, self.raw)

    def destroy(self, node):
        node.destroy_subscription(self.sub)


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
    with contextlib.suppress(OSError), open('/proc/self/maps') as maps:
        for line in maps:
            path = line.split()[-1]
            if path.endswith('/' + name):
                return path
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


class _GidTaker:
    """Takes from a subscription with the sender's GID (``rcl_take_serialized_message``, one
    reused buffer rcl grows as needed): ``take()`` gives (msg, info), None when nothing
    waits, RuntimeError if rcl reports an error."""

    def __init__(self, polled, capacity=1024):
        self.sub, self.raw, self.msg_type = polled.sub, polled.raw, polled.msg_type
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
        msg = data if self.raw else deserialize_message(data, self.msg_type)
        return msg, {
            'publisher_gid': bytes(info.publisher_gid.data),
            'source_timestamp': info.source_timestamp,
            'received_timestamp': info.received_timestamp,
            'publication_sequence_number': info.publication_sequence_number}

    def __del__(self):
        with contextlib.suppress(Exception):     # interpreter shutdown
            self.rcutils.rcutils_uint8_array_fini(ctypes.byref(self.buffer))
