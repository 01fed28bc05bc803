#!/usr/bin/env python
"""The cells table of docs/results.md from the `tmpl track --truth` reports that scripts/cells.sh wrote.

Usage: python scripts/cells_table.py /tmp/cells/out/TAG [--against /tmp/cells/out/OTHER]

One row per cell (medians over the second half, mm / deg): fused, estimates I and II, each camera's
fed measurements (the hand camera in its own frame and in the base frame), the joint measurement,
whether the fused estimate is closer than every camera (fixed cameras and the hand camera in the
base frame, position and rotation each), NEES medians and steps/s.  With --against, each fused
figure is followed by the other run's.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

ORDER = ["main", "s1", "s2", "s3", "s4", "t5", "t5s1", "fl0", "fl1", "fl2"]
ROW = re.compile(r"^\s+(?P<label>[a-zA-Z][a-zA-Z ()]*?)\s+(?P<mm>[-\d.]+|nan)\s+(?P<deg>[-\d.]+|nan)\s+\((?P<rest>.*)\)\s*$")
NEES = re.compile(r"NEES median ([\d.]+|nan)")
RATE = re.compile(r"([\d.]+) steps/s")


def parse(path):
    """Figures of one report: {label: (mm, deg, rest)}, plus 'rate'."""
    out = {}
    for line in Path(path).read_text().splitlines():
        m = ROW.match(line)
        if m:
            out[m["label"].strip()] = (float(m["mm"]), float(m["deg"]), m["rest"])
        r = RATE.search(line)
        if r and line.startswith("tracked"):
            out["rate"] = float(r.group(1))
    return out


def fmt(v):
    return "-" if v is None else f"{v[0]:.1f} / {v[1]:.2f}"


def nees(v):
    if v is None:
        return "-"
    m = NEES.search(v[2])
    return m.group(1) if m else "-"


def closer(f):
    fused = f.get("fused")
    cams = [v for k, v in f.items() if k.endswith("measurements") and not k.startswith(("hand", "joint"))]
    cams += [f[k] for k in ("hand in the base frame",) if k in f]
    if fused is None or not cams:
        return "-"
    pos = all(fused[0] < c[0] for c in cams)
    rot = all(fused[1] < c[1] for c in cams)
    return "yes" if pos and rot else ("no (position)" if rot else ("no (rotation)" if pos else "no"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--against", type=Path)
    args = ap.parse_args(argv)
    for option, path in (("RUN", args.run), ("--against", args.against)):
        if path is not None and not path.is_dir():
            ap.error(f"{option} {path}: not a folder (expected ROOT/out/TAG of scripts/cells.sh)")
    cells = [c for c in ORDER if (args.run / c / "report.txt").exists()]
    cells += sorted(p.name for p in args.run.iterdir() if p.is_dir() and p.name not in ORDER
                    and (p / "report.txt").exists())
    if not cells:
        ap.error(f"{args.run}: no CELL/report.txt under it")
    print("| cell | fused | vs | I | II | left | torso | hand (own) | hand (base) | joint | closer than every camera "
          "| NEES I / II / fused | steps/s |")
    print("|" + "---|" * 13)
    n_closer = 0
    for c in cells:
        f = parse(args.run / c / "report.txt")
        o = parse(args.against / c / "report.txt") if args.against and (args.against / c / "report.txt").exists() else {}
        cl = closer(f)
        n_closer += cl == "yes"
        print(f"| {c} | **{fmt(f.get('fused'))}** | {fmt(o.get('fused')) if o else ''} | "
              f"{fmt(f.get('estimate I (base)'))} | {fmt(f.get('estimate II (hand)'))} | "
              f"{fmt(f.get('left measurements'))} | {fmt(f.get('torso measurements'))} | "
              f"{fmt(f.get('hand measurements'))} | {fmt(f.get('hand in the base frame'))} | "
              f"{fmt(f.get('joint measurements'))} | {cl} | "
              f"{nees(f.get('estimate I (base)'))} / {nees(f.get('estimate II (hand)'))} / {nees(f.get('fused'))} | "
              f"{f.get('rate', float('nan')):.1f} |")
    print(f"\nfused closer than every camera: {n_closer} of {len(cells)}")


if __name__ == "__main__":
    main()
