"""The MuJoCo device back-end: the Device calls, the human, the wall, external wrenches."""
import numpy as np
import pytest

from pd_teleop.devices import DeviceError
from pd_teleop.kinematics import ArmKinematics
from pd_teleop.devices.mujoco_sim import MujocoDevice
from pd_teleop_sim.models import LOCAL_SCENE, LOCAL_URDF, Q0, REMOTE_SCENE, urdf_path


@pytest.fixture
def dev():
    d = MujocoDevice(LOCAL_SCENE, Q0['local'])
    d.start()
    return d


def hold(dev, kin, seconds, dt=1e-3):
    for _ in range(int(round(seconds / dt))):
        dev.write_torques(kin.gravity(dev.read_positions()))
        dev.sync(dt)


def test_reads_fail_before_start_and_torques_are_checked():
    d = MujocoDevice(LOCAL_SCENE, Q0['local'])
    with pytest.raises(DeviceError, match='not started'):
        d.read_positions()
    d.start()
    np.testing.assert_allclose(d.read_positions(), Q0['local'])
    for bad in (np.zeros(5), np.array([np.nan] + [0.0] * 5)):
        with pytest.raises(ValueError, match='6 finite joint torques'):
            d.write_torques(bad)


def test_gravity_compensation_holds_the_arm_still(dev):
    kin = ArmKinematics(urdf_path(LOCAL_URDF))
    hold(dev, kin, 0.5)
    np.testing.assert_allclose(dev.read_positions(), Q0['local'], atol=1e-4)
    assert dev.time == pytest.approx(0.5)


def test_the_simulated_human_moves_the_arm_and_lets_go(dev):
    kin = ArmKinematics(urdf_path(LOCAL_URDF))
    dev.set_human(True, duration=1.5)
    hold(dev, kin, 1.0)
    assert dev.human_active and np.abs(dev.u_h).max() > 0.05
    moved = np.linalg.norm(dev.ee_pose()[0] - kin.pose(Q0['local'])[0])
    assert moved > 2e-3
    hold(dev, kin, 0.6)
    assert not dev.human_active and np.all(dev.u_h == 0.0)
    with pytest.raises(ValueError, match='duration'):
        dev.set_human(True, duration=0.0)


def test_external_wrench_pushes_then_expires():
    d = MujocoDevice(LOCAL_SCENE, Q0['local'], external_timeout=0.05)
    d.start()
    kin = ArmKinematics(urdf_path(LOCAL_URDF))
    p0 = d.ee_pose()[0]
    d.set_external_wrench([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    hold(d, kin, 0.04)
    assert d.u_h[2] == 1.0
    hold(d, kin, 0.02)
    assert np.all(d.u_h == 0.0)                       # no new message: the push stops
    assert d.ee_pose()[0][2] > p0[2]
    with pytest.raises(ValueError, match='6 finite'):
        d.set_external_wrench([np.inf] * 6)


def test_the_wall_pushes_back_only_inside():
    d = MujocoDevice(REMOTE_SCENE, Q0['remote'])
    d.start()
    p = d.ee_pose()[0]
    d.set_wall(True, point=(p[0] + 0.01, 0.0, 0.0))  # the arm is outside, 10 mm away
    d.sync(1e-3)
    assert np.all(d.u_e == 0.0)
    d.set_wall(True, point=(p[0] - 0.002, 0.0, 0.0))  # 2 mm inside
    d.sync(1e-3)
    assert d.u_e[0] == pytest.approx(3000.0 * 0.002, rel=0.05)   # u_e: the arm's force on it
    d.set_wall(False)
    d.sync(1e-3)
    assert np.all(d.u_e == 0.0)


def test_stop_leaves_zero_torque(dev):
    dev.write_torques(np.full(6, 0.01))
    dev.stop()
    assert np.all(dev.sim.data.ctrl == 0.0)
    with pytest.raises(DeviceError):
        dev.read_positions()

