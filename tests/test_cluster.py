"""Scale-out (tmpl.cluster): catalogues, dataset detection and evaluation on local workers and on Ray.

The Ray tests share one local Ray instance (2 CPUs, no dashboard) started once for the module.
Every comparison is with the plain single-process result: the executors must not change a bit of it.
"""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tmpl.cluster import LocalExecutor, Task
from tmpl.templates import load_db
from tmpl.train import TrainConfig, train, train_catalogue

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
TINY = TrainConfig(level=0, distances=(0.3,), inplane_step_deg=30.0, inplane_range_deg=30.0)  # 8 x 3 views


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray", reason="Ray is not installed (the 'cluster' extra: pip install 'tmpl[cluster]')")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def parts(part_stl, tmp_path_factory):
    """Two small parts: the fixture block and a plain 30 x 20 x 10 mm box."""
    import trimesh

    box = tmp_path_factory.mktemp("cad2") / "box.stl"
    trimesh.creation.box(extents=[30, 20, 10]).export(box)
    return [part_stl, box]


@pytest.fixture(scope="module")
def reference(parts):
    """Each part trained alone, in this process."""
    return {p.stem: train(p, TINY, workers=1).db for p in parts}


def assert_same_db(a, b):
    assert a.name == b.name and len(a) == len(b)
    for key in ("R_cam_obj", "t_cam_obj", "bbox", "centre_px", "viewpoint_index", "distance_index", "inplane_index",
                "distance_m", "model_vertices", "model_centre", "model_surface"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    for level in range(b.pyramid_levels):
        for fa, fb in zip(a.features[level], b.features[level]):
            np.testing.assert_array_equal(fa, fb)
    for pa, pb in zip(a.contour_points + a.contour_normals, b.contour_points + b.contour_normals):
        np.testing.assert_array_equal(pa, pb)
    assert a.meta["model_sha256"] == b.meta["model_sha256"] and a.meta["sampling"] == b.meta["sampling"]


def test_catalogue_on_ray_equals_training_each_part_alone(ray_session, parts, reference, tmp_path):
    from tmpl.cluster import RayExecutor

    lines = []
    with RayExecutor() as ex:
        outcomes = train_catalogue(parts, TINY, executor=ex, out_dir=tmp_path, on_part=lambda o: lines.append(o.line()))
    assert [o.status for o in outcomes] == ["written", "written"]
    assert [ln.split(":")[0] for ln in lines] == [f"wrote {tmp_path / 'block.h5'}", f"wrote {tmp_path / 'box.h5'}"]
    for p in parts:
        assert_same_db(load_db(tmp_path / f"{p.stem}.h5"), reference[p.stem])
    assert ray_session.is_initialized()  # the executor leaves a session it did not start running


def test_catalogue_skips_up_to_date_parts_and_reports_a_bad_one(parts, reference, tmp_path):
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"solid x\nfacet normal 0 0 1\nouter loop\n")
    ex = LocalExecutor(1)
    first = train_catalogue([parts[0], bad, parts[1]], TINY, executor=ex, out_dir=tmp_path / "db")
    assert [o.status for o in first] == ["written", "failed", "written"]
    assert first[1].error.startswith(str(bad)) and "\n" not in first[1].error
    assert not (tmp_path / "db" / "broken.h5").exists()
    stamp = (tmp_path / "db" / "block.h5").stat().st_mtime_ns
    again = train_catalogue(parts, TINY, executor=ex, out_dir=tmp_path / "db")
    assert [o.status for o in again] == ["up to date", "up to date"]
    assert again[0].line().startswith(f"skipped {tmp_path / 'db' / 'block.h5'}: up to date")
    assert (tmp_path / "db" / "block.h5").stat().st_mtime_ns == stamp
    other = TrainConfig(level=0, distances=(0.3,), inplane_step_deg=30.0, inplane_range_deg=0.0)
    third = train_catalogue(parts[:1], other, executor=ex, out_dir=tmp_path / "db")  # other parameters: retrained
    assert third[0].status == "written" and len(load_db(tmp_path / "db" / "block.h5")) == third[0].n_templates < len(
        reference["block"])
    ex.close()


def _kill_once_then_work(state, chunk, marker=None):
    """A training chunk whose worker kills itself on its first call (marker file absent)."""
    from tmpl.train import _work

    if not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGKILL)
    return _work(state, chunk)


def test_a_worker_killed_mid_task_is_retried_and_the_result_is_the_same(ray_session, parts, reference, tmp_path):
    import functools

    from ray import cloudpickle

    from tmpl import train as T
    from tmpl.cluster import RayExecutor

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # this test module is not on the workers' path
    try:
        part, views, centre, distances, chunks = T._prepare(parts[0], TINY)
        marker = tmp_path / "killed"
        task = Task(T._setup_worker, functools.partial(_kill_once_then_work, marker=str(marker)),
                    (part.mesh, TINY.camera, TINY.features, TINY.contour))
        with RayExecutor() as ex:
            out = ex.map(task, chunks)
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert marker.exists()  # a worker did die
    db, _ = T._assemble(part, TINY, views, distances, centre, [r for c in out for r in c])
    assert_same_db(db, reference["block"])


@pytest.fixture(scope="module")
def dataset(trained, part_stl, tmp_path_factory):
    """The fixture database's views exported as a BOP split, five of them as targets."""
    from tmpl.dataset.bop import BopSplit, Target, write_targets
    from tmpl.dataset.export import export_database

    out = tmp_path_factory.mktemp("bop") / "block_ds"
    export_database(trained.path, out, "train_tmpl", 3, part_stl)
    targets = [Target(1, i, 3, 1) for i in (0, 7, 20, 41, 60)]
    write_targets(targets, out / "targets5.json")
    return BopSplit(out, "train_tmpl"), targets


def _rows(path):
    """A BOP19 results CSV without its time column (times differ between any two runs)."""
    with open(path) as f:
        return [r[:-1] for r in csv.reader(f)]


def test_dataset_detection_and_evaluation_on_ray_equal_a_local_run(ray_session, trained, dataset, tmp_path):
    from tmpl.cluster import RayExecutor
    from tmpl.dataset.bop import write_results_file
    from tmpl.dataset.evaluate import EvalConfig, evaluate
    from tmpl.dataset.run import detect_dataset
    from tmpl.detect import DetectParams, Detector

    split, targets = dataset
    detector = Detector([trained.path], DetectParams(top_k=3))
    ids = {"block": 3}
    local, local_boxes = detect_dataset(split, detector.warm_up().detect, ids, targets)
    with RayExecutor() as ex:
        remote, remote_boxes = detect_dataset(split, detector, ids, targets, executor=ex)
        ev_remote = evaluate(split, remote, targets, EvalConfig(vsd=False), executor=ex)
    assert len(local) >= 5
    write_results_file(local, tmp_path / "local.csv")
    write_results_file(remote, tmp_path / "ray.csv")
    assert _rows(tmp_path / "local.csv") == _rows(tmp_path / "ray.csv")
    assert [{k: v for k, v in b.items() if k != "time"} for b in local_boxes] == \
        [{k: v for k, v in b.items() if k != "time"} for b in remote_boxes]
    ev_local = evaluate(split, local, targets, EvalConfig(vsd=False))
    assert ev_local.errors == ev_remote.errors
    assert {k: v for k, v in ev_local.scores.items() if "time" not in k} == \
        {k: v for k, v in ev_remote.scores.items() if "time" not in k}
    assert ev_local.scores["bop19_average_recall_mssd"] > 0.5  # the views are the templates' own


def test_without_ray_the_ray_executor_names_what_to_install_and_local_runs_work(part_stl, tmp_path):
    code = ("import sys; sys.modules['ray'] = None\n"
            "from tmpl.cli import main; sys.argv = ['tmpl'] + sys.argv[1:]; main()")
    fast = ["--level", "0", "--distances", "0.3", "--inplane-range", "0", "--workers", "1", "--no-progress"]
    for cmd in (["train", part_stl, "--executor", "ray", "--output-dir", tmp_path],
                ["evaluate", tmp_path / "r.csv", "--dataset", tmp_path, "--executor", "ray"]):
        r = subprocess.run([sys.executable, "-c", code, *map(str, cmd), *(fast if cmd[0] == "train" else [])],
                           env=ENV, capture_output=True, text=True, cwd=tmp_path)
        assert r.returncode == 2, r.stderr
        assert r.stderr.splitlines() == ["tmpl: error: --executor ray: Ray is not installed "
                                         "(pip install 'tmpl[cluster]', or pip install ray)"], r.stderr
    r = subprocess.run([sys.executable, "-c", code, "train", str(part_stl), str(part_stl.with_name("nope.stl")),
                        "--output-dir", str(tmp_path), *fast], env=ENV, capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2  # a catalogue with a missing part: refused before the first part is trained
    assert r.stdout == ""
    assert r.stderr.splitlines() == [f"tmpl: error: {part_stl.with_name('nope.stl')}: model file not found"]
    assert not (tmp_path / "block.h5").exists()


def test_ray_is_imported_only_by_the_cluster_module():
    src = ROOT / "src" / "tmpl"
    users = [p.relative_to(src).as_posix() for p in src.rglob("*.py")
             if any(ln.strip().startswith(("import ray", "from ray")) for ln in p.read_text().splitlines())]
    assert users == ["cluster.py"]


def _cmdline(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("moment", ["log_monitor", "_call_ray"], ids=["while-ray-starts", "while-a-worker-renders"])
def test_ctrl_c_on_a_ray_catalogue_leaves_the_old_database_and_no_process(part_stl, trained, tmp_path, moment):
    pytest.importorskip("ray", reason="Ray is not installed (the 'cluster' extra)")
    from test_interrupt import _descendants, _no_survivors, _temporaries

    target = tmp_path / "block.h5"
    target.write_bytes(trained.path.read_bytes())
    old = target.read_bytes()
    busy = ["--level", "3", "--distances", "0.3", "--inplane-range", "30", "--no-progress"]  # ~1700 views
    p = subprocess.Popen([sys.executable, "-m", "tmpl", "train", str(part_stl), "--executor", "ray", "--workers", "2",
                          "--output-dir", str(tmp_path), *busy], env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    seen, names, t_end = set(), {}, time.monotonic() + 120

    def look():
        seen.update(_descendants(p.pid))
        for pid, _ in seen:
            names[pid] = names.get(pid, "") + " " + _cmdline(pid)  # titles change: ray::IDLE, ray::_call_ray

    while time.monotonic() < t_end and p.poll() is None:  # until Ray starts, or a Ray worker renders our views
        look()
        if any(moment in c for c in names.values()):
            break
        time.sleep(0.05)
    time.sleep(0.5 if moment == "_call_ray" else 0.0)
    look()
    os.killpg(p.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
    try:
        out, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        raise
    assert any(moment in c for c in names.values())
    assert p.returncode == 130, (p.returncode, err)
    assert err.strip().splitlines()[-1] == "tmpl: interrupted"
    assert not _no_survivors(seen, wait_s=10.0), "a Ray process (raylet, GCS, worker) outlived the run"
    assert target.read_bytes() == old and _temporaries(tmp_path) == []


from test_track import recording, small_db  # noqa: E402,F401 - the six-step rendered cell and its database


def test_cameras_detected_in_parallel_track_exactly_as_one_after_another(ray_session, recording, small_db, tmp_path):
    from typer.testing import CliRunner

    from tmpl.cli import app

    outs = {}
    for label, extra in (("serial", []), ("pool", ["--camera-workers", "2"]), ("ray", ["--executor", "ray"])):
        outs[label] = tmp_path / f"{label}.jsonl"
        res = CliRunner().invoke(app, ["track", str(recording), "--db", str(small_db), "-o", str(outs[label]),
                                       "--no-progress", *extra])
        assert res.exit_code == 0, res.output
    serial = outs["serial"].read_text()
    assert len(serial.splitlines()) == 6
    assert outs["pool"].read_text() == serial and outs["ray"].read_text() == serial


def test_o_is_refused_with_several_parts_before_any_work(parts, tmp_path):
    from typer.testing import CliRunner

    from tmpl.cli import app

    res = CliRunner().invoke(app, ["train", *map(str, parts), "-o", str(tmp_path / "x.h5"), "--no-progress"])
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines() == ["tmpl: error: -o: only with one part (2 given); a catalogue writes "
                                               "--output-dir/<part>.h5 (default templates/)"]
    assert list(tmp_path.iterdir()) == []


def test_detect_dataset_and_evaluate_commands_with_executor_ray(ray_session, trained, dataset, tmp_path):
    import json

    from typer.testing import CliRunner

    from tmpl.cli import app

    split, _ = dataset
    root = split.root
    for label, extra in (("local", []), ("ray", ["--executor", "ray"])):
        args = ["detect", "--dataset", root, "--split", "train_tmpl", "--targets", root / "targets5.json", "--db",
                trained.path, "--obj-map", "block=3", "--top", 3, "-o", tmp_path / f"{label}.csv", *extra]
        res = CliRunner().invoke(app, [str(a) for a in args])
        assert res.exit_code == 0, res.output
        res = CliRunner().invoke(app, [str(a) for a in ["evaluate", tmp_path / f"{label}.csv", "--dataset", root,
                                                        "--split", "train_tmpl", "--targets", root / "targets5.json",
                                                        "--no-vsd", *extra]])
        assert res.exit_code == 0, res.output
    assert _rows(tmp_path / "local.csv") == _rows(tmp_path / "ray.csv")
    scores = [json.loads((tmp_path / label / "scores_bop19.json").read_text()) for label in ("local", "ray")]
    assert scores[0]["bop19_average_recall"] == scores[1]["bop19_average_recall"] > 0.5
    assert ray_session.is_initialized()
