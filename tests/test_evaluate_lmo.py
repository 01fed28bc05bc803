"""`tmpl evaluate` on the LM-O frames in ../shared/data/lmo-dev (skipped when absent).

The ground truth itself as results scores 1; planted errors give the recalls they must.
"""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import shared_data
from tmpl.cli import app
from tmpl.dataset.bop import BopSplit, Estimate, write_results


@pytest.fixture(scope="module")
def lmo():
    return BopSplit(shared_data("lmo-dev"), "test")


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _truth(split, shift=None, extra=None):
    """One estimate per target instance: the truth, optionally shifted (m) or with an extra estimate."""
    out = []
    targets = {(t.scene_id, t.im_id, t.obj_id) for t in split.targets()}
    info = split.models_info()
    for s in split.scene_ids():
        for im, gts in sorted(split.scene_gt(s).items()):
            for g in gts:
                if (s, im, g.obj_id) not in targets:
                    continue
                t = g.t_cam_obj + (shift(info[g.obj_id].diameter) if shift else 0)
                out.append(Estimate(s, im, g.obj_id, 0.5, g.R_cam_obj, t, 0.25))
                if extra:
                    out.append(extra(s, im, g))
    return out


def _evaluate(split, ests, tmp_path, name="m_lmo-test.csv"):
    csv = write_results(ests, tmp_path / name)
    res = invoke("evaluate", csv, "--dataset", split.root, "-o", tmp_path / "scores")
    assert res.exit_code == 0, res.output
    return json.loads((tmp_path / "scores" / "scores_bop19.json").read_text()), res.output


def test_truth_as_results_scores_one(lmo, tmp_path):
    s, out = _evaluate(lmo, _truth(lmo), tmp_path)
    assert s["bop19_average_recall_mssd"] == 1.0 and s["bop19_average_recall_mspd"] == 1.0
    assert s["bop19_average_recall"] == 1.0 and s["add_s_0.1d"] == 1.0 and s["5cm5deg"] == 1.0
    assert s["bop19_average_recall_vsd"] is None and "no depth" in s["notes"][0]  # lmo-dev has no depth
    assert s["bop19_average_time_per_image"] == 0.25 and s["format"] == 1
    assert sorted(s["per_object"], key=int) == ["1", "5", "6", "8", "9", "10", "11", "12"]
    assert s["per_object"]["10"]["adds"] and not s["per_object"]["1"]["adds"]  # eggbox, glue: symmetric
    errs = json.loads((tmp_path / "scores" / "errors" / "error=mssd_ntop=-1" / "errors_000002.json").read_text())
    assert len(errs) == len(lmo.targets()) and {"im_id", "obj_id", "est_id", "score", "errors", "scene_id",
                                                "gt_visib_fracts"} <= set(errs[0])
    assert (tmp_path / "scores" / "recall.png").stat().st_size > 1000
    assert "AR_MSSD" in out and "all" in out


def test_shifted_truth_has_the_planted_recalls(lmo, tmp_path):
    # Every estimate 0.22 diameters off along x: MSSD = 0.22 d exactly (symmetries cannot do better
    # for a pure shift, each being an involution), so MSSD recall is 0 below 0.25 d and 1 from it:
    # 6 of 10 thresholds.  ADD = 0.22 d > 0.1 d for the asymmetric parts (ADD-S, to the nearest
    # point, may be less for the symmetric); 5 cm 5 deg holds where 0.22 d < 50 mm.
    s, _ = _evaluate(lmo, _truth(lmo, shift=lambda d: np.array([0.22 * d, 0, 0])), tmp_path)
    assert s["bop19_average_recall_mssd"] == pytest.approx(0.6, abs=1e-12)
    info = lmo.models_info()
    for o, row in s["per_object"].items():
        assert row["adds"] or row["add_s_0.1d"] == 0.0
        assert row["5cm5deg"] == (1.0 if 0.22 * info[int(o)].diameter < 0.05 else 0.0), o
    assert 0.0 < s["bop19_average_recall_mspd"] < 1.0


def test_only_the_top_inst_count_estimates_count(lmo, tmp_path):
    far = lambda s, im, g, score: Estimate(s, im, g.obj_id, score, g.R_cam_obj, g.t_cam_obj + [0.5, 0, 0], 0.25)
    # A wrong estimate ranked below the truth changes nothing; ranked above it (every LM-O target has
    # inst_count 1), it takes the only slot and the truth is not looked at.
    low, _ = _evaluate(lmo, _truth(lmo, extra=lambda s, im, g: far(s, im, g, 0.1)), tmp_path / "a")
    high, _ = _evaluate(lmo, _truth(lmo, extra=lambda s, im, g: far(s, im, g, 0.9)), tmp_path / "b")
    assert low["bop19_average_recall"] == 1.0 and high["bop19_average_recall"] == 0.0


def test_unknown_image_names_the_csv_line(lmo, tmp_path):
    ests = _truth(lmo)[:3] + [Estimate(2, 99999, 1, 0.5, np.eye(3), np.array([0, 0, 1.0]), 0.25)]
    csv = write_results(ests, tmp_path / "bad_lmo-test.csv")
    res = invoke("evaluate", csv, "--dataset", lmo.root, "-o", tmp_path / "s")
    assert res.exit_code == 2 and "bad_lmo-test.csv:5: image 99999 is not in scene 2" in res.output
    assert not (tmp_path / "s").exists()
    ests[-1] = Estimate(2, 3, 77, 0.5, np.eye(3), np.array([0, 0, 1.0]), 0.25)
    res = invoke("evaluate", write_results(ests, csv), "--dataset", lmo.root, "-o", tmp_path / "s")
    assert res.exit_code == 2 and ":5: object 77 is not in the dataset" in res.output


def _outline_box(cam, z, x0, y0, x1, y1, n=30):
    """A rectangle's outline in the image of `cam` at depth `z` (identity pose): 4n points, inward normals."""
    from tmpl.refine import ContourModel

    t = np.linspace(0.0, 1.0, n, endpoint=False)
    sides = [(x0 + (x1 - x0) * t, np.full(n, y0), 0.0, 1.0), (x0 + (x1 - x0) * t, np.full(n, y1), 0.0, -1.0),
             (np.full(n, x0), y0 + (y1 - y0) * t, 1.0, 0.0), (np.full(n, x1), y0 + (y1 - y0) * t, -1.0, 0.0)]
    P = np.concatenate([np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, np.full(n, z)], 1)
                        for u, v, _, _ in sides])
    Q = np.concatenate([np.tile([nx, ny, 0.0], (n, 1)) for _, _, nx, ny in sides])
    return ContourModel([P], [Q], np.eye(3)[None], np.zeros((1, 3)), np.array([0.0, 0.0, z]), [np.zeros(len(P), bool)])


def test_dataset_refinement_keeps_to_the_parts_own_edges_where_clutter_lies_near():
    """A real frame's part: a faint outline (grey 100 on 85) and, 14 pixels outside two of its
    sides, a strong edge of the clutter around (a black line on white).  Refined from the true
    pose with a single image's refinement (level 1 then 0, +-8 pixels of each level, 16 at level
    0), it reaches the clutter's edges and takes them for the part's, and the pose walks 15 mm
    and more towards the camera (as the LM-O frames' cat walked off its truth:
    ``DatasetDetectConfig``'s notes); ``tmpl detect --dataset``'s refinement (the same levels,
    +-4 pixels of each) keeps the truth, as level 0 alone at +-4 does.  The fields set nothing
    else."""
    from dataclasses import replace

    from tmpl.camera import DEFAULT_CAMERA
    from tmpl.dataset.run import DatasetDetectConfig
    from tmpl.detect import DetectParams
    from tmpl.refine import CameraView, refine_pose

    cam, z = DEFAULT_CAMERA, 0.5
    model = _outline_box(cam, z, 220, 160, 420, 320)
    img = np.full((cam.height, cam.width), 85, np.uint8)
    img[160:320, 220:420] = 100
    img[126:146, 186:450] = 255  # white tiles above and left of the part, a black line at their border
    img[126:350, 186:206] = 255
    img[146, 206:430] = 0
    img[146:330, 206] = 0
    view = CameraView.from_image(np.dstack([img] * 3), cam)
    single = DetectParams().outline_only().refinement
    dataset = DatasetDetectConfig().detect_params().refinement
    level0 = DatasetDetectConfig(refine_levels=(0,), refine_search_px=4).detect_params().refinement
    assert dataset.levels == single.levels and dataset.search_px < single.search_px
    for other in (dataset, level0):
        assert replace(other, levels=single.levels, search_px=single.search_px) == single
    wide = refine_pose(model, [view], np.eye(4), single).T_base_obj
    assert wide[2, 3] < -0.015, wide  # nearer by more than 3 % of the distance
    for params in (dataset, level0):
        kept = refine_pose(model, [view], np.eye(4), params).T_base_obj
        assert np.abs(kept[:3, 3]).max() < 0.001 and np.allclose(kept[:3, :3], np.eye(3), atol=1e-3), (params, kept)


def test_dataset_detection_screens_more_places_than_it_refines(trained):
    """``tmpl detect --dataset`` screens 64 places per object and image (the LM-O frames' true
    places rank far below 8th by the coarse significance) and refines the best screened 8 of
    them: on a scene where the fixture part lies among more than 8 coarse places, the dataset's
    detector screens them all, the single image's 8, and both finish no more than 8."""
    from dataclasses import replace

    from tmpl.dataset.run import DatasetDetectConfig
    from tmpl.detect import DetectParams, Detector
    from tmpl.templates import load_db

    p = DatasetDetectConfig().detect_params()
    assert p.screen_top == 64 and p.refine_top == DetectParams().refine_top == 8
    db = load_db(trained.path)
    rng = np.random.default_rng(3)
    img = (rng.random((db.camera.height, db.camera.width)) < 0.5).astype(np.uint8) * 255  # dense clutter
    img = np.dstack([img] * 3)
    screened = {}
    for name, params in (("dataset", p), ("single", replace(DetectParams(), keep_unverified=True))):
        det = Detector([db], replace(params, threshold=40.0))
        calls = []
        real = det._refine

        def spy(groups, parts, pyramids, camera, real=real, calls=calls):
            calls.append(len(groups))
            return real(groups, parts, pyramids, camera)

        det._refine = spy
        dets = det.detect(img)
        screened[name] = calls[0]
        assert sum(d.refined for d in dets) <= 8
    assert screened["single"] == 8 and 8 < screened["dataset"] <= 64, screened


def test_dataset_search_keeps_every_coarse_candidate_of_a_vga_image():
    """``tmpl detect --dataset``'s coarse search caps nothing at 640 x 480: every grid position of
    the coarsest level may keep its `candidates_per_position` templates (on the LM-O frames about
    8000 candidates passed, and the cap of 4000 cut them by a score that does not tell views
    apart)."""
    from tmpl.dataset.run import DatasetDetectConfig

    p = DatasetDetectConfig().detect_params()
    top = p.match.T_at(1)  # the databases' two pyramid levels: the coarsest is level 1
    positions = (640 // 2 // top) * (480 // 2 // top)
    assert p.match.max_candidates >= p.match.candidates_per_position * positions
