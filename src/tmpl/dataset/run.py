"""Detection over a BOP split: every target image, one BOP19 results row per detection.

Databases map to BOP object ids by name: a database trained from a BOP model file
(``obj_000005.ply``, so named ``obj_000005``) is object 5; any other name needs an entry in
`obj_map` (``tmpl detect --obj-map bracket=5``).  Detections of a database with no id are an input
error rather than silently dropped.

The results file is named as BOP requires, ``METHOD_DATASET-SPLIT.csv``; DATASET is the dataset
folder's name up to its first ``-`` or ``_`` (BOP's parser reads the name that way: ``lmo-dev`` is
``lmo``).  Each image is detected independently (a scale-out may split the image list).

Per target object.  BOP19's task gives, per image, which objects are there and how many instances
(the targets file); it scores, per object and image, the estimates with the n highest scores
(n the instance count), and an instance without an estimate counts as missed.  So each target
object of an image is detected on its own (``per_object``, the default): the detector's whole
refinement budget goes to that object, and no other part's finds compete with its finds (on the
LM-O frames, with eight parts in one call, most parts had none of the places refined).

The score column (:func:`bop_score`) keeps the detector's order and says what each estimate is:

- ``2 <= score < 3``: a refined pose that passed verification (:attr:`Detection.verified`);
- ``1 <= score < 2``: a refined pose that failed it (kept with ``DetectParams(keep_unverified=True)``,
  which ``tmpl detect --dataset`` uses unless ``--verified-only``);
- ``0 < score < 1``: a coarse pose (not refined: ``--no-refine``, a database without contour
  models, or a place beyond the refinement budget).

Within a tier the order is the detector's for verified poses (their verification significance)
and coarse ones (the ranking field), squashed into the tier monotonically, so the same score means
the same evidence in every image (a 2D-detection AP over the images stays meaningful).  Refined
poses that failed verification are ordered by the share of their contour the image confirms
(:attr:`tmpl.detect.Detection.verification`) instead of its significance over the image's chance
model: where verification fails, that chance model is what a cluttered real frame makes
unreliable, and on the LM-O frames the share told the refined finds near the truth (MSPD < 20
px) from the others better (ROC AUC 0.94 / 0.89 / 0.95 against 0.84 / 0.81 / 0.91 for ape, can
and duck, the objects tuned on; first 50 frames).  A consumer
that wants verified finds only keeps ``score >= 2``.  An unverified refined pose is often the best
estimate there is on real frames (verification rejects the true pose too where occlusion and
texture cut its contour); written below every verified one it can only fill a place that would
otherwise be missed.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError
from .bop import Estimate, results_filename

__all__ = ["DatasetDetectConfig", "bop_score", "detect_dataset", "object_ids", "parse_obj_map", "results_path", "write_bbox_json",
           "target_images"]


@dataclass(frozen=True)
class DatasetDetectConfig:
    """The defaults of ``tmpl detect --dataset`` where they differ from a single image's detection.

    Attributes
    ----------
    keep_unverified : bool
        Write the refined poses that fail verification too, scored below every verified one
        (:func:`bop_score`; ``--verified-only`` drops them).  BOP19 scores the top-n estimates per
        object and image and counts a missing one as missed, so an unverified pose can only add
        recall there; on the LM-O frames verification rejects the true pose itself (occlusion,
        dense texture, a few pixels of error in the truth: it passed at none of the 239 truths of
        ape, can, cat, duck and driller in the first 50 frames, ``scripts/lmo_losses.py``), and
        with verified poses alone the results file was empty.
    candidates_per_position, max_candidates : int
        The coarse search's :class:`tmpl.match.MatchParams` (3 and 1000 for single images): on
        real clutter the true view is often not among the best three templates of its grid
        position at the coarsest level, and about 3000 positions pass the threshold there, so
        the cap of 1000 cut candidates by a score that does not tell the views apart.  On the
        first 50 LM-O frames (per object, unverified kept) 8 and 4000 took AR_MSPD of can 0.036
        -> 0.152, cat 0.044 -> 0.056, duck 0.309 -> 0.396 and driller 0.038 -> 0.036 (ape 0.057 ->
        0.009), for 4 % more CPU time per image (five objects, one thread: 2.87 -> 2.99 s).  With
        8 per position about 8000 candidates pass on those frames (7200-8700 per object and
        image; a 640 x 480 image's coarsest level, 40 x 30 grid positions, holds 9600 at most),
        and 4000 still cut half of them: 12000 cuts none at that size.  On the 50 frames, all
        eight objects: AR_MSSD / AR_MSPD 0.072 / 0.113 -> 0.076 / 0.116 (cat 0.024 / 0.040 ->
        0.024 / 0.056, can, glue and holepuncher up as well, duck 0.249 / 0.413 -> 0.245 /
        0.396, the others equal), 5 % more CPU time per object and image (interleaved, under
        contention: 0.372 -> 0.389 s).
    per_object : bool
        Detect each target object of an image on its own (see the module notes).
    interior_check : bool
        Verify the interior points too (:attr:`tmpl.refine.RefineParams.min_interior_lift`, and
        with it :class:`tmpl.detect.DetectParams`' ``interior_retry_scale`` and ``twin_interior``);
        False: the outline alone, as before.  The BOP datasets' models carry texture, and their
        interior points are the renders' texture and shading edges, which the photographs show
        otherwise: on the first 30 LM-O frames their lift was near 0 at the truths themselves,
        and with the check the refined find near the truth verified for 0 of duck's 28 instances
        (9 without; ``scripts/lmo_losses.py``), AR_MSSD / AR_MSPD 0.271 / 0.457 -> 0.250 / 0.429
        (ape and can unchanged).
    refine_levels : tuple of int
    refine_search_px : int
        The refinement's pyramid levels and correspondence search (:class:`tmpl.refine.RefineParams`
        ``levels`` and ``search_px``): levels (1, 0) as for single images, but +-4 pixels of each
        level instead of 8.  On a real photograph the search at level 1 +-8 (16 level-0 pixels
        along each normal) reaches the dense texture and clutter around the part, takes their
        stronger edges for the part's, and walks off a right start, mostly towards the camera
        (the contour grows onto edges outside it): refined from the true pose as the detector
        refines a find, first 30 LM-O frames, the median depth error was -8.1 % of the distance
        for cat (rotation 23 degrees), -3.4 % driller, -4.2 % eggbox, -5.4 % ape; BOP19's MSSD
        is a 3-D error (5 % of the diameter is 0.6-1 % of the distance there).  Level 0 alone at
        +-4 pixels keeps the truth too (cat -1.8 %, 11 degrees) but loses the far-off starts the
        search returns (session 9: eight objects, 50 frames, AR_MSSD / AR_MSPD 0.072 / 0.113 ->
        0.059 / 0.101); +-4 at both levels keeps a basin of +-8 level-0 pixels.  First 30 frames,
        `screen_top` 64, +-8 -> +-6 -> +-4 -> +-3: cat 0.038 / 0.062 -> 0.055 / 0.062 -> 0.110 /
        0.128 -> 0.134 / 0.210, driller 0.060 / 0.087 -> 0.083 / 0.087 -> 0.087 / 0.083 -> 0.087 /
        0.083; the other six objects at +-8 -> +-4 -> +-3: ape 0.079 / 0.161 -> 0.111 / 0.232 ->
        0.118 / 0.236, duck 0.279 / 0.421 -> 0.296 / 0.461 -> 0.239 / 0.375, can, glue and
        holepuncher within an instance or two, eggbox 0.012 / 0.056 -> 0 / 0.004 (one instance).
        A last level-0 polish at +-2 pixels after +-4 (``polish_px``) changed nothing beyond an
        instance (cat 0.103 / 0.159, driller 0.083 / 0.083).
    screen_top : int
        Places screened per object and image (:class:`tmpl.detect.DetectParams` ``screen_top``;
        a single image's detection screens as many as it may refine, 8); the best screened ones
        are refined to the end (with `keep_unverified`, ``refine_keep``: 4).  On the LM-O frames
        the truth's place ranks far below 8th by the coarse search's significance (the best find
        near the truth ranked 10th-470th in most of cat's instances, first 30 frames,
        ``scripts/lmo_losses.py``), and screening (a few iterations at level 1 on every other
        contour point) is cheap.  First 30 frames, all eight objects, AR_MSSD / AR_MSPD
        (``scripts/eval_lmo.py --frames 30``): screen_top 8 and +-8 pixels (before) 0.087 / 0.129;
        8 and +-4: cat 0.086 / 0.093, driller 0.030 / 0.030; 24 and +-4: 0.101 / 0.148 (driller
        0.030 / 0.030); 64 and +-4: 0.104 / 0.157 (ape 0.111 / 0.232, can 0.140 / 0.157, cat
        0.110 / 0.128, driller 0.087 / 0.083, duck 0.296 / 0.461, eggbox 0 / 0.004, glue 0.062 /
        0.131, holepuncher 0.013 / 0.053), every object but eggbox at twice cv2.linemod's or more
        on both; refining 8 of the 64 instead of 4, 0.104 / 0.156 for 16 % more time.  More
        places cost can (0.203 / 0.200 -> 0.140 / 0.157) and holepuncher (0.067 / 0.103 -> 0.013 /
        0.053): their true places ranked among the first 8 by significance, and clutter places
        screen better; finishing the coarse search's best 1 or 2 places before the screened ones
        (a patch of the detector, not kept) scored 0.098 / 0.146 and 0.100 / 0.142.  First 50
        frames: 0.076 / 0.116 -> 0.081 / 0.124.  CPU time per object and image (cat, driller,
        eggbox, duck, 10 frames, interleaved, one thread, under contention): median 0.082 ->
        0.135 s, mean 0.187 -> 0.232 s.
    screen_significance : float
        :class:`tmpl.detect.DetectParams` ``screen_significance``: each screened place's score
        its screened share plus this times its coarse significance (0: the share alone).  Of the
        64 places screened only the best 4 are finished (``refine_keep``, unverified ones kept),
        and by the share alone clutter places outscreen true ones the coarse search ranked first
        (can and holepuncher lost to 64 places screened, above).  0.1 won on the first 30 frames,
        where it was chosen, and lost on the next 20, so 0 stays: all eight objects, AR_MSSD /
        AR_MSPD (``scripts/eval_lmo.py --frames 30|50 --no-linemod --screen-significance W``;
        frames 31-50 by ``tmpl evaluate`` of the 50 frames' results with those frames' targets):
        first 30 frames, W 0 -> 0.104 / 0.157, 0.02 -> 0.103 / 0.151, 0.1 -> 0.114 / 0.164 (can
        0.140 / 0.157 -> 0.197 / 0.217, duck 0.296 / 0.461 -> 0.311 / 0.489, glue 0.062 / 0.131
        -> 0.058 / 0.096); frames 31-50, W 0 -> 0.043 / 0.070, 0.1 -> 0.039 / 0.064 (can 0.045 /
        0.065 -> 0 / 0.020, cat 0.050 / 0.062 -> 0 / 0, driller 0.030 / 0.015 -> 0.050 / 0.045,
        holepuncher 0 / 0 -> 0.035 / 0.035); all 50, 0.081 / 0.124 -> 0.085 / 0.126.
    """

    keep_unverified: bool = True
    candidates_per_position: int = 8
    max_candidates: int = 12000
    per_object: bool = True
    interior_check: bool = False
    refine_levels: tuple = (1, 0)
    refine_search_px: int = 4
    screen_top: int = 64
    screen_significance: float = 0.0

    def detect_params(self, base=None, **fields):
        """`base` (default :class:`tmpl.detect.DetectParams`'s defaults) with these settings and
        `fields` (other DetectParams fields, e.g. ``threshold``, ``top_k``, ``rank``, ``refine``)."""
        from ..detect import DetectParams

        base = DetectParams() if base is None else base
        match = replace(base.match, candidates_per_position=self.candidates_per_position,
                        max_candidates=self.max_candidates)
        if not self.interior_check:
            base = base.outline_only()
        refinement = replace(base.refinement, levels=tuple(self.refine_levels), search_px=self.refine_search_px)
        return replace(base, keep_unverified=self.keep_unverified, match=match, refinement=refinement,
                       **{"screen_top": self.screen_top, "screen_significance": self.screen_significance, **fields})


def parse_obj_map(items):
    """``["bracket=5", ...]`` as ``{"bracket": 5}``; InputError on a malformed entry."""
    out = {}
    for it in items or ():
        name, sep, value = it.partition("=")
        if not sep or not name or not value.strip().isdigit() or int(value) < 1:
            raise InputError(f"--obj-map: expected NAME=ID (ID a positive integer), got {it!r}")
        if name in out and out[name] != int(value):  # one of them would have been dropped in silence
            raise InputError(f"--obj-map {it}: {name} is mapped twice ({name}={out[name]}, then {it})")
        out[name] = int(value)
    return out


def object_ids(names, obj_map=None):
    """The BOP obj_id of each database name: `obj_map`, else the ``obj_NNNNNN`` in the name."""
    obj_map = obj_map or {}
    out = {}
    for name in names:
        if name in obj_map:
            out[name] = obj_map[name]
            continue
        m = re.fullmatch(r"obj_(\d+)", name)
        if not m:
            raise InputError(f"--db: database '{name}' has no BOP object id: train it from obj_NNNNNN.ply "
                             f"or give --obj-map {name}=ID")
        out[name] = int(m.group(1))
    return out


def results_path(output, dataset_root, split, method="tmpl"):
    """`output` itself, or the BOP file name inside it when it is a folder (or ends with ``/``).

    Pass the user's text (a str) to keep its trailing ``/``: ``Path("out/")`` is ``Path("out")``.
    """
    folder = isinstance(output, str) and output.endswith(("/", os.sep))
    output = Path(output)
    if output.is_dir() or folder:
        dataset = re.split(r"[-_]", Path(dataset_root).resolve().name)[0]
        return output / results_filename(method, dataset, split)
    return output


def target_images(targets):
    """The (scene_id, im_id) of the targets, once each, in file order."""
    return list(dict.fromkeys((t.scene_id, t.im_id) for t in targets))


def _squash(x):
    """A monotone map of the real line into (0, 1)."""
    return 0.5 + 0.5 * x / (1.0 + abs(x))


def bop_score(d, ranking="score"):
    """The BOP score of detection `d`: its tier (2 verified, 1 refined and not verified, 0 coarse)
    plus a value in (0, 1) that orders the tier (see the module notes: the detector's order, but by the
    confirmed share among the refined finds that failed verification).

    Parameters
    ----------
    d : tmpl.detect.Detection
    ranking : {'score', 'significance'}
        What orders coarse finds (the field the detector ranked them by).
    """
    if d.verified:
        z = float(d.verification_significance)
        return 2.0 + _squash(z if np.isfinite(z) else -1e9)
    if d.refined:  # by the share of its contour the image confirms (see the module notes)
        share = float(d.verification)
        return 1.0 + 0.999 * min(max(share, 0.0), 1.0) if np.isfinite(share) else 1.0
    z = float(d.significance)
    return _squash(z if ranking == "significance" and np.isfinite(z) else float(d.score))


def detect_dataset(split, detect_fn, names_to_ids, targets=None, ranking="score", progress=False, executor=None,
                   per_object=True):
    """Run a detector over every target image of a split.

    Parameters
    ----------
    split : tmpl.dataset.bop.BopSplit
    detect_fn : callable or tmpl.detect.Detector
        ``detect_fn(image (H, W, 3) uint8 RGB, camera[, objects=names]) -> list of Detection``
        (tmpl's Detector's ``detect`` or the cv2.linemod baseline's).  With an `executor`, a :class:`tmpl.detect.Detector`:
        its databases and parameters go to each worker once, and each worker detects whole images.
    names_to_ids : dict
        Database name -> BOP obj_id (:func:`object_ids`).
    targets : list of Target, optional
        Default: the dataset's ``test_targets_bop19.json``.
    ranking : {'score', 'significance'}
        The detection field that orders coarse finds in the BOP score (:func:`bop_score`).
    progress : bool
    executor : tmpl.cluster.LocalExecutor or RayExecutor, optional
        One task per image (the images are read by the workers: on a cluster the dataset must be at
        the same path on every node).  The estimates are the same as without one; only each image's
        ``time`` differs.
    per_object : bool
        Detect each target object of an image on its own (``objects=(name,)``; see the module
        notes); False: one call for every part at once.  Target objects without a database are
        not detected.

    Returns
    -------
    estimates : list of Estimate
        Per image in target order (per object in target order with `per_object`), best first;
        ``time`` = the image's detection wall time (s), every object's together.
    boxes : list of dict
        BOP22 2D detections ``{"scene_id", "image_id", "category_id", "score", "bbox", "time"}``.
    """
    from tqdm import tqdm

    targets = split.targets() if targets is None else targets
    images = target_images(targets)
    ids_to_names = {v: k for k, v in names_to_ids.items()}
    if per_object:
        wanted, every = {}, {(t.scene_id, t.im_id) for t in targets if t.obj_id is None}  # BOP24 image targets
        for t in targets:
            if t.obj_id in ids_to_names:
                wanted.setdefault((t.scene_id, t.im_id), []).append(ids_to_names[t.obj_id])
        images = [(s, i, tuple(names_to_ids) if (s, i) in every else tuple(dict.fromkeys(wanted.get((s, i), ()))))
                  for s, i in images]
    else:
        images = [(s, i, None) for s, i in images]
    check_target_images(split, images)
    bar = tqdm(total=len(images), disable=not progress, unit="image", leave=False)
    try:
        if executor is None:
            state, found = _DetectState(split, detect_fn), []
            for im in images:
                found.append(_detect_image(state, im))
                bar.update(1)
        else:
            from ..cluster import Task

            task = Task(_setup_detect, _detect_image, (split, [p.db for p in detect_fn.parts], detect_fn.params))
            found = executor.map(task, images, lambda r: bar.update(1))
    finally:
        bar.close()
    estimates, boxes = [], []
    for (scene_id, im_id, _), (dets, seconds) in zip(images, found):
        for d in dets:
            if d.object not in names_to_ids:
                raise InputError(f"detect: detection of '{d.object}', which has no BOP object id")
            score = bop_score(d, ranking)
            obj = names_to_ids[d.object]
            R, t = d.pose  # the refined pose where there is one
            estimates.append(Estimate(scene_id, im_id, obj, score, np.asarray(R, float), np.asarray(t, float), seconds))
            boxes.append({"scene_id": scene_id, "image_id": im_id, "category_id": obj, "score": score,
                          "bbox": [float(v) for v in d.bbox], "time": seconds})
    return estimates, boxes


class _DetectState:
    """A worker's split and detector (``detect_fn(image, camera)``)."""

    def __init__(self, split, detect_fn):
        self.split, self.detect_fn = split, detect_fn


def _setup_detect(context):
    """A worker's state: ``context = (split, databases, DetectParams)``; the Detector warmed up, so
    that every image's time is a detection's, not a compilation's."""
    from ..cluster import detector_setup

    split, dbs, params = context
    return _DetectState(split, detector_setup((dbs, params)).detect)


def check_target_images(split, images):
    """Before any detection: every target image's scene_camera.json entry (the files read and
    validated whole) and image file exist, so that a bad split is one error, not one after hours.

    Raises
    ------
    InputError
        A scene's scene_camera.json missing or bad, an image not in it, or its file missing.
    """
    for scene_id, im_id, *_ in images:
        if im_id not in split.scene_camera(scene_id):
            raise InputError(f"targets: image {im_id} is not in scene {scene_id} ({split.scene_dir(scene_id)})")
        split.image_path(scene_id, im_id)


def _detect_image(state, image):
    """One target image ``(scene_id, im_id, objects)``: its detections (of each name in `objects`
    on its own, or of every part when it is None) and the detection's wall time (s)."""
    from ..images import read_image

    scene_id, im_id, objects = image
    split = state.split
    cams = split.scene_camera(scene_id)
    if im_id not in cams:
        raise InputError(f"targets: image {im_id} is not in scene {scene_id} ({split.scene_dir(scene_id)})")
    img = read_image(split.image_path(scene_id, im_id))
    cam = Camera.from_K(cams[im_id].K, img.shape[1], img.shape[0])
    t0 = time.perf_counter()
    if objects is None:
        dets = state.detect_fn(img, cam)
    else:
        dets = [d for name in objects for d in state.detect_fn(img, cam, objects=(name,))]
    return dets, time.perf_counter() - t0


def write_bbox_json(boxes, path):
    """The BOP22 2D-detection JSON (a list of records) beside the results (atomically)."""
    from ..formats import write_json_atomic

    return write_json_atomic(boxes, path)

