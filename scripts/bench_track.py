#!/usr/bin/env python
"""End-to-end tracking speed: steps/s of `tmpl track` over a recording, time per stage, beside the
bare detection time of the same frames (every camera's whole image, no region search).

The two run interleaved in one process (track, then bare detection of the same frames, per round),
so that their ratio holds on a loaded machine; absolute numbers depend on the load.  Beside the wall
clock each prints the CPU time this process spent (``time.process_time``), which another process's
load stretches far less: on a shared machine that is the figure to compare across runs.  The
Tracker is the one ``tmpl track`` builds: with the part's near-symmetric twins from the recording's
model (their image tests are the 'twins' stage).  A line per round gives each camera's frames
searched in a region and on its whole image, with the mean detection time of each (a camera that
keeps falling back to its whole image shows there).  Each round also tracks with the fixed
cameras' joint measurement off (``TrackParams.joint``; ``--no-off`` leaves that out): its cost per
step is the 'joint' stage.  A line per run gives the steps/s after the start: from the first step at which
every camera searched a region or followed (a track's start searches whole images, 4-10 times a
region's cost: over 60 steps the start weighs 10-20 %), wall and CPU of the steps themselves.

``--follow`` adds a run per round with tracking by refinement (``TrackParams.follow``) the other
way from its default; with it on, the per-camera line gives each camera's followed frames with
their mean ms (the region's gradients, the refinement from the prediction and its verification)
beside the searched ones.

The detector is ``tmpl track``'s (:func:`tmpl.pipeline.tracking_detect_params`: verification on the
outline alone).  To compare with another source tree, run this script with that tree first on
``PYTHONPATH`` (it uses nothing newer than ``Tracker``'s ``detect_many`` and ``tracking_detect_params``;
``--follow`` needs a tree with ``TrackParams.follow``).

``--serial`` adds a run per round with the cameras one after another (``TrackParams.camera_threads``
1; by default a step's cameras run in threads at once): its estimates must be those of the
threaded run exactly (the line says whether they are), its wall-clock steps/s the figure the
threads gain on (the CPU steps/s of both count every thread).  With a tree whose Tracker times
each camera's detection itself (``TrackStep.searched``) the per-camera line reads those times.

``--baseline SRC`` interleaves another source tree (e.g. main's ``src``): before each round the
same benchmark runs one round of the default settings in a child process with SRC first on
``PYTHONPATH`` (its lines prefixed ``baseline``), then this tree's round, so that the two take
turns under the same load; the ratio of their CPU steps/s is the figure to compare.

Usage: python scripts/bench_track.py REC --db DB [--steps 60] [--rounds 2] [--follow] [--no-off] [--serial]
       [--baseline SRC]
  e.g. tmpl simulate cad/bracket.stl -o out/rec --steps 60 && tmpl train cad/bracket.stl
       python scripts/bench_track.py out/rec --db templates/bracket.h5
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from dataclasses import replace

import numba
import numpy as np

from tmpl.detect import Detector
from tmpl.pipeline import TrackParams, Tracker, near_symmetries, set_threads, track_recording, tracking_detect_params
from tmpl.recording import open_recording
from tmpl.workspace import load_workspace


def bare_detection(rec, detector, names, steps, top_k):
    """Wall and CPU seconds spent detecting every camera's whole image of `steps` (images read
    beforehand)."""
    wall = cpu = 0.0
    for k in range(steps):
        for n in names:
            img = rec.image(n, k)
            cam = rec.camera(n, k, img.shape)
            t0, c0 = time.perf_counter(), time.process_time()
            detector.detect(img, cam, top_k=top_k)
            wall += time.perf_counter() - t0
            cpu += time.process_time() - c0
    return wall, cpu


class _TimedDetect:
    """``detect_many`` for the Tracker that times each camera's detection (wall seconds, per step
    a list in the order of the step's requests: the order of the Tracker's ``regions``)."""

    def __init__(self, detector):
        self.detector, self.calls = detector, []

    def __call__(self, requests):
        out, spent = [], []
        for img, cam, kw in requests:
            t0 = time.perf_counter()
            out.append(self.detector.detect(img, cam, **kw))
            spent.append(time.perf_counter() - t0)
        self.calls.append(spent)
        return out


def per_camera(run, calls):
    """One line: each camera's frames searched in a region and on its whole image, and tracked by
    refinement (``TrackParams.follow``), and the mean detection ms of each kind.  `calls`: the
    :class:`_TimedDetect`'s, or None where the Tracker timed each camera (``run.searched``)."""
    seen = {}
    if calls is None:
        calls = [[s[n] for n in r if n in s] for r, s in zip(run.regions, run.searched)]
    for regions, spent, followed in zip(run.regions, calls, getattr(run, "followed", None) or [{}] * len(run.regions)):
        searched = [(n, r) for n, r in regions.items() if n not in followed]
        for (name, region), dt in zip(searched, spent):
            seen.setdefault(name, {"region": [], "whole": [], "followed": []})["whole" if region is None else "region"].append(dt)
        for name, dt in followed.items():
            seen.setdefault(name, {"region": [], "whole": [], "followed": []})["followed"].append(dt)
    return "; ".join(f"{n}: " + ", ".join(f"{len(v)} {kind}" + (f" {1000 * np.mean(v):.1f} ms" if v else "")
                                          for kind, v in kinds.items() if v or kind != "followed")
                    for n, kinds in seen.items())


def fused_error(run, rec, steps, name):
    """The fused estimate's median position error over the last half of the steps (a sanity check
    beside the speed: the runs must track alike; ``tmpl track --truth`` scores them properly)."""
    oid = rec.objects[name]
    e = [np.linalg.norm(est.fused.t - rec.truth(k, oid)[:3, 3]) for k, est in enumerate(run.estimates)
         if k >= steps // 2 and est.fused is not None]
    return f"fused position error, median over the last half: {1000 * np.median(e):.1f} mm" if e else "no fused estimate"


def same_estimates(a, b):
    """Whether two runs gave the same estimates (I, II and fused; poses and covariances) at every
    step, exactly."""
    def flat(run):
        out = []
        for e in run.estimates:
            for p in (e.base, e.hand, e.fused):
                out.append(None if p is None else np.concatenate([np.ravel(p.t), np.ravel(p.q), np.ravel(p.P_t), np.ravel(p.P_v)]))
        return out
    return all((x is None and y is None) or (x is not None and y is not None and np.array_equal(x, y))
               for x, y in zip(flat(a), flat(b))) and len(a.estimates) == len(b.estimates)


class _StepClock:
    """Wraps a Tracker's ``step`` to time each step (wall and this process's CPU seconds)."""

    def __init__(self, tracker):
        self.wall, self.cpu, self._step = [], [], tracker.step
        tracker.step = self

    def __call__(self, *args, **kwargs):
        t0, c0 = time.perf_counter(), time.process_time()
        out = self._step(*args, **kwargs)
        self.wall.append(time.perf_counter() - t0)
        self.cpu.append(time.process_time() - c0)
        return out


def after_start(run, clock):
    """One line: steps/s (wall, CPU) of the steps from the first at which every camera searched a
    region or followed (the start's whole-image searches left out; later ones counted), or None."""
    first = next((k for k, reg in enumerate(run.regions) if reg and all(v is not None for v in reg.values())), None)
    if first is None or first >= len(clock.wall):
        return None
    n = len(clock.wall) - first
    return (f"after the start (steps {first}-{len(clock.wall) - 1}): {n / sum(clock.wall[first:]):6.1f} steps/s, "
            f"CPU {n / sum(clock.cpu[first:]):6.1f} steps/s (the steps alone, reading overlapped; the start's "
            f"{first} step(s) {1000 * sum(clock.cpu[:first]):.0f} ms CPU)")


class _Head:
    """The first `n` steps of a recording."""

    def __init__(self, rec, n):
        self.rec, self.n = rec, n

    def __len__(self):
        return self.n

    def __getattr__(self, name):
        return getattr(self.rec, name)


def baseline_round(a, r):
    """One round of this benchmark's default run with the source tree ``a.baseline`` (a child
    process, its lines printed prefixed ``baseline``)."""
    import os
    import subprocess
    import sys

    cmd = [sys.executable, __file__, str(a.recording), "--steps", str(a.steps), "--rounds", "1", "--no-off", "--no-bare",
           "--threads", str(a.threads)] + [x for db in a.db for x in ("--db", str(db))]
    if a.workspace is not None:
        cmd += ["--workspace", str(a.workspace)]
    env = dict(os.environ, PYTHONPATH=str(a.baseline.resolve()))
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    for line in out.splitlines()[1:]:
        print(f"baseline {line.replace('round 0', f'round {r}')}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", type=Path)
    ap.add_argument("--db", type=Path, action="append", required=True)
    ap.add_argument("--workspace", type=Path)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=TrackParams().threads,
                    help="numba threads for detection (both runs); 0: numba's default")
    ap.add_argument("--follow", action="store_true", help="a run per round with tracking by refinement "
                    "(TrackParams.follow) the other way from its default")
    ap.add_argument("--no-off", action="store_true", help="leave out the joint-off run")
    ap.add_argument("--serial", action="store_true", help="a run per round with the cameras one after another "
                    "(TrackParams.camera_threads 1), its estimates compared with the threaded run's")
    ap.add_argument("--baseline", type=Path, help="another source tree: one round of its default settings "
                    "(a child process) before each of this tree's rounds")
    ap.add_argument("--no-bare", action="store_true", help="leave out the bare detection (the baseline's child)")
    a = ap.parse_args()
    set_threads(a.threads or None)
    ws = load_workspace(a.workspace or a.recording / "workspace.json")
    rec = open_recording(a.recording, ws)
    steps = min(a.steps, len(rec))
    detector = Detector(a.db, tracking_detect_params()).warm_up()
    params = TrackParams()
    runs = [("joint on", params)]
    if a.follow and hasattr(params, "follow"):
        runs.append((f"joint on, follow {'off' if params.follow else 'on'}", replace(params, follow=not params.follow)))
    if a.serial and getattr(params, "camera_threads", 1) > 1:
        runs.append(("joint on, cameras serial", replace(params, camera_threads=1)))
    if not a.no_off:
        runs.append(("joint off", replace(params, joint=False)))
    img = rec.image(ws.hand or ws.fixed[0], 0)
    print(f"{a.recording}: {len(ws.cameras)} cameras at {img.shape[1]}x{img.shape[0]}, {steps} steps, "
          f"{detector.n_templates} templates, detection on {numba.get_num_threads()} thread(s)")
    name = detector.parts[0].db.name
    twins = near_symmetries(rec, name, params.near_symmetry_tol) if name in rec.objects else None
    for r in range(a.rounds):
        if a.baseline is not None:
            baseline_round(a, r)
        first = None  # the default run's estimates, which the serial run's must equal
        for label, p in runs:  # interleaved
            own_timing = hasattr(p, "camera_threads")  # the Tracker times each camera (TrackStep.searched)
            timed = None if own_timing else _TimedDetect(detector)
            tracker = Tracker(detector, ws, p, near_symmetries=twins, detect_many=timed)
            if hasattr(tracker, "warm_up"):  # its kernels compiled (or loaded) before the clock, as tmpl track does
                tracker.warm_up()
            clock = _StepClock(tracker)
            c0 = time.process_time()
            run = track_recording(_Head(rec, steps), tracker)
            cpu = time.process_time() - c0
            total = sum(run.seconds.values())
            cropped = sum(1 for reg in run.regions for v in reg.values() if v is not None)
            print(f"round {r} {label}: track {steps / total:6.1f} steps/s, CPU {steps / cpu:6.1f} steps/s  (per step: "
                  f"read {1000 * run.seconds['read'] / steps:5.1f} ms, detect {1000 * run.seconds['detect'] / steps:6.1f} ms, "
                  f"estimate {1000 * run.seconds['estimate'] / steps:4.1f} ms, joint {1000 * run.seconds['joint'] / steps:4.1f} ms, "
                  f"twins {1000 * run.seconds['twins'] / steps:4.1f} ms; "
                  f"{cropped}/{steps * len(ws.cameras)} frames searched in a region)")
            print(f"         detection per camera: {per_camera(run, None if timed is None else timed.calls)}")
            line = after_start(run, clock)
            if line:
                print(f"         {line}")
            if first is None:
                first = run
            elif p.follow == params.follow and p.joint == params.joint:
                print(f"         estimates {'identical to' if same_estimates(first, run) else 'DIFFERENT from'} "
                      f"the first run's (every step, estimates I, II and fused)")
            if rec.has_truth and name in rec.objects:
                print(f"         {fused_error(run, rec, steps, name)}")
        if a.no_bare:
            continue
        bare, bare_cpu = bare_detection(rec, detector, list(ws.cameras), steps, params.candidates)
        print(f"         bare whole-image detection of the same frames: {1000 * bare / steps:6.1f} ms per step "
              f"= {steps / bare:6.1f} steps/s, CPU {steps / bare_cpu:6.1f} steps/s (detection only, images preloaded)")


if __name__ == "__main__":
    main()
