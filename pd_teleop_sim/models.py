"""Names and paths of the PHANTOM robot models, and their joint and frame conventions.

The two devices (docs/models.md):

* local: PHANTOM Premium 1.5 (6DOF), ``LOCAL_URDF`` / ``LOCAL_SCENE``;
* remote: PHANTOM Premium 1.5 High Force (6DOF), ``REMOTE_URDF`` / ``REMOTE_SCENE``.

The URDF and MJCF models are serial chains of the joints ``pd_teleop.phantom_model.JOINT_NAMES``
(URDF joints, MJCF joints and actuators) with a RELATIVE elbow, where the PHANTOM reports the
ABSOLUTE parallelogram angle: ``phantom_model.device_to_urdf`` (elbow = q3 - q2) is the one
place of that relation. The MuJoCo joint angles equal the URDF's.

World / ``base_link`` frame: z up, x toward the user (the HD device's +z), y = z x x (the HD
device's +x); origin = the wrist point at the home pose (all angles zero). ``EE_FRAME`` is
the wrist point with the stylus orientation (a URDF link and an MJCF site).
"""
from pathlib import Path

from pd_teleop.defaults import EE_FRAME, Q0, SCENE, URDF  # noqa: F401 - the names' one home
from pd_teleop.resources import data_path

LOCAL_URDF, REMOTE_URDF = URDF['local'], URDF['remote']
LOCAL_SCENE, REMOTE_SCENE = SCENE['local'], SCENE['remote']


def model_path(name: str) -> Path:
    """Absolute path of MuJoCo model file ``name`` (e.g. ``LOCAL_SCENE``)."""
    return data_path('models', name)


def urdf_path(name: str) -> Path:
    """Absolute path of URDF file ``name`` (e.g. ``LOCAL_URDF``)."""
    return data_path('urdf', name)
