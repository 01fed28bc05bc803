"""Readers and writers of the files other tools rely on (../shared/CONVENTIONS.md).

Detection JSON here; the measurement and estimate JSONL of the estimation stage beside it (their
data types, :class:`~tmpl.estimation.types.Measurement` and :class:`~tmpl.estimation.types.Step`,
belong to estimation).

Measurements JSONL: CONVENTIONS.md's format, plus one optional field per detection,
``"significance"`` (the detector's, :func:`tmpl.detect.significance`; absent or null: unknown), and
per step an optional ``"twin"`` and (format 2, ``"format": 2`` on that line) ``"joint"``, the fixed
cameras' joint measurement (:class:`~tmpl.estimation.types.JointMeasurement`).  Old files read as
before.

Detection JSON formats (readers accept all three; each only adds fields, never changes one):

- Format 1 (CONVENTIONS.md): detections sorted by score, one camera (the top-level ``K``) for
  all; ``tmpl detect --rank score --no-refine``, which refuses detections whose cameras differ
  (format 1 cannot say so).
- Format 2: every detection also carries ``"significance"`` (standard deviations above chance,
  :func:`tmpl.detect.significance`; null where not computed), and detections are sorted by it.
  Read, no longer written.
- Format 3 (written by every other ``tmpl detect``): format 2 plus, per detection, the camera its
  pose was computed with and the refined pose with its verification (:mod:`tmpl.refine`)::

      "intrinsics": {"fx", "fy", "cx", "cy", "width", "height"},
      "R_cam_obj_refined": [[...3x3...]] or null,  "t_cam_obj_refined": [x, y, z] or null,
      "verification": 0.87 or null,                "verification_significance": 9.4 or null,
      "verified": true

  ``intrinsics`` are camera.json's fields (not named ``"camera"``, which in measurement records is
  the camera's name): detections from several databases trained with different cameras, run
  without a test camera, each carry their own training camera; the top-level ``"K"`` stays the
  test camera, or the first database's.  ``R_cam_obj``/``t_cam_obj`` keep their meaning: the coarse
  pose of the matched template.  The refined pose is null with ``--no-refine`` and where the part's
  database has no contour models (format 1 databases); consumers take the refined pose where
  present, else the coarse one (:attr:`tmpl.detect.Detection.pose`).  With refinement the
  detections are the verified ones among the best ``refine_top`` finds, sorted by
  ``verification_significance``, then (only with ``DetectParams(keep_unverified=True)``) the
  refined ones that failed verification (``"verified": false``), then any unrefined ones.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .outputs import atomic_write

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
        The test camera, or the first database's: the top-level ``K``, and the camera of any
        detection that does not carry its own.
    detections : list of tmpl.detect.Detection
        In the detector's order.
    time_ms : float
    rank : {'significance', 'score'}
        How the detector ranked them.
    refined : bool
        Whether the detector refined them (``DetectParams.refine``).  Format 3, or format 1 (no
        ``significance``, ``intrinsics`` nor refined pose) with ``rank="score"`` and ``refined=False``.

    Raises
    ------
    InputError
        Format 1 for detections whose cameras differ.
    """
    fmt = DETECTION_FORMAT if (refined or rank == "significance") else 1
    dets = [d.to_dict(fmt) for d in detections]
    K = np.asarray(camera.K).tolist()
    if fmt == 1:
        used = {json.dumps((d.intrinsics or camera).to_dict(), sort_keys=True) for d in detections}
        if len(used) > 1:
            raise InputError("--rank score writes detection JSON format 1, which holds one camera, but the "
                             "databases were trained with different cameras: give the test camera with --camera")
        if detections and detections[0].intrinsics is not None:  # format 1's K: the camera of its poses
            K = np.asarray(detections[0].intrinsics.K).tolist()
        for d in dets:
            d.pop("significance", None)
    else:
        for d in dets:
            d.setdefault("intrinsics", camera.to_dict())
    return {"format": fmt, "image": str(image_name),
            "width": int(image_shape[1]), "height": int(image_shape[0]), "K": K,
            "time_ms": round(float(time_ms), 2), "detections": dets}


def write_json_atomic(obj, path):
    """Write JSON to `path` atomically (see :func:`tmpl.outputs.atomic_write`)."""
    return atomic_write(path, lambda tmp: write_json(obj, tmp))


def write_json(obj, path):
    """Write JSON to `path` directly (a staged temporary file of an output plan)."""
    Path(path).write_text(json.dumps(obj, indent=1) + "\n")


# --- measurements and estimates (tmpl fuse) --------------------------------------------------------

from .errors import InputError, parse_json, read_text  # noqa: E402
from .estimation.types import JointMeasurement, Measurement, Step  # noqa: E402
from .frames import check_rotation  # noqa: E402

__all__ += ["read_measurements", "measurement_records", "estimate_record", "write_jsonl_atomic"]

_ROT_TOL = 1e-4  # JSON files carry rounded matrices
MEASUREMENTS_FORMAT = 2  # the newest a line may carry: 2 adds "joint"; a line without "format" is 1


def _parse_step(rec, where, cameras, require_hand=False):
    from .checks import integer, mapping, number, rigid

    mapping(rec, where)
    for key in ("k", "detections"):
        if key not in rec:
            raise InputError(f"{where}: missing '{key}'")
    k = integer(rec["k"], f"{where}: 'k'", 0, 2 ** 62)
    stamp = number(rec.get("stamp", float(k)), f"{where}: 'stamp'")
    T = None
    if rec.get("T_base_hand") is not None:
        T = rigid(rec["T_base_hand"], f"{where}: T_base_hand", _ROT_TOL)
    elif require_hand:
        raise InputError(f"{where}: step k={k} has no T_base_hand (the workspace has an eye-in-hand camera)")
    if not isinstance(rec["detections"], list):
        raise InputError(f"{where}: 'detections' must be a list")
    dets = []
    for j, d in enumerate(rec["detections"]):
        w = f"{where}: detections[{j}]"
        mapping(d, w)
        cam = d.get("camera")
        if not isinstance(cam, str) or (cameras is not None and cam not in cameras):
            raise InputError(f"{w}: unknown camera {cam!r} (the workspace has {', '.join(cameras or ())})")
        score = number(d.get("score", 100.0), f"{w}: 'score'", 0.0, 100.0)
        obj, R, t = _object_pose(d, w, "cam")
        if t[2] <= 0:
            raise InputError(f"{w}.t_cam_obj: the object must be in front of the camera (z > 0), got z = {t[2]:g}")
        sig = d.get("significance")
        sig = float("nan") if sig is None else number(sig, f"{w}: 'significance'", -1e6, 1e6)
        dets.append(Measurement(cam, obj, score, R, t, sig))
    twin = None if rec.get("twin") is None else rigid(rec["twin"], f"{where}: twin", _ROT_TOL)
    fmt = integer(rec.get("format", 1), f"{where}: 'format'", 1, 2 ** 31)
    if fmt > MEASUREMENTS_FORMAT:
        raise InputError(f"{where}: measurements format {fmt} is newer than this tmpl reads (1-{MEASUREMENTS_FORMAT})")
    joint = None
    if rec.get("joint") is not None:
        if fmt < 2:
            raise InputError(f"{where}: 'joint' needs \"format\": 2 on its line")
        joint = _parse_joint(rec["joint"], f"{where}: joint", cameras)
    return Step(k, stamp, T, dets, twin, joint)


def _object_pose(d, w, frame):
    """A record's ``"object"`` (default "") and its pose ``R_<frame>_obj``, ``t_<frame>_obj``."""
    from .checks import finite_array, translation

    obj = d.get("object", "")
    if not isinstance(obj, str):
        raise InputError(f"{w}: 'object' must be a string, got {obj!r}")
    keys = (f"R_{frame}_obj", f"t_{frame}_obj")
    for key in keys:
        if key not in d:
            raise InputError(f"{w}: missing '{key}'")
    R = finite_array(d[keys[0]], (3, 3), f"{w}.{keys[0]}")
    try:
        check_rotation(R, f"{w}.{keys[0]}", _ROT_TOL)
    except ValueError as e:
        raise InputError(str(e)) from None
    return obj, R, translation(finite_array(d[keys[1]], (3,), f"{w}.{keys[1]}"), f"{w}.{keys[1]}")


def _parse_joint(d, w, cameras):
    """A joint measurement's record (format 2) as a JointMeasurement."""
    from .checks import finite_array, mapping

    mapping(d, w)
    cams = d.get("cameras")
    if not isinstance(cams, list) or not cams or not all(isinstance(c, str) for c in cams):
        raise InputError(f"{w}: 'cameras' must be a non-empty list of camera names, got {cams!r}")
    bad = [c for c in cams if cameras is not None and c not in cameras]
    if bad:
        raise InputError(f"{w}: unknown camera {bad[0]!r} (the workspace has {', '.join(cameras)})")
    obj, R, t = _object_pose(d, w, "base")
    P = []
    for key in ("P_t", "P_v"):
        if key not in d:
            raise InputError(f"{w}: missing '{key}'")
        M = finite_array(d[key], (3, 3), f"{w}.{key}")
        if not np.allclose(M, M.T, rtol=1e-9, atol=1e-300) or np.linalg.eigvalsh(0.5 * (M + M.T))[0] <= 0:
            raise InputError(f"{w}.{key}: expected a symmetric positive definite covariance")
        P.append(M)
    return JointMeasurement(tuple(cams), obj, R, t, P[0], P[1])


def read_measurements(path, cameras=None, require_hand=False):
    """Read a measurements JSONL file (CONVENTIONS.md).

    Parameters
    ----------
    path : path-like
    cameras : collection of str, optional
        The workspace's camera names; detections naming another camera are refused.
    require_hand : bool
        Every step must carry ``T_base_hand`` (the workspace has an eye-in-hand camera).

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
    lines = read_text(path, "measurements file").splitlines()
    steps = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{path}:{n}"
        step = _parse_step(parse_json(line, where, "a JSON object"), where, cameras, require_hand)
        if steps and (step.k <= steps[-1].k or step.stamp < steps[-1].stamp):
            raise InputError(f"{where}: steps out of order (k {step.k}, stamp {step.stamp:g} after "
                             f"k {steps[-1].k}, stamp {steps[-1].stamp:g})")
        steps.append(step)
    if not steps:
        raise InputError(f"{path}: no measurement steps")
    return steps


def measurement_records(steps):
    """Measurements JSONL records (CONVENTIONS.md) of `steps`, which :func:`read_measurements`
    reads back to the same numbers exactly (floats are written in full precision).

    A detection with a known significance carries it as ``"significance"`` (an optional field:
    files without it read as before, and the estimators then weigh by score).  A step at which the
    tracker turned its estimators to a near-symmetric twin carries the turn as ``"twin"``
    (``T_obj_obj``, 4x4, metres; optional: files without it read as before).  A step with a joint
    measurement carries it as ``"joint"`` (``cameras``, ``object``, ``R_base_obj``, ``t_base_obj``,
    ``P_t`` m^2, ``P_v`` rad^2) and ``"format": 2``; every other line stays as before (format 1).

    Parameters
    ----------
    steps : list of tmpl.estimation.types.Step
    """
    out = []
    for s in steps:
        dets = []
        for d in s.detections:
            rec = {"camera": d.camera, "object": d.object, "score": float(d.score),
                   "R_cam_obj": np.asarray(d.R_cam_obj).tolist(), "t_cam_obj": np.asarray(d.t_cam_obj).tolist()}
            if np.isfinite(d.significance):
                rec["significance"] = float(d.significance)
            dets.append(rec)
        rec = {"k": int(s.k), "stamp": float(s.stamp),
               "T_base_hand": None if s.T_base_hand is None else np.asarray(s.T_base_hand).tolist(),
               "detections": dets}
        if s.twin is not None:
            rec["twin"] = np.asarray(s.twin).tolist()
        if s.joint is not None:
            j = s.joint
            rec["format"] = 2
            rec["joint"] = {"cameras": list(j.cameras), "object": j.object,
                            "R_base_obj": np.asarray(j.R_base_obj).tolist(), "t_base_obj": np.asarray(j.t_base_obj).tolist(),
                            "P_t": np.asarray(j.P_t).tolist(), "P_v": np.asarray(j.P_v).tolist()}
        out.append(rec)
    return out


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
    """Write one JSON object per line, atomically (see :func:`tmpl.outputs.atomic_write`)."""
    return atomic_write(path, lambda tmp: write_jsonl(records, tmp))


def write_jsonl(records, path):
    """Write one JSON object per line to `path` directly (a staged temporary file)."""
    with open(path, "w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
