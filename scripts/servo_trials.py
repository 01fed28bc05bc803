"""The closed loop's success rates: `tmpl servo` over parts and faults, with 95 % Wilson intervals.

    PYTHONPATH=src python scripts/servo_trials.py --trials 100 --fault-trials 30 -o out/servo \
        --dbdir /tmp/servo_dbs cad/bracket.stl ../shared/data/cad/tless_obj_04.stl

Each part's database is trained first where DBDIR lacks it (the servo cell's hand camera and
distances, tmpl.sim.servo.servo_train_config; one worker).  The other parts given serve as
distractors (besides boxes).  Every run writes OUT/<part>/<fault>/ (summary.json, trials.jsonl,
errors.png, montage.png) and one line of the table printed at the end.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tmpl.errors import InputError
from tmpl.sim.servo import FAULTS, ServoConfig, servo_command, servo_train_config


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("parts", nargs="+", type=Path, help="CAD files (mm)")
    ap.add_argument("-o", "--out", type=Path, default=Path("out/servo"))
    ap.add_argument("--dbdir", type=Path, default=Path("/tmp/servo_dbs"))
    ap.add_argument("--trials", type=int, default=100, help="trials without a fault, per part (0: none)")
    ap.add_argument("--distractors", default="", help="comma-separated CAD files (mm) added as distractors "
                                                      "(besides the other parts given)")
    ap.add_argument("--fault-trials", type=int, default=30, help="trials per fault (0: no fault runs)")
    ap.add_argument("--faults", default=",".join(f for f in FAULTS if f != "none"))
    ap.add_argument("--fault-parts", type=int, default=1, help="fault runs for the first N parts only")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from tmpl.cad import load_part
    from tmpl.train import train

    rows = []
    for i, part in enumerate(args.parts):
        db = args.dbdir / f"{part.stem}.h5"
        if not db.exists():
            args.dbdir.mkdir(parents=True, exist_ok=True)
            res = train(part, servo_train_config(load_part(part).mesh), db, workers=1)
            print(f"trained {db}: {len(res.db)} templates in {res.seconds:.0f} s", flush=True)
        others = [p for p in args.parts if p != part] + [Path(p) for p in args.distractors.split(",") if p]
        runs = [("none", args.trials)] if args.trials > 0 else []
        if i < args.fault_parts and args.fault_trials > 0:
            runs += [(f, args.fault_trials) for f in args.faults.split(",") if f]
        for fault, n in runs:
            cfg = ServoConfig(trials=n, seed=args.seed, fault=fault)
            t0 = time.perf_counter()
            try:
                run, lines = servo_command(part, [db], args.out / part.stem / fault, cfg, others,
                                           progress=lambda j, t: print(f"  {part.stem} {fault} trial {j}: "
                                                                       f"{'picked' if t.success else t.cause}", flush=True))
            except InputError as e:
                print(f"{part}: {fault}: {e}", file=sys.stderr)
                continue
            print("\n".join(lines), flush=True)
            rows.append((part.stem, fault, run.summary(), time.perf_counter() - t0))
    print("\npart              fault         picked   rate   95% Wilson      failures                     "
          "final err (mm, deg)  reach (s)  s/trial")
    for name, fault, s, sec in rows:
        fails = ", ".join(f"{c} {n}" for c, n in s["failures"].items() if n) or "-"
        err = (f"{s['median_final_error_mm']:.1f}, {s['median_final_error_deg']:.2f}"
               if s["median_final_error_mm"] is not None else "-")
        reach = f"{s['median_time_to_reach_s']:.1f}" if s["median_time_to_reach_s"] is not None else "-"
        print(f"{name:<17} {fault:<13} {s['successes']:>3}/{s['trials']:<4} {s['rate']:.2f}  "
              f"{s['wilson95'][0]:.3f}-{s['wilson95'][1]:.3f}  {fails:<28} {err:<20} {reach:<10} {sec / s['trials']:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
