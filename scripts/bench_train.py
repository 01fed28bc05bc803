#!/usr/bin/env python
"""Training throughput beside the bare pyrender render rate of the same views, in one run.

For each model: (1) render every view `tmpl train` would render and nothing else; (2) run the full
training (render + features at every pyramid level + HDF5 write).  Both use the same worker count
(default: all cores) and include worker start-up.  Target: (2) costs at most 25% more than (1).

Usage: python scripts/bench_train.py [MODEL ...] [--workers N] [--level 2]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from tmpl.train import TrainConfig, default_workers, render_rate, train

ROOT = Path(__file__).resolve().parent.parent


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="*", type=Path)
    ap.add_argument("--workers", type=int, default=default_workers())
    ap.add_argument("--level", type=int, default=2)
    ap.add_argument("--units", default="mm")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each, interleaved; the best counts")
    args = ap.parse_args()
    models = args.models or [ROOT / "cad" / "bracket.stl", ROOT / "cad" / "flange.stl"]
    tless = ROOT.parent / "shared" / "data" / "cad" / "tless_obj_02.stl"
    if not args.models and tless.exists():
        models.append(tless)
    cfg = TrainConfig(level=args.level, units=args.units)
    print(f"workers: {args.workers}; icosphere level {args.level}, default distances and in-plane rotations; "
          f"best of {args.repeat} interleaved runs each")
    print(f"{'model':<18}{'views':>7}{'render only':>14}{'train':>12}{'overhead':>10}")
    for m in models:
        t_render, t_train = [], []
        for _ in range(args.repeat):
            n, t = render_rate(m, cfg, workers=args.workers)
            t_render.append(t)
            with tempfile.TemporaryDirectory() as tmp:
                res = train(m, cfg, Path(tmp) / "db.h5", workers=args.workers)
            t_train.append(res.seconds)
        tr, tt = min(t_render), min(t_train)
        print(f"{m.stem:<18}{n:>7}{n / tr:>10.1f} v/s{len(res.db) / tt:>8.1f} t/s{100 * (tt / tr - 1):>9.1f}%")


if __name__ == "__main__":
    main()
