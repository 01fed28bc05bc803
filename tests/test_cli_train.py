"""`tmpl train` / `tmpl info` as a user runs them, and every bad input: one line, exit 2, no file."""

import struct
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from tmpl.cli import app

FAST = ["--level", "0", "--distances", "0.3", "--inplane-range", "0", "--workers", "1", "--no-progress"]


def run(args):
    return CliRunner().invoke(app, [str(a) for a in args])


def binary_stl(path, tris):
    tris = np.asarray(tris, np.float32).reshape(-1, 3, 3)
    with open(path, "wb") as f:
        f.write(b"\0" * 80 + struct.pack("<I", len(tris)))
        for t in tris:
            f.write(struct.pack("<3f", 0, 0, 0) + t.tobytes() + b"\0\0")
    return path


def assert_refused(res, out, *words):
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("tmpl: error: ")
    for w in words:
        assert w in lines[0]
    assert "Traceback" not in res.output
    assert not out.exists()


@pytest.fixture
def out(tmp_path):
    return tmp_path / "out" / "db.h5"


def test_missing_file(tmp_path, out):
    assert_refused(run(["train", tmp_path / "nope.stl", "-o", out, *FAST]), out, "nope.stl", "not found")


def test_empty_stl(tmp_path, out):
    p = tmp_path / "empty.stl"
    p.write_bytes(b"")
    assert_refused(run(["train", p, "-o", out, *FAST]), out, "empty.stl", "empty")


def test_truncated_binary_stl(part_stl, tmp_path, out):
    p = tmp_path / "cut.stl"
    p.write_bytes(part_stl.read_bytes()[:2000])
    assert_refused(run(["train", p, "-o", out, *FAST]), out, "cut.stl", "truncated")


def test_truncated_ascii_stl(tmp_path, out):
    p = tmp_path / "cut_ascii.stl"
    p.write_text("solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n")
    assert_refused(run(["train", p, "-o", out, *FAST]), out, "cut_ascii.stl", "truncated")


def test_text_file_named_stl(tmp_path, out):
    p = tmp_path / "notes.stl"
    p.write_text("These are my notes about the part, not a mesh at all.\n" * 20)
    assert_refused(run(["train", p, "-o", out, *FAST]), out, "notes.stl", "not an STL")


def test_nan_vertices(tmp_path, out):
    tri = [[0, 0, 0], [10, 0, 0], [0, 10, 0]]
    p = binary_stl(tmp_path / "nan.stl", [tri, [[np.nan, 0, 0], [1, 1, 0], [0, 1, 1]]])
    assert_refused(run(["train", p, "-o", out, *FAST]), out, "nan.stl", "NaN")


def test_no_faces(tmp_path, out):
    assert_refused(run(["train", binary_stl(tmp_path / "nofaces.stl", []), "-o", out, *FAST]), out,
                   "nofaces.stl", "no faces")
    ply = tmp_path / "points.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                   "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    assert_refused(run(["train", ply, "-o", out, *FAST]), out, "points.ply", "no faces")


def test_unwritable_output(part_stl, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    out = blocker / "db.h5"  # a folder that cannot exist
    assert_refused(run(["train", part_stl, "-o", out, *FAST]), out, "cannot write output")


def test_bad_options(part_stl, out):
    assert_refused(run(["train", part_stl, "-o", out, "--distances", "0.3,abc"]), out, "--distances")
    assert_refused(run(["train", part_stl, "-o", out, "--distances", "0.001"]), out, "inside the part")
    assert_refused(run(["train", part_stl, "-o", out, "--camera", out.parent / "cam.json"]), out, "cam.json")


def test_info_on_bad_database(tmp_path):
    p = tmp_path / "bad.h5"
    p.write_text("not hdf5")
    res = run(["info", p])
    assert res.exit_code == 2 and "not an HDF5 file" in res.stderr


def test_console_script_trains_and_reports(part_stl, tmp_path):
    out = tmp_path / "block.h5"
    exe = [sys.executable, "-m", "tmpl.cli"]
    res = subprocess.run([*exe, "train", str(part_stl), "-o", str(out), *FAST], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "viewpoints (63.4 deg apart)" in res.stdout and "= 8 views" in res.stdout
    assert out.is_file()
    info = subprocess.run([*exe, "info", str(out)], capture_output=True, text=True)
    assert info.returncode == 0
    assert "part         block" in info.stdout and "level 1" in info.stdout
    assert "for refinement" in info.stdout and "format 3" in info.stdout
