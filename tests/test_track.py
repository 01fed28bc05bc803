"""`tmpl simulate` + `tmpl track` end to end on a short, small recording; the recording layout; the
tracker's choice among candidates; bad recordings refused in one line."""

import json
from dataclasses import replace
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from tmpl.camera import Camera
from tmpl.cli import app
from test_cli_fuse import refused
from tmpl.formats import write_json_atomic
from tmpl.frames import exp_so3, invert_T, make_T, rotation_angle
from tmpl.sim.cell import camera_looking_at, isotropic_workspace

SMALL = Camera(fx=572.4114 / 2, fy=573.57043 / 2, cx=159.5, cy=119.5, width=320, height=240)
TARGET = np.array([0.6, 0.0, 0.0125])


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def small_workspace():
    """The paper's three cameras at 320x240, the fixed ones 0.3 m from the part; the isotropic sigmas
    tmpl calibrated on coarse poses (loose enough for this small setup's coarse finds)."""
    left = camera_looking_at(TARGET + 0.3 * np.array([0.16, 0.61, 0.77]), TARGET)
    torso = camera_looking_at(TARGET + 0.3 * np.array([-0.7, -0.1, 0.7]), TARGET)
    return isotropic_workspace({"hand": None, "left": left, "torso": torso}, (0.02, 0.02, 0.1), 0.25, 0.001, 0.001,
                               SMALL.to_dict(), "small workspace")


@pytest.fixture(scope="module")
def small_db(part_stl, tmp_path_factory):
    """The fixture part trained for the 320x240 camera at the distances of the run."""
    from tmpl.train import TrainConfig, train

    cfg = TrainConfig(level=1, distances=(0.28, 0.33), inplane_step_deg=15.0, inplane_range_deg=15.0, camera=SMALL)
    return train(part_stl, cfg, tmp_path_factory.mktemp("db") / "block.h5", workers=1).path


@pytest.fixture(scope="module")
def recording(part_stl, tmp_path_factory):
    """Six steps of the rendered cell, the hand camera approaching from 0.36 to 0.28 m."""
    d = tmp_path_factory.mktemp("rec")
    write_json_atomic(small_workspace().to_dict(), d / "ws.json")
    res = invoke("simulate", part_stl, "-o", d / "rec", "--workspace", d / "ws.json", "--steps", 6,
                 "--start", 0.36, "--end", 0.28, "--image-format", "png", "--no-progress")
    assert res.exit_code == 0, res.output
    assert "6 steps x 3 cameras" in res.stdout
    return d / "rec"


def test_simulate_writes_the_recording_layout(recording):
    meta = json.loads((recording / "recording.json").read_text())
    assert meta["format"] == 1 and meta["cameras"] == {"hand": 1, "left": 2, "torso": 3}
    assert meta["objects"] == {"block": 1} and len(meta["stamps"]) == 6
    assert np.allclose(np.diff(meta["stamps"]), 1 / 30)
    for sid in ("000001", "000002", "000003"):
        for f in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json", "rgb/000005.png", "depth/000005.png",
                  "mask_visib/000005_000000.png"):
            assert (recording / sid / f).is_file(), f
    assert (recording / "workspace.json").is_file() and (recording / "models" / "obj_000001.ply").is_file()
    info = json.loads((recording / "000001" / "scene_gt_info.json").read_text())["5"][0]
    assert 0.5 < info["visib_fract"] <= 1.0 and info["px_count_visib"] > 100


def test_recording_reader_gives_truth_and_kinematics(recording):
    from tmpl.recording import open_recording
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    rec = open_recording(recording, ws)
    assert len(rec) == 6 and list(rec.cameras) == ["hand", "left", "torso"]
    img = rec.image("hand", 3)
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    assert rec.camera("hand", 3, img.shape) == SMALL
    # Fixed cameras: the workspace's calibration at every step; truth is the same T_base_obj from each.
    assert np.allclose(invert_T(rec.T_cam_base("left", 4)), ws.cameras["left"].T_base_cam, atol=1e-6)
    T_left = invert_T(rec.T_cam_base("left", 2)) @ rec.truth_cam("left", 2, 1)
    T_torso = invert_T(rec.T_cam_base("torso", 2)) @ rec.truth_cam("torso", 2, 1)
    assert np.allclose(T_left, T_torso, atol=1e-5) and np.allclose(rec.truth(2, 1), T_left, atol=1e-5)
    # The hand's kinematics carry the arm's error: a few mm, not zero.
    T_hand = invert_T(rec.T_cam_base("hand", 2)) @ rec.truth_cam("hand", 2, 1)
    assert 1e-5 < np.linalg.norm(T_hand[:3, 3] - T_left[:3, 3]) < 0.02
    # The part rests on the table (z = 0 is the table top) and the hand approaches it.
    assert abs(T_left[2, 3]) < 0.05
    z = [rec.truth_cam("hand", k, 1)[2, 3] for k in range(6)]
    assert z[0] > z[-1]


def test_recording_round_trip_png_jpeg_and_missing_images(tmp_path, rng):
    from tmpl.recording import ImageUnavailable, RecordingWriter, open_recording

    yy, xx = np.mgrid[:40, :50]
    img = np.stack([4 * xx, 5 * yy, 120 + 0 * xx], -1).astype(np.uint8)
    T0 = make_T(exp_so3([0.1, -0.2, 0.3]), [0.1, 0.2, 0.9])
    Tobj = make_T(exp_so3([0.5, 0.1, -0.3]), [0.01, -0.02, 0.5])
    K = Camera(fx=60.0, fy=60.0, cx=24.5, cy=19.5, width=50, height=40).K
    for suffix in (".png", ".jpg"):
        with RecordingWriter(tmp_path / f"r{suffix}", {"a": 1, "b": 7}, {"p": 3}, suffix) as w:
            for k in range(3):
                w.add_step(0.5 * k)
                w.add_image("a", k, img if k != 1 else None, K, T0, truth=[(3, Tobj)])
                w.add_image("b", k, img, K, T0)
            w.close()
        rec = open_recording(tmp_path / f"r{suffix}")
        assert np.allclose(rec.stamps, [0, 0.5, 1.0]) and rec.objects == {"p": 3}
        assert np.allclose(rec.T_cam_base("a", 2), T0, atol=1e-9)
        assert np.allclose(rec.truth_cam("a", 0, 3), Tobj, atol=1e-9)
        assert np.allclose(rec.truth(0, 3), invert_T(T0) @ Tobj, atol=1e-9)
        got = rec.image("b", 2)
        assert got.shape == img.shape
        assert (np.array_equal(got, img) if suffix == ".png" else np.abs(got.astype(int) - img).mean() < 4)
        with pytest.raises(ImageUnavailable, match="000001.png: no image"):
            rec.image("a", 1)
        assert not list(tmp_path.glob("*.tmp-*"))


def test_track_end_to_end_and_fuse_reproduces_it(recording, small_db, tmp_path):
    est, meas = tmp_path / "est.jsonl", tmp_path / "meas.jsonl"
    res = invoke("track", recording, "--db", small_db, "-o", est, "--measurements", meas, "--truth",
                 "--plot", tmp_path / "fig.png", "--no-progress")
    assert res.exit_code == 0, res.output
    lines = est.read_text().splitlines()
    assert len(lines) == 6 and json.loads(lines[-1])["fused"] is not None
    assert "std fused" in res.stdout and "hand measurements" in res.stdout and "steps/s" in res.stdout
    assert (tmp_path / "fig.png").stat().st_size > 10_000
    recs = [json.loads(x) for x in meas.read_text().splitlines()]
    assert len(recs) == 6 and all("significance" in d for r in recs for d in r["detections"])
    assert max(len({d["camera"] for d in r["detections"]}) for r in recs) >= 2
    # The fixed cameras' joint measurements (TrackParams.joint, format-2 lines) are among what
    # `tmpl fuse` reproduces below.
    assert sum(r.get("format") == 2 and "joint" in r for r in recs) >= 3
    # The fused estimate lies near the truth (a coarse template pose: centimetres, degrees).
    truth = _truth(recording)
    last = json.loads(lines[-1])["fused"]
    assert np.linalg.norm(np.array(last["t"]) - truth[:3, 3]) < 0.05
    # The eye-in-hand camera's measurements scored in the base frame, through the kinematics the
    # measurements file records (the arm's error included), as the estimates are scored.
    ts, rs = [], []
    for r in recs[3:]:
        for d in r["detections"]:
            if d["camera"] == "hand":
                T = np.array(r["T_base_hand"]) @ make_T(np.array(d["R_cam_obj"]), d["t_cam_obj"])
                ts.append(1000 * np.linalg.norm(T[:3, 3] - truth[:3, 3]))
                rs.append(np.rad2deg(rotation_angle(T[:3, :3], truth[:3, :3])))
    row = next(ln for ln in res.stdout.splitlines() if ln.strip().startswith("hand in the base frame"))
    assert ts and np.allclose([float(x) for x in row.split()[5:7]], [np.median(ts), np.median(rs)], atol=0.06)
    assert not any(ln.strip().startswith(("left in the base", "torso in the base")) for ln in res.stdout.splitlines())
    # Each estimate's line gives its median NEES over the last half (6-dof, position, orientation):
    # that of the estimates written, against the truth.
    from tmpl.estimation.report import nees
    from tmpl.estimation.types import PoseEstimate, StepEstimate

    def pose(d):
        return None if d is None else PoseEstimate(*(np.array(d[k], float) for k in ("t", "q", "P_t", "P_v")))

    ests = [StepEstimate(r["k"], r["stamp"], pose(r["base"]), pose(r["hand"]), pose(r["fused"]))
            for r in map(json.loads, lines)]
    for key, label in (("base", "estimate I (base)"), ("fused", "fused")):
        e = nees(ests[3:], key, truth)
        e = e[np.isfinite(e).all(axis=1)]
        row = next(ln for ln in res.stdout.splitlines() if ln.strip().startswith(label + " "))
        got = [float(x.split()[-1]) for x in row.split("NEES median ")[1].split(";")[0].split(",")]
        np.testing.assert_allclose(got, [np.median(e.sum(1)), np.median(e[:, 0]), np.median(e[:, 1])], atol=0.051)
    # `tmpl fuse` on the measurements fed reproduces the estimates exactly.
    res = invoke("fuse", meas, "--workspace", recording / "workspace.json", "-o", tmp_path / "est2.jsonl")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "est2.jsonl").read_text() == est.read_text()


def _truth(recording):
    from tmpl.recording import open_recording

    return open_recording(recording).truth(0, 1)


@pytest.fixture(scope="module")
def wrong_part_images(tmp_path_factory):
    """The same cell with a cylinder in place of the part: what a camera seeing a wrong part films."""
    import trimesh

    from tmpl.sim.cell3d import CellConfig, simulate_cell

    d = tmp_path_factory.mktemp("wrong")
    trimesh.creation.cylinder(radius=22, height=30, sections=32).export(d / "cyl.stl")
    res = simulate_cell(d / "cyl.stl", d / "rec", CellConfig(steps=6, start_m=0.36, end_m=0.28, image_format="png"), small_workspace())
    return res.path


def test_a_camera_dropping_frames_and_another_seeing_a_wrong_part(recording, small_db, wrong_part_images, tmp_path):
    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    (rec / "000002" / "rgb" / "000002.png").unlink()                  # left: no image at step 2
    (rec / "000002" / "rgb" / "000004.png").write_bytes(b"not a png")  # left: unreadable at step 4
    shutil.rmtree(rec / "000003" / "rgb")                               # torso films the wrong part
    shutil.copytree(wrong_part_images / "000003" / "rgb", rec / "000003" / "rgb")
    meas = tmp_path / "meas.jsonl"
    res = invoke("track", rec, "--db", small_db, "-o", tmp_path / "est.jsonl", "--measurements", meas,
                 "--truth", "--no-progress")
    assert res.exit_code == 0, res.output
    warnings = [ln for ln in res.stderr.splitlines() if ln.startswith("tmpl: warning:")]
    assert len(warnings) == 2, res.stderr
    assert "000002/rgb/000002.png: no image; camera 'left' skips step 2" in warnings[0]
    assert "000002/rgb/000004.png" in warnings[1] and "skips step 4" in warnings[1]
    recs = [json.loads(x) for x in meas.read_text().splitlines()]
    assert not any(d["camera"] == "left" for k in (2, 4) for d in recs[k]["detections"])
    # Whatever the torso camera reports of a part it does not see, the gate keeps the estimates near
    # the truth (this small setup gives centimetre-level coarse poses).
    assert "rejected by the gate" in res.stdout
    truth = _truth(recording)
    last = json.loads((tmp_path / "est.jsonl").read_text().splitlines()[-1])
    assert np.linalg.norm(np.array(last["base"]["t"]) - truth[:3, 3]) < 0.05
    assert np.linalg.norm(np.array(last["fused"]["t"]) - truth[:3, 3]) < 0.08


def test_bad_recordings_are_refused_in_one_line_and_nothing_is_written(recording, small_db, tmp_path):
    out = tmp_path / "never.jsonl"

    def track(rec, *extra):
        return invoke("track", rec, "--db", small_db, "-o", out, "--no-progress", *extra)

    def copy(name):
        shutil.copytree(recording, tmp_path / name)
        return tmp_path / name

    r = copy("no_meta")
    (r / "recording.json").unlink()
    refused(track(r), "no_meta", "not a recording (no recording.json)")
    r = copy("no_scene_camera")
    (r / "000002" / "scene_camera.json").unlink()
    refused(track(r), "000002/scene_camera.json", "camera 'left'")
    r = copy("unknown_camera")
    meta = json.loads((r / "recording.json").read_text())
    meta["cameras"] = {"hand": 1, "right": 2, "torso": 3}
    (r / "recording.json").write_text(json.dumps(meta))
    refused(track(r), "right", "not in the workspace")
    r = copy("moved_camera")
    ws = json.loads((r / "workspace.json").read_text())
    ws["cameras"]["torso"]["T_base_cam"][0][3] += 0.01
    (r / "workspace.json").write_text(json.dumps(ws))
    refused(track(r), "torso", "10.0 mm", "workspace")
    refused(track(tmp_path / "absent"), "recording folder not found")
    refused(invoke("track", recording, "--db", small_db, "-o", out, "--workspace", tmp_path / "nows.json"),
            "nows.json")
    assert not out.exists() and not list(tmp_path.glob("*.tmp-*"))


class _StubPart:
    def __init__(self, db):
        self.db = db


class _StubDB:
    name = "p"
    model_centre = np.zeros(3)
    diameter = 0.05
    camera = SMALL


class _PlantedDetector:
    """Detections planted per call: a list of (R, t, significance) per step, best first."""

    def __init__(self, plan):
        from tmpl.detect import DetectParams

        self.parts = [_StubPart(_StubDB())]
        self.plan, self.calls, self.params_seen = plan, [], []
        self.params = DetectParams()

    def detect(self, image, camera, top_k=10, threshold=None, params=None):
        from tmpl.detect import Detection

        self.calls.append(camera.width)
        self.params_seen.append(params)
        out = [Detection("p", 0, 90.0, np.array([0, 0, 10, 10.0]), R, t, np.zeros(2), z)
               for R, t, z in self.plan.pop(0)]
        return out[:top_k]


def test_tracker_chooses_the_candidate_the_gate_accepts_best():
    """Step 0: the most significant detection initialises; later a wrong template ranked first
    loses to the right one ranked second; a region is searched once tracking."""
    from tmpl.pipeline import TrackParams, Tracker

    ws = isotropic_workspace({"hand": None}, 0.01, 0.02, 0.001, 0.001, SMALL.to_dict())
    R, t = exp_so3([0.3, 0.2, 0.1]), np.array([0.0, 0.0, 0.3])
    wrong = (exp_so3([2.0, 0.0, 0.0]) @ R, t + [0.05, 0.0, 0.0], 30.0)
    plan = [[(R, t, 20.0)]] + [[wrong, (R, t + 0.001 * k, 18.0)] for k in range(1, 5)]
    det = _PlantedDetector(plan)
    tracker = Tracker(det, ws, TrackParams(region_max_fraction=1.0))
    img = np.zeros((240, 320, 3), np.uint8)
    for k in range(5):
        out = tracker.step({"hand": img}, np.eye(4), 0.1 * k)
        (m,) = out.step.detections
        assert np.allclose(m.R_cam_obj, R) and m.significance in (20.0, 18.0), k
        assert out.accepted == {"hand"}
    assert det.calls[0] == 320 and all(w < 320 for w in det.calls[1:])  # whole image, then a region
    # the whole image with the detector's own refinement, each region with TrackParams' lighter one
    assert det.params_seen[0] is None
    p = TrackParams()
    assert all((q.refine_top, q.refine_alternatives, q.refine_keep) ==
               (p.region_refine_top, p.region_refine_alternatives, p.region_refine_keep) for q in det.params_seen[1:])


def test_a_fixed_camera_whose_finds_the_gate_rejects_keeps_its_region_while_another_holds_the_pose():
    """Two fixed cameras: the torso camera's only find is off by 5 cm from step 1 on, so the gate
    rejects it at every step, while the left camera's true finds keep estimator I's pose.  The
    torso camera keeps searching a region about the prediction (its whole image found the same at
    several times the cost); once the left camera's finds are rejected too, both search their
    whole images again after ``lost_after`` steps."""
    from tmpl.pipeline import TrackParams, Tracker

    T_base_obj = make_T(np.eye(3), TARGET)
    T_base_cam = {"left": camera_looking_at(TARGET + 0.3 * np.array([0.16, 0.61, 0.77]), TARGET),
                  "torso": camera_looking_at(TARGET + 0.3 * np.array([-0.7, -0.1, 0.7]), TARGET)}
    ws = isotropic_workspace(T_base_cam, 0.01, 0.02, 0.001, 0.001, SMALL.to_dict())

    def seen(name, shift=0.0):
        T = invert_T(T_base_cam[name]) @ T_base_obj
        return [(T[:3, :3], T[:3, 3] + [shift, 0.0, 0.0], 20.0)]

    p = TrackParams(region_max_fraction=1.0)
    lost = 7 + p.lost_after  # the first step after lost_after steps in which estimator I accepted nothing
    steps = lost + 1
    plan = []
    for k in range(steps):
        plan.append(seen("left", 0.0 if k < 7 else 0.05))  # the left camera's finds go wrong at step 7
        plan.append(seen("torso", 0.0 if k == 0 else 0.05))
    plan_copy = [list(x) for x in plan]
    det = _PlantedDetector(plan)
    tracker = Tracker(det, ws, p)
    img = np.zeros((240, 320, 3), np.uint8)
    searched = []
    for k in range(steps):
        out = tracker.step({"left": img, "torso": img}, None, 0.1 * k)
        searched.append(out.regions)
        if k < lost:
            assert ("torso" in out.accepted) == (k == 0), k
            assert ("left" in out.accepted) == (k < 7), k
    # the torso camera: a region at every step while the left camera holds the pose, ...
    assert all(searched[k]["torso"] is not None for k in range(1, lost))
    # ... and both whole images once estimator I has accepted nothing for lost_after steps
    assert searched[lost]["torso"] is None and searched[lost]["left"] is None
    # held_region=False: the whole image once the torso camera's own finds were rejected lost_after times
    det = _PlantedDetector([list(x) for x in plan_copy])
    tracker = Tracker(det, ws, replace(p, held_region=False))
    searched = [tracker.step({"left": img, "torso": img}, None, 0.1 * k).regions for k in range(lost)]
    assert searched[1 + p.lost_after]["torso"] is None and searched[1 + p.lost_after]["left"] is not None


def test_a_camera_without_a_pose_of_its_own_searches_about_the_other_estimators_confident_pose():
    """The eye-in-hand camera finds nothing at first while the fixed camera's finds give
    estimator I a pose: once that pose is confident the hand camera searches a region about it
    (mapped through the kinematics), not its whole image; with the fixed camera's finds gone for
    ``lost_after`` steps, its whole image again."""
    from tmpl.pipeline import TrackParams, Tracker

    T_base_obj = make_T(np.eye(3), TARGET)
    T_base_left = camera_looking_at(TARGET + 0.3 * np.array([0.16, 0.61, 0.77]), TARGET)
    T_base_hand = camera_looking_at(TARGET + 0.3 * np.array([-0.7, -0.1, 0.7]), TARGET)
    ws = isotropic_workspace({"hand": None, "left": T_base_left}, 0.01, 0.02, 0.001, 0.001, SMALL.to_dict())
    T = invert_T(T_base_left) @ T_base_obj
    p = TrackParams(region_max_fraction=1.0)
    found = 8  # the left camera's finds stop at this step
    steps = found + p.lost_after + 1
    plan = []
    for k in range(steps):
        plan.append([])  # the hand camera (first in the workspace) finds nothing
        plan.append([(T[:3, :3], T[:3, 3], 20.0)] if k < found else [])
    det = _PlantedDetector(plan)
    tracker = Tracker(det, ws, p)
    img = np.zeros((240, 320, 3), np.uint8)
    searched = [tracker.step({"hand": img, "left": img}, T_base_hand, 0.1 * k).regions for k in range(steps)]
    assert tracker.hand.filter.estimate() is None  # the hand camera never had a pose of its own
    assert searched[0]["hand"] is None  # no pose anywhere yet
    confident = [k for k in range(1, found) if searched[k]["hand"] is not None]
    assert confident and confident == list(range(confident[0], found)), confident
    # the region holds the part's projection into the hand camera
    x0, y0, w, h = searched[found - 1]["hand"]
    u, v = SMALL.project((invert_T(T_base_hand) @ T_base_obj)[:3, 3][None])[0]
    assert x0 <= u <= x0 + w and y0 <= v <= y0 + h
    assert searched[found + p.lost_after]["hand"] is None


def test_a_lost_camera_searches_about_the_other_estimators_confident_pose():
    """The eye-in-hand camera is its estimator's only camera: once it has found nothing for
    ``lost_after`` steps its own track is lost, and it searches a region about estimator I's
    confident pose (the left camera holds it), not its whole image; once the left camera's finds
    stop too, for ``lost_after`` steps, its whole image."""
    from tmpl.pipeline import TrackParams, Tracker

    T_base_obj = make_T(np.eye(3), TARGET)
    T_base_left = camera_looking_at(TARGET + 0.3 * np.array([0.16, 0.61, 0.77]), TARGET)
    T_base_hand = camera_looking_at(TARGET + 0.3 * np.array([-0.7, -0.1, 0.7]), TARGET)
    ws = isotropic_workspace({"hand": None, "left": T_base_left}, 0.01, 0.02, 0.001, 0.001, SMALL.to_dict())
    T_l, T_h = invert_T(T_base_left) @ T_base_obj, invert_T(T_base_hand) @ T_base_obj
    p = TrackParams(region_max_fraction=1.0)
    astray, found = 3, 16  # the hand camera's finds stop at this step, the left's at that
    steps = found + p.lost_after + 1
    plan = []
    for k in range(steps):
        plan.append([(T_h[:3, :3], T_h[:3, 3], 20.0)] if k < astray else [])
        plan.append([(T_l[:3, :3], T_l[:3, 3], 20.0)] if k < found else [])
    det = _PlantedDetector(plan)
    tracker = Tracker(det, ws, p)
    img = np.zeros((240, 320, 3), np.uint8)
    out = [tracker.step({"hand": img, "left": img}, T_base_hand, 0.1 * k) for k in range(steps)]
    assert all("hand" in out[k].accepted for k in range(1, astray))
    assert tracker.hand.filter.ready
    lost = astray + p.lost_after  # the hand camera's first step with its track lost
    assert all(out[k].regions["hand"] is not None for k in range(1, found)), [o.regions["hand"] for o in out]
    x0, y0, w, h = out[lost + 1].regions["hand"]  # about the part's true projection (estimator I's pose)
    u, v = SMALL.project(T_h[:3, 3][None])[0]
    assert x0 <= u <= x0 + w and y0 <= v <= y0 + h
    assert out[found + p.lost_after].regions["hand"] is None


def test_noise_law_against_the_conventions_text():
    """CONVENTIONS.md: a camera's sigmas hold at reference_m and scale as (z / reference_m) **
    exponent (z the measured depth); the estimators' notes: times (significance_ref / significance)
    ** significance_exponent where the detector gives a significance, else (100 / score) **
    score_exponent.  Written out here, not taken from the library."""
    from tmpl.estimation.estimators import BaseEstimator, EstimatorParams
    from tmpl.estimation.types import Measurement
    from tmpl.workspace import workspace_from_dict

    R_bc = exp_so3([0.4, -0.3, 1.0])
    ws = workspace_from_dict({"format": 1, "cameras": {"c": {
        "mount": "fixed", "T_base_cam": make_T(R_bc, [1, 2, 3]).tolist(), "sigma_t": [0.01, 0.02, 0.03],
        "sigma_v": [0.004, 0.005, 0.006]}}, "process": {"hand": {"sigma_t": [0] * 3, "sigma_v": [0] * 3},
        "base": {"sigma_t": [0] * 3, "sigma_v": [0] * 3}}, "noise_distance": {"reference_m": 0.8, "exponent": 2.0}})
    params = EstimatorParams(significance_ref=20.0, significance_exponent=1.0, score_exponent=1.0)
    est = BaseEstimator(ws, params)
    for z, score, sig in [(0.4, 80.0, 10.0), (1.6, 50.0, 40.0), (0.8, 100.0, float("nan")), (1.2, 64.0, float("nan"))]:
        m = Measurement("c", "p", score, np.eye(3), np.array([0.01, 0.02, z]), sig)
        quality = 20.0 / sig if sig == sig else 100.0 / score
        factor = (z / 0.8) ** 2 * quality
        want_t = R_bc @ np.diag((np.array([0.01, 0.02, 0.03]) * factor) ** 2) @ R_bc.T
        want_v = R_bc @ np.diag((np.array([0.004, 0.005, 0.006]) * factor) ** 2) @ R_bc.T
        _, _, got_t, got_v = est.measurement(m)
        assert np.allclose(got_t, want_t, rtol=1e-10, atol=0) and np.allclose(got_v, want_v, rtol=1e-10, atol=0)


def test_hand_filter_is_consistent_with_noise_drawn_by_the_conventions_law():
    """Measurements drawn here with sigma = sigma_ref * (z / reference_m) ** exponent (exponent 2, depths
    0.3-1.5 m, the camera moving along its optical axis): the hand estimator's position NEES averages
    3 (chi-square, 3 dof) within its 99 % band; a wrong distance law in the filter leaves it."""
    from tmpl.estimation.estimators import EstimatorParams, HandEstimator
    from tmpl.estimation.types import Measurement, Step
    from tmpl.workspace import workspace_from_dict

    rng = np.random.default_rng(7)
    sig_t, sig_v, ref, expo = np.array([0.01, 0.01, 0.02]), np.array([0.01, 0.01, 0.01]), 1.0, 2.0
    ws = workspace_from_dict({"format": 1, "cameras": {"hand": {"mount": "eye_in_hand", "sigma_t": sig_t.tolist(),
                                                                 "sigma_v": sig_v.tolist()}},
                              "process": {"hand": {"sigma_t": [1e-9] * 3, "sigma_v": [1e-9] * 3},
                                          "base": {"sigma_t": [1e-9] * 3, "sigma_v": [1e-9] * 3}},
                              "noise_distance": {"reference_m": ref, "exponent": expo}})
    p_base = np.array([0.02, -0.01, 0.0])
    nees = []
    for run in range(40):
        est = HandEstimator(ws, EstimatorParams(gate_chi2=np.inf, score_exponent=0.0))
        R_true = exp_so3(rng.normal(size=3))
        for k in range(30):
            z = 0.3 + 1.2 * ((k * 7 + run) % 30) / 29
            T_base_hand = make_T(np.eye(3), [0.0, 0.0, -z])   # looking along +z at the part, z away
            t_true = p_base + [0.0, 0.0, z]
            s = (z / ref) ** expo                              # the law, from the CONVENTIONS text
            m = Measurement("hand", "p", 100.0, exp_so3(rng.normal(size=3) * sig_v * s) @ R_true,
                            t_true + rng.normal(size=3) * sig_t * s)
            e = est.step(Step(k, float(k), T_base_hand, [m]))
        err = e.t - t_true
        nees.append(err @ np.linalg.solve(e.P_t, err))
    # the mean of 40 chi-square(3) draws lies within [2.2, 4.0] with about 99 % probability
    assert 2.2 < np.mean(nees) < 4.0, np.mean(nees)


def test_recording_reads_bop_rounded_rotations_and_canonicalises_them(tmp_path):
    """BOP files round their matrices (LM-O's truth is off orthonormal by ~2e-3): read, projected
    onto the nearest rotation; a matrix that is no rotation at all is refused in one line."""
    from tmpl.errors import InputError
    from tmpl.recording import RecordingWriter, open_recording

    with RecordingWriter(tmp_path / "r", {"a": 1}, {"p": 1}) as w:
        w.add_step(0.0)
        w.add_image("a", 0, None, SMALL.K, np.eye(4))
        w.close()
    sc = tmp_path / "r" / "000001" / "scene_camera.json"
    rec = json.loads(sc.read_text())
    R = exp_so3([0.3, 0.2, -0.1]) * 1.002
    rec["0"]["cam_R_w2c"] = R.ravel().tolist()
    sc.write_text(json.dumps(rec))
    got = open_recording(tmp_path / "r").T_cam_base("a", 0)[:3, :3]
    assert np.allclose(got @ got.T, np.eye(3), atol=1e-12) and np.allclose(got, exp_so3([0.3, 0.2, -0.1]), atol=1e-9)
    rec["0"]["cam_R_w2c"] = (R * 1.1).ravel().tolist()
    sc.write_text(json.dumps(rec))
    with pytest.raises(InputError, match="scene_camera.json.*not a rotation"):
        open_recording(tmp_path / "r")


class _TruthOnly:
    """A recording's truth and nothing else (what calibrate_noise and camera_errors read)."""

    def __init__(self, truth_cam):
        self.objects, self._truth = {"p": 1}, truth_cam

    def truth_cam(self, name, k, obj_id):
        return self._truth[name][k]


def test_calibrate_noise_recovers_each_cameras_sigmas_per_camera_axis():
    """Errors drawn per camera axis with sigma * (z / reference_m) ** exponent * (20 / significance),
    the law written out here: the fixed camera's white, plus a constant depth bias (a static camera
    errs the same way at every step), the eye-in-hand camera's first-order autocorrelated (rho 0.75
    per step, stationary std sigma).  calibrate_noise gives back sqrt(bias^2 + sigma^2) for the fixed
    camera and sigma * sqrt((1 + rho) / (1 - rho)) for the eye-in-hand one (what a mean of such
    errors scatters by), within 10 % and 15 %."""
    from tmpl.estimation.types import Measurement, Step
    from tmpl.pipeline import calibrate_noise

    rng = np.random.default_rng(3)
    ws = isotropic_workspace({"hand": None, "left": make_T(np.eye(3), [0.0, 0.0, 1.0])}, 0.02, 0.25, 0.001, 0.001)
    ws = workspace_with_law(ws, reference_m=0.5, exponent=2.0)
    want = {"hand": (np.array([0.001, 0.002, 0.01]), np.array([0.1, 0.05, 0.01])),
            "left": (np.array([0.0002, 0.0003, 0.004]), np.array([0.005, 0.008, 0.001]))}
    bias = np.array([0.0, 0.0, 0.006, 0.0, 0.0, 0.0])
    truth, steps, ar, rho = {"hand": {}, "left": {}}, [], rng.normal(size=6), 0.75
    for k in range(4000):
        ar = rho * ar + np.sqrt(1 - rho ** 2) * rng.normal(size=6)
        dets = []
        for name, (st, sv) in want.items():
            z, sig = rng.uniform(0.3, 0.9), rng.uniform(8.0, 40.0)
            R, t = exp_so3(rng.normal(size=3)), np.array([0.01, -0.02, z])
            truth[name][k] = make_T(R, t)
            factor = (z / 0.5) ** 2 * (20.0 / sig)
            u = ar if name == "hand" else rng.normal(size=6) + bias / np.concatenate([st, sv])
            e = u * np.concatenate([st, sv]) * factor
            dets.append(Measurement(name, "p", 90.0, exp_so3(e[3:]) @ R, t + e[:3], sig))
        steps.append(Step(k, float(k), np.eye(4), dets))
    cal, counts = calibrate_noise(steps, _TruthOnly(truth), "p", ws)
    assert counts == {"hand": 4000, "left": 4000}
    hand = np.concatenate(want["hand"]) * np.sqrt((1 + rho) / (1 - rho))
    left = np.sqrt(np.concatenate(want["left"]) ** 2 + bias ** 2)
    got = {n: np.concatenate([cal.cameras[n].sigma_t, cal.cameras[n].sigma_v]) for n in want}
    assert np.allclose(got["hand"], hand, rtol=0.15), (got["hand"], hand)
    assert np.allclose(got["left"], left, rtol=0.1), (got["left"], left)


def workspace_with_law(ws, reference_m, exponent):
    from dataclasses import replace

    return replace(ws, reference_m=reference_m, exponent=exponent)


def test_errors_count_a_pose_equivalent_under_a_symmetry_as_right(tmp_path):
    """A part with a half-turn symmetry about an axis off its origin: the estimate at the turned truth
    has no error modulo the symmetry (models_info.json as BOP writes it), a half-turn without it."""
    from tmpl.dataset.bop import ModelInfo, write_models_info
    from tmpl.estimation.report import errors, nearest_equivalent
    from tmpl.estimation.types import PoseEstimate, StepEstimate
    from tmpl.frames import quat_from_matrix
    from tmpl.pipeline import part_symmetries

    c = np.array([0.01, 0.02, 0.0])                       # the axis passes through c, along z
    S_half = make_T(exp_so3([0.0, 0.0, np.pi]), c - exp_so3([0.0, 0.0, np.pi]) @ c)
    (tmp_path / "models").mkdir()
    write_models_info({1: ModelInfo(0.08, np.zeros(3), np.ones(3) * 0.05, S_half[None], ())},
                      tmp_path / "models" / "models_info.json")
    rec = type("Rec", (), {"path": tmp_path, "objects": {"p": 1}})()
    S = part_symmetries(rec, "p")
    assert len(S) == 2 and np.allclose(S[0], np.eye(4)) and np.allclose(S[1], S_half, atol=1e-9)
    T_true = make_T(exp_so3([0.3, -0.2, 0.5]), [0.6, 0.1, 0.02])
    T_est = T_true @ S_half
    assert np.allclose(nearest_equivalent(T_est[:3, :3], T_true, S), T_est, atol=1e-9)
    est = PoseEstimate(T_est[:3, 3], quat_from_matrix(T_est[:3, :3]), np.eye(3), np.eye(3))
    run = [StepEstimate(0, 0.0, est, None, est)]
    assert np.abs(errors(run, "fused", T_true, S)).max() < 1e-9
    plain = errors(run, "fused", T_true)
    assert np.isclose(np.linalg.norm(plain[0, 3:]), np.pi) and np.linalg.norm(plain[0, :3]) > 0.01
    # No models_info: the identity alone.
    assert len(part_symmetries(type("Rec", (), {"path": tmp_path / "none", "objects": {"p": 1}})(), "p")) == 1


def _half_turn_about_centre(db_path):
    from tmpl.templates import load_db

    c = np.asarray(load_db(db_path).model_centre, float)
    R = exp_so3([0.0, 0.0, np.pi])
    return make_T(R, c - R @ c)


def test_tracker_leaves_a_near_symmetric_twin_for_the_pose_the_images_confirm(recording, small_db):
    """Both estimators put on the block's half-turned twin after the first step (as a flipped first
    detection would): the candidates then stand for their twins, so the measurements alone would keep
    the twin; the multi-camera test of the held pose against its twin finds the truth and switches."""
    errs, steps, tracker, S = _track_from_the_twin(recording, small_db)
    assert errs[0] > 150, errs               # held on the twin at first
    assert tracker.n_switches == 1 and errs[-1] < 10, errs
    # The turn is part of the measurements written, so that tmpl fuse turns its estimators too.
    from tmpl.formats import _parse_step, measurement_records

    turned = [s for s in steps if s.twin is not None]
    assert len(turned) == 1 and np.allclose(turned[0].twin, S)
    back = [_parse_step(r, "test", None) for r in measurement_records(steps)]
    assert [b.twin is not None for b in back] == [s.twin is not None for s in steps]
    assert np.allclose(next(b.twin for b in back if b.twin is not None), S)


def test_tracker_leaves_a_twin_no_camera_has_distinctive_points_for(recording, small_db):
    """As above, with no camera voting on distinctive points (``hypothesis_min_distinct`` beyond any
    view's points: T-LESS obj 05's half-turn, whose outline moves by less than a pixel): the twins
    refined on their own and compared on their whole outlines (:func:`refit_gains`) find the truth
    within 4 steps; without that test (a margin no share can reach) the tracker stays on the twin."""
    kw = dict(hypothesis_min_distinct=10 ** 6)
    errs, steps, tracker, _ = _track_from_the_twin(recording, small_db, **kw)
    assert errs[0] > 150, errs
    assert tracker.n_switches == 1 and errs[-1] < 10, errs
    assert next(i for i, s in enumerate(steps) if s.twin is not None) < 4
    errs, _, tracker, _ = _track_from_the_twin(recording, small_db, hypothesis_refit_margin=2.0, **kw)
    assert tracker.n_switches == 0 and min(errs) > 150, errs


def test_refit_gains_need_the_twin_preferred_by_several_cameras(monkeypatch):
    """A twin's gain is its confirmed share less the held pose's, mean over the cameras, counted only
    where `min_cameras` prefer it (one camera that prefers it by much does not switch)."""
    import tmpl.refine
    from tmpl.pipeline import refit_gains

    shares = {0: [0.5, 0.5, 0.5], 1: [0.9, 0.4, 0.45], 2: [0.55, 0.52, 0.45]}   # pose x -> per view

    monkeypatch.setattr(tmpl.refine, "confirmed_share", lambda model, view, T, *a: shares[round(T[0, 3])][view])
    monkeypatch.setattr(tmpl.refine, "refine_pose", lambda model, views, T, *a: type("R", (), {"T_base_obj": T}))
    twins = np.array([make_T(np.eye(3), [1.0, 0, 0]), make_T(np.eye(3), [2.0, 0, 0])])
    gains = refit_gains(None, [0, 1, 2], np.eye(4), twins)
    assert np.isnan(gains[0]), gains
    np.testing.assert_allclose(gains[1], 0.02 / 3)
    assert np.isfinite(refit_gains(None, [0, 1, 2], np.eye(4), twins, min_cameras=1)).all()


def _track_from_the_twin(recording, small_db, **params):
    """Five steps of the short recording from estimators put on the block's half-turned twin after
    the first step, the twins tested at every step: (fused errors in degrees, steps, tracker, S)."""
    from tmpl.detect import Detector
    from tmpl.estimation.types import PoseEstimate
    from tmpl.frames import quat_from_matrix
    from tmpl.pipeline import TrackParams, Tracker
    from tmpl.recording import open_recording
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    rec = open_recording(recording, ws)
    S = _half_turn_about_centre(small_db)
    tracker = Tracker(Detector([small_db]).warm_up(), ws,
                      TrackParams(hypothesis_every=1, hypothesis_votes=2, **params), near_symmetries=S[None])

    def frames(k):
        return {n: rec.image(n, k) for n in ws.cameras}, {n: rec.camera(n, k, rec.image(n, k).shape) for n in ws.cameras}

    def fused_error_deg(out, k):
        return np.rad2deg(rotation_angle(out.estimate.fused.T[:3, :3], rec.truth(k, 1)[:3, :3]))

    imgs, cams = frames(0)
    tracker.params = replace(tracker.params, hypothesis_every=0)
    tracker.step(imgs, rec.T_base_hand("hand", 0), 0.0, cams)
    tracker.params = replace(tracker.params, hypothesis_every=1)
    for est in (tracker.base, tracker.hand):
        e = est.filter.estimate()
        T = e.T @ S
        est.filter.reset(PoseEstimate(T[:3, 3], quat_from_matrix(T[:3, :3]), e.P_t, e.P_v))
    errs, steps = [], []
    for k in range(1, 6):
        imgs, cams = frames(k)
        out = tracker.step(imgs, rec.T_base_hand("hand", k), float(k), cams)
        errs.append(fused_error_deg(out, k))
        steps.append(out.step)
    return errs, steps, tracker, S


def _paper_cell_steps(ws, sigmas, rng, n=200):
    """The default cell's approach with measurement errors drawn per camera axis at sigma * z (m, rad; the
    law written out, significance 20 = the reference): a fixed camera errs by a bias drawn once (it films a
    static scene) plus a tenth of it as white noise, the eye-in-hand camera by a first-order Gauss-Markov
    error (correlation 0.75 per step), as the rendered run's detections do."""
    from tmpl.estimation.types import Measurement, Step
    from tmpl.sim.cell3d import CellConfig, approach_poses

    T_base_obj = make_T(exp_so3([0.0, 0.0, 0.7]), [0.6, 0.0, 0.0])
    T_hand = approach_poses(CellConfig(steps=n), T_base_obj[:3, 3], rng)
    bias = {c: rng.normal(size=6) for c in ws.fixed}
    ar, steps, truth = rng.normal(size=6), [], []
    for k in range(n):
        ar = 0.75 * ar + np.sqrt(1 - 0.75 ** 2) * rng.normal(size=6)
        dets = []
        for c in ws.cameras:
            T_base_cam = T_hand[k] if c == ws.hand else ws.cameras[c].T_base_cam
            T = invert_T(T_base_cam) @ T_base_obj
            u = ar if c == ws.hand else bias[c] + 0.1 * rng.normal(size=6)
            e = u * np.concatenate(sigmas[c]) * T[2, 3]
            dets.append(Measurement(c, "p", 90.0, exp_so3(e[3:]) @ T[:3, :3], T[:3, 3] + e[:3], 20.0))
        steps.append(Step(k, k / 30.0, T_hand[k], dets))
        truth.append((T_base_obj, {d.camera: rotation_angle(d.R_cam_obj, (invert_T(T_hand[k] if d.camera == ws.hand else
                                                                                     ws.cameras[d.camera].T_base_cam) @ T_base_obj)[:3, :3])
                                   for d in dets}))
    return steps, truth


# Each camera's error levels in the seed-0 bracket cell (m, rad at 1 m per camera axis; `tmpl track
# --calibrate` on it): the image-plane position and a fixed camera's roll 10-100x sharper than the rest.
SEED0_LEVELS = {"hand": ((0.00058, 0.0034, 0.0089), (0.16, 0.058, 0.023)),
                "left": ((0.000078, 0.00011, 0.01), (0.0049, 0.0083, 0.0013)),
                "torso": ((0.00013, 0.00022, 0.0034), (0.011, 0.012, 0.0017))}


def test_fused_pose_beats_every_camera_when_the_noise_model_is_per_camera_and_axis():
    """The default cell with errors drawn per camera axis at the seed-0 cell's levels.  With sigmas per
    camera and axis (as calibrate_noise gives them) the fused orientation is closer than any camera's
    measurements and than estimate II over the last half.  With one sigma shared by every camera and
    axis (the model tmpl had) the fusion trusts the eye-in-hand camera's tilts as much as a fixed
    camera's roll and the fused orientation is pulled toward estimate II, behind the left camera; with
    each camera's sigmas spread evenly over its axes the fused position is 5x worse (a fixed camera's
    depth counted as good as its image-plane position)."""
    from tmpl.estimation.run import run_estimation
    from tmpl.sim.cell3d import paper_workspace

    def medians(ws, seed):
        steps, truth = _paper_cell_steps(ws, SEED0_LEVELS, np.random.default_rng(seed))
        est, _, _ = run_estimation(steps, ws)
        half = len(steps) // 2
        rot = lambda key: np.median([rotation_angle(getattr(e, key).T[:3, :3], T[:3, :3])  # noqa: E731
                                     for e, (T, _) in zip(est[half:], truth[half:])])
        pos = np.median([np.linalg.norm(e.fused.t - T[:3, 3]) for e, (T, _) in zip(est[half:], truth[half:])])
        cams = {c: np.median([t[1][c] for t in truth[half:]]) for c in ws.cameras}
        return rot("fused"), rot("hand"), pos, cams

    def means(sigmas):   # over cells: a fixed camera's bias is drawn once per cell, so one cell can be lucky
        runs = [medians(paper_workspace(sigmas=sigmas), seed) for seed in range(6)]
        return (*(np.mean([r[i] for r in runs]) for i in range(3)), {c: np.mean([r[3][c] for r in runs]) for c in sigmas})

    fused, hand, pos, cams = means(SEED0_LEVELS)
    assert fused < min(cams.values()) and fused < hand, (fused, hand, cams)
    rms = lambda a: np.full(3, np.sqrt(np.mean(np.square(a))))  # noqa: E731
    shared = {c: (rms([v[0] for v in SEED0_LEVELS.values()]), rms([v[1] for v in SEED0_LEVELS.values()])) for c in SEED0_LEVELS}
    fused_shared, _, _, cams = means(shared)
    assert fused_shared > cams["left"], (fused_shared, cams)
    _, _, pos_even, _ = means({c: (rms(v[0]), rms(v[1])) for c, v in SEED0_LEVELS.items()})
    assert pos_even > 5 * pos, (pos_even, pos)


def test_fuse_turns_its_estimators_where_the_measurements_say_the_tracker_did():
    """A step carrying a twin turn (T_obj_obj): run_estimation (tmpl fuse) turns both estimators by it
    after that step's update, as the Tracker did, so the estimates from then on hold the turned pose."""
    from tmpl.estimation.run import run_estimation
    from tmpl.estimation.types import Measurement, Step

    ws = isotropic_workspace({"hand": None, "left": make_T(np.eye(3), [0.6, 0.0, 0.8])}, 0.01, 0.02, 0.001, 0.001)
    S = make_T(exp_so3([0.0, 0.0, np.pi]), [0.01, 0.0, 0.0])
    T_bo = make_T(exp_so3([0.2, 0.1, 0.3]), [0.6, 0.0, 0.0])
    T_bh = make_T(exp_so3([np.pi, 0.0, 0.0]), [0.6, 0.0, 0.5])

    def steps(twin_at):
        out = []
        for k in range(4):
            dets = [Measurement(c, "p", 90.0, (invert_T(T) @ T_bo)[:3, :3], (invert_T(T) @ T_bo)[:3, 3], 20.0)
                    for c, T in (("hand", T_bh), ("left", ws.cameras["left"].T_base_cam))] if k <= twin_at else []
            out.append(Step(k, float(k), T_bh, dets, S if k == twin_at else None))
        return out

    est, _, _ = run_estimation(steps(1), ws)
    assert rotation_angle(est[0].fused.T[:3, :3], T_bo[:3, :3]) < 1e-6
    for e in est[1:]:   # turned at step 1, predicting only after
        for key in ("base", "hand", "fused"):
            assert np.allclose(getattr(e, key).T, T_bo @ S, atol=1e-6), key


def test_twin_gains_prefer_the_true_pose_on_the_points_that_differ(recording, small_db):
    """The held pose against its half-turned twin, on every camera's image at once: held at the
    truth the twin gains less than nothing where the two differ; held at the twin, the truth (its
    own half-turn) gains.  The hand camera with its true pose (the kinematics carry the arm's
    error), so that the test judges the scoring alone."""
    from tmpl.pipeline import twin_gains
    from tmpl.recording import open_recording
    from tmpl.refine import CameraView, ContourModel
    from tmpl.templates import load_db
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    rec = open_recording(recording, ws)
    model = ContourModel.from_db(load_db(small_db))
    S = _half_turn_about_centre(small_db)
    k = 4
    T = rec.truth(k, 1)
    views = [CameraView.from_image(rec.image(n, k), rec.camera(n, k, rec.image(n, k).shape),
                                   rec.truth_cam(n, k, 1) @ invert_T(T)) for n in ws.cameras]
    at_truth = twin_gains(model, views, T, S[None])
    at_twin = twin_gains(model, views, T @ S, S[None])
    assert at_truth[0] < -0.2 and at_twin[0] > 0.2, (at_truth, at_twin)


def test_twin_gains_compare_every_pair_of_hypotheses(monkeypatch):
    """Held on a wrong twin A, with another wrong twin B and the truth C: B beats A where they differ
    by more than C does, but C beats B; each hypothesis scores against all the others, so C gains
    most (compared with the held pose alone, B would).  The shares per pair are stubbed."""
    import tmpl.refine
    from tmpl.pipeline import twin_gains

    shares = {(0, 1): (0.2, 0.7), (0, 2): (0.3, 0.6), (1, 2): (0.1, 0.8)}   # (i, j): (share i, share j)

    def stub(model, view, T_a, T_b, **kw):
        return shares[(round(T_a[0, 3]), round(T_b[0, 3]))]

    monkeypatch.setattr(tmpl.refine, "distinctive_shares", stub)
    twins = np.array([make_T(np.eye(3), [1.0, 0, 0]), make_T(np.eye(3), [2.0, 0, 0])])
    gains = twin_gains(None, [None], np.eye(4), twins)
    assert np.argmax(gains) == 1 and gains[1] > gains[0] > 0, gains
    np.testing.assert_allclose(gains, [0.15, 0.45])


def test_an_image_that_does_not_fit_its_camera_is_skipped_and_shared_scene_ids_are_refused(recording, tmp_path):
    import cv2

    from tmpl.errors import InputError
    from tmpl.recording import ImageUnavailable, open_recording

    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    hand = rec / "000001" / "rgb"
    cv2.imwrite(str(hand / "000001.png"), np.zeros((100, 100, 3), np.uint8))   # principal point outside
    cv2.imwrite(str(hand / "000002.png"), np.zeros((250, 330, 3), np.uint8))   # fits, but not the camera's size
    r = open_recording(rec)
    assert r.image("hand", 0).shape == (240, 320, 3)
    with pytest.raises(ImageUnavailable, match=r"000001\.png: a 100x100 image does not fit its camera"):
        r.image("hand", 1)
    with pytest.raises(ImageUnavailable, match=r"000002\.png: a 330x250 image where camera 'hand''s images are 320x240"):
        r.image("hand", 2)
    assert r.image("hand", 3).shape == (240, 320, 3)

    meta = json.loads((rec / "recording.json").read_text())
    meta["cameras"] = {"hand": 1, "left": 1, "torso": 3}
    (rec / "recording.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="cameras 'hand' and 'left' share BOP scene id 1"):
        open_recording(rec)


def test_joint_measurement_through_the_tracker(recording, small_db):
    """With ``joint`` (the default) every step after the first, where both fixed cameras gave a
    measurement, carries their joint measurement (refined against both images together; their
    own measurements stay in the step, not fed), estimator I follows it, `run_estimation` on the
    steps reproduces the tracker's estimates exactly, and the joint pose lies nearer the truth
    than the fixed cameras' own; without it no step carries one."""
    from tmpl.detect import Detector
    from tmpl.estimation.run import run_estimation
    from tmpl.pipeline import TrackParams, Tracker, track_recording
    from tmpl.recording import open_recording
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    rec = open_recording(recording, ws)
    det = Detector([small_db])
    truth = _truth(recording)
    runs = {on: track_recording(rec, Tracker(det, ws, TrackParams(joint=on))) for on in (True, False)}
    assert all(s.joint is None for s in runs[False].steps)
    steps = runs[True].steps
    both = [s for s in steps[1:] if {"left", "torso"} <= {m.camera for m in s.detections}]
    assert len(both) >= 3 and all(s.joint is not None and set(s.joint.cameras) == {"left", "torso"} for s in both)
    again, _, _ = run_estimation(steps, ws, TrackParams().estimator, "block")
    for a, b in zip(again, runs[True].estimates):
        assert np.array_equal(a.base.t, b.base.t) and np.array_equal(a.fused.q, b.fused.q)
    own, joint = [], []
    for s in both:
        joint.append(np.linalg.norm(s.joint.t_base_obj - truth[:3, 3]))
        for m in s.detections:
            if m.camera in ("left", "torso"):
                T = ws.cameras[m.camera].T_base_cam @ make_T(m.R_cam_obj, m.t_cam_obj)
                own.append(np.linalg.norm(T[:3, 3] - truth[:3, 3]))
    print(1000 * np.array(joint), 1000 * np.array(own))
    assert np.median(joint) < 0.5 * np.median(own)


def test_follow_refines_from_the_prediction_between_searches(recording, small_db):
    """``follow``: between the searches (each camera's at least every ``follow_search_every``
    steps, the cameras staggered) a tracked camera's part is refined from its predicted pose and
    verified instead of searched; its measurement carries the refined, verified pose with the
    score and significance (less ``follow_inflation``) of the camera's last searched one; `run_estimation` on the steps
    reproduces the tracker's estimates exactly, which stay as near the truth as the searches'."""
    from tmpl.detect import Detector
    from tmpl.estimation.run import run_estimation
    from tmpl.pipeline import TrackParams, Tracker, track_recording
    from tmpl.recording import open_recording
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    rec = open_recording(recording, ws)
    det = Detector([small_db])
    truth = _truth(recording)
    p = TrackParams(region_max_fraction=1.0, follow_search_every=3)
    runs = {on: track_recording(rec, Tracker(det, ws, replace(p, follow=on))) for on in (True, False)}
    assert not any(runs[False].followed)
    followed = runs[True].followed
    assert sum(len(f) for f in followed) >= 3, followed
    names, steps = list(ws.cameras), runs[True].steps
    for k, f in enumerate(followed):
        for name in f:
            assert (k + names.index(name)) % 3 != 0  # searched at these steps
            (m,) = [m for m in steps[k].detections if m.camera == name]
            searched = [q.significance for j in range(k) if name not in followed[j]
                        for q in steps[j].detections if q.camera == name]
            assert m.significance == pytest.approx(searched[-1] / np.sqrt(p.follow_inflation))  # the last search's
    again, _, _ = run_estimation(steps, ws, p.estimator, "block")
    for a, b in zip(again, runs[True].estimates):
        assert np.array_equal(a.base.t, b.base.t) and np.array_equal(a.fused.q, b.fused.q)
    err = {on: [np.linalg.norm(e.fused.t - truth[:3, 3]) for e in runs[on].estimates[1:]] for on in (True, False)}
    print({on: np.round(1000 * np.array(v), 2) for on, v in err.items()})
    assert max(err[True]) < max(err[False]) + 0.002


def test_follow_falls_back_to_the_search_where_verification_fails(recording, small_db):
    """A prediction 3 cm off: the refinement from it does not verify (`_follow` gives no
    detection), so the camera's region is searched at that step."""
    from tmpl.detect import Detector
    from tmpl.pipeline import TrackParams, Tracker
    from tmpl.recording import open_recording
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    rec = open_recording(recording, ws)
    tracker = Tracker(Detector([small_db]), ws, TrackParams(region_max_fraction=1.0, follow=True, follow_search_every=100))
    cams = {n: rec.camera(n, 0, rec.image(n, 0).shape) for n in ws.cameras}
    for k in range(3):
        res = tracker.step({n: rec.image(n, k) for n in ws.cameras}, rec.T_base_hand("hand", k), float(k), cams)
    assert res.followed, res.accepted
    name = next(iter(res.followed))
    img, cam, _ = tracker._request(rec.image(name, 3), cams[name], res.regions[name])
    det, view = tracker._follow(name, img, cam)
    assert det is not None and det.verified and det.refined
    true_pose = tracker.predicted_T_cam_obj
    tracker.predicted_T_cam_obj = lambda n: true_pose(n) @ make_T(np.eye(3), [0.03, 0.0, 0.0])
    det, view = tracker._follow(name, img, cam)
    assert det is None and view is not None


def test_joint_measurement_only_from_cameras_the_gate_accepts(recording, small_db):
    """The joint refinement starts from estimator I's prediction and fits whatever lies there in
    every image: from a wrong prediction (a track started on a distractor) it would hold the
    track on it (T-LESS seed 1).  So it is made only from the fixed cameras whose own measurement
    the gate accepts: with the cameras' measurements 5 cm away from the prediction there is none
    (their own go in, are rejected, and the track restarts from them), with their own
    measurements there is one."""
    from tmpl.detect import Detector
    from tmpl.pipeline import TrackParams, Tracker
    from tmpl.recording import open_recording
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    rec = open_recording(recording, ws)
    # sigmas that the cameras' measurements here meet (the recording's own allow 10 cm in depth)
    ws = replace(ws, cameras={n: replace(c, sigma_t=np.array([0.003, 0.003, 0.01]), sigma_v=np.full(3, 0.03))
                              for n, c in ws.cameras.items()})
    tracker = Tracker(Detector([small_db]), ws, TrackParams())
    cams = {n: rec.camera(n, 0, rec.image(n, 0).shape) for n in ws.cameras}
    for k in range(4):
        frames = {n: rec.image(n, k) for n in ws.cameras}
        res = tracker.step(frames, rec.T_base_hand("hand", k), float(k), cams)
    assert res.step.joint is not None
    picks = [m for m in res.step.detections if m.camera in ws.fixed]
    tracker.base.predict()
    requests = {n: tracker._request(frames[n], cams[n], res.regions.get(n)) for n in ws.cameras}
    assert tracker._joint(picks, requests) is not None
    away = []
    for m in picks:
        T = ws.cameras[m.camera].T_base_cam @ make_T(m.R_cam_obj, m.t_cam_obj)
        T[:3, 3] += [0.05, 0.0, 0.0]
        T = invert_T(ws.cameras[m.camera].T_base_cam) @ T
        away.append(replace(m, R_cam_obj=T[:3, :3], t_cam_obj=T[:3, 3]))
    assert tracker._joint(away, requests) is None


def test_tracked_regions_leave_the_parts_turns_to_the_trackers_twins(recording, small_db):
    """``region_turns`` off (the default): where the Tracker has near-symmetries (it feeds the
    twin nearest to the prediction and tests the held pose against its twins), a tracked region
    is detected without the detector's turns (``turn_tol`` 0); without near-symmetries, or with
    ``region_turns``, with the detector's own; the whole image always with the detector's own."""
    from tmpl.detect import Detector
    from tmpl.pipeline import TrackParams, Tracker
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    det = Detector([small_db])
    assert det.params.turn_tol > 0
    twins = make_T(exp_so3(np.array([0.0, 0.0, np.pi])), np.zeros(3))[None]
    img = np.zeros((240, 320, 3), np.uint8)
    cam = ws.camera("left", det.parts[0].db.camera)

    def turn_tol(tracker, region):
        kw = tracker._request(img, cam, region)[2]
        return kw["params"].turn_tol if "params" in kw else det.params.turn_tol

    region = (16, 16, 96, 96)
    assert turn_tol(Tracker(det, ws, TrackParams(), near_symmetries=twins), region) == 0.0
    assert turn_tol(Tracker(det, ws, TrackParams(), near_symmetries=twins), None) == det.params.turn_tol
    assert turn_tol(Tracker(det, ws, TrackParams()), region) == det.params.turn_tol
    assert turn_tol(Tracker(det, ws, TrackParams(region_turns=True), near_symmetries=twins), region) == det.params.turn_tol


def test_follow_feeds_the_joint_measurement_only_where_one_of_its_cameras_was_searched(recording, small_db):
    """``follow_joint_searched``: a joint measurement refined from the prediction against cameras
    that were all refined from it too (followed) adds the prediction back to itself, so the
    steps where every fixed camera was followed carry none; with it off they do.  A followed
    camera's significance is its last search's over ``sqrt(follow_inflation)`` (its noise-law
    covariance times ``follow_inflation``)."""
    from tmpl.detect import Detector
    from tmpl.pipeline import TrackParams, Tracker, track_recording
    from tmpl.recording import open_recording
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    rec = open_recording(recording, ws)
    det = Detector([small_db])
    p = TrackParams(region_max_fraction=1.0, follow=True, follow_search_every=3)
    runs = {on: track_recording(rec, Tracker(det, ws, replace(p, follow_joint_searched=on, follow_inflation=4.0)))
            for on in (True, False)}
    all_followed = {on: [k for k, f in enumerate(r.followed) if set(ws.fixed) <= set(f)] for on, r in runs.items()}
    assert all_followed[True] and all_followed[False], all_followed
    assert not any(runs[True].steps[k].joint for k in all_followed[True])
    assert any(runs[False].steps[k].joint for k in all_followed[False])
    assert any(s.joint for s in runs[True].steps)  # where a fixed camera was searched
    steps, followed = runs[True].steps, runs[True].followed
    n = 0
    for k, f in enumerate(followed):
        for name in f:
            (m,) = [m for m in steps[k].detections if m.camera == name]
            searched = [q.significance for j in range(k) if name not in followed[j]
                        for q in steps[j].detections if q.camera == name]
            assert m.significance == pytest.approx(searched[-1] / 2.0)
            n += 1
    assert n >= 3


@pytest.mark.parametrize("bad", [{"follow_inflation": 0.5}, {"follow_inflation": float("nan")},
                                 {"follow_inflation": float("inf")}, {"follow_joint_searched": 1},
                                 {"region_turns": "no"}])
def test_track_params_refuse_bad_follow_settings_in_one_line(bad):
    from tmpl.errors import InputError
    from tmpl.pipeline import TrackParams

    with pytest.raises(InputError, match=next(iter(bad))):
        TrackParams(**bad)


def test_a_twin_picked_in_a_region_without_the_detectors_turns_is_refined_and_verified(recording, small_db):
    """``region_turns`` off: the gate's pick, where it is the twin of a find (the find's pose
    turned, :meth:`Tracker._with_twins`), is refined against the region from the turned pose and
    verified (:meth:`Tracker._refine_twin`): a find 3 degrees and 2 mm off the truth at the
    wrong half-turn gives a twin that lands back within a degree and a millimetre; the find
    itself, and any pick on the whole image (which the detector turned), go in as they are."""
    from tmpl.detect import Detector
    from tmpl.estimation.types import Measurement
    from tmpl.pipeline import TrackParams, Tracker
    from tmpl.recording import open_recording
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    rec = open_recording(recording, ws)
    S = _half_turn_about_centre(small_db)
    tracker = Tracker(Detector([small_db]), ws, TrackParams(), near_symmetries=S[None])
    assert tracker._region_turns_off
    img = rec.image("left", 0)
    cam = rec.camera("left", 0, img.shape)
    T_true = rec.truth_cam("left", 0, 1)
    T_off = T_true @ make_T(exp_so3(np.deg2rad([2.0, -2.0, 1.0])), [0.002, 0.0, 0.0])
    found = T_off @ S                                  # the detector's find at the wrong half-turn
    m = Measurement("left", tracker.obj, 90.0, found[:3, :3], found[:3, 3], 30.0)
    twin = tracker._with_twins(m)[1]
    np.testing.assert_allclose(make_T(twin.R_cam_obj, twin.t_cam_obj), T_off, atol=1e-9)
    region = (0, 0, img.shape[1], img.shape[0])
    request = tracker._request(img, cam, region)
    out = tracker._refine_twin(twin, [m], request, region)
    assert out is not twin and out.significance == twin.significance and out.score == twin.score
    before = np.rad2deg(rotation_angle(twin.R_cam_obj, T_true[:3, :3]))
    after = np.rad2deg(rotation_angle(out.R_cam_obj, T_true[:3, :3]))
    assert before > 2.5 and after < 1.0, (before, after)
    assert np.linalg.norm(out.t_cam_obj - T_true[:3, 3]) < 0.001
    assert tracker._refine_twin(m, [m], request, region) is m
    assert tracker._refine_twin(twin, [m], tracker._request(img, cam, None), None) is twin


def test_truth_report_gives_a_followed_cameras_searched_measurements_apart():
    """`tmpl track --truth`'s report: a camera tracked by refinement at some steps (a followed
    measurement starts from the prediction) gets a line over its searched measurements alone, beside
    the line over all it fed; a camera never followed gets none."""
    from types import SimpleNamespace

    from tmpl.estimation.types import Measurement, Step, StepEstimate
    from tmpl.pipeline.truth import _error_summary

    def meas(cam, dx_mm):
        return Measurement(cam, "p", 90.0, np.eye(3), np.array([dx_mm / 1000, 0.0, 0.5]), 20.0)

    truth_cam = make_T(np.eye(3), [0.0, 0.0, 0.5])
    rec = SimpleNamespace(objects={"p": 1}, cameras={n: SimpleNamespace(moves=False) for n in ("left", "torso")},
                          truth_cam=lambda cam, k, oid: truth_cam)
    # steps 3-5 are the last half: left searched at 3 (2 mm off), followed at 4 and 5 (0.5 mm)
    errs = {"left": [9, 9, 9, 2.0, 0.5, 0.5], "torso": [9, 9, 9, 1.0, 1.0, 3.0]}
    steps = [Step(k, float(k), None, [meas(n, errs[n][k]) for n in errs]) for k in range(6)]
    followed = [{}, {}, {}, {}, {"left": 0.01}, {"left": 0.01}]
    run = SimpleNamespace(steps=steps, estimates=[StepEstimate(k, float(k), None, None, None) for k in range(6)],
                          followed=followed)
    out = _error_summary(run, rec, "p", np.repeat(np.eye(4)[None], 6, 0))
    rows = {ln.split("  ")[1].strip(): ln.split() for ln in out.splitlines()[1:]}
    assert float(rows["left measurements"][2]) == pytest.approx(0.5)
    assert float(rows["left searched only"][3]) == pytest.approx(2.0) and "1 of them" in out
    assert float(rows["torso measurements"][2]) == pytest.approx(1.0) and "torso searched only" not in rows


def test_cameras_in_threads_track_exactly_as_one_after_another(recording, small_db):
    """``camera_threads``: a step's cameras (followed or searched) run in threads at once, and
    the estimates, the measurements fed and the regions are those of one camera after another
    exactly; each searched camera's detection is timed (``TrackStep.searched``), the followed
    ones not among them; the threads run numba's kernels on as many threads as the tracker's
    caller set."""
    import threading

    import numba

    from tmpl.detect import Detector
    from tmpl.formats import estimate_record, measurement_records
    from tmpl.pipeline import TrackParams, Tracker, set_threads, track_recording
    from tmpl.recording import open_recording
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    rec = open_recording(recording, ws)
    det = Detector([small_db])
    p = TrackParams(region_max_fraction=1.0, follow_search_every=3)
    before = numba.get_num_threads()
    set_threads(1)
    try:
        runs, trackers, where = {}, {}, {}
        for n in (1, 2, 3):
            tracker = trackers[n] = Tracker(det, ws, replace(p, camera_threads=n))
            work, where[n] = tracker._camera_work, []

            def recorded(*a, work=work, seen=where[n]):
                seen.append((threading.current_thread().name, numba.get_num_threads()))
                return work(*a)

            tracker._camera_work = recorded
            runs[n] = track_recording(rec, tracker)
    finally:
        numba.set_num_threads(before)
    assert trackers[1]._pool is None and {name for name, _ in where[1]} == {threading.current_thread().name}
    for n in (2, 3):
        assert all(name.startswith("tmpl-camera") and threads == 1 for name, threads in where[n])
        for records in (lambda r: [estimate_record(e.k, e.stamp, e.as_dict()) for e in r.estimates],
                        lambda r: measurement_records(r.steps)):  # as written: every float's repr
            assert json.dumps(records(runs[1])) == json.dumps(records(runs[n]))
        assert runs[1].regions == runs[n].regions
        assert [set(f) for f in runs[1].followed] == [set(f) for f in runs[n].followed]
    assert sum(len(f) for f in runs[1].followed) >= 3 and trackers[3]._pool._max_workers == 3
    for run in runs.values():
        for regions, followed, searched in zip(run.regions, run.followed, run.searched):
            assert set(searched) == set(regions) - set(followed) and all(dt > 0 for dt in searched.values())


def test_cameras_run_one_after_another_where_numbas_threading_layer_is_not_thread_safe(monkeypatch, recording,
                                                                                      small_db):
    """numba's ``workqueue`` layer aborts the process when two threads run parallel kernels at
    once: there the Tracker runs its cameras in the calling thread, as with ``camera_threads`` 1;
    so it does with a ``detect_many`` of its own (which then detects every searched camera in one
    call and times none)."""
    import numba

    from tmpl.detect import Detector
    from tmpl.pipeline import TrackParams, Tracker
    from tmpl.recording import open_recording
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    det = Detector([small_db])
    monkeypatch.setattr(numba, "threading_layer", lambda: "workqueue")
    assert Tracker(det, ws, TrackParams(camera_threads=3))._camera_pool() is None
    monkeypatch.setattr(numba, "threading_layer", lambda: "omp")
    assert Tracker(det, ws, TrackParams(camera_threads=3))._camera_pool()._max_workers == len(ws.cameras)
    calls = []
    tracker = Tracker(det, ws, TrackParams(camera_threads=3),
                      detect_many=lambda reqs: calls.append(len(reqs)) or [det.detect(i, c, **kw) for i, c, kw in reqs])
    rec = open_recording(recording, ws)
    cams = {n: rec.camera(n, 0, rec.image(n, 0).shape) for n in ws.cameras}
    res = tracker.step({n: rec.image(n, 0) for n in ws.cameras}, rec.T_base_hand("hand", 0), 0.0, cams)
    assert calls == [len(ws.cameras)] and res.searched == {} and tracker._pool is None


@pytest.mark.parametrize("bad", [0, 1.5, "2"])
def test_track_params_refuse_bad_camera_threads_in_one_line(bad):
    from tmpl.errors import InputError
    from tmpl.pipeline import TrackParams

    with pytest.raises(InputError, match="camera_threads"):
        TrackParams(camera_threads=bad)


def test_joint_refinement_and_twin_gains_in_threads_equal_one_after_another(recording, small_db):
    """``camera_map``: the joint refinement's per-camera refinements (``per_camera``) and the twin
    gains' per-camera comparisons run on a thread pool give the values of the built-in ``map``
    exactly (the round robin of three hypotheses adds each pair's cameras in the same order)."""
    from concurrent.futures import ThreadPoolExecutor

    from tmpl.pipeline import twin_gains
    from tmpl.pipeline.joint import joint_refine
    from tmpl.recording import open_recording
    from tmpl.refine import CameraView, ContourModel
    from tmpl.templates import load_db
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    rec = open_recording(recording, ws)
    model = ContourModel.from_db(load_db(small_db))
    k = 4
    T = rec.truth(k, 1)
    start = T @ make_T(exp_so3([0.02, -0.01, 0.03]), [0.002, -0.001, 0.001])
    twins = np.stack([_half_turn_about_centre(small_db), make_T(exp_so3([0.0, 0.0, np.pi / 2]), [0.0, 0.0, 0.0])])
    with ThreadPoolExecutor(2) as pool:
        out = {}
        for label, camera_map in (("serial", map), ("threads", pool.map)):
            views = [CameraView.from_image(rec.image(n, k), rec.camera(n, k, rec.image(n, k).shape),
                                           rec.truth_cam(n, k, 1) @ invert_T(T)) for n in ws.cameras]
            out[label] = (joint_refine(model, views[1:], start, samplings=3, per_camera=True, camera_map=camera_map),
                          twin_gains(model, views, T, twins, camera_map=camera_map))
    (Ts, Pts, Pvs), gs = out["serial"]
    (Tt, Ptt, Pvt), gt = out["threads"]
    assert np.array_equal(Ts, Tt) and np.array_equal(Pts, Ptt) and np.array_equal(Pvs, Pvt)
    assert np.array_equal(gs, gt, equal_nan=True) and np.isfinite(gs).any()
