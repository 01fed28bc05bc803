"""The template database: one HDF5 file per part, self-describing and versioned.

Layout (format 3; format 2 is the same without ``/contours/polar``, format 1 without ``/contours``
and the ``contour`` attribute)::

    /                       attrs: format, tmpl_version, created, frame_convention, units_stored ("m"),
                                   model_name, model_file, model_sha256, model_units, diameter_m,
                                   camera (JSON: fx, fy, cx, cy, width, height),
                                   sampling (JSON), features (JSON), contour (JSON), n_templates,
                                   pyramid_levels
    /model/vertices         (V, 3) float64, m, object frame: a subsample of the mesh's vertices (metrics)
    /model/surface          (S, 3) float64, m, object frame: points spread over the surface (overlays)
    /model/centre           (3,) float64, m: the point every template view looks at
    /templates/R_cam_obj    (N, 3, 3) float64
    /templates/t_cam_obj    (N, 3) float64, m
    /templates/bbox         (N, 4) int32, [x, y, w, h] of the part in the training image (pixels)
    /templates/centre_px    (N, 2) float64, where /model/centre projects in the training image
    /templates/viewpoint_index, distance_index, inplane_index   (N,) int32
    /templates/distance_m   (N,) float64
    /features/level_<l>/xyo      (M_l, 3) int16: x, y (pixels of pyramid level l, relative to the
                                 level-l bbox corner ``(bbox_x >> l, bbox_y >> l)``), orientation bin
    /features/level_<l>/offsets  (N + 1,) int64: template i's features are xyo[offsets[i]:offsets[i+1]]
    /contours/points        (P, 3) float32, m, object frame: every view's contour and crease points
    /contours/normals       (P, 3) float32, object frame: their unit edge normals (see
                            :func:`tmpl.features.extract_contour`)
    /contours/offsets       (N + 1,) int64: template i's points are points[offsets[i]:offsets[i+1]]
    /contours/polar         (P,) uint8, format 3: 1 where the edge's polarity is known (an interior
                            edge: the image is brighter along +normal), 0 on the silhouette

Format 1 databases (tmpl before pose refinement) still load, with ``contour_points = None``: the
detector then skips refinement and says so once; the first of them kept no ``/model/surface``, and
their overlays are drawn from ``/model/vertices``.  Format 2 databases load with
``contour_polar = None`` (every edge polarity-free, as the refiner matched them before format 3).

Writes go to a temporary file beside the target and are renamed into place only when complete.
"""

from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__, interrupt
from .outputs import atomic_write
from .camera import Camera
from .errors import InputError

__all__ = ["TemplateDB", "FORMAT_VERSION", "save_db", "load_db", "check_distinct_databases"]

FORMAT_VERSION = 3
READABLE_FORMATS = (1, 2, 3)
FRAME_CONVENTION = "T_a_b maps points from frame b into frame a; OpenCV camera (x right, y down, z forward)"


@dataclass
class TemplateDB:
    """Every template of one part, with the part's provenance.

    Attributes
    ----------
    name : str
        The part's name (its file stem), used in detections.
    camera : Camera
        The training camera.
    R_cam_obj : ndarray, shape (N, 3, 3)
    t_cam_obj : ndarray, shape (N, 3)
        Metres.
    bbox : ndarray, shape (N, 4), int32
        ``[x, y, w, h]`` in training-image pixels.
    centre_px : ndarray, shape (N, 2)
        Where ``model_centre`` projects in the training image.
    features : list of list of ndarray
        ``features[level][i]`` is template i's ``(n, 3)`` int16 array of (x, y, bin) at that level,
        relative to ``bbox[i, :2] >> level``.
    meta : dict
        Provenance and parameters: model_file, model_sha256, model_units, diameter_m, sampling,
        features, contour, tmpl_version, created, format.
    contour_points, contour_normals : list of ndarray, shape (P_i, 3), float32, or None
        Each template's contour model (object frame; points in metres, unit normals), None when read
        from a format-1 database.
    contour_polar : list of ndarray, shape (P_i,), bool, or None
        Per contour point, whether its edge's polarity is known (:func:`tmpl.features.extract_contour`);
        None when read from a format-1 or format-2 database (all polarity-free).
    """

    name: str
    camera: Camera
    R_cam_obj: np.ndarray
    t_cam_obj: np.ndarray
    bbox: np.ndarray
    centre_px: np.ndarray
    viewpoint_index: np.ndarray
    distance_index: np.ndarray
    inplane_index: np.ndarray
    distance_m: np.ndarray
    features: list
    model_vertices: np.ndarray
    model_centre: np.ndarray
    model_surface: np.ndarray
    meta: dict = field(default_factory=dict)
    path: Path | None = None
    contour_points: list | None = None
    contour_normals: list | None = None
    contour_polar: list | None = None

    def __len__(self):
        return len(self.t_cam_obj)

    @property
    def pyramid_levels(self):
        return len(self.features)

    @property
    def diameter(self):
        """The part's diameter (m)."""
        return float(self.meta["diameter_m"])


def save_db(db, path):
    """Write `db` to `path` atomically (temporary file in the same folder, then rename).

    Raises
    ------
    InputError
        If the folder cannot be created or written, or the disk is full.
    """
    return atomic_write(path, lambda tmp: write_db_file(db, tmp))


def write_db_file(db, path):
    """Write `db` to `path` directly (a staged temporary file; :func:`save_db` is the atomic one).

    The HDF5 file is built in memory and written out in one plain write: HDF5 reports a failed
    write (a full disk, ``ulimit -f``'s EFBIG) only when its objects are freed, as "Exception ignored"
    tracebacks, and then crashed the process (SIGSEGV) with the temporary file left behind; a
    plain write raises OSError, which the caller turns into one line.
    """
    import io

    import h5py

    buf = io.BytesIO()
    with interrupt.deferred(), h5py.File(buf, "w") as f:  # h5py's clean-up is not to be cut short
        _write(f, db)
    with open(path, "wb") as fh:
        fh.write(buf.getbuffer())


def _write(f, db):
    meta = db.meta
    f.attrs.update({
        "format": 1 if db.contour_points is None else 2 if db.contour_polar is None else FORMAT_VERSION,
        "tmpl_version": __version__,
        "created": meta.get("created") or _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "frame_convention": FRAME_CONVENTION,
        "units_stored": "m",
        "model_name": db.name,
        "model_file": meta.get("model_file", ""),
        "model_sha256": meta.get("model_sha256", ""),
        "model_units": meta.get("model_units", ""),
        "diameter_m": float(meta["diameter_m"]),
        "camera": json.dumps(db.camera.to_dict()),
        "sampling": json.dumps(meta.get("sampling", {})),
        "features": json.dumps(meta.get("features", {})),
        **({} if db.contour_points is None else {"contour": json.dumps(meta.get("contour", {}))}),
        "n_templates": len(db),
        "pyramid_levels": db.pyramid_levels,
    })
    g = f.create_group("model")
    g.create_dataset("vertices", data=np.asarray(db.model_vertices, np.float64))
    g.create_dataset("centre", data=np.asarray(db.model_centre, np.float64))
    g.create_dataset("surface", data=np.asarray(db.model_surface, np.float64))
    t = f.create_group("templates")
    t.create_dataset("R_cam_obj", data=np.asarray(db.R_cam_obj, np.float64))
    t.create_dataset("t_cam_obj", data=np.asarray(db.t_cam_obj, np.float64))
    t.create_dataset("bbox", data=np.asarray(db.bbox, np.int32))
    t.create_dataset("centre_px", data=np.asarray(db.centre_px, np.float64))
    for key in ("viewpoint_index", "distance_index", "inplane_index"):
        t.create_dataset(key, data=np.asarray(getattr(db, key), np.int32))
    t.create_dataset("distance_m", data=np.asarray(db.distance_m, np.float64))
    fg = f.create_group("features")
    for level, feats in enumerate(db.features):
        lg = fg.create_group(f"level_{level}")
        counts = np.array([len(a) for a in feats], np.int64)
        lg.create_dataset("offsets", data=np.concatenate([[0], np.cumsum(counts)]))
        xyo = np.concatenate(feats).astype(np.int16) if len(feats) else np.zeros((0, 3), np.int16)
        lg.create_dataset("xyo", data=xyo.reshape(-1, 3), compression="gzip", compression_opts=4)
    if db.contour_points is None:
        return  # a format-1 database read back: written as format 1 (see the "format" attribute)
    cg = f.create_group("contours")
    counts = np.array([len(a) for a in db.contour_points], np.int64)
    cg.create_dataset("offsets", data=np.concatenate([[0], np.cumsum(counts)]))
    for key, arrays in (("points", db.contour_points), ("normals", db.contour_normals)):
        flat = np.concatenate(arrays).astype(np.float32) if len(arrays) else np.zeros((0, 3), np.float32)
        cg.create_dataset(key, data=flat.reshape(-1, 3), compression="gzip", compression_opts=4)
    if db.contour_polar is not None:  # else a format-2 database read back: written as format 2
        flat = np.concatenate(db.contour_polar).astype(np.uint8) if len(db.contour_polar) else np.zeros(0, np.uint8)
        cg.create_dataset("polar", data=flat.reshape(-1), compression="gzip", compression_opts=4)


def load_db(path):
    """Read and validate a template database.

    Everything is checked before it is used: attribute types, every dataset's shape and dtype,
    feature offsets (start at 0, never decrease, end at the feature count), orientation bins 0..7,
    feature coordinates within the training image, finite rotations and translations in front of
    the camera, the training camera, the feature parameters.  A damaged file (corrupted compressed
    chunk, truncated file) is an InputError too.

    Raises
    ------
    InputError
        Missing file, not an HDF5 template database, an unknown format version, or damaged.
    """
    import h5py

    from .errors import input_file, one_line

    path = input_file(path, "database")
    try:
        f = h5py.File(path, "r")
    except OSError:
        raise InputError(f"{path}: not an HDF5 file (expected a database written by 'tmpl train')") from None
    try:
        with f:
            if "format" not in f.attrs or "templates" not in f:
                raise InputError(f"{path}: HDF5 file is not a tmpl template database")
            version = _attr_int(f, "format", path)
            if version not in READABLE_FORMATS:
                raise InputError(f"{path}: unknown database format version {version} "
                                 f"(this tmpl {__version__} reads versions "
                                 f"{', '.join(map(str, READABLE_FORMATS))})")
            return _read(f, path)
    except InputError:
        raise
    except (KeyError, ValueError, TypeError, IndexError, AttributeError, OSError, RuntimeError,
            MemoryError) as e:  # h5py reports damage as any of these
        raise InputError(f"{path}: damaged template database ({type(e).__name__}: {one_line(e)})") from None


def _damaged(path, what):
    return InputError(f"{path}: damaged template database ({what})")


def _attr_int(f, key, path, lo=0, hi=2 ** 31):
    from .checks import integer

    v = f.attrs[key]
    if isinstance(v, np.ndarray) and v.shape == ():
        v = v[()]
    if not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)):
        raise _damaged(path, f"attribute '{key}' must be an integer, got {type(v).__name__}")
    return integer(int(v), f"{path}: attribute '{key}'", lo, hi)


def _attr_str(f, key, path):
    v = f.attrs[key]
    if isinstance(v, bytes):
        v = v.decode("utf-8", errors="replace")
    if not isinstance(v, str):
        raise _damaged(path, f"attribute '{key}' must be a string, got {type(v).__name__}")
    return v


def _attr_json(f, key, path):
    from .checks import mapping
    from .errors import parse_json

    return mapping(parse_json(_attr_str(f, key, path), f"{path}: attribute '{key}'", "JSON"),
                   f"{path}: attribute '{key}'")


def _dataset(group, key, shape, kind, path):
    """Read ``group[key]`` after checking its shape (None = any length) and dtype kind ('f' or 'i')."""
    import h5py

    ds = group[key]
    name = f"{group.name.strip('/')}/{key}".strip("/")
    if not isinstance(ds, h5py.Dataset):
        raise _damaged(path, f"{name} is not a dataset")
    if len(ds.shape) != len(shape) or any(s is not None and s != d for s, d in zip(shape, ds.shape)):
        raise _damaged(path, f"{name} has shape {ds.shape}, expected {tuple('N' if s is None else s for s in shape)}")
    if ds.dtype.kind not in (("i", "u") if kind == "i" else ("f",)):
        raise _damaged(path, f"{name} has dtype {ds.dtype}, expected {'integers' if kind == 'i' else 'floats'}")
    a = ds[()]
    if kind == "f" and not np.all(np.isfinite(a)):
        raise _damaged(path, f"{name} contains NaN or infinite values")
    return a


def _read(f, path):
    from .camera import camera_from_dict
    from .checks import MAX_TRANSLATION_M, number

    camera = camera_from_dict(_attr_json(f, "camera", path), f"{path}: attribute 'camera'")
    t = f["templates"]
    R = _dataset(t, "R_cam_obj", (None, 3, 3), "f", path)
    n = len(R)
    if n == 0 or _attr_int(f, "n_templates", path) != n:
        raise _damaged(path, f"{n} templates stored, attribute n_templates says {f.attrs['n_templates']}")
    tvec = _dataset(t, "t_cam_obj", (n, 3), "f", path)
    if (np.abs(R).max() > 1 + 1e-6 or np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() > 1e-6
            or np.abs(np.linalg.det(R) - 1).max() > 1e-6):
        raise _damaged(path, "templates/R_cam_obj holds matrices that are not rotations")
    if np.any(tvec[:, 2] <= 0) or np.abs(tvec).max() > MAX_TRANSLATION_M / 2:
        raise _damaged(path, "templates/t_cam_obj puts a template behind the camera or beyond 500 m")
    bbox = _dataset(t, "bbox", (n, 4), "i", path)
    side = max(camera.width, camera.height)
    if np.any(bbox[:, 2:] <= 0) or np.any(bbox[:, 2:] > 2 * side) or np.abs(bbox[:, :2]).max() > 2 * side:
        raise _damaged(path, "templates/bbox has a box of zero size or one far outside the training image")
    arrays = {key: _dataset(t, key, (n,), "i", path) for key in ("viewpoint_index", "distance_index", "inplane_index")}
    distance_m = _dataset(t, "distance_m", (n,), "f", path)
    if np.any(distance_m <= 0) or distance_m.max() > MAX_TRANSLATION_M:
        raise _damaged(path, "templates/distance_m is not a distance in (0, 1000] m")
    centre_px = _dataset(t, "centre_px", (n, 2), "f", path)
    if np.abs(centre_px).max() > 2 * side:
        raise _damaged(path, "templates/centre_px lies far outside the training image")
    version = _attr_int(f, "format", path)
    stored = ("vertices", "centre", "surface") if version >= 2 or "surface" in f["model"] else ("vertices", "centre")
    model = {key: _dataset(f["model"], key, shape, "f", path)
             for key, shape in (("vertices", (None, 3)), ("centre", (3,)), ("surface", (None, 3))) if key in stored}
    model.setdefault("surface", model["vertices"])  # the first format-1 writers kept no surface samples
    if max(np.abs(a).max(initial=0.0) for a in model.values()) > MAX_TRANSLATION_M:
        raise _damaged(path, "model/ holds points beyond 1 km of the part's origin")
    levels = _attr_int(f, "pyramid_levels", path, 1, 8)
    fp = _feature_params(_attr_json(f, "features", path), levels, path)
    features = [_level_features(f["features"][f"level_{level}"], n, level, camera, path) for level in range(levels)]
    meta = {k: _attr_str(f, k, path) for k in ("model_file", "model_sha256", "model_units", "tmpl_version", "created")}
    meta["diameter_m"] = number(f.attrs["diameter_m"].item() if hasattr(f.attrs["diameter_m"], "item")
                                else f.attrs["diameter_m"], f"{path}: attribute 'diameter_m'", 0.0, 1e3, lo_open=True)
    meta["sampling"] = _sampling(_attr_json(f, "sampling", path), path)
    meta["features"] = fp
    meta["format"] = version
    points = normals = polar = None
    if meta["format"] >= 2:
        meta["contour"] = _attr_json(f, "contour", path)
        points, normals, polar = _contours(f["contours"], n, path, meta["format"] >= 3)
    return TemplateDB(
        name=_attr_str(f, "model_name", path), camera=camera,
        R_cam_obj=R, t_cam_obj=tvec, bbox=bbox, centre_px=centre_px, **arrays,
        distance_m=distance_m, features=features,
        model_vertices=model["vertices"], model_centre=model["centre"], model_surface=model["surface"],
        meta=meta, path=path, contour_points=points, contour_normals=normals, contour_polar=polar)


def _contours(g, n, path, with_polar):
    """Template i's contour points (object frame, m), their normals and (format 3, else None)
    polarity flags, offsets and values checked."""
    from .checks import MAX_TRANSLATION_M

    off = _dataset(g, "offsets", (n + 1,), "i", path).astype(np.int64)
    points = _dataset(g, "points", (None, 3), "f", path)
    normals = _dataset(g, "normals", (len(points), 3), "f", path)
    _check_partition(off, len(points), "contours/offsets", path, min_count=0)
    if np.abs(points).max(initial=0.0) > MAX_TRANSLATION_M:
        raise _damaged(path, "contours/points holds points beyond 1 km of the part's origin")
    polar = None
    if with_polar:
        flags = _dataset(g, "polar", (len(points),), "i", path)
        if flags.size and flags.max() > 1:
            raise _damaged(path, "contours/polar holds values other than 0 and 1")
        polar = [flags[off[i]:off[i + 1]].astype(bool) for i in range(n)]
    return ([points[off[i]:off[i + 1]] for i in range(n)], [normals[off[i]:off[i + 1]] for i in range(n)],
            polar)


def _feature_params(d, levels, path):
    """The stored feature parameters, type-checked (they configure the detector's image filters)."""
    from .checks import integer, number

    where = f"{path}: attribute 'features'"
    _require(d, ("blur_ksize", "weak_threshold", "strong_threshold", "vote", "num_features", "pyramid_levels"), where)
    out = dict(d)
    for key, lo, hi in (("blur_ksize", 1, 31), ("vote", 1, 9), ("num_features", 1, 1 << 15)):
        out[key] = integer(d[key], f"{where}.{key}", lo, hi)
    for key in ("weak_threshold", "strong_threshold"):
        out[key] = number(d[key], f"{where}.{key}", 0.0, 1e4)
    if out["blur_ksize"] % 2 == 0:
        raise InputError(f"{where}.blur_ksize: must be odd, got {out['blur_ksize']}")
    if integer(d["pyramid_levels"], f"{where}.pyramid_levels", 1, 8) != levels:
        raise _damaged(path, f"features.pyramid_levels {d['pyramid_levels']} but {levels} levels stored")
    return out


def _require(d, keys, where):
    missing = [k for k in keys if k not in d]
    if missing:
        raise InputError(f"{where}: lacks {', '.join(missing)}")


def _sampling(d, path):
    """The stored sampling parameters, type-checked (``tmpl info`` prints them)."""
    from .checks import finite_array, integer, number

    where = f"{path}: attribute 'sampling'"
    _require(d, ("level", "sphere", "distances_m", "inplane_step_deg", "inplane_range_deg"), where)
    integer(d["level"], f"{where}.level", 0, 10)
    if d["sphere"] not in ("upper", "full"):
        raise InputError(f"{where}.sphere: expected 'upper' or 'full', got {d['sphere']!r}")
    if not isinstance(d["distances_m"], list) or not d["distances_m"]:
        raise InputError(f"{where}.distances_m: expected a list of distances")
    finite_array(d["distances_m"], (len(d["distances_m"]),), f"{where}.distances_m")
    for key in ("inplane_step_deg", "inplane_range_deg"):
        number(d[key], f"{where}.{key}", 0.0, 360.0)
    return d


def _check_partition(off, total, name, path, min_count=1):
    """Offsets (N + 1,) must split `total` rows into N runs of at least `min_count` each."""
    if off[0] != 0 or np.any(np.diff(off) < min_count) or off[-1] != total:
        raise _damaged(path, f"{name} do not partition the {total} rows (must start at 0, rise by at "
                             f"least {min_count} for every template, end at {total})")


def _level_features(g, n, level, camera, path):
    """Template i's (x, y, bin) features at one level, with offsets and values checked."""
    off = _dataset(g, "offsets", (n + 1,), "i", path).astype(np.int64)
    xyo = _dataset(g, "xyo", (None, 3), "i", path)
    name = f"features/level_{level}"
    _check_partition(off, len(xyo), f"{name}/offsets", path)
    if len(xyo) and (xyo[:, 2].min() < 0 or xyo[:, 2].max() > 7):
        raise _damaged(path, f"{name}/xyo holds orientation bins outside 0..7")
    side = max(camera.width, camera.height) >> level
    if len(xyo) and (np.abs(xyo[:, :2]).max() > side):
        raise _damaged(path, f"{name}/xyo holds feature positions outside the training image")
    xyo = xyo.astype(np.int16)
    return [xyo[off[i]:off[i + 1]] for i in range(n)]


def check_distinct_databases(paths, dbs=None, option="--db"):
    """Refuse a database given twice: the same file (also by a symlink or a hard link), or, with the
    loaded `dbs`, two files of the same part (detections and tracks are keyed by the part's name, so
    the second would be matched twice, or a stale version of the part with the first).

    Parameters
    ----------
    paths : list of path-like
        The databases as given, in order.
    dbs : list of TemplateDB, optional
        The same databases loaded (their names are compared).
    option : str
        The option that names them, for the message.

    Raises
    ------
    InputError
        One line naming both.
    """
    from .outputs import same_file

    paths = [Path(p) for p in paths]
    for i, p in enumerate(paths):
        for q in paths[:i]:
            if same_file(p, q):
                raise InputError(f"{option} {p}: given twice (also as {option} {q}); give each database once")
    if dbs is not None:
        first = {}
        for p, db in zip(paths, dbs):
            if db.name in first:
                raise InputError(f"{option} {p}: a second database of part {db.name!r} (the first: "
                                 f"{first[db.name]}); give each part once")
            first[db.name] = p
