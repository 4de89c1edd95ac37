"""The PHANTOM back-end: one device through OpenHaptics, its servo loop in the HD scheduler.

``PhantomDevice`` is a ``Device`` whose ``servo_loop`` runs the owner's tick inside the HD
scheduler's 1 kHz callback, one device frame per tick:

    hdBeginFrame -> joint + gimbal angles -> q (URDF convention) -> tick(n, t)
    -> torques (device convention, clamped, mN m) -> hdSetDoublev -> hdEndFrame -> hdGetError

Units and conventions (``pd_teleop.phantom_model``, ``docs/models.md``): the HD API gives angles
in rad with joint 3 the ABSOLUTE parallelogram angle (``device_to_urdf`` makes it the
relative elbow), takes torques in mN m on the device's joints (``urdf_to_device_torque``,
then x 1000), and gives ``HD_CURRENT_TRANSFORM`` as 16 doubles, column-major, translation
in mm at indices 12-14, in the HD frame (world = ``R_WORLD_FROM_HD`` HD).

Safety, all inside the callback:
* force output is enabled only after the first valid reading (finite angles);
* the device-joint torque is scaled, keeping its direction, so every joint stays within
  ``torque_limit`` (the URDF's effort limits; ``scale_to_limits``): a per-joint clip after
  the conversion to device joints would change the direction ``limit_torques`` kept;
* zero torque when the tick wrote no torque in this frame (a stale command), when it
  raised, when ``hdGetError`` reports an error after a frame (the device is then latched
  faulted: force output off, ``read_positions`` raises ``DeviceError``, until it is opened
  again), and on ``stop``.
"""
import contextlib
import ctypes
import threading
import time

import numpy as np

from pd_teleop.devices import hd_api as hd
from pd_teleop.devices.base import Device, DeviceError
from pd_teleop.phantom_model import R_WORLD_FROM_HD, device_to_urdf, urdf_to_device_torque
from pd_teleop.servo import PeriodStats, prepare_interpreter

MAX_BAD_FRAMES = 10      #: consecutive frames without valid angles that latch a fault
#: hdGetError codes that latch the device faulted: force errors (0x02xx: warm motors, max
#: force or velocity exceeded) and device/communication errors (0x03xx)
LATCHING = frozenset(range(0x0200, 0x0400))


def scale_to_limits(tau, limit):
    """tau (n,) scaled by the largest s in (0, 1] with |s tau_j| <= limit_j on every joint,
    keeping its direction (a per-joint clip would not): tau (0.3, 0.1), limit (0.15, 1.0)
    -> (0.15, 0.05)."""
    tau = np.asarray(tau, dtype=float)
    over = np.abs(tau) > limit
    if not over.any():
        return tau
    return tau * float(np.min(limit[over] / np.abs(tau[over])))
_schedulers = {'running': 0}  # users of this process's HD scheduler (one per process)


class PhantomDevice(Device):
    """One PHANTOM opened by ``name`` (of ``Phantom Configuration``; ``''``: the default).

    torque_limit (6,) [N m]: joint torque limits (device convention); library: libHD.so's
    path (``hd_api.load``); update_calibration: call hdUpdateCalibration(calibration_style)
    when the device asks (only with the arm in its reset position), else refuse to open it
    with a message saying what to do.
    """

    def __init__(self, name, torque_limit, library=None, update_calibration=False,
                 calibration_style=hd.HD_CALIBRATION_ENCODER_RESET):
        self.lib = lib = hd.load(library)
        self.name = name
        self.torque_limit = np.asarray(torque_limit, dtype=float)
        handle = lib.hdInitDevice(name.encode() if name else None)
        if handle == hd.HD_INVALID_HANDLE:
            try:
                hd.check(lib, f'hdInitDevice({name!r})')
                raise DeviceError(f'PHANTOM {name or "(default)"!r} could not be opened')
            except hd.HDError as exc:
                raise DeviceError(f'PHANTOM {name or "(default)"!r} not found or busy: {exc}') from exc
        self.handle = handle
        lib.hdMakeCurrentDevice(handle)
        state = lib.hdCheckCalibration()
        if state == hd.HD_CALIBRATION_NEEDS_UPDATE and update_calibration:
            lib.hdUpdateCalibration(calibration_style)   # the arm is in its reset position
            state = lib.hdCheckCalibration()
        if state != hd.HD_CALIBRATION_OK:
            lib.hdDisableDevice(handle)
            what = 'an update' if state == hd.HD_CALIBRATION_NEEDS_UPDATE else 'manual input'
            raise DeviceError(
                f'PHANTOM {name or "(default)"!r} needs calibrating ({what}, hdCheckCalibration '
                f'= 0x{state:04x}): put the arm in its reset position (Premium: the reset arm '
                f'fixture; with an inkwell, the stylus in the inkwell) and start again with '
                f"hd_update_calibration:=true, or calibrate with the vendor's tool")
        self.fault = None
        self._bad = 0                # consecutive frames without valid angles
        self._q = None               # URDF q of the current frame
        self._tau = None             # URDF torque written in the current frame
        self._force_on = False
        self.position_hd = None      #: wrist point from HD_CURRENT_TRANSFORM, world axes [m]
        self._in = ((ctypes.c_double * 3)(), (ctypes.c_double * 3)())    # joint, gimbal angles
        self._out = ((ctypes.c_double * 3)(), (ctypes.c_double * 3)())   # joint, gimbal torques
        self._transform = (ctypes.c_double * 16)()

    # --- Device --------------------------------------------------------------------------------
    def read_positions(self):
        if self.fault is not None:
            raise DeviceError(f'PHANTOM {self.name or "(default)"!r} fault: {self.fault}')
        if self._q is None:
            raise DeviceError('no valid PHANTOM reading yet')
        return self._q.copy()

    def write_torques(self, tau):
        self._tau = self.check_torques(tau)

    def reference_position(self):
        """The wrist point from HD_CURRENT_TRANSFORM (3,) [m], world axes (None before a frame)."""
        return self.position_hd

    def servo_loop(self, period, tick, name='servo', on_error=None, priority=0, spin=0.0):
        """The HD scheduler as the servo loop (``ServoLoop``'s interface); period must be 1 kHz.
        The scheduler times its frames itself: ``priority`` and ``spin`` do not apply."""
        if abs(period - 1e-3) > 1e-9:
            raise ValueError(f'the HD scheduler runs at 1 kHz; rate_hz must be 1000, got {1 / period}')
        return HDServoLoop(self, tick, on_error)

    def stop(self):
        loop = getattr(self, '_loop', None)
        if loop is not None:
            loop.stop()
        if self.handle is not None:
            self.lib.hdMakeCurrentDevice(self.handle)
            self.lib.hdDisable(hd.HD_FORCE_OUTPUT)
            self.lib.hdDisableDevice(self.handle)
            self.handle = None

    # --- inside the HD callback ------------------------------------------------------------------
    def _frame(self, tick, n, t_ns):
        """One device frame (HD scheduler thread). Returns the exception raised by tick, if any."""
        lib, h = self.lib, self.handle
        lib.hdBeginFrame(h)
        failure = None
        try:
            if self.fault is None:
                ja, ga = self._in
                lib.hdGetDoublev(hd.HD_CURRENT_JOINT_ANGLES, ja)
                lib.hdGetDoublev(hd.HD_CURRENT_GIMBAL_ANGLES, ga)
                lib.hdGetDoublev(hd.HD_CURRENT_TRANSFORM, self._transform)
                q_dev = np.array(list(ja) + list(ga))
                if np.all(np.isfinite(q_dev)):
                    self._q = device_to_urdf(q_dev)
                    self._bad = 0
                    m = self._transform
                    self.position_hd = R_WORLD_FROM_HD @ (np.array([m[12], m[13], m[14]]) * 1e-3)
                    if not self._force_on:           # force output after the first valid reading
                        lib.hdEnable(hd.HD_FORCE_OUTPUT)
                        self._force_on = True
                else:                                # no valid reading: no torque this frame
                    self._q = None
                    self._bad += 1
                    if self._bad >= MAX_BAD_FRAMES:
                        self.fault = f'{self._bad} frames in a row without valid angles {q_dev}'
            self._tau = None
            try:
                tick(n, t_ns)
            except Exception as exc:  # noqa: BLE001 - zero torque this frame; the owner decides
                failure = exc
            tau = np.zeros(6)
            if (failure is None and self._tau is not None and self.fault is None and self._force_on
                    and self._q is not None):
                tau = scale_to_limits(urdf_to_device_torque(self._tau), self.torque_limit)
            self._send(tau)
        finally:
            lib.hdEndFrame(h)
        try:
            hd.check(lib, 'the servo frame')
        except hd.HDError as exc:
            if exc.code in LATCHING:                 # force or device errors: latch at zero torque
                self.fault = str(exc)
            else:                                    # function/frame/scheduler: this frame only
                failure = failure or exc
        if self.fault is not None and self._force_on:
            lib.hdDisable(hd.HD_FORCE_OUTPUT)
            self._force_on = False
            failure = failure or DeviceError(f'PHANTOM fault: {self.fault}')
        return failure

    def _send(self, tau):
        mnm = tau * 1e3
        j, g = self._out
        j[:] = mnm[:3]
        g[:] = mnm[3:]
        self.lib.hdSetDoublev(hd.HD_CURRENT_JOINT_TORQUE, j)
        self.lib.hdSetDoublev(hd.HD_CURRENT_GIMBAL_TORQUE, g)


class HDServoLoop:
    """Runs ``tick`` in the HD scheduler's servo callback; ``ServoLoop``'s interface."""

    def __init__(self, device, tick, on_error=None):
        self.device, self.tick, self.on_error = device, tick, on_error
        self.stats = PeriodStats(1_000_000)
        self.scheduling = 'HD scheduler (1 kHz)'
        self.error = None
        self._n = 0
        self._last = None
        self._stopping = threading.Event()
        self._stopped = threading.Event()
        self._handle = None
        self._callback = hd.HDCallback(self._run)      # kept: the scheduler holds a raw pointer
        self._reported = set()

    def start(self):
        # The callback takes the GIL from whichever thread holds it: a short switch interval
        # bounds that wait (benchmarks/hd_callback_jitter.py), as in ServoLoop.
        prepare_interpreter()
        lib = self.device.lib
        self.device._loop = self
        lib.hdStartScheduler()
        hd.check(lib, 'hdStartScheduler')
        _schedulers['running'] += 1
        self._handle = lib.hdScheduleAsynchronous(self._callback, None, hd.HD_MAX_SCHEDULER_PRIORITY)

    def _run(self, data):
        """The HD callback: never lets an exception out (ctypes would return garbage)."""
        try:
            return self._serve()
        except BaseException as exc:  # noqa: BLE001 - zero torque, keep the scheduler sane
            with contextlib.suppress(Exception):
                self.device._send(np.zeros(6))
            self.error = exc
            return hd.HD_CALLBACK_CONTINUE

    def _serve(self):
        now = time.monotonic_ns()
        if self._last is not None:
            self.stats.add(now - self._last)
        self._last = now
        dev = self.device
        if self._stopping.is_set():                   # a last frame at zero torque, then done
            dev.lib.hdBeginFrame(dev.handle)
            dev._send(np.zeros(6))
            dev.lib.hdEndFrame(dev.handle)
            self._stopped.set()
            return hd.HD_CALLBACK_DONE
        failure = dev._frame(self.tick, self._n, now)
        if self._n % 1000 == 0:
            self.stats.sample_cpu(now)                 # the HD scheduler thread's CPU share
        self._n += 1
        if failure is not None and str(failure) not in self._reported:
            self._reported.add(str(failure))          # report each distinct error once
            self.error = failure
            if self.on_error is not None:
                self.on_error(failure)
        return hd.HD_CALLBACK_CONTINUE

    def stop(self, timeout=2.0):
        if self._handle is None or self._stopped.is_set():
            return
        self._stopping.set()
        self._stopped.wait(timeout)
        lib = self.device.lib
        lib.hdUnschedule(self._handle)
        _schedulers['running'] -= 1
        if _schedulers['running'] == 0:              # the last user of the process's scheduler
            lib.hdStopScheduler()
