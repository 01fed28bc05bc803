"""A template database's training views as a BOP split; a recording's models and targets.

``tmpl export DB -o DATASET [--split train_tmpl]`` re-renders every view the database kept, at its
recorded pose and with its recorded training camera, from the model the database was trained on
(checked by its sha256), and writes them as one BOP scene (``000001``), one image per template
(im_id = template index)::

    DATASET/camera.json                       the training camera (written if absent)
    DATASET/models/obj_NNNNNN.ply             the model in mm; models_info.json with its symmetries
    DATASET/<split>/000001/rgb/, depth/ (16-bit, depth_scale 0.1 mm), mask/, mask_visib/
                         scene_camera.json, scene_gt.json, scene_gt_info.json

One part per view and nothing in front of it: mask_visib = mask and visib_fract = 1 where the part is
seen.  Exporting a recording (a folder with ``recording.json``) writes its ``models/`` from the given
databases' models and its ``test_targets_bop19.json`` from its ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, read_json
from .bop import (MM, GtInfo, GtPose, ModelInfo, SceneCamera, Target, read_scene_gt, read_scene_gt_info,
                  write_models_info, write_scene_camera, write_scene_gt, write_scene_gt_info, write_targets)

__all__ = ["ExportResult", "export_database", "export_recording", "model_info", "find_model"]

DEPTH_SCALE_MM = 0.1
SCENE_ID = 1


@dataclass
class ExportResult:
    """What an export wrote: the split folder, the number of images, the object's id and its info."""

    path: Path
    n_images: int
    obj_id: int
    info: ModelInfo


def find_model(db, model=None):
    """The part `db` was trained from: `model`, else its recorded file name beside the database.

    Raises
    ------
    InputError
        The file is missing, or its sha256 is not the database's (not the model it was trained from).
    """
    from ..cad import load_part

    path = Path(model) if model else Path(db.path).parent / db.meta["model_file"]
    if not path.is_file():
        raise InputError(f"{path}: model file not found (the database was trained from "
                         f"{db.meta['model_file']}; give --model)")
    part = load_part(path, db.meta["model_units"])
    if part.sha256 != db.meta["model_sha256"]:
        raise InputError(f"{path}: sha256 differs from the database's {db.meta['model_sha256'][:16]}... "
                         f"(not the model it was trained from)")
    return part


def model_info(part, symmetry_params=None):
    """The ``models_info.json`` entry of a part: diameter, box, symmetries from its mesh (metres)."""
    from .symmetry import SymmetryParams, find_symmetries

    lo, hi = part.mesh.bounds
    disc, cont = find_symmetries(part.mesh, part.diameter, symmetry_params or SymmetryParams())
    return ModelInfo(part.diameter, np.asarray(lo, float), np.asarray(hi - lo, float), disc, tuple(cont))


def _write_model(part, obj_id, models_dir, info):
    from ..atomic import atomic_output

    mesh = part.mesh.copy()
    mesh.apply_scale(1.0 / MM)
    with atomic_output(models_dir / f"obj_{obj_id:06d}.ply", suffix=".ply") as tmp:
        mesh.export(tmp, file_type="ply")
    infos = {}
    if (models_dir / "models_info.json").is_file():
        from .bop import read_models_info

        infos = read_models_info(models_dir / "models_info.json")
    infos[obj_id] = info
    write_models_info(infos, models_dir / "models_info.json")


def _gt_info(mask):
    ys, xs = np.nonzero(mask)
    n = int(len(xs))
    box = (int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)) if n else (-1,) * 4
    return GtInfo(box, box, n, n, n, 1.0 if n else 0.0)


def _write_png(img, path):
    import cv2

    from ..atomic import atomic_output

    with atomic_output(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), img):
            raise InputError(f"{path}: cannot write image")


def export_database(db_path, out_root, split="train_tmpl", obj_id=None, model=None, symmetry_params=None,
                    progress=False):
    """Write a database's training views as a BOP split (see the module notes).

    Parameters
    ----------
    db_path : path-like
        A database from ``tmpl train``.
    out_root : path-like
        The dataset folder (created; other splits and models in it are kept).
    split : str
    obj_id : int, optional
        The part's BOP id; default: from a database named ``obj_NNNNNN``, else 1.
    model : path-like, optional
        The model file, if not beside the database under its recorded name.
    symmetry_params : SymmetryParams, optional
    progress : bool

    Returns
    -------
    ExportResult

    Raises
    ------
    InputError
        Unreadable database, model not found or not the one trained from (sha256), split exists.
    """
    import cv2
    from tqdm import tqdm

    from ..formats import write_json_atomic
    from ..frames import make_T
    from ..render import Renderer
    from ..templates import load_db
    from .bop import write_depth_mm
    from .run import object_ids

    db = load_db(db_path)
    part = find_model(db, model)
    if obj_id is None:
        try:
            obj_id = object_ids([db.name])[db.name]
        except InputError:
            obj_id = 1
    out_root = Path(out_root)
    scene = out_root / split / f"{SCENE_ID:06d}"
    if scene.exists():
        raise InputError(f"{scene}: already exists (export into a new split or dataset)")
    cam = db.camera
    renderer = Renderer(part.mesh)
    cams, gts, infos = {}, {}, {}
    for i in tqdm(range(len(db)), disable=not progress, unit="view", leave=False):
        r = renderer.render(make_T(db.R_cam_obj[i], db.t_cam_obj[i]), cam)
        name = f"{i:06d}"
        _write_png(cv2.cvtColor(r.colour, cv2.COLOR_RGB2BGR), scene / "rgb" / f"{name}.png")
        write_depth_mm(r.depth.astype(np.float64) / MM, scene / "depth" / f"{name}.png", DEPTH_SCALE_MM)
        mask = r.mask.astype(np.uint8) * 255
        for sub in ("mask", "mask_visib"):
            _write_png(mask, scene / sub / f"{name}_000000.png")
        cams[i] = SceneCamera(cam.K, DEPTH_SCALE_MM)
        gts[i] = [GtPose(obj_id, db.R_cam_obj[i], db.t_cam_obj[i])]
        infos[i] = [_gt_info(r.mask)]
    renderer.close()
    write_scene_camera(cams, scene / "scene_camera.json")
    write_scene_gt(gts, scene / "scene_gt.json")
    write_scene_gt_info(infos, scene / "scene_gt_info.json")
    info = model_info(part, symmetry_params)
    _write_model(part, obj_id, out_root / "models", info)
    if not (out_root / "camera.json").is_file():
        write_json_atomic(dict(cam.to_dict(), depth_scale=DEPTH_SCALE_MM), out_root / "camera.json")
    return ExportResult(out_root / split, len(db), obj_id, info)


def targets_from_truth(split_dir, min_visib=0.1):
    """BOP19 targets of a split from its ground truth: per image and object, the instances at least
    `min_visib` visible (all, where the split has no scene_gt_info.json)."""
    out = []
    for scene in sorted(p for p in Path(split_dir).iterdir() if p.is_dir() and p.name.isdigit()):
        if not (scene / "scene_gt.json").is_file():
            continue
        gts = read_scene_gt(scene / "scene_gt.json")
        infos = read_scene_gt_info(scene / "scene_gt_info.json") if (scene / "scene_gt_info.json").is_file() else {}
        for im_id in sorted(gts):
            counts = {}
            for gt_id, g in enumerate(gts[im_id]):
                vis = infos[im_id][gt_id].visib_fract if im_id in infos else 1.0
                if vis >= min_visib:
                    counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
            out += [Target(int(scene.name), im_id, o, n) for o, n in sorted(counts.items())]
    return out


def export_recording(rec, db_paths, model=None, symmetry_params=None):
    """Add ``models/`` and ``test_targets_bop19.json`` to a recording (CONVENTIONS.md "Recording").

    Parameters
    ----------
    rec : path-like
        The recording folder (with ``recording.json``).
    db_paths : list of path-like
        The databases of its objects (matched by name to ``recording.json``'s objects).
    model : path-like, optional
        With one database: its model, if not beside the database under its recorded name.

    Returns
    -------
    list of Target
    """
    from ..templates import load_db

    rec = Path(rec)
    if model is not None and len(db_paths) != 1:
        raise InputError("--model: give it with exactly one --db (the models of several databases must "
                         "lie beside them)")
    meta = read_json(rec / "recording.json", "recording file")
    objects = meta.get("objects", {}) if isinstance(meta, dict) else {}
    for p in db_paths:
        db = load_db(p)
        if db.name not in objects:
            raise InputError(f"{p}: object '{db.name}' is not among the recording's objects {sorted(objects)}")
        part = find_model(db, model)
        _write_model(part, int(objects[db.name]), rec / "models", model_info(part, symmetry_params))
    targets = targets_from_truth(rec)
    write_targets(targets, rec / "test_targets_bop19.json")
    return targets
