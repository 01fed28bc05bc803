#!/usr/bin/env python
"""Detection speed and recall: tmpl beside cv2.linemod, trained from the same renders and masks.

One part (default cad/bracket.stl at default training settings, >= 1000 templates) goes into a tmpl
database and into a cv2.linemod LINE detector (getDefaultLINE, addTemplate with the same masks).
Both then run on the same 640x480 images: the part planted at poses between templates over
synthetic clutter with noise.  Prints per-image milliseconds (median; tmpl from RGB image to final
poses, linemod's match() plus the same NMS and pose code), their ratio, and recall: the share of
images whose best detection overlaps the true box with IoU >= 0.5.  tmpl runs twice: ranking by
significance (its default) and by score (plain LINE-2D ranking, as linemod ranks).

Usage: python scripts/bench_detect.py [--model cad/bracket.stl] [--images 40] [--threshold 70]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from tmpl.baseline import LinemodBaseline
from tmpl.cad import load_part
from tmpl.camera import DEFAULT_CAMERA
from tmpl.detect import DetectParams, Detector, box_iou
from tmpl.match import MatchParams
from tmpl.render import Renderer
from tmpl.sim.scenes import between_pose, clutter, mask_bbox, plant
from tmpl.train import TrainConfig, train

ROOT = Path(__file__).resolve().parent.parent


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=ROOT / "cad" / "bracket.stl")
    ap.add_argument("--images", type=int, default=40)
    ap.add_argument("--threshold", type=float, default=70.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--per-position", type=int, default=MatchParams().candidates_per_position,
                    help="tmpl: coarse candidates kept per grid position")
    ap.add_argument("--max-candidates", type=int, default=MatchParams().max_candidates,
                    help="tmpl: candidates refined at full resolution")
    args = ap.parse_args()

    cfg = TrainConfig()
    db = train(args.model, cfg).db
    part = load_part(args.model)
    t0 = time.perf_counter()
    lm = LinemodBaseline([(part.name, part, cfg)])
    print(f"{part.name}: {len(db)} tmpl templates, {lm.n_templates} linemod templates "
          f"(linemod trained in {time.perf_counter() - t0:.1f} s)")
    mp = MatchParams(candidates_per_position=args.per_position, max_candidates=args.max_candidates)
    ours = Detector([db], DetectParams(threshold=args.threshold, top_k=5, match=mp))
    plain = Detector([db], DetectParams(threshold=args.threshold, top_k=5, match=mp, rank="score"))
    renderer = Renderer(part.mesh)
    rng = np.random.default_rng(args.seed)
    scenes = []
    for _ in range(args.images):
        T = between_pose(db, rng, off_axis=0.15)
        img, mask = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=4.0)
        scenes.append((img, mask_bbox(mask)))
    ours.detect(scenes[0][0])  # compile / load the numba kernels once
    rows = {"tmpl": [], "tmpl rank=score": [], "cv2.linemod": []}
    for img, box in scenes:
        for name, fn in (("tmpl", lambda im: ours.detect(im, DEFAULT_CAMERA)),
                         ("tmpl rank=score", lambda im: plain.detect(im, DEFAULT_CAMERA)),
                         ("cv2.linemod", lambda im: lm.detect(im, DEFAULT_CAMERA, args.threshold, top_k=5))):
            t = time.perf_counter()
            found = fn(img)
            ms = 1000 * (time.perf_counter() - t)
            rows[name].append((ms, bool(found) and box_iou(found[0].bbox, box) >= 0.5))
    print(f"{args.images} images 640x480, threshold {args.threshold:g}; tmpl keeps {args.per_position} "
          f"candidates per coarse position, {args.max_candidates} at most")
    print(f"{'':<18}{'ms/image':>10}{'recall@1':>10}")
    med = {}
    for name, r in rows.items():
        a = np.array(r, float)
        med[name] = np.median(a[:, 0])
        print(f"{name:<18}{med[name]:>10.1f}{a[:, 1].mean():>10.2f}")
    print(f"speed ratio (linemod / tmpl): {med['cv2.linemod'] / med['tmpl']:.2f}x")


if __name__ == "__main__":
    main()
