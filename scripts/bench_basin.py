#!/usr/bin/env python
"""The refiner's convergence basin: planted parts refined from starts turned off their true pose.

Each part (default cad/bracket.stl and ../shared/data/cad/tless_obj_05.stl, databases from --cache
or trained at the defaults) is planted at poses between its templates (the scenes of
scripts/bench_detect.py: synthetic clutter and the LM-O photographs, 640x480, noise 3).  From each
true pose, starts are made turned by 5, 10, 15 and 20 degrees about a random axis through the
part's centre and moved by --mm millimetres in a random direction; each start is refined by every
configuration, and the share that converges to within 2 degrees and 2 mm of the truth (over the
part's symmetries) is printed per configuration and angle, beside (in brackets) the share with a correct
pose by the detection benchmark's test (ADD below 10 % of the part's diameter), with the median time
per refinement
(under whatever load the machine has; the configurations run interleaved on the same starts).

With --from-coarse, the starts are instead the detector's coarse poses on the same scenes: every
search find (down to the refinement's margin below --threshold, no NMS) overlapping the true box
(IoU >= 0.5) whose coarse pose is within 20 degrees of the truth, at most 8 per scene, refined as
the detector refines a find (screening: the first level, every ``screen_step``-th contour point,
``screen_iter`` iterations; then the other levels), shares by the start's rotation error (0-5,
5-10, 10-15, 15-20 degrees): the basin where the detector's starts are.

Configurations: ``moving edges`` (RefineParams() with the chamfer stage off), ``+ chamfer``
(the directional chamfer stage first, :mod:`tmpl.chamfer`, --chamfer-iter iterations), and
``search x2`` (the moving edges searching twice as far, for comparison).

Usage: python scripts/bench_basin.py [--cache DIR] [--images 12] [--seed 0] [--mm 3]
       [--chamfer-iter N] [--from-coarse] [--threshold 80] [--model M ...]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from tmpl.cad import load_part
from tmpl.camera import DEFAULT_CAMERA
from tmpl.detect import DetectParams, Detector, box_iou
from tmpl.frames import make_T
from tmpl.refine import CameraView, RefineParams, apply_increment, refine_pose
from tmpl.render import Renderer
from tmpl.sim.scenes import between_pose, mask_bbox, plant
from tmpl.templates import load_db
from tmpl.train import TrainConfig, train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_detect import SHARED, ROOT, backgrounds, pose_errors, symmetries  # noqa: E402

ANGLES = (5.0, 10.0, 15.0, 20.0)


def _unit(rng):
    a = rng.normal(size=3)
    return a / np.linalg.norm(a)


def configurations(chamfer_iter):
    base = RefineParams(chamfer_iter=0)
    return {"moving edges": base,
            "+ chamfer": replace(base, chamfer_iter=chamfer_iter or RefineParams().chamfer_iter or 10),
            "search x2": replace(base, search_px=2 * base.search_px)}


def detector_refine(contour, view, T0, p, dp=DetectParams()):
    """A find's refinement as :meth:`tmpl.detect.Detector._refine` does it: screening, then the rest."""
    first = replace(p, levels=tuple(p.levels[:1]), max_iter=dp.screen_iter)
    T = refine_pose(contour.thinned(dp.screen_step), [view], T0, first).T_base_obj
    return refine_pose(contour, [view], T, replace(p, levels=tuple(p.levels[1:]), chamfer_iter=0)).T_base_obj


def coarse_starts(pool, img, T, box, truth, limit=8):
    """Coarse poses of the search finds over the truth within 20 degrees of it, with their errors."""
    pts, sym, centre = truth
    out = []
    for d in pool.detect(img, DEFAULT_CAMERA):
        if box_iou(d.bbox, box) >= 0.5:
            rot = pose_errors(d.R_cam_obj, d.t_cam_obj, T, pts, sym, centre)[0]
            if rot <= 20.0:
                out.append((rot, make_T(d.R_cam_obj, d.t_cam_obj)))
    pick = np.linspace(0, len(out) - 1, min(limit, len(out))).round().astype(int) if out else []
    return [out[i] for i in pick]


def bench_part(model, args):
    path = args.cache / f"{Path(model).stem}.h5" if args.cache else None
    db = load_db(path) if path is not None and path.exists() else train(model, TrainConfig(), path).db
    prepared = Detector([db], DetectParams(refine=False)).parts[0]  # the detector's contour model and features
    contour, features = prepared.contour, prepared.feature_params
    part = load_part(model)
    pts = np.asarray(part.mesh.vertices)
    sym, centre = symmetries(pts, part.diameter)
    configs = configurations(args.chamfer_iter)
    renderer = Renderer(part.mesh)
    rng = np.random.default_rng(args.seed)
    print(f"\n{part.name}: {len(db)} templates, {len(sym)} symmetries; start {args.mm:g} mm off and turned by "
          f"{', '.join(f'{a:g}' for a in ANGLES)} deg; share within 2 deg and 2 mm")
    if args.from_coarse:
        return bench_coarse(db, contour, features, part, (pts, sym, centre), configs, renderer, rng, args)
    for kind in ("synthetic", "real"):
        ok = {c: np.zeros((args.images, len(ANGLES)), bool) for c in configs}
        good = {c: np.zeros((args.images, len(ANGLES)), bool) for c in configs}
        ms = {c: [] for c in configs}
        for s, bg in enumerate(backgrounds(kind, rng, args.images)):
            T = between_pose(db, rng, off_axis=0.15)
            img, _ = plant(renderer, T, DEFAULT_CAMERA, bg, rng, noise=3.0)
            view = CameraView.from_image(img, DEFAULT_CAMERA, feature_params=features)
            for a, deg in enumerate(ANGLES):
                xi = np.r_[_unit(rng) * np.radians(deg), _unit(rng) * args.mm / 1000]
                T0 = apply_increment(T, xi, contour.centre)
                for name, p in configs.items():
                    t = time.perf_counter()
                    Tr = refine_pose(contour, [view], T0, p).T_base_obj
                    ms[name].append(1000 * (time.perf_counter() - t))
                    rot, tr, add = pose_errors(Tr[:3, :3], Tr[:3, 3], T, pts, sym, centre)
                    ok[name][s, a] = rot < 2.0 and tr < 0.002
                    good[name][s, a] = add <= 0.1 * part.diameter
        print(f"  {kind:<10}{'configuration':<15}" + "".join(f"{f'{a:g} deg':>13}" for a in ANGLES) + f"{'ms':>7}")
        for name in configs:
            print(f"  {'':<10}{name:<15}" + "".join(f"{v:>6.2f} ({w:.2f})" for v, w in zip(ok[name].mean(0),
                                                                                        good[name].mean(0)))
                  + f"{np.median(ms[name]):>7.1f}")
    renderer.close()


def bench_coarse(db, contour, features, part, truth, configs, renderer, rng, args):
    pool = Detector([db], DetectParams(threshold=args.threshold - DetectParams().refine_margin, top_k=100000,
                                       nms_iou=1.0, refine=False))
    edges = np.array([0.0, 5.0, 10.0, 15.0, 20.01])
    for kind in ("synthetic", "real"):
        rows = {c: [] for c in configs}  # (start rot, within 2 deg / 2 mm, ADD-correct)
        ms = {c: [] for c in configs}
        for bg in backgrounds(kind, rng, args.images):
            T = between_pose(db, rng, off_axis=0.15)
            img, mask = plant(renderer, T, DEFAULT_CAMERA, bg, rng, noise=3.0)
            view = CameraView.from_image(img, DEFAULT_CAMERA, feature_params=features)
            for rot0, T0 in coarse_starts(pool, img, T, mask_bbox(mask), truth):
                for name, p in configs.items():
                    t = time.perf_counter()
                    Tr = detector_refine(contour, view, T0, p)
                    ms[name].append(1000 * (time.perf_counter() - t))
                    rot, tr, add = pose_errors(Tr[:3, :3], Tr[:3, 3], T, *truth)
                    rows[name].append((rot0, rot < 2.0 and tr < 0.002, add <= 0.1 * part.diameter))
        a0 = np.array([r[0] for r in rows[next(iter(configs))]])
        idx = np.digitize(a0, edges) - 1
        print(f"  {kind:<10}{'from coarse':<15}" + "".join(f"{f'{lo:g}-{hi:.0f} deg':>13}" for lo, hi in
                                                         zip(edges[:-1], edges[1:])) + f"{'ms':>7}")
        print(f"  {'':<10}{'starts':<15}" + "".join(f"{int((idx == b).sum()):>13d}" for b in range(4)))
        for name in configs:
            a = np.array(rows[name], float).reshape(-1, 3)
            print(f"  {'':<10}{name:<15}" + "".join(
                f"{a[idx == b, 1].mean() if (idx == b).any() else np.nan:>6.2f} "
                f"({a[idx == b, 2].mean() if (idx == b).any() else np.nan:.2f})" for b in range(4))
                + f"{np.median(ms[name]) if ms[name] else np.nan:>7.1f}")
    renderer.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, action="append")
    ap.add_argument("--images", type=int, default=12, help="scenes per background kind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mm", type=float, default=3.0, help="start translation error (mm)")
    ap.add_argument("--chamfer-iter", type=int, default=0, help="the chamfer stage's iterations (0: the default's)")
    ap.add_argument("--from-coarse", action="store_true", help="start from the detector's coarse poses")
    ap.add_argument("--threshold", type=float, default=80.0)
    ap.add_argument("--cache", type=Path, help="the trained databases (read, or trained into)")
    args = ap.parse_args()
    for m in args.model or [ROOT / "cad" / "bracket.stl", SHARED / "cad" / "tless_obj_05.stl"]:
        bench_part(m, args)


if __name__ == "__main__":
    main()
