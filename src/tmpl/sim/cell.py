"""A simulated multi-camera cell: an eye-in-hand camera approaching a part, fixed cameras around it,
noisy pose measurements with the workspace's noise model, outliers and dropouts.

The measurement noise follows the estimators' model exactly (per camera axis, scaled by
``(z / reference_m) ** exponent``, left-perturbation rotation noise), so that filter consistency
(NEES) can be checked against it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..estimation.types import Measurement, Step
from ..formats import measurement_records
from ..frames import exp_so3, invert_T, make_T
from ..viewsphere import look_at_pose
from ..workspace import workspace_from_dict

__all__ = ["default_workspace", "isotropic_workspace", "simulate_approach", "Simulation", "camera_looking_at",
           "steps_to_records", "noisy_measurement"]


def camera_looking_at(position, target, up=(0.0, 0.0, 1.0)):
    """``T_base_cam`` of an OpenCV camera at `position` (base, m) looking at `target`."""
    position, target = np.asarray(position, float), np.asarray(target, float)
    d = position - target
    dist = float(np.linalg.norm(d))
    R_cam_base, t_cam_base = look_at_pose(d / dist, dist, 0.0, target)
    return invert_T(make_T(R_cam_base, t_cam_base))


def default_workspace(sigma_t=0.01, sigma_v=0.01, process_t=0.001, process_v=0.001, target=(0.6, 0.0, 0.0)):
    """The paper's cell, approximately: an eye-in-hand camera and two fixed cameras ~1.2 m from the
    work area (a torso camera above and behind, a side camera), every camera with ``sigma_t`` (m) and
    ``sigma_v`` (rad) at 1 m, noise growing linearly with distance; isotropic process noise."""
    target = np.asarray(target, float)
    torso = camera_looking_at(target + [-0.9, 0.0, 0.8], target)
    side = camera_looking_at(target + [0.1, 1.0, 0.65], target)
    return isotropic_workspace({"hand": None, "torso": torso, "side": side}, sigma_t, sigma_v, process_t, process_v,
                               source="simulated workspace")


def isotropic_workspace(cameras, sigma_t, sigma_v, process_t, process_v, camera=None, source="workspace"):
    """A Workspace whose cameras share their sigmas (at 1 m, growing linearly with distance; one
    number for all three axes, or three per camera axis); isotropic process noise.

    Parameters
    ----------
    cameras : dict of str -> ndarray (4, 4) or None
        ``T_base_cam`` of each fixed camera; None for the eye-in-hand one.
    camera : dict, optional
        camera.json fields given to every camera.
    """
    sig = {"sigma_t": np.broadcast_to(np.asarray(sigma_t, float), (3,)).tolist(),
           "sigma_v": np.broadcast_to(np.asarray(sigma_v, float), (3,)).tolist()}
    if camera is not None:
        sig["camera"] = camera
    cams = {n: ({"mount": "eye_in_hand", **sig} if T is None else {"mount": "fixed", "T_base_cam": np.asarray(T).tolist(), **sig})
            for n, T in cameras.items()}
    return workspace_from_dict({
        "format": 1, "cameras": cams,
        "process": {"hand": {"sigma_t": [process_t] * 3, "sigma_v": [process_v] * 3},
                    "base": {"sigma_t": [process_t] * 3, "sigma_v": [process_v] * 3}},
        "noise_distance": {"reference_m": 1.0, "exponent": 1.0}}, source)


@dataclass
class Simulation:
    """A simulated run: the steps as `tmpl fuse` reads them, and the truth."""

    steps: list
    truth: np.ndarray  # (K, 4, 4) T_base_obj per step


def noisy_measurement(workspace, spec, T_base_hand, T_base_obj, rng):
    """What camera `spec` measures of the part at `T_base_obj`: ``(R_cam_obj (3, 3), t_cam_obj (3,))``
    with the workspace's noise model (per camera axis, scaled with depth, left rotation noise)."""
    T_base_cam = T_base_hand if spec.mount == "eye_in_hand" else spec.T_base_cam
    T_cam_obj = invert_T(T_base_cam) @ T_base_obj
    scale = workspace.noise_scale(T_cam_obj[2, 3])
    R = exp_so3(rng.normal(0, 1, 3) * spec.sigma_v * scale) @ T_cam_obj[:3, :3]
    return R, T_cam_obj[:3, 3] + rng.normal(0, 1, 3) * spec.sigma_t * scale


def simulate_approach(workspace, n_steps=200, rng=None, start_m=1.0, end_m=0.3, T_base_obj=None,
                      random_walk=False, outlier_rate=0.0, dropout_rate=0.0, object_name="part"):
    """The eye-in-hand camera approaches the part from `start_m` to `end_m` along an arc.

    Parameters
    ----------
    workspace : Workspace
    n_steps : int
    rng : numpy.random.Generator
    start_m, end_m : float
        Hand camera distance to the part at the first and last step.
    T_base_obj : ndarray, shape (4, 4), optional
        The part's pose (default: at (0.6, 0, 0), turned 30 degrees about z).
    random_walk : bool
        Move the part by the workspace's ``process.base`` noise every step (isotropic sigmas make
        the hand-frame motion noise the same, so both estimators' models hold exactly).
    outlier_rate : float
        Probability that a detection is a wrong template: a random rotation and a position off by
        up to 0.2 m.
    dropout_rate : float
        Probability that a camera sees nothing at a step.
    """
    rng = rng or np.random.default_rng(0)
    T_obj = make_T(exp_so3([0.0, 0.0, np.pi / 6]), [0.6, 0.0, 0.0]) if T_base_obj is None else T_base_obj.copy()
    target = T_obj[:3, 3].copy()
    steps, truth = [], []
    for k in range(n_steps):
        if random_walk and k:
            T_obj = T_obj.copy()
            T_obj[:3, :3] = exp_so3(rng.normal(0, 1, 3) * workspace.process_base_v) @ T_obj[:3, :3]
            T_obj[:3, 3] = T_obj[:3, 3] + rng.normal(0, 1, 3) * workspace.process_base_t
        s = k / max(n_steps - 1, 1)
        dist = start_m + (end_m - start_m) * s
        az = np.deg2rad(-40 + 60 * s)
        el = np.deg2rad(65 - 20 * s)
        pos = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        T_base_hand = camera_looking_at(pos, target)
        dets = []
        for name, spec in workspace.cameras.items():
            if rng.random() < dropout_rate:
                continue
            R, t = noisy_measurement(workspace, spec, T_base_hand, T_obj, rng)
            if rng.random() < outlier_rate:
                axis = rng.normal(size=3)
                R = exp_so3(axis / np.linalg.norm(axis) * rng.uniform(0.5, np.pi)) @ R
                t = t + rng.uniform(-0.2, 0.2, 3)
                t[2] = max(t[2], 0.05)
            dets.append(Measurement(name, object_name, 100.0, R, t))
        steps.append(Step(k, 0.1 * k, T_base_hand, dets))
        truth.append(T_obj)
    return Simulation(steps, np.array(truth))


def steps_to_records(steps):
    """Measurements JSONL records of CONVENTIONS.md for `steps` (:func:`tmpl.formats.measurement_records`)."""
    return measurement_records(steps)
