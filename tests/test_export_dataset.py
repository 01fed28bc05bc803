"""`tmpl export` of the fixture database, `tmpl detect --dataset` and `tmpl evaluate` (VSD) on it,
and the symmetry finder on a box, a cylinder and the asymmetric fixture part."""

import json
import math

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from conftest import make_fixture_part
from tmpl.cli import app
from tmpl.dataset.bop import BopSplit, Estimate, Target, read_depth_mm, write_results, write_targets
from tmpl.dataset.symmetry import SymmetryParams, find_symmetries
from tmpl.frames import rotation_angle

FAST = SymmetryParams(n_query=400, n_surface=12000)


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def exported(trained, part_stl, tmp_path_factory):
    out = tmp_path_factory.mktemp("bop") / "block_ds"
    res = invoke("export", trained.path, "-o", out, "--obj-id", 3, "--model", part_stl)
    assert res.exit_code == 0, res.output
    split = BopSplit(out, "train_tmpl")
    write_targets([Target(1, i, 3, 1) for i in (0, 7, 20, 41, 60)], out / "targets5.json")
    return trained.db, split, out


def test_export_rerenders_the_databases_views(exported, part_stl):
    import cv2

    from tmpl.cad import load_part
    from tmpl.frames import make_T
    from tmpl.render import Renderer

    db, split, _ = exported
    assert split.scene_ids() == [1] and len(split.scene_camera(1)) == len(db)
    gts, infos = split.scene_gt(1), split.scene_gt_info(1)
    for i in range(len(db)):  # the poses round-trip through mm
        g = gts[i][0]
        assert g.obj_id == 3 and np.allclose(g.R_cam_obj, db.R_cam_obj[i], atol=1e-12)
        assert np.allclose(g.t_cam_obj, db.t_cam_obj[i], atol=1e-12)
        assert infos[i][0].visib_fract == 1.0 and infos[i][0].px_count_visib == infos[i][0].px_count_all
    assert np.allclose(split.scene_camera(1)[0].K, db.camera.K)
    r = Renderer(load_part(part_stl).mesh).render(
        make_T(db.R_cam_obj[7], db.t_cam_obj[7]), db.camera)
    rgb = cv2.imread(str(split.image_path(1, 7)))[..., ::-1]
    assert np.array_equal(rgb, r.colour)
    depth = read_depth_mm(split.depth_path(1, 7), split.scene_camera(1)[7].depth_scale)
    assert np.abs(depth - r.depth * 1000)[r.mask].max() <= 0.05 + 1e-6  # 0.1 mm steps
    # The box of each view is the one training recorded (same camera, same pose, same renderer).
    for i in (0, 7, 20):
        assert list(infos[i][0].bbox_obj) == list(db.bbox[i])
    mask = cv2.imread(str(split.scene_dir(1) / "mask_visib" / "000007_000000.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(mask > 0, r.mask)


def test_exported_models_info(exported):
    db, split, out = exported
    info = json.loads((out / "models" / "models_info.json").read_text())["3"]
    assert info["diameter"] == pytest.approx(db.diameter * 1000)
    assert info["size_x"] == pytest.approx(60.0, abs=1e-6) and info["min_z"] == pytest.approx(-12.5, abs=1e-6)
    assert "symmetries_discrete" not in info and "symmetries_continuous" not in info  # hole, notch
    ply = trimesh.load(out / "models" / "obj_000003.ply")
    assert ply.extents.max() == pytest.approx(60.0)  # mm


def test_export_refuses_a_model_that_is_not_the_trained_one(trained, tmp_path):
    other = tmp_path / "other.stl"
    trimesh.creation.box(extents=[10, 10, 10]).export(other)
    res = invoke("export", trained.path, "-o", tmp_path / "ds", "--model", other)
    assert res.exit_code == 2 and "sha256 differs" in res.output and not (tmp_path / "ds").exists()


def test_evaluate_truth_with_vsd_and_an_estimate_off_the_part(exported, tmp_path):
    db, split, out = exported
    ests = []
    for i in (0, 7, 20, 41, 60):
        g = split.scene_gt(1)[i][0]
        t = g.t_cam_obj if i != 41 else g.t_cam_obj + [0.2, 0, 0]  # image 41: off the part entirely
        ests.append(Estimate(1, i, 3, 1.0, g.R_cam_obj, t, 0.1))
    csv = write_results(ests, tmp_path / "truth_block-train.csv")
    res = invoke("evaluate", csv, "--dataset", out, "--split", "train_tmpl", "--targets", out / "targets5.json",
                 "-o", tmp_path / "s")
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "s" / "scores_bop19.json").read_text())
    assert s["bop19_average_recall_vsd"] == pytest.approx(0.8)  # 4 of 5 at every tau and threshold
    assert s["bop19_average_recall_mssd"] == pytest.approx(0.8) and s["bop19_average_recall"] == pytest.approx(0.8)
    errs = json.loads((tmp_path / "s" / "errors" / "error=vsd_ntop=-1_delta=15.000_tau=0.050" /
                       "errors_000001.json").read_text())
    by_im = {e["im_id"]: e["errors"]["0"][0] for e in errs}
    assert by_im[41] == 1.0 and all(by_im[i] < 0.01 for i in (0, 7, 20, 60))


def test_detect_dataset_finds_the_part_in_its_own_views(exported, tmp_path):
    db, split, out = exported
    res = invoke("detect", "--dataset", out, "--split", "train_tmpl", "--targets", out / "targets5.json",
                 "--db", db.path, "--obj-map", "block=3", "--top", 3, "-o", str(tmp_path) + "/")
    assert res.exit_code == 0, res.output
    csv = tmp_path / "tmpl_block-train_tmpl.csv"
    lines = csv.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(lines) > 5
    times = {}
    for row in lines[1:]:
        f = row.split(",")
        times.setdefault(f[1], set()).add(f[6])
    assert all(len(v) == 1 for v in times.values())  # one time per image
    boxes = json.loads(csv.with_suffix(".json").read_text())
    assert {"scene_id", "image_id", "category_id", "score", "bbox", "time"} <= set(boxes[0])
    res = invoke("evaluate", csv, "--dataset", out, "--split", "train_tmpl", "--targets", out / "targets5.json",
                 "-o", tmp_path / "s", "--no-vsd")
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "s" / "scores_bop19.json").read_text())
    assert s["bop19_average_recall_mssd"] >= 0.8  # its own training views: found where trained


def test_detect_dataset_needs_object_ids(exported, tmp_path):
    db, split, out = exported
    res = invoke("detect", "--dataset", out, "--split", "train_tmpl", "--targets", out / "targets5.json",
                 "--db", db.path, "-o", tmp_path / "r.csv")
    assert res.exit_code == 2 and "has no BOP object id" in res.output and "--obj-map block=ID" in res.output


def test_export_recording_adds_models_and_targets(trained, part_stl, tmp_path):
    from tmpl.dataset.bop import GtInfo, GtPose, SceneCamera, write_scene_camera, write_scene_gt, write_scene_gt_info
    from tmpl.formats import write_json_atomic

    rec = tmp_path / "rec"
    write_json_atomic({"format": 1, "cameras": {"hand": 1}, "objects": {"block": 4}, "stamps": [0.0, 0.1]},
                      rec / "recording.json")
    scene = rec / "000001"
    K = trained.db.camera.K
    write_scene_camera({0: SceneCamera(K), 1: SceneCamera(K)}, scene / "scene_camera.json")
    g = GtPose(4, trained.db.R_cam_obj[0], trained.db.t_cam_obj[0])
    write_scene_gt({0: [g], 1: [g]}, scene / "scene_gt.json")
    write_scene_gt_info({0: [GtInfo((0, 0, 9, 9), (0, 0, 9, 9), 81, 81, 81, 1.0)],
                         1: [GtInfo((0, 0, 9, 9), (0, 0, 1, 1), 81, 81, 5, 5 / 81)]}, scene / "scene_gt_info.json")
    res = invoke("export", rec, "--db", trained.path, "--model", part_stl)
    assert res.exit_code == 0, res.output
    targets = json.loads((rec / "test_targets_bop19.json").read_text())
    assert targets == [{"im_id": 0, "inst_count": 1, "obj_id": 4, "scene_id": 1}]  # image 1: 6% visible
    assert (rec / "models" / "obj_000004.ply").is_file() and "4" in json.loads((rec / "models" / "models_info.json").read_text())
    assert BopSplit(rec).scene_ids() == [1]  # a recording reads as a split


def _angles(T):
    return sorted(round(math.degrees(rotation_angle(t[:3, :3], np.eye(3)))) for t in T)


def test_symmetries_of_a_box():
    box = trimesh.creation.box(extents=[0.06, 0.04, 0.025])
    disc, cont = find_symmetries(box, float(np.linalg.norm(box.extents)), FAST)
    assert _angles(disc) == [180, 180, 180] and not cont
    axes = sorted(tuple(np.round(np.abs(trimesh.transformations.rotation_from_matrix(T)[1]), 6)) for T in disc)
    assert axes == [(0, 0, 1), (0, 1, 0), (1, 0, 0)]


def test_symmetries_of_a_cylinder():
    cyl = trimesh.creation.cylinder(radius=0.02, height=0.05, sections=48)
    cyl.apply_translation([0.01, 0, 0])  # the axis does not pass through the origin
    disc, cont = find_symmetries(cyl, float(np.linalg.norm([0.04, 0.05])), FAST)
    assert len(cont) == 1 and abs(cont[0][0][2]) == pytest.approx(1.0)
    assert np.allclose(cont[0][1][:2], [0.01, 0.0], atol=1e-6)  # offset: a point on the axis
    assert _angles(disc) == [180]  # the flip end over end (turns about the axis are the continuous one)


def test_asymmetric_part_has_no_symmetry():
    part = make_fixture_part()
    part.apply_scale(1e-3)
    disc, cont = find_symmetries(part, float(np.linalg.norm(part.extents)), FAST)
    assert len(disc) == 0 and not cont


def test_vsd_in_windows_equals_vsd_on_full_renders(exported):
    from tmpl.dataset import metrics as M
    from tmpl.dataset.evaluate import EvalConfig, _Models, _vsd_windowed
    from tmpl.frames import exp_so3

    db, split, out = exported
    models = _Models(split, EvalConfig())
    taus = [0.05, 0.2, 0.5]
    for i, (dv, dt) in zip((7, 20), (([0.2, 0, 0], [0.005, 0, 0]), ([0, 0.1, 0.1], [0, -0.01, 0.02]))):
        g = split.scene_gt(1)[i][0]
        K = split.scene_camera(1)[i].K
        depth = read_depth_mm(split.depth_path(1, i), split.scene_camera(1)[i].depth_scale)
        e = Estimate(1, i, 3, 1.0, exp_so3(dv) @ g.R_cam_obj, g.t_cam_obj + dt)
        full = M.vsd(depth, models.depth_mm(3, e.R_cam_obj, e.t_cam_obj, K, (640, 480)),
                     models.depth_mm(3, g.R_cam_obj, g.t_cam_obj, K, (640, 480)), K, 15.0, taus, db.diameter * 1000)
        win = _vsd_windowed(models, 3, e, g, {}, 0, depth, K, (640, 480), 15.0, taus, db.diameter * 1000)
        assert 0.05 < full[0] < 1 and np.allclose(win, full, atol=0.01)  # edge pixels may rasterise apart


# --- all-or-nothing outputs of export and evaluate --------------------------------------------------

def _tree(folder):
    """Every path below `folder` with its bytes (None for folders): to compare before and after."""
    return {str(p.relative_to(folder)): (None if p.is_dir() else p.read_bytes()) for p in sorted(folder.rglob("*"))}


def test_export_refuses_a_folder_that_is_not_a_dataset_before_any_work(trained, part_stl, tmp_path, monkeypatch):
    import tmpl.render
    import tmpl.templates

    def no_render(*a, **k):
        raise AssertionError("rendering started before the output was checked")

    monkeypatch.setattr(tmpl.render.Renderer, "render", no_render)
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "camera.txt").write_text("my notes")
    (docs / "models").mkdir()
    before = _tree(docs)
    res = invoke("export", trained.path, "-o", docs, "--model", part_stl)
    assert res.exit_code == 2 and "is not a BOP dataset" in res.output and len(res.output.splitlines()) == 1
    assert _tree(docs) == before
    res = invoke("export", trained.path, "-o", trained.path, "--model", part_stl)  # the database itself
    assert res.exit_code == 2 and "is a file" in res.output
    assert len(tmpl.templates.load_db(trained.path)) == len(trained.db)


def test_export_adds_a_split_to_a_dataset_and_keeps_its_models(exported, trained, part_stl, tmp_path):
    import shutil

    _, _, out = exported
    ds = tmp_path / "ds"
    shutil.copytree(out, ds)
    camera_before = (ds / "camera.json").read_bytes()
    res = invoke("export", trained.path, "-o", ds, "--obj-id", 5, "--model", part_stl, "--split", "second")
    assert res.exit_code == 0, res.output
    infos = json.loads((ds / "models" / "models_info.json").read_text())
    assert sorted(infos) == ["3", "5"] and (ds / "models" / "obj_000003.ply").is_file()
    assert (ds / "camera.json").read_bytes() == camera_before
    assert len(BopSplit(ds, "second").scene_gt(1)) == len(trained.db)
    assert not [p for p in ds.rglob("*") if ".tmp-" in p.name]


@pytest.mark.parametrize("existing", ["none", "dataset"])
def test_a_failed_export_leaves_no_trace(exported, trained, part_stl, tmp_path, monkeypatch, existing):
    import shutil

    import tmpl.dataset.export
    import tmpl.render

    real = tmpl.render.Renderer.render
    calls = []

    def failing(self, *a, **k):  # the disk fills up at the fifth view
        calls.append(1)
        if len(calls) == 5:
            raise OSError(28, "No space left on device")
        return real(self, *a, **k)

    monkeypatch.setattr(tmpl.render.Renderer, "render", failing)
    ds = tmp_path / "ds"
    if existing == "dataset":
        shutil.copytree(exported[2], ds)
    before = _tree(tmp_path)
    with pytest.raises(OSError):
        tmpl.dataset.export.export_database(trained.path, ds, "fresh", 5, part_stl)
    assert len(calls) == 5 and _tree(tmp_path) == before  # no split, no model, no temporary folder


def test_evaluate_refuses_a_file_as_scores_folder_before_work_and_replaces_old_errors(exported, tmp_path):
    db, split, out = exported
    g = split.scene_gt(1)[0][0]
    csv = write_results([Estimate(1, 0, 3, 1.0, g.R_cam_obj, g.t_cam_obj, 0.1)], tmp_path / "t_block-train.csv")
    args = ("evaluate", csv, "--dataset", out, "--split", "train_tmpl", "--targets", out / "targets5.json",
            "--no-vsd")
    res = invoke(*args, "-o", csv)
    assert res.exit_code == 2 and "is a file" in res.output
    scores = tmp_path / "s"
    stale = scores / "errors" / "error=old" / "errors_000001.json"
    stale.parent.mkdir(parents=True)
    stale.write_text("[]")
    res = invoke(*args, "-o", scores)
    assert res.exit_code == 0, res.output
    assert not stale.exists()  # the older evaluation's errors went with it, not mixed into the new one
    assert (scores / "recall.png").is_file() and json.loads((scores / "scores_bop19.json").read_text())
    assert not [p for p in tmp_path.rglob("*") if ".tmp-" in p.name]


def test_bop_score_tiers_keep_the_detectors_order():
    from tmpl.dataset.run import bop_score
    from tmpl.detect import Detection

    def det(score, z, refined=False, verified=False, vz=float("nan"), share=0.5):
        d = Detection("block", 0, score, np.zeros(4), np.eye(3), np.zeros(3), np.zeros(2), z)
        if refined:
            d.R_cam_obj_refined, d.t_cam_obj_refined = np.eye(3), np.zeros(3)
            d.verification, d.verification_significance, d.verified = share, vz, verified
        return d

    verified = [bop_score(det(70, 5, True, True, vz)) for vz in (40.0, 12.0, 3.0)]
    # The unverified by their confirmed share, whatever their significance says.
    failed = [bop_score(det(99, 50, True, False, vz, share)) for vz, share in
              ((-2.0, 1.0), (8.0, 0.7), (40.0, 0.0), (8.0, float("nan")))]
    coarse = [bop_score(det(s, 1e3), "score") for s in (99.0, 80.0)] + [bop_score(det(95, z), "significance")
                                                                      for z in (30.0, -4.0)]
    assert all(2 <= s < 3 for s in verified) and all(1 <= s < 2 for s in failed)
    assert all(0 < s < 1 for s in coarse)
    assert verified == sorted(verified, reverse=True) and failed == sorted(failed, reverse=True)
    assert coarse[:2] == sorted(coarse[:2], reverse=True) and coarse[2] > coarse[3]


def test_detect_dataset_detects_each_target_object_on_its_own(exported):
    from tmpl.dataset.bop import Target
    from tmpl.dataset.run import detect_dataset
    from tmpl.detect import Detection

    db, split, _ = exported
    calls = []

    def fn(img, cam, objects=None):
        calls.append(objects)
        names = objects or ("block", "other")
        return [Detection(n, 0, 80.0, np.zeros(4), np.eye(3), np.zeros(3), np.zeros(2), 3.0) for n in names]

    # Image 7 also lists object 9, which no database is of: it is not detected.
    targets = [Target(1, 0, 3, 1), Target(1, 7, 3, 1), Target(1, 7, 9, 1)]
    ests, boxes = detect_dataset(split, fn, {"block": 3, "other": 4}, targets)
    assert calls == [("block",), ("block",)]
    assert [(e.im_id, e.obj_id) for e in ests] == [(0, 3), (7, 3)] and len(boxes) == 2
    calls.clear()
    ests, _ = detect_dataset(split, fn, {"block": 3, "other": 4}, targets, per_object=False)
    assert calls == [None, None] and [(e.im_id, e.obj_id) for e in ests] == [(0, 3), (0, 4), (7, 3), (7, 4)]


def test_detector_subset_detects_one_part_alone(exported):
    from tmpl.detect import Detector
    from tmpl.errors import InputError
    from tmpl.templates import load_db

    db, split, _ = exported
    other = load_db(db.path)
    other.name = "other"
    img = cv2_read(split.image_path(1, 7))
    both = Detector([db, other])
    alone = [d.to_dict() for d in Detector([db]).detect(img)]
    assert alone and [d.to_dict() for d in both.detect(img, objects=("block",))] == alone
    assert {d.object for d in both.detect(img, objects=("other",))} == {"other"}
    with pytest.raises(InputError, match="no database of nothing"):
        both.detect(img, objects=("nothing",))


def cv2_read(path):
    from tmpl.images import read_image

    return read_image(path)


def test_detect_dataset_writes_unverified_poses_below_verified_ones_unless_verified_only(exported, tmp_path):
    db, split, out = exported
    rows = {}
    for flag in ((), ("--verified-only",)):
        res = invoke("detect", "--dataset", out, "--split", "train_tmpl", "--targets", out / "targets5.json",
                     "--db", db.path, "--obj-map", "block=3", "--top", 5, "-o", tmp_path / f"r{len(flag)}.csv", *flag)
        assert res.exit_code == 0, res.output
        rows[flag] = [r.split(",") for r in (tmp_path / f"r{len(flag)}.csv").read_text().splitlines()[1:]]
    every, verified = rows[()], rows[("--verified-only",)]
    assert verified and all(float(r[3]) >= 2 for r in verified)
    assert any(1 <= float(r[3]) < 2 for r in every)  # the unverified refined poses, below
    # Failed places spend the refinement budget too (refine_keep), so the verified rows are a subset.
    assert {tuple(r[:6]) for r in every if float(r[3]) >= 2} <= {tuple(r[:6]) for r in verified}
    res = invoke("detect", split.image_path(1, 7), "--db", db.path, "--verified-only")
    assert res.exit_code == 2 and "only with --dataset" in res.output
