"""Evaluation of a BOP19 results file against a dataset's ground truth (``tmpl evaluate``).

The BOP19 protocol as bop_toolkit's ``eval_bop19_pose.py`` runs it:

1. per target image and object, the estimates ranked by score, the top ``inst_count`` kept
   (``n_top = -1``); each gets its error w.r.t. every ground truth of the same object in the image
   (bop_toolkit's shortcuts included: MSSD and ADD are infinite when the two centres are a diameter
   or more apart, VSD is 1 when the two bounding spheres' images do not overlap);
2. per threshold, greedy matching (:func:`tmpl.dataset.metrics.match_poses`) to the valid ground
   truths, recall over them; AR per error = mean recall over its thresholds (VSD: 10 tau x 10
   thresholds); ``bop19_average_recall`` = mean of the ARs.

VSD renders the model at both poses (pyrender, not bop_toolkit's renderer: edge pixels may rasterise
differently) in the window that holds the two images of the model (the box of its projected
vertices), not the whole frame: the same pixels, 2.5x faster; an edge pixel or so may rasterise
differently from a full-frame render (VSD within 0.003 on LM-O with rendered depth, AR_VSD equal).
Given the same renders, the VSD formula equals bop_toolkit's ``pose_error.vsd`` exactly.
VSD needs the test depth; a split without depth images gets no VSD, a note says so, and
``bop19_average_recall`` is then the mean of MSSD and MSPD (bop_toolkit would refuse such a split).
Also computed: ADD(-S) < 0.1 d (ADD-S for models with a symmetry in models_info) and 5 cm 5 deg,
with the same matching.

Each image's errors depend on that image alone (:func:`image_errors`), so a scale-out can farm
images out and concatenate the records.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from . import metrics as M
from .bop import MM, BopSplit

__all__ = ["EvalConfig", "Evaluation", "evaluate", "image_errors", "error_signature", "write_evaluation",
           "plot_recalls", "format_table"]

_GRID = M.bop_thresholds(0.05, 0.51, 0.05)
SCORES_FORMAT = 1
"""Version of what scores_bop19.json adds to bop_toolkit's keys (per_object, recalls, add_s_0.1d, 5cm5deg, notes)."""


@dataclass(frozen=True)
class EvalConfig:
    """The BOP19 evaluation's parameters (bop_toolkit's defaults).

    Attributes
    ----------
    vsd_delta_mm : float or None
        VSD visibility tolerance; None: 5 mm for ITODD, 15 mm otherwise (bop_toolkit's table).
    vsd_taus, vsd_ths, mssd_ths : tuple of float
        In diameters.
    mspd_ths : tuple of float
        Pixels at an image width of 640 (scaled by 640 / width).
    max_sym_disc_step : float
        Discretisation of continuous symmetries (diameters travelled per step).
    add_th : float
        ADD(-S) threshold, in diameters.
    rete_th : tuple of float
        (degrees, mm) of 5 cm 5 deg.
    vsd : bool
        Compute VSD where the split has depth.
    """

    vsd_delta_mm: float | None = None
    vsd_taus: tuple = tuple(_GRID)
    vsd_ths: tuple = tuple(_GRID)
    mssd_ths: tuple = tuple(_GRID)
    mspd_ths: tuple = tuple(M.bop_thresholds(5, 51, 5))
    max_sym_disc_step: float = 0.01
    add_th: float = 0.1
    rete_th: tuple = (5.0, 50.0)
    vsd: bool = True

    def delta_mm(self, dataset_name):
        if self.vsd_delta_mm is not None:
            return float(self.vsd_delta_mm)
        return 5.0 if dataset_name.lower().startswith("itodd") else 15.0


def error_signature(error_type, delta=None, tau=None):
    """bop_toolkit's folder name for an error (``error=mssd_ntop=-1``; VSD adds delta and tau)."""
    s = f"error={error_type}_ntop=-1"
    if error_type == "vsd":
        s += f"_delta={delta:.3f}_tau={tau:.3f}"
    return s


@dataclass
class Evaluation:
    """What :func:`evaluate` found.

    Attributes
    ----------
    scores : dict
        ``scores_bop19.json``: bop_toolkit's keys, then ``per_object``, ``recalls`` and ``notes``.
    errors : dict
        ``{error signature: {scene_id: [record, ...]}}`` in bop_toolkit's errors JSON layout
        (mm for MSSD and ADD, px for MSPD, deg and mm for rete).
    curves : dict
        ``{error: {"thresholds": [...], "recall": [...], "obj": {obj_id: [...]}}}`` for the plot.
    seconds : float
    """

    scores: dict
    errors: dict
    curves: dict
    seconds: float = 0.0
    notes: list = field(default_factory=list)


class _Models:
    """Per object: model points (m), symmetries, info, and a depth renderer made on first use."""

    def __init__(self, split, cfg):
        self.split, self.cfg = split, cfg
        self.info = split.models_info()
        self._pts, self._syms, self._renderers = {}, {}, {}

    def pts(self, obj_id):
        if obj_id not in self._pts:
            self._pts[obj_id] = np.asarray(self._mesh(obj_id).vertices, float)
        return self._pts[obj_id]

    def _mesh(self, obj_id):
        from ..cad import load_part

        return load_part(self.split.model_path(obj_id), "mm").mesh

    def syms(self, obj_id):
        if obj_id not in self._syms:
            self._syms[obj_id] = M.symmetry_transforms(self.info[obj_id], self.cfg.max_sym_disc_step)
        return self._syms[obj_id]

    def depth_mm(self, obj_id, R, t, K, size, window=None):
        """The model's z-depth (mm, float64; 0 off the model) at ``T_cam_obj = (R, t)`` in a (w, h)
        image, or only in its `window` ``(x0, y0, x1, y1)`` (the same pixels, rendered in a crop)."""
        from ..camera import Camera
        from ..frames import make_T

        if obj_id not in self._renderers:
            from ..render import Renderer

            self._renderers[obj_id] = Renderer(self._mesh(obj_id), uniform_colour=True)
        cam = Camera.from_K(K, size[0], size[1])
        if window is not None:
            cam = cam.shifted(window[0], window[1], window[2] - window[0], window[3] - window[1])
        return self._renderers[obj_id].render(make_T(R, t), cam).depth.astype(np.float64) / MM

    def window(self, obj_id, R, t, K, size, margin=2):
        """Pixels ``(x0, y0, x1, y1)`` (x1, y1 exclusive) holding the model's image at (R, t): the box of
        its projected vertices (the rendered triangles lie in their hull) plus `margin`, clipped; the
        whole image when a vertex is behind the camera; None when it is wholly outside."""
        p = _pts_cam(self.pts(obj_id), R, t)
        if p[:, 2].min() <= 1e-6:
            return (0, 0, size[0], size[1])
        uv = p[:, :2] / p[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        x0, y0 = np.floor(uv.min(axis=0)).astype(int) - margin
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + margin + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, size[0]), min(y1, size[1])
        return (int(x0), int(y0), int(x1), int(y1)) if x1 > x0 and y1 > y0 else None


def _pts_cam(pts, R, t):
    return pts @ np.asarray(R).T + np.asarray(t).reshape(1, 3)


def _vsd_windowed(models, obj_id, e, g, gt_cache, gt_id, depth, K, size, delta, taus, d_mm):
    """VSD of one estimate against one truth, computed on the union of the two models' windows
    (pixels outside both renders add nothing to VSD); the truth's render is cached per gt_id."""
    if gt_id not in gt_cache:
        w = models.window(obj_id, g.R_cam_obj, g.t_cam_obj, K, size)
        gt_cache[gt_id] = (w, None if w is None else models.depth_mm(obj_id, g.R_cam_obj, g.t_cam_obj, K, size, w))
    wg, dg = gt_cache[gt_id]
    we = models.window(obj_id, e.R_cam_obj, e.t_cam_obj, K, size)
    de = None if we is None else models.depth_mm(obj_id, e.R_cam_obj, e.t_cam_obj, K, size, we)
    ws = [w for w in (wg, we) if w is not None]
    if not ws:
        return [1.0] * len(taus)
    u = (min(w[0] for w in ws), min(w[1] for w in ws), max(w[2] for w in ws), max(w[3] for w in ws))
    shape = (u[3] - u[1], u[2] - u[0])

    def paste(w, d):
        out = np.zeros(shape)
        if w is not None:
            out[w[1] - u[1]:w[3] - u[1], w[0] - u[0]:w[2] - u[0]] = d
        return out

    Ku = np.array(K, float)
    Ku[0, 2] -= u[0]
    Ku[1, 2] -= u[1]
    return M.vsd(depth[u[1]:u[3], u[0]:u[2]], paste(we, de), paste(wg, dg), Ku, delta, taus, d_mm)


def _organise(estimates, split, targets, models_info, source):
    """Targets as {scene: {im: {obj: inst_count}}}; estimates as {(scene, im): {obj: [Estimate]}}."""
    tg = {}
    for t in targets:
        tg.setdefault(t.scene_id, {}).setdefault(t.im_id, {})[t.obj_id] = t.inst_count
    scenes = set(split.scene_ids())
    for s in tg:
        if s not in scenes:
            raise InputError(f"targets: scene {s} is not in {split.path}{split.scene_hint(s)}")
        # every scene file read and validated before the first error is computed: one line, not a line
        # after minutes of work
        split.scene_camera(s), split.scene_gt(s), split.scene_gt_info(s)
        split.image_size(s, min(tg[s]))
    est = {}
    for e in estimates:
        where = f"{source}:{e.line}" if e.line else source
        if e.scene_id not in scenes:
            raise InputError(f"{where}: scene {e.scene_id} is not in {split.path}")
        if e.im_id not in split.scene_camera(e.scene_id):
            raise InputError(f"{where}: image {e.im_id} is not in scene {e.scene_id}")
        if e.obj_id not in models_info:
            raise InputError(f"{where}: object {e.obj_id} is not in the dataset's models_info.json")
        est.setdefault((e.scene_id, e.im_id), {}).setdefault(e.obj_id, []).append(e)
    return tg, est


def image_errors(split, models, scene_id, im_id, im_targets, ests, cfg, kinds):
    """The error records of one image, per error kind (bop_toolkit's errors JSON entries).

    Parameters
    ----------
    split : BopSplit
    models : _Models
    scene_id, im_id : int
    im_targets : dict
        ``{obj_id: inst_count}``.
    ests : dict
        ``{obj_id: [Estimate, ...]}`` of this image, file order.
    cfg : EvalConfig
    kinds : sequence of str
        Among 'vsd', 'mssd', 'mspd', 'ad', 'rete'.

    Returns
    -------
    dict
        ``{kind: [record]}``; a VSD record's errors hold one value per tau.
    """
    cam = split.scene_camera(scene_id)[im_id]
    gts = split.scene_gt(scene_id).get(im_id, [])
    infos = split.scene_gt_info(scene_id).get(im_id, [])
    if len(infos) != len(gts):
        raise InputError(f"{split.scene_dir(scene_id)}: image {im_id} has {len(gts)} instances in "
                         f"scene_gt.json but {len(infos)} in scene_gt_info.json")
    K = cam.K
    depth = size = None
    if "vsd" in kinds:
        from .bop import read_depth_mm

        path = split.depth_path(scene_id, im_id)
        if path is None:
            raise InputError(f"{split.scene_dir(scene_id) / 'depth' / f'{im_id:06d}.png'}: missing file (depth of "
                             f"image {im_id}, for VSD; --no-vsd skips it)")
        depth = read_depth_mm(path, cam.depth_scale)
        size = (depth.shape[1], depth.shape[0])
        if size != tuple(split.image_size(scene_id, im_id)):  # VSD renders at the depth's size
            w, h = split.image_size(scene_id, im_id)
            raise InputError(f"{path}: a {size[0]}x{size[1]} depth image for {w}x{h} images (--no-vsd skips depth)")
    gt_depth = {}
    out = {k: [] for k in kinds}
    for obj_id, n_top in im_targets.items():
        ranked = sorted(enumerate(ests.get(obj_id, [])), key=lambda x: x[1].score, reverse=True)[:n_top]
        info = models.info[obj_id]
        d_mm = info.diameter / MM
        for est_id, e in ranked:
            errs = {k: {} for k in kinds}
            fracts = {}
            for gt_id, g in enumerate(gts):
                if g.obj_id != obj_id:
                    continue
                fracts[gt_id] = infos[gt_id].visib_fract
                near = np.linalg.norm(e.t_cam_obj - g.t_cam_obj) < info.diameter
                if "mssd" in kinds:
                    errs["mssd"][gt_id] = [M.mssd(e.R_cam_obj, e.t_cam_obj, g.R_cam_obj, g.t_cam_obj,
                                                  models.pts(obj_id), models.syms(obj_id)) / MM
                                           if near else float("inf")]
                if "mspd" in kinds:
                    errs["mspd"][gt_id] = [M.mspd(e.R_cam_obj, e.t_cam_obj, g.R_cam_obj, g.t_cam_obj, K,
                                                  models.pts(obj_id), models.syms(obj_id))]
                if "ad" in kinds:
                    fn = M.adi if info.symmetric else M.add
                    errs["ad"][gt_id] = [fn(e.R_cam_obj, e.t_cam_obj, g.R_cam_obj, g.t_cam_obj,
                                            models.pts(obj_id)) / MM if near else float("inf")]
                if "rete" in kinds:
                    errs["rete"][gt_id] = [M.re_deg(e.R_cam_obj, g.R_cam_obj), M.te(e.t_cam_obj, g.t_cam_obj) / MM]
                if "vsd" in kinds:
                    if not M.overlapping_sphere_projections(0.5 * d_mm, e.t_cam_obj / MM, g.t_cam_obj / MM):
                        errs["vsd"][gt_id] = [1.0] * len(cfg.vsd_taus)
                        continue
                    errs["vsd"][gt_id] = _vsd_windowed(models, obj_id, e, g, gt_depth, gt_id, depth, K, size,
                                                       cfg.delta_mm(split.name), cfg.vsd_taus, d_mm)
            for k in kinds:
                out[k].append({"im_id": im_id, "obj_id": obj_id, "est_id": est_id, "score": e.score,
                               "errors": errs[k], "scene_id": scene_id, "gt_visib_fracts": fracts})
    return out


def _recall(split, tg, records, thresholds, normalise):
    """Recall over the targets at one threshold vector; records as from image_errors (one element)."""
    by_im = {}
    for r in records:
        by_im.setdefault((r["scene_id"], r["im_id"], r["obj_id"]), []).append(r)
    gt_recs = []
    for scene_id, ims in tg.items():
        gts_all, infos_all = split.scene_gt(scene_id), split.scene_gt_info(scene_id)
        for im_id, im_targets in ims.items():
            gts, infos = gts_all.get(im_id, []), infos_all.get(im_id, [])
            objs = [g.obj_id for g in gts]
            valid = M.valid_gt_mask(objs, [i.visib_fract for i in infos], im_targets)
            matched = set()
            for obj_id in set(objs):
                errs = [dict(r, errors={g: normalise(r, v) for g, v in r["errors"].items()})
                        for r in by_im.get((scene_id, im_id, obj_id), [])]
                matched.update(m["gt_id"] for m in M.match_poses(errs, thresholds, valid))
            gt_recs += [(o, v, i in matched) for i, (o, v) in enumerate(zip(objs, valid))]
    return M.localization_scores(gt_recs)


def evaluate(split, estimates, targets=None, cfg=EvalConfig(), source="results", progress=False, executor=None):
    """Evaluate `estimates` on `split` by the BOP19 protocol.

    Parameters
    ----------
    split : BopSplit
    estimates : list of tmpl.dataset.bop.Estimate
    targets : list of Target, optional
        Default: the dataset's ``test_targets_bop19.json``.
    cfg : EvalConfig
    source : str
        The results file's name, for messages (``FILE:LINE: ...``).
    progress : bool
        A progress bar over images (stderr).
    executor : tmpl.cluster.LocalExecutor or RayExecutor, optional
        Each image's errors as one task (:func:`image_errors`); the split and the configuration go
        to each worker once, which loads the models it needs once.  The same scores as without.

    Returns
    -------
    Evaluation

    Raises
    ------
    InputError
        An estimate for a scene, image or object the dataset does not have (with its CSV line), or a
        missing dataset file (named).
    """
    from tqdm import tqdm

    t0 = time.perf_counter()
    targets = split.expand_targets(split.targets() if targets is None else targets)
    if not targets:
        raise InputError(f"targets: no object of them is visible in the ground truth of {split.path}")
    models = _Models(split, cfg)
    tg, est = _organise(estimates, split, targets, models.info, source)
    notes = []
    kinds = ["mssd", "mspd", "ad", "rete"]
    if cfg.vsd and split.has_depth():
        kinds.insert(0, "vsd")
    else:
        notes.append("VSD not computed: the split has no depth images" if cfg.vsd else "VSD not asked for")
    for t in targets:
        if t.obj_id not in models.info:
            raise InputError(f"targets: object {t.obj_id} is not in the dataset's models_info.json")
    records = {k: {} for k in kinds}
    ims = [(s, i) for s in sorted(tg) for i in sorted(tg[s])]
    for scene_id, im_id in ims:
        if im_id not in split.scene_camera(scene_id):
            raise InputError(f"targets: image {im_id} is not in scene {scene_id}")
    items = [(scene_id, im_id, tg[scene_id][im_id], est.get((scene_id, im_id), {}), kinds) for scene_id, im_id in ims]
    bar = tqdm(total=len(items), disable=not progress, unit="image", leave=False)
    try:
        if executor is None:
            per_image = []
            for it in items:
                per_image.append(_image_task((split, models, cfg), it))
                bar.update(1)
        else:
            from ..cluster import Task

            per_image = executor.map(Task(_setup_image_task, _image_task, (split, cfg)), items, lambda r: bar.update(1))
    finally:
        bar.close()
    for (scene_id, _), errs in zip(ims, per_image):
        for k, recs in errs.items():
            records[k].setdefault(scene_id, []).extend(recs)
    scores, curves, errors = _score(split, tg, records, models, cfg)
    times = {(e.scene_id, e.im_id): e.time for e in estimates if e.time >= 0}
    available = bool(estimates) and all(e.time >= 0 for e in estimates)
    scores["bop19_average_time_per_image"] = float(np.mean(list(times.values()))) if available else -1.0
    scores["notes"] = notes
    scores["format"] = SCORES_FORMAT
    return Evaluation(scores=scores, errors=errors, curves=curves, seconds=time.perf_counter() - t0, notes=notes)


def _setup_image_task(context):
    """A worker's state for :func:`image_errors`: the split, its models (renderers made on first
    use) and the configuration; ``context = (split, cfg)``."""
    split, cfg = context
    return split, _Models(split, cfg), cfg


def _image_task(state, item):
    """``image_errors`` of one item ``(scene_id, im_id, {obj_id: inst_count}, {obj_id: [Estimate]}, kinds)``."""
    split, models, cfg = state
    scene_id, im_id, im_targets, ests, kinds = item
    return image_errors(split, models, scene_id, im_id, im_targets, ests, cfg, kinds)


def _score(split, tg, records, models, cfg):
    d_mm = {o: i.diameter / MM for o, i in models.info.items()}
    widths = {}

    def width(scene_id):
        if scene_id not in widths:
            ims = sorted(tg[scene_id])
            widths[scene_id] = split.image_size(scene_id, ims[0])[0]
        return widths[scene_id]

    norm = {
        "vsd": lambda r, v: v,
        "mssd": lambda r, v: [x / d_mm[r["obj_id"]] for x in v],
        "mspd": lambda r, v: [640.0 / width(r["scene_id"]) * x for x in v],
        "ad": lambda r, v: [x / d_mm[r["obj_id"]] for x in v],
        "rete": lambda r, v: v,
    }
    errors, curves, ar, per_obj = {}, {}, {}, {}
    for kind in records:
        flat = [r for recs in records[kind].values() for r in recs]
        if kind == "vsd":
            delta = cfg.delta_mm(split.name)
            recalls, objs = [], {}
            for ti, tau in enumerate(cfg.vsd_taus):
                sub = [dict(r, errors={g: [v[ti]] for g, v in r["errors"].items()}) for r in flat]
                errors[error_signature("vsd", delta, tau)] = _by_scene(sub)
                for th in cfg.vsd_ths:
                    rec, obj_rec, _ = _recall(split, tg, sub, [th], norm[kind])
                    recalls.append(rec)
                    for o, v in obj_rec.items():
                        objs.setdefault(o, []).append(v)
            ths = [f"tau={tau:.2f},th={th:.2f}" for tau in cfg.vsd_taus for th in cfg.vsd_ths]
        else:
            errors[error_signature(kind)] = _by_scene(flat)
            ths = {"mssd": cfg.mssd_ths, "mspd": cfg.mspd_ths, "ad": [cfg.add_th], "rete": [cfg.rete_th]}[kind]
            recalls, objs = [], {}
            for th in ths:
                rec, obj_rec, _ = _recall(split, tg, flat, list(np.atleast_1d(th)), norm[kind])
                recalls.append(rec)
                for o, v in obj_rec.items():
                    objs.setdefault(o, []).append(v)
        ar[kind] = float(np.mean(recalls))
        curves[kind] = {"thresholds": [th if np.isscalar(th) else list(th) for th in ths], "recall": recalls,
                        "obj": objs}
        for o, v in objs.items():
            per_obj.setdefault(o, {})[kind] = float(np.mean(v))
    main = [k for k in ("vsd", "mssd", "mspd") if k in ar]
    scores = {f"bop19_average_recall_{k}": (ar[k] if k in ar else None) for k in ("vsd", "mssd", "mspd")}
    scores["bop19_average_recall"] = float(np.mean([ar[k] for k in main]))
    scores["add_s_0.1d"] = ar.get("ad")
    scores["5cm5deg"] = ar.get("rete")
    table = {}
    for o, v in sorted(per_obj.items()):
        row = {f"ar_{k}": v.get(k) for k in ("vsd", "mssd", "mspd")}
        row["ar"] = float(np.mean([v[k] for k in main]))
        row["add_s_0.1d"], row["5cm5deg"] = v.get("ad"), v.get("rete")
        row["adds"] = bool(models.info[o].symmetric)
        table[str(o)] = row
    scores["per_object"] = table
    scores["recalls"] = {k: {"thresholds": curves[k]["thresholds"], "recall": curves[k]["recall"]} for k in curves}
    return scores, curves, errors


def check_evaluation_output(out_dir, inputs):
    """Refuse, before any work, a scores folder :func:`write_evaluation` could not write.

    Parameters
    ----------
    out_dir : path-like
    inputs : dict of str -> path-like
        The evaluation's input files by label (results, targets): none may be an output.

    Raises
    ------
    InputError
        `out_dir` is a file, or its files could not be written.
    """
    from pathlib import Path

    from ..outputs import OutputPlan

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"-o {out}: is a file, not a scores folder")
    OutputPlan(inputs).add("-o", out / "scores_bop19.json").add("-o", out / "recall.png", "matplotlib").check()


def write_evaluation(ev, out_dir):
    """Write ``scores_bop19.json``, the errors (``errors/<signature>/errors_<scene>.json``, bop_toolkit's
    layout) and ``recall.png`` into `out_dir`, all in one commit: an older evaluation there is
    replaced whole (its ``errors/`` folder included) or, on failure, left as it was.

    Returns
    -------
    pathlib.Path
        The scores file.
    """
    from pathlib import Path

    from ..atomic import atomic_outputs
    from ..formats import write_json
    from .bop import write_bop_json

    from ..errors import InputError
    from ..outputs import write_failure

    out = Path(out_dir)
    with atomic_outputs([out / "recall.png", out / "scores_bop19.json"], folders=[out / "errors"]) as tmps:
        plot, scores, errors = tmps
        try:
            for sign, scenes in ev.errors.items():
                for scene_id, recs in scenes.items():
                    write_bop_json(recs, errors / sign / f"errors_{scene_id:06d}.json")
            plot_recalls(ev.curves, plot)
            write_json(ev.scores, scores)
        except OSError as e:  # a full disk, a file size limit: one line, the older evaluation kept
            raise InputError(write_failure(f"-o {out}", e)) from None
    return out / "scores_bop19.json"


def plot_recalls(curves, path):
    """Recall against threshold, one panel per error, one line per object and one for all (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic import atomic_output

    kinds = [k for k in ("vsd", "mssd", "mspd") if k in curves]
    fig, axes = plt.subplots(1, len(kinds), figsize=(4.2 * len(kinds), 3.6), squeeze=False)
    for ax, k in zip(axes[0], kinds):
        c = curves[k]
        ys = {"all": np.asarray(c["recall"])} | {f"obj {o}": np.asarray(v) for o, v in sorted(c["obj"].items())}
        if k == "vsd":  # thresholds x taus: plot against the threshold, averaged over tau
            n = int(round(np.sqrt(len(c["recall"]))))
            xs = _GRID[:n]
            ys = {name: y.reshape(-1, n).mean(axis=0) for name, y in ys.items()}
        else:
            xs = c["thresholds"]
        for name, y in ys.items():
            ax.plot(xs, y, "k-" if name == "all" else "-", lw=2.2 if name == "all" else 1.0, label=name)
        ax.set(title=f"{k.upper()}  AR {np.mean(c['recall']):.3f}", ylim=(-0.02, 1.02), ylabel="recall",
               xlabel="threshold (diameters)" if k != "mspd" else "threshold (px at 640 px width)")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    with atomic_output(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def format_table(scores):
    """The scores as a text table: one row per object, then all (several lines)."""
    def f(v):
        return f"{v:>8.3f}" if isinstance(v, float) else f"{'-':>8}"

    cols = ["ar_vsd", "ar_mssd", "ar_mspd", "ar", "add_s_0.1d", "5cm5deg"]
    lines = [f"{'object':<8}" + "".join(f"{c:>8}" for c in ("AR_VSD", "AR_MSSD", "AR_MSPD", "AR", "ADD(-S)", "5cm5deg"))]
    for o, row in scores["per_object"].items():
        lines.append(f"{o + ('*' if row['adds'] else ''):<8}" + "".join(f(row[c]) for c in cols))
    s = scores
    lines.append(f"{'all':<8}" + "".join(f(v) for v in (s["bop19_average_recall_vsd"], s["bop19_average_recall_mssd"],
                                                       s["bop19_average_recall_mspd"], s["bop19_average_recall"],
                                                       s["add_s_0.1d"], s["5cm5deg"])))
    t = s["bop19_average_time_per_image"]
    lines.append("(* ADD-S: symmetric)  time per image: " + (f"{t:.3f} s" if t >= 0 else "not given"))
    lines += [f"note: {n}" for n in s.get("notes", [])]
    return "\n".join(lines)


def _by_scene(records):
    out = {}
    for r in records:
        out.setdefault(r["scene_id"], []).append(r)
    return out


def open_split(dataset, split="test"):
    """The :class:`BopSplit` of `dataset` (a folder)."""
    return BopSplit(dataset, split)
