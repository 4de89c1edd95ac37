"""Tests of the PHANTOM robot models: the URDFs, the MJCFs and pd_teleop_sim.models.

* every MuJoCo file compiles and steps 2000 steps under bounded random torques with no
  MuJoCo warning;
* each MJCF describes the same robot as its URDF (read by Pinocchio and by xml.etree):
  tree, masses, COMs, inertias, joint axes, limits, damping, friction, torque limits,
  body and site poses, gravity torques and mass matrix (MuJoCo's minus the armature);
* the device forward-kinematics formula and the device <-> URDF angle relation;
* a few hand-computed vectors from Table I of the paper.
"""
import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from pd_teleop.phantom_model import JOINT_NAMES, device_to_urdf, urdf_to_device
from pd_teleop_sim.models import (EE_FRAME, LOCAL_SCENE, LOCAL_URDF, REMOTE_SCENE, REMOTE_URDF,
                                  model_path, urdf_path)

LOCAL_ROBOT = 'phantom_premium_1_5.xml'
REMOTE_ROBOT = 'phantom_premium_1_5_high_force.xml'
ALL_MJCF = (LOCAL_ROBOT, REMOTE_ROBOT, LOCAL_SCENE, REMOTE_SCENE)
# (URDF, MJCF) pairs that must describe the same robot.
PAIRS = [(LOCAL_URDF, LOCAL_ROBOT), (LOCAL_URDF, LOCAL_SCENE),
         (REMOTE_URDF, REMOTE_ROBOT), (REMOTE_URDF, REMOTE_SCENE)]
SITES = (EE_FRAME, 'stylus_tip')
# Table I of the paper: local / remote.
TABLE_I = {
    LOCAL_URDF: dict(m1=0.0056, m2=0.005, m3=0.09, l1=0.21, l2=0.21, l3=0.1,
                     lc1=0.105, lc2=0.21, lc3=0.1),
    REMOTE_URDF: dict(m1=0.026, m2=0.01, m3=0.09, l1=0.21, l2=0.21, l3=0.07,
                      lc1=0.105, lc2=0.21, lc3=0.07),
}
G = 9.81  # [m/s^2]
TOL = 1e-9


# ---------------------------------------------------------------- loading helpers

def load_mjcf(name):
    m = mujoco.MjModel.from_xml_path(str(model_path(name)))
    return m, mujoco.MjData(m)


def load_pin(name):
    m = pin.buildModelFromUrdf(str(urdf_path(name)))
    return m, m.createData()


def urdf_joints(name):
    """{joint name: xml element} of the URDF's movable joints."""
    root = ET.parse(urdf_path(name)).getroot()
    return {j.get('name'): j for j in root.findall('joint') if j.get('type') != 'fixed'}


def floats(text):
    return np.array([float(v) for v in text.split()])


def random_configs(pmodel, n, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(pmodel.lowerPositionLimit, pmodel.upperPositionLimit, size=(n, pmodel.nq))


def mj_name(m, obj, i):
    return mujoco.mj_id2name(m, obj, i)


def mj_id(m, obj, name):
    i = mujoco.mj_name2id(m, obj, name)
    assert i >= 0, f'{obj.name} {name!r} not in the MJCF'
    return i


def device_fk(q_device, l1, l2):
    """Wrist point in the world frame from DEVICE angles q1, q2, q3 (q3 absolute) [m]."""
    q1, q2, q3 = q_device[:3]
    r = l1 * math.cos(q2) + l2 * math.sin(q3)
    return np.array([-l1 + math.cos(q1) * r, -math.sin(q1) * r,
                     l2 - l2 * math.cos(q3) + l1 * math.sin(q2)])


# ---------------------------------------------------------------- MuJoCo files alone

@pytest.mark.parametrize('name', ALL_MJCF)
def test_mjcf_compiles_and_steps_without_warnings(name):
    m, d = load_mjcf(name)
    assert m.opt.timestep == 0.001                      # one RK4 step a servo sample
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert_array_equal(m.opt.gravity, [0, 0, -9.81])
    mujoco.mj_resetDataKeyframe(m, d, mj_id(m, mujoco.mjtObj.mjOBJ_KEY, 'home'))
    assert_array_equal(d.qpos, np.zeros(6))
    rng = np.random.default_rng(0)
    half = m.actuator_ctrlrange[:, 1]
    for _ in range(2000):
        d.ctrl[:] = 0.2 * half * rng.uniform(-1, 1, m.nu)  # bounded noise, 20 % of the limit
        mujoco.mj_step(m, d)
    assert [w.number for w in d.warning] == [0] * len(d.warning)
    assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))
    # Soft joint limits: the arm falls onto them under gravity but stays close.
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    assert np.all(d.qpos > lo - 0.05) and np.all(d.qpos < hi + 0.05)
    assert np.all(np.abs(d.qvel) < 10.0)


@pytest.mark.parametrize('name', ALL_MJCF)
def test_mjcf_names_and_visual_only_geoms(name):
    m, d = load_mjcf(name)
    assert tuple(mj_name(m, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(m.njnt)) == JOINT_NAMES
    assert tuple(mj_name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)) == JOINT_NAMES
    assert m.nq == m.nv == m.nu == 6
    assert np.all(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
    for s in SITES:
        assert m.site_bodyid[mj_id(m, mujoco.mjtObj.mjOBJ_SITE, s)] == mj_id(m, mujoco.mjtObj.mjOBJ_BODY, 'stylus')
    # Nothing collides: the controller computes every interaction force itself.
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    mujoco.mj_forward(m, d)
    assert d.ncon == 0


def test_scene_local_has_human_target():
    m, _ = load_mjcf(LOCAL_SCENE)
    b = mj_id(m, mujoco.mjtObj.mjOBJ_BODY, 'human_target')
    assert m.body_mocapid[b] == 0
    assert_array_equal(m.body_pos[b], np.zeros(3))


def test_scene_remote_wall_face():
    m, d = load_mjcf(REMOTE_SCENE)
    b = mj_id(m, mujoco.mjtObj.mjOBJ_BODY, 'wall')
    assert m.body_parentid[b] == 0 and m.body_jntnum[b] == 0 and m.body_mocapid[b] == -1  # static
    g = mj_id(m, mujoco.mjtObj.mjOBJ_GEOM, 'wall')
    assert m.geom_bodyid[g] == b and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
    mujoco.mj_kinematics(m, d)
    centre, half = d.geom_xpos[g], m.geom_size[g]
    assert_allclose(d.geom_xmat[g], np.eye(3).ravel())
    assert_allclose(d.xpos[b], [0.06, 0, 0])
    assert_allclose(centre[0] - half[0], 0.06)  # the face toward the device (normal -x)
    assert_allclose([centre[1] - half[1], centre[1] + half[1]], [-0.15, 0.15])
    assert_allclose([centre[2] - half[2], centre[2] + half[2]], [-0.15, 0.15])


# ---------------------------------------------------------------- URDF alone

@pytest.mark.parametrize('urdf', [LOCAL_URDF, REMOTE_URDF])
def test_urdf_loads_in_pinocchio(urdf):
    pm, pd = load_pin(urdf)
    assert pm.nq == pm.nv == 6
    assert tuple(pm.names[1:]) == JOINT_NAMES
    for f in SITES:
        assert pm.existFrame(f)
    assert_array_equal(pm.velocityLimit, np.full(6, 10.0))
    # Home pose: `ee` at the world origin with identity orientation.
    pin.framesForwardKinematics(pm, pd, np.zeros(6))
    ee = pd.oMf[pm.getFrameId(EE_FRAME)]
    assert_allclose(ee.translation, np.zeros(3), atol=1e-15)
    assert_allclose(ee.rotation, np.eye(3), atol=1e-15)
    tip = pd.oMf[pm.getFrameId('stylus_tip')]
    assert_allclose(tip.translation, [TABLE_I[urdf]['l3'], 0, 0], atol=1e-15)


@pytest.mark.parametrize('urdf', [LOCAL_URDF, REMOTE_URDF])
def test_urdf_matches_table_i(urdf):
    t = TABLE_I[urdf]
    pm, _ = load_pin(urdf)
    jid = {n: pm.getJointId(n) for n in JOINT_NAMES}
    ua, fa, st = (pm.inertias[jid[n]] for n in ('shoulder', 'elbow', 'gimbal_roll'))
    assert_allclose([ua.mass, fa.mass, st.mass], [t['m1'], t['m2'], t['m3']], rtol=0, atol=1e-15)
    assert_allclose(ua.lever, [t['lc1'], 0, 0], atol=1e-15)
    assert_allclose(fa.lever, [0, 0, -t['lc2']], atol=1e-15)
    assert_allclose(st.lever, [t['lc3'], 0, 0], atol=1e-15)
    assert_allclose(pm.jointPlacements[jid['elbow']].translation, [t['l1'], 0, 0], atol=1e-15)
    assert_allclose(pm.jointPlacements[jid['gimbal_yaw']].translation, [0, 0, -t['l2']], atol=1e-15)


@pytest.mark.parametrize('urdf', [LOCAL_URDF, REMOTE_URDF])
def test_gravity_at_home_by_hand(urdf):
    """At home everything distal to the shoulder hangs at a horizontal lever from its axis.

    g_shoulder = g (m1 lc1 + (m2 + m_yaw + m_pitch) l1 + m3 (l1 + lc3)); g_elbow and
    g_gimbal_pitch follow likewise; the waist and the yaw/roll axes carry no gravity torque.
    """
    t = TABLE_I[urdf]
    pm, pd = load_pin(urdf)
    mg = 0.001  # gimbal yaw and pitch link masses [kg] (estimate in the model files)
    g = pin.computeGeneralizedGravity(pm, pd, np.zeros(6))
    expected = G * np.array([
        0.0,
        t['m1'] * t['lc1'] + (t['m2'] + 2 * mg) * t['l1'] + t['m3'] * (t['l1'] + t['lc3']),
        t['m3'] * t['lc3'],  # forearm and gimbal COMs lie on the elbow's vertical
        0.0,
        t['m3'] * t['lc3'],
        0.0])
    assert_allclose(g, expected, atol=1e-12)


def test_devices_share_geometry():
    (lm, _), (rm, _) = load_pin(LOCAL_URDF), load_pin(REMOTE_URDF)
    for i in range(1, 7):
        assert lm.jointPlacements[i].isApprox(rm.jointPlacements[i], 1e-15)
    assert_array_equal(lm.lowerPositionLimit, rm.lowerPositionLimit)
    assert_array_equal(lm.upperPositionLimit, rm.upperPositionLimit)


# ---------------------------------------------------------------- MJCF == URDF

@pytest.mark.parametrize('urdf,mjcf', PAIRS)
def test_bodies_match_urdf_links(urdf, mjcf):
    """Tree, joint placements, masses, COMs and inertias (about the COM, link frame)."""
    m, _ = load_mjcf(mjcf)
    pm, _ = load_pin(urdf)
    joints = urdf_joints(urdf)
    for i, jname in enumerate(JOINT_NAMES, start=1):
        child = joints[jname].find('child').get('link')
        parent = joints[jname].find('parent').get('link')
        b = mj_id(m, mujoco.mjtObj.mjOBJ_BODY, child)
        j = mj_id(m, mujoco.mjtObj.mjOBJ_JOINT, jname)
        assert m.jnt_bodyid[j] == b
        assert mj_name(m, mujoco.mjtObj.mjOBJ_BODY, m.body_parentid[b]) == parent
        # The body frame is the URDF child-link frame: same placement in the parent.
        placement = pm.jointPlacements[i]
        assert_allclose(m.body_pos[b], placement.translation, rtol=0, atol=TOL)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.body_quat[b])
        assert_allclose(R.reshape(3, 3), placement.rotation, rtol=0, atol=TOL)
        assert_allclose(m.jnt_pos[j], np.zeros(3), atol=0)
        assert_allclose(m.jnt_axis[j], floats(joints[jname].find('axis').get('xyz')), atol=0)
        # Inertia: MuJoCo stores principal moments and the principal frame (body_iquat),
        # possibly reordered; compare the full 3x3 tensor in the body frame.
        inertia = pm.inertias[i]
        assert m.body_mass[b] == pytest.approx(inertia.mass, abs=1e-15)
        assert_allclose(m.body_ipos[b], inertia.lever, rtol=0, atol=TOL)
        Ri = np.zeros(9)
        mujoco.mju_quat2Mat(Ri, m.body_iquat[b])
        Ri = Ri.reshape(3, 3)
        I_mj = Ri @ np.diag(m.body_inertia[b]) @ Ri.T
        assert_allclose(I_mj, inertia.inertia, rtol=0, atol=1e-15)
        principal = np.sort(m.body_inertia[b])
        assert principal[0] + principal[1] >= principal[2]  # triangle inequality
    # No other moving body carries mass (geoms are visual only).
    moving = {mj_id(m, mujoco.mjtObj.mjOBJ_BODY, joints[n].find('child').get('link'))
              for n in JOINT_NAMES}
    assert m.body_mass.sum() == pytest.approx(sum(m.body_mass[b] for b in moving), abs=1e-15)


@pytest.mark.parametrize('urdf,mjcf', PAIRS)
def test_joint_parameters_match_urdf(urdf, mjcf):
    m, _ = load_mjcf(mjcf)
    pm, _ = load_pin(urdf)
    joints = urdf_joints(urdf)
    for i, name in enumerate(JOINT_NAMES):
        el = joints[name]
        limit, dyn = el.find('limit'), el.find('dynamics')
        lo, hi, effort = (float(limit.get(k)) for k in ('lower', 'upper', 'effort'))
        damping, friction = float(dyn.get('damping')), float(dyn.get('friction'))
        assert float(limit.get('velocity')) == 10.0
        # Pinocchio reads the URDF the same way.
        assert (pm.lowerPositionLimit[i], pm.upperPositionLimit[i]) == (lo, hi)
        assert (pm.effortLimit[i], pm.damping[i], pm.friction[i]) == (effort, damping, friction)
        # MJCF joint i and actuator i.
        assert m.jnt_limited[i] == 1
        assert_array_equal(m.jnt_range[i], [lo, hi])
        assert m.dof_damping[i] == damping
        assert m.dof_frictionloss[i] == friction
        assert m.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT
        assert m.actuator_trnid[i, 0] == i
        assert m.actuator_gear[i, 0] == 1.0
        assert m.actuator_ctrllimited[i] == 1 and m.actuator_forcelimited[i] == 1
        assert_array_equal(m.actuator_ctrlrange[i], [-effort, effort])
        assert_array_equal(m.actuator_forcerange[i], [-effort, effort])


@pytest.mark.parametrize('mjcf', ALL_MJCF)
def test_armature_is_reflected_rotor_inertia(mjcf):
    m, _ = load_mjcf(mjcf)
    rotor = 10.8e-7  # Maxon RE25 rotor inertia [kg m^2]
    expected = [rotor * 13.3 ** 2, rotor * 11.2 ** 2, rotor * 11.2 ** 2, 1e-5, 1e-5, 1e-5]
    assert_allclose(m.dof_armature, expected, rtol=1e-6)


@pytest.mark.parametrize('urdf,mjcf', PAIRS)
def test_kinematics_and_dynamics_match_urdf(urdf, mjcf):
    """Site and body poses, gravity torques and mass matrix for 20 random configurations."""
    m, d = load_mjcf(mjcf)
    pm, pd = load_pin(urdf)
    sites = {s: (mj_id(m, mujoco.mjtObj.mjOBJ_SITE, s), pm.getFrameId(s)) for s in SITES}
    links = [urdf_joints(urdf)[n].find('child').get('link') for n in JOINT_NAMES]
    bodies = {n: (mj_id(m, mujoco.mjtObj.mjOBJ_BODY, n), pm.getFrameId(n)) for n in links}
    M_mj = np.zeros((m.nv, m.nv))
    for q in random_configs(pm, 20, seed=1):
        d.qpos[:] = q
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        pin.forwardKinematics(pm, pd, q)
        pin.updateFramePlacements(pm, pd)
        for s, (sid, fid) in sites.items():
            assert_allclose(d.site_xpos[sid], pd.oMf[fid].translation, rtol=0, atol=TOL, err_msg=s)
            assert_allclose(d.site_xmat[sid].reshape(3, 3), pd.oMf[fid].rotation,
                            rtol=0, atol=TOL, err_msg=s)
        for n, (bid, fid) in bodies.items():
            assert_allclose(d.xpos[bid], pd.oMf[fid].translation, rtol=0, atol=TOL, err_msg=n)
            assert_allclose(d.xmat[bid].reshape(3, 3), pd.oMf[fid].rotation, rtol=0, atol=TOL,
                            err_msg=n)
        # qfrc_bias = C(q, qdot) qdot + g(q); qdot = 0 leaves g(q).
        assert_allclose(d.qfrc_bias, pin.computeGeneralizedGravity(pm, pd, q), rtol=0, atol=TOL)
        # MuJoCo's mass matrix adds the reflected rotor inertia on the diagonal.
        mujoco.mj_fullM(m, d, M_mj)
        M_pin = pin.crba(pm, pd, q)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        assert_allclose(M_mj - np.diag(m.dof_armature), M_pin, rtol=0, atol=TOL)


# ---------------------------------------------------------------- device angles

@pytest.mark.parametrize('urdf', [LOCAL_URDF, REMOTE_URDF])
def test_device_fk_formula_matches_pinocchio(urdf):
    t = TABLE_I[urdf]
    pm, pd = load_pin(urdf)
    fid = pm.getFrameId(EE_FRAME)
    for q_urdf in random_configs(pm, 20, seed=2):
        q_device = urdf_to_device(q_urdf)
        assert q_device[2] == q_urdf[1] + q_urdf[2]
        pin.framesForwardKinematics(pm, pd, device_to_urdf(q_device))
        assert_allclose(pd.oMf[fid].translation, device_fk(q_device, t['l1'], t['l2']),
                        rtol=0, atol=1e-12)


def test_device_fk_in_hd_frame():
    """The world frame is the HD device frame relabelled: world (x, y, z) = device (z, x, y)."""
    # Public calibration-library FK in the HD frame (public PHANTOM driver notes), q3 absolute.
    l1 = l2 = 0.21
    q1, q2, q3 = 0.3, -0.2, 0.5
    r = l1 * math.cos(q2) + l2 * math.sin(q3)
    hd = np.array([-math.sin(q1) * r, l2 - l2 * math.cos(q3) + l1 * math.sin(q2),
                   -l1 + math.cos(q1) * r])
    R_world_from_hd = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]])
    assert np.linalg.det(R_world_from_hd) == 1
    assert_allclose(R_world_from_hd @ hd, device_fk([q1, q2, q3], l1, l2), atol=1e-15)


def test_device_urdf_conversion_vector_and_round_trip():
    assert_allclose(device_to_urdf([0, 0.2, 0.5, 0, 0, 0]), [0, 0.2, 0.3, 0, 0, 0], atol=1e-15)
    assert_allclose(urdf_to_device([0, 0.2, 0.3, 0, 0, 0]), [0, 0.2, 0.5, 0, 0, 0], atol=1e-15)
    rng = np.random.default_rng(3)
    for _ in range(100):
        q = rng.uniform(-3, 3, 6)
        q_in = q.copy()
        assert_allclose(urdf_to_device(device_to_urdf(q)), q, rtol=0, atol=1e-14)
        assert_allclose(device_to_urdf(urdf_to_device(q)), q, rtol=0, atol=1e-14)
        assert_array_equal(q, q_in)  # inputs are not modified
        qd = device_to_urdf(q)
        assert_array_equal(np.delete(qd, 2), np.delete(q, 2))  # only the elbow changes


@pytest.mark.parametrize('fn', [device_to_urdf, urdf_to_device])
@pytest.mark.parametrize('bad', [np.zeros(5), np.zeros(7), np.zeros((1, 6)), np.zeros((6, 1)),
                                 0.0, [], 'abcdef', [0, 0, 0, 0, 0, 'x'],
                                 [0, 0, np.nan, 0, 0, 0], [0, np.inf, 0, 0, 0, 0]])
def test_device_urdf_conversion_rejects_bad_input(fn, bad):
    with pytest.raises(ValueError, match='q_'):
        fn(bad)


def test_ee_quaternion_and_position_stage_after_a_step_match_a_full_forward():
    """MujocoArm.step recomputes only the position stage; the analysis reads (site pose,
    quaternion, twist, kinetic energy) equal those after a full mj_forward."""
    from pd_teleop import quaternion as quat
    from pd_teleop_sim.arm import MujocoArm
    arm = MujocoArm('scene_local.xml', timestep=5e-4)
    arm.write_torques(np.array([0.05, -0.03, 0.02, 0.01, -0.01, 0.005]))
    for _ in range(20):
        arm.step(1e-3)
    got = (arm.data.site_xpos[arm.ee_site].copy(), arm.ee_quaternion(), arm.ee_twist(),
           arm.kinetic_energy())
    mujoco.mj_forward(arm.model, arm.data)
    R = arm.data.site_xmat[arm.ee_site].reshape(3, 3)
    want = (arm.data.site_xpos[arm.ee_site], quat.from_matrix(R), arm.ee_twist(), arm.kinetic_energy())
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, atol=1e-14)
    assert got[1][0] >= 0.0


def test_skipping_the_collision_pipeline_changes_no_trajectory():
    """MujocoArm disables contacts only when no geom pair can collide: the same motion as
    the model as written, step for step."""
    from pd_teleop_sim.arm import MujocoArm
    from pd_teleop_sim.models import model_path
    arm = MujocoArm('scene_remote.xml', timestep=5e-4)
    assert arm.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    m = mujoco.MjModel.from_xml_path(str(model_path('scene_remote.xml')))
    m.opt.timestep = 5e-4
    d = mujoco.MjData(m)
    tau = np.array([0.2, -0.1, 0.15, 0.02, -0.02, 0.01])
    for _ in range(300):
        arm.write_torques(tau)
        d.ctrl[:] = tau
        arm.step(5e-4)
        mujoco.mj_step(m, d)
    assert_allclose(arm.data.qpos, d.qpos, atol=1e-12)
    assert_allclose(arm.data.qvel, d.qvel, atol=1e-10)
