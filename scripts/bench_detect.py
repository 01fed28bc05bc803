#!/usr/bin/env python
"""Detection speed, recall and pose accuracy: tmpl beside cv2.linemod, trained from the same renders.

Each part (default cad/bracket.stl and the T-LESS part ../shared/data/cad/tless_obj_05.stl, default
training settings) goes into a tmpl database and into a cv2.linemod LINE detector (getDefaultLINE,
addTemplate with the same renders and masks).  The part is then planted (alpha-composited, with
noise) at poses between the templates over two kinds of background, 640x480:

- synthetic: random ellipses, polygons and lines (tmpl.sim.scenes.clutter);
- real: the LM-O test photographs in ../shared/data/lmo-dev/test (read here, never copied), which
  hold other objects, a cluttered desk and real sensor texture.

On every image, in one process and interleaved: tmpl (matching, coarse pose, refinement of the
best 5 and verification: what ``tmpl detect`` does), tmpl without refinement, and cv2.linemod's
match() with the same NMS and coarse-pose code, all at the same threshold (default 80).  Printed per
part and background:

- ms/image: median and 10th percentile of the wall time of detect() (the percentile is the
  steadier figure on a shared machine: contention only ever adds time);
- recall@1: the best detection overlaps the true box with IoU >= 0.5 and its pose is correct
  (ADD below 10 % of the part's diameter, over the part's symmetries found from its vertices);
- rot / trans: median rotation error (degrees, over the symmetries) and translation error (% of
  the distance) of the best detection, over images where it overlaps the truth (IoU >= 0.5).

Usage: python scripts/bench_detect.py [--model M ...] [--images 30] [--threshold 80] [--threads 1]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from tmpl.baseline import LinemodBaseline
from tmpl.cad import load_part
from tmpl.camera import DEFAULT_CAMERA
from tmpl.detect import DetectParams, Detector, box_iou
from tmpl.frames import exp_so3, rotation_angle
from tmpl.render import Renderer
from tmpl.sim.scenes import between_pose, clutter, mask_bbox, plant
from tmpl.train import TrainConfig, train

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "data"


def symmetries(points, diameter, tol=0.01):
    """Rotations (about the vertices' centroid) that map the part onto itself: the identity and
    turns by 360/n degrees, n = 2, 3, 4, about the principal axes, kept where every vertex lands
    within `tol` of the diameter of another (sufficient for the parts benchmarked here)."""
    from scipy.spatial import cKDTree

    c = points.mean(0)
    p = points - c
    axes = np.linalg.eigh(p.T @ p)[1].T
    tree = cKDTree(p)
    out = [np.eye(3)]
    for a in axes:
        for n in (2, 3, 4):
            for k in range(1, n):
                R = exp_so3(a * 2 * np.pi * k / n)
                if tree.query(p @ R.T)[0].max() < tol * diameter:
                    out.append(R)
    return out, c


def pose_errors(R, t, T_true, points, sym, centre):
    """(rotation error deg, translation error m, ADD m), each the least over the symmetries."""
    best = (np.inf, np.inf, np.inf)
    for S in sym:
        R_g = T_true[:3, :3] @ S  # the same part, turned by a symmetry about its centroid
        t_g = T_true[:3, :3] @ (centre - S @ centre) + T_true[:3, 3]
        add = float(np.linalg.norm(points @ R.T + t - (points @ R_g.T + t_g), axis=1).mean())
        if add < best[2]:
            best = (float(np.degrees(rotation_angle(R, R_g))), float(np.linalg.norm(t - t_g)), add)
    return best


def backgrounds(kind, rng, n):
    if kind == "synthetic":
        return [clutter(rng) for _ in range(n)]
    files = sorted((SHARED / "lmo-dev" / "test").glob("*/rgb/*.png"))
    if not files:
        raise SystemExit(f"no LM-O frames under {SHARED / 'lmo-dev' / 'test'}")
    out = []
    for f in rng.choice(files, n, replace=len(files) < n):
        img = cv2.imread(str(f))[..., ::-1]
        out.append(np.ascontiguousarray(cv2.resize(img, (640, 480)) if img.shape[:2] != (480, 640) else img))
    return out


def bench_part(model, args):
    cfg = TrainConfig()
    db = train(model, cfg).db
    part = load_part(model)
    t0 = time.perf_counter()
    lm = LinemodBaseline([(part.name, part, cfg)])
    print(f"\n{part.name}: {len(db)} tmpl templates, {lm.n_templates} linemod templates "
          f"(linemod trained in {time.perf_counter() - t0:.1f} s)")
    pts = np.asarray(part.mesh.vertices)
    sym, centre = symmetries(pts, part.diameter)
    print(f"  symmetries found: {len(sym)}")
    methods = {
        "tmpl": Detector([db], DetectParams(threshold=args.threshold, top_k=5)).warm_up(),
        "tmpl --no-refine": Detector([db], DetectParams(threshold=args.threshold, top_k=5, refine=False)).warm_up(),
    }
    renderer = Renderer(part.mesh)
    rng = np.random.default_rng(args.seed)
    print(f"  {'background':<11}{'method':<18}{'ms/image':>9}{'p10 ms':>8}{'recall@1':>10}{'IoU>=.5':>9}"
          f"{'rot deg':>9}{'trans %':>9}")
    for kind in ("synthetic", "real"):
        rows = {m: [] for m in (*methods, "cv2.linemod")}
        for bg in backgrounds(kind, rng, args.images):
            T = between_pose(db, rng, off_axis=0.15)
            img, mask = plant(renderer, T, DEFAULT_CAMERA, bg, rng, noise=3.0)
            box = mask_bbox(mask)
            dist = np.linalg.norm(T[:3, 3])
            for name in rows:
                t = time.perf_counter()
                if name == "cv2.linemod":
                    found = lm.detect(img, DEFAULT_CAMERA, args.threshold, top_k=5)
                else:
                    found = methods[name].detect(img, DEFAULT_CAMERA)
                ms = 1000 * (time.perf_counter() - t)
                hit = bool(found) and box_iou(found[0].bbox, box) >= 0.5
                rot = tr = np.nan
                ok = False
                if hit:
                    rot, tr, add = pose_errors(*found[0].pose, T, pts, sym, centre)
                    ok = add <= 0.1 * part.diameter
                rows[name].append((ms, hit and ok, hit, rot, 100 * tr / dist))
        for name, r in rows.items():
            a = np.array(r, float)
            hit = a[:, 2] > 0
            rot = np.median(a[hit, 3]) if hit.any() else np.nan
            tr = np.median(a[hit, 4]) if hit.any() else np.nan
            print(f"  {kind:<11}{name:<18}{np.median(a[:, 0]):>9.1f}{np.percentile(a[:, 0], 10):>8.1f}"
                  f"{a[:, 1].mean():>10.2f}{hit.mean():>9.2f}"
                  f"{rot:>9.2f}{tr:>9.2f}")
    renderer.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, action="append")
    ap.add_argument("--images", type=int, default=30, help="per background kind")
    ap.add_argument("--threshold", type=float, default=80.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0,
                    help="threads for numba and OpenCV alike (0: their defaults); 1 times both per core")
    args = ap.parse_args()
    if args.threads:
        import numba

        numba.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    models = args.model or [ROOT / "cad" / "bracket.stl", SHARED / "cad" / "tless_obj_05.stl"]
    print(f"{args.images} images 640x480 per part and background, threshold {args.threshold:g}, "
          f"interleaved in one process")
    for m in models:
        bench_part(m, args)


if __name__ == "__main__":
    main()
