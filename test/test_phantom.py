"""The PHANTOM back-end against a test double of libHD.so built here with the system compiler."""
import ctypes
import time

import numpy as np
import pytest

from pd_teleop.devices import hd_api as hd
from pd_teleop.devices import DeviceError
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.phantom_model import R_WORLD_FROM_HD
from pd_teleop.devices.openhaptics import PhantomDevice
from pd_teleop_sim.models import LOCAL_URDF, urdf_path

LIMITS = np.array([1.72, 1.44, 1.44, 0.188, 0.188, 0.048])
ON = [10.0, 0.0, 10.0, 10.0, 10.0, 10.0]         # 0.01 N m on every model joint, in mN m


@pytest.fixture
def double(libhd):
    lib = hd.load(str(libhd))
    lib.hdDoubleReset()
    return lib


def c6(values):
    return (ctypes.c_double * 6)(*values)


def applied(lib, h=0):
    out = (ctypes.c_double * 6)()
    lib.hdDoubleGetApplied(h, out)
    return np.array(out)


def frames(lib, n=5, timeout=5.0):
    """Wait until the double has served n more frames (a deadline, not a fixed sleep)."""
    start = lib.hdDoubleFrames(0)
    end = time.monotonic() + timeout
    while lib.hdDoubleFrames(0) < start + n:
        assert time.monotonic() < end, 'the HD scheduler stopped serving frames'
        time.sleep(0.001)


def run(dev, tick, lib, n=5, on_error=None):
    loop = dev.servo_loop(1e-3, tick, on_error=on_error)
    loop.start()
    frames(lib, n)
    return loop


def test_a_missing_or_foreign_library_is_a_clear_error(tmp_path):
    with pytest.raises(hd.HDLibraryError, match='nope/libHD.so.*hd_library'):
        hd.load(str(tmp_path / 'nope' / 'libHD.so'))
    with pytest.raises(hd.HDLibraryError, match='is not the OpenHaptics HD API'):
        hd.load('libm.so.6')


def test_the_error_struct_comes_back_by_value_with_its_text(double):
    double.hdMakeCurrentDevice(99)                        # no such handle: HD_BAD_HANDLE
    with pytest.raises(hd.HDError, match='0x0104 .Bad handle') as err:
        hd.check(double, 'a test')
    assert err.value.code == 0x0104 and 'during a test' in str(err.value)
    hd.check(double)                                      # hdGetError cleared it
    assert double.hdInitDevice(b'left') != hd.HD_INVALID_HANDLE  # unsigned handles, by name
    assert double.hdInitDevice(b'left') == hd.HD_INVALID_HANDLE  # busy: 0xFFFFFFFF, not 0x104
    with pytest.raises(hd.HDError, match='0x0301'):
        hd.check(double)


def test_missing_device_and_calibration_are_refused_with_the_reason(double, libhd):
    double.hdDoubleSetMissing(1)
    with pytest.raises(DeviceError, match="'left' not found or busy.*Communication error"):
        PhantomDevice('left', LIMITS, library=str(libhd))
    double.hdDoubleSetMissing(0)
    double.hdDoubleSetCalibration(hd.HD_CALIBRATION_NEEDS_MANUAL_INPUT)
    with pytest.raises(DeviceError, match='needs calibrating.*reset position'):
        PhantomDevice('left', LIMITS, library=str(libhd))
    double.hdDoubleSetCalibration(hd.HD_CALIBRATION_NEEDS_UPDATE)
    with pytest.raises(DeviceError, match='needs calibrating .an update'):
        PhantomDevice('left', LIMITS, library=str(libhd))
    PhantomDevice('right', LIMITS, library=str(libhd), update_calibration=True).stop()


def test_units_conventions_and_clamping(double, libhd):
    dev = PhantomDevice('left', LIMITS, library=str(libhd))
    double.hdDoubleSetAngles(0, c6([0.1, 0.2, 0.5, 0.3, -0.2, 0.1]))   # joint 3 absolute
    seen = []
    tau = {'now': np.array([0.01, 0.5, 0.2, 0.01, 0.02, 0.005])}

    def tick(n, t):
        seen.append(dev.read_positions())
        dev.write_torques(tau['now'])
    loop = run(dev, tick, double)
    first = seen[0]
    np.testing.assert_allclose(first, [0.1, 0.2, 0.3, 0.3, -0.2, 0.1])   # relative elbow
    # mN m on the device's joints: tau_dev = A^T tau_urdf (shoulder carries -elbow)
    np.testing.assert_allclose(applied(double), 1e3 * np.array([0.01, 0.3, 0.2, 0.01, 0.02, 0.005]))
    tau['now'] = 100 * np.array([1.0, 2.0, 1.0, 1.0, 1.0, 1.0])
    frames(double)
    # scaled on the device joints, keeping the direction (device torque 100 * (1, 1, 1, 1, 1, 1)):
    # the tightest joint sets the scale, every joint gets the same fraction
    dev_tau = 100 * np.ones(6)
    s = np.min(LIMITS / dev_tau)
    np.testing.assert_allclose(applied(double), 1e3 * s * dev_tau)
    assert np.all(applied(double) <= 1e3 * LIMITS * (1 + 1e-12))
    assert double.hdDoubleNonzeroWithoutForce(0) == 0                   # output only once valid
    loop.stop()
    np.testing.assert_array_equal(applied(double), np.zeros(6))          # zero on stop
    dev.stop()


def test_transform_agrees_with_the_urdf_kinematics(double, libhd):
    dev = PhantomDevice('left', LIMITS, library=str(libhd))
    kin = ArmKinematics(urdf_path(LOCAL_URDF))
    got = []

    def tick(n, t):
        got.append((dev.read_positions(), dev.position_hd.copy()))
    for q in ([0.0, 0.1, 0.3, 0, 0, 0], [0.4, -0.2, 0.5, 0.2, 0.1, -0.3]):
        double.hdDoubleSetAngles(0, c6(q))
        got.clear()
        loop = run(dev, tick, double)
        loop.stop()
        if q[0] == 0.0:
            (q_a, hd_a) = got[0]
        else:
            (q_b, hd_b) = got[0]
    (p_a, _), (p_b, _) = kin.pose(q_a), kin.pose(q_b)
    np.testing.assert_allclose(hd_b - hd_a, p_b - p_a, atol=1e-9)        # world axes, metres
    assert R_WORLD_FROM_HD @ [0, 0, 1] == pytest.approx([1, 0, 0])        # HD z = world x
    dev.stop()


def test_stale_commands_exceptions_and_faults_give_zero_torque(double, libhd):
    dev = PhantomDevice('left', LIMITS, library=str(libhd))
    errors = []
    mode = {'write': True, 'raise': False}

    def tick(n, t):
        dev.read_positions()
        if mode['raise']:
            raise RuntimeError('bug in the tick')
        if mode['write']:
            dev.write_torques(np.full(6, 0.01))        # device: (10, 0, 10, 10, 10, 10) mN m
    loop = run(dev, tick, double, on_error=errors.append)
    np.testing.assert_allclose(applied(double), ON)
    mode['write'] = False                                  # the tick stops writing: stale
    frames(double)
    assert np.all(applied(double) == 0.0)
    mode.update(write=True, **{'raise': True})
    frames(double)
    assert np.all(applied(double) == 0.0) and isinstance(errors[0], RuntimeError)
    mode['raise'] = False
    frames(double)
    np.testing.assert_allclose(applied(double), ON)                 # served again
    double.hdDoubleSetAngles(0, c6([0.0, np.nan, 0.3, 0, 0, 0]))    # a short glitch
    frames(double, 2)
    double.hdDoubleSetAngles(0, c6([0.0, 0.1, 0.3, 0, 0, 0]))
    frames(double)
    np.testing.assert_allclose(applied(double), ON)                 # a glitch is not a fault
    double.hdDoubleInjectFault(0x0300)                      # HD_DEVICE_FAULT after a frame
    frames(double)
    assert np.all(applied(double) == 0.0) and not double.hdDoubleForceOutput(0)
    with pytest.raises(DeviceError, match='Device fault'):
        dev.read_positions()
    assert any('Device fault' in str(e) for e in errors)
    loop.stop()
    dev.stop()


def test_readings_that_stay_invalid_latch_a_fault_at_zero_torque(double, libhd):
    dev = PhantomDevice('left', LIMITS, library=str(libhd))
    ok = []

    def tick(n, t):
        try:
            dev.read_positions()
            ok.append(n)
        except DeviceError:
            pass
        dev.write_torques(np.full(6, 0.01))            # a careless owner keeps writing
    loop = run(dev, tick, double)
    np.testing.assert_allclose(applied(double), ON)
    double.hdDoubleSetAngles(0, c6([np.nan] * 6))
    frames(double, 3)
    assert np.all(applied(double) == 0.0)              # no valid reading: no torque
    frames(double, 12)
    with pytest.raises(DeviceError, match='without valid angles'):
        dev.read_positions()
    assert not double.hdDoubleForceOutput(0)
    loop.stop()
    dev.stop()


def test_only_1khz(double, libhd):
    dev = PhantomDevice('left', LIMITS, library=str(libhd))
    with pytest.raises(ValueError, match='1 kHz'):
        dev.servo_loop(2e-3, lambda n, t: None)
    dev.stop()


def test_device_torque_is_scaled_keeping_its_direction():
    from pd_teleop.devices.openhaptics import scale_to_limits
    from pd_teleop.phantom_model import urdf_to_device_torque
    limit = np.array([1.72, 1.44, 1.44, 0.188, 0.188, 0.048])
    np.testing.assert_allclose(scale_to_limits([0.3, 0.1], np.array([0.15, 1.0])), [0.15, 0.05])
    # Within the model-joint limits, the conversion can push the shoulder beyond its own limit
    # (tau_dev[1] = tau[1] - tau[2]); scaling keeps the direction a clip would change.
    tau = np.array([0.2, 1.3, -1.2, 0.05, -0.02, 0.01])
    dev = urdf_to_device_torque(tau)
    out = scale_to_limits(dev, limit)
    assert np.all(np.abs(out) <= limit * (1 + 1e-12)) and abs(out[1]) == pytest.approx(limit[1])
    np.testing.assert_allclose(out / np.linalg.norm(out), dev / np.linalg.norm(dev))
    clipped = np.clip(dev, -limit, limit)
    assert not np.allclose(clipped / np.linalg.norm(clipped), dev / np.linalg.norm(dev))
    inside = np.array([0.1, 0.2, 0.1, 0.0, 0.01, -0.01])
    np.testing.assert_array_equal(scale_to_limits(inside, limit), inside)
