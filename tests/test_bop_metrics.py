"""BOP errors, matching and recalls against hand-computed cases; the BOP files' readers and writers."""

import math

import numpy as np
import pytest

from tmpl.dataset import metrics as M
from tmpl.dataset.bop import (Estimate, GtInfo, GtPose, ModelInfo, SceneCamera, Target, read_models_info,
                              read_results, read_scene_camera, read_scene_gt, write_models_info, write_results,
                              write_scene_camera, write_scene_gt, write_scene_gt_info, write_targets)
from tmpl.errors import InputError
from tmpl.frames import exp_so3

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
HALF = np.array([0.03, 0.02, 0.01])  # a 60 x 40 x 20 mm box's half extents (m)
CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * HALF
R0, T0 = exp_so3([0.3, -0.2, 0.1]), np.array([0.01, -0.02, 0.5])
NO_SYM = np.eye(4)[None]


def _rot(axis, angle):
    return exp_so3(np.asarray(axis, float) * angle)


def test_identity_pose_has_zero_errors():
    for e in (M.mssd(R0, T0, R0, T0, CORNERS, NO_SYM), M.mspd(R0, T0, R0, T0, K, CORNERS, NO_SYM),
              M.add(R0, T0, R0, T0, CORNERS), M.adi(R0, T0, R0, T0, CORNERS), M.re_deg(R0, R0), M.te(T0, T0)):
        assert e == pytest.approx(0.0, abs=1e-9)


def test_translation_gives_known_mssd_mspd_add():
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    dx = 0.01
    t_est = t + [dx, 0, 0]
    assert M.mssd(R, t_est, R, t, CORNERS, NO_SYM) == pytest.approx(dx)
    assert M.add(R, t_est, R, t, CORNERS) == pytest.approx(dx)
    assert M.te(t_est, t) == pytest.approx(dx)
    # A shift along x moves every projection by fx * dx / z: the largest at the nearest corners.
    z_near = t[2] - HALF[2]
    assert M.mspd(R, t_est, R, t, K, CORNERS, NO_SYM) == pytest.approx(600.0 * dx / z_near)


def test_add_is_the_mean_and_adi_the_mean_nearest_distance():
    """Hand-computed: two points, the estimate turned 180 deg about z through the first one.  ADD's
    distances are 0 and 2 (mean 1, not the max 2 that MSSD takes); ADI pairs the turned second point
    with the first (distance 1), so 0.5."""
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    t = np.array([0.0, 0.0, 3.0])
    R_flip = _rot([0, 0, 1], math.pi)
    assert M.add(R_flip, t, np.eye(3), t, pts) == pytest.approx(1.0)
    assert M.adi(R_flip, t, np.eye(3), t, pts) == pytest.approx(0.5)


def test_rotation_error_degrees():
    assert M.re_deg(_rot([0, 0, 1], math.radians(30)) @ R0, R0) == pytest.approx(30.0)
    assert M.re_deg(_rot([1, 0, 0], math.pi) @ R0, R0) == pytest.approx(180.0)


def _box_info(syms=()):
    return ModelInfo(float(2 * np.linalg.norm(HALF)), -HALF, 2 * HALF, np.array(syms).reshape(-1, 4, 4))


def _T(R, t=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def test_symmetric_box_has_zero_mssd_for_its_symmetries_only():
    syms_box = [_T(_rot(a, math.pi)) for a in np.eye(3)]
    S = M.symmetry_transforms(_box_info(syms_box))
    assert S.shape == (4, 4, 4) and np.allclose(S[0], np.eye(4))
    for T in syms_box:
        R_est = R0 @ T[:3, :3]
        assert M.mssd(R_est, T0, R0, T0, CORNERS, S) == pytest.approx(0.0, abs=1e-12)
        assert M.mspd(R_est, T0, R0, T0, K, CORNERS, S) == pytest.approx(0.0, abs=1e-9)
        assert M.mssd(R_est, T0, R0, T0, CORNERS, NO_SYM) > 0.01  # without the symmetries: wrong
    # 90 deg about z is no symmetry of a 60 x 40 box: every corner moves by sqrt(2) * its xy radius.
    R_est = R0 @ _rot([0, 0, 1], math.pi / 2)
    assert M.mssd(R_est, T0, R0, T0, CORNERS, S) == pytest.approx(math.sqrt(2) * np.linalg.norm(HALF[:2]))


def test_continuous_symmetry_discretised_as_bop_toolkit():
    info = ModelInfo(0.1, symmetries_discrete=np.array([_T(_rot([1, 0, 0], math.pi))]),
                     symmetries_continuous=((np.array([0.0, 0.0, 2.0]), np.zeros(3)),))
    S = M.symmetry_transforms(info, 0.01)
    n = math.ceil(math.pi / 0.01)
    assert len(S) == 2 * n  # (identity + flip) x n rotations, rotation 0 included
    assert np.allclose(S[1][:3, :3], _rot([0, 0, 1], 2 * math.pi / n))
    # A cylinder (radius 30, height 40 mm) turned by any angle about its axis: MSSD within a step.
    ang = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    pts = np.concatenate([np.c_[0.03 * np.cos(ang), 0.03 * np.sin(ang), np.full(36, z)] for z in (-0.02, 0.02)])
    R_est = R0 @ _rot([0, 0, 1], 0.7371)
    e = M.mssd(R_est, T0, R0, T0, pts, S)
    assert e <= 0.03 * 2 * math.sin(math.pi / n / 2) + 1e-12
    assert M.mssd(R_est, T0, R0, T0, pts, NO_SYM) > 0.02


def test_offset_of_a_continuous_symmetry_rotates_about_that_line():
    off = np.array([0.01, 0.0, 0.0])
    S = M.symmetry_transforms(ModelInfo(0.1, symmetries_continuous=((np.array([0, 0, 1.0]), off),)), 0.5)
    for T in S:
        assert np.allclose(T[:3, :3] @ off + T[:3, 3], off)  # points on the axis stay


def _depth_box(h=8, w=8, z=1000.0, box=(2, 6, 2, 6)):
    d = np.zeros((h, w))
    d[box[0]:box[1], box[2]:box[3]] = z
    return d


def test_vsd_on_tiny_depth_maps():
    Kd = np.array([[100.0, 0, 3.5], [0, 100.0, 3.5], [0, 0, 1]])
    gt = _depth_box()
    taus = [0.05, 0.2]
    assert M.vsd(gt.copy(), gt, gt, Kd, 15.0, taus, 100.0) == [0.0, 0.0]
    # An estimate off the object (no common pixels): every visible pixel disagrees.
    off = _depth_box(box=(0, 2, 6, 8))
    assert M.vsd(gt.copy(), off, gt, Kd, 15.0, taus, 100.0) == [1.0, 1.0]
    # Half of the 16 object pixels 10 mm deeper (0.1 d with d = 100 mm): errors at tau 0.05 only.
    est = gt.copy()
    est[2:4, 2:6] += 10.0
    e = M.vsd(gt.copy(), est, gt, Kd, 15.0, taus, 100.0)
    assert e[1] == 0.0
    assert 0.4 < e[0] <= 0.5  # 8 of 16 pixels (distance, not z: a hair over 0.1 d in the corners)
    # An occluder 50 mm in front of the lower half hides it in both: only the upper half counts.
    test = gt.copy()
    test[4:8, :] = 950.0
    est2 = gt.copy()
    est2[4:6, 2:6] += 100.0  # wrong where hidden: no error
    assert M.vsd(test, est2, gt, Kd, 15.0, taus, 100.0) == [0.0, 0.0]
    # Nothing visible at all: 1.
    assert M.vsd(gt, np.zeros_like(gt), np.zeros_like(gt), Kd, 15.0, taus, 100.0) == [1.0, 1.0]


def test_dist_image_is_distance_from_centre():
    Kd = np.array([[2.0, 0, 0], [0, 2.0, 0], [0, 0, 1]])
    d = M.dist_image(np.full((3, 3), 4.0), Kd)
    assert d[0, 0] == pytest.approx(4.0) and d[2, 2] == pytest.approx(4.0 * math.sqrt(3.0))


def _errs(est_id, score, errors):
    return {"est_id": est_id, "score": score, "errors": {g: [v] for g, v in errors.items()}}


def test_matching_by_score_lowest_error_and_validity():
    errs = [_errs(0, 0.5, {0: 0.1, 1: 0.05}), _errs(1, 0.9, {0: 0.08, 1: 0.02})]
    m = M.match_poses(errs, [0.2], [True, True])
    assert [(x["est_id"], x["gt_id"]) for x in m] == [(1, 1), (0, 0)]  # best score first, lowest error
    assert [x["gt_id"] for x in M.match_poses(errs, [0.2], [True, False])] == [0]  # gt 1 not valid
    assert [(x["est_id"], x["gt_id"]) for x in M.match_poses(errs, [0.1], [True, True])] == [(1, 1)]  # 0.1 < 0.1 fails
    # The threshold is strict: an error equal to it does not match.
    assert M.match_poses([_errs(0, 1.0, {0: 0.2})], [0.2], [True]) == []
    # Two-element errors (5 cm 5 deg): both elements below.
    assert M.match_poses([{"est_id": 0, "score": 1, "errors": {0: [4.0, 60.0]}}], [5.0, 50.0], [True]) == []


def test_valid_ground_truths_bop19_and_visib_threshold():
    objs, vis = [1, 1, 2, 1], [0.3, 0.8, 0.05, 0.5]
    assert M.valid_gt_mask(objs, vis, {1: 2}) == [False, True, False, True]  # the 2 most visible of obj 1
    assert M.valid_gt_mask(objs, vis, {1: 1, 2: 1}) == [False, True, True, False]
    assert M.valid_gt_mask(objs, vis, {1: 3, 2: 1}, visib_gt_min=0.1) == [True, True, False, True]


def test_localization_scores_per_object():
    rec, obj, counts = M.localization_scores([(1, True, True), (1, True, False), (2, True, True), (2, False, True)])
    assert rec == pytest.approx(2 / 3) and obj == {1: 0.5, 2: 1.0} and counts[2] == (1, 1)
    assert M.localization_scores([])[0] == 0.0


def test_bop_thresholds_are_bop_toolkits_grid():
    assert M.bop_thresholds(0.05, 0.51, 0.05) == list(np.arange(0.05, 0.51, 0.05))
    assert len(M.bop_thresholds(5, 51, 5)) == 10


# --- files ----------------------------------------------------------------------------------------

def test_results_csv_round_trip(tmp_path):
    ests = [Estimate(2, 3, 1, 0.75, R0, T0, 0.123), Estimate(2, 3, 5, 0.5, np.eye(3), np.array([0.1, 0.2, 1.0]), 0.123),
            Estimate(2, 4, 1, 1e-3, R0.T, -T0, 0.2)]
    p = write_results(ests, tmp_path / "tmpl_lmo-test.csv")
    back = read_results(p)
    assert len(back) == 3
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time)
        assert np.array_equal(a.R_cam_obj, b.R_cam_obj) and np.allclose(a.t_cam_obj, b.t_cam_obj, rtol=1e-15)
    assert [b.line for b in back] == [2, 3, 4]
    assert p.read_text().splitlines()[1].split(",")[5].split()[2] == "500.0"  # t in mm


@pytest.mark.parametrize("row, message", [
    ("2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500", "expected 7"),
    ("2,3,x,0.5,1 0 0 0 1 0 0 0 1,0 0 500,0.1", "integers"),
    ("2,3,1,high,1 0 0 0 1 0 0 0 1,0 0 500,0.1", "non-numeric"),
    ("2,3,1,0.5,1 0 0 0 1 0 0 0 2,0 0 500,0.1", "not a rotation"),
    ("2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 500,0.1", "R needs 9 and t 3"),
    ("2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,0.3", "differs from 0.1 s on line 2"),
])
def test_bad_results_rows_name_their_line(tmp_path, row, message):
    p = tmp_path / "r.csv"
    p.write_text("scene_id,im_id,obj_id,score,R,t,time\n2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,0.1\n" + row + "\n")
    with pytest.raises(InputError, match=f"r.csv:3: .*{message}"):
        read_results(p)


def test_bad_results_header(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text("scene,im,obj,score,R,t,time\n")
    with pytest.raises(InputError, match="r.csv:1: expected the header"):
        read_results(p)


def test_models_info_round_trip_mm_to_m(tmp_path):
    T = _T(_rot([0, 0, 1], math.pi), [0.002, 0, 0])
    info = {7: ModelInfo(0.1, np.array([-0.05, -0.02, -0.01]), np.array([0.1, 0.04, 0.02]), T[None],
                         ((np.array([0, 0, 1.0]), np.array([0.001, 0, 0])),))}
    p = write_models_info(info, tmp_path / "models_info.json")
    import json

    raw = json.loads(p.read_text())["7"]
    assert raw["diameter"] == pytest.approx(100.0) and raw["symmetries_discrete"][0][3] == pytest.approx(2.0)
    back = read_models_info(p)[7]
    assert back.diameter == pytest.approx(0.1) and np.allclose(back.symmetries_discrete, T[None])
    assert np.allclose(back.symmetries_continuous[0][1], [0.001, 0, 0]) and back.symmetric


def test_scene_files_round_trip(tmp_path):
    cams = {0: SceneCamera(K, 0.1, _T(R0, T0)), 5: SceneCamera(K, 1.0)}
    back = read_scene_camera(write_scene_camera(cams, tmp_path / "scene_camera.json"))
    assert np.allclose(back[0].T_cam_world, cams[0].T_cam_world) and back[5].T_cam_world is None
    assert back[0].depth_scale == 0.1
    gts = {0: [GtPose(3, R0, T0)]}
    g = read_scene_gt(write_scene_gt(gts, tmp_path / "scene_gt.json"))[0][0]
    assert g.obj_id == 3 and np.allclose(g.R_cam_obj, R0) and np.allclose(g.t_cam_obj, T0)
    write_scene_gt_info({0: [GtInfo((1, 2, 3, 4), (1, 2, 3, 4), 10, 10, 5, 0.5)]}, tmp_path / "i.json")
    write_targets([Target(1, 0, 3, 1)], tmp_path / "t.json")


def test_bad_scene_gt_is_one_line(tmp_path):
    p = tmp_path / "scene_gt.json"
    p.write_text('{"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1]}]}')
    with pytest.raises(InputError, match="image 0 instance 0.*9"):
        read_scene_gt(p)


def test_a_missing_dataset_file_is_named(tmp_path):
    from tmpl.dataset.bop import BopSplit

    write_scene_camera({0: SceneCamera(K)}, tmp_path / "test" / "000001" / "scene_camera.json")
    split = BopSplit(tmp_path, "test")
    assert split.scene_ids() == [1] and 0 in split.scene_camera(1)
    with pytest.raises(InputError, match=r"000001/scene_gt.json: missing file"):
        split.scene_gt(1)
    with pytest.raises(InputError, match=r"models_info.json: missing file"):
        split.models_info()
    with pytest.raises(InputError, match=r"test_targets_bop19.json: missing file"):
        split.targets()
    with pytest.raises(InputError, match=r"no split 'val'"):
        BopSplit(tmp_path, "val")
