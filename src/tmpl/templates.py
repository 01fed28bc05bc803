"""The template database: one HDF5 file per part, self-describing and versioned.

Layout (format 2; format 1 is the same without ``/contours`` and the ``contour`` attribute)::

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

Format 1 databases (tmpl before pose refinement) still load, with ``contour_points = None``: the
detector then skips refinement and says so once.

Writes go to a temporary file beside the target and are renamed into place only when complete.
"""

from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .atomic import atomic_output
from .camera import Camera
from .errors import InputError

__all__ = ["TemplateDB", "FORMAT_VERSION", "save_db", "load_db"]

FORMAT_VERSION = 2
READABLE_FORMATS = (1, 2)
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
        If the folder cannot be created or written.
    """
    import h5py

    path = Path(path)
    with atomic_output(path) as tmp:
        with h5py.File(tmp, "w") as f:
            _write(f, db)
    return path


def _write(f, db):
    meta = db.meta
    f.attrs.update({
        "format": FORMAT_VERSION if db.contour_points is not None else 1,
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


def load_db(path):
    """Read a template database.

    Raises
    ------
    InputError
        Missing file, not an HDF5 template database, or an unknown format version.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: database not found")
    try:
        f = h5py.File(path, "r")
    except OSError:
        raise InputError(f"{path}: not an HDF5 file (expected a database written by 'tmpl train')") from None
    with f:
        version = f.attrs.get("format")
        if version is None or "templates" not in f:
            raise InputError(f"{path}: HDF5 file is not a tmpl template database")
        if int(version) not in READABLE_FORMATS:
            raise InputError(f"{path}: unknown database format version {int(version)} "
                             f"(this tmpl {__version__} reads versions "
                             f"{', '.join(map(str, READABLE_FORMATS))})")
        try:
            return _read(f, path)
        except (KeyError, ValueError, TypeError) as e:
            raise InputError(f"{path}: damaged template database ({e})") from None


def _read(f, path):
    cam = json.loads(f.attrs["camera"])
    camera = Camera(float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]),
                    int(cam["width"]), int(cam["height"]))
    t = f["templates"]
    levels = int(f.attrs["pyramid_levels"])
    features = []
    for level in range(levels):
        lg = f["features"][f"level_{level}"]
        off = lg["offsets"][()]
        xyo = lg["xyo"][()]
        features.append([xyo[off[i]:off[i + 1]] for i in range(len(off) - 1)])
    meta = {k: f.attrs[k] for k in ("model_file", "model_sha256", "model_units", "tmpl_version", "created")}
    meta = {k: (v.decode() if isinstance(v, bytes) else str(v)) for k, v in meta.items()}
    meta["diameter_m"] = float(f.attrs["diameter_m"])
    meta["sampling"] = json.loads(f.attrs["sampling"])
    meta["features"] = json.loads(f.attrs["features"])
    meta["format"] = int(f.attrs["format"])
    points = normals = None
    if meta["format"] >= 2:
        meta["contour"] = json.loads(f.attrs["contour"])
        cg = f["contours"]
        off, p, n = cg["offsets"][()], cg["points"][()], cg["normals"][()]
        points = [p[off[i]:off[i + 1]] for i in range(len(off) - 1)]
        normals = [n[off[i]:off[i + 1]] for i in range(len(off) - 1)]
    name = f.attrs["model_name"]
    return TemplateDB(
        name=name.decode() if isinstance(name, bytes) else str(name), camera=camera,
        R_cam_obj=t["R_cam_obj"][()], t_cam_obj=t["t_cam_obj"][()], bbox=t["bbox"][()],
        centre_px=t["centre_px"][()], viewpoint_index=t["viewpoint_index"][()],
        distance_index=t["distance_index"][()], inplane_index=t["inplane_index"][()],
        distance_m=t["distance_m"][()], features=features,
        model_vertices=f["model"]["vertices"][()], model_centre=f["model"]["centre"][()],
        model_surface=f["model"]["surface"][()],
        meta=meta, path=path, contour_points=points, contour_normals=normals)
