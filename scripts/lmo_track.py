#!/usr/bin/env python
"""Real images: an eye-in-hand recording made from the LM-O frames, tracked, beside per-frame detection.

The LM-O development frames (../shared/data/lmo-dev, one handheld camera moving around a static
scene) become a recording with one eye-in-hand camera: one part's ground truth supplies the camera's
motion, as an arm's kinematics would (the base frame is the part's own, so the true ``T_base_obj``
is the identity), plus the arm's error (a first-order Gauss-Markov process, 1 mm / 1 mrad per step
innovation, as `tmpl simulate` adds).  Then ``tmpl track`` on it, and as the baseline the error of
the top-ranked detection of every frame (what the detector alone gives, no tracking).

With ``--dataset-params`` the detector (the tracker's and the per-frame baseline's) has the
settings of ``tmpl detect --dataset`` (:class:`tmpl.dataset.run.DatasetDetectConfig`: refined
finds failing verification kept, after the verified ones, and 8 templates per coarse position);
by default those of ``tmpl track`` (verified finds only).

With ``--start first`` the track starts as before session 11, from the first frame's most
significant find (``HypothesisParams.max_hypotheses`` 0); by default from the hypotheses tracked
side by side (:mod:`tmpl.pipeline.hypotheses`).  The step the first measurement went in at is
printed after the tracker's summary.

Usage: python scripts/lmo_track.py [--obj 8] [--data ../shared/data/lmo-dev] [--out out/lmo_track]
       [--dataset-params] [--db DB.h5] [--sigma-t 0.02,0.02,0.1] [--sigma-v 0.25] [--no-baseline]
       [--start hypotheses|first]
The database is cached in --out (delete it to retrain); ``--db`` takes one trained elsewhere (e.g.
scripts/eval_lmo.py's, same training settings), and the recording then names the part as that
database does.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from tmpl.camera import load_camera
from tmpl.dataset.run import DatasetDetectConfig
from tmpl.detect import DetectParams, Detector
from tmpl.frames import invert_T, make_T, rotation_angle
from tmpl.images import read_image
from tmpl.pipeline import TrackParams, track_command
from tmpl.pipeline.hypotheses import HypothesisParams
from tmpl.recording import RecordingWriter
from tmpl.sim.cell import isotropic_workspace
from tmpl.sim.cell3d import arm_errors, with_arm_error
from tmpl.templates import load_db
from tmpl.train import TrainConfig, train

ROOT = Path(__file__).resolve().parent.parent
NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}


def bop_T(R, t):
    """A BOP pose (row-major R, t in mm) in metres, R projected onto the nearest rotation (LM-O's
    truth is rounded: up to ~1e-2 off orthonormal)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, float).reshape(3, 3))
    return make_T(U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt, np.asarray(t, float) * 1e-3)


def make_recording(data, obj, out, rng, name=None, sigma_t=(0.02, 0.02, 0.1), sigma_v=0.25):
    scene = data / "test" / "000002"
    gt = json.loads((scene / "scene_gt.json").read_text())
    cam_json = json.loads((scene / "scene_camera.json").read_text())
    ids = sorted((int(k) for k in gt if any(it["obj_id"] == obj for it in gt[k])))
    ws = isotropic_workspace({"hand": None}, sigma_t, sigma_v, 0.001, 0.001,
                             load_camera(data / "camera.json").to_dict(), "LM-O eye-in-hand workspace")
    ws = with_arm_error(ws, 0.9)
    err = arm_errors(len(ids), ws.process_hand_t, ws.process_hand_v, 0.9, rng)
    name = name or f"obj_{obj:06d}"  # the database names the part by its file
    with RecordingWriter(out, {"hand": 1}, {name: 1}, ".png") as w:
        for k, im in enumerate(ids):
            T_cam_obj = next(bop_T(it["cam_R_m2c"], it["cam_t_m2c"]) for it in gt[str(im)] if it["obj_id"] == obj)
            T_base_hand_true = invert_T(T_cam_obj)              # base = the part's frame
            w.add_step(0.5 * k)
            K = np.asarray(cam_json[str(im)]["cam_K"], float).reshape(3, 3)
            w.add_image("hand", k, read_image(scene / "rgb" / f"{im:06d}.png"), K,
                        invert_T(T_base_hand_true @ err[k]), truth=[(1, T_cam_obj)])
        w.write_file("workspace.json", json.dumps(ws.to_dict(), indent=1) + "\n")
        w.close()
    return ids


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--obj", type=int, default=8, choices=sorted(NAMES))
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "lmo-dev")
    ap.add_argument("--out", type=Path, default=Path("out/lmo_track"))
    ap.add_argument("--dataset-params", action="store_true",
                    help="detect with tmpl detect --dataset's settings (unverified refined finds kept)")
    ap.add_argument("--db", type=Path, help="the part's database (default: trained into and cached in --out)")
    ap.add_argument("--sigma-t", default="0.02,0.02,0.1",
                    help="the hand camera's measurement sigmas along its x, y, z (m at 1 m) in the workspace")
    ap.add_argument("--sigma-v", type=float, default=0.25, help="... and of its rotation (rad at 1 m)")
    ap.add_argument("--no-baseline", action="store_true", help="track only (no per-frame detection baseline)")
    ap.add_argument("--start", choices=("hypotheses", "first"), default="hypotheses",
                    help="the track's start: hypotheses side by side (default), or the first frame's best find")
    a = ap.parse_args()
    dp = DatasetDetectConfig().detect_params() if a.dataset_params else DetectParams()
    name = NAMES[a.obj]
    rec = a.out / f"rec_{name}"
    db = a.db or a.out / f"{name}.h5"
    make_recording(a.data, a.obj, rec, np.random.default_rng(0), load_db(a.db).name if a.db else None,
                   [float(v) for v in a.sigma_t.split(",")], a.sigma_v)
    if not db.exists():
        cfg = TrainConfig(distances=tuple(np.geomspace(0.5, 1.35, 6).round(3)), camera=load_camera(a.data / "camera.json"))
        train(a.data / "models" / f"obj_{a.obj:06d}.ply", cfg, db)
    params = TrackParams()
    if a.start == "first":
        params = replace(params, hypotheses=HypothesisParams(max_hypotheses=0))
    res = track_command(rec, [db], output=a.out / f"est_{name}.jsonl", truth=True, detect_params=dp, params=params)
    print(res.summary)
    first = next((s.k for s in res.run.steps if s.detections), None)
    print(f"start ({a.start}): the first measurement went in at step {first}")
    if a.no_baseline:
        return
    # Baseline: the top-ranked detection of each frame on its own, and how often the right pose is
    # among the candidates the tracker chooses from at all (the ceiling of any choice among them).
    from tmpl.recording import open_recording

    r = open_recording(rec)
    det = Detector([db], dp).warm_up()
    top, any_right, n_det, half, early = [], 0, 0, [], 0
    window = params.hypotheses.max_steps  # the frames the start's hypotheses may be seeded and chosen in
    for k in range(len(r)):
        img = r.image("hand", k)
        T = r.truth_cam("hand", k, 1)
        ds = det.detect(img, r.camera("hand", k, img.shape), top_k=5)
        errs = [(np.linalg.norm(d.pose[1] - T[:3, 3]), rotation_angle(d.pose[0], T[:3, :3])) for d in ds]
        n_det += bool(ds)
        right = any(e[0] < 0.05 and e[1] < np.deg2rad(15) for e in errs)
        any_right += right
        early += right and k < window
        if errs:
            top.append(errs[0])
            if k >= len(r) // 2:  # the steps the tracker's summary covers
                half.append(errs[0])
    e = np.array(top).reshape(-1, 2)
    kind = "refined, verified or not" if a.dataset_params else "refined, verified"
    print(f"per-frame top-ranked detection ({kind}): {n_det} of {len(r)} frames have one; over those, "
          f"median {1000 * np.median(e[:, 0]):.1f} mm, {np.rad2deg(np.median(e[:, 1])):.2f} deg; within 5 cm and "
          f"15 deg in {np.mean((e[:, 0] < 0.05) & (e[:, 1] < np.deg2rad(15))) * n_det / len(r):.0%} of all frames; "
          f"the right pose is among the top 5 in {any_right} of {len(r)} frames ({early} of the first {window})")
    h = np.array(half).reshape(-1, 2)
    print(f"  the same over the last half (steps {len(r) // 2}-{len(r) - 1}, as the tracker's summary): {len(h)} frames "
          f"with one, median {1000 * np.median(h[:, 0]):.1f} mm, {np.rad2deg(np.median(h[:, 1])):.2f} deg")


if __name__ == "__main__":
    main()
