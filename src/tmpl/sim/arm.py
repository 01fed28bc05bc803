"""The pybullet cell of ``tmpl servo``: a Franka Panda, a table, the part, distractors, three cameras.

pybullet runs headless (DIRECT mode); images come from its own software renderer
(``ER_TINY_RENDERER``), not from pyrender that rendered the templates, so the loop meets a domain
gap (other shading, no anti-aliasing, other lights) as a real cell would.

Frames (CONVENTIONS.md): ``base`` is the Panda's base, z up, the table top at z = 0; ``gripper`` is
the URDF's ``panda_hand`` link (z along the fingers, the fingers closing along y); ``tcp`` is
``panda_grasptarget`` (between the finger tips, 0.105 m down the gripper's z); cameras are OpenCV
cameras (x right, y down, z forward).  The cameras:

- ``hand``: on the gripper, behind it (-x) and looking forward and down at the space below the
  finger tips, its x axis along the gripper's y (so that with the gripper pointing down the image
  stays upright, as the templates were rendered);
- ``stand``: a fixed camera on a stand at the side of the work area;
- ``torso``: a fixed camera above and behind the robot's base.

pybullet's camera is OpenGL's: ``viewMatrix`` is ``T_glcam_world`` column-major and the projection
maps the camera frustum to normalised device coordinates.  :func:`view_matrix` and
:func:`projection_matrix` build them from ``T_base_cam`` and :class:`tmpl.camera.Camera`;
:func:`camera_from_projection` recovers the intrinsics from a projection matrix (a pixel's centre at
integer coordinates).

Only this module and :mod:`tmpl.sim.servo` import pybullet.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import Camera, T_cv_gl
from ..errors import InputError
from ..frames import invert_T, make_T
from .cell import camera_looking_at

__all__ = ["ArmConfig", "PandaCell", "view_matrix", "projection_matrix", "camera_from_projection", "require_pybullet",
           "HAND_CAMERA", "FIXED_CAMERA", "PANDA_HOME"]

HAND_CAMERA = Camera(286.0, 286.0, 159.5, 119.5, 320, 240)
"""The eye-in-hand camera (and the templates' training camera): 320x240, 58 degrees across."""
FIXED_CAMERA = Camera(450.0, 450.0, 159.5, 119.5, 320, 240)
"""The fixed cameras: 320x240 with a longer lens (39 degrees across), as they look from farther."""
PANDA_HOME = (0.0, -0.35, 0.0, -2.2, 0.0, 1.9, 0.785)
"""Joint angles (rad) of the start pose: the gripper about 0.45 m above the table, pointing down."""
_ARM_JOINTS = tuple(range(7))
_FINGERS = (9, 10)
_GRIPPER_LINK = 8
_MAX_OPENING_M = 0.08


@contextlib.contextmanager
def quiet_stdout():
    """Silence the C library's stdout and stderr (file descriptors 1 and 2) inside the block:
    pybullet prints its build time on import, its arguments on connect and V-HACD's progress, none
    of it tmpl's output."""
    import ctypes

    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    sys.stderr.flush()
    libc.fflush(None)
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        libc.fflush(None)
        for fd, s in zip((1, 2), saved):
            os.dup2(s, fd)
            os.close(s)


def require_pybullet():
    """Import pybullet, or raise InputError saying what to install."""
    try:
        with quiet_stdout():
            import pybullet
            import pybullet_data  # noqa: F401
    except ImportError:
        raise InputError("servo needs pybullet: pip install 'tmpl[sim]' (or: pip install pybullet)") from None
    return pybullet


def view_matrix(T_base_cam):
    """pybullet's ``viewMatrix`` (16 floats, column-major ``T_glcam_base``) of an OpenCV camera pose."""
    T_gl_base = T_cv_gl() @ invert_T(T_base_cam)
    return T_gl_base.T.ravel().tolist()


def projection_matrix(camera, near=0.02, far=4.0):
    """pybullet's ``projectionMatrix`` (16 floats, column-major) of pinhole intrinsics.

    The inverse of :func:`camera_from_projection` (TinyRenderer's pixel grid, there).
    """
    W, H = camera.width, camera.height
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * camera.fx / W
    P[1, 1] = 2.0 * camera.fy / H
    P[0, 2] = 1.0 - 2.0 * camera.cx / W
    P[1, 2] = 2.0 * (camera.cy + 1.0) / H - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P.T.ravel().tolist()


def camera_from_projection(proj, width, height):
    """:class:`tmpl.camera.Camera` of a pybullet projection matrix (16 floats, column-major).

    With ``x_ndc = P00 x/z - P02`` and ``y_ndc = -P11 y/z - P12`` for a point (x, y, z) in the
    OpenCV camera frame, TinyRenderer draws it at pixel ``u = (x_ndc + 1) W/2``,
    ``v = (1 - y_ndc) H/2 - 1`` (its rows counted from the bottom, then flipped; measured on rendered
    spheres, tests/test_servo.py: the symmetric ``-1/2`` of both was off by half a pixel each way).
    """
    P = np.asarray(proj, float).reshape(4, 4).T
    return Camera(P[0, 0] * width / 2, P[1, 1] * height / 2, (1.0 - P[0, 2]) * width / 2,
                  (1.0 + P[1, 2]) * height / 2 - 1.0, int(width), int(height))


def _T_from_pb(pos, quat_xyzw, pb):
    R = np.asarray(pb.getMatrixFromQuaternion(quat_xyzw), float).reshape(3, 3)
    return make_T(R, pos)


def _quat_xyzw(R):
    from ..frames import quat_from_matrix

    w, x, y, z = quat_from_matrix(R)
    return [float(x), float(y), float(z), float(w)]


@dataclass(frozen=True)
class ArmConfig:
    """The cell's geometry and physics.

    Attributes
    ----------
    work_xy : (float, float)
        The centre of the work area (base frame, m), where the parts lie.
    T_gripper_cam : ndarray (4, 4) or None
        The hand camera on the gripper (default: 0.09 m behind its origin, looking at the point
        0.21 m down its z axis).
    stand_eye, torso_eye : (float, float, float)
        Where the fixed cameras are (base frame, m); both look at the work area.
    physics_hz : float
        pybullet's time step is 1 / physics_hz.
    gripper_force_n : float
        Force per finger when closing (N).
    friction : float
        Lateral friction of the part and of the finger pads.
    part_mass_kg : float
    """

    work_xy: tuple = (0.5, 0.0)
    T_gripper_cam: np.ndarray | None = None
    stand_eye: tuple = (0.55, -0.55, 0.40)
    torso_eye: tuple = (0.05, 0.40, 0.80)
    physics_hz: float = 240.0
    gripper_force_n: float = 40.0
    friction: float = 1.0
    part_mass_kg: float = 0.1

    def gripper_cam(self):
        """``T_gripper_cam`` (4, 4)."""
        if self.T_gripper_cam is not None:
            return np.asarray(self.T_gripper_cam, float)
        eye, target = np.array([-0.09, 0.0, 0.0]), np.array([0.0, 0.0, 0.21])
        z = (target - eye) / np.linalg.norm(target - eye)
        x = np.array([0.0, 1.0, 0.0])
        y = np.cross(z, x)
        return make_T(np.stack([x, y, z], axis=1), eye)


class PandaCell:
    """A pybullet world: the Panda on a table, parts, three cameras.

    Parameters
    ----------
    config : ArmConfig
    """

    def __init__(self, config=ArmConfig()):
        self.pb = pb = require_pybullet()
        import pybullet_data

        self.config = config
        with quiet_stdout():
            self.cid = pb.connect(pb.DIRECT)
        self._tmp = tempfile.TemporaryDirectory(prefix="tmpl-servo-")
        self._hulls = {}
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.cid)
        pb.setGravity(0, 0, -9.81, physicsClientId=self.cid)
        pb.setTimeStep(1.0 / config.physics_hz, physicsClientId=self.cid)
        self.dt = 1.0 / config.physics_hz
        self.t = 0.0
        self._table()
        self.arm = pb.loadURDF(self._lite_panda(pybullet_data.getDataPath()), [0, 0, 0], useFixedBase=True,
                               flags=pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT, physicsClientId=self.cid)
        for j in _FINGERS:
            pb.changeDynamics(self.arm, j, lateralFriction=config.friction, spinningFriction=0.01,
                              physicsClientId=self.cid)
        self.T_gripper_cam = config.gripper_cam()
        target = np.array([*config.work_xy, 0.0])
        self.T_base_fixed = {"stand": camera_looking_at(config.stand_eye, target),
                             "torso": camera_looking_at(config.torso_eye, target)}
        self.cameras = {"hand": HAND_CAMERA, "stand": FIXED_CAMERA, "torso": FIXED_CAMERA}
        self.bodies = {}
        self.cache = {}  # what the cell's users compute once per cell (e.g. a part's settled pose)
        self.light = {"lightDirection": [0.4, -0.3, 1.0], "lightColor": [1, 1, 1], "lightAmbientCoeff": 0.45,
                      "lightDiffuseCoeff": 0.6, "lightSpecularCoeff": 0.1}
        self.dark = set()
        self.reset_arm()

    def close(self):
        """Disconnect from the physics server."""
        if self.cid is not None:
            self.pb.disconnect(self.cid)
            self.cid = None
            self._tmp.cleanup()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- the world -------------------------------------------------------------------------------
    def _table(self):
        pb, cid = self.pb, self.cid
        half = [0.6, 0.6, 0.025]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.55, 0.47, 0.38, 1],
                                   physicsClientId=cid)
        self.table = pb.createMultiBody(0, col, vis, [self.config.work_xy[0], 0, -half[2]], physicsClientId=cid)
        pb.changeDynamics(self.table, -1, lateralFriction=0.8, physicsClientId=cid)

    def add_mesh(self, name, path, T_base_obj, colour=(0.6, 0.6, 0.62, 1.0), units_scale=0.001, mass=None):
        """Load a CAD file (visual and collision shape, scaled to metres) as a body at ``T_base_obj``.

        The collision shape is a convex decomposition (pybullet's V-HACD, once per file): a single
        convex hull would rest a concave part (an L-bracket) on a face it does not have.
        """
        pb, cid = self.pb, self.cid
        scale = [units_scale] * 3
        vis = pb.createVisualShape(pb.GEOM_MESH, fileName=str(path), meshScale=scale, rgbaColor=list(colour),
                                   physicsClientId=cid)
        col = pb.createCollisionShape(pb.GEOM_MESH, fileName=self._decomposed(path, units_scale), physicsClientId=cid)
        if vis < 0 or col < 0:
            raise InputError(f"{path}: pybullet could not load the mesh")
        body = pb.createMultiBody(self.config.part_mass_kg if mass is None else mass, col, vis,
                                  T_base_obj[:3, 3].tolist(), _quat_xyzw(T_base_obj[:3, :3]), physicsClientId=cid)
        pb.changeDynamics(body, -1, lateralFriction=self.config.friction, spinningFriction=0.005,
                          rollingFriction=0.0005, physicsClientId=cid)
        self.bodies[name] = body
        return body

    def _lite_panda(self, data):
        """pybullet_data's Panda URDF with its collision meshes as visuals too (written to the cell's
        temporary folder): TinyRenderer's cost grows with triangles, and the visual meshes (9 MB)
        made a 320x240 image 73 ms against 32 ms on this machine; the fixed cameras see a plainer arm."""
        folder = Path(data) / "franka_panda"
        urdf = (folder / "panda.urdf").read_text()
        mesh = str(folder / "meshes" / "collision") + "/"
        out = Path(self._tmp.name) / "panda_lite.urdf"
        out.write_text(urdf.replace("package://meshes/visual/", mesh).replace("package://meshes/collision/", mesh))
        return str(out)

    def _decomposed(self, path, units_scale):
        """The V-HACD convex parts of a CAD file, in metres, as an OBJ file in the cell's temporary folder."""
        key = (str(path), units_scale)
        if key not in self._hulls:
            import trimesh

            mesh = trimesh.load(str(path), force="mesh")
            mesh.apply_scale(units_scale)
            i = len(self._hulls)
            src, out = Path(self._tmp.name) / f"part{i}.obj", Path(self._tmp.name) / f"part{i}_vhacd.obj"
            mesh.export(src)
            with quiet_stdout():
                self.pb.vhacd(str(src), str(out), str(Path(self._tmp.name) / "vhacd.log"), resolution=50000,
                              maxNumVerticesPerCH=32, physicsClientId=self.cid)
            self._hulls[key] = str(out)
        return self._hulls[key]

    def remove(self, name):
        """Remove a body added by :meth:`add_mesh`."""
        self.pb.removeBody(self.bodies.pop(name), physicsClientId=self.cid)

    def pose(self, name):
        """``T_base_obj`` (4, 4) of a body, truth."""
        pos, q = self.pb.getBasePositionAndOrientation(self.bodies[name], physicsClientId=self.cid)
        return _T_from_pb(pos, q, self.pb)

    def set_pose(self, name, T_base_obj):
        """Teleport a body (and stop it)."""
        pb = self.pb
        pb.resetBasePositionAndOrientation(self.bodies[name], T_base_obj[:3, 3].tolist(),
                                           _quat_xyzw(T_base_obj[:3, :3]), physicsClientId=self.cid)
        pb.resetBaseVelocity(self.bodies[name], [0, 0, 0], [0, 0, 0], physicsClientId=self.cid)

    def step(self, seconds):
        """Advance the physics by `seconds` (whole time steps)."""
        for _ in range(max(1, int(round(seconds / self.dt)))):
            self.pb.stepSimulation(physicsClientId=self.cid)
            self.t += self.dt

    # --- the arm -----------------------------------------------------------------------------------
    def reset_arm(self, q=PANDA_HOME, opening_m=_MAX_OPENING_M):
        """Put the arm at joint angles `q` (rad), the gripper open by `opening_m`, at rest."""
        pb = self.pb
        for j, a in zip(_ARM_JOINTS, q):
            pb.resetJointState(self.arm, j, a, 0.0, physicsClientId=self.cid)
        for j in _FINGERS:
            pb.resetJointState(self.arm, j, opening_m / 2, 0.0, physicsClientId=self.cid)
        self.set_joint_velocities(np.zeros(7))
        self.grip(opening_m)

    def joints(self):
        """Arm joint angles (7,) (rad)."""
        return np.array([s[0] for s in self.pb.getJointStates(self.arm, _ARM_JOINTS, physicsClientId=self.cid)])

    def set_joint_velocities(self, qdot):
        """Command the arm's joint velocities (7,) (rad/s), clipped to the Panda's limits."""
        lim = np.array([2.175] * 4 + [2.61] * 3)
        qdot = np.clip(np.asarray(qdot, float), -lim, lim)
        self.pb.setJointMotorControlArray(self.arm, _ARM_JOINTS, self.pb.VELOCITY_CONTROL, targetVelocities=qdot.tolist(),
                                          forces=[87.0] * 4 + [12.0] * 3, physicsClientId=self.cid)

    def grip(self, opening_m):
        """Drive the fingers to an opening (m, 0 … 0.08) with the configured force."""
        for j in _FINGERS:
            self.pb.setJointMotorControl2(self.arm, j, self.pb.POSITION_CONTROL, targetPosition=opening_m / 2,
                                          force=self.config.gripper_force_n, maxVelocity=0.1, physicsClientId=self.cid)

    def opening(self):
        """The fingers' opening (m)."""
        return float(sum(self.pb.getJointState(self.arm, j, physicsClientId=self.cid)[0] for j in _FINGERS))

    def T_base_gripper(self):
        """Forward kinematics of the gripper link (4, 4), truth."""
        s = self.pb.getLinkState(self.arm, _GRIPPER_LINK, computeForwardKinematics=True, physicsClientId=self.cid)
        return _T_from_pb(s[4], s[5], self.pb)

    def T_base_hand(self):
        """The hand camera's pose ``T_base_hand`` (4, 4), truth."""
        return self.T_base_gripper() @ self.T_gripper_cam

    def jacobian(self):
        """The gripper frame's geometric Jacobian (6, 7) in the base frame: ``(v_origin, w) = J @ qdot``."""
        pb = self.pb
        q = self.joints().tolist() + [pb.getJointState(self.arm, j, physicsClientId=self.cid)[0] for j in _FINGERS]
        zeros = [0.0] * len(q)
        # localPosition [0, 0, 0] is the link frame's origin (finite differences of the forward
        # kinematics agree, tests/test_servo.py; the COM-frame reading of the docs is off by 4 cm here)
        Jv, Jw = pb.calculateJacobian(self.arm, _GRIPPER_LINK, [0.0, 0.0, 0.0], q, zeros, zeros, physicsClientId=self.cid)
        return np.vstack([np.asarray(Jv)[:, :7], np.asarray(Jw)[:, :7]])

    # --- cameras -------------------------------------------------------------------------------------
    def T_base_cam(self, name):
        """Camera `name`'s true pose (4, 4)."""
        return self.T_base_hand() if name == "hand" else self.T_base_fixed[name]

    def render(self, name):
        """Camera `name`'s image, RGB (H, W, 3) uint8 (black while the camera is dark)."""
        cam = self.cameras[name]
        if name in self.dark:
            return np.zeros((cam.height, cam.width, 3), np.uint8)
        pb = self.pb
        out = pb.getCameraImage(cam.width, cam.height, view_matrix(self.T_base_cam(name)), projection_matrix(cam),
                                renderer=pb.ER_TINY_RENDERER, shadow=0, flags=pb.ER_NO_SEGMENTATION_MASK,
                                physicsClientId=self.cid, **self.light)
        rgba = np.asarray(out[2], np.uint8).reshape(cam.height, cam.width, 4)
        return np.ascontiguousarray(rgba[..., :3])
