"""The rendered cell behind ``tmpl simulate``: the paper's simulated experiment as images.

A table (wood-textured, plain, or textured with a photograph) in the robot's base frame, its top at z = 0; the
part resting on it in one of its stable poses (trimesh's ``compute_stable_poses``: the one whose
CAD +z points most nearly up among those with a probability of at least 5 %, so that cameras above
the table see it from the hemisphere ``tmpl train`` samples by default), turned about the vertical
by the seed; distractor parts around it, each in its most probable stable pose; two lights fixed in
the world.  Cameras:

- the eye-in-hand camera (the moving arm's) approaches from ``start_m`` to ``end_m`` along an arc,
  looking at the part with some wobble (the look-at point and the roll about the optical axis
  swing slowly);
- the fixed cameras of the workspace (by default :func:`paper_workspace`: the other arm's camera
  held still and the torso camera).

Each frame gets sensor noise (Gaussian, per pixel and channel, and a small exposure change).  The
kinematics written for the eye-in-hand camera (``T_cam_base`` of its scene, the arm's forward
kinematics) carry the arm's error against the true camera pose: a first-order Gauss-Markov process
in the hand frame whose per-step innovation has the workspace's ``process.hand`` sigmas, so that
the displacement between two steps errs by about those sigmas, as estimator II assumes, while the
error itself stays bounded (std ``sigma / sqrt(1 - corr^2)``).  Truth (``scene_gt``) is the true
camera pose's.

The recording (CONVENTIONS.md "Recording", :mod:`tmpl.recording`) holds rgb, depth, mask_visib,
scene_camera, scene_gt and scene_gt_info per camera, the part's model in BOP's models/ (mm), and
the workspace used (``workspace.json``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import DEFAULT_CAMERA
from ..errors import InputError
from ..frames import exp_so3, invert_T, make_T
from .cell import camera_looking_at, isotropic_workspace

__all__ = ["CellConfig", "SimulateResult", "PAPER_SIGMAS", "paper_workspace", "with_arm_error", "arm_errors", "simulate_cell", "stable_pose", "approach_poses", "wood_texture"]

_TABLE_COLOUR = (0.55, 0.47, 0.38, 1.0)
_DISTRACTOR_COLOURS = [(0.35, 0.45, 0.65, 1.0), (0.65, 0.35, 0.30, 1.0), (0.40, 0.60, 0.40, 1.0),
                       (0.80, 0.75, 0.55, 1.0)]


@dataclass(frozen=True)
class CellConfig:
    """``tmpl simulate`` settings (its defaults).

    Attributes
    ----------
    steps : int
        Time steps (one image per camera each).
    rate_hz : float
        Camera rate; step k is at ``k / rate_hz`` s.
    start_m, end_m : float
        The eye-in-hand camera's distance to the part at the first and the last step.
    azimuth_deg, elevation_deg : (float, float)
        The approach arc around the part: from the first to the second value (degrees, base frame).
    wobble_m : float
        Amplitude of the look-at point's wobble (m).
    wobble_roll_deg : float
        Amplitude of the roll about the optical axis (degrees).
    noise_grey : float
        Std of the per-pixel sensor noise (grey levels).
    arm_error_corr : float
        Correlation per step of the arm's kinematic error (0: white).
    table : {'wood', 'plain'}
        The table top without a photograph: a seeded wood texture (:func:`wood_texture`) or one
        plain colour.
    part_xy : (float, float)
        Where the part rests on the table (base frame, m).
    table_size_m : (float, float)
    distractor_ring_m : (float, float)
        Distractors are placed this far from the part's centre (m).
    image_format : {'png', 'jpg'}
    seed : int
    """

    steps: int = 200
    rate_hz: float = 30.0
    start_m: float = 1.0
    end_m: float = 0.3
    azimuth_deg: tuple = (-50.0, -10.0)
    elevation_deg: tuple = (60.0, 45.0)
    wobble_m: float = 0.015
    wobble_roll_deg: float = 4.0
    noise_grey: float = 2.5
    arm_error_corr: float = 0.9
    table: str = "wood"
    part_xy: tuple = (0.6, 0.0)
    table_size_m: tuple = (3.0, 3.0)
    distractor_ring_m: tuple = (0.09, 0.2)
    image_format: str = "jpg"
    seed: int = 0


@dataclass
class SimulateResult:
    path: Path
    steps: int
    cameras: list
    seconds: float
    T_base_obj: np.ndarray = field(repr=False, default=None)


# Each camera's measurement sigmas at 1 m (m and rad per camera axis x, y, z): the errors of tmpl's
# refined detections in the default cell, calibrated as the paper calibrated its Table I, on two cells
# (seeds 0 and 1: the part turned differently on the table), pooled over both (calibrate_noise: bias
# and autocorrelated scatter), in two rounds (the candidates the gate lets through depend on the sigmas):
#   tmpl simulate cad/bracket.stl -o cell --distractors cad/flange.stl --seed S   (200 steps)
#   tmpl train cad/bracket.stl --distances 0.3,0.37,0.45,0.55,0.67,0.82,1.0 -o bracket.h5
#   tmpl track cell --db bracket.h5 -o est.jsonl --calibrate ws.json              (steps 100-199)
# and checked on another cell (seed 2) and another part (T-LESS obj 05).  What they say: every camera
# sees its image-plane position (x, y) far better than its depth, and its rotation about its optical
# axis (z) better than its tilts; the eye-in-hand camera's tilt about its x axis is poor at 0.3-0.5 m
# (the bracket's contour barely changes under a 10 degree tilt there) and its errors persist for a few
# steps; a fixed camera filming a static scene repeats its error at every step (seed 1: the left camera
# 9 degrees off throughout), which the calibration counts in full.  The coarse template poses these
# replace erred about 0.25 rad on every axis.
PAPER_SIGMAS = {"hand": ((0.00096, 0.0041, 0.012), (0.2, 0.061, 0.026)),
                "left": ((0.0016, 0.00048, 0.017), (0.089, 0.094, 0.02)),
                "torso": ((0.00086, 0.00073, 0.0093), (0.039, 0.019, 0.022))}


def paper_workspace(camera=DEFAULT_CAMERA, target=(0.6, 0.0, 0.02), sigmas=None, process_t=0.001, process_v=0.001):
    """The paper's cell (Sec. III, Table I): three cameras on a Baxter-like robot.

    - ``hand``: the moving arm's eye-in-hand camera;
    - ``left``: the other arm's hand camera, held still about 0.6 m from the work area, from the side;
    - ``torso``: the camera on the robot's torso, above and behind, about 0.8 m from the work area.

    Each camera measures with its sigmas at 1 m, growing linearly with distance (and with the
    detector's significance, :func:`tmpl.estimation.estimators.noise_factor`); process noise
    ``process_t``/``process_v`` per step (Table I's Q).  The paper calibrated its Table I (0.01 m,
    0.01 rad at 1 m) on its detector; the defaults, :data:`PAPER_SIGMAS`, are calibrated the same way
    on tmpl's refined detections in this cell (``tmpl track --calibrate``), per camera axis: an
    isotropic sigma would tell the fusion that the eye-in-hand camera's tilts are as good as its
    roll, and pull the fused orientation toward its errors.

    Parameters
    ----------
    camera : tmpl.camera.Camera
        The intrinsics of every camera (written into the workspace's ``camera`` fields).
    target : (float, float, float)
        The work area the fixed cameras look at (base frame, m).
    sigmas : dict of str -> (sigma_t (3,), sigma_v (3,)), optional
        Per camera, m and rad at 1 m; default :data:`PAPER_SIGMAS`.
    """
    from dataclasses import replace

    target = np.asarray(target, float)
    left_dir = np.array([np.cos(np.deg2rad(50)) * np.cos(np.deg2rad(75)),
                         np.cos(np.deg2rad(50)) * np.sin(np.deg2rad(75)), np.sin(np.deg2rad(50))])
    left = camera_looking_at(target + 0.6 * left_dir, target)
    torso = camera_looking_at([0.05, -0.05, 0.58], target)
    ws = isotropic_workspace({"hand": None, "left": left, "torso": torso}, 0.01, 0.01, process_t, process_v,
                             camera.to_dict(), "paper workspace (tmpl.sim.cell3d)")
    sig = PAPER_SIGMAS if sigmas is None else sigmas
    return replace(ws, cameras={n: replace(c, sigma_t=np.array(sig[n][0], float), sigma_v=np.array(sig[n][1], float))
                                for n, c in ws.cameras.items()})


def stable_pose(mesh, min_probability=0.05, upright=True):
    """``T_table_obj`` (4, 4) of a mesh resting on the plane z = 0.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Metres, object frame.
    upright : bool
        Among the poses at least `min_probability` likely, the one whose object +z points most
        nearly up; else the most probable.
    """
    Ts, probs = mesh.compute_stable_poses()
    if len(Ts) == 0:
        raise InputError("simulate: the part has no stable pose (is the mesh closed?)")
    order = np.argsort(-probs, kind="stable")
    if upright:
        ok = [i for i in order if probs[i] >= min_probability] or [order[0]]
        i = max(ok, key=lambda j: Ts[j][2, 2])
    else:
        i = order[0]
    return np.asarray(Ts[i], float)


def _yawed(T_table_obj, yaw, xy):
    T = make_T(exp_so3([0.0, 0.0, yaw]), [xy[0], xy[1], 0.0]) @ T_table_obj
    return T


def approach_poses(config, target, rng):
    """True ``T_base_hand`` (K, 4, 4) of the eye-in-hand camera over the approach."""
    K = config.steps
    s = np.linspace(0.0, 1.0, K) if K > 1 else np.zeros(1)
    dist = config.start_m + (config.end_m - config.start_m) * s
    az = np.deg2rad(config.azimuth_deg[0] + (config.azimuth_deg[1] - config.azimuth_deg[0]) * s)
    el = np.deg2rad(config.elevation_deg[0] + (config.elevation_deg[1] - config.elevation_deg[0]) * s)
    phase = rng.uniform(0, 2 * np.pi, 4)
    tau = np.arange(K) / max(config.rate_hz, 1e-9)
    out = np.empty((K, 4, 4))
    for k in range(K):
        pos = target + dist[k] * np.array([np.cos(el[k]) * np.cos(az[k]), np.cos(el[k]) * np.sin(az[k]), np.sin(el[k])])
        look = target + config.wobble_m * (dist[k] / config.start_m) * np.array(
            [np.sin(1.3 * tau[k] + phase[0]), np.sin(0.9 * tau[k] + phase[1]), 0.3 * np.sin(1.1 * tau[k] + phase[2])])
        roll = np.deg2rad(config.wobble_roll_deg) * np.sin(0.7 * tau[k] + phase[3])
        out[k] = camera_looking_at(pos, look) @ make_T(exp_so3([0.0, 0.0, roll]), np.zeros(3))
    return out


def with_arm_error(ws, corr):
    """`ws` with the std of the arm error :func:`arm_errors` draws from its ``process.hand`` sigmas
    (``sigma / sqrt(1 - corr^2)``) as its ``kinematics``, unless it gives its own."""
    from dataclasses import replace

    if np.any(ws.kinematics_t) or np.any(ws.kinematics_v):
        return ws
    s = 1.0 / np.sqrt(1.0 - corr ** 2)
    return replace(ws, kinematics_t=ws.process_hand_t * s, kinematics_v=ws.process_hand_v * s)


def arm_errors(n, sigma_t, sigma_v, corr, rng):
    """The arm's kinematic error per step, ``T_true_reported`` (n, 4, 4) in the hand frame: a
    first-order Gauss-Markov process with per-step innovation sigmas `sigma_t` (m), `sigma_v` (rad)."""
    e = np.zeros(6)
    scale = np.concatenate([sigma_t, sigma_v])
    out = np.empty((n, 4, 4))
    for k in range(n):
        w = rng.normal(size=6) * scale
        e = w / np.sqrt(1 - corr ** 2) if k == 0 else corr * e + w
        out[k] = make_T(exp_so3(e[3:]), e[:3])
    return out


def _quad(size_x, size_y, centre_xy, image=None, colour=_TABLE_COLOUR):
    """The table top: a rectangle at z = 0, textured with `image` (RGB uint8) or plain."""
    import trimesh

    hx, hy = size_x / 2, size_y / 2
    cx, cy = centre_xy
    v = np.array([[cx - hx, cy - hy, 0], [cx + hx, cy - hy, 0], [cx + hx, cy + hy, 0], [cx - hx, cy + hy, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    if image is None:
        return trimesh.Trimesh(v, f, process=False)
    from PIL import Image

    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    vis = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(np.ascontiguousarray(image)))
    return trimesh.Trimesh(v, f, visual=vis, process=False)


def wood_texture(rng, size=1024):
    """A seeded workbench texture (RGB uint8, (size, size, 3)): wood-like grain, knots of colour,
    fine noise; low contrast, as a real table top gives the detector some clutter."""
    import cv2

    def smooth(n, scale):
        small = rng.normal(size=(max(2, size // scale), max(2, size // scale))).astype(np.float32)
        return cv2.resize(small, (n, n), interpolation=cv2.INTER_CUBIC)

    y = np.linspace(0, 1, size, dtype=np.float32)[:, None]
    warp = 0.06 * smooth(size, 128) + 0.01 * smooth(size, 16)
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (38 * (y + warp)))
    shade = 0.85 + 0.10 * grain + 0.05 * smooth(size, 64) + 0.015 * rng.normal(size=(size, size)).astype(np.float32)
    base = np.array([190, 145, 100], np.float32)
    return np.clip(shade[..., None] * base, 0, 255).astype(np.uint8)


def _light_pose(direction):
    """An OpenGL light pose shining along `direction` (its -z)."""
    z = -np.asarray(direction, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    return make_T(np.stack([x, np.cross(z, x), z], axis=1), np.zeros(3))


def _place_distractors(meshes, centre_xy, part_radius, ring, rng):
    placed = []  # (xy, radius)
    out = []
    for m in meshes:
        T0 = stable_pose(m, upright=False)
        r = float(np.linalg.norm(m.bounding_box.extents)) / 2
        for _ in range(200):
            a = rng.uniform(0, 2 * np.pi)
            d = rng.uniform(ring[0] + r, ring[1] + r)
            xy = np.asarray(centre_xy) + d * np.array([np.cos(a), np.sin(a)])
            if np.linalg.norm(xy - centre_xy) >= part_radius + r and all(
                    np.linalg.norm(xy - p) >= rp + r for p, rp in placed):
                placed.append((xy, r))
                out.append(_yawed(T0, rng.uniform(0, 2 * np.pi), xy))
                break
    return out


def _noisy(colour, sigma, rng):
    gain = 1.0 + rng.normal(0, 0.02)
    noisy = colour.astype(np.float32) * gain + rng.normal(0, sigma, colour.shape).astype(np.float32)
    return np.clip(noisy + 0.5, 0, 255).astype(np.uint8)


def _gt_info(full, visible):
    def bbox(m):
        ys, xs = np.nonzero(m)
        if len(xs) == 0:
            return [-1, -1, -1, -1]
        return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]

    n_all, n_vis = int(full.sum()), int(visible.sum())
    return {"bbox_obj": bbox(full), "bbox_visib": bbox(visible), "px_count_all": n_all,
            "px_count_valid": n_all, "px_count_visib": n_vis, "visib_fract": n_vis / n_all if n_all else 0.0}


def simulate_cell(part_path, out, config=CellConfig(), workspace=None, distractors=(), table_image=None,
                  units="mm", progress=False):
    """Render the cell over the approach and write it as a recording.

    Parameters
    ----------
    part_path : path-like
        The part's CAD file.
    out : path-like
        The recording folder (replaced when complete).
    config : CellConfig
    workspace : tmpl.workspace.Workspace, optional
        Cameras, their intrinsics (``camera`` fields; default 640x480) and the noise model
        (default :func:`paper_workspace`).  Needs one eye-in-hand camera.
    distractors : sequence of path-like
        CAD files of distractor parts (same `units`).
    table_image : ndarray (H, W, 3) uint8, optional
        A photograph for the table top (default: ``config.table``).
    units : {'mm', 'cm', 'm'}
    progress : bool

    Returns
    -------
    SimulateResult
    """
    from ..cad import load_part
    from ..recording import RecordingWriter
    from ..render import SceneRenderer

    t0 = time.perf_counter()
    ws = workspace or paper_workspace()
    if ws.hand is None:
        raise InputError(f"{ws.source}: simulate needs an eye-in-hand camera")
    if config.steps < 1:
        raise InputError(f"--steps: expected at least 1, got {config.steps}")
    if not config.rate_hz > 0:
        raise InputError(f"--rate: expected a positive rate, got {config.rate_hz:g}")
    from ..checks import integer, number

    number(config.start_m, "--start (m)", 0.0, 100.0, lo_open=True)
    number(config.end_m, "--end (m)", 0.0, 100.0, lo_open=True)
    integer(config.seed, "--seed", 0, 2 ** 63 - 1)  # numpy's generators take no negative seed
    RecordingWriter.check_destination(out)  # before rendering anything
    ws = with_arm_error(ws, config.arm_error_corr)
    rng = np.random.default_rng(config.seed)
    part = load_part(part_path, units)
    for name, d in (("--start", config.start_m), ("--end", config.end_m)):
        if d < part.diameter / 2 + 0.01:  # the camera inside the part's bounding sphere, or within 1 cm of it
            raise InputError(f"{name}: {d:g} m puts the camera inside the part or closer than 1 cm to it "
                             f"(it is {part.diameter * 1000:.1f} mm across)")
    others = [load_part(p, units).mesh for p in distractors]
    T_base_obj = _yawed(stable_pose(part.mesh), rng.uniform(0, 2 * np.pi), config.part_xy)
    centre = T_base_obj[:3, :3] @ np.asarray(part.mesh.bounding_box.centroid) + T_base_obj[:3, 3]
    if table_image is None and config.table == "wood":
        table_image = wood_texture(np.random.default_rng(config.seed))
    elif table_image is None and config.table != "plain":
        raise InputError(f"table: expected 'wood' or 'plain', got {config.table!r}")
    scene = SceneRenderer(ambient=0.18)
    scene.add_mesh(_quad(*config.table_size_m, config.part_xy, table_image), np.eye(4), colour=_TABLE_COLOUR)
    scene.add_mesh(part.mesh, T_base_obj, label="part")
    for i, T in enumerate(_place_distractors(others, np.asarray(config.part_xy), part.diameter / 2,
                                             config.distractor_ring_m, rng)):
        scene.add_mesh(others[i], T, colour=_DISTRACTOR_COLOURS[i % len(_DISTRACTOR_COLOURS)])
    scene.add_light(_light_pose([0.3, 0.4, -1.0]), intensity=2.2)
    scene.add_light(_light_pose([-0.6, -0.2, -0.5]), intensity=1.2)
    cams = {n: ws.camera(n, DEFAULT_CAMERA) for n in ws.cameras}
    T_hand_true = approach_poses(config, centre, rng)
    err = arm_errors(config.steps, ws.process_hand_t, ws.process_hand_v, config.arm_error_corr, rng)
    names = list(ws.cameras)
    static = {n: _render_view(scene, invert_T(ws.cameras[n].T_base_cam), cams[n]) for n in ws.fixed}
    suffix = "." + config.image_format.lower().lstrip(".")
    if suffix not in (".png", ".jpg"):
        raise InputError(f"image format: expected png or jpg, got {config.image_format!r}")
    with RecordingWriter(out, {n: i + 1 for i, n in enumerate(names)}, {part.name: 1}, suffix) as w:
        for k in _progress(range(config.steps), progress):
            w.add_step(k / config.rate_hz)
            for n in names:
                if n == ws.hand:
                    T_cam_base_true = invert_T(T_hand_true[k])
                    view = _render_view(scene, T_cam_base_true, cams[n])
                    T_cam_base_rep = invert_T(T_hand_true[k] @ err[k])
                else:
                    view = static[n]
                    T_cam_base_true = T_cam_base_rep = invert_T(ws.cameras[n].T_base_cam)
                colour, depth, full, visible = view
                w.add_image(n, k, _noisy(colour, config.noise_grey, rng), cams[n].K, T_cam_base_rep,
                            truth=[(1, T_cam_base_true @ T_base_obj)], depth_m=depth, masks_visib=[visible],
                            gt_info=[_gt_info(full, visible)])
        w.write_file("workspace.json", json.dumps(ws.to_dict(), indent=1) + "\n")
        _write_model(w, part)
        path = w.close()
    return SimulateResult(path, config.steps, names, time.perf_counter() - t0, T_base_obj)


def _render_view(scene, T_cam_base, camera):
    r = scene.render(T_cam_base, camera)
    full, visible = scene.render_masks(T_cam_base, camera, "part", r.depth)
    return r.colour, r.depth, full, visible


def _write_model(writer, part):
    """BOP's models/obj_000001.ply (mm) and models_info.json, with the symmetries found from the mesh
    (:func:`tmpl.dataset.export.model_info`), so that ``tmpl track --truth`` counts a pose
    equivalent under them as right."""
    import trimesh

    from ..dataset.export import model_info

    m = part.mesh.copy()
    m.apply_scale(1000.0)
    writer.write_file("models/models_info.json", json.dumps({"1": model_info(part).to_json()}, indent=1) + "\n")
    data = trimesh.exchange.ply.export_ply(m, encoding="binary")
    p = writer.tmp / "models" / "obj_000001.ply"
    p.write_bytes(data)


def _progress(it, show):
    if not show:
        return it
    from tqdm import tqdm

    return tqdm(it, desc="simulate", unit="step")
