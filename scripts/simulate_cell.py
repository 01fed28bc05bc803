#!/usr/bin/env python
"""Write a simulated multi-camera run: workspace, measurements and truth files for `tmpl fuse`.

The eye-in-hand camera approaches the part from 1.0 m to 0.3 m over --steps steps while two fixed
cameras (~1.2 m away) watch it; every camera measures T_cam_obj with 0.01 m / 0.01 rad noise at 1 m,
growing linearly with distance (Table I of the paper, as we read it), optionally with outliers
(wrong templates) and dropouts.

Usage: python scripts/simulate_cell.py [--out out/sim] [--steps 200] [--outliers 0.05] [--dropouts 0.1]
Then:  tmpl fuse out/sim/measurements.jsonl --workspace out/sim/workspace.json -o out/sim/estimates.jsonl \\
           --truth out/sim/truth.json --plot out/sim/figures.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tmpl.formats import write_json_atomic, write_jsonl_atomic
from tmpl.sim.cell import default_workspace, simulate_approach, steps_to_records


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/sim"))
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--outliers", type=float, default=0.0)
    ap.add_argument("--dropouts", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ws = default_workspace()
    sim = simulate_approach(ws, args.steps, np.random.default_rng(args.seed), outlier_rate=args.outliers,
                            dropout_rate=args.dropouts)
    write_json_atomic(ws.to_dict(), args.out / "workspace.json")
    write_jsonl_atomic(steps_to_records(sim.steps), args.out / "measurements.jsonl")
    write_json_atomic(sim.truth[0].tolist(), args.out / "truth.json")
    print(f"wrote {args.out}/workspace.json, measurements.jsonl ({args.steps} steps), truth.json")


if __name__ == "__main__":
    main()
