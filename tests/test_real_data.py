"""Checks on the real data in ../shared/data (skipped with a reason when it is absent)."""

import subprocess
import sys


from conftest import shared_data


def test_tless_part_with_82k_faces_trains(tmp_path):
    stl = shared_data("cad", "tless_obj_02.stl")
    out = tmp_path / "tless.h5"
    res = subprocess.run([sys.executable, "-m", "tmpl.cli", "train", str(stl), "-o", str(out), "--level", "0",
                          "--distances", "0.25", "--inplane-range", "0", "--workers", "2", "--no-progress"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "82114 faces" in res.stdout
    from tmpl.templates import load_db

    db = load_db(out)
    assert len(db) == 8 and db.meta["model_sha256"] and abs(db.diameter - 0.0662) < 0.002


def test_lmo_model_renders_in_its_own_colours():
    from tmpl.cad import load_part
    from tmpl.camera import load_camera
    from tmpl.frames import make_T
    from tmpl.render import Renderer
    from tmpl.viewsphere import look_at_pose

    part = load_part(shared_data("lmo-dev", "models", "obj_000001.ply"))  # the ape: brown
    assert part.has_colour
    cam = load_camera(shared_data("lmo-dev", "camera.json"))
    R, t = look_at_pose([0.3, -0.5, 0.8], 0.5, 0.0, part.mesh.bounding_box.centroid)
    r = Renderer(part.mesh).render(make_T(R, t), cam)
    rgb = r.colour[r.mask].astype(float).mean(0)
    assert rgb[0] > rgb[2] + 20  # red-brown, not the uniform grey of bare CAD parts

