#!/usr/bin/env python
"""Where the truth's place ranks among the coarse search's places, by each candidate screening score.

On ``scripts/bench_detect.py``'s scenes (the same seed draws the same scenes: a part planted between
the template poses over synthetic clutter and over the LM-O photographs), each image's places after
NMS (the best ``--reach``, each with its ``refine_alternatives`` finds, as ``Detector.detect`` forms
them) are scored by:

- ``significance``: the coarse search's own order (what screens today's 8);
- ``screen share`` / ``screen lift``: today's screening (every other contour point refined at the
  first level, ``screen_iter`` iterations; the confirmed share of the whole contour, or its lift
  over verification's local chance model: ``DetectParams.screen_rank``);
- ``coarse share`` / ``coarse lift``: the same at the coarse pose, unrefined (no refinement at all);
- ``dilated lift``: at the coarse pose, the contour's share confirmed by thin edges within 3 pixels
  (not 1), lifted over the same contour shifted by 7 pixels (the tolerance a coarse pose needs);
- ``one iteration``: one iteration at the first level on every 4th contour point, then the share.

A place's score is its best find's.  The truth's place is the best-ranked one holding a find that
overlaps the truth's box (IoU >= 0.5) with a coarse rotation within ``--max-rot`` degrees of the
truth's.  Printed per part and background: each score's rank of the truth's place on every image
('-': no such place among the reach), how many images rank it within 4 / 8 / 16, and the CPU time
per find of the score (under whatever load the machine has).

Usage: python scripts/screen_ranks.py --cache DIR [--model M ...] [--seed 0] [--images 12] [--reach 32]
       [--threshold 80] [--max-rot 20]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_detect as bd  # noqa: E402  (the benchmark's scenes and pose errors)

from tmpl.cad import load_part  # noqa: E402
from tmpl.camera import DEFAULT_CAMERA  # noqa: E402
from tmpl.detect import DetectParams, Detector, box_iou  # noqa: E402
from tmpl.features import spread  # noqa: E402
from tmpl.frames import make_T  # noqa: E402
from tmpl.refine import (CameraView, GradientPyramid, _contour_hits, _local_share, _projected_contour,  # noqa: E402
                         confirmed_share, lift_over_chance, refine_pose)
from tmpl.render import Renderer  # noqa: E402
from tmpl.templates import load_db  # noqa: E402

SCORES = ("significance", "screen share", "screen lift", "coarse share", "coarse lift", "dilated lift",
          "one iteration")


class _Places(Detector):
    """A detector whose refinement stage records the places it is given and refines nothing."""

    def _refine(self, groups, parts, pyramids, camera):
        self.seen = (groups, parts, pyramids)
        return []


def _near(view, min_magnitude, r):
    """Thin-edge orientation bits within `r` pixels (r = 1: verification's own map), made once per
    view (an image's cost, not a find's)."""
    cache = view.__dict__.setdefault("_near_r", {})
    if (min_magnitude, r) not in cache:
        cache[min_magnitude, r] = _dilated(view.grads.edge_orientations(min_magnitude), r)
    return cache[min_magnitude, r]


def _dilated(near, r):
    if r <= 1:
        return near
    s = spread(np.ascontiguousarray(near), 2 * r - 1)  # 3x3 already: (2r-1) more makes (2r+1)
    out = np.zeros_like(s)
    out[r - 1:, r - 1:] = s[:s.shape[0] - r + 1, :s.shape[1] - r + 1]
    return out


def _lift(near, model, view, T, rp, shift):
    u, v, nu, nv = _projected_contour(model, view, T)
    if len(u) == 0:
        return -1.0
    hits = np.empty(len(u), np.bool_)
    share = float(_contour_hits(near, u, v, nu, nv, 1.0, 0.0, float(u.mean()), float(v.mean()), hits))
    return lift_over_chance(share, _local_share(near, u, v, nu, nv, replace(rp, perturb_px=shift)))


def find_scores(part, view, d, params):
    """Each score of one find (dict) and its CPU seconds (dict)."""
    rp = params.refinement
    first = replace(rp, levels=tuple(rp.levels[:1]), max_iter=params.screen_iter)
    T0 = make_T(d.R_cam_obj, d.t_cam_obj)
    sc, tt = {"significance": d.significance}, {}

    def timed(name, f):
        view.__dict__.pop("_projected", None)  # each score projects its own poses (no shared cache)
        t = time.process_time()
        sc[name] = f()
        tt[name] = time.process_time() - t

    def screen(lift):
        T = refine_pose(part.contour.thinned(params.screen_step), [view], T0, first).T_base_obj
        return confirmed_share(part.contour, view, T, rp, lift=lift)

    timed("screen share", lambda: screen(False))
    timed("screen lift", lambda: screen(True))
    timed("coarse share", lambda: confirmed_share(part.contour, view, T0, rp))
    timed("coarse lift", lambda: confirmed_share(part.contour, view, T0, rp, lift=True))
    near3 = _near(view, rp.min_magnitude, 3)  # per image
    timed("dilated lift", lambda: _lift(near3, part.contour.thinned(2), view, T0, rp, 7.0))
    one = replace(rp, levels=tuple(rp.levels[:1]), max_iter=1)

    def one_iteration():
        T = refine_pose(part.contour.thinned(4), [view], T0, one).T_base_obj
        return confirmed_share(part.contour.thinned(2), view, T, rp)

    timed("one iteration", one_iteration)
    return sc, tt


def truth_ranks(model, args):
    """Per background kind: a list per image of {score: rank of the truth's place or None}, and the
    CPU seconds per find of each score."""
    db = load_db(args.cache / f"{Path(model).stem}.h5")
    part = load_part(model)
    pts = np.asarray(part.mesh.vertices)
    sym, centre = bd.symmetries(pts, part.diameter)
    params = DetectParams(threshold=args.threshold, screen_top=args.reach)
    det = _Places([db], params)
    renderer = Renderer(part.mesh)
    rng = np.random.default_rng(args.seed)
    out, times = {}, {s: [] for s in SCORES[1:]}
    for kind in ("synthetic", "real"):
        out[kind] = []
        for bg in bd.backgrounds(kind, rng, args.images):
            T = bd.between_pose(db, rng, off_axis=0.15)
            img, mask = bd.plant(renderer, T, DEFAULT_CAMERA, bg, rng, noise=3.0)
            box = bd.mask_bbox(mask)
            det.seen = ([], [], {})
            det.detect(img, DEFAULT_CAMERA)
            groups, parts, pyramids = det.seen
            ranks = dict.fromkeys(SCORES)
            if groups:
                p = parts[0]
                view = CameraView(GradientPyramid.from_matcher(pyramids[p.feature_params, len(p.levels)],
                                                               p.feature_params), DEFAULT_CAMERA)
                # the image's own maps made before any find is timed (the first would pay for them)
                view.grads.edge_orientations(params.refinement.min_magnitude)
                view.grads.level(max(params.refinement.levels))
                _near(view, params.refinement.min_magnitude, 3)
                best = {s: np.full(len(groups), -np.inf) for s in SCORES}
                true = set()
                for g, group in enumerate(groups):
                    for d in group:
                        sc, tt = find_scores(p, view, d, params)
                        for s in SCORES:
                            best[s][g] = max(best[s][g], sc[s])
                        for s, v in tt.items():
                            times[s].append(v)
                        rot = bd.pose_errors(d.R_cam_obj, d.t_cam_obj, T, pts, sym, centre)[0]
                        if box_iou(d.bbox, box) >= 0.5 and rot <= args.max_rot:
                            true.add(g)
                    best["significance"][g] = -g  # the places come in significance order
                if true:
                    for s in SCORES:
                        order = list(np.argsort(-best[s], kind="stable"))
                        ranks[s] = 1 + min(order.index(g) for g in true)
            out[kind].append(ranks)
    renderer.close()
    return out, {s: float(np.median(v)) if v else float("nan") for s, v in times.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, action="append")
    ap.add_argument("--cache", type=Path, required=True, help="the trained databases (PART.h5), as bench_detect's")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--images", type=int, default=12, help="per background kind")
    ap.add_argument("--reach", type=int, default=32, help="places after NMS considered")
    ap.add_argument("--threshold", type=float, default=80.0)
    ap.add_argument("--max-rot", type=float, default=20.0, help="degrees: a find on the truth's box this close")
    args = ap.parse_args()
    models = args.model or [bd.ROOT / "cad" / "bracket.stl", bd.SHARED / "cad" / "tless_obj_05.stl"]
    for m in models:
        if not (args.cache / f"{Path(m).stem}.h5").exists():
            raise SystemExit(f"no database {args.cache / (Path(m).stem + '.h5')}: run scripts/bench_detect.py "
                             f"--cache {args.cache} first")
        ranks, times = truth_ranks(m, args)
        print(f"\n{Path(m).stem}, seed {args.seed}, {args.reach} places at most (rank of the truth's place)")
        for kind, rows in ranks.items():
            n = sum(r["significance"] is not None for r in rows)
            print(f"  {kind}: {n} of {len(rows)} images hold a place on the truth")
            for s in SCORES:
                a = [r[s] for r in rows if r[s] is not None]
                cost = f"{1e3 * times[s]:.3f} ms/find" if s in times else ""
                print(f"    {s:<14} within 4/8/16: {sum(x <= 4 for x in a):>2}/{sum(x <= 8 for x in a):>2}/"
                      f"{sum(x <= 16 for x in a):>2}  ranks {[r[s] or '-' for r in rows]}  {cost}")


if __name__ == "__main__":
    main()
