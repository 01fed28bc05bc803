"""Inputs nobody here made: recordings and BOP datasets laid out by other tools, and the bad inputs
of ``track``, ``simulate``, ``export``, ``evaluate``, ``detect --dataset`` and ``servo``.

The contract is test_bad_input.py's (README "On bad input"): a bad input is one line
``tmpl: error: ...`` naming the file and the field, exit status 2, no traceback, nothing on the
C-level stderr, and nothing written (no file, no temporary, no folder); a valid but unusual input
works.  Every fixture is written here, small: a recording of 2 steps with noise images (no
rendering), a BOP split of 2 images of the fixture part, the session's tiny database.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.test_bad_input import invoke, snapshot

STEPS = 2


def _jset(path, fn):
    """Edit a JSON file in place: `fn` changes the parsed object (returns None) or returns a new one."""
    data = json.loads(Path(path).read_text())
    new = fn(data)
    Path(path).write_text(json.dumps(data if new is None else new))


def _refused(args, watch, *words):
    """Run the CLI; check the bad-input contract; `watch` (a folder) must be byte-identical after."""
    before = snapshot(watch)
    res, warns, c_err = invoke(args)
    assert res.exception is None or isinstance(res.exception, SystemExit), (args, repr(res.exception))
    # the lines a terminal shows: a progress bar (leave=False) is overwritten by what follows its '\r'
    lines = [ln.rsplit("\r", 1)[-1] for ln in res.stderr.split("\n")]
    lines = [ln for ln in lines if ln.strip()]
    assert res.exit_code == 2, (args, res.output)
    assert len(lines) == 1 and lines[0].startswith("tmpl: error: "), (args, res.stderr)
    for w in words:
        assert str(w) in lines[0], (w, lines[0])
    assert not c_err.strip() and not warns, (args, c_err, warns)
    assert snapshot(watch) == before, sorted(set(snapshot(watch)) ^ set(before))
    return lines[0]


def _works(args):
    res, _, _ = invoke(args)
    assert res.exit_code == 0, (args, res.output, repr(res.exception))
    return res


# --- a recording made by another tool ---------------------------------------------------------------

@pytest.fixture(scope="module")
def recording(tmp_path_factory, trained):
    """A CONVENTIONS-layout recording: cameras hand (moving), left and torso (fixed), 2 steps of
    noise images as JPEG, truth, gt_info, models_info; its workspace.json beside."""
    return _write_recording(tmp_path_factory.mktemp("rec") / "rec", trained, STEPS)


def _write_recording(path, trained, steps):
    from tmpl.camera import DEFAULT_CAMERA
    from tmpl.frames import invert_T, make_T
    from tmpl.recording import RecordingWriter
    from tmpl.sim.cell import camera_looking_at, isotropic_workspace

    target = np.array([0.6, 0.0, 0.0])
    fixed = {"left": camera_looking_at(target + [0.1, 0.8, 0.5], target),
             "torso": camera_looking_at(target + [-0.7, 0.0, 0.6], target)}
    ws = isotropic_workspace({"hand": None, **fixed}, 0.01, 0.01, 0.001, 0.001, camera=DEFAULT_CAMERA.to_dict())
    T_base_obj = make_T(np.eye(3), target)
    rng = np.random.default_rng(0)
    with RecordingWriter(path, {"hand": 1, "left": 2, "torso": 3}, {trained.db.name: 1}, ".jpg") as w:
        for k in range(steps):
            w.add_step(k / 30)
            for name in ("hand", "left", "torso"):
                T_base_cam = fixed.get(name, camera_looking_at(target + [0.0, 0.002 * k, 0.6 - 0.002 * k], target))
                T_cam_obj = invert_T(T_base_cam) @ T_base_obj
                img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
                w.add_image(name, k, img, DEFAULT_CAMERA.K, invert_T(T_base_cam), truth=[(1, T_cam_obj)],
                            gt_info=[{"visib_fract": 1.0}])
        w.write_file("workspace.json", json.dumps(ws.to_dict()))
        w.write_file("models/models_info.json", json.dumps({"1": {"diameter": trained.db.diameter * 1000}}))
        w.close()
    return path


def _copy(source, tmp_path, name, mutate=None):
    """A copy of the fixture `source` as tmp_path/name, changed by `mutate`; and an empty out/ beside."""
    d = tmp_path / name
    shutil.copytree(source, d)
    if mutate:
        mutate(d)
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    return d, out


def _rec(recording, tmp_path, mutate=None):
    return _copy(recording, tmp_path, "rec ü", mutate)  # a space and a non-ASCII letter in every path


def _track(d, out, db, *extra):
    return ["track", d, "--db", db, "-o", out / "e.jsonl", "--no-progress", *extra]


def _keep(names):
    def mutate(d):
        _jset(d / "recording.json", lambda j: j.update(cameras={k: v for k, v in j["cameras"].items() if k in names}))
        _jset(d / "workspace.json", lambda j: j.update(cameras={k: v for k, v in j["cameras"].items() if k in names}))
        for name, sid in (("hand", 1), ("left", 2), ("torso", 3)):
            if name not in names:
                shutil.rmtree(d / f"{sid:06d}")
    return mutate


def _reorder(d):
    _jset(d / "recording.json", lambda j: j.update(cameras={"torso": 3, "left": 2, "hand": 1}))
    _jset(d / "workspace.json", lambda j: j.update(cameras={k: j["cameras"][k] for k in ("left", "torso", "hand")}))


def _five(d):
    for sid, name in ((4, "c4"), (5, "c5")):
        shutil.copytree(d / "000002", d / f"{sid:06d}")
    _jset(d / "recording.json", lambda j: j["cameras"].update(c4=4, c5=5))
    _jset(d / "workspace.json", lambda j: j["cameras"].update(c4=j["cameras"]["left"], c5=j["cameras"]["left"]))


def _minimal(d):
    """Only what a recording needs: no truth, no gt_info, no models; PNG images."""
    import cv2

    shutil.rmtree(d / "models")
    for sid in (1, 2, 3):
        scene = d / f"{sid:06d}"
        for f in ("scene_gt.json", "scene_gt_info.json"):
            (scene / f).unlink()
        for p in (scene / "rgb").glob("*.jpg"):
            cv2.imwrite(str(p.with_suffix(".png")), cv2.imread(str(p)))
            p.unlink()


def _grey_scene_ids(d):
    """Grey images in gray/ (BOP's other image folder), scene ids 10, 20, 30."""
    import cv2

    for sid in (1, 2, 3):
        scene = d / f"{sid:06d}"
        (scene / "gray").mkdir()
        for p in (scene / "rgb").glob("*.jpg"):
            cv2.imwrite(str(scene / "gray" / f"{p.stem}.png"), cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
        shutil.rmtree(scene / "rgb")
        scene.rename(d / f"{10 * sid:06d}")
    _jset(d / "recording.json", lambda j: j.update(cameras={"hand": 10, "left": 20, "torso": 30}))


@pytest.mark.parametrize("layout, cameras", [
    ("reordered", "left 0, torso 0, hand 0"), ("hand_only", "hand 0;"), ("fixed_only", "left 0, torso 0;"),
    ("five", "c4 0, c5 0"), ("minimal", "hand 0, left 0, torso 0"), ("grey_scene_ids", "hand 0, left 0, torso 0")])
def test_recordings_laid_out_by_other_tools_are_tracked(recording, trained, tmp_path, layout, cameras):
    """Cameras in any order, 1 to 5 of them, no optional files, PNG or grey images in gray/, scene
    ids other than 1..n, a path with a space and a non-ASCII letter: tracked, and `tmpl fuse` on
    the measurements written reproduces the estimates."""
    mutate = {"reordered": _reorder, "hand_only": _keep({"hand"}), "fixed_only": _keep({"left", "torso"}),
              "five": _five, "minimal": _minimal, "grey_scene_ids": _grey_scene_ids}[layout]
    d, out = _rec(recording, tmp_path, mutate)
    res = _works(_track(d, out, trained.path, "--measurements", out / "m.jsonl"))
    assert cameras in res.stdout.replace("camera ", ""), res.stdout
    _works(["fuse", out / "m.jsonl", "--workspace", d / "workspace.json", "-o", out / "e2.jsonl"])
    assert (out / "e2.jsonl").read_text() == (out / "e.jsonl").read_text()


def _write(relpath, text):
    return lambda d: (d / relpath).write_text(text)


def _edit(relpath, fn):
    return lambda d: _jset(d / relpath, fn)


SC1 = "000001/scene_camera.json"
MI = "models/models_info.json"
BAD_RECORDINGS = {
    "cameras_bool": (_edit("recording.json", lambda j: j["cameras"].update(hand=True)), ["recording.json", "cameras"]),
    "objects_bool": (_edit("recording.json", lambda j: j.update(objects={"block": True})), ["objects"]),
    "stamps_bool": (_edit("recording.json", lambda j: j.update(stamps=[False, True])), ["stamps"]),
    "K_last_row": (_edit(SC1, lambda j: j["0"].update(cam_K=[572, 0, 320, 0, 573, 240, 0, 0, 0])),
                   ["scene_camera.json", "image 0 cam_K", "0, 0, 1"]),
    "K_skew_row": (_edit(SC1, lambda j: j["1"].update(cam_K=[572, 0, 320, 3, 573, 240, 0, 0, 1])),
                   ["image 1 cam_K"]),
    "K_skew": (_edit(SC1, lambda j: j["1"].update(cam_K=[572, 0.5, 320, 0, 573, 240, 0, 0, 1])), ["image 1 cam_K"]),
    "K_zero_focal": (_edit(SC1, lambda j: j["0"].update(cam_K=[0, 0, 320, 0, 0, 240, 0, 0, 1])), ["fx, fy > 0"]),
    "depth_scale_bool": (_edit(SC1, lambda j: j["0"].update(depth_scale=True)), ["depth_scale"]),
    "min_x_text": (_edit(MI, lambda j: j["1"].update(min_x="abc")), ["models_info.json", "object 1 min_x"]),
    "size_y_null": (_edit(MI, lambda j: j["1"].update(size_y=None)), ["object 1 size_y"]),
    "diameter_bool": (_edit(MI, lambda j: j["1"].update(diameter=True)), ["diameter"]),
    "diameter_infinite": (_write(MI, '{"1": {"diameter": 1e400}}'), ["diameter"]),
    "symmetry_not_rigid": (_edit(MI, lambda j: j["1"].update(symmetries_discrete=[[1] * 16])),
                           ["symmetries_discrete[0]", "not a rotation"]),
    "symmetry_bottom_row": (_edit(MI, lambda j: j["1"].update(symmetries_discrete=[[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0,
                                                                                    0, 0, 1, 1]])), ["0 0 0 1"]),
    "symmetries_not_list": (_edit(MI, lambda j: j["1"].update(symmetries_continuous={"axis": [0, 0, 1]})),
                            ["symmetries_continuous must be a list"]),
}


@pytest.mark.parametrize("case", sorted(BAD_RECORDINGS))
def test_bad_recording_files(recording, trained, tmp_path, case):
    """Each one wrong field of a recording's files: one line naming the file and the field (these
    were accepted, or a traceback: True as a scene id, a cam_K whose last row is 0 0 0, a min_x
    that is text, a symmetry that is no rotation)."""
    mutate, words = BAD_RECORDINGS[case]
    d, out = _rec(recording, tmp_path, mutate)
    _refused(_track(d, out, trained.path, "--truth"), tmp_path, *words)


def test_a_camera_without_images_warns_a_bounded_number_of_lines(trained, tmp_path):
    """A camera without a single image warned at every step: a 1000-step run printed 1000 lines."""
    rec = _write_recording(tmp_path / "rec", trained, 25)
    shutil.rmtree(rec / "000002" / "rgb")
    res = _works(_track(rec, tmp_path, trained.path))
    warnings = [ln for ln in res.stderr.splitlines() if ln.startswith("tmpl: warning:")]
    assert len(warnings) == 21 and "skips step 19" in warnings[19], res.stderr
    assert warnings[-1] == "tmpl: warning: 5 more warnings not shown (25 in all)"


def test_ctrl_c_mid_track_keeps_the_old_outputs_and_stops_the_workers(trained, tmp_path):
    """SIGINT while `tmpl track` detects (two camera workers): one line, status 130, the old
    estimates and measurements byte-identical, no temporary file, no worker left."""
    import signal
    import subprocess
    import sys
    import time

    from tests.test_interrupt import ENV, _descendants, _no_survivors, _temporaries

    rec = _write_recording(tmp_path / "long rec", trained, 40)
    old = {name: f"old {name}\n".encode() for name in ("e.jsonl", "m.jsonl")}
    for name, data in old.items():
        (tmp_path / name).write_bytes(data)
    p = subprocess.Popen([sys.executable, "-m", "tmpl", "track", str(rec), "--db", str(trained.path), "-o",
                          str(tmp_path / "e.jsonl"), "--measurements", str(tmp_path / "m.jsonl"), "--no-progress",
                          "--camera-workers", "2"], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    seen, t_end = set(), time.monotonic() + 120
    while len(seen) < 2 and p.poll() is None and time.monotonic() < t_end:  # the two workers run
        seen.update(_descendants(p.pid))
        time.sleep(0.02)
    time.sleep(1.0)  # into the steps
    seen.update(_descendants(p.pid))
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert not _no_survivors(seen), "a camera worker outlived the run"
    assert _temporaries(tmp_path) == []
    if p.returncode == 0:  # every step was done before the signal: the new files, complete
        assert "tracked" in out and (tmp_path / "e.jsonl").read_bytes() != old["e.jsonl"]
        return
    assert p.returncode == 130 and err.strip() == "tmpl: interrupted", (p.returncode, err)
    for name, data in old.items():
        assert (tmp_path / name).read_bytes() == data


@pytest.mark.parametrize("extra, words", [(["-o", "ds"], "-o: only with a database"),
                                          (["--obj-id", "3"], "--obj-id: only with a database"),
                                          (["--split", "val"], "--split: only with a database")])
def test_recording_export_refuses_the_options_of_a_database_export(recording, trained, tmp_path, extra, words):
    """``tmpl export REC -o DS`` wrote into REC and ignored -o (and --obj-id, --split)."""
    d, out = _rec(recording, tmp_path)
    _refused(["export", d, "--db", trained.path, *extra], tmp_path, words)


def test_recording_export_without_databases_says_it_wrote_only_the_targets(recording, tmp_path):
    d, out = _rec(recording, tmp_path, lambda d: shutil.rmtree(d / "models"))
    res = _works(["export", d])
    assert "no models" in res.stdout and not (d / "models").exists(), res.stdout
    assert len(json.loads((d / "test_targets_bop19.json").read_text())) == STEPS * 3


def test_database_export_refuses_db(trained, tmp_path):
    _refused(["export", trained.path, "-o", tmp_path / "ds", "--db", trained.path], tmp_path, "--db: only with a recording")


def test_fuse_refuses_an_object_never_detected(tmp_path):
    """``fuse --object brakcet`` (a typo) wrote a file of null estimates and exit status 0."""
    from tmpl.formats import write_json_atomic, write_jsonl_atomic
    from tmpl.sim.cell import default_workspace, simulate_approach, steps_to_records

    ws = default_workspace()
    sim = simulate_approach(ws, 3, np.random.default_rng(4), dropout_rate=0.0)
    write_json_atomic(ws.to_dict(), tmp_path / "ws.json")
    write_jsonl_atomic(steps_to_records(sim.steps), tmp_path / "m.jsonl")
    name = sim.steps[0].detections[0].object
    args = ["fuse", tmp_path / "m.jsonl", "--workspace", tmp_path / "ws.json", "-o", tmp_path / "out" / "e.jsonl"]
    _refused([*args, "--object", name + "x"], tmp_path, f"--object {name}x", f"objects detected there: {name!r}")
    _works([*args, "--object", name])


def test_a_renderer_that_cannot_start_is_one_line_even_in_workers(part_stl, tmp_path, platform="glx"):
    """PYOPENGL_PLATFORM set to another platform (a desktop's glx; another tool's osmesa without
    OSMesa installed, checked by hand) was a traceback; in the training workers a broken process pool."""
    import subprocess
    import sys

    from tests.test_interrupt import ENV, TRAIN

    p = subprocess.run([sys.executable, "-m", "tmpl", "train", str(part_stl), "-o", str(tmp_path / "out" / "p.h5"),
                        "--workers", "2", *TRAIN], env=dict(ENV, PYOPENGL_PLATFORM=platform), capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [p.stderr.strip()] and "cannot start the headless renderer" in p.stderr
    assert f"PYOPENGL_PLATFORM={platform}" in p.stderr and not (tmp_path / "out").exists()


def test_a_model_whose_file_name_is_not_utf8_is_trained(part_stl, tmp_path):
    """A Latin-1 file name (``bl\xf6ck.stl`` from an old archive): trimesh failed on it ("cannot parse
    mesh (UnicodeEncodeError)"), and the database's attributes could not hold it (a traceback after
    rendering).  Trained; the part is named by its escaped bytes."""
    import os

    from tests.test_interrupt import TRAIN

    try:
        model = Path(os.fsdecode(bytes(tmp_path) + b"/bl\xf6ck.stl"))
        shutil.copy(part_stl, model)
    except (OSError, UnicodeError):
        pytest.skip("this file system does not take file names that are not UTF-8")
    _works(["train", model, "-o", tmp_path / "db.h5", "--workers", "1", *TRAIN])
    res = _works(["info", tmp_path / "db.h5"])
    assert "part         bl\\xf6ck  from bl\\xf6ck.stl" in res.stdout, res.stdout


# --- simulate, servo: option values that gave tracebacks or nonsense -----------------------------------

@pytest.mark.parametrize("option, value, words", [
    ("--start", "-1", "--start (m)"), ("--end", "0", "--end (m)"), ("--end", "nan", "--end"),
    ("--start", "0.02", "inside the part"), ("--seed", "-1", "--seed")])
def test_simulate_refuses_distances_and_seeds_before_rendering(part_stl, tmp_path, option, value, words):
    """``--end 0`` was a LinAlgError traceback, ``--seed -1`` a ValueError one; a negative start
    rendered a cell seen from below the table.  Refused before anything is rendered or written."""
    _refused(["simulate", part_stl, "-o", tmp_path / "out" / "rec", "--steps", "1", "--no-progress", option, value],
             tmp_path, words)


def test_simulate_checks_its_output_folder_before_rendering(part_stl, tmp_path, monkeypatch):
    """A recording under a file (or in a read-only place) was found unwritable only after the fixed
    cameras were rendered."""
    from tmpl.sim import cell3d

    monkeypatch.setattr(cell3d, "_render_view", lambda *a: pytest.fail("rendered before the output was checked"))
    (tmp_path / "file").write_text("x")
    _refused(["simulate", part_stl, "-o", tmp_path / "file" / "rec", "--steps", "1", "--no-progress"], tmp_path,
             "-o", "not a directory")


def test_servo_refuses_a_negative_seed(part_stl, trained, tmp_path):
    pytest.importorskip("pybullet", reason="tmpl servo needs the sim extra (pybullet)")
    _refused(["servo", part_stl, "--db", trained.path, "-o", tmp_path / "servo", "--trials", "1", "--seed", "-1"],
             tmp_path, "--seed")


def test_servo_refuses_a_database_of_another_focal_length(part_stl, trained, tmp_path, monkeypatch):
    """A database of the default 640x480 camera (fx 572) ran every trial to "not detected"."""
    pytest.importorskip("pybullet", reason="tmpl servo needs the sim extra (pybullet)")
    from tmpl.sim import servo

    monkeypatch.setattr(servo, "run_servo", lambda *a, **k: pytest.fail("ran trials with a database that cannot work"))
    _refused(["servo", part_stl, "--db", trained.path, "-o", tmp_path / "servo", "--trials", "1"], tmp_path,
             "--db", "trained with a 640x480 camera", "286 px")


# --- a BOP dataset laid out by bop_toolkit --------------------------------------------------------------

@pytest.fixture(scope="module")
def dataset(tmp_path_factory, trained):
    """A BOP dataset ``ds/``: camera.json, models/ (the fixture part as PLY in mm, models_info.json),
    test/000001 with 2 noise images (JPEG), depth (depth_scale 0.1), scene_camera, scene_gt,
    scene_gt_info; test_targets_bop19.json; and a results CSV holding the true poses."""
    import cv2

    from tests.conftest import make_fixture_part
    from tmpl.camera import DEFAULT_CAMERA
    from tmpl.dataset.bop import (MM, Estimate, GtInfo, GtPose, ModelInfo, SceneCamera, Target, write_depth_mm,
                                  write_models_info, write_results, write_scene_camera, write_scene_gt,
                                  write_scene_gt_info, write_targets)
    from tmpl.frames import make_T

    root = tmp_path_factory.mktemp("bop") / "ds"
    scene = root / "test" / "000001"
    (scene / "rgb").mkdir(parents=True)
    (root / "models").mkdir()
    mesh = make_fixture_part()
    mesh.export(root / "models" / "obj_000001.ply")
    write_models_info({1: ModelInfo(trained.db.diameter)}, root / "models" / "models_info.json")
    (root / "camera.json").write_text(json.dumps({**DEFAULT_CAMERA.to_dict(), "depth_scale": 0.1}))
    rng = np.random.default_rng(1)
    cams, gts, infos, ests = {}, {}, {}, []
    for im in range(2):
        cv2.imwrite(str(scene / "rgb" / f"{im:06d}.jpg"), rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))
        write_depth_mm(np.full((480, 640), 400.0), scene / "depth" / f"{im:06d}.png", 0.1)
        cams[im] = SceneCamera(DEFAULT_CAMERA.K, 0.1)
        T = make_T(np.eye(3), [0.0, 0.01 * im, 0.4])
        gts[im] = [GtPose(1, T[:3, :3], T[:3, 3])]
        infos[im] = [GtInfo((0, 0, 10, 10), (0, 0, 10, 10), 100, 100, 100, 1.0)]
        ests.append(Estimate(1, im, 1, 1.0, T[:3, :3], T[:3, 3], 0.1))
    write_scene_camera(cams, scene / "scene_camera.json")
    write_scene_gt(gts, scene / "scene_gt.json")
    write_scene_gt_info(infos, scene / "scene_gt_info.json")
    write_targets([Target(1, im, 1, 1) for im in range(2)], root / "test_targets_bop19.json")
    write_results(ests, root.parent / "res_ds-test.csv")
    assert MM == 1e-3
    return root


def _ds(dataset, tmp_path, mutate=None):
    return _copy(dataset, tmp_path, "ds", mutate)


def _detect_ds(d, out, db, *extra):
    return ["detect", "--dataset", d, "--db", db, "--obj-map", "block=1", "-o", out / "r.csv", *extra]


def _evaluate(dataset, d, out, *extra):
    return ["evaluate", dataset.parent / "res_ds-test.csv", "--dataset", d, "-o", out / "scores", *extra]


def test_the_dataset_fixture_is_detected_and_evaluated(dataset, trained, tmp_path):
    """The baseline of the cases below: detect --dataset and evaluate (with VSD) run on it; the true
    poses score 1."""
    d, out = _ds(dataset, tmp_path)
    _works(_detect_ds(d, out, trained.path))
    assert (out / "r.csv").is_file() and (out / "r.json").is_file()
    _works(_evaluate(dataset, d, out))
    scores = json.loads((out / "scores" / "scores_bop19.json").read_text())
    assert scores["bop19_average_recall_mssd"] == pytest.approx(1.0)


def test_detect_dataset_output_folder_named_with_a_slash(dataset, trained, tmp_path):
    """``-o results/`` (a folder that does not exist yet) is a folder for BOP's file name: the
    trailing slash was lost on the way (pathlib drops it) and a CSV file named ``results`` was
    written instead, with ``results.json`` beside it."""
    d, out = _ds(dataset, tmp_path)
    _works(["detect", "--dataset", d, "--db", trained.path, "--obj-map", "block=1", "-o", f"{out / 'results'}/"])
    assert sorted(p.name for p in (out / "results").iterdir()) == ["tmpl_ds-test.csv", "tmpl_ds-test.json"]
    assert not (out / "results.json").exists()


@pytest.mark.parametrize("extra, words", [
    (["-o", "x.csv"], "-o: only with --dataset"), (["--obj-map", "block=1"], "--obj-map: only with --dataset"),
    (["--split", "val"], "--split: only with --dataset"), (["--targets", "t.json"], "--targets: only with --dataset")])
def test_dataset_options_without_a_dataset_are_refused(trained, tmp_path, extra, words):
    """``tmpl detect img.png --db DB -o out.json`` printed the detections and ignored -o: refused."""
    import cv2

    cv2.imwrite(str(tmp_path / "img.png"), np.zeros((480, 640, 3), np.uint8))
    _refused(["detect", tmp_path / "img.png", "--db", trained.path, *extra], tmp_path, words)


def test_an_image_and_a_dataset_together_are_refused(dataset, trained, tmp_path):
    d, out = _ds(dataset, tmp_path)
    _refused(["detect", d / "test" / "000001" / "rgb" / "000000.jpg", *_detect_ds(d, out, trained.path)[1:]],
             tmp_path, "not both")


TG = "test_targets_bop19.json"
SC = "test/000001/scene_camera.json"
BAD_DATASETS = {
    "targets_bool": (_edit(TG, lambda j: j[0].update(inst_count=True)), ["target 0", "integers"]),
    "targets_negative_im": (_edit(TG, lambda j: j[0].update(im_id=-1)), ["target 0", ">= 0"]),
    "targets_zero_instances": (_edit(TG, lambda j: j[1].update(inst_count=0)), ["target 1", "inst_count >= 1"]),
    "targets_empty": (_write(TG, "[]"), ["no targets"]),
    "K_last_row": (_edit(SC, lambda j: j["1"].update(cam_K=[572, 0, 320, 0, 573, 240, 0, 0, 2])), ["image 1 cam_K"]),
    "scene_folder_5_digits": (lambda d: (d / "test" / "000001").rename(d / "test" / "00001"),
                              ["found 00001", "6 digits (000001)"]),
}


@pytest.mark.parametrize("case", sorted(BAD_DATASETS))
def test_bad_dataset_files_for_detection(dataset, trained, tmp_path, case):
    mutate, words = BAD_DATASETS[case]
    d, out = _ds(dataset, tmp_path, mutate)
    _refused(_detect_ds(d, out, trained.path), tmp_path, *words)


def _depth(array):
    def mutate(d):
        import cv2

        cv2.imwrite(str(d / "test" / "000001" / "depth" / "000000.png"), array)
    return mutate


BAD_EVALUATIONS = {
    "depth_damaged": (_write("test/000001/depth/000000.png", "\x89PNG\r\n\x1a\nnot a png"), ["depth/000000.png",
                                                                                            "not a readable depth"]),
    "depth_other_size": (_depth(np.zeros((10, 10), np.uint16)), ["a 10x10 depth image for 640x480 images"]),
    "depth_colour": (_depth(np.zeros((480, 640, 3), np.uint8)), ["one channel"]),
    "visib_fract_nan": (lambda d: (d / "test/000001/scene_gt_info.json").write_text(
        (d / "test/000001/scene_gt_info.json").read_text().replace('"visib_fract": 1.0', '"visib_fract": NaN')),
        ["image 0 instance 0", "visib_fract"]),
    "camera_width_text": (_edit("camera.json", lambda j: j.update(width="640")), ["camera.json: width"]),
    "scene_folder_7_digits": (lambda d: (d / "test" / "000001").rename(d / "test" / "0000001"),
                              ["scene 1 is not in", "found 0000001", "6 digits (000001)"]),
    "min_z_text": (_edit("models/models_info.json", lambda j: j["1"].update(min_z="low")), ["object 1 min_z"]),
}


@pytest.mark.parametrize("case", sorted(BAD_EVALUATIONS))
def test_bad_dataset_files_for_evaluation(dataset, tmp_path, case):
    """A damaged depth PNG printed libpng's line on stderr beside tmpl's; a 10x10 depth image was
    scored as if the camera saw 10x10 pixels; a camera.json width of "640" or a min_z of "low" was
    a traceback; a NaN visib_fract went into the recall."""
    mutate, words = BAD_EVALUATIONS[case]
    d, out = _ds(dataset, tmp_path, mutate)
    _refused(_evaluate(dataset, d, out), tmp_path, *words)


def test_evaluate_results_without_a_suffix_need_an_output_folder(dataset, tmp_path):
    """The default scores folder is RESULTS less .csv: for ``results`` that is the results file itself,
    and the message was "-o results: is a file" though no -o was given."""
    d, out = _ds(dataset, tmp_path)
    shutil.copy(dataset.parent / "res_ds-test.csv", out / "results")
    _refused(["evaluate", out / "results", "--dataset", d, "--no-vsd"], tmp_path, "without a suffix", "-o")
    _works(["evaluate", out / "results", "--dataset", d, "--no-vsd", "-o", out / "scores"])


@pytest.mark.parametrize("mapping", ["block=0", "block=007x"])
def test_obj_map_ids_are_positive(dataset, trained, tmp_path, mapping):
    d, out = _ds(dataset, tmp_path)
    args = _detect_ds(d, out, trained.path)
    args[args.index("block=1")] = mapping
    _refused(args, tmp_path, "--obj-map")


def test_export_into_a_dataset_of_another_camera_is_refused(dataset, part_stl, tmp_path):
    """The split was written beside a camera.json of another sensor, which evaluation then read."""
    from tmpl.camera import Camera
    from tmpl.train import TrainConfig, train

    d, out = _ds(dataset, tmp_path)
    cfg = TrainConfig(level=0, distances=(0.6,), inplane_range_deg=0.0, camera=Camera(1000, 1000, 639.5, 359.5, 1280, 720))
    db = train(part_stl, cfg, tmp_path / "wide.h5", workers=1).path
    _refused(["export", db, "-o", d, "--split", "wide", "--model", part_stl], tmp_path, "camera.json",
             "is not the camera", "width 1280")


@pytest.mark.parametrize("split", ["..", "a/b", "/abs/split", "."])
def test_a_split_is_a_folder_name_not_a_path(dataset, trained, tmp_path, split):
    """``export --split ..`` wrote the views beside the dataset folder, an absolute split anywhere."""
    if split.startswith("/"):
        split = str(tmp_path / "abs")
    _refused(["export", trained.path, "-o", tmp_path / "new", "--split", split], tmp_path, "--split")
    d, out = _ds(dataset, tmp_path)
    _refused(_detect_ds(d, out, trained.path, "--split", split), tmp_path, "--split")


# --- nothing left by a write that did not happen --------------------------------------------------------

def test_a_failed_write_removes_the_folders_it_made(tmp_path):
    """An output in a new folder: an interrupted or failed run left that folder behind, empty."""
    from tmpl.atomic import atomic_output, atomic_outputs
    from tmpl.recording import RecordingWriter

    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "keep.txt").write_text("x")
    with pytest.raises(RuntimeError):
        with atomic_output(tmp_path / "a" / "b" / "c" / "f.txt") as tmp:
            tmp.write_text("half")
            raise RuntimeError("disk full")
    with pytest.raises(RuntimeError):
        with atomic_outputs([tmp_path / "x" / "f.json", tmp_path / "x" / "y" / "g.png"], folders=[tmp_path / "z" / "e"]):
            raise RuntimeError("interrupted")
    with pytest.raises(RuntimeError):
        with RecordingWriter(tmp_path / "r" / "s" / "rec", {"hand": 1}, {"part": 1}):
            raise RuntimeError("bad mesh")
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == ["a", "a/keep.txt"]
    with atomic_output(tmp_path / "n" / "m" / "f.txt") as tmp:  # a write that succeeds keeps its folders
        tmp.write_text("done")
    assert (tmp_path / "n" / "m" / "f.txt").read_text() == "done"
