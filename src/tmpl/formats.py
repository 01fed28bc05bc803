"""Readers and writers of the files other tools rely on (../shared/CONVENTIONS.md).

Detection JSON here; the measurement and estimate JSONL of the estimation stage beside it.

Detection JSON formats (readers accept all three; each only adds fields, never changes one):

- Format 1 (CONVENTIONS.md): detections sorted by score; ``tmpl detect --rank score --no-refine``.
- Format 2: every detection also carries ``"significance"`` (standard deviations above chance,
  :func:`tmpl.detect.significance`; null where not computed), and detections are sorted by it;
  ``tmpl detect --no-refine``.
- Format 3 (the default): format 2 plus, per detection, the refined pose and its verification
  (:mod:`tmpl.refine`)::

      "R_cam_obj_refined": [[...3x3...]] or null,  "t_cam_obj_refined": [x, y, z] or null,
      "verification": 0.87 or null,                "verification_significance": 9.4 or null,
      "verified": true

  ``R_cam_obj``/``t_cam_obj`` keep their meaning: the coarse pose of the matched template.  The
  refined pose is null where the part's database has no contour models (format 1 databases);
  consumers take the refined pose where present, else the coarse one
  (:attr:`tmpl.detect.Detection.pose`).  Detections are the verified ones among the best
  ``refine_top`` finds, sorted by ``verification_significance``, then (only with
  ``DetectParams(keep_unverified=True)``) the refined ones that failed verification
  (``"verified": false``), then any unrefined ones.  A
  detection may also carry ``"camera"`` (the camera's name, written by the multi-camera pipeline);
  readers ignore fields they do not know.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .atomic import atomic_output

__all__ = ["DETECTION_FORMAT", "detections_record", "write_json_atomic"]

DETECTION_FORMAT = 3


def detections_record(image_name, image_shape, camera, detections, time_ms, rank="significance", refined=True):
    """The detection JSON object for one image.

    Parameters
    ----------
    image_name : str
    image_shape : tuple
        ``(H, W[, C])``.
    camera : tmpl.camera.Camera
        The camera the poses are expressed in.
    detections : list of tmpl.detect.Detection
        In the detector's order.
    time_ms : float
    rank : {'significance', 'score'}
        How the detector ranked them.
    refined : bool
        Whether the detector refined them (``DetectParams.refine``): format 3; else format 2, or
        format 1 (without ``significance``) with ``rank="score"``.
    """
    fmt = DETECTION_FORMAT if refined else (2 if rank == "significance" else 1)
    dets = [d.to_dict(fmt) for d in detections]
    if fmt == 1:
        for d in dets:
            d.pop("significance", None)
    return {"format": fmt, "image": str(image_name),
            "width": int(image_shape[1]), "height": int(image_shape[0]), "K": np.asarray(camera.K).tolist(),
            "time_ms": round(float(time_ms), 2), "detections": dets}


def write_json_atomic(obj, path):
    """Write JSON to `path` atomically (see :mod:`tmpl.atomic`)."""
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1) + "\n")
    return Path(path)


# --- measurements and estimates (tmpl fuse) --------------------------------------------------------

from dataclasses import dataclass, field  # noqa: E402

from .errors import InputError  # noqa: E402
from .frames import check_rigid, check_rotation  # noqa: E402

__all__ += ["Measurement", "Step", "read_measurements", "estimate_record", "write_jsonl_atomic"]

_ROT_TOL = 1e-4  # JSON files carry rounded matrices


@dataclass
class Measurement:
    """One detection of the tracked object by one camera at one step.

    Attributes
    ----------
    camera : str
    object : str
    score : float
        0-100.
    R_cam_obj : ndarray, shape (3, 3)
    t_cam_obj : ndarray, shape (3,)
        ``T_<camera>_obj``; metres.
    """

    camera: str
    object: str
    score: float
    R_cam_obj: np.ndarray
    t_cam_obj: np.ndarray


@dataclass
class Step:
    """One time step of a measurements file.

    Attributes
    ----------
    k : int
    stamp : float
        Seconds.
    T_base_hand : ndarray, shape (4, 4) or None
        The eye-in-hand camera's pose from forward kinematics.
    detections : list of Measurement
    """

    k: int
    stamp: float
    T_base_hand: np.ndarray | None
    detections: list = field(default_factory=list)


def _finite_array(value, shape, where):
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected numbers of shape {shape}, got {value!r}") from None
    if a.shape != shape:
        raise InputError(f"{where}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}: contains NaN or infinite values")
    return a


def _parse_step(rec, where, cameras):
    if not isinstance(rec, dict):
        raise InputError(f"{where}: expected a JSON object")
    for key in ("k", "detections"):
        if key not in rec:
            raise InputError(f"{where}: missing '{key}'")
    k = rec["k"]
    if not isinstance(k, int) or isinstance(k, bool):
        raise InputError(f"{where}: 'k' must be an integer, got {k!r}")
    stamp = rec.get("stamp", float(k))
    if not isinstance(stamp, (int, float)) or not np.isfinite(stamp):
        raise InputError(f"{where}: 'stamp' must be a finite number, got {stamp!r}")
    T = None
    if rec.get("T_base_hand") is not None:
        try:
            T = check_rigid(_finite_array(rec["T_base_hand"], (4, 4), f"{where}: T_base_hand"),
                            f"{where}: T_base_hand", _ROT_TOL)
        except ValueError as e:
            raise InputError(str(e)) from None
    if not isinstance(rec["detections"], list):
        raise InputError(f"{where}: 'detections' must be a list")
    dets = []
    for j, d in enumerate(rec["detections"]):
        w = f"{where}: detections[{j}]"
        if not isinstance(d, dict):
            raise InputError(f"{w}: expected a JSON object")
        cam = d.get("camera")
        if cameras is not None and cam not in cameras:
            raise InputError(f"{w}: unknown camera {cam!r} (the workspace has {', '.join(cameras)})")
        score = d.get("score", 100.0)
        if not isinstance(score, (int, float)) or not np.isfinite(score) or not 0 <= score <= 100:
            raise InputError(f"{w}: 'score' must be a number in 0..100, got {score!r}")
        for key in ("R_cam_obj", "t_cam_obj"):
            if key not in d:
                raise InputError(f"{w}: missing '{key}'")
        R = _finite_array(d["R_cam_obj"], (3, 3), f"{w}.R_cam_obj")
        try:
            check_rotation(R, f"{w}.R_cam_obj", _ROT_TOL)
        except ValueError as e:
            raise InputError(str(e)) from None
        t = _finite_array(d["t_cam_obj"], (3,), f"{w}.t_cam_obj")
        if t[2] <= 0:
            raise InputError(f"{w}.t_cam_obj: the object must be in front of the camera (z > 0), got z = {t[2]:g}")
        dets.append(Measurement(str(cam), str(d.get("object", "")), float(score), R, t))
    return Step(k, float(stamp), T, dets)


def read_measurements(path, cameras=None):
    """Read a measurements JSONL file (CONVENTIONS.md).

    Parameters
    ----------
    path : path-like
    cameras : collection of str, optional
        The workspace's camera names; detections naming another camera are refused.

    Returns
    -------
    steps : list of Step
        In file order; ``k`` strictly increasing and ``stamp`` non-decreasing.

    Raises
    ------
    InputError
        ``FILE:LINE: what was wrong`` for the first bad line.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise InputError(f"{path}: measurements file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read measurements ({e})") from None
    steps = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{path}:{n}"
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            raise InputError(f"{where}: not a JSON object ({e.msg})") from None
        step = _parse_step(rec, where, cameras)
        if steps and (step.k <= steps[-1].k or step.stamp < steps[-1].stamp):
            raise InputError(f"{where}: steps out of order (k {step.k}, stamp {step.stamp:g} after "
                             f"k {steps[-1].k}, stamp {steps[-1].stamp:g})")
        steps.append(step)
    if not steps:
        raise InputError(f"{path}: no measurement steps")
    return steps


def estimate_record(k, stamp, estimates):
    """One estimates JSONL record.

    Parameters
    ----------
    estimates : dict
        ``'base' | 'hand' | 'fused' -> (t (3,), q (4,), P_t (3, 3), P_v (3, 3))`` or None.
    """
    out = {"k": int(k), "stamp": float(stamp)}
    for key in ("base", "hand", "fused"):
        e = estimates.get(key)
        out[key] = None if e is None else {
            "t": np.asarray(e[0]).tolist(), "q": np.asarray(e[1]).tolist(),
            "P_t": np.asarray(e[2]).tolist(), "P_v": np.asarray(e[3]).tolist()}
    return out


def write_jsonl_atomic(records, path):
    """Write one JSON object per line, atomically (see :mod:`tmpl.atomic`)."""
    with atomic_output(path) as tmp:
        with open(tmp, "w") as f:
            for r in records:
                f.write(json.dumps(r) + "\n")
    return Path(path)
