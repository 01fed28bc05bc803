#!/usr/bin/env python
"""Render the demo scene that ships in cad/scenes/: the bracket over clutter at a known pose.

The viewpoint is one where the L-bracket's silhouette is not ambiguous (seen from some directions
its outline matches its 180-degree flip; see the detection notes).

Writes ``cad/scenes/bracket_scene.png`` (640x480, the default camera) and
``cad/scenes/bracket_scene_truth.json`` (T_cam_obj, metres).  Deterministic.
Usage: python scripts/make_demo_scene.py
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from tmpl.cad import load_part
from tmpl.camera import DEFAULT_CAMERA
from tmpl.frames import make_T
from tmpl.render import Renderer
from tmpl.sim.scenes import clutter, plant
from tmpl.viewsphere import look_at_pose

ROOT = Path(__file__).resolve().parent.parent


def main():
    part = load_part(ROOT / "cad" / "bracket.stl")
    centre = part.mesh.bounding_box.centroid
    R, t = look_at_pose([0.5, -0.5, 0.7], 0.29, np.deg2rad(8.0), centre)
    T = make_T(R, t + np.array([0.03, -0.02, 0.0]))
    rng = np.random.default_rng(7)
    img, _ = plant(Renderer(part.mesh), T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
    out = ROOT / "cad" / "scenes"
    out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / "bracket_scene.png"), img[..., ::-1])
    (out / "bracket_scene_truth.json").write_text(json.dumps({"T_cam_obj": T.tolist()}, indent=1) + "\n")
    print(f"wrote {out / 'bracket_scene.png'}")


if __name__ == "__main__":
    main()
