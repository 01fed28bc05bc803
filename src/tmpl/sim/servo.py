"""``tmpl servo``: the closed loop in simulation — three cameras, the tracker, PBVS, a pick.

A trial (:func:`run_trial`) in the pybullet cell of :mod:`tmpl.sim.arm`:

1. The part rests in its upright stable pose (as ``tmpl simulate`` places it) within
   ``ServoConfig.spread_m`` of the work area's centre, at any yaw; distractors (the other CAD files
   and a few boxes) around it; the light's direction and strength are drawn per trial.
2. Approach, at ``rate_hz``: the three cameras' images (pybullet's TinyRenderer) and the hand
   camera's pose from the arm's forward kinematics go to :class:`tmpl.pipeline.Tracker` (detect,
   estimators I and II, fusion).  From the fused ``T_base_obj`` the desired hand-camera pose is the
   pre-grasp's, ``T_base_cd = T_base_pregrasp @ T_tcp_cam`` (the grasp ``T_base_obj @ T_obj_grasp``
   levelled, fingers straight down, and raised by ``pregrasp_m``); the PBVS law
   (:mod:`tmpl.sim.pbvs`) gives the camera's twist, the damped least-squares inverse of the
   Jacobian the joint velocities.  The approach ends when the estimated error is within 5 mm and
   3 degrees (``PBVSParams``), or at ``approach_timeout_s``.
3. Pick, on the arm's kinematics alone (the hand camera is then too close to see the part whole):
   descend to the grasp pose (the last fused estimate's), close the fingers, lift 10 cm, hold 1 s.
   Success: the part stays at least 5 cm above its resting height during the hold.

Failure causes: ``not detected`` (no estimate at the timeout), ``timeout`` (estimates, but the
approach never converged), ``wrong pose`` (the fingers closed on nothing, or the approach ended
more than ``wrong_pose_m`` from the true pre-grasp: the estimate put the grasp off the part),
``grasp slipped`` (closed near the right pose, and the part did not stay up).

Faults (:class:`ServoConfig` ``fault``): ``dark-camera`` (the stand camera's images are black for
1 s from ``fault_at_s``), ``push`` (the part is moved 3 cm sideways, in a random direction, at
``fault_at_s``), ``fk-bias`` (the reported forward kinematics carry a constant 2 mm / 0.2 degree
error in the hand frame, for the tracker and the controller alike).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..frames import exp_so3, invert_T, make_T, rotation_angle
from .pbvs import PBVSParams, pbvs_error, pbvs_velocity

__all__ = ["Grasp", "grasp_from_mesh", "load_grasp", "ServoConfig", "TrialResult", "ServoRun", "run_trial", "run_servo",
           "servo_command", "wilson_interval", "TablePrior",
           "servo_train_config", "DB_DISTANCES_M", "servo_workspace", "FAULTS", "CAUSES"]

FAULTS = ("none", "dark-camera", "push", "fk-bias")
CAUSES = ("not detected", "wrong pose", "grasp slipped", "timeout")
_T_GRIPPER_TCP = make_T(np.eye(3), [0.0, 0.0, 0.105])  # panda_hand -> panda_grasptarget (the URDF)
DB_DISTANCES_M = (0.22, 0.26, 0.31, 0.37, 0.44, 0.52, 0.62)
"""Template distances for the cell's cameras: the hand camera sees the part from about 0.55 m at the
start to 0.25 m at the pre-grasp; the fixed cameras' longer lens (450 px against 286 px) makes
their 0.6-0.8 m look like 0.38-0.5 m to templates rendered with the hand camera."""


def servo_train_config(mesh=None):
    """The :class:`tmpl.train.TrainConfig` of a part's database for the servo cell: the hand
    camera's intrinsics, :data:`DB_DISTANCES_M`, the other settings ``tmpl train``'s defaults;
    the full viewing sphere where the part rests with its +z more than 30 degrees from up (the
    cameras above the table then see it from its own lower hemisphere: T-LESS obj 4 rests upside
    down), else the upper hemisphere."""
    from ..train import TrainConfig
    from .arm import HAND_CAMERA

    upright = mesh is None or _stable(mesh)[2, 2] >= np.cos(np.deg2rad(30.0))
    return TrainConfig(distances=DB_DISTANCES_M, camera=HAND_CAMERA, sphere="upper" if upright else "full")


@dataclass(frozen=True)
class Grasp:
    """Where the fingers go, in the part's frame.

    Attributes
    ----------
    T_obj_grasp : ndarray, shape (4, 4)
        The tool frame (``tcp``: z along the fingers, pointing down for a grasp from above; y the
        closing direction) at the grasp.
    pregrasp_m : float
        The pre-grasp is this far straight above the grasp (m).
    width_m : float
        The part's width across the fingers (m).
    yaw_free : bool
        The fingers may close from any direction about the tool's z (what they hold is round: a
        hub, a turned part), so the loop keeps the gripper's current yaw instead of the estimated
        one (which a nearly symmetric part leaves poorly observed).
    """

    T_obj_grasp: np.ndarray
    pregrasp_m: float = 0.10
    width_m: float = float("nan")
    yaw_free: bool = False



def grasp_from_mesh(mesh, T_rest_obj, max_opening_m=0.08, finger_depth_m=0.02, pregrasp_m=0.10, round_tol_m=0.003):
    """A grasp from above, across the part's narrowest horizontal width where the fingers hold it.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The part (metres, its own frame).
    T_rest_obj : ndarray, shape (4, 4)
        The part resting on the plane z = 0 (its stable pose; z up).
    max_opening_m : float
        The gripper's largest opening; the width must leave 1 cm to spare.
    finger_depth_m : float
        The finger tips go this far below the part's top (at most to half its height).
    round_tol_m : float
        The grasp is ``yaw_free`` when the part's widths there, over every direction, differ by less.

    Returns
    -------
    Grasp

    Raises
    ------
    InputError
        When the part is too wide for the gripper.
    """
    from scipy.spatial import ConvexHull

    V = (T_rest_obj[:3, :3] @ np.asarray(mesh.vertices, float).T).T + T_rest_obj[:3, 3]
    top = float(V[:, 2].max())
    z = max(top - finger_depth_m, 0.5 * top)
    xy = _above(V, np.asarray(mesh.edges_unique), z)
    hull = xy[ConvexHull(xy).vertices]
    edges = np.roll(hull, -1, axis=0) - hull
    normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1) / np.linalg.norm(edges, axis=1, keepdims=True)
    proj = hull @ normals.T
    widths = proj.max(axis=0) - proj.min(axis=0)
    i = int(np.argmin(widths))
    n = normals[i]
    e = np.array([-n[1], n[0]])
    centre = n * 0.5 * (proj[:, i].max() + proj[:, i].min()) + e * 0.5 * ((hull @ e).max() + (hull @ e).min())
    width = float(widths[i])
    if width > max_opening_m - 0.01:
        raise InputError(f"servo: the part is {1000 * width:.0f} mm across at its narrowest, too wide for the "
                         f"gripper's {1000 * max_opening_m:.0f} mm; give --grasp")
    y = np.array([n[0], n[1], 0.0])
    zt = np.array([0.0, 0.0, -1.0])
    T_rest_tcp = make_T(np.stack([np.cross(y, zt), y, zt], axis=1), [centre[0], centre[1], z])
    return Grasp(invert_T(T_rest_obj) @ T_rest_tcp, pregrasp_m, width, bool(widths.max() - width < round_tol_m))


def _above(V, edges, z):
    """The xy (n, 2) of the part above height z: its vertices there and where its edges cross z."""
    a, b = V[edges[:, 0]], V[edges[:, 1]]
    cross = (a[:, 2] - z) * (b[:, 2] - z) < 0
    f = ((z - a[cross, 2]) / (b[cross, 2] - a[cross, 2]))[:, None]
    return np.vstack([V[V[:, 2] >= z, :2], (a[cross] + f * (b[cross] - a[cross]))[:, :2]])


def load_grasp(path):
    """A grasp JSON file: ``{"format": 1, "T_obj_grasp": 4x4 (m), "pregrasp_m": 0.1, "width_m": 0.04,
    "yaw_free": false}`` (:class:`Grasp`; all but the pose optional)."""
    from ..checks import number, rigid
    from ..errors import read_json

    d = read_json(path, "grasp file")
    if not isinstance(d, dict) or d.get("format") != 1:
        raise InputError(f"{path}: expected a grasp JSON object with \"format\": 1")
    if "T_obj_grasp" not in d:
        raise InputError(f"{path}: missing 'T_obj_grasp'")
    T = rigid(d["T_obj_grasp"], f"{path}: T_obj_grasp", 1e-6)
    yaw_free = d.get("yaw_free", False)
    if not isinstance(yaw_free, bool):
        raise InputError(f"{path}: yaw_free: expected true or false, got {yaw_free!r}")
    return Grasp(T, number(d.get("pregrasp_m", 0.1), f"{path}: pregrasp_m", 0.0, 1.0),
                 number(d["width_m"], f"{path}: width_m", 0.0, 0.08) if "width_m" in d else float("nan"), yaw_free)


@dataclass(frozen=True)
class ServoConfig:
    """``tmpl servo`` settings (its defaults).

    Attributes
    ----------
    trials : int
    seed : int
    rate_hz : float
        Camera and control rate of the approach.
    approach_timeout_s : float
    spread_m : float
        The part lies within +-spread_m (x and y) of the work area's centre.
    distractors_max : int
        Up to this many distractors per trial (the CAD files given and boxes).
    lift_m, success_rise_m, hold_s : float
        Lift by 10 cm; success when the part stays 5 cm above its resting height for 1 s.
    damping : float
        Damping (m, rad) of the Jacobian's least-squares inverse.
    init_agree_m : float or None
        :class:`tmpl.pipeline.TrackParams` ``init_agree_m``: the fixed cameras start estimator I
        only where two of them agree within this (m; their poses on the table).
    corroborate_unverified : bool
        :class:`tmpl.pipeline.TrackParams` ``corroborate_unverified``: a find that fails
        verification (TinyRenderer's images against pyrender's templates drop true finds) counts
        only where another camera corroborates it (an agreeing verified find of another camera
        at the start, the other estimator's pose before the camera's own has one).
    wrong_pose_m : float
        A failed pick whose true pre-grasp error exceeded this (m) failed for the wrong pose (the
        fingers may have closed on a distractor), else the grasp slipped.
    fault : str
        One of FAULTS.
    fault_at_s : float
        When the fault strikes (s after the approach starts).
    pbvs : PBVSParams
    """

    trials: int = 100
    seed: int = 0
    rate_hz: float = 10.0
    approach_timeout_s: float = 12.0
    spread_m: float = 0.10
    distractors_max: int = 3
    lift_m: float = 0.10
    success_rise_m: float = 0.05
    hold_s: float = 1.0
    damping: float = 0.02
    wrong_pose_m: float = 0.02
    init_agree_m: float | None = 0.04
    corroborate_unverified: bool = True
    fault: str = "none"
    fault_at_s: float = 1.0
    push_m: float = 0.03
    bias_m: float = 0.002
    bias_deg: float = 0.2
    pbvs: PBVSParams = field(default_factory=PBVSParams)

    def __post_init__(self):
        if self.fault not in FAULTS:
            raise InputError(f"--fault: expected one of {', '.join(FAULTS)}, got {self.fault!r}")
        if not isinstance(self.corroborate_unverified, bool):
            raise InputError(f"corroborate_unverified: expected true or false, got {self.corroborate_unverified!r}")


@dataclass
class TrialResult:
    """One trial.

    Attributes
    ----------
    success : bool
    cause : str or None
        One of CAUSES when failed.
    reached_s : float or None
        Approach time until the estimated error was within tolerance.
    final_error_m, final_error_rad : float
        The true hand-camera pose's error against the true pre-grasp pose at the end of the approach.
    history : ndarray, shape (K, 5)
        Per control step: time (s), estimated error (m, rad), true error (m, rad); NaN before an estimate.
    frames : list of dict
        A few steps' images per camera (only when asked for).
    """

    success: bool
    cause: str | None
    reached_s: float | None
    final_error_m: float
    final_error_rad: float
    history: np.ndarray
    frames: list = field(default_factory=list, repr=False)


def wilson_interval(successes, n, z=1.959963984540054):
    """The Wilson score interval ``(lo, hi)`` of a binomial proportion (95 % by default)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (float(max(0.0, centre - half)), float(min(1.0, centre + half)))


def servo_workspace(cell, sigma_t=(0.02, 0.02, 0.1), sigma_v=0.25, process_t=0.001, process_v=0.001):
    """The tracker's workspace of a :class:`tmpl.sim.arm.PandaCell`: its cameras, intrinsics, noise model.

    The sigmas are :func:`tmpl.sim.cell3d.paper_workspace`'s (at 1 m, growing with distance).
    """
    from ..workspace import workspace_from_dict

    sig = {"sigma_t": list(np.broadcast_to(np.asarray(sigma_t, float), (3,))),
           "sigma_v": list(np.broadcast_to(np.asarray(sigma_v, float), (3,)))}
    cams = {}
    for name, cam in cell.cameras.items():
        d = {"mount": "eye_in_hand" if name == "hand" else "fixed", **sig, "camera": cam.to_dict()}
        if name != "hand":
            d["T_base_cam"] = cell.T_base_fixed[name].tolist()
        cams[name] = d
    proc = {"sigma_t": [process_t] * 3, "sigma_v": [process_v] * 3}
    return workspace_from_dict({"format": 1, "cameras": cams, "process": {"hand": proc, "base": proc},
                                "noise_distance": {"reference_m": 1.0, "exponent": 1.0}}, "servo workspace")


@dataclass(frozen=True)
class TablePrior:
    """What the cell knows of the part's pose: it rests on the table in its stable pose, in the
    work area (the :class:`tmpl.pipeline.Tracker`'s ``prior``).

    Called with a camera's pose and a detection's ``T_base_obj`` (both (4, 4)).  The detection is
    refused (None) when the part's up axis (the stable pose's) is more than ``tilt_rad`` from the
    vertical, or when it lies outside ``reach_m`` (x and y) of the work area's centre.  Otherwise it
    is put on the table: slid along the camera's ray through it until its origin is at its resting
    height (a monocular pose errs mostly in depth: 10 cm at 0.7 m from the fixed cameras here; the
    slide must stay within ``depth_range`` of the measured depth, or it is refused), and turned
    upright about the part's origin (the stable pose, keeping the measured yaw).  What is left is
    the table's three degrees of freedom (x, y, yaw) that the cameras must measure.
    """

    T_rest_obj: np.ndarray
    work_xy: tuple
    reach_m: float
    tilt_rad: float = float(np.deg2rad(25.0))
    depth_range: tuple = (0.7, 1.4)

    def __call__(self, T_base_cam, T_base_obj):
        up = T_base_obj[:3, :3] @ self.T_rest_obj[2, :3]  # the object's axis that points up at rest
        if up[2] < np.cos(self.tilt_rad):
            return None
        c = T_base_cam[:3, 3]
        ray = T_base_obj[:3, 3] - c
        if ray[2] >= -1e-6:
            return None
        scale = (self.T_rest_obj[2, 3] - c[2]) / ray[2]
        if not self.depth_range[0] <= scale <= self.depth_range[1]:
            return None
        p = c + scale * ray
        if np.any(np.abs(p[:2] - np.asarray(self.work_xy)) > self.reach_m):
            return None
        # upright: the rest pose turned about the vertical by the measured yaw of its x axis
        R_yaw_meas = T_base_obj[:3, :3] @ self.T_rest_obj[:3, :3].T  # ~ Rz(yaw) when upright
        yaw = np.arctan2(R_yaw_meas[1, 0] - R_yaw_meas[0, 1], R_yaw_meas[0, 0] + R_yaw_meas[1, 1])
        R = exp_so3([0.0, 0.0, yaw]) @ self.T_rest_obj[:3, :3]
        return make_T(R, p)


# --- the arm's Cartesian motion -------------------------------------------------------------------------
def _qdot(cell, twist_b, T_base_frame, damping):
    """Joint velocities (7,) moving `frame` (rigid on the gripper) with base-frame twist
    ``(v of its origin, w)`` (6,): damped least squares on the gripper's Jacobian."""
    T_g = cell.T_base_gripper()
    v = twist_b[:3] + np.cross(twist_b[3:], T_g[:3, 3] - T_base_frame[:3, 3])
    J = cell.jacobian()
    x = np.concatenate([v, twist_b[3:]])
    return J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), x)


def _body_to_base(T_base_frame, twist):
    R = T_base_frame[:3, :3]
    return np.concatenate([R @ twist[:3], R @ twist[3:]])


def _move_tcp(cell, T_base_goal, config, timeout_s, tol_m=0.002, bias=np.eye(4)):
    """Drive the tool frame to `T_base_goal` on the (reported) kinematics; True when reached."""
    dt = 1.0 / 60.0
    params = replace(config.pbvs, tol_m=tol_m)
    for _ in range(int(timeout_s / dt)):
        T_tcp = cell.T_base_gripper() @ _T_GRIPPER_TCP
        T_rep = T_tcp @ bias
        T_err = invert_T(T_base_goal) @ T_rep
        s = pbvs_error(T_err)
        if np.linalg.norm(s[:3]) <= params.tol_m and np.linalg.norm(s[3:]) <= params.tol_rad:
            cell.set_joint_velocities(np.zeros(7))
            return True
        tw = _body_to_base(T_rep, pbvs_velocity(T_err, replace(params, gain=4.0)))
        cell.set_joint_velocities(_qdot(cell, tw, T_tcp, config.damping))
        cell.step(dt)
    cell.set_joint_velocities(np.zeros(7))
    return False


def _goal(T_goal, T_now, yaw_free):
    """The tool's goal (4, 4) as a grasp from above allows, nearest to `T_now` (the tool's pose).

    Levelled: the fingers straight down, closing along the horizontal part of `T_goal`'s y, so
    that a tilt of the estimate (or of the part on the table) does not tilt the approach; then the
    one of the two finger orders nearer to `T_now` (:func:`_nearest_flip`), or with `yaw_free`
    `T_now`'s own yaw.
    """
    z = np.array([0.0, 0.0, -1.0])
    y = T_goal[:3, 1] - (T_goal[:3, 1] @ z) * z
    if np.linalg.norm(y) < 1e-6:
        y = np.cross(z, T_goal[:3, 0])
    if yaw_free:
        x = T_now[:3, 0] - (T_now[:3, 0] @ z) * z
        if np.linalg.norm(x) > 1e-6:
            y = np.cross(z, x)
    y /= np.linalg.norm(y)
    level = make_T(np.stack([np.cross(y, z), y, z], axis=1), T_goal[:3, 3])
    return _nearest_flip(level, T_now)


def _tool_goals(T_base_obj, grasp, T_now):
    """The grasp and pre-grasp tool poses ``(T_base_grasp, T_base_pregrasp)`` (:func:`_goal`; the
    pre-grasp ``pregrasp_m`` straight above the grasp)."""
    T_grasp = _goal(T_base_obj @ grasp.T_obj_grasp, T_now, grasp.yaw_free)
    return T_grasp, make_T(np.eye(3), [0.0, 0.0, grasp.pregrasp_m]) @ T_grasp


def _nearest_flip(T_goal, T_now):
    """`T_goal` or `T_goal` turned by pi about its z (a parallel gripper's symmetry), whichever is
    nearer in rotation to `T_now`."""
    flip = T_goal @ make_T(exp_so3([0.0, 0.0, np.pi]), np.zeros(3))
    return min((T_goal, flip), key=lambda T: rotation_angle(T[:3, :3], T_now[:3, :3]))


# --- the world of one trial ------------------------------------------------------------------------------
_STABLE = {}


def _stable(mesh, upright=True):
    """:func:`tmpl.sim.cell3d.stable_pose` of a mesh, computed once per mesh (trimesh's
    ``compute_stable_poses`` takes about a second)."""
    from .cell3d import stable_pose

    key = (id(mesh), upright)
    if key not in _STABLE or _STABLE[key][0] is not mesh:
        _STABLE[key] = (mesh, stable_pose(mesh, upright=upright))
    return _STABLE[key][1]


_PARTS = {}


def rest_pose(cell, part, part_path):
    """``T_table_obj`` (4, 4) of the part as it settles in the cell's physics: dropped in its
    upright stable pose (trimesh's, :func:`tmpl.sim.cell3d.stable_pose`) at the work area's centre,
    left to settle for a second, its yaw and position on the table taken out.  trimesh's pose can
    differ from where the physics lets the part lie (T-LESS obj 4: by 15 degrees); the cell's is the
    one the trials see.  Computed once per cell and file."""
    key = ("rest", str(part_path))
    if key not in cell.cache:
        wx, wy = cell.config.work_xy
        cell.add_mesh("_rest", part_path, make_T(np.eye(3), [wx, wy, 0.002]) @ _stable(part.mesh))
        cell.step(1.0)
        T = cell.pose("_rest")
        cell.remove("_rest")
        R = T[:3, :3]
        yaw = np.arctan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])
        cell.cache[key] = make_T(exp_so3([0.0, 0.0, -yaw]), [0.0, 0.0, 0.0]) @ make_T(R, [0.0, 0.0, T[2, 3]])
    return cell.cache[key]


def _distractor_mesh(path):
    """A distractor's mesh (metres), loaded once per file."""
    from ..cad import load_part

    if str(path) not in _PARTS:
        _PARTS[str(path)] = load_part(path).mesh
    return _PARTS[str(path)]


def _place_world(cell, part, part_path, T_rest, distractors, config, rng):
    """Put the part, distractors and light of one trial into the cell; returns ``T_base_obj`` at rest."""
    wx, wy = cell.config.work_xy
    xy = np.array([wx, wy]) + rng.uniform(-config.spread_m, config.spread_m, 2)
    T = make_T(exp_so3([0.0, 0.0, rng.uniform(0, 2 * np.pi)]), [xy[0], xy[1], 0.002]) @ T_rest
    cell.add_mesh("part", part_path, T)
    kinds = list(distractors) + ["box"] * 2
    n = int(rng.integers(1, config.distractors_max + 1))
    placed = [(xy, part.diameter / 2)]
    for i, kind in enumerate(rng.permutation(kinds)[:n]):
        for _ in range(100):
            a, d = rng.uniform(0, 2 * np.pi), rng.uniform(0.10, 0.22)
            p = xy + d * np.array([np.cos(a), np.sin(a)])
            if all(np.linalg.norm(p - q) > r + 0.05 for q, r in placed):
                break
        else:
            continue
        placed.append((p, 0.05))
        yaw = make_T(exp_so3([0.0, 0.0, rng.uniform(0, 2 * np.pi)]), [p[0], p[1], 0.0])
        colour = tuple(rng.uniform(0.3, 0.8, 3)) + (1.0,)
        if kind == "box":
            _add_box(cell, f"distractor{i}", yaw, rng.uniform(0.015, 0.035, 3), colour)
        else:
            m = _distractor_mesh(kind)
            cell.add_mesh(f"distractor{i}", kind, yaw @ _stable(m, upright=False), colour)
    cell.light = {"lightDirection": [float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-0.6, 0.6)), 1.0],
                  "lightColor": [1, 1, 1], "lightAmbientCoeff": float(rng.uniform(0.35, 0.55)),
                  "lightDiffuseCoeff": float(rng.uniform(0.45, 0.7)), "lightSpecularCoeff": 0.1}
    cell.step(0.5)  # settle
    return cell.pose("part")


def _add_box(cell, name, T, half, colour):
    pb, cid = cell.pb, cell.cid
    col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=list(half), physicsClientId=cid)
    vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(half), rgbaColor=list(colour), physicsClientId=cid)
    T = T @ make_T(np.eye(3), [0, 0, half[2]])
    from .arm import _quat_xyzw

    cell.bodies[name] = pb.createMultiBody(0.2, col, vis, T[:3, 3].tolist(), _quat_xyzw(T[:3, :3]), physicsClientId=cid)


def _clear_world(cell):
    for name in list(cell.bodies):
        cell.remove(name)
    cell.dark.clear()


def _fk_bias(config, rng):
    """The reported kinematics' constant error ``T_true_reported`` in the hand frame (fault fk-bias)."""
    if config.fault != "fk-bias":
        return np.eye(4)
    a, b = rng.normal(size=3), rng.normal(size=3)
    return make_T(exp_so3(np.deg2rad(config.bias_deg) * b / np.linalg.norm(b)), config.bias_m * a / np.linalg.norm(a))


# --- one trial ----------------------------------------------------------------------------------------------
def servo_detect_params():
    """The detector settings of ``tmpl servo``: :class:`tmpl.detect.DetectParams`' defaults without
    the polish (``polish_px`` 0).  The polish was chosen on pyrender images over photographs; with
    it TinyRenderer's bracket seed 29 was not detected (picked without it)."""
    from ..detect import DetectParams

    return replace(DetectParams(), polish_px=0)


def servo_track_params(config=None):
    """The tracker settings of ``tmpl servo`` (:class:`tmpl.pipeline.TrackParams`): the cell's
    corroboration of unverified finds (`config`, a :class:`ServoConfig`), and the fixed cameras'
    joint measurement and tracking by refinement off: both were chosen on ``tmpl track``'s cells
    (pyrender images, a part at rest); the servo trials (TinyRenderer images, a part that is pushed
    and grasped) have not been run with them."""
    from ..pipeline import TrackParams

    config = ServoConfig() if config is None else config
    return TrackParams(init_agree_m=config.init_agree_m, corroborate_unverified=config.corroborate_unverified,
                       joint=False, follow=False)


def run_trial(cell, detector, grasp, part, part_path, config=ServoConfig(), rng=None, distractors=(),
              record_frames=False, max_steps=None, track_params=None):
    """One trial of the closed loop (module notes).

    Parameters
    ----------
    cell : tmpl.sim.arm.PandaCell
    detector : tmpl.detect.Detector
        With the part's database.
    grasp : Grasp
    part : tmpl.cad.Part
        The part's mesh (for its stable pose); `part_path` its CAD file (mm).
    config : ServoConfig
    rng : numpy.random.Generator
    distractors : sequence of path-like
    record_frames : bool
        Keep the images of every 5th step (for a montage).
    max_steps : int, optional
        Stop the approach after this many control steps (a quick test), before the pick.

    Returns
    -------
    TrialResult
    """
    from ..pipeline import Tracker

    rng = rng or np.random.default_rng(config.seed)
    _clear_world(cell)
    cell.reset_arm()
    T_rest = rest_pose(cell, part, part_path)
    T_base_obj0 = _place_world(cell, part, part_path, T_rest, distractors, config, rng)
    bias = _fk_bias(config, rng)
    prior = TablePrior(T_rest, cell.config.work_xy, config.spread_m + config.push_m + 0.04)
    ws = servo_workspace(cell, sigma_v=np.pi if grasp.yaw_free else 0.25)
    tracker = Tracker(detector, ws, track_params or servo_track_params(config), prior=prior)
    T_tcp_cam = invert_T(_T_GRIPPER_TCP) @ cell.T_gripper_cam
    dt = 1.0 / config.rate_hz
    hist, frames = [], []
    reached, est_T, t = None, None, 0.0
    n_steps = int(config.approach_timeout_s * config.rate_hz)
    pushed = False
    for k in range(n_steps if max_steps is None else min(n_steps, max_steps)):
        t = k * dt
        _apply_fault(cell, config, t, rng, pushed)
        pushed = pushed or (config.fault == "push" and t >= config.fault_at_s)
        imgs = {n: cell.render(n) for n in cell.cameras}
        T_hand_rep = cell.T_base_hand() @ bias
        res = tracker.step(imgs, T_hand_rep, t)
        if record_frames and k % 5 == 0:
            frames.append({"t": t, "images": imgs})
        fused = res.estimate.fused
        T_true_goal = _tool_goals(cell.pose("part"), grasp, cell.T_base_gripper() @ _T_GRIPPER_TCP)[1] @ T_tcp_cam
        true_err = pbvs_error(invert_T(T_true_goal) @ cell.T_base_hand())
        if fused is None:
            cell.set_joint_velocities(np.zeros(7))
            cell.step(dt)
            hist.append([t, np.nan, np.nan, np.linalg.norm(true_err[:3]), np.linalg.norm(true_err[3:])])
            continue
        est_T = fused.T
        T_tcp_rep = T_hand_rep @ invert_T(T_tcp_cam)
        T_cd = _tool_goals(est_T, grasp, T_tcp_rep)[1] @ T_tcp_cam
        T_cd_c = invert_T(T_cd) @ T_hand_rep
        s = pbvs_error(T_cd_c)
        hist.append([t, np.linalg.norm(s[:3]), np.linalg.norm(s[3:]), np.linalg.norm(true_err[:3]),
                     np.linalg.norm(true_err[3:])])
        if np.linalg.norm(s[:3]) <= config.pbvs.tol_m and np.linalg.norm(s[3:]) <= config.pbvs.tol_rad:
            reached = t
            break
        tw = _body_to_base(T_hand_rep, pbvs_velocity(T_cd_c, config.pbvs))
        cell.set_joint_velocities(_qdot(cell, tw, cell.T_base_hand(), config.damping))
        cell.step(dt)
    cell.set_joint_velocities(np.zeros(7))
    hist = np.array(hist, float).reshape(-1, 5)
    fin_m, fin_rad = (float(hist[-1, 3]), float(hist[-1, 4])) if len(hist) else (np.nan, np.nan)
    result = TrialResult(False, None, reached, fin_m, fin_rad, hist, frames)
    if max_steps is not None and reached is None:
        return result
    if est_T is None:
        result.cause = "not detected"
        return result
    if reached is None:
        result.cause = "timeout"
        return result
    _pick(cell, est_T, grasp, config, bias, result, T_base_obj0, record_frames)
    return result


def _apply_fault(cell, config, t, rng, pushed):
    if config.fault == "dark-camera":
        if config.fault_at_s <= t < config.fault_at_s + 1.0:
            cell.dark.add("stand")
        else:
            cell.dark.discard("stand")
    elif config.fault == "push" and not pushed and t >= config.fault_at_s:
        a = rng.uniform(0, 2 * np.pi)
        T = cell.pose("part")
        T[:2, 3] += config.push_m * np.array([np.cos(a), np.sin(a)])
        cell.set_pose("part", T)


def _pick(cell, est_T, grasp, config, bias, result, T_base_obj0, record_frames):
    """Descend, close, lift, hold: sets ``result.success`` and ``result.cause``."""
    T_tcp = cell.T_base_gripper() @ _T_GRIPPER_TCP @ bias
    T_goal = _tool_goals(est_T, grasp, T_tcp)[0]
    _move_tcp(cell, T_goal, config, 3.0, bias=bias)
    cell.grip(0.0)
    cell.step(0.8)
    closed_on_nothing = cell.opening() < 0.002
    T_lift = make_T(np.eye(3), [0.0, 0.0, config.lift_m]) @ T_goal
    _move_tcp(cell, T_lift, config, 3.0, tol_m=0.004, bias=bias)
    z0 = T_base_obj0[2, 3]
    held = True
    for _ in range(10):
        cell.step(config.hold_s / 10)
        held = held and cell.pose("part")[2, 3] - z0 >= config.success_rise_m
    if record_frames:
        result.frames.append({"t": cell.t, "images": {n: cell.render(n) for n in cell.cameras}})
    cell.grip(0.08)
    result.success = bool(held)
    if not held:
        off = result.final_error_m > config.wrong_pose_m
        result.cause = "wrong pose" if closed_on_nothing or off else "grasp slipped"


# --- many trials ------------------------------------------------------------------------------------------
@dataclass
class ServoRun:
    """Trials of one configuration and what they add up to.

    Attributes
    ----------
    trials : list of TrialResult
    config : ServoConfig
    part : str
    seconds : float
        Wall-clock time of all trials.
    """

    trials: list
    config: ServoConfig
    part: str
    seconds: float

    def summary(self):
        """``OUT/summary.json``'s object (module notes of :func:`servo_command`)."""
        n = len(self.trials)
        ok = sum(t.success for t in self.trials)
        reached = [t for t in self.trials if t.reached_s is not None]
        fails = {c: sum(t.cause == c for t in self.trials) for c in CAUSES}
        med = (lambda xs: float(np.median(xs)) if len(xs) else None)
        return {"format": 1, "part": self.part, "fault": self.config.fault, "trials": n, "successes": ok,
                "rate": ok / n if n else 0.0, "wilson95": list(wilson_interval(ok, n)), "failures": fails,
                "median_final_error_mm": med([1000 * t.final_error_m for t in reached]),
                "median_final_error_deg": med([np.rad2deg(t.final_error_rad) for t in reached]),
                "median_time_to_reach_s": med([t.reached_s for t in reached]),
                "seconds": self.seconds, "seed": self.config.seed, "rate_hz": self.config.rate_hz}


def run_servo(part_path, databases, config=ServoConfig(), distractors=(), grasp=None, progress=None,
              record_first=True):
    """Run ``config.trials`` trials, each with its own seeded world (trial i: seed ``config.seed + i``).

    Parameters
    ----------
    part_path : path-like
        The part's CAD file (mm).
    databases : list of path-like
        The part's template database (trained with :data:`tmpl.sim.arm.HAND_CAMERA`'s intrinsics
        over the cameras' distances).
    distractors : sequence of path-like
        CAD files (mm) of distractor parts.
    grasp : Grasp, optional
        Default :func:`grasp_from_mesh` on the part's resting pose in the cell (:func:`rest_pose`).
    progress : callable, optional
        Called with ``(i, TrialResult)`` after each trial.

    Returns
    -------
    ServoRun
    """
    from ..cad import load_part
    from ..detect import Detector
    from ..pipeline import set_threads
    from .arm import PandaCell

    t0 = time.perf_counter()
    part = load_part(part_path)
    detector = Detector(databases, params=servo_detect_params()).warm_up()
    if part.name not in [p.db.name for p in detector.parts]:
        raise InputError(f"--db: no database for part {part.name!r} (given: "
                         f"{', '.join(p.db.name for p in detector.parts)})")
    set_threads(1)
    trials = []
    with PandaCell() as cell:
        grasp = grasp or grasp_from_mesh(part.mesh, rest_pose(cell, part, part_path))
        for i in range(config.trials):
            rng = np.random.default_rng(config.seed + i)
            trials.append(run_trial(cell, detector, grasp, part, part_path, config, rng, distractors,
                                    record_frames=record_first and i == 0))
            if progress:
                progress(i, trials[-1])
    return ServoRun(trials, config, part.name, time.perf_counter() - t0)


def write_montage(trial, path, every=2, max_rows=8):
    """A PNG of one trial: rows of steps, one column per camera (the last row after the lift)."""
    import cv2

    frames = trial.frames[:-1][::every][:max_rows - 1] + trial.frames[-1:]
    rows = [np.hstack([f["images"][n] for n in sorted(f["images"])]) for f in frames]
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    if not cv2.imwrite(str(path), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write an image to {path}")


def plot_errors(run, path):
    """Error versus time of every trial (estimated and true, position and rotation): a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for t in run.trials:
        h = t.history
        if not len(h):
            continue
        c = "tab:green" if t.success else "tab:red"
        axes[0].plot(h[:, 0], 1000 * h[:, 3], color=c, alpha=0.4, lw=0.8)
        axes[1].plot(h[:, 0], np.rad2deg(h[:, 4]), color=c, alpha=0.4, lw=0.8)
        axes[0].plot(h[:, 0], 1000 * h[:, 1], color="k", alpha=0.15, lw=0.6, ls="--")
        axes[1].plot(h[:, 0], np.rad2deg(h[:, 2]), color="k", alpha=0.15, lw=0.6, ls="--")
    for ax, tol, unit in ((axes[0], 1000 * run.config.pbvs.tol_m, "mm"), (axes[1], np.rad2deg(run.config.pbvs.tol_rad), "deg")):
        ax.set_yscale("log")
        ax.axhline(tol, color="tab:blue", lw=0.8)
        ax.set_xlabel("approach time (s)")
        ax.set_ylabel(f"pre-grasp error ({unit})")
    axes[0].set_title(f"{run.part}, fault {run.config.fault}: true error (green: picked, red: failed),\n"
                      "dashed: as the loop estimates it", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=90)
    plt.close(fig)


def format_summary(s):
    """Lines to print for a summary."""
    lo, hi = s["wilson95"]
    fails = ", ".join(f"{c} {n}" for c, n in s["failures"].items() if n) or "none"
    mm, deg, reach = s["median_final_error_mm"], s["median_final_error_deg"], s["median_time_to_reach_s"]
    lines = [f"servo {s['part']} (fault {s['fault']}): {s['successes']}/{s['trials']} picked, rate {s['rate']:.2f} "
             f"(95% Wilson {lo:.3f}-{hi:.3f}); failures: {fails}"]
    if mm is not None:
        lines.append(f"median final pre-grasp error {mm:.1f} mm, {deg:.2f} deg; median time to reach {reach:.1f} s")
    lines.append(f"{s['seconds']:.0f} s wall-clock ({s['seconds'] / max(1, s['trials']):.1f} s per trial)")
    return lines


def check_servo_databases(databases, tol=0.1):
    """Every database must be trained with the hand camera's focal length (within `tol`): the
    detector corrects a pose for another focal length but matches templates at their trained scale,
    so a database of the default 640x480 camera finds nothing in the cell and every trial failed as
    "not detected"."""
    from ..templates import load_db
    from .arm import HAND_CAMERA

    for path in databases:
        cam = load_db(path).camera
        if max(abs(cam.fx / HAND_CAMERA.fx - 1), abs(cam.fy / HAND_CAMERA.fy - 1)) > tol:
            raise InputError(f"--db {path}: trained with a {cam.width}x{cam.height} camera of focal length "
                             f"{cam.fx:.0f} px; tmpl servo's hand camera is {HAND_CAMERA.width}x{HAND_CAMERA.height}, "
                             f"{HAND_CAMERA.fx:.0f} px: train with --camera of those intrinsics (README, Closed loop)")


def servo_command(part_path, databases, out, config=ServoConfig(), distractors=(), grasp_path=None, progress=None):
    """``tmpl servo``: check every output, run the trials, write OUT/summary.json, trials.jsonl,
    errors.png and montage.png together at the end.

    ``summary.json`` = ``{"format": 1, "trials", "successes", "rate", "wilson95": [lo, hi],
    "failures": {cause: count}, "median_final_error_mm", "median_final_error_deg",
    "median_time_to_reach_s", "seconds", ...}``; ``trials.jsonl`` one line per trial (success,
    cause, time to reach, final errors in mm and degrees).

    Returns
    -------
    (ServoRun, list of str)
        The run and the lines to print.
    """
    from ..outputs import OutputPlan
    from .arm import require_pybullet

    require_pybullet()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"-o {out}: exists and is not a folder")
    paths = {k: out / f for k, f in (("summary", "summary.json"), ("trials", "trials.jsonl"),
                                      ("errors", "errors.png"), ("montage", "montage.png"))}
    plan = OutputPlan({"part": part_path, "database": list(databases), "distractor": list(distractors),
                       "grasp file": grasp_path})
    plan.add("-o", paths["summary"]).add("-o", paths["trials"]).add("-o", paths["errors"], kind="matplotlib")
    plan.add("-o", paths["montage"], kind="cv2-image").check()
    grasp = load_grasp(grasp_path) if grasp_path else None
    check_servo_databases(databases)
    run = run_servo(part_path, databases, config, distractors, grasp, progress)
    s = run.summary()
    recs = [{"trial": i, "seed": config.seed + i, "success": t.success, "cause": t.cause, "reached_s": t.reached_s,
             "final_error_mm": 1000 * t.final_error_m, "final_error_deg": float(np.rad2deg(t.final_error_rad))}
            for i, t in enumerate(run.trials)]
    first = run.trials[0] if run.trials and run.trials[0].frames else None
    out.mkdir(parents=True, exist_ok=True)
    plan.write({paths["summary"]: lambda tmp: Path(tmp).write_text(json.dumps(s, indent=1) + "\n"),
                paths["trials"]: lambda tmp: Path(tmp).write_text("".join(json.dumps(r) + "\n" for r in recs)),
                paths["errors"]: lambda tmp: plot_errors(run, tmp),
                paths["montage"]: first and (lambda tmp: write_montage(first, tmp))})
    return run, format_summary(s) + [f"wrote {out}/summary.json, trials.jsonl, errors.png"
                                     + (", montage.png" if first else "")]
