#!/usr/bin/env python
"""Microseconds per estimator step with 3 cameras (target <= 200 us per estimator step).

Also printed: the whole step of the cell, both estimators and their fusion.

A simulated approach (eye-in-hand + two fixed cameras, all detecting every step) is run through
estimator I (2 fixed cameras stacked), estimator II (the eye-in-hand camera) and the fusion.  As a
side-by-side baseline, filterpy's KalmanFilter runs the position part of estimator I (predict +
stacked update of the same measurements) in the same run.

Usage: python scripts/bench_estimation.py [--steps 2000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tmpl.estimation.estimators import BaseEstimator, HandEstimator
from tmpl.estimation.fusion import fuse, to_base
from tmpl.sim.cell import default_workspace, simulate_approach


def best_of(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    ws = default_workspace()
    sim = simulate_approach(ws, args.steps, np.random.default_rng(0))
    steps = sim.steps
    n = len(steps)

    def run_base():
        e = BaseEstimator(ws)
        for s in steps:
            e.step(s)

    def run_hand():
        e = HandEstimator(ws)
        for s in steps:
            e.step(s)

    def run_all():
        b, h = BaseEstimator(ws), HandEstimator(ws)
        for s in steps:
            fuse(b.step(s), to_base(h.step(s), s.T_base_hand))

    def run_filterpy():
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=3, dim_z=6)
        kf.x, kf.P, kf.Q = np.zeros(3), np.eye(3), np.eye(3) * 1e-6
        H, R = np.tile(np.eye(3), (2, 1)), np.eye(6) * 1e-4
        for s in steps:
            z = np.concatenate([d.t_cam_obj for d in s.detections if d.camera != "hand"])
            kf.predict()
            kf.update(z, R=R, H=H)

    run_all()  # warm up
    print(f"{n} steps, 3 cameras (hand + 2 fixed), best of {args.repeat}")
    rows = [("estimator I (2 fixed cameras)", run_base), ("estimator II (eye-in-hand)", run_hand),
            ("I + II + fusion", run_all), ("baseline: filterpy KF, position of I", run_filterpy)]
    for label, fn in rows:
        print(f"{label:<40}{1e6 * best_of(fn, args.repeat) / n:>8.1f} us/step")


if __name__ == "__main__":
    main()
