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


def test_concurrent_physics_gives_the_same_trajectory_as_the_servo_threads():
    """The same torques, the human on: bit-identical positions and energies, sample by sample."""
    kin = ArmKinematics(str(urdf_path(LOCAL_URDF)))
    runs = []
    for concurrent in (False, True):
        d = MujocoDevice(LOCAL_SCENE, Q0['local'], concurrent=concurrent)
        d.start()
        d.set_human(True, duration=1.0, params=None)
        qs = []
        for i in range(300):
            q = d.read_positions()
            d.write_torques(kin.gravity(q) + 0.02 * np.sin(0.05 * i))
            qs.append(np.concatenate((q, [d.kinetic_energy()])))
            d.sync(1e-3)
        qs.append(d.read_positions())
        d.stop()
        runs.append(qs)
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)
    assert np.ptp([q[0] for q in runs[1][:-1]]) > 1e-4          # the arm did move


def test_concurrent_physics_runs_in_its_own_thread_and_hands_back_its_error():
    import threading
    d = MujocoDevice(LOCAL_SCENE, Q0['local'], concurrent=True)
    d.start()
    where = []
    step = d.sim.step

    def spy(dt):
        where.append(threading.current_thread())
        step(dt)
    d.sim.step = spy
    d.write_torques(np.zeros(6))
    d.sync(1e-3)
    d.read_positions()
    assert where and where[0] is not threading.current_thread()
    d.sim.step = lambda dt: (_ for _ in ()).throw(RuntimeError('physics failed'))
    d.sync(1e-3)
    with pytest.raises(RuntimeError, match='physics failed'):
        d.read_positions()                   # the next call raises what the step raised
    d.read_positions()                       # once
    d.stop()
    assert not d._started and np.all(d.sim.data.ctrl == 0.0)


def test_stop_from_another_thread_mid_loop_leaves_no_stepper_and_zero_torque():
    import threading
    for _ in range(5):
        d = MujocoDevice(LOCAL_SCENE, Q0['local'], concurrent=True)
        d.start()
        errors, running = [], threading.Event()

        def loop():
            try:
                while True:
                    d.read_positions()
                    d.write_torques(np.full(6, 0.01))
                    d.sync(1e-3)
                    running.set()
            except DeviceError:
                return                                  # stopped: what a loop should see
            except Exception as exc:  # noqa: BLE001 - anything else is the failure
                errors.append(exc)
        t = threading.Thread(target=loop)
        t.start()
        assert running.wait(5.0)
        d.stop()
        t.join(5.0)
        assert not t.is_alive() and not errors, errors
        assert d._stepper is None and np.all(d.sim.data.ctrl == 0.0)
        d.stop()                                        # twice: harmless
    alive = [th for th in threading.enumerate() if th.name == 'mujoco-physics']
    assert not alive, alive
