"""The two arms in one scene: every link's frame from a URDF and the joint angles (Pinocchio).

Frame names: the scene's root is ``world``; a site's URDF ``base_link`` (the frame its poses
are expressed in) stands at ``defaults.BASE_IN_WORLD[role]`` in it, and every link of the URDF
is named with the site's prefix (``local/forearm``), as robot_state_publisher names them with
``frame_prefix``, so two arms of the same model do not collide. A transform is
``(parent, child, x)``: the child frame in the parent's, x = [t; xi] (7,), t [m] and
xi = [eta, beta] (the package's quaternion order), one per joint of the URDF (the tree TF
holds): fixed ones (and world -> base) in ``static``, the others in ``moving(q)``.
"""
import numpy as np
import pinocchio as pin

from pd_teleop.kinematics import pose_of

WORLD = 'world'


class ArmFrames:
    """The link frames of the arm of ``urdf_xml`` (URDF text), named ``prefix + link``, its
    root placed at ``base_xyz`` (3,) [m] in ``world``. ValueError if the text is no URDF."""

    def __init__(self, urdf_xml, prefix, base_xyz):
        try:
            self.model = pin.buildModelFromXML(urdf_xml)
        except Exception as exc:  # noqa: BLE001 - Pinocchio's parser raises bare exceptions
            raise ValueError(f'not a URDF Pinocchio can read: {exc}') from None
        self.data = self.model.createData()
        self.joint_names = tuple(self.model.names[1:])
        self.base = pin.SE3(np.eye(3), np.asarray(base_xyz, dtype=float))
        frames = self.model.frames
        bodies = [i for i, f in enumerate(frames) if f.type == pin.FrameType.BODY]
        root = frames[bodies[0]].name
        #: (parent link frame id, child link frame id, fixed) for each joint of the URDF
        self.edges = [(frames[frames[i].parentFrame].parentFrame, i,
                       frames[frames[i].parentFrame].type == pin.FrameType.FIXED_JOINT)
                      for i in bodies[1:]]
        self.names = {i: prefix + frames[i].name for i in bodies}
        pin.framesForwardKinematics(self.model, self.data, pin.neutral(self.model))
        self.static = [(WORLD, prefix + root, pose_of(self.base))] + [
            t for t, e in zip(self._transforms(), self.edges) if e[2]]
        #: (parent, child) of the transforms ``moving`` returns, in its order
        self.moving_pairs = [(self.names[a], self.names[b]) for a, b, fixed in self.edges
                             if not fixed]

    def _transforms(self):
        oMf = self.data.oMf
        return [(self.names[a], self.names[b], pose_of(oMf[a].actInv(oMf[b])))
                for a, b, _ in self.edges]

    def moving(self, q):
        """The transforms of the moving joints at q (nq,) [rad] (``joint_names`` order), in
        ``moving_pairs`` order."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return [t for t, e in zip(self._transforms(), self.edges) if not e[2]]

    def segments(self, q):
        """(n, 2, 3): each joint's parent and child link origins in ``world`` [m] at q."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        oMf = self.data.oMf
        return np.array([[(self.base * oMf[a]).translation, (self.base * oMf[b]).translation]
                         for a, b, _ in self.edges])
