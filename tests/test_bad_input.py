"""Bad input across every command and every input file kind, generated (hypothesis): the contract.

Each case runs the CLI in-process on one bad input among otherwise valid ones and checks what
README's "On bad input" promises: exit status 2; exactly one line on stderr, ``tmpl: error: ...``,
naming the file or option (and the field, where one is at fault); no traceback, no warning, nothing
on the C-level stderr (libpng and friends); every file that existed before is byte-identical and
no file appeared (no output, no temporary file).  Valid baselines run first: every mutation is the
only thing wrong with its case.

Strategies draw from catalogues of values that are wrong for the field they replace (a wrong JSON
type, NaN, infinity, out of range, a truncation), so every example must be refused.  Examples are
derandomized: the same 325 generated cases (and 27 listed ones) run every time; ``TMPL_FUZZ=10``
runs ten times as many, drawn afresh.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import struct
import sys
import tempfile
import warnings
import zlib
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from typer.testing import CliRunner

from tmpl.cli import app

FAST = ["--level", "0", "--distances", "0.3", "--inplane-range", "0", "--workers", "1", "--no-progress"]
NAN, INF = float("nan"), float("inf")
WRONG_TYPES = [None, True, False, "x", "0.5", [], [1, 2], {"a": 1}]
CASES = 0  # examples checked in this session


FUZZ = float(os.environ.get("TMPL_FUZZ", "0"))
"""``TMPL_FUZZ=k``: k times the examples, drawn at random (a fuzzing run) instead of the fixed ones."""


def gen(n):
    """Settings for a generated family of `n` cases."""
    return settings(max_examples=int(n * FUZZ) if FUZZ else n, derandomize=not FUZZ, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


# --- the valid world every case starts from ---------------------------------------------------------

class World:
    """Valid inputs of every kind, in one folder that no case may change."""

    def __init__(self, root, part_stl, trained):
        import cv2

        from tmpl.camera import DEFAULT_CAMERA
        from tmpl.formats import write_json_atomic, write_jsonl_atomic
        from tmpl.sim.cell import default_workspace, simulate_approach, steps_to_records
        from tests.conftest import make_fixture_part

        self.root = root
        v = root / "valid"
        v.mkdir()
        self.stl = Path(shutil.copy(part_stl, v / "part.stl"))
        mesh = make_fixture_part()
        mesh.export(v / "part.obj")
        mesh.export(v / "part.ply", encoding="ascii")
        mesh.export(v / "part_ascii.stl", file_type="stl_ascii")
        self.obj, self.ply, self.ascii_stl = v / "part.obj", v / "part.ply", v / "part_ascii.stl"
        self.db = Path(shutil.copy(trained.path, v / "block.h5"))
        self.camera = write_json_atomic(DEFAULT_CAMERA.to_dict(), v / "cam.json")
        rng = np.random.default_rng(3)
        img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        self.png, self.jpg = v / "scene.png", v / "scene.jpg"
        cv2.imwrite(str(self.png), img)
        cv2.imwrite(str(self.jpg), img)
        ws = default_workspace()
        sim = simulate_approach(ws, 12, np.random.default_rng(4), dropout_rate=0.0)
        self.ws_dict = ws.to_dict()
        self.records = steps_to_records(sim.steps)
        self.ws = write_json_atomic(self.ws_dict, v / "ws.json")
        self.meas = write_jsonl_atomic(self.records, v / "m.jsonl")
        self.truth = write_json_atomic(sim.truth[0].tolist(), v / "truth.json")
        self.valid = v
        self.snapshot = snapshot(v)

    def case_dir(self):
        """A fresh folder for one case, holding old outputs that must survive it."""
        d = Path(tempfile.mkdtemp(dir=self.root, prefix="case-"))
        for name in ("old.h5", "old.json", "old.jsonl", "old.png"):
            (d / name).write_bytes(f"old output {name}\n".encode())
        return d


@pytest.fixture(scope="module")
def world(tmp_path_factory, part_stl, trained):
    return World(tmp_path_factory.mktemp("bad_input"), part_stl, trained)


def snapshot(folder):
    """Every file and link under `folder`: relative path -> bytes (or link target)."""
    out = {}
    for p in sorted(Path(folder).rglob("*")):
        rel = str(p.relative_to(folder))
        if p.is_symlink():
            out[rel] = ("link", os.readlink(p))
        elif p.is_file():
            out[rel] = p.read_bytes()
        else:
            out[rel] = "dir"
    return out


@contextmanager
def c_stderr():
    """Capture what is written to file descriptor 2 itself (C libraries print there)."""
    box = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as f:
        os.dup2(f.fileno(), 2)
        try:
            yield box
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            f.seek(0)
            box.append(f.read().decode(errors="replace"))


def invoke(args):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with c_stderr() as c:
            res = CliRunner().invoke(app, [str(a) for a in args])
    return res, [str(w.message) for w in caught], c[0]


def refused(world, d, args, *words):
    """Run `args`; check the bad-input contract.  `d` is the case folder (its files must survive)."""
    global CASES
    before, valid_before = snapshot(d), world.snapshot
    res, warns, c_err = invoke(args)
    assert res.exception is None or isinstance(res.exception, SystemExit), (args, repr(res.exception))
    assert res.exit_code == 2, (args, res.output)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tmpl: error: "), (args, res.stderr)
    assert "Traceback" not in res.output
    for w in words:
        assert str(w) in lines[0], (w, lines[0])
    assert not c_err.strip(), (args, c_err)
    assert not warns, (args, warns)
    assert snapshot(d) == before, (args, sorted(set(snapshot(d)) ^ set(before)))
    assert snapshot(world.valid) == valid_before
    CASES += 1
    return lines[0]


def train_args(world, d, model, *extra):
    return ["train", model, "-o", d / "old.h5", *FAST, *extra]


def detect_args(world, d, image=None, db=None, *extra):
    return ["detect", image or world.png, "--db", db or world.db, "--json", d / "old.json", *extra]


def fuse_args(world, d, meas=None, ws=None, *extra):
    return ["fuse", meas or world.meas, "--workspace", ws or world.ws, "-o", d / "old.jsonl", *extra]


def test_valid_baselines_run(world, tmp_path):
    """Each command succeeds on the valid world: every refused case below is refused for its one
    mutation, not for something else."""
    res, warns, c_err = invoke(["train", world.stl, "-o", tmp_path / "db.h5", *FAST, "--camera", world.camera])
    assert res.exit_code == 0, res.output
    for model in (world.obj, world.ply, world.ascii_stl):
        from tmpl.cad import load_part

        assert len(load_part(model).mesh.faces) == 120
    assert invoke(["info", world.db])[0].exit_code == 0
    res, warns, c_err = invoke(["detect", world.png, "--db", world.db, "--camera", world.camera,
                                "--json", tmp_path / "d.json", "--overlay", tmp_path / "o.png"])
    assert res.exit_code == 0 and not c_err.strip(), res.output
    assert json.loads((tmp_path / "d.json").read_text())["format"] == 3
    assert invoke(["detect", world.jpg, "--db", world.db])[0].exit_code == 0
    res, _, _ = invoke(["fuse", world.meas, "--workspace", world.ws, "-o", tmp_path / "e.jsonl",
                        "--truth", world.truth, "--plot", tmp_path / "f.png", "--gate", "0", "--score-exponent", "0"])
    assert res.exit_code == 0, res.output
    assert snapshot(world.valid) == world.snapshot


# --- CLI option values ----------------------------------------------------------------------------

def floats_text(lo=None, hi=None):
    return st.floats(min_value=lo, max_value=hi, allow_nan=False, allow_infinity=False).map(repr)


NONFINITE = st.sampled_from(["nan", "inf", "-inf", "NaN", "1e400", "-1e999"])
TRAIN_OPTIONS = {
    "--distances": st.one_of(NONFINITE, floats_text(hi=0.0), floats_text(51.0, 1e300), floats_text(0.0, 0.045),
                             st.sampled_from(["abc", ",", "0.3,nan", "0.3;0.5", "0.01", "0.3,-1"])),
    "--inplane-step": st.one_of(NONFINITE, floats_text(hi=0.0), floats_text(360.001, 1e300), st.just("abc")),
    "--inplane-range": st.one_of(NONFINITE, floats_text(hi=-1e-9), floats_text(180.001, 1e300)),
    "--level": st.one_of(st.integers(max_value=-1).map(str), st.integers(6, 10 ** 30).map(str), st.sampled_from(["1.5", "x"])),
    "--features": st.one_of(st.integers(max_value=7).map(str), st.integers(4097, 10 ** 12).map(str), st.just("many")),
    "--workers": st.one_of(st.integers(max_value=0).map(str), st.integers(4 * os.cpu_count() + 1, 10 ** 9).map(str),
                           st.just("all")),
    "--units": st.sampled_from(["inch", "MM", "", "furlong"]),
    "--sphere": st.sampled_from(["lower", "half", ""]),
}
DETECT_OPTIONS = {
    "--threshold": st.one_of(NONFINITE, floats_text(hi=-1e-9), floats_text(100.001, 1e300), st.just("high")),
    "--top": st.one_of(st.integers(max_value=0).map(str), st.integers(10001, 10 ** 15).map(str), st.just("1.5")),
    "--rank": st.text("abcdefgrstz", min_size=0, max_size=8).filter(lambda s: s not in ("significance", "score")),
}
FUSE_OPTIONS = {
    "--gate": st.one_of(NONFINITE, floats_text(hi=-1e-9), floats_text(1e6 + 1, 1e300), st.just("off")),
    "--score-exponent": st.one_of(NONFINITE, floats_text(hi=-1e-9), floats_text(4.001, 1e300), st.just("one")),
}


@gen(40)
@given(data=st.data())
def test_bad_option_values(world, data):
    command = data.draw(st.sampled_from(["train", "detect", "fuse"]))
    options = {"train": TRAIN_OPTIONS, "detect": DETECT_OPTIONS, "fuse": FUSE_OPTIONS}[command]
    option = data.draw(st.sampled_from(sorted(options)))
    value = data.draw(options[option])
    d = world.case_dir()
    if command == "train":
        args = ["train", world.stl, "-o", d / "old.h5", *FAST, option, value]  # the later value wins
    elif command == "detect":
        args = detect_args(world, d, None, None, option, value)
    else:
        args = fuse_args(world, d, None, None, option, value)
    refused(world, d, args, option)


@pytest.mark.parametrize("args, words", [
    (["train", "a\nb.stl"], ["a\\nb.stl", "not found"]),
    (["train"], ["train", "Missing argument"]),
    (["train", "x.stl", "--bogus"], ["No such option"]),
    (["detect", "x.png"], ["Missing option '--db'"]),
    (["fuse", "m.jsonl", "--workspace"], ["--workspace", "requires an argument"]),
    (["info"], ["Missing argument"]),
    (["trian"], ["No such command"]),
    # an empty word is never a value: as a path it would read as the current folder
    (["detect", "--dataset", "", "--db", "x.h5"], ["--dataset: empty value"]),
    (["evaluate", "r.csv", "--dataset="], ["--dataset: empty value"]),
    (["detect", "", "--db", "x.h5"], ["empty argument after 'detect'"]),
])
def test_usage_errors_are_one_line(world, args, words):
    refused(world, world.case_dir(), args, *words)


# --- camera files ---------------------------------------------------------------------------------

def bad_camera_field(width=640, height=480):
    """(field, value) pairs wrong for that field of a camera.json in isolation."""
    wrong = st.sampled_from(WRONG_TYPES + [NAN, INF, -INF])
    return st.one_of(
        st.tuples(st.sampled_from(["fx", "fy"]), st.one_of(wrong, st.floats(max_value=1.0, exclude_max=True),
                                                          st.floats(1e6 + 1, 1e300))),
        st.tuples(st.just("cx"), st.one_of(wrong, st.floats(width - 0.49, 1e300), st.floats(-1e300, -0.51))),
        st.tuples(st.just("cy"), st.one_of(wrong, st.floats(height - 0.49, 1e300), st.floats(-1e300, -0.51))),
        st.tuples(st.sampled_from(["width", "height"]),
                  st.one_of(wrong, st.integers(max_value=0), st.integers(65536, 10 ** 20), st.just(640.5))),
        st.tuples(st.just("depth_scale"), st.one_of(wrong, st.floats(max_value=0.0))),
    )


def json_text_damage(valid_text):
    """Text that is not a readable JSON file: a truncation, deep nesting, bytes that are not UTF-8."""
    return st.one_of(
        st.integers(0, len(valid_text) - 1).map(lambda n: valid_text[:n].encode()),
        st.integers(2000, 200_000).map(lambda n: ("[" * n + "]" * n).encode()),
        st.binary(min_size=1, max_size=40).map(lambda b: b"\xff\xfe" + b),
    )


@gen(30)
@given(data=st.data())
def test_bad_camera_file(world, data):
    from tmpl.camera import DEFAULT_CAMERA

    cam = DEFAULT_CAMERA.to_dict()
    kind = data.draw(st.sampled_from(["field", "missing", "top", "text", "cam_K"]))
    if kind == "field":
        field, value = data.draw(bad_camera_field())
        cam[field] = value
        content, words = json.dumps(cam).encode(), [field]
    elif kind == "missing":
        field = data.draw(st.sampled_from(sorted(cam)))
        del cam[field]
        content, words = json.dumps(cam).encode(), [field]
    elif kind == "top":
        content, words = json.dumps(data.draw(st.sampled_from([[], [1, 2], 3, "cam", None]))).encode(), []
    elif kind == "cam_K":
        K = data.draw(st.one_of(st.lists(st.floats(1, 10), max_size=8), st.lists(st.floats(1, 10), min_size=10, max_size=12),
                                st.just([500, 1, 320, 0, 500, 240, 0, 0, 1]), st.just([500, 0, 320, 0, 500, 240, 0, 0, 2])))
        content, words = json.dumps({"cam_K": K, "width": 640, "height": 480}).encode(), ["cam_K"]
    else:
        content, words = data.draw(json_text_damage(json.dumps(cam))), ["not a readable JSON"]
    d = world.case_dir()
    (d / "cam.json").write_bytes(content)
    cmd = data.draw(st.sampled_from(["train", "detect"]))
    args = (train_args(world, d, world.stl, "--camera", d / "cam.json") if cmd == "train"
            else detect_args(world, d, None, None, "--camera", d / "cam.json"))
    refused(world, d, args, "cam.json", *words)


@gen(10)
@given(size=st.tuples(st.integers(8, 1000), st.integers(8, 1000)).filter(lambda s: s != (640, 480)),
       with_camera=st.booleans())
def test_camera_that_does_not_fit_the_image(world, size, with_camera):
    """An image whose size is not the camera's (given, or the training camera) is refused."""
    import cv2

    d = world.case_dir()
    w, h = size
    cv2.imwrite(str(d / "img.png"), np.full((h, w, 3), 90, np.uint8))
    extra = ["--camera", world.camera] if with_camera else []
    refused(world, d, detect_args(world, d, d / "img.png", None, *extra), "img.png", f"{w}x{h}", "640x480")


# --- workspace files ------------------------------------------------------------------------------

def set_path(obj, path, value):
    for k in path[:-1]:
        obj = obj[k]
    obj[path[-1]] = value


def del_path(obj, path):
    for k in path[:-1]:
        obj = obj[k]
    del obj[path[-1]]


def bad_sigma(key, lo):
    hi = 100.0 if key == "sigma_t" else math.pi
    below = st.floats(max_value=lo, exclude_max=True) if lo > 0 else st.floats(max_value=-1e-12)
    return st.one_of(st.sampled_from(WRONG_TYPES + [NAN, INF, -INF]), below, st.floats(hi * 1.001, 1e300))


def bad_matrix_entry(T):
    """(i, j, value) that breaks a 4x4 rigid transform: its rotation, translation (> 1 km) or last row."""
    def entry(ij):
        i, j = ij
        if i == 3:
            return st.floats(-1e6, 1e6).filter(lambda v: abs(v - (1.0 if j == 3 else 0.0)) > 1e-3)
        if j == 3:
            return st.floats(1001.0, 1e300).flatmap(lambda v: st.sampled_from([v, -v]))
        return st.floats(1e-3, 10.0).flatmap(lambda dv: st.sampled_from([T[i][j] + dv, T[i][j] - dv]))
    ij = st.tuples(st.integers(0, 3), st.integers(0, 3))
    return st.one_of(ij.flatmap(lambda ij: st.tuples(st.just(ij[0]), st.just(ij[1]), entry(ij))),
                     st.tuples(st.integers(0, 2), st.integers(0, 3), st.sampled_from([NAN, INF, None, "1", True, []])))


def bad_matrix(T):
    """A replacement for a whole 4x4 transform, or T with one entry broken."""
    def broken(e):
        M = json.loads(json.dumps(T))
        M[e[0]][e[1]] = e[2]
        return M
    return st.one_of(bad_matrix_entry(T).map(broken),
                     st.sampled_from([None, "I", 5, {}, [[1, 0, 0], [0, 1, 0], [0, 0, 1]], T[:3], [T[0]] * 4]))


@gen(40)
@given(data=st.data())
def test_bad_workspace(world, data):
    ws = json.loads(json.dumps(world.ws_dict))
    cams = sorted(ws["cameras"])
    fixed = [c for c in cams if ws["cameras"][c]["mount"] == "fixed"]
    kind = data.draw(st.sampled_from(["table", "meas_sigma", "proc_sigma", "vector", "zero_sigmas", "pose", "mount", "format",
                                      "noise", "missing", "two_hands", "camera", "text"]))
    content = None
    if kind == "table":
        path = data.draw(st.sampled_from([(), ("cameras",), *[("cameras", c) for c in cams], ("process",),
                                          ("process", "hand"), ("process", "base"), ("noise_distance",)]))
        value = data.draw(st.sampled_from([None, [], [1, 2], 3, 2.5, "x", True]))
        if path:
            set_path(ws, path, value)
            words = [".".join(path)] if path != ("process",) else ["process"]
        else:
            content, words = json.dumps(value).encode(), []
    elif kind in ("meas_sigma", "proc_sigma"):
        path = data.draw(st.sampled_from([("cameras", c) for c in cams] if kind == "meas_sigma"
                                         else [("process", "hand"), ("process", "base")]))
        key = data.draw(st.sampled_from(["sigma_t", "sigma_v"]))
        i = data.draw(st.integers(0, 2))
        ws[path[0]][path[1]][key][i] = data.draw(bad_sigma(key, 1e-6 if kind == "meas_sigma" else 0.0))
        words = [".".join(path) + "." + key]
    elif kind == "vector":
        path = data.draw(st.sampled_from([("cameras", c) for c in cams] + [("process", "hand"), ("process", "base")]))
        key = data.draw(st.sampled_from(["sigma_t", "sigma_v"]))
        ws[path[0]][path[1]][key] = data.draw(st.sampled_from([[0.01, 0.01], 0.01, "x", None, {}, [[0.01] * 3],
                                                               ["0.01"] * 3]))
        words = [key]
    elif kind == "zero_sigmas":
        c, key = data.draw(st.sampled_from(cams)), data.draw(st.sampled_from(["sigma_t", "sigma_v"]))
        ws["cameras"][c][key] = [0.0, 0.0, 0.0]
        words = [f"cameras.{c}.{key}"]
    elif kind == "pose":
        c = data.draw(st.sampled_from(fixed))
        ws["cameras"][c]["T_base_cam"] = data.draw(bad_matrix(ws["cameras"][c]["T_base_cam"]))
        words = [f"cameras.{c}"]
    elif kind == "mount":
        c = data.draw(st.sampled_from(cams))
        ws["cameras"][c]["mount"] = data.draw(st.one_of(st.sampled_from([None, 3, True, [], "Fixed", ""]),
                                                         st.text(max_size=6)).filter(lambda m: m not in ("fixed", "eye_in_hand")))
        words = ["mount"]
    elif kind == "format":
        ws["format"] = data.draw(st.sampled_from([0, 2, "1", None, True, 1.5, [1], {}]))
        words = ["format"]
    elif kind == "noise":
        key = data.draw(st.sampled_from(["reference_m", "exponent"]))
        bad = (st.one_of(st.floats(max_value=1e-3, exclude_max=True), st.floats(1e3, 1e300, exclude_min=True))
               if key == "reference_m" else st.one_of(st.floats(max_value=-1e-12), st.floats(4.0, 1e300, exclude_min=True)))
        ws["noise_distance"][key] = data.draw(st.one_of(bad, st.sampled_from(WRONG_TYPES + [NAN, INF])))
        words = [key]
    elif kind == "missing":
        path = data.draw(st.sampled_from([("format",), ("cameras",), ("process",), ("process", "hand"), ("process", "base"),
                                          *[("cameras", c, "mount") for c in cams], *[("cameras", c, "T_base_cam") for c in fixed],
                                          *[("cameras", c, k) for c in cams for k in ("sigma_t", "sigma_v")],
                                          ("process", "hand", "sigma_t"), ("process", "base", "sigma_v")]))
        del_path(ws, path)
        words = [path[-1]] if path[-1] != "hand" and path[-1] != "base" else ["process"]
    elif kind == "two_hands":
        ws["cameras"][data.draw(st.sampled_from(fixed))]["mount"] = "eye_in_hand"
        words = ["at most one eye_in_hand"]
    elif kind == "camera":
        from tmpl.camera import DEFAULT_CAMERA

        c = data.draw(st.sampled_from(cams))
        cam = DEFAULT_CAMERA.to_dict()
        field, value = data.draw(bad_camera_field())
        cam[field] = value
        ws["cameras"][c]["camera"] = cam
        words = [f"cameras.{c}.camera", field]
    else:
        content, words = data.draw(json_text_damage(json.dumps(ws))), ["not a readable JSON"]
    d = world.case_dir()
    (d / "ws.json").write_bytes(content if content is not None else json.dumps(ws).encode())
    refused(world, d, fuse_args(world, d, None, d / "ws.json"), "ws.json", *words)


# --- measurements JSONL ---------------------------------------------------------------------------

@gen(40)
@given(data=st.data())
def test_bad_measurements(world, data):
    recs = json.loads(json.dumps(world.records))
    with_dets = [i for i, r in enumerate(recs) if r["detections"]]
    i = data.draw(st.sampled_from(with_dets))
    rec = recs[i]
    j = data.draw(st.integers(0, len(rec["detections"]) - 1))
    det = rec["detections"][j]
    kind = data.draw(st.sampled_from(["line", "k", "order", "stamp", "hand", "dets", "det", "camera", "object",
                                      "score", "R", "t", "missing", "bytes"]))
    line_text, words = None, []
    if kind == "line":
        text = json.dumps(rec)
        line_text = data.draw(st.one_of(st.integers(1, len(text) - 1).map(lambda n: text[:n]),
                                        st.integers(2000, 200_000).map(lambda n: "[" * n + "]" * n),
                                        st.sampled_from(["[]", "3", '"step"', "null", "true"])))
    elif kind == "k":
        rec["k"] = data.draw(st.one_of(st.sampled_from(WRONG_TYPES + [NAN, 1.5]), st.integers(max_value=-1)))
        words = ["'k'"]
    elif kind == "order":
        if i == 0:
            i, rec = 1, recs[1]
        rec["k"] = data.draw(st.integers(-10 ** 6, recs[i - 1]["k"]).filter(lambda k: k >= 0))
        words = ["out of order"]
    elif kind == "stamp":
        rec["stamp"] = data.draw(st.one_of(st.sampled_from([NAN, INF, -INF, "0", True, None, []]),
                                           st.floats(-1e300, recs[i - 1]["stamp"], exclude_max=True) if i else st.just(NAN)))
        words = ["stamp"]
    elif kind == "hand":
        T = rec["T_base_hand"]
        rec["T_base_hand"] = data.draw(st.one_of(bad_matrix(T), st.just(None)))
        words = ["T_base_hand"]
    elif kind == "dets":
        rec["detections"] = data.draw(st.sampled_from([None, "x", 3, {}, True]))
        words = ["detections"]
    elif kind == "det":
        rec["detections"][j] = data.draw(st.sampled_from([None, "x", 3, [], True]))
        words = [f"detections[{j}]"]
    elif kind == "camera":
        det["camera"] = data.draw(st.one_of(st.sampled_from([None, 3, True, [], ""]),
                                            st.text(max_size=8).filter(lambda s: s not in world.ws_dict["cameras"])))
        words = ["camera"]
    elif kind == "object":
        det["object"] = data.draw(st.sampled_from([None, 3, True, [], {}]))
        words = ["object"]
    elif kind == "score":
        det["score"] = data.draw(st.one_of(st.sampled_from(WRONG_TYPES + [NAN, INF]), st.floats(max_value=-1e-9),
                                           st.floats(100.0, 1e300, exclude_min=True)))
        words = ["score"]
    elif kind == "R":
        R = det["R_cam_obj"]
        M = [row + [0.0] for row in R] + [[0.0, 0.0, 0.0, 1.0]]
        bi, bj, v = data.draw(bad_matrix_entry(M).filter(lambda e: e[0] < 3 and e[1] < 3))
        R[bi][bj] = v
        words = ["R_cam_obj"]
    elif kind == "t":
        det["t_cam_obj"] = data.draw(st.one_of(
            st.sampled_from([None, "x", [0.1, 0.2], [0.1, 0.2, NAN], [0.1, INF, 0.5], [0, 0, 0], [0.1, 0.1, -0.5]]),
            st.floats(1001.0, 1e300).map(lambda v: [0.0, v, 1.0]),
            st.floats(1001.0, 1e300).map(lambda v: [0.0, 0.0, v])))
        words = ["t_cam_obj"]
    elif kind == "missing":
        key = data.draw(st.sampled_from(["k", "detections", "R_cam_obj", "t_cam_obj"]))
        del (rec if key in rec else det)[key]
        words = [key]
    lines = [json.dumps(r) for r in recs]
    if line_text is not None:
        lines[i] = line_text
    content = ("\n".join(lines) + "\n").encode()
    where = f"m.jsonl:{i + 1}"
    if kind == "bytes":
        content = content[:100] + b"\xff\xfe\x00" + content[100:]
        where = "m.jsonl"
    d = world.case_dir()
    (d / "m.jsonl").write_bytes(content)
    refused(world, d, fuse_args(world, d, d / "m.jsonl"), where, *words)


@pytest.mark.parametrize("content", [b"", b"\n\n", b"   \n"])
def test_empty_measurements(world, content):
    d = world.case_dir()
    (d / "m.jsonl").write_bytes(content)
    refused(world, d, fuse_args(world, d, d / "m.jsonl"), "m.jsonl", "no measurement steps")


# --- truth files ----------------------------------------------------------------------------------

@gen(15)
@given(data=st.data())
def test_bad_truth(world, data):
    T = json.loads(world.truth.read_text())
    kind = data.draw(st.sampled_from(["matrix", "text"]))
    if kind == "matrix":
        content = json.dumps(data.draw(bad_matrix(T))).encode()
    else:
        content = data.draw(json_text_damage(json.dumps(T)))
    d = world.case_dir()
    (d / "truth.json").write_bytes(content)
    refused(world, d, fuse_args(world, d, None, None, "--truth", d / "truth.json", "--plot", d / "old.png"),
            "truth.json")


# --- CAD models -----------------------------------------------------------------------------------

def stl_bytes(tris):
    tris = np.asarray(tris, np.float32).reshape(-1, 3, 3)
    return b"\0" * 80 + struct.pack("<I", len(tris)) + b"".join(
        struct.pack("<3f", 0, 0, 0) + t.tobytes() + b"\0\0" for t in tris)


def obj_with(world, values):
    """The valid OBJ with its first vertex's coordinates replaced by `values` (text)."""
    lines = world.obj.read_text().splitlines()
    k = next(n for n, ln in enumerate(lines) if ln.startswith("v "))
    lines[k] = "v " + " ".join(values)
    return ("\n".join(lines) + "\n").encode()


def scaled_obj(world, s):
    out = []
    for ln in world.obj.read_text().splitlines():
        if ln.startswith("v "):
            ln = "v " + " ".join(repr(float(v) * s) for v in ln.split()[1:])
        out.append(ln)
    return ("\n".join(out) + "\n").encode()


@gen(40)
@given(data=st.data())
def test_bad_model(world, data):
    stl = world.stl.read_bytes()
    ascii_stl = world.ascii_stl.read_text()
    kind = data.draw(st.sampled_from(["cut_binary", "cut_ascii", "nonfinite", "huge", "scale", "flat", "noface",
                                      "garbage", "suffix", "ply_huge"]))
    name, words = "bad.stl", []
    if kind == "cut_binary":
        content = stl[:data.draw(st.integers(0, len(stl) - 1))]
    elif kind == "cut_ascii":
        content = ascii_stl[:data.draw(st.integers(1, ascii_stl.rindex("endsolid") - 1))].encode()
    elif kind == "nonfinite":
        a = bytearray(stl)
        tri = data.draw(st.integers(0, (len(stl) - 84) // 50 - 1))
        coord = data.draw(st.integers(0, 8))
        struct.pack_into("<f", a, 84 + 50 * tri + 12 + 4 * coord, data.draw(st.sampled_from([NAN, INF, -INF])))
        content, words = bytes(a), ["NaN or infinite"]
    elif kind == "huge":
        name = "bad.obj"
        v = data.draw(st.one_of(st.floats(1e7, 1e300), st.floats(-1e300, -1e7)))
        content = obj_with(world, [repr(v), "0", "0"])
    elif kind == "scale":
        name = "bad.obj"
        content = scaled_obj(world, data.draw(st.one_of(st.floats(1e-300, 1e-3), st.floats(2e3, 1e200))))
    elif kind == "flat":
        content = stl_bytes([[[1, 2, 3]] * 3] * 4)
    elif kind == "noface":
        content = stl_bytes([])
    elif kind == "garbage":
        name = data.draw(st.sampled_from(["bad.stl", "bad.ply", "bad.obj"]))
        content = data.draw(st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode)))
    elif kind == "suffix":
        name = "bad" + data.draw(st.sampled_from([".step", ".iges", "", ".stl.gz", ".h5"]))
        content, words = stl, ["unsupported model format"]
    else:
        name = "bad.ply"
        text = world.ply.read_text()
        head, body = text.split("end_header\n", 1)
        rows = body.splitlines()
        rows[0] = data.draw(st.sampled_from(["1e200 0 0", "-1e39 0 0", "nan 0 0", "0 inf 0"]))
        content = (head + "end_header\n" + "\n".join(rows) + "\n").encode()
    d = world.case_dir()
    (d / name).write_bytes(content)
    refused(world, d, train_args(world, d, d / name), name, *words)


def test_missing_model_and_folder_as_model(world):
    d = world.case_dir()
    refused(world, d, train_args(world, d, d / "none.stl"), "none.stl", "not found")
    (d / "dir.stl").mkdir()
    refused(world, d, train_args(world, d, d / "dir.stl"), "dir.stl", "directory")


@pytest.mark.parametrize("kind", ["directory", "device"])
@pytest.mark.parametrize("role", ["model", "camera", "image", "database", "info", "measurements", "workspace", "truth"])
def test_a_folder_or_a_device_as_an_input_file(world, role, kind):
    """A folder, or /dev/zero (which would be read forever), in place of any input file."""
    d = world.case_dir()
    if kind == "directory":
        bad = d / ("thing.stl" if role == "model" else "thing.json")
        bad.mkdir()
    else:
        bad = Path("/dev/zero")
        if not bad.exists():
            pytest.skip("no /dev/zero here")
    args = {"model": lambda: train_args(world, d, bad),
            "camera": lambda: train_args(world, d, world.stl, "--camera", bad),
            "image": lambda: detect_args(world, d, bad),
            "database": lambda: detect_args(world, d, None, bad),
            "info": lambda: ["info", bad],
            "measurements": lambda: fuse_args(world, d, bad),
            "workspace": lambda: fuse_args(world, d, None, bad),
            "truth": lambda: fuse_args(world, d, None, None, "--truth", bad)}[role]()
    why = "directory" if kind == "directory" else "not a regular file" if role != "model" else "unsupported model format"
    refused(world, d, args, bad.name, why)


# --- template databases ---------------------------------------------------------------------------

def mutate_db(path, data):
    """Damage the HDF5 database at `path` in one of many ways; returns the words its error must name."""
    import h5py

    kind = data.draw(st.sampled_from(["attr", "camera", "offsets", "bins", "coords", "R", "t", "bbox", "far", "dtype",
                                      "shape", "delete", "chunk", "cut", "garbage"]))
    if kind == "cut":
        b = path.read_bytes()
        path.write_bytes(b[:data.draw(st.integers(0, len(b) - 1))])
        return []
    if kind == "garbage":
        path.write_bytes(data.draw(st.binary(max_size=300)))
        return []
    if kind == "chunk":
        with h5py.File(path, "r") as f:
            info = f["features/level_0/xyo"].id.get_chunk_info(0)
        at = data.draw(st.integers(info.byte_offset + 2, info.byte_offset + info.size - 9))
        noise = data.draw(st.binary(min_size=8, max_size=8))
        with open(path, "r+b") as fh:
            fh.seek(at)
            old = fh.read(8)
            fh.seek(at)
            fh.write(bytes(a ^ (b | 1) for a, b in zip(old, noise)))  # every byte changes
        return ["damaged"]
    with h5py.File(path, "r+") as f:
        n = len(f["templates/t_cam_obj"])
        fp, sp = json.loads(f.attrs["features"]), json.loads(f.attrs["sampling"])
        level = data.draw(st.integers(0, 1))
        if kind == "attr":
            key, values = data.draw(st.sampled_from([
                ("format", ["1", 1.5, np.array([1, 1]), 99, 0]), ("pyramid_levels", [0, 9, "2", 3, 1, 1.0]),
                ("n_templates", [n + 1, n - 1, -1, "x"]), ("diameter_m", [NAN, -1.0, 0.0, "x", INF]),
                ("features", ["{", "[]", "{}", *[json.dumps(dict(fp, **{k: v})) for k, v in
                                                  [("blur_ksize", 4), ("vote", "5"), ("num_features", 0),
                                                   ("weak_threshold", None), ("pyramid_levels", 3)]],
                              *[json.dumps({k: v for k, v in fp.items() if k != drop}) for drop in fp]]),
                ("sampling", ["{", "3", "{}", *[json.dumps(dict(sp, **{k: v})) for k, v in
                                                [("level", "1"), ("sphere", 3), ("distances_m", []),
                                                 ("distances_m", [NAN]), ("inplane_step_deg", None)]],
                              *[json.dumps({k: v for k, v in sp.items() if k != drop}) for drop in sp
                                if drop != "min_features"]]),
                ("model_name", [np.array([1.0, 2.0]), 5]), ("created", [7, np.array([1, 2])])]))
            f.attrs[key] = data.draw(st.sampled_from(values))
            return [key]
        if kind == "camera":
            field, value = data.draw(bad_camera_field())
            cam = json.loads(f.attrs["camera"])
            cam[field] = value
            f.attrs["camera"] = data.draw(st.sampled_from([json.dumps(cam), "{not json", "[]", "7"]))
            return ["camera"]
        if kind == "offsets":
            g = f[f"features/level_{level}/offsets"]
            off = g[()]
            i = data.draw(st.integers(0, n))
            if i == 0:
                v = data.draw(st.integers(1, 10 ** 12).flatmap(lambda v: st.sampled_from([v, -v])))
            elif i == n:
                v = data.draw(st.integers(-10 ** 12, 10 ** 12).filter(lambda v: v != off[-1]))
            else:
                v = data.draw(st.one_of(st.integers(-10 ** 12, int(off[i - 1])), st.integers(int(off[i + 1]), 10 ** 12)))
            off[i] = v
            g[...] = off
            return ["offsets"]
        if kind in ("bins", "coords"):
            g = f[f"features/level_{level}/xyo"]
            xyo = g[()]
            r = data.draw(st.integers(0, len(xyo) - 1))
            if kind == "bins":
                xyo[r, 2] = data.draw(st.one_of(st.integers(-32768, -1), st.integers(8, 32767)))
            else:
                xyo[r, data.draw(st.integers(0, 1))] = data.draw(st.integers(700, 32767).flatmap(lambda v: st.sampled_from([v, -v])))
            g[...] = xyo
            return ["xyo"]
        if kind == "R":
            R = f["templates/R_cam_obj"][()]
            i, a, b = data.draw(st.integers(0, n - 1)), data.draw(st.integers(0, 2)), data.draw(st.integers(0, 2))
            R[i, a, b] = data.draw(st.one_of(st.sampled_from([NAN, INF]), st.floats(1e-3, 2).map(lambda dv: R[i, a, b] + dv)))
            f["templates/R_cam_obj"][...] = R
            return ["R_cam_obj"]
        if kind == "t":
            t = f["templates/t_cam_obj"][()]
            i = data.draw(st.integers(0, n - 1))
            t[i] = data.draw(st.sampled_from([[0, 0, -0.3], [0, 0, 0], [NAN, 0, 0.3], [0, 0, 1e300], [2e3, 0, 0.3]]))
            f["templates/t_cam_obj"][...] = t
            return ["t_cam_obj"]
        if kind == "bbox":
            b = f["templates/bbox"][()]
            col = data.draw(st.integers(0, 3))
            far = st.integers(1281, 2 ** 31 - 1).flatmap(lambda v: st.sampled_from([v, -v]))  # twice the image side
            b[data.draw(st.integers(0, n - 1)), col] = data.draw(st.one_of(st.integers(-100, 0), far) if col >= 2 else far)
            f["templates/bbox"][...] = b
            return ["bbox"]
        if kind == "far":
            key = data.draw(st.sampled_from(["templates/distance_m", "templates/centre_px", "model/vertices",
                                             "model/surface", "model/centre"]))
            a = f[key][()]
            a.flat[data.draw(st.integers(0, a.size - 1))] = data.draw(st.floats(2e3, 1e300).flatmap(lambda v: st.sampled_from([v, -v])))
            f[key][...] = a
            return [key.split("/")[0]]
        key = data.draw(st.sampled_from(["templates/distance_m", "templates/bbox", "templates/t_cam_obj",
                                         "model/vertices", f"features/level_{level}/xyo", f"features/level_{level}/offsets",
                                         "templates/R_cam_obj", "model/centre"]))
        shape = f[key].shape
        del f[key]
        if kind == "dtype":
            f[key] = np.full(shape, b"x", dtype="S1") if "distance" not in key else np.full(shape, True)
        elif kind == "shape":
            f[key] = np.zeros(shape[:-1] + (shape[-1] + 1,) if len(shape) > 1 else (shape[0] + 2,))
        return [] if kind == "delete" else [key.split("/")[-1]]


@gen(45)
@given(data=st.data())
def test_bad_database(world, data):
    d = world.case_dir()
    db = Path(shutil.copy(world.db, d / "bad.h5"))
    words = mutate_db(db, data)
    before = db.read_bytes()
    cmd = data.draw(st.sampled_from(["info", "detect"]))
    args = ["info", db] if cmd == "info" else detect_args(world, d, None, db)
    refused(world, d, args, "bad.h5", *words)
    assert db.read_bytes() == before


# --- images ---------------------------------------------------------------------------------------

def png_claiming(width, height):
    """A PNG whose header claims width x height (with a valid checksum), then one tiny IDAT."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = lambda t, b: struct.pack(">I", len(b)) + t + b + struct.pack(">I", zlib.crc32(t + b) & 0xFFFFFFFF)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


@gen(35)
@given(data=st.data())
def test_bad_image(world, data):
    from PIL import Image

    kind = data.draw(st.sampled_from(["cut_png", "cut_jpg", "huge", "tiny", "garbage", "format", "float"]))
    name, words = "bad.png", []
    d = world.case_dir()
    if kind == "cut_png":
        b = world.png.read_bytes()
        content = b[:data.draw(st.integers(0, len(b) - 1))]
    elif kind == "cut_jpg":
        b = world.jpg.read_bytes()
        name, content = "bad.jpg", b[:data.draw(st.integers(0, len(b) - 1))]
    elif kind == "huge":
        w = data.draw(st.integers(1, 2 ** 31 - 1))
        h = data.draw(st.integers(max(1, (1 << 26) // w + 1), 2 ** 31 - 1))
        content, words = png_claiming(w, h), ["pixels"]
    elif kind == "tiny":
        w, h = data.draw(st.tuples(st.integers(1, 7), st.integers(1, 50)).flatmap(lambda s: st.sampled_from([s, s[::-1]])))
        Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(d / name)
        content, words = None, [">= 8"]
    elif kind == "garbage":
        name = data.draw(st.sampled_from(["bad.png", "bad.jpg", "bad.jpeg"]))
        content = data.draw(st.one_of(st.binary(max_size=300), st.just(b"\x89PNG\r\n\x1a\n" + b"\0" * 20),
                                      st.just(b"\xff\xd8\xff\xe0" + b"\0" * 30)))
    elif kind == "format":
        name = data.draw(st.sampled_from(["bad.gif", "bad.tga", "bad.ico"]))
        Image.fromarray(np.zeros((40, 40, 3), np.uint8)).save(d / name)
        content, words = None, ["unsupported image format"]
    else:
        name = "bad.tif"
        Image.fromarray(np.zeros((40, 40), np.float32)).save(d / name)
        content, words = None, ["floating-point"]
    if content is not None:
        (d / name).write_bytes(content)
    extra = data.draw(st.sampled_from([[], ["--overlay", d / "old.png"]]))
    refused(world, d, detect_args(world, d, d / name, None, *extra), name, *words)


def test_missing_image(world):
    d = world.case_dir()
    refused(world, d, detect_args(world, d, d / "none.png"), "none.png", "not found")


# --- outputs: never onto an input, all or nothing -------------------------------------------------

def alias(d, target, how, suffix=None):
    """A name in `d` for the file `target`: the path itself, a symlink or a hard link; with a
    `suffix` other than the target's, "same" becomes a hard link of that suffix (an image writer
    checks the suffix after the same-file check, which must come first)."""
    suffix = suffix or target.suffix
    if how == "same" and suffix == target.suffix:
        return target
    p = d / f"alias-{how}{suffix}"
    if how == "symlink":
        p.symlink_to(target)
    else:
        os.link(target, p)
    return p


@gen(30)
@given(data=st.data())
def test_output_onto_an_input(world, data):
    """``train part.stl -o part.stl`` and every other way of naming an input as an output."""
    d = world.case_dir()
    how = data.draw(st.sampled_from(["same", "symlink", "hardlink"]))
    # Inputs are copies in the case folder: a refused case must leave them byte-identical.
    inputs = {k: Path(shutil.copy(getattr(world, k), d / getattr(world, k).name))
              for k in ("stl", "camera", "png", "db", "meas", "ws", "truth")}
    cmd = data.draw(st.sampled_from(["train", "detect", "fuse"]))
    if cmd == "train":
        victim = data.draw(st.sampled_from(["stl", "camera"]))
        args = ["train", inputs["stl"], "-o", alias(d, inputs[victim], how), "--camera", inputs["camera"], *FAST]
        option = "-o"
    elif cmd == "detect":
        victim = data.draw(st.sampled_from(["png", "db", "camera"]))
        option = data.draw(st.sampled_from(["--json", "--overlay"]))
        target = alias(d, inputs[victim], how, ".png" if option == "--overlay" else None)
        args = ["detect", inputs["png"], "--db", inputs["db"], "--camera", inputs["camera"], option, target]
    else:
        victim = data.draw(st.sampled_from(["meas", "ws", "truth"]))
        option = data.draw(st.sampled_from(["-o", "--plot"]))
        target = alias(d, inputs[victim], how, ".png" if option == "--plot" else None)
        other = ["-o", d / "old.jsonl"] if option == "--plot" else []
        args = ["fuse", inputs["meas"], "--workspace", inputs["ws"], "--truth", inputs["truth"], *other, option, target]
    refused(world, d, args, option, "same file")


@pytest.mark.parametrize("case", ["dir_json", "dir_overlay", "under_file", "same_two", "suffix_overlay",
                                  "nosuffix_overlay", "dir_o", "dir_plot", "suffix_plot", "same_o_plot",
                                  "train_dir", "train_under_file"])
def test_unwritable_outputs_are_refused_before_any_work(world, case):
    d = world.case_dir()
    (d / "folder").mkdir()
    det = ["detect", world.png, "--db", world.db]
    fuse = ["fuse", world.meas, "--workspace", world.ws]
    args, words = {
        "dir_json": (det + ["--json", d / "folder"], ["--json", "directory"]),
        "dir_overlay": (det + ["--json", d / "old.json", "--overlay", d / "folder"], ["--overlay", "directory"]),
        "under_file": (det + ["--json", d / "old.json" / "x.json"], ["--json", "not a directory"]),
        "same_two": (det + ["--json", d / "old.png", "--overlay", d / "old.png"], ["--overlay", "same file"]),
        "suffix_overlay": (det + ["--json", d / "old.json", "--overlay", d / "o.xyz"], ["--overlay", ".xyz"]),
        "nosuffix_overlay": (det + ["--overlay", d / "overlay"], ["--overlay"]),
        "dir_o": (fuse + ["-o", d / "folder"], ["-o", "directory"]),
        "dir_plot": (fuse + ["-o", d / "old.jsonl", "--plot", d / "folder"], ["--plot", "directory"]),
        "suffix_plot": (fuse + ["-o", d / "old.jsonl", "--plot", d / "plot.xyz"], ["--plot", ".xyz"]),
        "same_o_plot": (fuse + ["-o", d / "old.png", "--plot", d / "old.png"], ["--plot", "same file"]),
        "train_dir": (["train", world.stl, "-o", d / "folder", *FAST], ["directory"]),
        "train_under_file": (["train", world.stl, "-o", d / "old.h5" / "sub" / "db.h5", *FAST], ["not a directory"]),
    }[case]
    refused(world, d, args, *words)


@pytest.mark.parametrize("failing", ["plot", "jsonl"])
def test_disk_full_while_saving_leaves_every_old_output(world, monkeypatch, failing):
    """ENOSPC from a writer (after it wrote half its file): one line, old -o and --plot untouched."""
    import errno

    import tmpl.estimation.report as report
    import tmpl.formats as formats

    def full(real):
        def writer(*args):
            path = args[-1]
            Path(path).write_bytes(b"half a file")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return writer

    target = (report, "plot_run") if failing == "plot" else (formats, "write_jsonl")
    monkeypatch.setattr(*target, full(getattr(*target)))
    d = world.case_dir()
    refused(world, d, fuse_args(world, d, None, None, "--plot", d / "old.png"), "No space left on device")


def test_disk_full_while_saving_a_database(world, monkeypatch):
    import errno

    import tmpl.templates as templates

    def full(db, path):
        Path(path).write_bytes(b"half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(templates, "write_db_file", full)
    d = world.case_dir()
    refused(world, d, train_args(world, d, world.stl), "old.h5", "No space left on device")


# --- the edges of what is accepted run clean ------------------------------------------------------

@pytest.mark.parametrize("edge", ["process_zero", "noise_steep_near", "noise_steep_far", "sigma_min", "sigma_max",
                                  "sigma_min_process_max"])
def test_accepted_extremes_run_without_warnings_or_nan(world, edge):
    """The ranges the workspace and options accept hold in the filters: at their ends (and with
    scores of 0, gating off or the steepest score exponent) no NumPy warning, no exception, no NaN."""
    from tmpl.estimation.estimators import EstimatorParams
    from tmpl.estimation.run import run_estimation
    from tmpl.formats import read_measurements
    from tmpl.workspace import workspace_from_dict

    w = json.loads(json.dumps(world.ws_dict))
    cams, procs = w["cameras"].values(), [w["process"]["hand"], w["process"]["base"]]
    for c in {"process_zero": [], "sigma_min": cams, "sigma_max": cams, "sigma_min_process_max": cams}.get(edge, []):
        c.update(sigma_t=[1e-6] * 3, sigma_v=[1e-6] * 3) if edge != "sigma_max" else c.update(sigma_t=[100.0] * 3, sigma_v=[math.pi] * 3)
    for p in procs:
        if edge == "process_zero":
            p.update(sigma_t=[0.0] * 3, sigma_v=[0.0] * 3)
        if edge == "sigma_min_process_max":
            p.update(sigma_t=[100.0] * 3, sigma_v=[math.pi] * 3)
    if edge.startswith("noise_steep"):
        w["noise_distance"] = {"reference_m": 1e-3 if edge.endswith("near") else 1e3, "exponent": 4.0}
    ws = workspace_from_dict(w)
    recs = json.loads(json.dumps(world.records))
    for r in recs[::2]:
        for det in r["detections"]:
            det["score"] = 0.0
    d = world.case_dir()
    (d / "m.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    steps = read_measurements(d / "m.jsonl", set(ws.cameras), require_hand=True)
    for params in (EstimatorParams(), EstimatorParams(gate_chi2=math.inf, score_exponent=4.0)):
        with warnings.catch_warnings(), np.errstate(all="raise"):
            warnings.simplefilter("error")
            est, _, _ = run_estimation(steps, ws, params)
        for e in est:
            for x in (e.base, e.hand, e.fused):
                if x is not None:
                    assert all(np.all(np.isfinite(a)) for a in x.as_tuple()), edge


def test_each_detection_carries_the_camera_of_its_pose(world, tmp_path):
    """Databases trained with different cameras, no test camera: every detection records its own
    database's camera (detection JSON format 3); format 1 (--rank score), which holds one camera for
    all, refuses such a mix instead of writing the first database's K for every pose."""
    import h5py

    from tmpl.detect import DetectParams, Detector
    from tmpl.errors import InputError
    from tmpl.formats import detections_record
    from tmpl.templates import load_db

    other = Path(shutil.copy(world.db, tmp_path / "other.h5"))
    with h5py.File(other, "r+") as f:
        f.attrs["camera"] = json.dumps({"fx": 700.0, "fy": 700.0, "cx": 330.0, "cy": 250.0, "width": 640, "height": 480})
        f.attrs["model_name"] = "other"
    dbs = [load_db(world.db), load_db(other)]
    img = np.random.default_rng(2).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    found = Detector(dbs, DetectParams(threshold=0.0, top_k=40, nms_iou=1.0, refine=False)).detect(img)
    assert {d.object for d in found} == {"block", "other"}
    for d in found:
        assert d.intrinsics == (dbs[0] if d.object == "block" else dbs[1]).camera
    rec = detections_record("x.png", img.shape, dbs[0].camera, found, 1.0)
    assert rec["format"] == 3
    assert all(r["intrinsics"] == (dbs[0] if r["object"] == "block" else dbs[1]).camera.to_dict()
               for r in rec["detections"])
    # the same template found at the same place: the pose differs only through the camera
    a = next(d for d in found if d.object == "block")
    b = next(d for d in found if d.object == "other" and d.template_id == a.template_id
             and np.allclose(d.bbox, a.bbox))
    assert not np.allclose(a.t_cam_obj, b.t_cam_obj)
    with pytest.raises(InputError, match="different cameras"):
        detections_record("x.png", img.shape, dbs[0].camera, found, 1.0, rank="score", refined=False)
    only_other = [d for d in found if d.object == "other"]
    rec = detections_record("x.png", img.shape, dbs[0].camera, only_other, 1.0, rank="score", refined=False)
    assert rec["format"] == 1 and np.allclose(rec["K"], dbs[1].camera.K)  # K of the poses, not the first db's


def test_an_estimator_that_never_starts_reports_nan_without_warnings(world, tmp_path):
    """Steps without a single detection: the run succeeds, Table II says nan, and no NumPy warning
    ("Mean of empty slice") leaks.  (``--object`` naming no detected object is refused: test_cli_probe.py.)"""
    from tmpl.formats import write_jsonl_atomic

    empty = write_jsonl_atomic([dict(r, detections=[]) for r in world.records], tmp_path / "m.jsonl")
    res, warns, c_err = invoke(["fuse", empty, "--workspace", world.ws, "-o", tmp_path / "e.jsonl",
                                "--truth", world.truth, "--plot", tmp_path / "p.png"])
    assert res.exit_code == 0, res.output
    assert not warns and not res.stderr.strip() and not c_err.strip(), (warns, res.stderr)
    assert "nan" in res.stdout and (tmp_path / "p.png").stat().st_size > 0


@pytest.mark.parametrize("camera, distances, words", [
    ({"fx": 1e5, "fy": 1e5, "cx": 3000, "cy": 2000, "width": 6000, "height": 4000}, "0.3", ["render", "4096"]),
    ({"fx": 1.0, "fy": 1.0, "cx": 3.5, "cy": 3.5, "width": 8, "height": 8}, None, ["default distances", "inside"]),
    ({"fx": 572.0, "fy": 572.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}, "49", ["--distances", "pixels"]),
])
def test_valid_cameras_that_cannot_train_this_part_are_refused_before_rendering(world, camera, distances, words):
    """A camera that would need a render larger than the renderer's framebuffers, or whose default
    distances fall inside the part, or a part too small to see: one line before any rendering."""
    d = world.case_dir()
    (d / "cam.json").write_text(json.dumps(camera))
    args = ["train", world.stl, "-o", d / "old.h5", "--level", "0", "--inplane-range", "0", "--workers", "1",
            "--no-progress", "--camera", d / "cam.json", *(["--distances", distances] if distances else [])]
    refused(world, d, args, *words)


def test_a_flat_part_has_a_diameter(tmp_path):
    """A flat part (one triangle, a zero-thickness sheet) has no 3-D convex hull: its diameter comes
    from its vertices instead of a qhull traceback."""
    from tmpl.cad import load_part

    p = tmp_path / "tri.stl"
    p.write_bytes(stl_bytes([[[0, 0, 0], [30, 0, 0], [0, 30, 0]]]))
    assert load_part(p).diameter == pytest.approx(0.030 * math.sqrt(2), rel=1e-6)
    grid = np.stack(np.meshgrid(np.arange(60.0), np.arange(60.0), [0.0]), -1).reshape(-1, 3)  # 3600 > 3000
    tris = [[grid[i], grid[i + 1], grid[i + 60]] for i in range(0, 3500, 2)]
    p.write_bytes(stl_bytes(tris))
    assert load_part(p).diameter == pytest.approx(math.hypot(59, 59) * 1e-3, rel=0.02)


def test_one_line_group_leaves_help_and_internal_errors_alone(world, monkeypatch):
    """The group that makes usage errors one line keeps `--help` (exit 0) and bare `tmpl` (help,
    exit 2) as they were, and lets an internal bug through as itself, with its traceback."""
    import tmpl.cli as cli

    res = CliRunner().invoke(app, ["--help"])
    assert res.exit_code == 0 and "train" in res.stdout
    res = CliRunner().invoke(app, [])
    assert res.exit_code == 2 and "Usage" in res.output
    res = CliRunner().invoke(app, ["fuse", "--help"])
    assert res.exit_code == 0 and "--workspace" in res.stdout

    def bug(d):
        raise RuntimeError("an internal bug")

    monkeypatch.setattr(cli, "describe_db", bug)
    res = CliRunner().invoke(app, ["info", str(world.db)])
    assert isinstance(res.exception, RuntimeError) and str(res.exception) == "an internal bug"


def test_the_console_script_prints_one_line(world, tmp_path):
    """End to end through `main()` in a fresh process: a usage error, a bad option value and a
    truncated PNG (libpng would add its own line) each give one stderr line and exit 2."""
    import subprocess

    cut = tmp_path / "cut.png"
    cut.write_bytes(world.png.read_bytes()[:5000])
    exe = [sys.executable, "-m", "tmpl.cli"]
    for args, word in ((["train", "--level", "x", "m.stl"], "--level"),
                       (["fuse", str(world.meas), "--workspace", str(world.ws), "-o", str(tmp_path / "e.jsonl"),
                         "--gate", "-5"], "--gate"),
                       (["detect", str(cut), "--db", str(world.db)], "cut.png")):
        res = subprocess.run(exe + args, capture_output=True, text=True)
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.returncode == 2 and len(lines) == 1 and lines[0].startswith("tmpl: error: "), res.stderr
        assert word in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.png"]


def test_files_from_windows_editors_are_read(world, tmp_path):
    """A UTF-8 byte-order mark and CRLF line ends (what Windows editors write) are valid input."""
    from tmpl.camera import load_camera

    for src in (world.ws, world.meas, world.truth, world.camera):
        (tmp_path / src.name).write_bytes(b"\xef\xbb\xbf" + src.read_bytes().replace(b"\n", b"\r\n"))
    assert load_camera(tmp_path / world.camera.name) == load_camera(world.camera)
    res, warns, _ = invoke(["fuse", tmp_path / world.meas.name, "--workspace", tmp_path / world.ws.name,
                            "-o", tmp_path / "e.jsonl", "--truth", tmp_path / world.truth.name])
    assert res.exit_code == 0 and not warns, res.output
    assert len((tmp_path / "e.jsonl").read_text().splitlines()) == len(world.records)


@pytest.mark.parametrize("cls, kwargs", [
    ("tmpl.detect:DetectParams", {"threshold": NAN}),
    ("tmpl.detect:DetectParams", {"threshold": 120}),
    ("tmpl.detect:DetectParams", {"top_k": 0}),
    ("tmpl.detect:DetectParams", {"turn_tol": NAN}),
    ("tmpl.detect:DetectParams", {"turn_tol": -0.01}),
    ("tmpl.detect:DetectParams", {"interior_retry_scale": NAN}),
    ("tmpl.detect:DetectParams", {"interior_retry_scale": 1.5}),
    ("tmpl.estimation.estimators:EstimatorParams", {"gate_chi2": -5.0}),
    ("tmpl.estimation.estimators:EstimatorParams", {"gate_chi2": NAN}),
    ("tmpl.estimation.estimators:EstimatorParams", {"score_exponent": NAN}),
    ("tmpl.estimation.estimators:EstimatorParams", {"init_scale": INF}),
    ("tmpl.estimation.estimators:EstimatorParams", {"consensus_dof": 2.0}),
    ("tmpl.estimation.estimators:EstimatorParams", {"persistent_share": NAN}),
    ("tmpl.refine:RefineParams", {"start_scale": NAN}),
    ("tmpl.refine:RefineParams", {"start_scale": -0.1}),
    ("tmpl.refine:RefineParams", {"interior_max_level": -1}),
    ("tmpl.refine:RefineParams", {"interior_max_level": 0.5}),
    ("tmpl.refine:RefineParams", {"polarity": "yes"}),
    ("tmpl.refine:RefineParams", {"min_interior_free_lift": NAN}),
    ("tmpl.refine:RefineParams", {"min_interior_points": -1}),
    ("tmpl.pipeline:TrackParams", {"weak_min_confirmed": NAN}),
    ("tmpl.pipeline:TrackParams", {"hypothesis_refit_margin": NAN}),
    ("tmpl.pipeline:TrackParams", {"hypothesis_refit_cameras": 0}),
    ("tmpl.pipeline:TrackParams", {"hypothesis_refit_cameras": 1.5}),
    ("tmpl.pipeline:TrackParams", {"follow": 1}),
    ("tmpl.pipeline:TrackParams", {"follow_hand": "no"}),
    ("tmpl.pipeline:TrackParams", {"follow_search_every": 0}),
    ("tmpl.pipeline:TrackParams", {"follow_search_every": 2.5}),
])
def test_library_parameters_refuse_nan_and_out_of_range(cls, kwargs):
    """The library's parameter dataclasses validate too (a negative gate is not "off")."""
    import importlib

    module, name = cls.split(":")
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        getattr(importlib.import_module(module), name)(**kwargs)
