#!/usr/bin/env python
"""Detection on real frames: tmpl beside cv2.linemod on the LM-O development subset.

Trains every LM-O model in ../shared/data/lmo-dev (PLY, mm, vertex colours) with the dataset's
camera, into a tmpl database and, from the same renders and masks, into one cv2.linemod detector;
runs both over the subset's frames and reports per object:

- detected: the object's best detection overlaps its ground-truth box (bbox_obj) with IoU >= 0.5;
- rot / trans: median rotation (deg) and translation (mm) error of the detected ones;
- mssd: share of all ground-truth instances whose best detection has MSSD <= 0.2 * diameter (BOP's
  maximum symmetry-aware surface distance, here without the symmetries: eggbox and glue are
  penalised for their flips).

Usage: python scripts/eval_lmo.py [--data ../shared/data/lmo-dev] [--out out/lmo] [--threshold 70]
Databases are cached in --out; delete it to retrain.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from tmpl.baseline import LinemodBaseline
from tmpl.cad import load_part
from tmpl.camera import Camera, load_camera
from tmpl.detect import DetectParams, Detector, box_iou
from tmpl.frames import rotation_angle
from tmpl.templates import load_db
from tmpl.train import TrainConfig, train

ROOT = Path(__file__).resolve().parent.parent
NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}


def mssd(R_e, t_e, R_g, t_g, pts):
    return float(np.linalg.norm(pts @ R_e.T + t_e - (pts @ R_g.T + t_g), axis=1).max())


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "lmo-dev")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "lmo")
    ap.add_argument("--threshold", type=float, default=70.0)
    ap.add_argument("--level", type=int, default=2)
    ap.add_argument("--frames", type=int, default=0, help="use only the first N frames (0: all)")
    ap.add_argument("--no-linemod", action="store_true", help="skip the cv2.linemod baseline (tmpl only)")
    ap.add_argument("--no-refine", action="store_true", help="tmpl: coarse poses only (no refinement)")
    ap.add_argument("--refine-top", type=int, default=16, help="tmpl: finds refined and verified per frame")
    ap.add_argument("--keep-unverified", action="store_true", help="tmpl: keep finds failing verification")
    args = ap.parse_args()
    if not args.data.is_dir():
        raise SystemExit(f"LM-O data not found at {args.data}")
    cam = load_camera(args.data / "camera.json")
    cfg = TrainConfig(level=args.level, distances=tuple(np.geomspace(0.5, 1.35, 6).round(3)),
                      inplane_step_deg=15, inplane_range_deg=30, camera=cam)
    args.out.mkdir(parents=True, exist_ok=True)
    dbs, parts, pts, diam = [], [], {}, {}
    info = json.loads((args.data / "models_eval" / "models_info.json").read_text())
    for oid, name in NAMES.items():
        src = args.data / "models" / f"obj_{oid:06d}.ply"
        db_path = args.out / f"{name}.h5"
        if not db_path.exists():
            t = time.perf_counter()
            # Name the database after the object: copy the model under its name (a symlink).
            link = args.out / f"{name}.ply"
            link.unlink(missing_ok=True)
            link.symlink_to(src.resolve())
            train(link, cfg, db_path)
            print(f"trained {name}: {time.perf_counter() - t:.0f} s")
        dbs.append(load_db(db_path))
        parts.append((name, load_part(args.out / f"{name}.ply"), cfg))
        pts[name] = load_part(args.data / "models_eval" / f"obj_{oid:06d}.ply").mesh.vertices
        diam[name] = info[str(oid)]["diameter"] / 1000.0
    t = time.perf_counter()
    lm = None if args.no_linemod else LinemodBaseline(parts)
    print(f"tmpl: {sum(len(d) for d in dbs)} templates"
          + ("" if lm is None else f"; cv2.linemod: {lm.n_templates} templates (trained in {time.perf_counter() - t:.0f} s)"))
    ours = Detector(dbs, DetectParams(threshold=args.threshold, top_k=50, nms_iou=0.7, refine=not args.no_refine,
                                      refine_top=args.refine_top, keep_unverified=args.keep_unverified)).warm_up()

    scene = args.data / "test" / "000002"
    gt = json.loads((scene / "scene_gt.json").read_text())
    gt_info = json.loads((scene / "scene_gt_info.json").read_text())
    cams = json.loads((scene / "scene_camera.json").read_text())
    frames = sorted(gt, key=int)[: args.frames or None]
    results = {m: {n: [] for n in NAMES.values()} for m in ("tmpl",) + (() if lm is None else ("cv2.linemod",))}
    times = {m: [] for m in results}
    for fid in frames:
        img = cv2.imread(str(scene / "rgb" / f"{int(fid):06d}.png"))[..., ::-1].copy()
        K = np.array(cams[fid]["cam_K"]).reshape(3, 3)
        fcam = Camera.from_K(K, img.shape[1], img.shape[0])
        for method, fn in (("tmpl", lambda: ours.detect(img, fcam)),
                           ("cv2.linemod", lambda: lm.detect(img, fcam, args.threshold, top_k=50, nms_iou=0.7)))[:len(results)]:
            t = time.perf_counter()
            found = fn()
            times[method].append(time.perf_counter() - t)
            for g, gi in zip(gt[fid], gt_info[fid]):
                name = NAMES.get(g["obj_id"])
                if name is None:
                    continue
                R_g = np.array(g["cam_R_m2c"]).reshape(3, 3)
                t_g = np.array(g["cam_t_m2c"]) / 1000.0
                mine = [d for d in found if d.object == name]
                if not mine:
                    results[method][name].append((False, np.nan, np.nan, False))
                    continue
                d = mine[0]  # best first
                ok = box_iou(d.bbox, gi["bbox_obj"]) >= 0.5
                R_e, t_e = d.pose  # the refined pose where there is one
                e = mssd(R_e, t_e, R_g, t_g, pts[name] / 1000.0)
                results[method][name].append((ok, np.degrees(rotation_angle(R_e, R_g)),
                                              1000 * np.linalg.norm(t_e - t_g), e <= 0.2 * diam[name]))
    print(f"\n{len(frames)} frames, threshold {args.threshold:g}; per object: detected (IoU>=0.5), "
          f"median rot (deg) / trans (mm) error of the detected, share MSSD <= 0.2 d")
    header = f"{'object':<13}" + "".join(f"{m + ' det':>16}{'rot':>7}{'trans':>7}{'mssd':>6}" for m in results)
    print(header)
    for name in NAMES.values():
        row = f"{name:<13}"
        for m in results:
            a = np.array(results[m][name], float)
            det = a[:, 0].astype(bool)
            rot = np.nanmedian(a[det, 1]) if det.any() else np.nan
            tr = np.nanmedian(a[det, 2]) if det.any() else np.nan
            row += f"{det.mean():>16.2f}{rot:>7.1f}{tr:>7.0f}{a[:, 3].mean():>6.2f}"
        print(row)
    row = f"{'all':<13}"
    for m in results:
        a = np.concatenate([np.array(v, float) for v in results[m].values()])
        row += f"{a[:, 0].mean():>16.2f}{'':>7}{'':>7}{a[:, 3].mean():>6.2f}"
    print(row)
    print("ms per frame: " + ", ".join(f"{m} {1000 * np.median(t):.0f}" for m, t in times.items()))


if __name__ == "__main__":
    main()
