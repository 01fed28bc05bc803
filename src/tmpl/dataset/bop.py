"""The BOP dataset layout: readers and writers of its files, in metres.

A BOP dataset (bop_toolkit's ``docs/bop_datasets_format.md``)::

    DATASET/
      camera.json                  the sensor: fx, fy, cx, cy, width, height, depth_scale
      models/obj_000001.ply        mm; models_info.json beside (diameter, min_*, size_*, symmetries_*)
      models_eval/                 optional: the models errors are computed on (bop_toolkit prefers them)
      test_targets_bop19.json      [{"scene_id", "im_id", "obj_id", "inst_count"}, ...]
                                   (BOP24's test_targets_bop24.json may leave out obj_id, inst_count)
      <split>/<scene 6 digits>/    rgb/ (or gray/), depth/, mask/, mask_visib/ images <im 6 digits>.png,
                                   scene_camera.json, scene_gt.json, scene_gt_info.json

A recording (CONVENTIONS.md "Recording") is itself one split: its scenes sit in its top folder.
The results of a method are a BOP19 CSV, ``scene_id,im_id,obj_id,score,R,t,time`` (R row-major,
t in mm, time in seconds per image, the same for every row of an image).

The files are in millimetres; every reader here returns metres and every writer takes metres, so the
conversion happens at this boundary only (depth images, read for VSD, stay in the files' millimetres:
see :func:`read_depth_mm`).  Loaders canonicalise dtype and shape (rotations ``(3, 3)`` float64,
translations ``(3,)`` float64, boxes ``(4,)`` int) and report a bad file as one
:class:`~tmpl.errors.InputError` line naming the file and the entry.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ..atomic import atomic_output
from ..errors import InputError, read_json, read_text

__all__ = ["MM", "SceneCamera", "GtPose", "GtInfo", "ModelInfo", "Target", "Estimate", "BopSplit",
           "read_scene_camera", "read_scene_gt", "read_scene_gt_info", "read_models_info", "read_targets",
           "read_results", "write_results", "write_scene_camera", "write_scene_gt", "write_scene_gt_info",
           "write_models_info", "write_targets", "write_bop_json", "read_depth_mm", "write_depth_mm",
           "results_filename", "RESULTS_HEADER"]

MM = 1e-3
"""Metres per millimetre: BOP files are in mm, tmpl is in m."""

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
_ROT_TOL = 1e-2  # BOP's own ground truth (LM-O) is orthonormal only to ~2e-3


@dataclass(frozen=True)
class SceneCamera:
    """One image's camera (``scene_camera.json`` entry).

    Attributes
    ----------
    K : ndarray, shape (3, 3), float64
        Intrinsics (pixels).
    depth_scale : float
        Millimetres per depth-image unit.
    T_cam_world : ndarray, shape (4, 4), float64, or None
        ``cam_R_w2c``, ``cam_t_w2c`` (m): the world (for a recording, the robot base) in this camera.
    """

    K: np.ndarray
    depth_scale: float = 1.0
    T_cam_world: np.ndarray | None = None


@dataclass(frozen=True)
class GtPose:
    """One ground-truth instance (``scene_gt.json`` entry): ``T_cam_obj`` of object `obj_id`.

    Attributes
    ----------
    obj_id : int
    R_cam_obj : ndarray, shape (3, 3), float64
    t_cam_obj : ndarray, shape (3,), float64
        Metres.
    """

    obj_id: int
    R_cam_obj: np.ndarray
    t_cam_obj: np.ndarray


@dataclass(frozen=True)
class GtInfo:
    """Visibility of one ground-truth instance (``scene_gt_info.json`` entry).

    Boxes are ``[x, y, w, h]`` pixels; counts are pixels; ``visib_fract = px_count_visib / px_count_all``.
    """

    bbox_obj: tuple
    bbox_visib: tuple
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float

    def to_json(self):
        return {"bbox_obj": [int(v) for v in self.bbox_obj], "bbox_visib": [int(v) for v in self.bbox_visib],
                "px_count_all": int(self.px_count_all), "px_count_valid": int(self.px_count_valid),
                "px_count_visib": int(self.px_count_visib), "visib_fract": float(self.visib_fract)}


@dataclass(frozen=True)
class ModelInfo:
    """One object's ``models_info.json`` entry, in metres.

    Attributes
    ----------
    diameter : float
        Largest distance between two model vertices (m).
    min_xyz, size_xyz : ndarray, shape (3,)
        The model's axis-aligned box in its own frame (m).
    symmetries_discrete : ndarray, shape (S, 4, 4)
        ``T_obj_obj`` that leave the model's surface (nearly) unchanged; identity not listed (m).
    symmetries_continuous : tuple of (axis (3,), offset (3,) m)
        Rotations by any angle about the line through `offset` along unit `axis` (object frame).
    """

    diameter: float
    min_xyz: np.ndarray = field(default_factory=lambda: np.zeros(3))
    size_xyz: np.ndarray = field(default_factory=lambda: np.zeros(3))
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    symmetries_continuous: tuple = ()

    @property
    def symmetric(self):
        """Whether the model has any symmetry (ADD-S rather than ADD applies)."""
        return len(self.symmetries_discrete) > 0 or len(self.symmetries_continuous) > 0

    def to_json(self):
        d = {"diameter": self.diameter / MM}
        for i, ax in enumerate("xyz"):
            d[f"min_{ax}"] = float(self.min_xyz[i] / MM)
            d[f"size_{ax}"] = float(self.size_xyz[i] / MM)
        if len(self.symmetries_discrete):
            out = []
            for T in self.symmetries_discrete:
                T = np.array(T, float)
                T[:3, 3] /= MM
                out.append([float(v) for v in T.reshape(-1)])
            d["symmetries_discrete"] = out
        if self.symmetries_continuous:
            d["symmetries_continuous"] = [{"axis": [float(v) for v in a], "offset": [float(v / MM) for v in o]}
                                          for a, o in self.symmetries_continuous]
        return d


@dataclass(frozen=True)
class Target:
    """An evaluation target: find `inst_count` instances of `obj_id` in image (`scene_id`, `im_id`).

    A BOP24 targets file may leave `obj_id` out (an image target: every object in the image) or
    `inst_count` (as many instances as the ground truth has); they are None then, and
    :meth:`BopSplit.expand_targets` fills them in from the ground truth, as bop_toolkit does.
    """

    scene_id: int
    im_id: int
    obj_id: Optional[int] = None
    inst_count: Optional[int] = None


@dataclass(frozen=True)
class Estimate:
    """One row of a BOP19 results CSV, in metres.

    Attributes
    ----------
    scene_id, im_id, obj_id : int
    score : float
        Confidence, higher is better.
    R_cam_obj : ndarray, shape (3, 3)
    t_cam_obj : ndarray, shape (3,)
        Metres.
    time : float
        Seconds the method took for the whole image (-1: not given).
    line : int
        The CSV line it came from (1-based; 0 when not read from a file), for messages.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R_cam_obj: np.ndarray
    t_cam_obj: np.ndarray
    time: float = -1.0
    line: int = 0


# --- JSON files -------------------------------------------------------------------------------------

def _read_keyed(path, what):
    """A BOP JSON object keyed by integer ids (im_id or obj_id), as {int: value}."""
    data = read_json(path, what)
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object keyed by id ({what})")
    out = {}
    for k, v in data.items():
        try:
            out[int(k)] = v
        except ValueError:
            raise InputError(f"{path}: key {k!r} is not an integer id") from None
    return out


def _floats(value, n, where):
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected {n} numbers, got {value!r}") from None
    if a.size != n or not np.all(np.isfinite(a)):
        raise InputError(f"{where}: expected {n} finite numbers, got {value!r}")
    return a


def _rotation(value, where):
    R = _floats(value, 9, where).reshape(3, 3)
    if np.abs(R.T @ R - np.eye(3)).max() > _ROT_TOL or np.linalg.det(R) <= 0:
        raise InputError(f"{where}: R is not a rotation (R^T R differs from I by "
                         f"{np.abs(R.T @ R - np.eye(3)).max():.2g}, det {np.linalg.det(R):.3g})")
    return R


def _list(rec, key, where):
    """An optional list field (absent: empty)."""
    value = rec.get(key, [])
    if not isinstance(value, list):
        raise InputError(f"{where}: {key} must be a list, got {type(value).__name__}")
    return value


def _field(rec, key, where):
    if not isinstance(rec, dict) or key not in rec:
        raise InputError(f"{where}: missing field {key!r}")
    return rec[key]


def _intrinsics(value, where):
    """``cam_K`` (9 numbers, row-major) as (3, 3): ``[fx, 0, cx, 0, fy, cy, 0, 0, 1]`` with fx, fy > 0
    (no skew: tmpl's cameras have none, and dropping it would move every projection)."""
    K = _floats(value, 9, where).reshape(3, 3)
    if (not (0 < K[0, 0] <= 1e6 and 0 < K[1, 1] <= 1e6) or abs(K[0, 1]) > 1e-9 * K[0, 0] or K[1, 0] != 0
            or np.abs(K[2] - (0.0, 0.0, 1.0)).max() > 1e-9):
        raise InputError(f"{where}: expected [fx, 0, cx, 0, fy, cy, 0, 0, 1] with fx, fy > 0, "
                         f"got {[float(v) for v in K.reshape(-1)]}")
    return K


def read_scene_camera(path):
    """``scene_camera.json`` as {im_id: SceneCamera}."""
    from ..checks import number

    out = {}
    for im_id, rec in _read_keyed(path, "scene_camera.json").items():
        where = f"{path}: image {im_id}"
        K = _intrinsics(_field(rec, "cam_K", where), f"{where} cam_K")
        T = None
        if "cam_R_w2c" in rec and "cam_t_w2c" in rec:
            T = np.eye(4)
            T[:3, :3] = _rotation(rec["cam_R_w2c"], f"{where} cam_R_w2c")
            T[:3, 3] = _floats(rec["cam_t_w2c"], 3, f"{where} cam_t_w2c") * MM
        scale = number(rec.get("depth_scale", 1.0), f"{where} depth_scale (mm per depth unit)", 0.0, 1e6,
                       lo_open=True)
        out[im_id] = SceneCamera(K=K, depth_scale=scale, T_cam_world=T)
    return out


def read_scene_gt(path):
    """``scene_gt.json`` as {im_id: [GtPose, ...]} (list order = gt_id)."""
    out = {}
    for im_id, recs in _read_keyed(path, "scene_gt.json").items():
        if not isinstance(recs, list):
            raise InputError(f"{path}: image {im_id}: expected a list of instances")
        gts = []
        for gt_id, rec in enumerate(recs):
            where = f"{path}: image {im_id} instance {gt_id}"
            obj_id = _field(rec, "obj_id", where)
            if not isinstance(obj_id, int) or isinstance(obj_id, bool):
                raise InputError(f"{where}: obj_id must be an integer, got {obj_id!r}")
            gts.append(GtPose(obj_id, _rotation(_field(rec, "cam_R_m2c", where), where),
                              _floats(_field(rec, "cam_t_m2c", where), 3, f"{where} cam_t_m2c") * MM))
        out[im_id] = gts
    return out


def read_scene_gt_info(path):
    """``scene_gt_info.json`` as {im_id: [GtInfo, ...]} (list order = gt_id)."""
    out = {}
    for im_id, recs in _read_keyed(path, "scene_gt_info.json").items():
        if not isinstance(recs, list):
            raise InputError(f"{path}: image {im_id}: expected a list of instances")
        infos = []
        for gt_id, rec in enumerate(recs):
            where = f"{path}: image {im_id} instance {gt_id}"
            try:
                infos.append(GtInfo(
                    tuple(int(v) for v in rec.get("bbox_obj", (-1, -1, -1, -1))),
                    tuple(int(v) for v in rec.get("bbox_visib", (-1, -1, -1, -1))),
                    int(rec.get("px_count_all", 0)), int(rec.get("px_count_valid", 0)),
                    int(rec.get("px_count_visib", 0)), float(_field(rec, "visib_fract", where))))
            except (TypeError, ValueError, AttributeError, OverflowError) as e:
                raise InputError(f"{where}: bad field ({e})") from None
            if not 0.0 <= infos[-1].visib_fract <= 1.0:  # NaN included
                raise InputError(f"{where}: visib_fract must be in [0, 1], got {infos[-1].visib_fract!r}")
        out[im_id] = infos
    return out


def read_models_info(path):
    """``models_info.json`` as {obj_id: ModelInfo} (metres)."""
    from ..checks import number

    out = {}
    for obj_id, rec in _read_keyed(path, "models_info.json").items():
        where = f"{path}: object {obj_id}"
        diameter = _field(rec, "diameter", where)
        if isinstance(diameter, bool) or not isinstance(diameter, (int, float)) or not 0 < diameter < 1e6:
            raise InputError(f"{where}: diameter must be a positive number of mm (below 1 km), got {diameter!r}")
        mins = np.array([number(rec.get(f"min_{a}", 0.0), f"{where} min_{a}", -1e6, 1e6) for a in "xyz"]) * MM
        sizes = np.array([number(rec.get(f"size_{a}", 0.0), f"{where} size_{a}", 0.0, 1e6) for a in "xyz"]) * MM
        disc = []
        for i, s in enumerate(_list(rec, "symmetries_discrete", where)):
            w = f"{where} symmetries_discrete[{i}]"
            T = _floats(s, 16, w).reshape(4, 4).copy()
            _rotation(T[:3, :3], w)
            if np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-9:
                raise InputError(f"{w}: the last row of a 4x4 rigid transform must be 0 0 0 1, got {T[3].tolist()}")
            T[:3, 3] *= MM
            disc.append(T)
        cont = []
        for i, s in enumerate(_list(rec, "symmetries_continuous", where)):
            w = f"{where} symmetries_continuous[{i}]"
            axis = _floats(_field(s, "axis", w), 3, f"{w} axis")
            if not np.linalg.norm(axis) > 0:
                raise InputError(f"{w}: axis must be non-zero")
            cont.append((axis, _floats(_field(s, "offset", w), 3, f"{w} offset") * MM))
        out[obj_id] = ModelInfo(float(diameter) * MM, mins, sizes, np.array(disc).reshape(-1, 4, 4), tuple(cont))
    return out


def read_targets(path):
    """``test_targets_bop19.json`` (or BOP24's ``test_targets_bop24.json``) as a list of Target (file order).

    Every target names ``scene_id`` and ``im_id``; BOP24 allows leaving out ``obj_id`` (an image
    target) and ``inst_count`` (Target fields None; see :meth:`BopSplit.expand_targets`).

    Raises
    ------
    InputError
        Not a non-empty JSON list of targets; an id that is not a non-negative integer (obj_id
        positive), an ``inst_count`` below 1, an ``inst_count`` without an ``obj_id``.
    """
    data = read_json(path, "targets file")
    if not isinstance(data, list):
        raise InputError(f"{path}: expected a JSON list of targets")
    if not data:
        raise InputError(f"{path}: no targets (an empty list)")
    out = []
    for i, rec in enumerate(data):
        where = f"{path}: target {i}"
        vals = [_field(rec, k, where) for k in ("scene_id", "im_id")]
        vals += [rec.get(k) for k in ("obj_id", "inst_count")]
        given = [v for v in vals if v is not None]
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in given):
            raise InputError(f"{where}: scene_id, im_id, obj_id, inst_count must be integers")
        if min(vals[:2]) < 0 or min(given[2:], default=1) < 1:
            raise InputError(f"{where}: expected scene_id, im_id >= 0 and obj_id, inst_count >= 1, got "
                             f"{[v for v in vals if v is not None]}")
        if vals[2] is None and vals[3] is not None:
            raise InputError(f"{where}: inst_count {vals[3]} without an obj_id")
        out.append(Target(*vals))
    return out


def write_bop_json(obj, path):
    """Write a JSON object or list as bop_toolkit does: one top-level entry per line (atomically)."""
    if isinstance(obj, dict):
        items = sorted(obj.items(), key=lambda kv: kv[0])
        body = ",\n".join(f"  {json.dumps(str(k))}: {json.dumps(v, sort_keys=True)}" for k, v in items)
        text = "{\n" + body + "\n}\n"
    else:
        text = "[\n" + ",\n".join(f"  {json.dumps(v, sort_keys=True)}" for v in obj) + "\n]\n"
    with atomic_output(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def _mm_list(v):
    return [float(x) for x in np.asarray(v, float).reshape(-1) / MM]


def write_scene_camera(cameras, path):
    """Write {im_id: SceneCamera} as ``scene_camera.json``."""
    out = {}
    for im_id, c in cameras.items():
        rec = {"cam_K": [float(v) for v in np.asarray(c.K).reshape(-1)], "depth_scale": float(c.depth_scale)}
        if c.T_cam_world is not None:
            rec["cam_R_w2c"] = [float(v) for v in c.T_cam_world[:3, :3].reshape(-1)]
            rec["cam_t_w2c"] = _mm_list(c.T_cam_world[:3, 3])
        out[int(im_id)] = rec
    return write_bop_json(out, path)


def write_scene_gt(gts, path):
    """Write {im_id: [GtPose, ...]} as ``scene_gt.json`` (mm)."""
    out = {int(im_id): [{"obj_id": int(g.obj_id), "cam_R_m2c": [float(v) for v in g.R_cam_obj.reshape(-1)],
                         "cam_t_m2c": _mm_list(g.t_cam_obj)} for g in lst] for im_id, lst in gts.items()}
    return write_bop_json(out, path)


def write_scene_gt_info(infos, path):
    """Write {im_id: [GtInfo, ...]} as ``scene_gt_info.json``."""
    return write_bop_json({int(k): [i.to_json() for i in v] for k, v in infos.items()}, path)


def write_models_info(infos, path):
    """Write {obj_id: ModelInfo} as ``models_info.json`` (mm)."""
    return write_bop_json({int(k): v.to_json() for k, v in infos.items()}, path)


def write_targets(targets, path):
    """Write a list of Target as ``test_targets_bop19.json``."""
    return write_bop_json([{k: v for k, v in (("im_id", t.im_id), ("inst_count", t.inst_count), ("obj_id", t.obj_id),
                                              ("scene_id", t.scene_id)) if v is not None} for t in targets], path)


# --- results CSV -------------------------------------------------------------------------------------

def results_filename(method, dataset, split):
    """The name BOP requires of a results file: ``METHOD_DATASET-SPLIT.csv``.

    Underscores separate the name's parts, so they are replaced by hyphens in `method` and by
    nothing in `dataset` (BOP's dataset names have none).
    """
    return f"{method.replace('_', '-')}_{dataset.replace('_', '')}-{split}.csv"


def read_results(path):
    """Read a BOP19 results CSV.

    Returns
    -------
    list of Estimate
        In file order, metres; ``line`` set to each row's line number.

    Raises
    ------
    InputError
        One line with the file and line number: a wrong header, a row without 7 fields, a field that
        is not a number, R not a rotation, a negative inst id, or two times for one image that differ
        by more than 1 ms (bop_toolkit's tolerance).
    """
    path = Path(path)
    lines = read_text(path, "results file").splitlines()
    if not lines or lines[0].strip().replace(" ", "") != RESULTS_HEADER:
        got = lines[0].strip()[:60] if lines else "an empty file"
        raise InputError(f"{path}:1: expected the header {RESULTS_HEADER!r}, got {got!r}")
    out, times = [], {}
    for n, text in enumerate(lines[1:], start=2):
        if not text.strip():
            continue
        est = _parse_row(text, f"{path}:{n}", n)
        key = (est.scene_id, est.im_id)
        if est.time >= 0:
            first = times.setdefault(key, (est.time, n))
            if abs(first[0] - est.time) > 1e-3:
                raise InputError(f"{path}:{n}: time {est.time:g} s differs from {first[0]:g} s on line "
                                 f"{first[1]} for the same image (scene {key[0]}, image {key[1]})")
        out.append(est)
    return out


def _parse_row(text, where, n):
    f = text.split(",")
    if len(f) != 7:
        raise InputError(f"{where}: expected 7 comma-separated fields, got {len(f)}")
    try:
        ids = [int(x) for x in f[:3]]
    except ValueError:
        raise InputError(f"{where}: scene_id, im_id, obj_id must be integers, got {','.join(f[:3])!r}") from None
    if min(ids) < 0:
        raise InputError(f"{where}: ids must be non-negative, got {ids}")
    try:
        score, time = float(f[3]), float(f[6])
        R = [float(x) for x in f[4].split()]
        t = [float(x) for x in f[5].split()]
    except ValueError as e:
        raise InputError(f"{where}: non-numeric field ({e})") from None
    if not (math.isfinite(score) and math.isfinite(time)):
        raise InputError(f"{where}: score and time must be finite")
    if len(R) != 9 or len(t) != 3:
        raise InputError(f"{where}: R needs 9 and t 3 space-separated numbers, got {len(R)} and {len(t)}")
    return Estimate(*ids, score, _rotation(R, where), _floats(t, 3, where) * MM, time, n)


def _fmt(v):
    return repr(float(v))


def write_results(estimates, path):
    """Write a BOP19 results CSV (atomically); R row-major, t in mm, full float precision."""
    from ..outputs import atomic_write

    return atomic_write(path, lambda tmp: write_results_file(estimates, tmp))


def write_results_file(estimates, path):
    """Write a BOP19 results CSV to `path` directly (a staged temporary file: see :func:`write_results`)."""
    rows = [RESULTS_HEADER]
    for e in estimates:
        rows.append(f"{e.scene_id},{e.im_id},{e.obj_id},{_fmt(e.score)},"
                    f"{' '.join(map(_fmt, np.asarray(e.R_cam_obj).reshape(-1)))},"
                    f"{' '.join(map(_fmt, np.asarray(e.t_cam_obj).reshape(-1) / MM))},{_fmt(e.time)}")
    Path(path).write_text("\n".join(rows) + "\n")


# --- images -----------------------------------------------------------------------------------------

def read_depth_mm(path, depth_scale):
    """A depth image in millimetres, (H, W) float32, 0 = no measurement (as bop_toolkit reads it).

    Decoded by Pillow (the values cv2.imread's IMREAD_UNCHANGED gives), so that a damaged file is one
    InputError line and not libpng's own lines on stderr as well.
    """
    from PIL import Image

    from ..errors import input_file, one_line
    from ..images import MAX_PIXELS

    path = input_file(path, "depth image")
    try:
        with Image.open(path) as im:
            if im.size[0] * im.size[1] > MAX_PIXELS:
                raise InputError(f"{path}: depth image header says {im.size[0]}x{im.size[1]} pixels, more than "
                                 f"the {MAX_PIXELS} tmpl reads")
            if im.mode not in ("I;16", "I;16B", "I;16L", "I", "L", "F"):
                raise InputError(f"{path}: depth image must have one channel of 8, 16 or 32 bits, got mode {im.mode}")
            img = np.asarray(im)
    except InputError:
        raise
    except Exception as e:  # the decoder's damage reports
        raise InputError(f"{path}: not a readable depth image ({one_line(e)})") from None
    d = img.astype(np.float32)
    d *= np.float32(depth_scale)
    return d


def write_depth_mm(depth_mm, path, depth_scale=1.0):
    """Write depth (mm) as a 16-bit PNG in units of `depth_scale` mm (rounded, as bop_toolkit does)."""
    import cv2

    d = np.round(np.asarray(depth_mm, float) / depth_scale)
    if d.max(initial=0) > 65535:
        raise InputError(f"{path}: depth {d.max() * depth_scale:.0f} mm does not fit 16 bits at "
                         f"depth_scale {depth_scale}")
    with atomic_output(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), d.astype(np.uint16)):
            raise InputError(f"{path}: cannot write depth image")


# --- a split ----------------------------------------------------------------------------------------

class BopSplit:
    """One split of a BOP dataset (or a recording), read lazily.

    Parameters
    ----------
    root : path-like
        The dataset folder (holding ``models/`` and the split folders), or a recording folder.
    split : str
        The split folder's name (``test``, ``val``, ``train_tmpl``...); ignored for a recording,
        whose scenes sit in `root` itself.

    Raises
    ------
    InputError
        When the folder or the split does not exist.
    """

    def __init__(self, root, split="test"):
        self.root = Path(root)
        check_split_name(split)
        if not self.root.is_dir():
            raise InputError(f"{self.root}: dataset folder not found")
        if (self.root / split).is_dir():
            self.path = self.root / split
        elif _scene_dirs(self.root):
            self.path = self.root  # a recording: the folder is the split
        else:
            raise InputError(f"{self.root}: no split {split!r} (no folder {self.root / split})")
        self.split = split
        self._cache = {}

    @property
    def name(self):
        """The dataset's name: its folder's name."""
        return self.root.resolve().name

    def input_paths(self):
        """What a command reading this split must not write over: ``(files, folders)``, the dataset's
        own files (camera.json, the targets files, recording.json, workspace.json) and its folders
        (every scene folder of the split, models/, models_eval/)."""
        files = [self.root / n for n in ("camera.json", "test_targets_bop19.json", "test_targets_bop24.json",
                                         "recording.json", "workspace.json")]
        folders = _scene_dirs(self.path) + [self.root / n for n in ("models", "models_eval")]
        return files, [p for p in folders if p.is_dir()]

    def scene_ids(self):
        """The scenes of this split, ascending."""
        return sorted(int(p.name) for p in _scene_dirs(self.path))

    def scene_dir(self, scene_id):
        return self.path / f"{int(scene_id):06d}"

    def _load(self, scene_id, name, reader):
        key = (scene_id, name)
        if key not in self._cache:
            p = self.scene_dir(scene_id) / name
            if not p.is_file():
                raise InputError(f"{p}: missing file ({name} of scene {scene_id}){self.scene_hint(scene_id)}")
            self._cache[key] = reader(p)
        return self._cache[key]

    def scene_hint(self, scene_id):
        """Where scene `scene_id`'s folder is missing: the folders that look like it under another name."""
        if self.scene_dir(scene_id).is_dir():
            return ""
        near = sorted(p.name for p in self.path.iterdir() if p.is_dir() and p.name.isdigit()
                      and int(p.name) == int(scene_id))
        return (f"; found {', '.join(near)}: BOP names scene folders with 6 digits ({int(scene_id):06d})"
                if near else "")

    def scene_camera(self, scene_id):
        return self._load(scene_id, "scene_camera.json", read_scene_camera)

    def scene_gt(self, scene_id):
        return self._load(scene_id, "scene_gt.json", read_scene_gt)

    def scene_gt_info(self, scene_id):
        return self._load(scene_id, "scene_gt_info.json", read_scene_gt_info)

    def models_dir(self, prefer_eval=True):
        """``models_eval/`` when present and `prefer_eval` (as bop_toolkit evaluates), else ``models/``."""
        for name in (("models_eval", "models") if prefer_eval else ("models",)):
            if (self.root / name / "models_info.json").is_file():
                return self.root / name
        raise InputError(f"{self.root / 'models' / 'models_info.json'}: missing file (models_info.json)")

    def models_info(self, prefer_eval=True):
        key = ("models_info", prefer_eval)
        if key not in self._cache:
            self._cache[key] = read_models_info(self.models_dir(prefer_eval) / "models_info.json")
        return self._cache[key]

    def model_path(self, obj_id, prefer_eval=True):
        p = self.models_dir(prefer_eval) / f"obj_{int(obj_id):06d}.ply"
        if not p.is_file():
            raise InputError(f"{p}: missing file (model of object {obj_id})")
        return p

    def image_path(self, scene_id, im_id):
        """The colour (``rgb/``) or grey (``gray/``) image, PNG or JPEG."""
        d = self.scene_dir(scene_id)
        for sub in ("rgb", "gray"):
            for ext in (".png", ".jpg", ".jpeg", ".tif"):
                p = d / sub / f"{int(im_id):06d}{ext}"
                if p.is_file():
                    return p
        raise InputError(f"{d / 'rgb' / f'{int(im_id):06d}.png'}: missing file (image {im_id} of scene {scene_id})")

    def depth_path(self, scene_id, im_id):
        """The depth image's path, or None when the split has no depth."""
        for ext in (".png", ".tif"):
            p = self.scene_dir(scene_id) / "depth" / f"{int(im_id):06d}{ext}"
            if p.is_file():
                return p
        return None

    def has_depth(self):
        return any((self.scene_dir(s) / "depth").is_dir() for s in self.scene_ids())

    def image_size(self, scene_id=None, im_id=None):
        """(width, height) from ``camera.json``, else from the image's header (scene_id, im_id)."""
        from ..checks import integer

        key = ("image_size", None if (self.root / "camera.json").is_file() else (scene_id, im_id))
        if key not in self._cache:
            self._cache[key] = self._image_size(scene_id, im_id, integer)
        return self._cache[key]

    def _image_size(self, scene_id, im_id, integer):
        cam = self.root / "camera.json"
        if cam.is_file():
            c = read_json(cam, "camera file")
            if isinstance(c, dict) and "width" in c and "height" in c:
                return (integer(c["width"], f"{cam}: width", 1, 1 << 16),
                        integer(c["height"], f"{cam}: height", 1, 1 << 16))
        from PIL import Image

        from ..errors import one_line

        path = self.image_path(scene_id, im_id)
        try:
            with Image.open(path) as im:
                return im.size
        except Exception as e:
            raise InputError(f"{path}: not a readable image ({one_line(e)})") from None

    def targets(self, path=None):
        """The targets file (default ``test_targets_bop19.json`` in the dataset or split folder, else
        BOP24's ``test_targets_bop24.json`` there)."""
        if path is None:
            for name in ("test_targets_bop19.json", "test_targets_bop24.json"):
                for p in (self.root / name, self.path / name):
                    if p.is_file():
                        return read_targets(p)
            raise InputError(f"{self.root / 'test_targets_bop19.json'}: missing file (targets; "
                             f"give --targets)")
        return read_targets(path)

    def expand_targets(self, targets, visib_min=0.1):
        """`targets` with every missing ``obj_id`` or ``inst_count`` (BOP24) taken from the ground truth.

        As bop_toolkit's ``get_im_targets`` for 6D localization: an image target becomes one target
        per object with an instance at least `visib_min` visible in ``scene_gt_info.json``, and its
        ``inst_count`` is the number of such instances; a target whose object has none is dropped.

        Parameters
        ----------
        targets : list of Target
        visib_min : float
            The BOP19 targets' visibility threshold (fraction of the object's pixels).

        Returns
        -------
        list of Target
            Every field set, in the order of `targets`.

        Raises
        ------
        InputError
            A scene's ``scene_gt.json`` or ``scene_gt_info.json`` missing or bad, or the two of
            different lengths for an image.
        """
        out = []
        for t in targets:
            if t.obj_id is not None and t.inst_count is not None:
                out.append(t)
                continue
            counts = {}
            for obj_id in self._visible_objects(t.scene_id, t.im_id, visib_min):
                counts[obj_id] = counts.get(obj_id, 0) + 1
            out += [Target(t.scene_id, t.im_id, o, n) for o, n in sorted(counts.items())
                    if t.obj_id is None or o == t.obj_id]
        return list(dict.fromkeys(out))

    def _visible_objects(self, scene_id, im_id, visib_min):
        gts = self.scene_gt(scene_id).get(im_id)
        if gts is None:
            raise InputError(f"targets: image {im_id} of scene {scene_id} has no ground truth in "
                             f"{self.scene_dir(scene_id) / 'scene_gt.json'} (its targets name no object)")
        infos = self.scene_gt_info(scene_id).get(im_id, [])
        if len(infos) != len(gts):
            raise InputError(f"{self.scene_dir(scene_id) / 'scene_gt_info.json'}: image {im_id} has {len(infos)} "
                             f"entries for the {len(gts)} instances of scene_gt.json")
        return [g.obj_id for g, i in zip(gts, infos) if i.visib_fract >= visib_min]


def check_split_name(split):
    """A split's name is one folder name (``test``, ``train_pbr``): not a path, not ``.`` or ``..``,
    so that reading or writing a split never leaves the dataset's folder."""
    import os

    if (not isinstance(split, str) or not split or split in (".", "..") or "/" in split or os.sep in split
            or (os.altsep and os.altsep in split) or "\0" in split):
        raise InputError(f"--split: expected a folder name inside the dataset (like test or train_tmpl), got {split!r}")
    return split


def _scene_dirs(path):
    return [p for p in Path(path).iterdir() if p.is_dir() and len(p.name) == 6 and p.name.isdigit()]
