"""Second round of unusual inputs (session 12): files from other tools and older tmpl versions,
interruptions and write failures, the library's public boundary, CLI edges.

Same contract as test_cli_probe.py / test_bad_input.py: a bad input is one line ``tmpl: error: ...``
naming what was wrong and where, exit status 2, no traceback, nothing written; a valid but unusual
input works.  The fixtures are test_cli_probe.py's (a 2-step noise recording, a 2-image BOP split).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.test_cli_probe import _ds, _evaluate, _detect_ds, _jset, _refused, _works, dataset, recording  # noqa: F401

TG = "test_targets_bop19.json"


# --- databases written by older tmpl versions -----------------------------------------------------------

def test_a_format_1_database_of_the_first_writer_loads(trained, tmp_path):
    """The first format-1 writer (before overlays drew surface samples) kept no /model/surface: such a
    database was refused as "damaged template database (KeyError ...)"; it loads, its overlays drawn
    from the vertices; a format-2 or -3 database without it is still damaged."""
    import h5py

    from tmpl.templates import load_db

    old = Path(shutil.copy(trained.path, tmp_path / "old.h5"))
    with h5py.File(old, "r+") as f:
        del f["model/surface"], f["contours"]
        del f.attrs["contour"]
        f.attrs["format"] = 1
    db = load_db(old)
    assert db.contour_points is None and np.array_equal(db.model_surface, trained.db.model_vertices)
    res = _works(["info", old])
    assert "format 1" in res.stdout
    new = Path(shutil.copy(trained.path, tmp_path / "new.h5"))
    with h5py.File(new, "r+") as f:
        del f["model/surface"]
    _refused(["info", new], tmp_path, "new.h5", "damaged")


# --- BOP24 targets ------------------------------------------------------------------------------------

@pytest.mark.parametrize("keep", [("scene_id", "im_id"), ("scene_id", "im_id", "obj_id")])
def test_bop24_targets_without_objects_or_counts(dataset, trained, tmp_path, keep):
    """BOP24's targets may name only the image (every object in it) or leave out inst_count (as many
    as the ground truth has), as bop_toolkit reads them: "missing field 'inst_count'" before.  Detected
    and scored as the full BOP19 targets are."""
    d, out = _ds(dataset, tmp_path)
    _works(_evaluate(dataset, d, out, "--no-vsd"))
    full = json.loads((out / "scores" / "scores_bop19.json").read_text())
    _works(_detect_ds(d, out, trained.path))
    csv = (out / "r.csv").read_text()
    (d / TG).rename(d / "test_targets_bop24.json")  # found by its BOP24 name too
    _jset(d / "test_targets_bop24.json", lambda j: [{k: t[k] for k in keep} for t in j])
    shutil.rmtree(out)
    _works(_evaluate(dataset, d, out, "--no-vsd"))
    scores = json.loads((out / "scores" / "scores_bop19.json").read_text())
    assert {k: v for k, v in scores.items() if "time" not in k} == {k: v for k, v in full.items() if "time" not in k}
    _works(_detect_ds(d, out, trained.path))
    assert [ln.rsplit(",", 1)[0] for ln in (out / "r.csv").read_text().splitlines()] == \
        [ln.rsplit(",", 1)[0] for ln in csv.splitlines()]


def test_bop24_targets_read_and_refused(tmp_path):
    from tmpl.dataset.bop import Target, read_targets, write_targets

    p = tmp_path / "t.json"
    p.write_text('[{"scene_id": 1, "im_id": 2}, {"scene_id": 1, "im_id": 3, "obj_id": 4}]')
    tg = read_targets(p)
    assert tg == [Target(1, 2), Target(1, 3, 4)]
    write_targets(tg, tmp_path / "u.json")
    assert read_targets(tmp_path / "u.json") == tg
    p.write_text('[{"scene_id": 1, "im_id": 2, "inst_count": 2}]')
    with pytest.raises(Exception, match="inst_count 2 without an obj_id"):
        read_targets(p)
    p.write_text('[{"scene_id": 1, "im_id": 2, "obj_id": true}]')
    with pytest.raises(Exception, match="must be integers"):
        read_targets(p)


# --- CLI edges ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("how", ["same", "symlink", "copy"])
def test_a_database_given_twice_is_refused(recording, trained, tmp_path, how):
    """``--db X --db X`` ran with the part twice (each find matched twice, a track of two equal parts);
    two files of one part are refused as well: which one would a find of it come from?"""
    import cv2

    from tests.test_cli_probe import _rec, _track

    d, out = _rec(recording, tmp_path)
    second = {"same": trained.path, "symlink": tmp_path / "link.h5", "copy": tmp_path / "copy.h5"}[how]
    if how == "symlink":
        second.symlink_to(trained.path)
    elif how == "copy":
        shutil.copy(trained.path, second)
    words = ["--db", "a second database of part 'block'" if how == "copy" else "given twice"]
    cv2.imwrite(str(tmp_path / "img.png"), np.zeros((480, 640, 3), np.uint8))
    _refused(["detect", tmp_path / "img.png", "--db", trained.path, "--db", second, "--no-refine"], tmp_path, *words)
    _refused(_track(d, out, trained.path, "--db", second), tmp_path, *words)


def test_calibrate_without_a_single_measurement_is_refused(recording, trained, tmp_path):
    """``track --calibrate WS`` on a run that measured nothing wrote the workspace back unchanged
    (labelled calibrated) with exit status 0."""
    from tests.test_cli_probe import _rec, _track

    d, out = _rec(recording, tmp_path)
    _refused(_track(d, out, trained.path, "--calibrate", out / "ws.json"), tmp_path, "--calibrate", "no measurement",
             "nothing written")


# --- outputs onto the files of an input folder -----------------------------------------------------------

@pytest.mark.parametrize("option, target", [("-o", "000001/scene_camera.json"), ("--plot", "000002/rgb/000000.jpg"),
                                            ("--measurements", "models/m.jsonl")])
def test_track_never_writes_into_the_recordings_folders(recording, trained, tmp_path, option, target):
    """``track --plot REC/000001/rgb/000000.jpg`` replaced a recording's image with the figure, ``-o
    REC/000001/scene_camera.json`` its cameras: only recording.json and workspace.json were guarded."""
    from tests.test_cli_probe import _rec, _track

    d, out = _rec(recording, tmp_path)
    args = _track(d, out, trained.path)
    if option == "-o":
        args[args.index("-o") + 1] = d / target
    else:
        args += [option, d / target]
    _refused(args, tmp_path, option, "inside the recording's scene or models folder", "refusing to write into an input")


@pytest.mark.parametrize("name", ["camera.csv", "test/000001/r.csv"])
def test_detect_dataset_never_writes_over_the_datasets_files(dataset, trained, tmp_path, name):
    """``detect --dataset DS -o DS/camera.csv`` wrote its 2D detections over DS/camera.json (the
    JSON beside the CSV); a results file inside a scene folder is refused as well."""
    d, out = _ds(dataset, tmp_path)
    args = _detect_ds(d, out, trained.path)
    args[args.index("-o") + 1] = d / name
    _refused(args, tmp_path, "-o", "dataset file" if name == "camera.csv" else "scene or models folder")


# --- write failures -----------------------------------------------------------------------------------------

def _limited(args, limit_bytes, cwd):
    """Run ``python -m tmpl ARGS`` with a file size limit (``ulimit -f``: writes past it fail with EFBIG)."""
    import resource
    import subprocess
    import sys

    from tests.test_interrupt import ENV

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run([sys.executable, "-m", "tmpl", *map(str, args)], env=ENV, capture_output=True, text=True,
                          timeout=300, preexec_fn=limit, cwd=cwd)


def test_a_file_size_limit_while_saving_a_database_keeps_the_old_one(part_stl, tmp_path):
    """``ulimit -f`` (EFBIG) while training: HDF5 printed "Exception ignored" tracebacks for every
    object it freed, then the process died of SIGSEGV, its temporary file left beside the old database."""
    from tests.test_interrupt import TRAIN, _temporaries

    (tmp_path / "db.h5").write_bytes(b"old")
    p = _limited(["train", part_stl, "-o", tmp_path / "db.h5", "--workers", "1", *TRAIN], 16 * 1024, tmp_path)
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1 and "File too large" in err[0], (p.returncode, p.stderr[-2000:])
    assert (tmp_path / "db.h5").read_bytes() == b"old" and _temporaries(tmp_path) == []


def test_a_file_size_limit_while_writing_scores_keeps_the_old_ones(dataset, tmp_path):
    """evaluate's scores folder under ``ulimit -f``: an OSError traceback."""
    d, out = _ds(dataset, tmp_path)
    (out / "scores").mkdir()
    (out / "scores" / "scores_bop19.json").write_text("old")
    p = _limited(_evaluate(dataset, d, out, "--no-vsd"), 100, tmp_path)
    err = [ln for ln in p.stderr.splitlines() if ln.strip() and "%|" not in ln]  # less the progress bar
    assert p.returncode == 2 and len(err) == 1 and "cannot write output (File too large)" in err[0], p.stderr[-2000:]
    assert sorted(q.name for q in (out / "scores").iterdir()) == ["scores_bop19.json"]
    assert (out / "scores" / "scores_bop19.json").read_text() == "old"


# --- the library at its public boundary -------------------------------------------------------------------

@pytest.fixture(scope="module")
def lib(trained, recording):
    from tmpl.detect import DetectParams, Detector
    from tmpl.workspace import load_workspace

    return Detector([trained.db], DetectParams(refine=False)), load_workspace(recording / "workspace.json")


def _T():
    T = np.eye(4)
    T[:3, 3] = [0.6, 0.0, 0.6]
    return T


IMG = np.zeros((480, 640, 3), np.uint8)
LIBRARY_CASES = {  # each was an AttributeError, IndexError, LinAlgError or a silent wrong answer
    "detect_camera_K": (lambda det, ws, tr: det.detect(IMG, np.eye(3)), "camera: expected a tmpl.camera.Camera"),
    "detect_threshold_nan": (lambda det, ws, tr: det.detect(IMG, threshold=float("nan")), "threshold"),
    "detect_top_k_zero": (lambda det, ws, tr: det.detect(IMG, top_k=0), "top_k"),
    "detect_top_k_fraction": (lambda det, ws, tr: det.detect(IMG, top_k=1.5), "top_k"),
    "detector_params_dict": (lambda det, ws, tr: type(det)([det.parts[0].db], {"threshold": 3}), "params"),
    "camera_from_2x2_K": (lambda det, ws, tr: __import__("tmpl.camera").camera.Camera.from_K(np.eye(2), 640, 480),
                          "expected shape (3, 3)"),
    "step_frames_list": (lambda det, ws, tr: tr().step([IMG], _T()), "frames: expected a dict"),
    "step_unknown_camera": (lambda det, ws, tr: tr().step({"hnad": IMG}, _T()), "no camera 'hnad' in the workspace"),
    "step_T_nan": (lambda det, ws, tr: tr().step({"hand": IMG}, np.full((4, 4), np.nan)), "T_base_hand"),
    "step_T_3x3": (lambda det, ws, tr: tr().step({"hand": IMG}, np.eye(3)), "T_base_hand: expected shape (4, 4)"),
    "step_T_scaled": (lambda det, ws, tr: tr().step({"hand": IMG}, 2 * np.eye(4)), "T_base_hand: not a rotation"),
    "step_stamp_nan": (lambda det, ws, tr: tr().step({"hand": IMG}, _T(), float("nan")), "stamp"),
    "step_cameras_K": (lambda det, ws, tr: tr().step({"hand": IMG}, _T(), cameras={"hand": np.eye(3)}),
                       "cameras['hand']"),
    "tracker_workspace_dict": (lambda det, ws, tr: type(tr())(det, {"cameras": {}}), "workspace"),
    "tracker_detector_path": (lambda det, ws, tr: type(tr())("db.h5", ws), "detector"),
    "measurement_R_nan": (lambda det, ws, tr: _meas(R_cam_obj=np.full((3, 3), np.nan)), "R_cam_obj"),
    "measurement_R_scaled": (lambda det, ws, tr: _meas(R_cam_obj=2 * np.eye(3)), "not a rotation"),
    "measurement_t_2": (lambda det, ws, tr: _meas(t_cam_obj=[0.0, 0.5]), "t_cam_obj: expected shape (3,)"),
    "measurement_score_nan": (lambda det, ws, tr: _meas(score=float("nan")), "score"),
    "estimator_workspace_dict": (lambda det, ws, tr: _estimator({"cameras": {}}), "workspace"),
    "estimator_detections_none": (lambda det, ws, tr: _estimator(ws).update([None]), "list of Measurement"),
    "kalman_shapes": (lambda det, ws, tr: _kf([0.0, 0.0], [[1.0]]), "covariance P (n, n)"),
    "kalman_nan": (lambda det, ws, tr: _kf([np.nan], [[1.0]]), "NaN"),
    "ukf_zero_quaternion": (lambda det, ws, tr: _ukf([0, 0, 0, 0], np.eye(3)), "non-zero quaternion"),
    "ukf_2x2": (lambda det, ws, tr: _ukf([1, 0, 0, 0], np.eye(2)), "P (3, 3)"),
}


def _kf(x, P):
    from tmpl.estimation.kalman import KalmanFilter

    return KalmanFilter(x, P)


def _ukf(q, P):
    from tmpl.estimation.quat_ukf import QuatUKF

    return QuatUKF(q, P)


def _meas(**kw):
    from tmpl.estimation.types import Measurement

    return Measurement(**{"camera": "left", "object": "block", "score": 80.0, "R_cam_obj": np.eye(3),
                          "t_cam_obj": np.array([0.0, 0.0, 0.5]), **kw})


def _estimator(ws):
    from tmpl.estimation.estimators import BaseEstimator

    return BaseEstimator(ws)


@pytest.mark.parametrize("case", sorted(LIBRARY_CASES))
def test_the_library_refuses_bad_arguments_with_an_input_error(lib, case):
    from tmpl.errors import InputError
    from tmpl.pipeline import TrackParams, Tracker

    det, ws = lib
    call, words = LIBRARY_CASES[case]
    with pytest.raises(InputError) as e:
        call(det, ws, lambda: Tracker(det, ws, TrackParams()))
    assert words in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_the_library_accepts_what_it_documents(lib):
    """One path for the databases, one part's name as a string, a list for T_base_hand and R: accepted."""
    from tmpl.detect import Detector
    from tmpl.pipeline import TrackParams, Tracker

    det, ws = lib
    assert Detector(str(det.parts[0].db.path)).parts[0].db.name == "block"  # was read as one-letter paths
    assert det.detect(IMG, objects="block") == det.detect(IMG, objects=["block"])  # was its letters
    Tracker(det, ws, TrackParams()).step({"hand": IMG, "left": None}, _T().tolist(), 0.5)
    m = _meas(R_cam_obj=np.eye(3).tolist(), score=100)
    assert m.R_cam_obj.dtype == np.float64 and m.t_cam_obj.shape == (3,)


def test_track_refuses_a_database_of_a_part_the_recording_does_not_hold(recording, trained, tmp_path):
    """A database of another part ran the whole recording to 0 measurements and exit status 0."""
    import h5py

    from tests.test_cli_probe import _rec, _track

    d, out = _rec(recording, tmp_path)
    other = Path(shutil.copy(trained.path, tmp_path / "flange.h5"))
    with h5py.File(other, "r+") as f:
        f.attrs["model_name"] = "flange"
    _refused(_track(d, out, other), tmp_path, "--db", "part 'flange' is not among the recording's objects (block)")
    _refused(_track(d, out, trained.path, "--db", other, "--object", "flange"), tmp_path, "--object flange")


@pytest.mark.parametrize("kwargs, words", [
    ({"level": -1}, "TrainConfig.level"), ({"distances": (float("nan"),)}, "TrainConfig.distances"),
    ({"distances": "0.3"}, "TrainConfig.distances"), ({"inplane_step_deg": 0}, "TrainConfig.inplane_step_deg"),
    ({"units": "inch"}, "TrainConfig.units"), ({"sphere": "lower"}, "TrainConfig.sphere"),
    ({"camera": {"fx": 500}}, "TrainConfig.camera")])
def test_train_config_refuses_what_the_cli_refuses(kwargs, words):
    """TrainConfig took a level of -1, a NaN or text distance, an in-plane step of 0 (the CLI checks
    them; the library did not)."""
    from tmpl.errors import InputError
    from tmpl.train import TrainConfig

    with pytest.raises(InputError, match=words):
        TrainConfig(**kwargs)
    assert TrainConfig(distances=[0.3, 0.4]).distances == (0.3, 0.4)


@pytest.mark.parametrize("workers", [0, -1, 1.5])
def test_train_refuses_a_worker_count_that_is_not_positive(part_stl, workers):
    """``train(..., workers=0)`` (and -1, 1.5) trained on one worker in silence."""
    from tmpl.errors import InputError
    from tmpl.train import TrainConfig, train

    with pytest.raises(InputError, match="workers"):
        train(part_stl, TrainConfig(level=0, distances=(0.3,), inplane_range_deg=0.0), workers=workers)
    with pytest.raises(InputError, match="config: expected a TrainConfig"):
        train(part_stl, {"level": 0}, workers=1)


def test_obj_map_of_one_name_twice_is_refused(dataset, trained, tmp_path):
    """``--obj-map block=1 --obj-map block=2`` kept one of the two in silence."""
    d, out = _ds(dataset, tmp_path)
    _refused([*_detect_ds(d, out, trained.path), "--obj-map", "block=2"], tmp_path, "--obj-map block=2",
             "mapped twice (block=1, then block=2)")
    _works([*_detect_ds(d, out, trained.path), "--obj-map", "block=1"])  # the same mapping again is no conflict


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
@pytest.mark.parametrize("command", ["info", "fuse"])
def test_a_full_standard_output_is_one_line(trained, tmp_path, command):
    """``tmpl info DB > /dev/full`` (stdout on a full disk) was a 20-line OSError traceback, exit 1;
    fuse's estimates file is written all the same."""
    import subprocess
    import sys

    from tests.test_interrupt import ENV
    from tmpl.formats import write_json_atomic, write_jsonl_atomic
    from tmpl.sim.cell import default_workspace, simulate_approach, steps_to_records

    if command == "info":
        args = ["info", trained.path]
    else:
        ws = default_workspace()
        write_json_atomic(ws.to_dict(), tmp_path / "ws.json")
        write_jsonl_atomic(steps_to_records(simulate_approach(ws, 3, np.random.default_rng(1)).steps), tmp_path / "m.jsonl")
        args = ["fuse", tmp_path / "m.jsonl", "--workspace", tmp_path / "ws.json", "-o", tmp_path / "e.jsonl"]
    with open("/dev/full", "w") as full:
        p = subprocess.run([sys.executable, "-m", "tmpl", *map(str, args)], env=ENV, stdout=full, stderr=subprocess.PIPE,
                           text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.strip() == "tmpl: error: standard output: cannot write (No space left on device)", \
        (p.returncode, p.stderr[-1500:])
    assert command == "info" or (tmp_path / "e.jsonl").stat().st_size > 0


@pytest.mark.parametrize("name", ["", " ", "le\nft"])
def test_a_workspace_camera_needs_a_name(tmp_path, name):
    """A camera named "" (or a line break) was accepted: "camera '' skips step 3"."""
    from tmpl.errors import InputError
    from tmpl.sim.cell import default_workspace
    from tmpl.workspace import load_workspace

    d = default_workspace().to_dict()
    d["cameras"][name] = d["cameras"].pop(next(n for n in d["cameras"] if n != "hand"))
    (tmp_path / "ws.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="is not a camera name"):
        load_workspace(tmp_path / "ws.json")
