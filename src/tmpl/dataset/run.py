"""Detection over a BOP split: every target image, one BOP19 results row per detection.

Databases map to BOP object ids by name: a database trained from a BOP model file
(``obj_000005.ply``, so named ``obj_000005``) is object 5; any other name needs an entry in
`obj_map` (``tmpl detect --obj-map bracket=5``).  Detections of a database with no id are an input
error rather than silently dropped.

The results file is named as BOP requires, ``METHOD_DATASET-SPLIT.csv``; DATASET is the dataset
folder's name up to its first ``-`` or ``_`` (BOP's parser reads the name that way: ``lmo-dev`` is
``lmo``).  Each image is detected independently (a scale-out may split the image list).
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError
from .bop import Estimate, results_filename

__all__ = ["detect_dataset", "object_ids", "parse_obj_map", "results_path", "write_bbox_json",
           "target_images"]


def parse_obj_map(items):
    """``["bracket=5", ...]`` as ``{"bracket": 5}``; InputError on a malformed entry."""
    out = {}
    for it in items or ():
        name, sep, value = it.partition("=")
        if not sep or not name or not value.strip().isdigit():
            raise InputError(f"--obj-map: expected NAME=ID (ID a positive integer), got {it!r}")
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
    """`output` itself, or the BOP file name inside it when it is a folder (or ends with ``/``)."""
    output = Path(output)
    if output.is_dir() or str(output).endswith("/"):
        dataset = re.split(r"[-_]", Path(dataset_root).resolve().name)[0]
        return output / results_filename(method, dataset, split)
    return output


def target_images(targets):
    """The (scene_id, im_id) of the targets, once each, in file order."""
    return list(dict.fromkeys((t.scene_id, t.im_id) for t in targets))


def detect_dataset(split, detect_fn, names_to_ids, targets=None, ranking="score", progress=False, executor=None):
    """Run a detector over every target image of a split.

    Parameters
    ----------
    split : tmpl.dataset.bop.BopSplit
    detect_fn : callable or tmpl.detect.Detector
        ``detect_fn(image (H, W, 3) uint8 RGB, camera) -> list of Detection`` (tmpl's Detector's
        ``detect`` or the cv2.linemod baseline).  With an `executor`, a :class:`tmpl.detect.Detector`:
        its databases and parameters go to each worker once, and each worker detects whole images.
    names_to_ids : dict
        Database name -> BOP obj_id (:func:`object_ids`).
    targets : list of Target, optional
        Default: the dataset's ``test_targets_bop19.json``.
    ranking : {'score', 'significance'}
        Which detection field becomes the BOP score (the one the detector ranked by).
    progress : bool
    executor : tmpl.cluster.LocalExecutor or RayExecutor, optional
        One task per image (the images are read by the workers: on a cluster the dataset must be at
        the same path on every node).  The estimates are the same as without one; only each image's
        ``time`` differs.

    Returns
    -------
    estimates : list of Estimate
        Per image in target order, best first; ``time`` = the image's detection wall time (s).
    boxes : list of dict
        BOP22 2D detections ``{"scene_id", "image_id", "category_id", "score", "bbox", "time"}``.
    """
    from tqdm import tqdm

    targets = split.targets() if targets is None else targets
    images = target_images(targets)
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
    for (scene_id, im_id), (dets, seconds) in zip(images, found):
        for d in dets:
            if d.object not in names_to_ids:
                raise InputError(f"detect: detection of '{d.object}', which has no BOP object id")
            score = float(d.significance if ranking == "significance" and np.isfinite(d.significance) else d.score)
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


def _detect_image(state, image):
    """One target image ``(scene_id, im_id)``: its detections and the detection's wall time (s)."""
    from ..images import read_image

    scene_id, im_id = image
    split = state.split
    cams = split.scene_camera(scene_id)
    if im_id not in cams:
        raise InputError(f"targets: image {im_id} is not in scene {scene_id} ({split.scene_dir(scene_id)})")
    img = read_image(split.image_path(scene_id, im_id))
    cam = Camera.from_K(cams[im_id].K, img.shape[1], img.shape[0])
    t0 = time.perf_counter()
    dets = state.detect_fn(img, cam)
    return dets, time.perf_counter() - t0


def write_bbox_json(boxes, path):
    """The BOP22 2D-detection JSON (a list of records) beside the results (atomically)."""
    from ..formats import write_json_atomic

    return write_json_atomic(boxes, path)

