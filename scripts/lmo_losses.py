#!/usr/bin/env python
"""Where detection loses on real frames: per object of a BOP split, stage by stage against the truth.

For every target instance (visible fraction >= 0.1) of the chosen objects, in the first N images:

- ``cover``: the training view nearest to the truth (the rotation every template's coarse pose would
  have placed at the truth's centre pixel, as :func:`tmpl.pose.coarse_pose` computes it): its angle
  to the true rotation (deg) and its depth error (share of the true distance);
- ``oracle``: that template's LINE-2D score at the truth (the best over a few pixels of the true
  corner): below ``threshold - refine_margin`` the search cannot return it;
- ``found``: the best search result of the object near the truth (centre within 10 % of the
  part's projected size, rotation within 30 deg): its score and its rank among the object's finds
  after NMS (by significance, as detection ranks), and among all objects' finds;
- ``refined``: that find refined to the end (:func:`tmpl.refine.refine_pose`): its rotation and
  translation error, and whether verification passes;
- ``truth``: verification at the true pose itself: whether it passes and which check fails.

With ``--places``, the search at the true place (a second table): the coarse candidates (at the
coarsest level, after the per-position and total caps) whose centre lies near the truth, the best
rotation error among them and how many are within 15 deg; every template scored at level 0 around
its true corner: the winner's score and rotation error, the nearest template's score and how many
templates score above it there.

With ``--refine``, refinement from a right start (a third table): from the truth itself and from
the nearest template's coarse pose at the true centre, refined as the detector refines a find
(screening at the first of the refinement's levels with every ``screen_step``-th contour point,
then the remaining levels with all of them), scored as BOP19 scores a top estimate (AR_MSSD and
AR_MSPD of that one instance: the share of the thresholds its error passes); ``coarse`` is the
start itself.  ``--refine-levels`` / ``--refine-search-px`` / ``--finish-search-px`` set the
refinement compared (default the detector's).

``--dataset-params``: the detector's settings of ``tmpl detect --dataset``
(:class:`tmpl.dataset.run.DatasetDetectConfig`); by default a single image's
(:class:`tmpl.detect.DetectParams`).

Usage: python scripts/lmo_losses.py --db-dir /tmp/lmo/base --objects ape,can [--frames 20] [--every 1]
       [--oracle] [--places] [--refine] [--dataset-params] [--refine-levels 1,0 --refine-search-px 8]
       [--finish-search-px 4]
The databases are ``DB_DIR/NAME.h5`` (scripts/eval_lmo.py trains and caches them).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from tmpl.camera import Camera
from tmpl.dataset import metrics as M
from tmpl.dataset.bop import BopSplit
from tmpl.dataset.run import DatasetDetectConfig
from tmpl.detect import DetectParams, Detector, significance
from tmpl.frames import make_T, rotation_angle
from tmpl.images import read_image
from tmpl.match import MAX_SIMILARITY, ImagePyramid, coarse_candidates, nms, refine, search, similarity_bruteforce
from tmpl.pose import coarse_pose
from tmpl.refine import CameraView, refine_pose, verify

ROOT = Path(__file__).resolve().parent.parent
NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}


def rot_deg(Ra, Rb):
    return float(np.degrees(rotation_angle(Ra, Rb)))


def proper(R):
    U, _, Vt = np.linalg.svd(np.asarray(R, float))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def failing_checks(v, rp):
    out = []
    if v.confirmed < rp.min_confirmed:
        out.append("confirmed")
    if not v.significance >= rp.min_significance:
        out.append("signif")
    if v.coverage < rp.min_coverage:
        out.append("coverage")
    if v.confirmed - v.local < rp.min_margin:
        out.append("margin")
    if v.lift < rp.min_lift:
        out.append("lift")
    if rp.min_interior_lift > 0 and v.interior_lift < rp.min_interior_lift \
            and not v.interior_free_lift >= rp.min_interior_free_lift:
        out.append("interior")
    return "+".join(out) or "-"


def place_stage(part, pyr, params, cand, cam, u, v, errs, nearest, size):
    """The search at the true place (centre pixel (u, v)): see the module notes (``--places``).

    `cand` is the coarse candidates ``(t, x, y)`` of this part and image; `errs` (N,) every
    template's rotation error (deg) when placed at (u, v); `nearest` the nearest template."""
    T = params.match.T_at(len(part.levels) - 1)
    t, ax, ay = cand
    top = len(part.levels) - 1
    s_top = part.levels[top].shift
    cu = 2 ** top * (ax + (T - 1) / 2.0 - s_top[t, 0]) + part.offset_px[t, 0]
    cv = 2 ** top * (ay + (T - 1) / 2.0 - s_top[t, 1]) + part.offset_px[t, 1]
    near = np.hypot(cu - u, cv - v) < max(2.0 * T, 0.1 * size)
    cerr = errs[t[near]]
    allt = np.arange(len(part.db))
    win = 13  # +-6 level-0 pixels around each template's true corner
    sh = part.levels[0].shift
    x0 = np.round(u - part.offset_px[:, 0] + sh[:, 0] - win // 2).astype(np.int64)
    y0 = np.round(v - part.offset_px[:, 1] + sh[:, 1] - win // 2).astype(np.int64)
    sums, _, _ = refine(pyr, 0, part.levels[0], allt, x0, y0, win)
    s0 = np.where(sums >= 0, 100.0 * sums / (MAX_SIMILARITY * part.levels[0].n_features), np.nan)
    w = int(np.nanargmax(s0)) if np.isfinite(s0).any() else -1
    return dict(n_cand=len(t), c_near=int(near.sum()), c_best=float(cerr.min()) if len(cerr) else np.nan,
                c_good=int((cerr < 15).sum()), s_near=float(s0[nearest]),
                above_near=int(np.sum(s0 > s0[nearest])) if np.isfinite(s0[nearest]) else -1,
                s_win=float(s0[w]) if w >= 0 else np.nan, win_deg=float(errs[w]) if w >= 0 else np.nan)


def detector_refine(model, view, T, rp, screen_step, screen_iter, finish_search_px=0):
    """`T` refined as :meth:`tmpl.detect.Detector._refine` refines a find: screening at the first
    level (every `screen_step`-th contour point, `screen_iter` iterations), then the other levels
    (with the search `finish_search_px`, 0: the refinement's)."""
    first = replace(rp, levels=tuple(rp.levels[:1]), max_iter=screen_iter)
    T = refine_pose(model.thinned(screen_step), [view], T, first).T_base_obj
    if len(rp.levels) > 1:
        rest = replace(rp, levels=tuple(rp.levels[1:]), chamfer_iter=0, search_px=finish_search_px or rp.search_px)
        T = refine_pose(model, [view], T, rest).T_base_obj
    return T


def instance_recall(T, R_gt, t_gt, K, width, pts, syms, diameter):
    """(AR_MSSD, AR_MSPD) of one instance whose top estimate is `T`: the share of BOP19's
    thresholds its error passes."""
    e_s = M.mssd(T[:3, :3], T[:3, 3], R_gt, t_gt, pts, syms) / diameter
    e_p = M.mspd(T[:3, :3], T[:3, 3], R_gt, t_gt, K, pts, syms) * 640.0 / width
    return (float(np.mean([e_s < th for th in M.bop_thresholds(0.05, 0.51, 0.05)])),
            float(np.mean([e_p < th for th in M.bop_thresholds(5, 51, 5)])))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "lmo-dev")
    ap.add_argument("--db-dir", type=Path, required=True)
    ap.add_argument("--objects", default="ape,can")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--threshold", type=float, default=70.0)
    ap.add_argument("--oracle", action="store_true", help="also score the nearest template at the truth "
                                                          "(slow: brute-force similarity)")
    ap.add_argument("--every", type=int, default=1, help="every N-th of the first --frames images")
    ap.add_argument("--places", action="store_true", help="the search at the true place (see the notes)")
    ap.add_argument("--refine", action="store_true", help="refinement from the truth and from the nearest "
                                                          "template at the true place (see the notes)")
    ap.add_argument("--dataset-params", action="store_true", help="the detector's settings of tmpl detect --dataset")
    ap.add_argument("--refine-levels", help="--refine: these pyramid levels (comma-separated; default the detector's)")
    ap.add_argument("--refine-search-px", type=int, help="--refine: this search (default the detector's)")
    ap.add_argument("--finish-search-px", type=int, help="--refine: this search after screening (default: "
                                                         "the refinement's, as the detector)")
    a = ap.parse_args()
    split = BopSplit(a.data, "test")
    objects = a.objects.split(",")
    ids = {n: o for o, n in NAMES.items()}
    params = (DatasetDetectConfig().detect_params(threshold=a.threshold) if a.dataset_params
              else DetectParams(threshold=a.threshold))
    det = Detector([a.db_dir / f"{n}.h5" for n in objects], params)
    rp = params.refinement
    rp_cmp = replace(rp, levels=tuple(int(x) for x in a.refine_levels.split(",")) if a.refine_levels else rp.levels,
                     search_px=a.refine_search_px or rp.search_px)
    finish = a.finish_search_px or 0
    models_info = split.models_info()
    syms = {n: M.symmetry_transforms(models_info[ids[n]]) for n in objects}
    images = list(dict.fromkeys((t.scene_id, t.im_id) for t in split.targets()))[: a.frames][:: a.every]
    rows = {n: [] for n in objects}
    for scene_id, im_id in images:
        img = read_image(split.image_path(scene_id, im_id))
        cam = Camera.from_K(split.scene_camera(scene_id)[im_id].K, img.shape[1], img.shape[0])
        gts = split.scene_gt(scene_id)[im_id]
        infos = split.scene_gt_info(scene_id)[im_id]
        view = CameraView.from_image(img, cam)
        # Every object's search, for the rank among all objects.
        finds, cand_of = [], {}
        for pi, part in enumerate(det.parts):
            pyr = ImagePyramid(img, len(part.levels), part.feature_params, params.match)
            t, score, x, y = search(pyr, part.levels, a.threshold - params.refine_margin, params.coarse_margin,
                                    params.match)
            if a.places:  # the coarse candidates that search refined
                cand_of[pi] = coarse_candidates(pyr, part.levels, max(0.0, a.threshold - params.refine_margin
                                                                   - params.coarse_margin), params.match)[:3]
            z = significance(score, part.hist[t], part.n_eff[t], pyr.background)
            finds.append((pi, t, score, z, x, y, pyr))
        all_boxes = np.concatenate([np.column_stack([f[4], f[5], det.parts[f[0]].db.bbox[f[1], 2:]]) for f in finds])
        all_z = np.concatenate([f[3] for f in finds])
        all_part = np.concatenate([np.full(len(f[1]), f[0]) for f in finds])
        all_keep = nms(all_boxes, all_z, params.nms_iou, 200)
        for pi, t, score, z, x, y, pyr in finds:
            part = det.parts[pi]
            db = part.db
            name = objects[pi]
            for g, info in zip(gts, infos):
                if g.obj_id != ids[name] or info.visib_fract < 0.1:
                    continue
                R, tr = proper(g.R_cam_obj), g.t_cam_obj
                T = make_T(R, tr)
                c = R @ db.model_centre + tr
                u, v = cam.project(c[None])[0] if hasattr(cam, "project") else (
                    cam.fx * c[0] / c[2] + cam.cx, cam.fy * c[1] / c[2] + cam.cy)
                # Coverage: every template's coarse pose at the true centre pixel.
                errs = np.array([rot_deg(coarse_pose(db.R_cam_obj[i], db.model_centre, db.distance_m[i], u, v, cam,
                                                     db.camera)[0], R) for i in range(len(db))])
                near_rot = errs <= errs.min() + 1e-6
                dist_sc = db.distance_m * 0.5 * (cam.fx + cam.fy) / (0.5 * (db.camera.fx + db.camera.fy))
                depth_err = np.abs(dist_sc - np.linalg.norm(c)) / np.linalg.norm(c)
                best_i = int(np.flatnonzero(near_rot)[np.argmin(depth_err[near_rot])])
                oracle = float("nan")
                if a.oracle:
                    cx0 = u - part.offset_px[best_i, 0]
                    cy0 = v - part.offset_px[best_i, 1]
                    T0 = params.match.T_at(0)
                    oracle = max(similarity_bruteforce(img, db.features[0][best_i], int(round(cx0)) + dx,
                                                       int(round(cy0)) + dy, T0, part.feature_params)
                                 for dx in range(-2, 3) for dy in range(-2, 3))
                # Search finds near the truth.
                size = float(np.hypot(*info.bbox_obj[2:]))
                cu = x + part.offset_px[t, 0]
                cv = y + part.offset_px[t, 1]
                near = np.hypot(cu - u, cv - v) < 0.1 * size
                rots = np.array([rot_deg(coarse_pose(db.R_cam_obj[i], db.model_centre, db.distance_m[i], cu[j], cv[j],
                                                     cam, db.camera)[0], R) if near[j] else 999.0
                                 for j, i in enumerate(t)])
                good = np.flatnonzero(near & (rots < 30))
                rec = dict(frame=im_id, visib=info.visib_fract, dist=float(np.linalg.norm(c)), cover_deg=errs.min(),
                           cover_depth=float(depth_err[best_i]), oracle=oracle, n_good=len(good),
                           good_score=np.nan, rank_obj=-1, rank_all=-1, ref_deg=np.nan, ref_mm=np.nan,
                           ref_ok=False, truth_ok=False, truth_fail="")
                if a.places:
                    rec.update(place_stage(part, pyr, params, cand_of[pi], cam, u, v, errs, best_i,
                                           float(np.hypot(*info.bbox_obj[2:]))))
                if a.refine:
                    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
                    T_near = make_T(*coarse_pose(db.R_cam_obj[best_i], db.model_centre, db.distance_m[best_i], u, v,
                                                 cam, db.camera))
                    args = (R, tr, K, img.shape[1], db.model_vertices, syms[name], models_info[ids[name]].diameter)
                    rec["ar"] = {"coarse": instance_recall(T_near, *args)}
                    for key, T0 in (("truth", T), ("near", T_near)):
                        rec["ar"][key] = instance_recall(detector_refine(part.contour, view, T0, rp_cmp,
                                                                         params.screen_step, params.screen_iter,
                                                                         finish), *args)
                vt = verify(part.contour, view, T, rp)
                rec.update(truth_ok=vt.passed, truth_fail=failing_checks(vt, rp), truth_conf=vt.confirmed,
                           truth_local=vt.local)
                if len(good):
                    boxes = np.column_stack([x, y, db.bbox[t, 2:]])
                    keep = list(nms(boxes, z, params.nms_iou, 500))
                    # rank: the first kept find within the "good" set, or the one that suppressed it
                    gbest = good[np.argmax(z[good])]
                    rec["good_score"] = float(score[gbest])
                    ranks = [r for r, k in enumerate(keep) if k in set(good)]
                    rec["rank_obj"] = ranks[0] if ranks else -2
                    off = sum(len(f[1]) for f in finds if f[0] < pi)
                    ranks_all = [r for r, k in enumerate(all_keep) if all_part[k] == pi and (k - off) in set(good)]
                    rec["rank_all"] = ranks_all[0] if ranks_all else -2
                    d = det._detection(part, int(t[gbest]), float(score[gbest]), float(z[gbest]), float(x[gbest]),
                                       float(y[gbest]), cam)
                    Tr = refine_pose(part.contour, [view], make_T(d.R_cam_obj, d.t_cam_obj), rp).T_base_obj
                    vr = verify(part.contour, view, Tr, rp)
                    rec.update(ref_deg=rot_deg(Tr[:3, :3], R), ref_mm=1000 * float(np.linalg.norm(Tr[:3, 3] - tr)),
                               ref_ok=vr.passed, ref_fail=failing_checks(vr, rp), coarse_deg=rot_deg(d.R_cam_obj, R),
                               coarse_mm=1000 * float(np.linalg.norm(d.t_cam_obj - tr)))
                rows[name].append(rec)
    reach = max(params.refine_top, params.screen_top or 0)  # the places the detector screens
    for name, rs in rows.items():
        print(f"\n== {name}: {len(rs)} instances")
        print(f"{'frame':>5} {'visib':>5} {'dist':>5} {'cov_deg':>7} {'cov_dz':>6} {'oracle':>6} {'n_good':>6} "
              f"{'score':>5} {'r_obj':>5} {'r_all':>5} {'c_deg':>6} {'c_mm':>6} {'r_deg':>6} {'r_mm':>6} "
              f"{'r_ok':>4} {'r_fail':>18} {'t_ok':>4} {'t_conf':>6} {'t_loc':>5} {'t_fail':>18}")
        for r in rs:
            print(f"{r['frame']:>5} {r['visib']:>5.2f} {r['dist']:>5.2f} {r['cover_deg']:>7.1f} {r['cover_depth']:>6.2f} "
                  f"{r['oracle']:>6.1f} {r['n_good']:>6} {r['good_score']:>5.1f} {r['rank_obj']:>5} {r['rank_all']:>5} "
                  f"{r.get('coarse_deg', np.nan):>6.1f} {r.get('coarse_mm', np.nan):>6.0f} {r['ref_deg']:>6.1f} "
                  f"{r['ref_mm']:>6.0f} {int(r['ref_ok']):>4} {r.get('ref_fail', ''):>18} {int(r['truth_ok']):>4} "
                  f"{r['truth_conf']:>6.2f} {r['truth_local']:>5.2f} {r['truth_fail']:>18}")
        if a.places:
            print(f"\n   {name}: the search at the true place")
            print(f"{'frame':>5} {'n_cand':>6} {'c_near':>6} {'c_best':>6} {'c_good':>6} {'s_near':>6} {'above':>5} "
                  f"{'s_win':>5} {'win_deg':>7}")
            for r in rs:
                print(f"{r['frame']:>5} {r['n_cand']:>6} {r['c_near']:>6} {r['c_best']:>6.1f} {r['c_good']:>6} "
                      f"{r['s_near']:>6.1f} {r['above_near']:>5} {r['s_win']:>5.1f} {r['win_deg']:>7.1f}")
            print(f"places {name}: a coarse candidate near the truth {np.mean([r['c_near'] > 0 for r in rs]):.2f}, "
                  f"one within 15 deg {np.mean([r['c_good'] > 0 for r in rs]):.2f}; the template winning at the true "
                  f"place within 15 deg {np.mean([r['win_deg'] < 15 for r in rs]):.2f}; nearest template's score there "
                  f"median {np.nanmedian([r['s_near'] for r in rs]):.1f} (winner's {np.nanmedian([r['s_win'] for r in rs]):.1f})")
        if a.refine:
            print(f"\n   {name}: refinement (levels {rp_cmp.levels}, search +-{rp_cmp.search_px} px, after screening "
                  f"+-{finish or rp_cmp.search_px} px) from a right start, "
                  f"BOP19 recall of that instance (AR_MSSD / AR_MSPD)")
            print(f"{'frame':>5} {'coarse':>11} {'from truth':>11} {'from near':>11}")
            for r in rs:
                print(f"{r['frame']:>5} " + " ".join(f"{r['ar'][k][0]:>5.2f}/{r['ar'][k][1]:<5.2f}"
                                                     for k in ("coarse", "truth", "near")))
            print(f"refine {name}: " + "; ".join(f"{k} {np.mean([r['ar'][k][0] for r in rs]):.3f} / "
                                                 f"{np.mean([r['ar'][k][1] for r in rs]):.3f}"
                                                 for k in ("coarse", "truth", "near")))
        n = len(rs)
        f = lambda k: np.mean([bool(k(r)) for r in rs]) if n else np.nan
        print(f"summary {name}: median cover {np.median([r['cover_deg'] for r in rs]):.1f} deg; "
              f"some find near truth {f(lambda r: r['n_good'] > 0):.2f}; in top 8 of object {f(lambda r: 0 <= r['rank_obj'] < 8):.2f}, "
              f"among the {reach} screened {f(lambda r: 0 <= r['rank_obj'] < reach):.2f}; "
              f"top 1 {f(lambda r: r['rank_obj'] == 0):.2f}; refined within 5cm/15deg "
              f"{f(lambda r: r['ref_mm'] < 50 and r['ref_deg'] < 15):.2f}; refined verified {f(lambda r: r['ref_ok']):.2f}; "
              f"truth verifies {f(lambda r: r['truth_ok']):.2f}")


if __name__ == "__main__":
    main()
