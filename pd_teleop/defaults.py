"""The package's fixed facts, each defined once: the two roles, the paper's gains, model files.

* ``ROLES``: the two sites, ``local`` (held by the person) and ``remote`` (follows).
* ``PAPER_GAINS``: Section IV of the paper, k_l = 17, d_l = 1.5, k_r = 20, d_r = 7,
  Lambda_i = 1000 I_7: the replication's (``experiment``) gains.
* ``SHIPPED_GAINS``, ``SHIPPED_LAMBDA``: the gains the package ships (``config/local.yaml``,
  ``config/remote.yaml``, the controller node's defaults, the demo; ``test/test_packaging.py``
  keeps them equal). The paper's gains are unstable on a continuous plant held over 1 ms
  samples (the gimbals' relative roll mode); these, per axis (k_p = 200 N/m, d_p = 600 N s/m;
  k_o = 10 N m, d_o = 64 N m s; Lambda = 2000), are predicted stable for round trips up to 8 ms,
  with a gain margin of 3 up to 6 ms (``pd_teleop.stability``; docs/stability.md).
* ``URDF`` and ``SCENE``: the model files of each role's device (``urdf/`` and
  ``pd_teleop_sim/models/``): local = PHANTOM Premium 1.5, remote = PHANTOM Premium 1.5
  High Force.
"""
from types import MappingProxyType

ROLES = ('local', 'remote')
#: a controller's device back-ends (``pd_teleop.ros.devices``)
DEVICES = ('mujoco', 'topic', 'phantom')

#: per role: (k [N/m, N m], d [N s/m, N m s]) of (12), the paper's Section IV
PAPER_GAINS = MappingProxyType({'local': (17.0, 1.5), 'remote': (20.0, 7.0)})
#: filter (11) rate of every channel, both sites [1/s] (Lambda_i = 1000 I_7)
PAPER_LAMBDA = 1000.0
#: the gains of (12) per axis, as the controller's rows name them: stiffness and damping on the
#: position and on the orientation error (``control``'s module docstring)
GAINS = ('k_p', 'k_o', 'd_p', 'd_o')
#: per role: the gains of (12) shipped per axis (config/*.yaml, controller defaults, demo):
#: stiffness k_p [N/m], k_o [N m] and damping d_p [N s/m], d_o [N m s]; see stability.py
SHIPPED_GAINS = MappingProxyType({role: MappingProxyType(dict(k_p=200.0, k_o=10.0, d_p=600.0,
                                                              d_o=64.0)) for role in ROLES})
#: filter (11) rate of every channel, both sites, shipped [1/s]
SHIPPED_LAMBDA = 2000.0

#: MuJoCo's step and integrator for the simulated devices: one RK4 step per 1 ms servo sample
#: under the held torque, the exact zero-order hold of the continuous plant to five digits of
#: the loop's spectral radius, and nearer a fine reference (RK4 at dt/10) than implicitfast at
#: dt/20 in every reported figure, for a fraction of the cost (docs/experiment.md)
PHYSICS_DT = 1e-3
PHYSICS_INTEGRATOR = 'RK4'
#: the MuJoCo integrators a simulated device may step with
INTEGRATORS = ('RK4', 'implicitfast', 'implicit', 'Euler')

#: per role: the initial joint angles [rad] (URDF convention) of the simulated arms, and the
#: configuration the stability analysis linearises about
Q0 = MappingProxyType({'local': (0.25, 0.15, 0.10, 0.30, -0.20, 0.10),
                       'remote': (-0.20, 0.35, -0.15, -0.25, 0.25, -0.20)})

#: per role: the URDF (under share/pd_teleop/urdf) and the MuJoCo scene (share/pd_teleop/models)
URDF = MappingProxyType({'local': 'phantom_premium_1_5.urdf',
                         'remote': 'phantom_premium_1_5_high_force.urdf'})
SCENE = MappingProxyType({'local': 'scene_local.xml', 'remote': 'scene_remote.xml'})
#: per role: where the site's base_link (the frame of its poses) stands in the scene's ``world``
#: frame [m]: side by side, 0.6 m apart (``pd_teleop.scene``; TF frames ``<role>/<link>``)
BASE_IN_WORLD = MappingProxyType({'local': (0.0, 0.3, 0.0), 'remote': (0.0, -0.3, 0.0)})
#: name of the end-effector frame (URDF link and MJCF site): the wrist point, stylus axes
EE_FRAME = 'ee'
#: start of a driver node's (sim_device, phantom_device) /diagnostics status name; the
#: controllers' start 'pd_teleop: ' (readers of the controllers' figures skip the drivers')
DRIVER_STATUS_PREFIX = 'pd_teleop driver: '


def check_role(role):
    """role if it is 'local' or 'remote', else ValueError naming the value."""
    if role not in ROLES:
        raise ValueError(f'role must be one of {ROLES}, got {role!r}')
    return role


def peer_of(role):
    """The other site: peer_of('local') == 'remote'."""
    return ROLES[1 - ROLES.index(check_role(role))]
