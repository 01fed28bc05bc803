#!/usr/bin/env python
"""Where the time of one detection goes: CPU milliseconds per stage of ``Detector.detect``, beside
cv2.linemod's ``match`` (optional), on the planted scenes of ``bench_detect.py``.

CPU time (``time.process_time``) of one thread (numba and OpenCV set to one), not wall time: on a
shared machine another process's load stretches the wall clock but not the CPU time spent here, so
these figures compare across runs; each image is detected ``--reps`` times and every stage takes
its least time over the repetitions (contention only adds time), then the median over images.
Stages are timed by wrapping tmpl's functions in place (inclusive times; the refinement's rows are
inside its total).  With ``--linemod``, cv2.linemod is trained from the same renders (tens of
seconds) and its ``match`` timed the same way, interleaved.

Usage: python scripts/bench_stages.py [--model cad/bracket.stl] [--images 10] [--reps 3]
       [--threshold 80] [--cache DIR] [--linemod]
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

import cv2
import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_detect import ROOT, backgrounds  # noqa: E402  (the same backgrounds as the benchmark)

import tmpl.detect as D  # noqa: E402
import tmpl.match as M  # noqa: E402
from tmpl.camera import DEFAULT_CAMERA  # noqa: E402
from tmpl.sim.scenes import between_pose, plant  # noqa: E402

_spent = collections.defaultdict(float)


def _timed(owner, name, label, static=False):
    """Replace ``owner.name`` by a wrapper adding its CPU time to ``_spent[label]``."""
    f = getattr(owner, name, None)
    if f is None:
        return  # a stage this version of tmpl does not have
    if static:
        f = f.__func__ if hasattr(f, "__func__") else f

    def wrapper(*a, **k):
        t = time.process_time()
        try:
            return f(*a, **k)
        finally:
            _spent[label] += time.process_time() - t

    setattr(owner, name, staticmethod(wrapper) if static else wrapper)


def instrument():
    """Wrap the stages (inclusive CPU time per label)."""
    for n in ("gradients", "quantize", "spread", "response_maps", "_response_halves", "linearize"):
        _timed(M, n, f"pyramid: {n.strip('_')}")
    _timed(M, "_map_moments", "pyramid: background")
    _timed(M, "_spread_background", "pyramid: background")
    _timed(M, "_coarse_scores" if hasattr(M, "_coarse_scores") else "coarse_scores", "search: coarse scores")
    _timed(M, "best_per_position", "search: best per position")
    _timed(M, "_top_per_position", "search: best per position")
    _timed(M, "refine", "search: level windows")
    _timed(D, "significance", "detect: significance")
    _timed(D, "nms", "detect: nms")
    _timed(D.Detector, "_alternatives", "detect: alternatives")
    _timed(D.Detector, "_detection", "detect: coarse poses", static=True)
    _timed(D, "confirmed_share", "refine: confirmed share (screening)")
    _timed(D, "projected_box", "refine: projected box")
    _timed(D, "verify", "refine: verify")
    _timed(D, "distinctive_shares", "refine: distinctive shares")
    _timed(D.Detector, "_best_of_place", "refine: best of place")
    import tmpl.refine as RF

    _timed(RF.GradientPyramid, "edge_orientations", "refine: thin-edge map")
    orig = D.refine_pose

    def refine_pose(model, views, T, params=RF.RefineParams()):
        t = time.process_time()
        try:
            return orig(model, views, T, params)
        finally:
            _spent[f"refine: refine_pose levels {params.levels}"] += time.process_time() - t

    D.refine_pose = refine_pose
    _timed(M.ImagePyramid, "__init__", "TOTAL pyramid")
    _timed(M, "search", "TOTAL search")
    _timed(D.Detector, "_refine", "TOTAL refinement + verification")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=ROOT / "cad" / "bracket.stl")
    ap.add_argument("--images", type=int, default=10, help="per background kind")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threshold", type=float, default=80.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, help="keep the trained tmpl database in this folder")
    ap.add_argument("--linemod", action="store_true", help="also time cv2.linemod's match (trains it first)")
    args = ap.parse_args()
    numba.set_num_threads(1)
    cv2.setNumThreads(1)
    from tmpl.cad import load_part
    from tmpl.render import Renderer
    from tmpl.templates import load_db
    from tmpl.train import TrainConfig, train

    cfg = TrainConfig()
    path = args.cache / f"{args.model.stem}.h5" if args.cache else None
    if path is not None and path.exists():
        db = load_db(path)
    else:
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        db = train(args.model, cfg, path).db
    part = load_part(args.model)
    lm = None
    if args.linemod:
        from tmpl.baseline import LinemodBaseline

        lm = LinemodBaseline([(part.name, part, cfg)])
    instrument()
    det = D.Detector([db], D.DetectParams(threshold=args.threshold, top_k=5)).warm_up()
    renderer = Renderer(part.mesh)
    rng = np.random.default_rng(args.seed)
    print(f"{part.name}: {len(db)} templates, {args.images} images 640x480 per background, threshold "
          f"{args.threshold:g}; CPU ms on one thread, least of {args.reps} per stage, median over images")
    for kind in ("synthetic", "real"):
        rows = []
        for bg in backgrounds(kind, rng, args.images):
            img, _ = plant(renderer, between_pose(db, rng, off_axis=0.15), DEFAULT_CAMERA, bg, rng, noise=3.0)
            best = {}
            for _ in range(args.reps):
                _spent.clear()
                t = time.process_time()
                det.detect(img, DEFAULT_CAMERA)
                _spent["TOTAL detect"] = time.process_time() - t
                if lm is not None:
                    t = time.process_time()
                    lm.detect(img, DEFAULT_CAMERA, args.threshold, top_k=5)
                    _spent["cv2.linemod match"] = lm.last_match_s[0]  # the match call alone
                    _spent["cv2.linemod match + NMS, poses"] = time.process_time() - t
                for key, v in _spent.items():
                    best[key] = min(best.get(key, np.inf), v)
            rows.append(best)
        print(f"\n  {kind}")
        for key in sorted(set().union(*rows), key=lambda s: (not s.startswith(("TOTAL", "cv2")), s)):
            v = [1000 * r.get(key, 0.0) for r in rows]
            print(f"    {key:<46}{np.median(v):8.2f}")
    renderer.close()


if __name__ == "__main__":
    main()
