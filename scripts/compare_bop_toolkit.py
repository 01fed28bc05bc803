#!/usr/bin/env python
"""tmpl evaluate beside bop_toolkit's own scripts on one results file: per-estimate errors and recalls.

Runs bop_toolkit's ``scripts/eval_calc_errors.py`` (MSSD, MSPD, ADD(-S)) and ``eval_calc_scores.py``
(every BOP19 threshold, ``visib_gt_min = -1``) on RESULTS, runs :func:`tmpl.dataset.evaluate.evaluate`
on it, and prints the largest differences: relative, per error value; absolute, per recall (overall
and per object).  VSD is not compared: bop_toolkit renders with its own renderer (vispy or C++).

bop_toolkit is not on PyPI and not a tmpl dependency: give a checkout (``git clone
https://github.com/thodan/bop_toolkit``) and a folder where its extra needs (``pip install --target
DIR imageio pypng``) lie.  The dataset is linked under a temporary BOP root by the name bop_toolkit
knows it by (``--name``, e.g. lmo), so RESULTS must be named ``METHOD_NAME-SPLIT.csv``.

Usage: python scripts/compare_bop_toolkit.py RESULTS.csv --bop-toolkit DIR [--deps DIR]
       [--data ../shared/data/lmo-dev] [--name lmo]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from tmpl.dataset.bop import BopSplit, read_results
from tmpl.dataset.evaluate import evaluate

ROOT = Path(__file__).resolve().parent.parent
KINDS = ("mssd", "mspd", "ad")


def run_bop(args, tmp, result):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(str(p) for p in (args.bop_toolkit, args.deps) if p),
               BOP_PATH=str(tmp / "datasets"), BOP_RESULTS_PATH=str(tmp / "results"), BOP_EVAL_PATH=str(tmp / "eval"))
    common = [f"--eval_path={tmp / 'eval'}", "--targets_filename=test_targets_bop19.json",
              f"--datasets_path={tmp / 'datasets'}"]
    recalls = {}
    for kind in KINDS:
        subprocess.run([sys.executable, str(args.bop_toolkit / "scripts" / "eval_calc_errors.py"), "--n_top=-1",
                        f"--error_type={kind}", f"--result_filenames={result.name}", f"--results_path={tmp / 'results'}",
                        "--max_sym_disc_step=0.01", "--skip_missing=1", "--num_workers=1"] + common,
                       env=env, check=True, capture_output=True)
        if kind == "ad":
            continue
        ths = np.arange(5, 51, 5) if kind == "mspd" else np.arange(0.05, 0.51, 0.05)
        err_dir = f"{result.stem}/error={kind}_ntop=-1"
        for th in ths:
            subprocess.run([sys.executable, str(args.bop_toolkit / "scripts" / "eval_calc_scores.py"),
                            f"--error_dir_paths={err_dir}", "--visib_gt_min=-1", f"--correct_th_{kind}={th}"] + common,
                           env=env, check=True, capture_output=True)
            f = tmp / "eval" / err_dir / f"scores_th={th:.3f}_min-visib=-1.000.json"
            recalls[(kind, float(th))] = json.loads(f.read_text())
    return recalls


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("--bop-toolkit", type=Path, required=True)
    ap.add_argument("--deps", type=Path, default=None)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "lmo-dev")
    ap.add_argument("--name", default="lmo")
    args = ap.parse_args()
    split = BopSplit(args.data, "test")
    ests = read_results(args.results)
    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        (tmp / "datasets").mkdir()
        (tmp / "results").mkdir()
        os.symlink(args.data.resolve(), tmp / "datasets" / args.name)
        result = tmp / "results" / args.results.name
        os.symlink(args.results.resolve(), result)
        recalls = run_bop(args, tmp, result)
        ev = evaluate(split, ests)
        for kind in KINDS:
            ref = _load_errors(tmp / "eval" / result.stem / f"error={kind}_ntop=-1")
            mine = [r for recs in ev.errors[f"error={kind}_ntop=-1"].values() for r in recs]
            print(f"{kind}: {len(ref)} estimates; largest relative error difference {_error_diff(ref, mine):.2g}")
    worst = 0.0
    for (kind, th), s in recalls.items():
        i = int(np.argmin(np.abs(np.asarray(ev.scores["recalls"][kind]["thresholds"], float) - th)))
        worst = max(worst, abs(ev.scores["recalls"][kind]["recall"][i] - s["recall"]))
        for o, v in s["obj_recalls"].items():
            if int(o) in ev.curves[kind]["obj"]:
                worst = max(worst, abs(ev.curves[kind]["obj"][int(o)][i] - v))
    print(f"largest recall difference over {len(recalls)} (error, threshold) pairs, overall and per object: {worst:.2g}")
    print(f"tmpl AR_MSSD {ev.scores['bop19_average_recall_mssd']:.6f}  AR_MSPD {ev.scores['bop19_average_recall_mspd']:.6f}")


def _load_errors(folder):
    out = []
    for f in sorted(folder.glob("errors_*.json")):
        out += json.loads(f.read_text())
    return out


def _error_diff(ref, mine):
    key = lambda r: (r["scene_id"], r["im_id"], r["obj_id"], r["est_id"])  # noqa: E731
    m = {key(r): r for r in mine}
    if set(m) != {key(r) for r in ref}:
        raise SystemExit("the two evaluated different estimates")
    worst = 0.0
    for r in ref:
        for g, v in r["errors"].items():
            a, b = v[0], m[key(r)]["errors"][int(g)][0]
            if np.isinf(a) or np.isinf(b):
                worst = max(worst, 0.0 if a == b else np.inf)
            else:
                worst = max(worst, abs(a - b) / max(1.0, abs(a)))
    return worst


if __name__ == "__main__":
    main()
