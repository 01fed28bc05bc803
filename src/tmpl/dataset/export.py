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


def _write_ply(part, path):
    mesh = part.mesh.copy()
    mesh.apply_scale(1.0 / MM)
    mesh.export(path, file_type="ply")


def _models_infos(models_dir, obj_id, info):
    """The dataset's models_info entries with this part's added (or replaced)."""
    infos = {}
    if (models_dir / "models_info.json").is_file():
        from .bop import read_models_info

        infos = read_models_info(models_dir / "models_info.json")
    infos[obj_id] = info
    return infos


def _is_dataset(folder):
    """Whether `folder` looks like a BOP dataset: models, a camera file or a split of scenes."""
    if (folder / "models" / "models_info.json").is_file() or (folder / "camera.json").is_file():
        return True
    return any(sc.is_dir() and (sc / "scene_camera.json").is_file()
               for sp in folder.iterdir() if sp.is_dir() for sc in sp.iterdir())


def plan_export(out_root, split, inputs):
    """Check, before any work, where a database export will write, and what it stages.

    Parameters
    ----------
    out_root : path-like
        The dataset folder: new, empty, or a BOP dataset (other splits and models are kept).
    split : str
    inputs : dict of str -> path-like
        The export's input files by label (database, model): none may be an output.

    Returns
    -------
    staged : Path
        The topmost new folder (the dataset, the split or the scene), renamed into place at the commit.
    files : list of Path
        The files written beside it in the same commit (the model, models_info.json, camera.json).

    Raises
    ------
    InputError
        `out_root` is a file, an existing folder that is not a dataset, or the scene exists already.
    """
    from ..outputs import OutputPlan
    from .bop import check_split_name

    check_split_name(split)
    out_root = Path(out_root)
    if out_root.exists() and not out_root.is_dir():
        raise InputError(f"-o {out_root}: is a file, not a dataset folder")
    if out_root.is_dir() and any(out_root.iterdir()) and not _is_dataset(out_root):
        raise InputError(f"-o {out_root}: exists and is not a BOP dataset (no models/, camera.json or "
                         f"split of scenes); refusing to write into it")
    scene = out_root / split / f"{SCENE_ID:06d}"
    if scene.exists():
        raise InputError(f"{scene}: already exists (export into a new split or dataset)")
    plan = OutputPlan(inputs)
    for name in ("camera.json", "models/models_info.json", f"{split}/{SCENE_ID:06d}/scene_gt.json"):
        plan.add("-o", out_root / name)
    plan.check()
    if not out_root.exists():
        return out_root, []
    staged = scene if scene.parent.exists() else scene.parent
    return staged, [out_root / "models" / "models_info.json"] + (
        [] if (out_root / "camera.json").is_file() else [out_root / "camera.json"])


def _check_dataset_camera(out_root, cam, db_path):
    """A dataset that exists already keeps its camera.json (BOP: one sensor per dataset): the
    database's training camera must be it, or the new split's images would not fit the camera its
    evaluation reads (MSPD's image width, VSD's depth size)."""
    from ..camera import load_camera

    path = Path(out_root) / "camera.json"
    if not path.is_file():
        return
    have = load_camera(path)
    fields = ("fx", "fy", "cx", "cy", "width", "height")
    if any(abs(getattr(have, f) - getattr(cam, f)) > 1e-6 for f in fields):
        got = ", ".join(f"{f} {getattr(cam, f):g}" for f in fields)
        raise InputError(f"{path}: the dataset's camera ({have.width}x{have.height}, fx {have.fx:g}) is not the "
                         f"camera {db_path} was trained with ({got}); export into another dataset")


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

    from ..atomic import atomic_outputs
    from ..formats import write_json
    from ..frames import make_T
    from ..render import Renderer
    from ..templates import load_db
    from .bop import write_depth_mm
    from .run import object_ids

    out_root = Path(out_root)
    staged, files = plan_export(out_root, split, {"database": db_path, "model": model})
    db = load_db(db_path)
    part = find_model(db, model)
    if obj_id is None:
        try:
            obj_id = object_ids([db.name])[db.name]
        except InputError:
            obj_id = 1
    ply = out_root / "models" / f"obj_{obj_id:06d}.ply"
    if files:
        files.insert(0, ply)
    cam = db.camera
    _check_dataset_camera(out_root, cam, db_path)
    info = model_info(part, symmetry_params)
    infos = _models_infos(out_root / "models", obj_id, info)
    with atomic_outputs(files, folders=[staged]) as tmps:
        tmp_of = dict(zip(files + [staged], tmps))
        inside = tmp_of[staged]  # what lies below `staged` is written into its temporary folder
        root = inside if staged == out_root else out_root
        scene = (inside if staged.name == f"{SCENE_ID:06d}" else
                 inside / f"{SCENE_ID:06d}" if staged.name == split else inside / split / f"{SCENE_ID:06d}")
        renderer = Renderer(part.mesh)
        cams, gts, gt_infos = {}, {}, {}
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
            gt_infos[i] = [_gt_info(r.mask)]
        renderer.close()
        write_scene_camera(cams, scene / "scene_camera.json")
        write_scene_gt(gts, scene / "scene_gt.json")
        write_scene_gt_info(gt_infos, scene / "scene_gt_info.json")
        camera = dict(cam.to_dict(), depth_scale=DEPTH_SCALE_MM)
        if root is inside:  # a new dataset: models and camera inside the staged folder
            (root / "models").mkdir()
            _write_ply(part, root / "models" / ply.name)
            write_models_info(infos, root / "models" / "models_info.json")
            write_json(camera, root / "camera.json")
        else:
            _write_ply(part, tmp_of[ply])
            write_models_info(infos, tmp_of[out_root / "models" / "models_info.json"])
            if out_root / "camera.json" in tmp_of:
                write_json(camera, tmp_of[out_root / "camera.json"])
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
    from ..atomic import atomic_outputs
    from ..templates import load_db

    rec = Path(rec)
    if model is not None and len(db_paths) != 1:
        raise InputError("--model: give it with exactly one --db (the models of several databases must "
                         "lie beside them)")
    meta = read_json(rec / "recording.json", "recording file")
    objects = meta.get("objects", {}) if isinstance(meta, dict) else {}
    parts, infos = {}, {}
    for p in db_paths:
        db = load_db(p)
        if db.name not in objects:
            raise InputError(f"{p}: object '{db.name}' is not among the recording's objects {sorted(objects)}")
        obj_id = int(objects[db.name])
        parts[obj_id] = find_model(db, model)
        infos = _models_infos(rec / "models", obj_id, model_info(parts[obj_id], symmetry_params)) | infos
    targets = targets_from_truth(rec)
    plies = [rec / "models" / f"obj_{o:06d}.ply" for o in parts]
    files = plies + ([rec / "models" / "models_info.json"] if parts else []) + [rec / "test_targets_bop19.json"]
    with atomic_outputs(files) as tmps:  # the models and the targets in one commit
        for (obj_id, part), tmp in zip(parts.items(), tmps):
            _write_ply(part, tmp)
        if parts:
            write_models_info(infos, tmps[len(plies)])
        write_targets(targets, tmps[-1])
    return targets
