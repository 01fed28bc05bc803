#!/usr/bin/env python
"""Generate the project's own texture-less parts in cad/ (STL, millimetres).

Parts are built from primitives with manifold3d booleans through trimesh:

- ``bracket.stl``: an L-bracket, 60 x 40 x 40 mm, 6 mm plate, two bolt holes in the base, a slot in
  the upright, a triangular gusset on one side (so no mirror symmetry).
- ``flange.stl``: a 80 mm flange with a hub, a central bore, six bolt holes and a locating notch in
  the rim (so no rotational symmetry).

Usage: ``python scripts/make_cad.py [--out cad]``.  Output is deterministic.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

SECTIONS = 40


def _box(extents, centre):
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))


def _cyl(radius, height, centre, axis="z"):
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=SECTIONS)
    if axis == "y":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    elif axis == "x":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    m.apply_translation(centre)
    return m


def _union(*ms):
    return trimesh.boolean.union(ms, engine="manifold")


def _diff(a, *bs):
    return trimesh.boolean.difference([a, *bs], engine="manifold")


def bracket():
    t = 6.0
    base = _box([60, 40, t], [0, 0, t / 2])
    upright = _box([60, t, 40], [0, -20 + t / 2, 20])
    # Triangular gusset between base and upright, on one side only (x in [24, 30]).
    tri = [(-20 + t, t), (-20 + t, 30.0), (10.0, t)]
    pts = [(x, y, z) for x in (30.0 - t, 30.0) for (y, z) in tri]
    gusset = trimesh.convex.convex_hull(np.array(pts))
    body = _union(base, upright, gusset)
    holes = [_cyl(4.0, 20, [x, 5, t / 2]) for x in (-18, 12)]
    slot = _union(_box([16, 20, 8], [0, -20 + t / 2, 26]),
                  _cyl(4.0, 20, [-8, -20 + t / 2, 26], "y"), _cyl(4.0, 20, [8, -20 + t / 2, 26], "y"))
    return _diff(body, *holes, slot)


def flange():
    disk = _cyl(40.0, 10.0, [0, 0, 5])
    hub = _cyl(20.0, 20.0, [0, 0, 20])
    body = _union(disk, hub)
    bore = _cyl(10.0, 80.0, [0, 0, 15])
    bolts = [_cyl(4.0, 30.0, [30 * np.cos(a), 30 * np.sin(a), 5]) for a in np.deg2rad(np.arange(0, 360, 60) + 30)]
    notch = _box([12, 8, 30], [40, 0, 5])
    return _diff(body, bore, notch, *bolts)


PARTS = {"bracket": bracket, "flange": flange}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "cad")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for name, make in PARTS.items():
        mesh = make()
        if not mesh.is_watertight:
            raise SystemExit(f"{name}: boolean result is not watertight")
        path = args.out / f"{name}.stl"
        mesh.export(path)
        print(f"{path}: {len(mesh.faces)} faces, extents {np.round(mesh.extents, 1).tolist()} mm")


if __name__ == "__main__":
    main()
