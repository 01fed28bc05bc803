#!/usr/bin/env python
"""The filters' soak: estimators I, II and their fusion over a long hostile random run.

Every step is checked: estimates finite, unit quaternions, covariances exactly symmetric and positive
definite (tmpl.sim.stress.check_estimate).  Outliers (any rotation, positions off by up to 100 m,
depths from 1 um to 10 km, scores 0-100), dropouts, blind stretches of up to 2000 steps, an arm that
jumps and a part moved by hand.  Exit status 1 when any step fails the check.

Usage: python scripts/soak_filters.py [--steps 1000000] [--seed 0] [--outlier-rate 0.05] [--dropout-rate 0.3]
"""

from __future__ import annotations

import argparse
import sys
import time

from tmpl.sim.stress import soak


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--outlier-rate", type=float, default=0.05)
    ap.add_argument("--dropout-rate", type=float, default=0.3)
    args = ap.parse_args()
    t0 = time.perf_counter()

    def progress(n):
        print(f"  {n} steps, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    rep = soak(args.steps, args.seed, progress=progress if args.steps >= 100_000 else None,
               outlier_rate=args.outlier_rate, dropout_rate=args.dropout_rate)
    s = time.perf_counter() - t0
    print(f"{rep.n_steps} steps (seed {args.seed}) in {s:.0f} s ({1e6 * s / rep.n_steps:.0f} us/step): "
          f"{rep.n_detections} detections, {rep.n_rejected} rejected by the gate")
    print(f"largest std seen: position {rep.max_std_t_m:.3g} m, orientation {rep.max_std_v_rad:.3g} rad")
    print(f"steps failing the check: {rep.n_problem_steps}")
    for p in rep.problems:
        print("  " + p)
    return 0 if rep.ok else 1


if __name__ == "__main__":
    sys.exit(main())
