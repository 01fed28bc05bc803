"""`tmpl fuse` end to end, and its bad inputs: one line with the line number, exit 2."""

import json
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from tmpl.cli import app
from tmpl.formats import write_json_atomic, write_jsonl_atomic
from tmpl.sim.cell import default_workspace, simulate_approach, steps_to_records


@pytest.fixture(scope="module")
def run_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    ws = default_workspace()
    sim = simulate_approach(ws, 80, np.random.default_rng(4), outlier_rate=0.05, dropout_rate=0.1)
    write_json_atomic(ws.to_dict(), d / "ws.json")
    recs = steps_to_records(sim.steps)
    write_jsonl_atomic(recs, d / "m.jsonl")
    write_json_atomic(sim.truth[0].tolist(), d / "truth.json")
    return d, recs


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_fuse_writes_estimates_table_and_plot(run_files):
    d, recs = run_files
    res = invoke("fuse", d / "m.jsonl", "--workspace", d / "ws.json", "-o", d / "e.jsonl",
                 "--truth", d / "truth.json", "--plot", d / "fig.png")
    assert res.exit_code == 0, res.output
    lines = (d / "e.jsonl").read_text().splitlines()
    assert len(lines) == len(recs)
    first, last = json.loads(lines[0]), json.loads(lines[-1])
    assert first["k"] == 0 and set(first) == {"k", "stamp", "base", "hand", "fused"}
    truth = np.array(json.loads((d / "truth.json").read_text()))
    for key in ("base", "hand", "fused"):
        e = last[key]
        assert np.linalg.norm(np.array(e["t"]) - truth[:3, 3]) < 0.01
        assert e["q"][0] >= 0 and np.isclose(np.linalg.norm(e["q"]), 1)
        assert np.array(e["P_t"]).shape == (3, 3) and np.array(e["P_v"]).shape == (3, 3)
    assert "std fused" in res.stdout and "mean |error| fused" in res.stdout
    assert "rejected by the gate" in res.stdout
    assert (d / "fig.png").stat().st_size > 10_000


def refused(res, *words):
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tmpl: error: "), res.stderr
    for w in words:
        assert w in lines[0], lines[0]


def bad_file(d, recs, line_no, mutate):
    """The measurements with record `line_no` (1-based) changed by `mutate` (or replaced by a str)."""
    out = []
    for i, r in enumerate(recs, 1):
        r = json.loads(json.dumps(r))
        if i == line_no:
            r = mutate(r)
        out.append(r if isinstance(r, str) else json.dumps(r))
    p = d / f"bad_{line_no}.jsonl"
    p.write_text("\n".join(out) + "\n")
    return p


def test_bad_measurements(run_files):
    d, recs = run_files
    ws = d / "ws.json"

    def fuse(path):
        return invoke("fuse", path, "--workspace", ws, "-o", d / "never.jsonl")

    refused(fuse(bad_file(d, recs, 3, lambda r: '{"k": 2, "detections": [')), "bad_3.jsonl:3",
            "not a JSON object")

    def skew(r):
        r["detections"][0]["R_cam_obj"][0][0] = 1.5
        return r

    refused(fuse(bad_file(d, recs, 5, skew)), "bad_5.jsonl:5", "not a rotation")

    def unknown(r):
        r["detections"][0]["camera"] = "ceiling"
        return r

    refused(fuse(bad_file(d, recs, 7, unknown)), "bad_7.jsonl:7", "unknown camera 'ceiling'")

    def nan(r):
        r["detections"][0]["t_cam_obj"][1] = float("nan")
        return r

    refused(fuse(bad_file(d, recs, 9, nan)), "bad_9.jsonl:9", "NaN")

    def back(r):
        r["k"] = 0
        return r

    refused(fuse(bad_file(d, recs, 11, back)), "bad_11.jsonl:11", "out of order")
    assert not (d / "never.jsonl").exists()


def test_bad_workspace_and_truth(run_files, tmp_path):
    d, _ = run_files
    ws = json.loads((d / "ws.json").read_text())
    ws["cameras"]["torso"]["T_base_cam"][0][0] = 3.0
    p = tmp_path / "ws.json"
    p.write_text(json.dumps(ws))
    refused(invoke("fuse", d / "m.jsonl", "--workspace", p, "-o", tmp_path / "e.jsonl"), "cameras.torso", "not a rotation")
    ws2 = json.loads((d / "ws.json").read_text())
    ws2["cameras"]["torso"]["mount"] = "eye_in_hand"
    p.write_text(json.dumps(ws2))
    refused(invoke("fuse", d / "m.jsonl", "--workspace", p, "-o", tmp_path / "e.jsonl"), "at most one eye_in_hand")
    t = tmp_path / "t.json"
    t.write_text("[[1, 0], [0, 1]]")
    refused(invoke("fuse", d / "m.jsonl", "--workspace", d / "ws.json", "-o", tmp_path / "e.jsonl", "--truth", t),
            "t.json", "4x4")
    refused(invoke("fuse", tmp_path / "none.jsonl", "--workspace", d / "ws.json", "-o", tmp_path / "e.jsonl"),
            "none.jsonl", "not found")


def test_fuse_stays_light():
    """`tmpl fuse` imports neither the renderer, numba nor OpenCV (ARCHITECTURE.md)."""
    code = ("import sys; from tmpl.cli import fuse; import tmpl.estimation.run, tmpl.formats, tmpl.workspace; "
            "print([m for m in ('pyrender', 'numba', 'cv2', 'trimesh') if m in sys.modules])")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"
