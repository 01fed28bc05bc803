#!/usr/bin/env python
"""Detection on real frames: tmpl beside cv2.linemod on the LM-O development subset, scored by BOP19.

Trains every LM-O model in ../shared/data/lmo-dev (PLY, mm, vertex colours) with the dataset's
camera into a tmpl database and, from the same renders and masks, into one cv2.linemod detector;
runs each over every target image with :func:`tmpl.dataset.run.detect_dataset` (the library behind
``tmpl detect --dataset``), writes each method's BOP19 results CSV, and scores it with
:func:`tmpl.dataset.evaluate.evaluate` (``tmpl evaluate``).  Per object: AR_MSSD, AR_MSPD (lmo-dev
has no depth images, so no VSD), ADD(-S) < 0.1 d, 5 cm 5 deg, and the share of targets whose
best-scoring box of that object overlaps the truth's (bbox_obj) by IoU >= 0.5.

The same is available to any user without this script::

    tmpl detect --dataset ../shared/data/lmo-dev --db out/lmo/ape.h5 ... --obj-map ape=1 ... -o out/lmo/
    tmpl evaluate out/lmo/tmpl_lmo-test.csv --dataset ../shared/data/lmo-dev

Both methods detect each target object of an image on its own (BOP19's targets name them; as
``tmpl detect --dataset`` does), tmpl with the defaults of ``tmpl detect --dataset``
(:class:`tmpl.dataset.run.DatasetDetectConfig`: unverified refined poses kept below the verified
ones, 8 templates per coarse position and no cap on the coarse candidates of a 640 x 480 image,
64 places screened, the refinement searching +-4 pixels of each level),
linemod with its top 50 after the same NMS.  The --refine-* and --max-candidates flags compare other
settings (``DatasetDetectConfig``'s notes give what they scored).

Usage: python scripts/eval_lmo.py [--data ../shared/data/lmo-dev] [--out out/lmo] [--threshold 70]
       [--frames N] [--no-linemod] [--reuse-linemod] [--no-refine] [--verified-only] [--all-at-once]
       [--objects ape,can,...] [--refine-top 8] [--screen-top 64] [--screen-significance 0] [--refine-keep 4] [--refine-alternatives 3]
       [--candidates-per-position 8] [--max-candidates 12000] [--refine-levels 1,0] [--refine-search-px 4]
       [--polish-px 0]
Databases are cached in --out; delete them to retrain.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from tmpl.baseline import LinemodBaseline
from tmpl.cad import load_part
from tmpl.camera import load_camera
from tmpl.dataset.bop import BopSplit, read_results, write_results
from tmpl.dataset.evaluate import evaluate
from tmpl.dataset.run import DatasetDetectConfig, detect_dataset, results_path, target_images, write_bbox_json
from tmpl.detect import DetectParams, Detector, box_iou
from tmpl.errors import InputError
from tmpl.templates import load_db
from tmpl.train import TrainConfig, train

ROOT = Path(__file__).resolve().parent.parent
NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}


def train_all(data, out, cfg, objects=None):
    """The databases (cached) of `objects` (names; default all eight), named after the objects:
    each trained from a symlink NAME.ply."""
    dbs, parts = [], []
    for oid, name in NAMES.items():
        if objects and name not in objects:
            continue
        db_path = out / f"{name}.h5"
        link = out / f"{name}.ply"
        if not db_path.exists():
            t = time.perf_counter()
            link.unlink(missing_ok=True)
            link.symlink_to((data / "models" / f"obj_{oid:06d}.ply").resolve())
            train(link, cfg, db_path)
            print(f"trained {name}: {time.perf_counter() - t:.0f} s")
        dbs.append(load_db(db_path))
        parts.append((name, load_part(link), cfg))
    return dbs, parts


def box_recall(split, boxes, targets):
    """Per object: share of target instances whose best box of that object has IoU >= 0.5 with bbox_obj."""
    best = {}
    for b in boxes:  # detections are best first within an image
        best.setdefault((b["scene_id"], b["image_id"], b["category_id"]), b["bbox"])
    hits = {}
    for t in targets:
        gts, infos = split.scene_gt(t.scene_id)[t.im_id], split.scene_gt_info(t.scene_id)[t.im_id]
        for g, i in zip(gts, infos):
            if g.obj_id == t.obj_id and i.visib_fract >= 0.1:
                b = best.get((t.scene_id, t.im_id, t.obj_id))
                hits.setdefault(t.obj_id, []).append(b is not None and box_iou(b, i.bbox_obj) >= 0.5)
    return {o: float(np.mean(v)) for o, v in hits.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "lmo-dev")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "lmo")
    ap.add_argument("--threshold", type=float, default=70.0)
    ap.add_argument("--level", type=int, default=2)
    ap.add_argument("--frames", type=int, default=0, help="use only the first N target images of the split, before "
                    "--objects leaves objects out (0: all)")
    ap.add_argument("--no-linemod", action="store_true", help="skip the cv2.linemod baseline (tmpl only)")
    ap.add_argument("--no-refine", action="store_true", help="tmpl: coarse poses only (no refinement)")
    ap.add_argument("--refine-top", type=int, default=DetectParams.refine_top,
                    help="tmpl: places refined to the end per object and frame at most (the best screened)")
    ap.add_argument("--refine-keep", type=int, default=DetectParams.refine_keep,
                    help="tmpl: places refined to the end and verified per object and frame (after screening)")
    ap.add_argument("--screen-top", type=int, default=DatasetDetectConfig.screen_top,
                    help="tmpl: places screened per object and frame, of which --refine-top are refined on")
    ap.add_argument("--screen-significance", type=float, default=DatasetDetectConfig.screen_significance,
                    help="tmpl: the places' coarse significance times this added to their screened scores")
    ap.add_argument("--polish-px", type=int, default=0,
                    help="tmpl: a last level-0 refinement of every finished find, +- this many pixels (0: none)")
    ap.add_argument("--refine-alternatives", type=int, default=DetectParams.refine_alternatives,
                    help="tmpl: templates screened per place (other viewpoints of the same place)")
    ap.add_argument("--verified-only", action="store_true", help="tmpl: drop the refined finds failing verification "
                                                                  "(tmpl detect --dataset --verified-only)")
    ap.add_argument("--candidates-per-position", type=int, default=DatasetDetectConfig.candidates_per_position,
                    help="tmpl: coarse search's templates per grid position")
    ap.add_argument("--max-candidates", type=int, default=DatasetDetectConfig.max_candidates,
                    help="tmpl: coarse search's candidates refined to level 0")
    ap.add_argument("--refine-levels", default=",".join(map(str, DatasetDetectConfig.refine_levels)),
                    help="tmpl: the refinement's pyramid levels, coarse to fine (comma-separated)")
    ap.add_argument("--refine-search-px", type=int, default=DatasetDetectConfig.refine_search_px,
                    help="tmpl: the refinement's correspondence search, +- pixels of each level")
    ap.add_argument("--all-at-once", action="store_true", help="both methods: detect every object in one call "
                                                                "(default: each target object on its own)")
    ap.add_argument("--reuse-linemod", action="store_true",
                    help="score cv2.linemod's results already in --out (its CSV and boxes JSON, from an earlier run "
                         "on at least these frames and objects) instead of running it again (it takes ~7 s per "
                         "object and image)")
    ap.add_argument("--objects", help="comma-separated object names (default all eight): targets of the others "
                                      "are left out")
    args = ap.parse_args()
    try:  # checked before anything is trained or written
        dcfg = DatasetDetectConfig(keep_unverified=not args.verified_only, per_object=not args.all_at_once,
                                   candidates_per_position=args.candidates_per_position,
                                   max_candidates=args.max_candidates,
                                   refine_levels=tuple(int(v) for v in args.refine_levels.split(",")),
                                   refine_search_px=args.refine_search_px, screen_top=args.screen_top,
                                   screen_significance=args.screen_significance)
        detect_params = dcfg.detect_params(threshold=args.threshold, refine=not args.no_refine,
                                           refine_top=args.refine_top, refine_keep=args.refine_keep,
                                           polish_px=args.polish_px, refine_alternatives=args.refine_alternatives)
    except (InputError, ValueError) as e:
        ap.error(str(e))
    if not args.data.is_dir():
        raise SystemExit(f"LM-O data not found at {args.data}")
    cfg = TrainConfig(level=args.level, distances=tuple(np.geomspace(0.5, 1.35, 6).round(3)),
                      inplane_step_deg=15, inplane_range_deg=30, camera=load_camera(args.data / "camera.json"))
    args.out.mkdir(parents=True, exist_ok=True)
    objects = args.objects.split(",") if args.objects else None
    if objects and set(objects) - set(NAMES.values()):
        raise SystemExit(f"--objects: unknown {sorted(set(objects) - set(NAMES.values()))}; known {sorted(NAMES.values())}")
    dbs, parts = train_all(args.data, args.out, cfg, objects)
    split = BopSplit(args.data, "test")
    targets = split.targets()
    if args.frames:  # the first N target images of the split, whichever objects are kept: the same frames always
        keep = set(target_images(targets)[: args.frames])
        targets = [t for t in targets if (t.scene_id, t.im_id) in keep]
    if objects:
        keep_ids = {oid for oid, name in NAMES.items() if name in objects}
        targets = [t for t in targets if t.obj_id in keep_ids]
    ids = {name: oid for oid, name in NAMES.items()}
    # The defaults of tmpl detect --dataset (top 10), but for the places refined (--refine-top, --refine-keep).
    methods = {"tmpl": Detector(dbs, detect_params).warm_up()}
    reused = {}
    if args.reuse_linemod and not args.no_linemod:
        path = results_path(str(args.out) + "/", args.data, "test", method="linemod")
        if path.is_file() and path.with_suffix(".json").is_file():
            reused["linemod"] = path
        else:
            print(f"--reuse-linemod: no {path} (or its .json) yet: running cv2.linemod")
    if not args.no_linemod and "linemod" not in reused:
        t = time.perf_counter()
        methods["linemod"] = LinemodBaseline(parts)
        print(f"cv2.linemod: {methods['linemod'].n_templates} templates (trained in {time.perf_counter() - t:.0f} s)")
    print(f"tmpl: {sum(len(d) for d in dbs)} templates; {len(target_images(targets))} images, {len(targets)} targets")
    scores, boxes_recall = {}, {}
    for name, m in methods.items():
        fn = m.detect if name == "tmpl" else (lambda img, cam, objects=None, m=m: m.detect(img, cam, args.threshold, top_k=50, nms_iou=0.7, objects=objects))
        ests, boxes = detect_dataset(split, fn, ids, targets, ranking="significance" if name == "tmpl" else "score",
                                     progress=True, per_object=dcfg.per_object)
        path = write_results(ests, results_path(str(args.out) + "/", args.data, "test", method=name))
        write_bbox_json(boxes, path.with_suffix(".json"))
        scores[name] = evaluate(split, ests, targets).scores
        boxes_recall[name] = box_recall(split, boxes, targets)
        print(f"{name}: {len(ests)} estimates -> {path}")
    for name, path in reused.items():  # scored on this run's targets: the same frames and objects
        wanted = {(t.scene_id, t.im_id, t.obj_id) for t in targets}
        ests = [e for e in read_results(path) if (e.scene_id, e.im_id, e.obj_id) in wanted]
        boxes = [b for b in json.loads(path.with_suffix(".json").read_text())
                 if (b["scene_id"], b["image_id"], b["category_id"]) in wanted]
        if {(t.scene_id, t.im_id) for t in targets} - {(e.scene_id, e.im_id) for e in ests}:
            print(f"warning: {path} has no estimate in some of this run's images (made on fewer frames?)")
        scores[name] = evaluate(split, ests, targets).scores
        boxes_recall[name] = box_recall(split, boxes, targets)
        print(f"{name}: {len(ests)} estimates reused from {path}")
    print_table(scores, boxes_recall)


def print_table(scores, boxes_recall):
    cols = ("ar_mssd", "ar_mspd", "add_s_0.1d", "5cm5deg")
    head = f"{'object':<13}" + "".join(f"{m[:7] + ' ' + c.replace('ar_', '').upper()[:7]:>16}" for m in scores for c in cols + ("box",))
    print("\nBOP19 on lmo-dev (no depth: no VSD); box = best box IoU >= 0.5")
    print(head)
    for oid, name in NAMES.items():
        if not any(str(oid) in s["per_object"] for s in scores.values()):
            continue
        row = f"{name:<13}"
        for m, s in scores.items():
            r = s["per_object"].get(str(oid), {})
            row += "".join(f"{r.get(c, float('nan')):>16.3f}" for c in cols) + f"{boxes_recall[m].get(oid, np.nan):>16.3f}"
        print(row)
    row = f"{'all':<13}"
    for m, s in scores.items():
        vals = (s["bop19_average_recall_mssd"], s["bop19_average_recall_mspd"], s["add_s_0.1d"], s["5cm5deg"])
        row += "".join(f"{v:>16.3f}" for v in vals) + f"{np.mean(list(boxes_recall[m].values())):>16.3f}"
    print(row)
    print("s per image: " + ", ".join(f"{m} {s['bop19_average_time_per_image']:.2f}" for m, s in scores.items()))


if __name__ == "__main__":
    main()
