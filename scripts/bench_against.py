#!/usr/bin/env python
"""This tree's detector beside another version's (e.g. main, to show a speed change) and cv2.linemod,
interleaved per image in one process: CPU ms (process_time) and wall ms per image, and whether the
two versions return identical detections (template, score, box, significance, coarse and refined
poses, verification: compared bit for bit).

cv2.linemod's row is its ``match`` call alone (the speed target's baseline: same threshold, same
templates, same thread count), timed inside :meth:`tmpl.baseline.LinemodBaseline.detect`; the row
below it (``+NMS,poses``) is that whole call, which adds the BGR copy and, in Python, NMS over
every match and the coarse poses (on the LM-O photographs, with thousands of matches, 13-18 ms more:
counting it would flatter tmpl).  tmpl's rows are ``Detector.detect`` whole (matching, NMS, coarse
poses, refinement, verification).  Per kind, also the median over images of each version's CPU time
over linemod's match's.

The other version's ``tmpl`` package (a source tree, e.g. ``git archive REV src | tar -x -C DIR``)
is copied into a temporary folder as package ``tmpl_ref`` (tmpl's modules import each other
relatively), so both run in this process on the same images, the load on a shared machine
touching both alike.  Each image is detected 3 times by each, interleaved; per image the least
time, then the median over images.  Scenes: bench_detect.py's (same seed, same backgrounds; another
``--seed`` gives held-out scenes).

Usage: python scripts/bench_against.py REF_SRC [--model cad/bracket.stl] [--images 10] [--threads 1]
       [--cache DIR] [--seed 0]
  e.g. git archive 79c53bd src | tar -x -C /tmp/ref && python scripts/bench_against.py /tmp/ref/src
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_detect import ROOT, backgrounds  # noqa: E402


def _records(ds):
    return [(d.object, d.template_id, d.score, tuple(d.bbox), d.significance, d.R_cam_obj.tobytes(),
             d.t_cam_obj.tobytes(),
             None if d.R_cam_obj_refined is None else (d.R_cam_obj_refined.tobytes(), d.t_cam_obj_refined.tobytes()),
             d.verification, d.verification_significance, d.verified) for d in ds]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ref_src", type=Path, help="a source folder holding the other version's tmpl/")
    ap.add_argument("--model", type=Path, default=ROOT / "cad" / "bracket.stl")
    ap.add_argument("--images", type=int, default=10, help="per background kind")
    ap.add_argument("--threshold", type=float, default=80.0)
    ap.add_argument("--threads", type=int, default=1, help="numba and OpenCV threads (0: their defaults)")
    ap.add_argument("--cache", type=Path, help="keep the trained database in this folder")
    ap.add_argument("--seed", type=int, default=0, help="scene generator seed (bench_detect.py's default: 0)")
    args = ap.parse_args()
    if args.threads:
        numba.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="tmpl-ref-"))
    shutil.copytree(args.ref_src / "tmpl", tmp / "tmpl_ref", ignore=shutil.ignore_patterns("__pycache__"))
    sys.path.insert(0, str(tmp))
    import tmpl_ref.detect as RD
    import tmpl_ref.templates as RT

    from tmpl.baseline import LinemodBaseline
    from tmpl.cad import load_part
    from tmpl.camera import DEFAULT_CAMERA
    from tmpl.detect import DetectParams, Detector
    from tmpl.render import Renderer
    from tmpl.sim.scenes import between_pose, plant
    from tmpl.templates import load_db
    from tmpl.train import TrainConfig, train

    cfg = TrainConfig()
    path = args.cache / f"{args.model.stem}.h5" if args.cache else tmp / f"{args.model.stem}.h5"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        train(args.model, cfg, path)
    part = load_part(args.model)
    lm = LinemodBaseline([(part.name, part, cfg)])
    db = load_db(path)
    dets = {"other": RD.Detector([RT.load_db(path)], RD.DetectParams(threshold=args.threshold, top_k=5)).warm_up(),
            "this": Detector([db], DetectParams(threshold=args.threshold, top_k=5)).warm_up()}
    renderer = Renderer(part.mesh)
    rng = np.random.default_rng(args.seed)
    print(f"{part.name}: {len(db)} templates, {args.images} images 640x480 per background, threshold "
          f"{args.threshold:g}, threads {args.threads or 'default'}; other = {args.ref_src}")
    for kind in ("synthetic", "real"):
        times = {"other": [], "this": [], "cv2.linemod": [], "  +NMS,poses": []}
        same = 0
        for bg in backgrounds(kind, rng, args.images):
            img, _ = plant(renderer, between_pose(db, rng, off_axis=0.15), DEFAULT_CAMERA, bg, rng, noise=3.0)
            best = {k: [np.inf, np.inf] for k in times}
            out = {}
            for _ in range(3):
                for k in ("other", "this", "cv2.linemod"):
                    w, c = time.perf_counter(), time.process_time()
                    if k == "cv2.linemod":
                        lm.detect(img, DEFAULT_CAMERA, args.threshold, top_k=5)
                    else:
                        out[k] = dets[k].detect(img, DEFAULT_CAMERA)
                    w, c = 1000 * (time.perf_counter() - w), 1000 * (time.process_time() - c)
                    if k == "cv2.linemod":  # the target: linemod's match call alone
                        best["  +NMS,poses"] = [min(best["  +NMS,poses"][0], c), min(best["  +NMS,poses"][1], w)]
                        c, w = (1000 * v for v in lm.last_match_s)
                    best[k] = [min(best[k][0], c), min(best[k][1], w)]
            same += _records(out["other"]) == _records(out["this"])
            for k in times:
                times[k].append(best[k])
        ratio = {k: np.median(np.array(times[k])[:, 0] / np.array(times["cv2.linemod"])[:, 0]) for k in ("other", "this")}
        for k, v in times.items():
            a = np.array(v)
            print(f"  {kind:<10}{k:<12} CPU {np.median(a[:, 0]):7.1f} ms   wall {np.median(a[:, 1]):7.1f} ms"
                  + (f"   CPU / linemod match {ratio[k]:.2f}" if k in ratio else ""))
        print(f"  {kind:<10}identical detections (other, this) on {same}/{args.images} images")
    renderer.close()
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
