#!/usr/bin/env python
"""Detection speed, recall and pose accuracy: tmpl beside cv2.linemod, trained from the same renders.

Each part (default cad/bracket.stl and the T-LESS part ../shared/data/cad/tless_obj_05.stl, default
training settings) goes into a tmpl database and into a cv2.linemod LINE detector (getDefaultLINE,
addTemplate with the same renders and masks).  The part is then planted (alpha-composited, with
noise) at poses between the templates over two kinds of background, 640x480:

- synthetic: random ellipses, polygons and lines (tmpl.sim.scenes.clutter);
- real: the LM-O test photographs in ../shared/data/lmo-dev/test (read here, never copied), which
  hold other objects, a cluttered desk and real sensor texture.

On every image, in one process and interleaved: tmpl (matching, coarse pose, screening, refinement
and verification at its defaults: what ``tmpl detect`` does; with refinement tmpl also searches
``DetectParams.refine_margin`` below the threshold and keeps what verification confirms there),
tmpl without refinement (and with --chamfer-iter or --chamfer-retry, "tmpl" has those settings and "tmpl
defaults" is tmpl at its defaults), and cv2.linemod's match() with the same NMS and coarse-pose code, all at
the same threshold (default 80); linemod's time is its match() call alone (tmpl's is the whole
``Detector.detect``): the Python NMS over its thousands of matches on the photographs is not
linemod's work.  Printed per part and background:

- ms/image: median and 10th percentile of the wall time of detect() (the percentile is the
  steadier figure on a shared machine: contention only ever adds time);
- recall@1: the best detection overlaps the true box with IoU >= 0.5 and its pose is correct
  (ADD below 10 % of the part's diameter, over the part's symmetries found from its vertices);
- rot / trans: median rotation error (degrees, over the symmetries) and translation error (% of
  the distance) of the best detection, over images where it overlaps the truth (IoU >= 0.5);
- FP: verified detections (of the top 5) off the part (IoU < 0.5 with its box), over all images:
  the clutter that verification admits (0 for the methods that do not verify).

With ``--breakdown``, untimed extra passes say per image where tmpl's recall@1 is lost
(:class:`Breakdown`).

Usage: python scripts/bench_detect.py [--model M ...] [--images 30] [--threshold 80] [--threads 1]
       [--breakdown] [--cache DIR] [--seed 0] [--no-linemod] [--chamfer-iter N]
       [--chamfer-retry N] [--depth-starts F,F] [--no-extra-starts] [--set NAME=VALUE ...]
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
from tmpl.match import MatchParams
from tmpl.refine import RefineParams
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


class Breakdown:
    """Where tmpl's recall@1 is lost, per image (run untimed beside the benchmark).

    Every image falls in the first that applies:

    - ``ok``: tmpl's top detection overlaps the truth and its pose is correct (recall@1);
    - ``no box``: no search hit at all (any template, any position, before NMS, down to the
      refinement's margin below the threshold) overlaps the truth;
      split by whether one does with the coarse level's cuts lifted (10 candidates per position,
      no limit: ``coarse cut``), or only 10 below the threshold, or not even there;
    - ``not refined: place N``: hits overlap the truth, but no refined find does (every screened
      place refined and kept, verified or not, down to the refinement's margin); N is the rank of
      the truth's place among the places after NMS (tmpl screens ``screen_top`` of them);
    - ``wrong pose``: a refined find overlaps the truth, but no overlapping one is refined to a
      correct pose (split by whether its coarse pose was already correct: ``refined away``, or the
      pool held a correct coarse pose at all: ``pool had one``);
    - ``failed verification``: an overlapping find is refined correctly but fails verification;
    - ``outranked``: it passes but tmpl's top detection is another find.

    Beside each lost image the report gives the least rotation error of a coarse find on the
    truth's box (``best coarse rot``), of a refined one (``refined to``: where the refinement left
    the truth's place; NaN where none was refined), and what refinement does from the true pose itself
    (``from truth``), with the detector's refinement (its levels, coarse to fine) and at level 0
    alone: ``kept`` where the refined pose is still correct, ``drifts`` where it is not (the
    refiner leaves the truth for other edges), each with ``P`` where the result passes
    verification and ``f`` where it fails.  A ``wrong pose`` whose truth drifts is the refiner's
    to fix (no choice of starting poses recovers it), one whose truth is kept a matter of the
    starting poses; a ``failed verification`` whose truth fails too is verification's.
    """

    def __init__(self, db, threshold, truth, refinement=RefineParams(), chamfer_retry=0, retry_lift=0.2):
        self.truth = truth
        # The pool refinement draws from: finds down to refine_margin below the threshold.
        threshold = threshold - DetectParams().refine_margin
        self.pool = Detector([db], DetectParams(threshold=threshold, top_k=100000, nms_iou=1.0, refine=False))
        self.places = Detector([db], DetectParams(threshold=threshold, top_k=100, refine=False))
        # Every screened place refined and kept, verified or not, down to the pool's floor (the
        # detector stops refining at refine_keep verified places and drops failed finds scoring
        # below its threshold: here those count as refined, so that "not refined" means not refined).
        screened = max(DetectParams().screen_top or 0, DetectParams().refine_top)  # every screened place finished
        self.refined = Detector([db], DetectParams(threshold=threshold, refine_margin=0.0, top_k=100,
                                                   keep_unverified=True, refine_keep=screened, refine_top=screened,
                                                   refinement=refinement, chamfer_retry=chamfer_retry,
                                                   retry_lift=retry_lift))
        wide = MatchParams(candidates_per_position=10, max_candidates=100000)
        self.wide = Detector([db], DetectParams(threshold=threshold, top_k=100000, nms_iou=1.0, refine=False,
                                                match=wide))
        self.low = Detector([db], DetectParams(threshold=threshold - 10, top_k=100000, nms_iou=1.0, refine=False,
                                               match=wide))
        self.rows = []

    def _correct(self, pose, T):
        pts, sym, centre, diameter = self.truth
        rot, _, add = pose_errors(*pose, T, pts, sym, centre)
        return add <= 0.1 * diameter, rot

    def add(self, kind, img, T, box, ok):
        """One image; `ok`: tmpl's own top detection was correct (the benchmark's recall@1)."""
        pool = [d for d in self.pool.detect(img, DEFAULT_CAMERA) if box_iou(d.bbox, box) >= 0.5]
        pool_ok = any(self._correct((d.R_cam_obj, d.t_cam_obj), T)[0] for d in pool)
        best_rot = min((self._correct((d.R_cam_obj, d.t_cam_obj), T)[1] for d in pool), default=np.nan)
        found = self.refined.detect(img, DEFAULT_CAMERA)
        # Refined finds only (keep_unverified adds the places left unrefined, with their coarse pose).
        over = [(r, d) for r, d in enumerate(found) if d.refined and box_iou(d.bbox, box) >= 0.5]
        good = [(r, d) for r, d in over if self._correct(d.pose, T)[0]]
        if ok:
            cat = "ok"
        elif not pool:
            if any(box_iou(d.bbox, box) >= 0.5 for d in self.wide.detect(img, DEFAULT_CAMERA)):
                cat = "no box: coarse cut"
            elif any(box_iou(d.bbox, box) >= 0.5 for d in self.low.detect(img, DEFAULT_CAMERA)):
                cat = "no box: below threshold by <10"
            else:
                cat = "no box: none at threshold-10"
        elif not over:
            rank = [i for i, d in enumerate(self.places.detect(img, DEFAULT_CAMERA)) if box_iou(d.bbox, box) >= 0.5]
            cat = f"not refined: place {rank[0] + 1 if rank else '-'}"
        elif not good:
            coarse_ok = any(self._correct((d.R_cam_obj, d.t_cam_obj), T)[0] for _, d in over)
            cat = "wrong pose: refined away" if coarse_ok else (
                "wrong pose: pool had one" if pool_ok else "wrong pose: none in pool")
        elif not any(d.verified for _, d in good):
            cat = "failed verification"
        else:
            cat = "outranked"
        ver = [round(float(d.verification), 2) for _, d in good]
        # Where the refinement left the truth's place: the least rotation error of its refined finds.
        ended = min((self._correct(d.pose, T)[1] for _, d in over), default=np.nan)
        self.rows.append((kind, cat, len(pool), best_rot, ver, self._from_truth(img, T) if cat != "ok" else "", ended))

    def _from_truth(self, img, T):
        """Refined from the true pose with the detector's refinement, then at level 0 alone:
        'kept' or 'drifts' (still correct?) and 'P' or 'f' (verified?) each, e.g. 'driftsf/0:keptP'."""
        from dataclasses import replace

        from tmpl.refine import CameraView, refine_pose, verify

        part = self.refined.parts[0]
        rp = self.refined.params.refinement
        view = CameraView.from_image(img, DEFAULT_CAMERA, feature_params=part.feature_params)
        out = []
        for p in (rp, replace(rp, levels=(0,))):
            Tr = refine_pose(part.contour, [view], T, p).T_base_obj
            ok = self._correct((Tr[:3, :3], Tr[:3, 3]), T)[0]
            out.append(("kept" if ok else "drifts") + ("P" if verify(part.contour, view, Tr, rp).passed else "f"))
        return f"{out[0]}/0:{out[1]}"

    def report(self, kind):
        rows = [r for r in self.rows if r[0] == kind]
        cats = {}
        for r in rows:
            cats.setdefault(r[1], []).append(r)
        print(f"    breakdown ({kind}, tmpl, {len(rows)} images): " +
              ", ".join(f"{c} {len(v)}" for c, v in sorted(cats.items(), key=lambda kv: -len(kv[1]))))
        for c, v in sorted(cats.items()):
            if c != "ok":
                print(f"      {c:<26} hits on truth {[r[2] for r in v]}, best coarse rot deg "
                      f"{[round(float(r[3]), 1) for r in v]}, refined to rot deg {[round(float(r[6]), 1) for r in v]}, "
                      f"verification of correct {[r[4] for r in v]}, "
                      f"from truth {[r[5] for r in v]}")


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
    if args.cache:
        from tmpl.templates import load_db

        args.cache.mkdir(parents=True, exist_ok=True)
        path = args.cache / f"{Path(model).stem}.h5"
        db = load_db(path) if path.exists() else train(model, cfg, path).db
    else:
        db = train(model, cfg).db
    part = load_part(model)
    t0 = time.perf_counter()
    lm = None if args.no_linemod else LinemodBaseline([(part.name, part, cfg)])
    print(f"\n{part.name}: {len(db)} tmpl templates, " + ("no linemod" if lm is None else
          f"{lm.n_templates} linemod templates (linemod trained in {time.perf_counter() - t0:.1f} s)"))
    pts = np.asarray(part.mesh.vertices)
    sym, centre = symmetries(pts, part.diameter)
    print(f"  symmetries found: {len(sym)}")
    refinement = RefineParams() if args.chamfer_iter is None else RefineParams(chamfer_iter=args.chamfer_iter)
    retry = DetectParams().chamfer_retry if args.chamfer_retry is None else args.chamfer_retry
    starts = {} if args.depth_starts is None else {"depth_starts": args.depth_starts}
    if args.no_extra_starts:
        starts = {"depth_starts": (), "level0_start": False}
    methods = {
        "tmpl": Detector([db], DetectParams(threshold=args.threshold, top_k=5, refinement=refinement,
                                            chamfer_retry=retry, retry_lift=args.retry_lift,
                                            **{**starts, **dict(args.set or ())})).warm_up(),
        "tmpl --no-refine": Detector([db], DetectParams(threshold=args.threshold, top_k=5, refine=False)).warm_up(),
    }
    if args.chamfer_iter is not None or args.chamfer_retry is not None or args.set or starts:  # not the defaults: beside them
        methods["tmpl defaults"] = Detector([db], DetectParams(threshold=args.threshold, top_k=5)).warm_up()
    renderer = Renderer(part.mesh)
    rng = np.random.default_rng(args.seed)
    truth = (pts, sym, centre, part.diameter)
    audit = Breakdown(db, args.threshold, truth, refinement, retry, args.retry_lift) if args.breakdown else None
    print(f"  {'background':<11}{'method':<18}{'ms/image':>9}{'p10 ms':>8}{'recall@1':>10}{'IoU>=.5':>9}"
          f"{'rot deg':>9}{'trans %':>9}{'FP':>6}")
    for kind in ("synthetic", "real"):
        rows = {m: [] for m in (*methods, *(("cv2.linemod",) if lm is not None else ()))}
        for bg in backgrounds(kind, rng, args.images):
            T = between_pose(db, rng, off_axis=0.15)
            img, mask = plant(renderer, T, DEFAULT_CAMERA, bg, rng, noise=3.0)
            box = mask_bbox(mask)
            dist = np.linalg.norm(T[:3, 3])
            for name in rows:
                t = time.perf_counter()
                if name == "cv2.linemod":
                    found = lm.detect(img, DEFAULT_CAMERA, args.threshold, top_k=5)
                    ms = 1000 * lm.last_match_s[1]  # its match call alone (NMS and poses in Python excluded)
                else:
                    found = methods[name].detect(img, DEFAULT_CAMERA)
                    ms = 1000 * (time.perf_counter() - t)
                hit = bool(found) and box_iou(found[0].bbox, box) >= 0.5
                rot = tr = np.nan
                ok = False
                if hit:
                    rot, tr, add = pose_errors(*found[0].pose, T, pts, sym, centre)
                    ok = add <= 0.1 * part.diameter
                fp = sum(bool(getattr(d, "verified", False)) and box_iou(d.bbox, box) < 0.5 for d in found)
                rows[name].append((ms, hit and ok, hit, rot, 100 * tr / dist, fp))
            if audit is not None:
                audit.add(kind, img, T, box, rows["tmpl"][-1][1])
        for name, r in rows.items():
            a = np.array(r, float)
            hit = a[:, 2] > 0
            rot = np.median(a[hit, 3]) if hit.any() else np.nan
            tr = np.median(a[hit, 4]) if hit.any() else np.nan
            print(f"  {kind:<11}{name:<18}{np.median(a[:, 0]):>9.1f}{np.percentile(a[:, 0], 10):>8.1f}"
                  f"{a[:, 1].mean():>10.2f}{hit.mean():>9.2f}"
                  f"{rot:>9.2f}{tr:>9.2f}{int(a[:, 5].sum()):>6d}")
        if audit is not None:
            audit.report(kind)
    renderer.close()


def detect_setting(text):
    """``NAME=VALUE`` -> ``(NAME, VALUE)``: a DetectParams field and a Python literal (argparse type)."""
    import ast
    from dataclasses import fields

    name, _, value = text.partition("=")
    if name not in {f.name for f in fields(DetectParams)} or not value:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME a DetectParams field, got {text!r}")
    try:
        return name, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return name, value  # a bare word: a string


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, action="append")
    ap.add_argument("--images", type=int, default=30, help="per background kind")
    ap.add_argument("--threshold", type=float, default=80.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0,
                    help="threads for numba and OpenCV alike (0: their defaults); 1 times both per core")
    ap.add_argument("--breakdown", action="store_true",
                    help="also say, per image, where tmpl's recall@1 is lost (untimed extra passes)")
    ap.add_argument("--cache", type=Path, help="keep the trained tmpl databases in this folder")
    ap.add_argument("--no-linemod", action="store_true",
                    help="leave cv2.linemod out (its training takes minutes), e.g. for a --breakdown run")
    ap.add_argument("--chamfer-iter", type=int, help="tmpl's directional chamfer stage's iterations "
                    "(RefineParams.chamfer_iter; 0: no such stage; default: the library's)")
    ap.add_argument("--chamfer-retry", type=int, help="DetectParams.chamfer_retry (0: none; default: the library's)")
    ap.add_argument("--retry-lift", type=float, default=DetectParams().retry_lift, help="DetectParams.retry_lift")
    ap.add_argument("--set", action="append", type=detect_setting, metavar="NAME=VALUE",
                    help="a DetectParams field of \"tmpl\" (a Python literal, e.g. screen_top=32; repeatable); "
                         "\"tmpl defaults\" runs beside it")
    ap.add_argument("--depth-starts", type=lambda s: tuple(float(x) for x in s.split(",") if x.strip()),
                    help="DetectParams.depth_starts, comma-separated factors ('' : none; default: the library's)")
    ap.add_argument("--no-extra-starts", action="store_true",
                    help="finish each find from its screened pose alone (DetectParams.depth_starts () and "
                    "level0_start False)")
    args = ap.parse_args()
    try:  # a bad value: one argparse line before anything is trained or rendered
        DetectParams(**dict(args.set or ()))
    except (ValueError, TypeError) as e:
        ap.error(f"--set: {e}")
    if args.depth_starts is not None:
        try:
            DetectParams(depth_starts=args.depth_starts)
        except ValueError as e:
            ap.error(f"--depth-starts: {e}")
    if args.cache is not None and args.cache.exists() and not args.cache.is_dir():
        ap.error(f"--cache: {args.cache} is not a folder")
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
