#!/usr/bin/env python
"""Scale-out on this machine: Ray beside local worker processes, interleaved in one run.

1. A catalogue (default: cad/bracket.stl, cad/flange.stl and a T-LESS part from ../shared/data/cad)
   trained with `train_catalogue` on local workers (one process pool per part, today's) and on a
   local Ray instance with as many CPUs; rounds alternate local, ray, local, ray...
2. Dataset detection: the bracket's own training views exported as a BOP split, every image
   detected in this process (numba's threads), on local workers and on Ray tasks.
3. A tracking step of three cameras: detection of the three frames one after another beside the
   three in parallel (local workers, Ray), against one camera's detection alone.
4. The per-part costs behind docs/scale-out.md: planning, rendering, features, the results'
   transfer (pickled bytes, Ray's object store), assembly and the HDF5 write.

Ray's start (``ray.init``) is a one-off per session and reported on its own line; the speed-ups are
given without it.  Every figure is wall time on a machine shared with other work: the ratios, taken
round by round, are what holds.

Usage: python scripts/bench_scaleout.py [--parts A.stl B.stl ...] [--level 1] [--rounds 2] [--images 24]
"""

from __future__ import annotations

import argparse
import pickle
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from tmpl.cluster import DetectorPool, LocalExecutor, RayExecutor, default_workers
from tmpl.train import TrainConfig, _assemble, _prepare, render_rate, train, train_catalogue

ROOT = Path(__file__).resolve().parents[1]


def default_parts():
    parts = [ROOT / "cad" / "bracket.stl", ROOT / "cad" / "flange.stl"]
    tless = ROOT.parent / "shared" / "data" / "cad" / "tless_obj_05.stl"
    return parts + ([tless] if tless.exists() else [])


def catalogue(ex, parts, cfg, out):
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    res = train_catalogue(parts, cfg, executor=ex, out_dir=out)
    assert all(o.status == "written" for o in res), [o.line() for o in res]
    return time.perf_counter() - t0, sum(o.n_templates for o in res)


def dataset_images(work, cfg, n_images):
    """The bracket's training views as a BOP split (the first `n_images` as targets)."""
    from tmpl.dataset.bop import BopSplit, Target, write_targets
    from tmpl.dataset.export import export_database

    db = train(ROOT / "cad" / "bracket.stl", cfg, work / "bracket.h5").path
    export_database(db, work / "ds", "train_tmpl", 1, ROOT / "cad" / "bracket.stl")
    step = max(1, 75 // n_images)
    targets = [Target(1, i, 1, 1) for i in range(0, step * n_images, step)]
    write_targets(targets, work / "ds" / "targets.json")
    return db, BopSplit(work / "ds", "train_tmpl"), targets


def per_part_costs(part_path, cfg, ray_ex):
    """Seconds per part for each stage (one process), and the bytes that travel."""
    from tmpl.templates import save_db

    t0 = time.perf_counter()
    part, views, centre, distances, chunks = _prepare(part_path, cfg)
    plan_s = time.perf_counter() - t0
    n_views, render_s = render_rate(part_path, cfg, workers=1)
    res = train(part_path, cfg, workers=1)
    work_s = res.seconds
    from tmpl.train import _work, _setup_worker

    state = _setup_worker((part.mesh, cfg.camera, cfg.features, cfg.contour))
    results = [r for c in chunks for r in _work(state, c)]
    state.close()
    blob = pickle.dumps(results)
    ctx = pickle.dumps((part.mesh, cfg.camera, cfg.features, cfg.contour))
    t0 = time.perf_counter()
    ref = ray_ex._ray.put(results)
    ray_ex._ray.get(ref)
    xfer_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    db, _ = _assemble(part, cfg, views, distances, centre, results)
    assemble_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        save_db(db, Path(d) / "x.h5")
        write_s = time.perf_counter() - t0
        db_bytes = (Path(d) / "x.h5").stat().st_size
    return dict(name=part_path.stem, views=n_views, templates=len(db), plan_s=plan_s, render_s=render_s,
                features_s=max(0.0, work_s - render_s), work_s=work_s, result_bytes=len(blob), context_bytes=len(ctx),
                xfer_s=xfer_s, assemble_s=assemble_s, write_s=write_s, db_bytes=db_bytes)


def track_step(frames, cams, detector, pools, rounds, repeats=10):
    """ms per step (median over rounds of the mean over `repeats`): each camera alone (the mean of
    the three: one detection), the three one after another, the three on each pool."""
    kw = {"top_k": 5}
    reqs = [(frames[n], cams[n], kw) for n in frames]
    out = {}
    for _ in range(rounds):
        for label, fn in [("one detection (mean of each camera alone)", None),
                          ("3 cameras, one after another", lambda: [detector.detect(i, c, **k) for i, c, k in reqs])] + \
                         [(f"3 cameras, {name}", (lambda p=p: p(reqs))) for name, p in pools.items()]:
            if fn is None:
                t = []
                for i, c, k in reqs:
                    t0 = time.perf_counter()
                    for _ in range(repeats):
                        detector.detect(i, c, **k)
                    t.append((time.perf_counter() - t0) / repeats)
                out.setdefault(label, []).append(float(np.mean(t)) * 1000)
                continue
            t0 = time.perf_counter()
            for _ in range(repeats):
                fn()
            out.setdefault(label, []).append((time.perf_counter() - t0) / repeats * 1000)
    return {k: float(np.median(v)) for k, v in out.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", type=Path, nargs="+", default=None)
    ap.add_argument("--level", type=int, default=1, help="icosphere level of the catalogue (default 1; tmpl's is 2)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--images", type=int, default=24)
    ap.add_argument("--workers", type=int, default=default_workers())
    ap.add_argument("--sections", default="1,2,3,4", help="which of the four to run (comma-separated)")
    a = ap.parse_args()
    parts = a.parts or default_parts()
    cfg = TrainConfig(level=a.level)
    work = Path(tempfile.mkdtemp(prefix="bench_scaleout-"))
    n = a.workers
    import os

    print(f"{n} workers; machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start "
          f"(shared: figures under contention)")
    t0 = time.perf_counter()
    ray_ex = RayExecutor(num_cpus=n)
    print(f"ray.init (local instance, {n} CPUs): {time.perf_counter() - t0:.1f} s, once per session")
    local_ex = LocalExecutor(n)
    try:
        todo = {int(x) for x in a.sections.split(",")}
        print(f"\n1. catalogue of {len(parts)} parts ({', '.join(p.stem for p in parts)}), icosphere level {a.level}")
        for r in range(a.rounds if 1 in todo else 0):
            tl, nt = catalogue(local_ex, parts, cfg, work / "local")
            tr, _ = catalogue(ray_ex, parts, cfg, work / "ray")
            print(f"  round {r}: local workers {tl:6.1f} s   ray {tr:6.1f} s   speed-up x{tl / tr:.2f}   "
                  f"({nt} templates, {nt / tr:.0f} templates/s on ray)")

        from tmpl.dataset.run import detect_dataset
        from tmpl.detect import Detector

        db, split, targets = dataset_images(work, TrainConfig(level=0), a.images)
        det = Detector([db])
        det_warm = Detector([db]).warm_up()
        ids = {det.parts[0].db.name: 1}
        print(f"\n2. dataset detection: {len(targets)} images 640x480, {det.n_templates} templates")
        for r in range(a.rounds if 2 in todo else 0):
            times = {}
            for label, kw in (("this process", dict(detect_fn=det_warm.detect)),
                              ("local workers", dict(detect_fn=det, executor=local_ex)),
                              ("ray", dict(detect_fn=det, executor=ray_ex))):
                t0 = time.perf_counter()
                detect_dataset(split, kw.pop("detect_fn"), ids, targets, **kw)
                times[label] = time.perf_counter() - t0
            base = times["local workers"]
            print("  round %d: " % r + "   ".join(f"{k} {v:5.1f} s ({len(targets) / v:4.1f} img/s)" for k, v in times.items())
                  + f"   ray vs local workers x{base / times['ray']:.2f}")

        print("\n3. one tracking step of 3 cameras (the dataset's first 3 images as the cameras' frames)")
        from tmpl.camera import Camera
        from tmpl.images import read_image

        frames, cams = {}, {}
        for i, t in enumerate(targets[:3]):
            img = read_image(split.image_path(t.scene_id, t.im_id))
            frames[f"cam{i}"], cams[f"cam{i}"] = img, Camera.from_K(split.scene_camera(1)[t.im_id].K, 640, 480)
        from tmpl.pipeline import set_threads

        set_threads(1)  # tmpl track's default: detection kernels on one thread
        pools = {"local workers": DetectorPool(LocalExecutor(min(3, n)), det), "ray": DetectorPool(ray_ex, det)}
        pools["local workers"](list(zip(frames.values(), cams.values(), [{}] * 3)))  # start and warm the workers
        pools["ray"](list(zip(frames.values(), cams.values(), [{}] * 3)))
        ms = track_step(frames, cams, det_warm, pools, a.rounds if 3 in todo else 0)
        one = ms.get("one detection (mean of each camera alone)", 1.0)
        for k, v in (ms.items() if 3 in todo else ()):
            print(f"  {k:<42} {v:7.1f} ms   = {v / one:4.2f} detections")
        pools["local workers"].executor.close()

        print("\n4. per part, one process (docs/scale-out.md)")
        for p in (parts if 4 in todo else ()):
            c = per_part_costs(p, cfg, ray_ex)
            print(f"  {c['name']:<14} {c['views']:5d} views {c['templates']:5d} templates: plan {c['plan_s']:5.2f} s, "
                  f"render {c['render_s']:6.2f} s, features+contours {c['features_s']:6.2f} s, results "
                  f"{c['result_bytes'] / 1e6:5.2f} MB (ray put+get {1000 * c['xfer_s']:5.1f} ms), mesh context "
                  f"{c['context_bytes'] / 1e6:5.2f} MB, assemble {1000 * c['assemble_s']:5.1f} ms, HDF5 write "
                  f"{1000 * c['write_s']:5.1f} ms ({c['db_bytes'] / 1e6:5.2f} MB)")
    finally:
        local_ex.close()
        ray_ex.close()
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
