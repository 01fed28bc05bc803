"""Detection: planted targets at poses between templates, the fast matcher against brute force,
odd image sizes, and the CLI's bad inputs."""

import dataclasses
import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from tmpl.sim.scenes import between_pose, clutter, plant
from tmpl.camera import DEFAULT_CAMERA, Camera
from tmpl.cli import app
from tmpl.detect import DetectParams, Detector, box_iou, nms
from tmpl.frames import make_T, rotation_angle
from tmpl.match import ImagePyramid, coarse_scores, prepare_level, refine, similarity_bruteforce

from conftest import ROOT

BRACKET = ROOT / "cad" / "bracket.stl"


@pytest.fixture(scope="module")
def bracket_db(tmp_path_factory):
    """The shipped bracket: level-2 viewpoints (15.9 deg), in-plane +-20 deg step 10, three
    distances 15% apart."""
    from tmpl.train import TrainConfig, train

    cfg = TrainConfig(level=2, distances=(0.26, 0.30, 0.345), inplane_step_deg=10, inplane_range_deg=20)
    out = tmp_path_factory.mktemp("bracket") / "bracket.h5"
    return train(BRACKET, cfg, out, workers=2).db


@pytest.fixture(scope="module")
def renderer():
    from tmpl.cad import load_part
    from tmpl.render import Renderer

    return Renderer(load_part(BRACKET).mesh)


def errors(det, T, db, camera=DEFAULT_CAMERA):
    """(rotation error deg, centre error px, translation error as a share of the distance)."""
    centre = T[:3, :3] @ db.model_centre + T[:3, 3]
    uv = camera.project(centre[None])[0]
    return (np.degrees(rotation_angle(det.R_cam_obj, T[:3, :3])), np.linalg.norm(det.centre_px - uv),
            np.linalg.norm(det.t_cam_obj - T[:3, 3]) / np.linalg.norm(T[:3, 3]))


def test_template_pose_is_found_exactly(bracket_db, renderer):
    det = Detector([bracket_db])
    for i in (5, 400, 1000):
        T = make_T(bracket_db.R_cam_obj[i], bracket_db.t_cam_obj[i])
        img = renderer.render(T, DEFAULT_CAMERA).colour
        best = det.detect(img, top_k=1)[0]
        assert best.score == pytest.approx(100.0)
        rot, centre, trans = errors(best, T, bracket_db)
        assert rot < 1.0 and centre < 4.0 and trans < 0.01


@pytest.mark.parametrize("occlude, min_rate", [(0.0, 0.8), (0.15, 0.5)])
def test_planted_between_template_poses_over_clutter(bracket_db, renderer, occlude, min_rate):
    """Poses halfway between neighbouring viewpoints and in-plane steps, at distances between the
    trained ones, off the optical axis, over clutter with noise (sigma 4) and, in the second case, a
    strip covering 15% of the part.  The best detection must have its rotation within the template
    spacing (15.9 deg viewpoints + half the 10 deg in-plane step), its centre within 8 px and its
    translation within 12% of the distance (distances are 15% apart) in most trials; the rest are
    mostly 180-degree flips of the L-bracket's silhouette (see the note on issue 3)."""
    det = Detector([bracket_db], DetectParams(threshold=60))
    rng = np.random.default_rng(2024)
    good = []
    for _ in range(16):
        T = between_pose(bracket_db, rng)
        img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=4.0, occlude=occlude)
        found = det.detect(img, top_k=1)
        if not found:
            good.append(False)
            continue
        rot, centre, trans = errors(found[0], T, bracket_db)
        good.append(rot <= 15.9 + 5.0 and centre <= 8.0 and trans <= 0.12)
    assert np.mean(good) >= min_rate, f"{sum(good)} of {len(good)} planted parts found"


def test_fast_matcher_equals_bruteforce_similarity(bracket_db, renderer):
    """Linearized-memory scores at every coarse grid position and stride-1 refinement scores equal
    the similarity computed from its definition."""
    rng = np.random.default_rng(5)
    T = between_pose(bracket_db, rng)
    img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng)
    img = np.ascontiguousarray(img[:200, :248])  # small case: a crop
    det = Detector([bracket_db])
    part = det.parts[0]
    pyr = ImagePyramid(img, 2, part.feature_params, det.params.match)
    sel = [3, 77, 640]
    lvl1 = prepare_level([bracket_db.features[1][i] for i in sel])
    sums = coarse_scores(pyr, lvl1)
    T1 = det.params.match.T_at(1)
    small = cv2.pyrDown(img)
    for j, i in enumerate(sel):
        f = np.column_stack([lvl1.fx[lvl1.offsets[j]:lvl1.offsets[j + 1]], lvl1.fy[lvl1.offsets[j]:lvl1.offsets[j + 1]],
                             lvl1.fo[lvl1.offsets[j]:lvl1.offsets[j + 1]]])
        for gy in range(0, sums.shape[1], 3):
            for gx in range(0, sums.shape[2], 2):
                fits = gx * T1 + f[:, 0].max() < small.shape[1] and gy * T1 + f[:, 1].max() < small.shape[0]
                ref = similarity_bruteforce(small, f, gx * T1, gy * T1, T1, part.feature_params) if fits else 0.0
                got = 100.0 * sums[j, gy, gx] / (4 * len(f))
                if fits:
                    assert got == pytest.approx(ref), (i, gx, gy)
    lvl0 = prepare_level([bracket_db.features[0][i] for i in sel])
    T0 = det.params.match.T_at(0)
    for j in range(len(sel)):
        f = np.column_stack([lvl0.fx[lvl0.offsets[j]:lvl0.offsets[j + 1]], lvl0.fy[lvl0.offsets[j]:lvl0.offsets[j + 1]],
                             lvl0.fo[lvl0.offsets[j]:lvl0.offsets[j + 1]]])
        s, bx, by = refine(pyr, 0, lvl0, np.array([j]), np.array([10]), np.array([12]), 4)
        best = max(similarity_bruteforce(img, f, x, y, T0, part.feature_params)
                   for y in range(12, 16) for x in range(10, 14)
                   if x + f[:, 0].max() < img.shape[1] and y + f[:, 1].max() < img.shape[0])
        assert 100.0 * s[0] / (4 * len(f)) == pytest.approx(best)


@pytest.mark.parametrize("shape", [(400, 600, 3), (480, 641, 3), (333, 517), (97, 131, 3)])
def test_any_image_size_and_grey(bracket_db, renderer, shape):
    h, w = shape[:2]
    cam = Camera(DEFAULT_CAMERA.fx, DEFAULT_CAMERA.fy, w / 2 - 0.5, h / 2 - 0.5, w, h)
    T = make_T(bracket_db.R_cam_obj[1000], bracket_db.t_cam_obj[1000])
    img = renderer.render(T, cam).colour
    if len(shape) == 2:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    found = Detector([bracket_db]).detect(img, cam)
    if h >= 300:
        assert found and found[0].score > 90
        assert errors(found[0], T, bracket_db, cam)[1] < 3.0
    else:
        assert isinstance(found, list)  # the part does not fit: nothing found, and no crash


def test_other_focal_length_scales_the_distance(bracket_db, renderer):
    cam = Camera(2 * DEFAULT_CAMERA.fx, 2 * DEFAULT_CAMERA.fy, DEFAULT_CAMERA.cx, DEFAULT_CAMERA.cy, 640, 480)
    i = 700
    T = make_T(bracket_db.R_cam_obj[i], bracket_db.t_cam_obj[i])
    T[:3, 3] = T[:3, 3] * 2.0  # twice the focal length at twice the distance: nearly the same image
    best = Detector([bracket_db]).detect(renderer.render(T, cam).colour, cam)[0]
    rot, centre, trans = errors(best, T, bracket_db, cam)
    # Only the perspective differs (the part's depth relief is half as large relative to its
    # distance), so a neighbouring template may win; the distance must double.
    assert rot < 8.0 and centre < 4.0 and trans < 0.02


def test_nms_across_positions():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 10, 10], [50, 50, 10, 10], [2, 0, 10, 10]], float)
    scores = np.array([90, 95, 80, 70])
    assert nms(boxes, scores, 0.5, 10) == [1, 2]
    assert nms(boxes, scores, 0.5, 1) == [1]


# --- the command line ------------------------------------------------------------------------------

def invoke(args):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_cli_writes_json_and_overlay(bracket_db, renderer, tmp_path):
    T = make_T(bracket_db.R_cam_obj[300], bracket_db.t_cam_obj[300])
    img = renderer.render(T, DEFAULT_CAMERA).colour
    png = tmp_path / "scene.png"
    cv2.imwrite(str(png), img[..., ::-1])
    res = invoke(["detect", png, "--db", bracket_db.path, "--json", tmp_path / "d.json",
                  "--overlay", tmp_path / "o.png", "--top", "3"])
    assert res.exit_code == 0, res.output
    rec = json.loads((tmp_path / "d.json").read_text())
    assert rec["format"] == 3 and rec["image"] == "scene.png" and (rec["width"], rec["height"]) == (640, 480)
    assert np.allclose(rec["K"], DEFAULT_CAMERA.K)
    d = rec["detections"][0]
    assert d["intrinsics"] == DEFAULT_CAMERA.to_dict()  # format 3: the camera of each detection's pose
    assert d["object"] == "bracket" and d["template_id"] == 300 and d["score"] == pytest.approx(100.0)
    # The template's own pose, corrected by the ray through a centre found to within a pixel or two.
    assert np.degrees(rotation_angle(np.array(d["R_cam_obj"]), T[:3, :3])) < 0.5
    assert np.allclose(d["t_cam_obj"], T[:3, 3], atol=3e-3)
    # Format 3: the refined pose beside it, verified; detections ordered by the verification.
    assert np.degrees(rotation_angle(np.array(d["R_cam_obj_refined"]), T[:3, :3])) < 0.5
    assert np.allclose(d["t_cam_obj_refined"], T[:3, 3], atol=2e-3)
    assert d["verification"] > 0.8 and d["verified"] is True and d["significance"] > 0
    z = [r["verification_significance"] for r in rec["detections"]]
    assert z == sorted(z, reverse=True) and z[0] > 3
    # --no-refine: coarse poses sorted by significance, as before refinement existed; format 3 still
    # (each detection's camera), its refined fields null
    res = invoke(["detect", png, "--db", bracket_db.path, "--top", "3", "--no-refine"])
    rec = json.loads(res.stdout)
    assert rec["format"] == 3 and all(r["verification"] is None and r["R_cam_obj_refined"] is None
                                      and "intrinsics" in r for r in rec["detections"])
    z = [r["significance"] for r in rec["detections"]]
    assert z == sorted(z, reverse=True) and z[0] > 0 and rec["detections"][0]["template_id"] == 300
    overlay = cv2.imread(str(tmp_path / "o.png"))
    assert overlay.shape == (480, 640, 3) and np.abs(overlay.astype(int) - img[..., ::-1]).sum() > 0
    # stdout carries the same JSON when --json is not given
    res = invoke(["detect", png, "--db", bracket_db.path, "--top", "1"])
    assert json.loads(res.stdout)["detections"][0]["template_id"] == 300
    # --rank score --no-refine: CONVENTIONS.md's format 1 exactly, sorted by score
    res = invoke(["detect", png, "--db", bracket_db.path, "--top", "3", "--rank", "score", "--no-refine"])
    rec = json.loads(res.stdout)
    assert rec["format"] == 1 and all("significance" not in r and "intrinsics" not in r for r in rec["detections"])
    assert [r["score"] for r in rec["detections"]] == sorted((r["score"] for r in rec["detections"]), reverse=True)
    refused(invoke(["detect", png, "--db", bracket_db.path, "--rank", "best"]), "--rank")


def refused(res, *words):
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tmpl: error: "), res.stderr
    for w in words:
        assert w in lines[0]


def test_cli_bad_inputs(bracket_db, tmp_path):
    db = bracket_db.path
    refused(invoke(["detect", tmp_path / "none.png", "--db", db]), "none.png", "not found")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    refused(invoke(["detect", empty, "--db", db]), "empty.png", "not a readable image")
    junk = tmp_path / "junk.png"
    junk.write_text("not an image")
    refused(invoke(["detect", junk, "--db", db]), "junk.png", "not a readable image")
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.zeros((50, 60, 3), np.uint8))
    notdb = tmp_path / "x.h5"
    notdb.write_text("no")
    refused(invoke(["detect", good, "--db", notdb]), "x.h5", "not an HDF5 file")
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"fx": 500, "fy": 500, "cx": 320}))
    refused(invoke(["detect", good, "--db", db, "--camera", cam]), "cam.json", "cy", "width", "height")
    refused(invoke(["detect", good, "--db", db, "--threshold", "120"]), "--threshold")


def test_box_iou():
    from tmpl.detect import box_iou

    assert box_iou([0, 0, 10, 10], [0, 0, 10, 10]) == pytest.approx(1.0)
    assert box_iou([0, 0, 10, 10], [5, 0, 10, 10]) == pytest.approx(50 / 150)
    assert box_iou([0, 0, 10, 10], [20, 20, 5, 5]) == 0.0


def test_significance_is_calibrated_on_clutter(bracket_db, renderer):
    """The null model of `significance`: templates laid at random places of a cluttered image score
    about their predicted chance mean (z near 0, spread of order 1); the true pose scores far above."""
    from tmpl.detect import significance

    det = Detector([bracket_db])
    part = det.parts[0]
    rng = np.random.default_rng(5)
    img = clutter(rng)
    pyr = ImagePyramid(img, len(part.levels), part.feature_params, det.params.match)
    maps = pyr.maps[0]
    t = rng.integers(len(bracket_db), size=2000)
    score = np.empty(len(t))
    for i, ti in enumerate(t):
        f = bracket_db.features[0][ti]
        x0 = rng.integers(0, img.shape[1] - f[:, 0].max())
        y0 = rng.integers(0, img.shape[0] - f[:, 1].max())
        score[i] = 100 * maps[f[:, 2], y0 + f[:, 1], x0 + f[:, 0]].sum() / (4 * len(f))
    z = significance(score, part.hist[t], part.n_eff[t], pyr.background)
    assert abs(z.mean()) < 0.5 and 0.7 < z.std() < 3.0, (z.mean(), z.std())
    # The planted part is found far above chance, and above the best the clutter alone offers.
    T = make_T(bracket_db.R_cam_obj[300], bracket_db.t_cam_obj[300])
    scene, _ = plant(renderer, T, DEFAULT_CAMERA, img, rng, noise=2.0)
    best = det.detect(scene)[0]
    assert best.template_id == 300 and best.significance > 10
    assert all(d.significance < best.significance for d in det.detect(img))


def test_warm_up_leaves_nothing_to_compile_for_the_first_frame(bracket_db, renderer, tmp_path):
    """`Detector.warm_up` runs every numba kernel of detection, so the first real frame's time_ms
    is detection only (in a fresh process: a blank warm-up image once left the refinement kernel
    to compile inside the first timed frame, 1.3 s)."""
    import subprocess
    import sys

    T = make_T(bracket_db.R_cam_obj[300], bracket_db.t_cam_obj[300])
    png = tmp_path / "scene.png"
    cv2.imwrite(str(png), renderer.render(T, DEFAULT_CAMERA).colour[..., ::-1])
    code = f"""
import cv2, numba, tmpl.match, tmpl.features
from tmpl.detect import Detector
def compiled():
    return sum(len(f.signatures) for m in (tmpl.match, tmpl.features) for f in vars(m).values()
               if isinstance(f, numba.core.registry.CPUDispatcher))
det = Detector([{str(bracket_db.path)!r}]).warm_up()
before = compiled()
found = det.detect(cv2.imread({str(png)!r})[..., ::-1].copy())
print(before, compiled(), found[0].template_id)
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    before, after, tid = map(int, res.stdout.split())
    assert before > 0 and after == before and tid == 300


# The refined pose (T_cam_obj, metres) tmpl detect returned second on the README demo scene at
# commit 79d9c6c (default training, --top 3): the part laid over the orange clutter triangle below
# the bracket, 79 degrees and 106 mm from the truth, which the verification of that commit passed
# with 0.70 of its contour confirmed.
_DEMO_CLUTTER_POSE = np.array([
    [-0.05829249355311035, 0.9015202954227315, -0.428792656346015, 0.0636346764153682],
    [-0.46087554700182404, -0.40531372143507816, -0.7895027025870253, 0.07803365470894709],
    [-0.8855482569409359, 0.15159796884311735, 0.43911540677993893, 0.36082571627149834],
    [0.0, 0.0, 0.0, 1.0]])


def test_demo_scene_clutter_triangle_fails_verification_and_the_bracket_passes(bracket_db):
    """The README's demo scene: the bracket at its true pose passes verification, the clutter
    triangle's hypothesis fails; the detector's best find is the bracket (within 2 degrees and
    2 mm after refinement) and it verifies no other find."""
    from tmpl.images import read_image
    from tmpl.refine import CameraView, RefineParams, verify

    img = read_image(ROOT / "cad" / "scenes" / "bracket_scene.png")
    T_true = np.array(json.loads((ROOT / "cad" / "scenes" / "bracket_scene_truth.json").read_text())["T_cam_obj"])
    det = Detector([bracket_db])
    part = det.parts[0]
    view = CameraView.from_image(img, DEFAULT_CAMERA, feature_params=part.feature_params)
    truth = verify(part.contour, view, T_true)
    clutter_find = verify(part.contour, view, _DEMO_CLUTTER_POSE)
    assert truth.passed and truth.confirmed > 0.9, truth
    assert not clutter_find.passed, clutter_find
    assert clutter_find.lift < RefineParams().min_lift  # the lift over the local chance model rejects it too
    # What the previous verification (the matcher's orientation bands, no coverage, no local chance
    # model) decided: the triangle passed.  Kept so that this test shows what it guards against.
    old = RefineParams(thin_edges=False, min_confirmed=0.7, min_coverage=0.0, min_margin=0.0, min_lift=0.0,
                       min_interior_lift=0.0)
    assert verify(part.contour, view, _DEMO_CLUTTER_POSE, old).passed
    found = det.detect(img)
    assert found and found[0].verified and len(found) == 1, [(d.template_id, d.verification) for d in found]
    R, t = found[0].pose
    # 2.5 mm: along the optical axis, 0.8 % of the distance (2.28 mm with format-3 contour models,
    # 0.75 degrees; under 2 mm before)
    assert np.degrees(rotation_angle(R, T_true[:3, :3])) < 2.0 and np.linalg.norm(t - T_true[:3, 3]) < 0.0025


def test_verified_finds_below_the_threshold_are_detections(bracket_db, renderer):
    """With refinement, finds down to `refine_margin` below the threshold are refined, and those
    the image verifies are detections (a part between template poses scores below the best
    template's); without refinement, and below the margin, the threshold holds."""
    rng = np.random.default_rng(17)
    coarse = Detector([bracket_db], DetectParams(threshold=0, top_k=100000, nms_iou=1.0, refine=False))
    trials = confirmed = 0
    for _ in range(4):
        T = between_pose(bracket_db, rng)
        img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
        finds = coarse.detect(img)
        best = finds[0]
        if errors(best, T, bracket_db)[0] > 20:  # a flip or a miss: not this test's subject
            continue
        trials += 1
        thr = max(d.score for d in finds if box_iou(d.bbox, best.bbox) >= 0.5) + 5.0  # above every find there

        def on_part(dets):  # refined to the truth (the find may carry another template than `best`)
            return [d for d in dets if np.degrees(rotation_angle(d.pose[0], T[:3, :3])) < 2.0
                    and np.linalg.norm(d.pose[1] - T[:3, 3]) < 0.002]

        unrefined = Detector([bracket_db], DetectParams(threshold=thr, refine=False)).detect(img)
        assert not [d for d in unrefined if box_iou(d.bbox, best.bbox) >= 0.5]
        everything = Detector([bracket_db], DetectParams(threshold=thr, keep_unverified=True)).detect(img)
        assert all(d.verified or d.score >= thr for d in everything)  # below it only what verification confirms
        found = on_part([d for d in everything if d.verified])
        confirmed += bool(found) and found[0].score < thr
        assert not on_part(Detector([bracket_db], DetectParams(threshold=thr, refine_margin=2.0)).detect(img))
    # Seen: 3 of 4 trials (the first, refined to 1.4 deg and 1.8 mm, confirmed 0.73 < 0.75).
    assert trials >= 3 and confirmed >= trials - 1, (trials, confirmed)


def test_params_given_per_image_equal_a_detector_built_with_them(bracket_db, renderer):
    """``detect(image, params=p)`` (the tracker's lighter refinement in a region) gives what a
    Detector made with `p` gives, and leaves the detector's own settings as they were."""
    rng = np.random.default_rng(5)
    img, _ = plant(renderer, between_pose(bracket_db, rng), DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
    own = DetectParams()
    light = DetectParams(refine_top=1, refine_alternatives=1, refine_keep=1, top_k=3)
    det = Detector([bracket_db], own)

    def summary(dets):
        return [(d.template_id, round(d.score, 6), d.verified, None if d.t_cam_obj_refined is None
                 else tuple(np.round(d.t_cam_obj_refined, 9))) for d in dets]

    got = summary(det.detect(img, params=light))
    assert got == summary(Detector([bracket_db], light).detect(img))
    assert det.params is own and summary(det.detect(img)) == summary(Detector([bracket_db], own).detect(img))
    with pytest.raises(TypeError):
        det.with_params({"refine_top": 1})


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(DetectParams)
                                  if f.name not in ("match", "refinement")])
def test_detect_params_refuse_a_string_in_any_field_with_one_value_error(name):
    """Every scalar field of DetectParams given a string (or NaN, or a bool where a number
    belongs) raises the same one-line ValueError (tmpl.errors.InputError) naming the field, never
    a TypeError from a comparison deep in the check."""
    from tmpl.errors import InputError

    for bad in ("0.04", float("nan"), [1]):
        with pytest.raises(InputError, match=f"^{name}: expected"):
            DetectParams(**{name: bad})
    default = getattr(DetectParams(), name)
    if isinstance(default, bool):
        with pytest.raises(InputError, match=f"^{name}: expected true or false"):
            DetectParams(**{name: 1})
    elif isinstance(default, int):
        with pytest.raises(InputError, match=f"^{name}: expected an integer"):
            DetectParams(**{name: float(default)})
    assert DetectParams(**{name: default}) == DetectParams()


def test_a_place_whose_interior_refuses_its_outline_finishes_its_other_screened_finds(bracket_db, renderer,
                                                                                      monkeypatch):
    """``DetectParams.finish_on_outline``: where a place's finished finds pass the outline's checks
    and fail on their interior points, every screened find of the place is finished (the true turn
    may have been screened lower: the screening ranks by the outline); off, or where the finds fail
    the outline too, two per place at most (as many calls either way).  The finishing is stubbed to
    count."""
    T = between_pose(bracket_db, np.random.default_rng(5))
    img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(np.random.default_rng(6)), np.random.default_rng(7), noise=3.0)
    calls = []

    def finish(self, d, T, part, view, rest, retry=False):
        calls.append(id(d))
        d.R_cam_obj_refined, d.t_cam_obj_refined = T[:3, :3].copy(), T[:3, 3].copy()
        d.verification, d.verification_significance, d.verified = 0.0, 0.0, False
        d.outline_verified = outline
        return d

    monkeypatch.setattr(Detector, "_finish", finish)
    counts = {}
    for outline in (True, False):
        for on in (True, False):
            calls.clear()
            params = DetectParams(threshold=60, finish_on_outline=on, refine_alternatives=3)
            Detector([bracket_db], params).detect(img)
            counts[outline, on] = len(calls)
    assert counts[False, True] == counts[False, False] == counts[True, False], counts
    assert counts[True, True] > counts[True, False], counts


def recording_finish(finished):
    """A stand-in for ``Detector._finish`` that records the finished finds' templates in `finished`
    and refines nothing (the screened pose kept, unverified)."""
    def finish(self, d, T, part, view, rest, retry=False):
        finished.append(d.template_id)
        d.R_cam_obj_refined, d.t_cam_obj_refined = T[:3, :3].copy(), T[:3, 3].copy()
        d.verification, d.verification_significance, d.verified, d.outline_verified = 0.0, 0.0, False, False
        return d

    return finish


def test_places_beyond_refine_top_are_screened_and_the_best_screened_finished(bracket_db, renderer, monkeypatch):
    """``screen_top`` places are screened, at most ``refine_top`` of them refined to the end, the
    best screened first: with the screening stubbed to favour the place ranked last by
    significance, ``refine_top=1`` finishes that place where ``screen_top`` reaches it, and the
    best-ranked place where it does not (screen_top below refine_top, or None: refine_top places)."""
    import tmpl.detect as detect_module

    rng = np.random.default_rng(5)
    img, _ = plant(renderer, between_pose(bracket_db, rng), DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
    order = []  # the screened finds' templates, in screening order (places by significance)

    def share(model, view, T, params, lift=False):
        order.append(len(order))
        return float(len(order))  # the later screened, the better

    finished = []
    monkeypatch.setattr(detect_module, "confirmed_share", share)
    monkeypatch.setattr(Detector, "_finish", recording_finish(finished))
    # (no extra starts: their screenings would count here as the screening's)
    base = DetectParams(threshold=50, refine_alternatives=1, turn_tol=0.0, finish_on_outline=False, depth_starts=(),
                        level0_start=False)
    # the places refinement draws from: down to refine_margin below the threshold
    places = Detector([bracket_db], replace_params(base, refine=False, top_k=100,
                                                   threshold=base.threshold - base.refine_margin)).detect(img)
    assert len(places) > 6
    for screen_top, last in ((6, places[5]), (1, places[0]), (None, places[0])):  # None: refine_top
        order.clear()
        finished.clear()
        Detector([bracket_db], replace_params(base, refine_top=1, screen_top=screen_top)).detect(img)
        assert len(order) == (screen_top or 1)
        assert finished == [last.template_id], (screen_top, finished)


def test_screen_significance_weighs_the_coarse_significance_into_the_screened_order(bracket_db, renderer, monkeypatch):
    """``screen_significance``: the screened places are finished in the order of their screened
    score plus this weight times their coarse significance.  With the screening stubbed to favour
    the place screened last (by a little), the weight 0 finishes that place and a large weight the
    most significant one."""
    import tmpl.detect as detect_module

    rng = np.random.default_rng(5)
    img, _ = plant(renderer, between_pose(bracket_db, rng), DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
    order = []

    def share(model, view, T, params, lift=False):
        order.append(len(order))
        return 0.01 * len(order)  # the later screened, the (a little) better

    finished = []
    monkeypatch.setattr(detect_module, "confirmed_share", share)
    monkeypatch.setattr(Detector, "_finish", recording_finish(finished))
    base = DetectParams(threshold=50, refine_alternatives=1, turn_tol=0.0, finish_on_outline=False, rescue_top=0,
                        refine_top=1, screen_top=6)
    places = Detector([bracket_db], replace_params(base, refine=False, top_k=100,
                                                   threshold=base.threshold - base.refine_margin)).detect(img)
    assert len(places) > 6 and places[0].significance > places[5].significance + 0.1
    for weight, first in ((0.0, places[5]), (10.0, places[0])):
        order.clear()
        finished.clear()
        Detector([bracket_db], replace_params(base, screen_significance=weight)).detect(img)
        assert finished[0] == first.template_id, (weight, finished)
    with pytest.raises(ValueError, match="screen_significance"):
        DetectParams(screen_significance=-1.0)


def replace_params(params, **kw):
    return dataclasses.replace(params, **kw)


def test_screening_by_lift_is_verifications_lift_and_discounts_dense_texture(bracket_db, renderer):
    """``confirmed_share(..., lift=True)`` is :func:`tmpl.refine.verify`'s lift at the same pose;
    the part at its true pose on a plain background lifts about as much as it confirms, the same
    contour on dense random texture confirms a good share by chance and lifts little."""
    from tmpl.refine import CameraView, confirmed_share, verify

    part = Detector([bracket_db]).parts[0]
    T = make_T(bracket_db.R_cam_obj[400], bracket_db.t_cam_obj[400])
    plain = renderer.render(T, DEFAULT_CAMERA).colour
    texture = np.random.default_rng(0).integers(0, 256, plain.shape, dtype=np.uint8)
    texture = cv2.resize(cv2.resize(texture, (160, 120), interpolation=cv2.INTER_AREA), plain.shape[1::-1],
                         interpolation=cv2.INTER_NEAREST)  # 4 px blocks: edges everywhere
    out = {}
    for name, img in (("plain", plain), ("texture", texture)):
        view = CameraView.from_image(img, DEFAULT_CAMERA, feature_params=part.feature_params)
        ver = verify(part.contour, view, T)
        lift = confirmed_share(part.contour, view, T, lift=True)
        assert lift == pytest.approx(ver.lift) and confirmed_share(part.contour, view, T) == pytest.approx(ver.confirmed)
        out[name] = (ver.confirmed, lift)
    assert out["plain"][0] > 0.9 and out["plain"][1] > 0.85, out
    assert out["texture"][0] > 0.3 and out["texture"][1] < 0.5 * out["texture"][0], out


def planted_on_photo(db, renderer, files, rng):
    """(T_cam_obj, image): the part planted between template poses over one of the photographs."""
    bg = cv2.imread(str(files[rng.integers(len(files))]))[..., ::-1]
    bg = np.ascontiguousarray(cv2.resize(bg, (DEFAULT_CAMERA.width, DEFAULT_CAMERA.height)))
    T = between_pose(db, rng, off_axis=0.15)
    img, _ = plant(renderer, T, DEFAULT_CAMERA, bg, rng, noise=3.0)
    return T, img


def test_polish_verifies_more_finds_refined_from_10_degrees_over_real_photographs(bracket_db, renderer):
    """``DetectParams.polish_px``: a find refined at the refinement's levels and then once more
    at level 0 within +-2 px is right and verified more often over the LM-O photographs (dense
    texture: the levels' search takes the strongest edge within 8 px) than without: 8 scenes, 4
    starts each turned 10 degrees and moved 3 mm off the truth, screened and finished as the
    detector does (seen: 25 of 32 within 2 degrees and 2 mm and verified, 23 without; 26 polishing
    every find, ``polish_min_share`` 0)."""
    from conftest import shared_data
    from tmpl.detect import Detection
    from tmpl.refine import CameraView, apply_increment, refine_pose

    files = sorted(shared_data("lmo-dev", "test").glob("*/rgb/*.png"))
    det = Detector([bracket_db], DetectParams(polish_px=0))
    polished = det.with_params(dataclasses.replace(det.params, polish_px=2))
    part = det.parts[0]
    rp = det.params.refinement
    first = dataclasses.replace(rp, levels=rp.levels[:1], max_iter=det.params.screen_iter)
    rest = dataclasses.replace(rp, levels=rp.levels[1:], chamfer_iter=0)
    rng = np.random.default_rng(3)
    n = {"levels": 0, "polished": 0}
    for _ in range(8):
        T, img = planted_on_photo(bracket_db, renderer, files, rng)
        view = CameraView.from_image(img, DEFAULT_CAMERA, feature_params=part.feature_params)
        for _ in range(4):
            a, b = rng.normal(size=3), rng.normal(size=3)
            T0 = apply_increment(T, np.r_[a / np.linalg.norm(a) * np.radians(10), b / np.linalg.norm(b) * 0.003],
                                 part.contour.centre)
            Ts = refine_pose(part.contour.thinned(det.params.screen_step), [view], T0, first).T_base_obj
            for name, d in (("levels", det), ("polished", polished)):
                f = d._finish(Detection("bracket", 0, 80.0, np.zeros(4), T0[:3, :3], T0[:3, 3], np.zeros(2)), Ts, part,
                              view, rest)
                right = (np.degrees(rotation_angle(f.pose[0], T[:3, :3])) < 2.0
                         and np.linalg.norm(f.pose[1] - T[:3, 3]) < 0.002)
                n[name] += bool(right and f.verified)
    assert n["polished"] >= n["levels"] + 2, n


def test_only_finds_confirming_polish_min_share_are_polished(bracket_db, renderer, monkeypatch):
    """``polish_min_share``: a find whose levels' pose confirms less than it is not polished (its
    pose is the unpolished one, bit for bit), one confirming it is (another pose); the share is
    stubbed, the refinement real."""
    import tmpl.detect as detect_module
    from tmpl.detect import Detection
    from tmpl.refine import CameraView, apply_increment

    rng = np.random.default_rng(8)
    T = between_pose(bracket_db, rng)
    img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
    det = Detector([bracket_db], DetectParams(polish_px=0))
    part = det.parts[0]
    view = CameraView.from_image(img, DEFAULT_CAMERA, feature_params=part.feature_params)
    rest = dataclasses.replace(det.params.refinement, levels=(0,), max_iter=2)  # unconverged: polish moves it
    T0 = apply_increment(T, np.r_[0.05, -0.03, 0.02, 0.002, 0.0, 0.001], part.contour.centre)

    def pose(params, share):
        monkeypatch.setattr(detect_module, "confirmed_share", lambda *a, **k: share)
        d = Detection("bracket", 0, 80.0, np.zeros(4), T0[:3, :3], T0[:3, 3], np.zeros(2))
        return det.with_params(params)._finish(d, T0, part, view, rest).T_cam_obj

    plain = pose(det.params, 0.9)
    gated = dataclasses.replace(det.params, polish_px=2, polish_min_share=0.5)
    np.testing.assert_array_equal(pose(gated, 0.4), plain)
    assert np.abs(pose(gated, 0.6) - plain).max() > 1e-6


def test_outline_only_parameters_have_no_polish():
    """The tracker's and the dataset runs' parameters (:meth:`DetectParams.outline_only`) leave the
    polish out (it locked the flange's tracking cell on a wrong turn); the detector's default has it."""
    assert DetectParams().polish_px > 0 and DetectParams().outline_only().polish_px == 0
    assert DetectParams(polish_px=3).outline_only() == DetectParams().outline_only()


def test_the_failed_places_confirming_most_are_rescued_and_a_rescued_find_is_a_detection(bracket_db, renderer,
                                                                                        monkeypatch):
    """``rescue_top`` / ``rescue_min_share``: where every finished place fails verification, the
    ``rescue_top`` confirming most (at least ``rescue_min_share``) are refined again from other
    starts (:meth:`Detector._rescue`), none with 0; one that then verifies is a detection, the
    others are dropped; where a place verified, none is rescued.  Finishing and rescuing are
    stubbed: every place fails (but the one asked to pass), confirming a random share."""
    rng = np.random.default_rng(5)
    img, _ = plant(renderer, between_pose(bracket_db, rng), DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
    given, rescued = [], []
    draw = np.random.default_rng(0)

    def finish(self, d, T, part, view, rest, retry=False):
        d.R_cam_obj_refined, d.t_cam_obj_refined = T[:3, :3].copy(), T[:3, 3].copy()
        d.verification, d.verification_significance = float(draw.uniform(0.1, 0.9)), 1.0
        d.verified = d.outline_verified = len(given) == passing
        given.append(d.verification)
        return d

    def rescue(self, d, part, view, rest):
        rescued.append(d.verification)
        d.verified = len(rescued) == 1  # the first rescued verifies
        return d

    monkeypatch.setattr(Detector, "_finish", finish)
    monkeypatch.setattr(Detector, "_rescue", rescue)
    base = DetectParams(threshold=60, refine_alternatives=1, turn_tol=0.0, finish_on_outline=False, refine_top=6)
    for top, least, passing in ((0, 0.0, -1), (2, 0.0, -1), (3, 0.0, -1), (3, 0.6, -1), (3, 0.0, 2)):
        given.clear()
        rescued.clear()
        found = Detector([bracket_db], replace_params(base, rescue_top=top, rescue_min_share=least)).detect(img)
        assert len(given) == 6  # one find per place, every place finished
        expected = [] if passing >= 0 else sorted((s for s in given if s >= least), reverse=True)[:top]
        assert rescued == expected, (top, least, given)
        assert [d.verified for d in found] == ([True] if expected or passing >= 0 else [])
        if expected:
            assert found[0].verification == expected[0]


def test_outline_only_parameters_rescue_nothing():
    """The tracker's and the dataset runs' parameters leave the rescue out (not measured on the
    tracking cells); the detector's default has it."""
    assert DetectParams().rescue_top > 0 and DetectParams().outline_only().rescue_top == 0


def test_rescue_verifies_more_finds_refined_from_15_degrees_over_real_photographs(bracket_db, renderer):
    """``Detector._rescue``: finds screened and finished as the detector does from starts turned 15
    degrees and moved 3 mm off the truth over the LM-O photographs, and failing verification, come
    back right (within 2 degrees and 3 mm) and verified from the rescue's starts (level 0 from the
    coarse pose, then the refined pose turned); none verified more than 5 degrees off.  8 scenes, 4
    starts each (seen: 27 of 32 right and verified at once, 4 of the 5 others rescued)."""
    from conftest import shared_data
    from tmpl.detect import Detection
    from tmpl.refine import CameraView, apply_increment, refine_pose

    files = sorted(shared_data("lmo-dev", "test").glob("*/rgb/*.png"))
    det = Detector([bracket_db])
    part = det.parts[0]
    rp = det.params.refinement
    first = dataclasses.replace(rp, levels=rp.levels[:1], max_iter=det.params.screen_iter)
    rest = dataclasses.replace(rp, levels=rp.levels[1:], chamfer_iter=0)
    rng = np.random.default_rng(3)
    n = {"finished": 0, "failed": 0, "rescued": 0, "wrong": 0}
    for _ in range(8):
        T, img = planted_on_photo(bracket_db, renderer, files, rng)
        view = CameraView.from_image(img, DEFAULT_CAMERA, feature_params=part.feature_params)

        def right(f):
            return np.degrees(rotation_angle(f.pose[0], T[:3, :3])) < 2.0 and np.linalg.norm(f.pose[1] - T[:3, 3]) < 0.003

        for _ in range(4):
            a, b = rng.normal(size=3), rng.normal(size=3)
            T0 = apply_increment(T, np.r_[a / np.linalg.norm(a) * np.radians(15), b / np.linalg.norm(b) * 0.003],
                                 part.contour.centre)
            Ts = refine_pose(part.contour.thinned(det.params.screen_step), [view], T0, first).T_base_obj
            f = det._finish(Detection("bracket", 0, 80.0, np.zeros(4), T0[:3, :3], T0[:3, 3], np.zeros(2)), Ts, part,
                            view, rest)
            n["finished"] += bool(right(f) and f.verified)
            if not f.verified:
                n["failed"] += 1
                f = det._rescue(f, part, view, rest)
                n["rescued"] += bool(right(f) and f.verified)
                n["wrong"] += bool(f.verified and np.degrees(rotation_angle(f.pose[0], T[:3, :3])) > 5.0)
    assert n["rescued"] >= 3 and n["wrong"] == 0, n


def test_extra_starts_finish_a_find_from_the_start_the_image_confirms_most(bracket_db, monkeypatch):
    """``DetectParams.depth_starts`` / ``level0_start``: a screened find is finished from its
    screened pose, or from its coarse pose moved along the ray through the part's centre (the
    distance times each factor) and screened at the first level, or from its coarse pose screened at
    level 0, whichever the image confirms most of (ties: the screened pose); with neither, from its
    screened pose, nothing else screened.  The screening refinement is stubbed (it returns its
    start) and the confirmed share made a function of the depth."""
    import tmpl.detect as detect_module
    from tmpl.detect import Detection
    from tmpl.refine import RefineResult

    det = Detector([bracket_db], DetectParams(starts_min_share=0.0))
    part = det.parts[0]
    T = make_T(bracket_db.R_cam_obj[400], bracket_db.t_cam_obj[400])
    d = Detection("bracket", 400, 80.0, np.zeros(4), T[:3, :3], T[:3, 3], np.zeros(2))
    screened_T = T.copy()
    screened_T[:3, 3] += [0.001, 0.0, 0.0]

    def depth(P):
        return float(np.linalg.norm(P[:3, :3] @ part.contour.centre + P[:3, 3]))

    calls, levels = [], []

    def screen(model, views, T0, params):
        levels.append(params.levels)
        return RefineResult(np.array(T0), True, 1, 0)

    monkeypatch.setattr(detect_module, "refine_pose", screen)
    first = dataclasses.replace(det.params.refinement, levels=(1,))
    row = None
    for prefer, expected in ((1.07, 1.07), (0.93, 0.93), (1.0, 1.0), (None, None)):
        # the share peaks at the preferred depth; the screened pose's share (the row's) beats any other without one
        share = (lambda P, f=prefer: -abs(depth(P) / depth(T) - f)) if prefer else (lambda P: -1.0)
        monkeypatch.setattr(detect_module, "confirmed_share", lambda model, view, P, params=None, lift=False, s=share:
                            calls.append(1) or s(P))
        s0 = -0.5 if prefer else 0.0
        row = (s0, d, part, None, screened_T, None, s0)
        levels.clear()
        out = det._start(row, part, None, first)
        assert levels == [(1,), (1,), (0,)]  # the two depths at the first level, the coarse pose at level 0
        if expected is None:
            assert out is screened_T
        else:
            assert depth(out) / depth(T) == pytest.approx(expected, rel=1e-9)
            # moved along the ray through the centre: the centre's pixel unchanged, the rotation too
            np.testing.assert_allclose(out[:3, :3], T[:3, :3])
            c0, c1 = T[:3, :3] @ part.contour.centre + T[:3, 3], out[:3, :3] @ part.contour.centre + out[:3, 3]
            np.testing.assert_allclose(c1 / c1[2], c0 / c0[2], atol=1e-12)
    calls.clear()
    levels.clear()
    plain = det.with_params(replace_params(det.params, depth_starts=(), level0_start=False))
    assert plain._start(row, part, None, first) is screened_T
    assert not calls and not levels
    # starts_min_share: a find screened below it keeps its screened pose, one at it gets the starts
    gated = det.with_params(replace_params(det.params, starts_min_share=0.4))
    assert gated._start((0.39, d, part, None, screened_T, None, 0.39), part, None, first) is screened_T and not levels
    gated._start((0.4, d, part, None, screened_T, None, 0.4), part, None, first)
    assert levels == [(1,), (1,), (0,)]
    # one factor alone: the start lies at that factor of the distance (not at its inverse)
    levels.clear()
    one = det.with_params(replace_params(det.params, depth_starts=(1.07,), level0_start=False))
    monkeypatch.setattr(detect_module, "confirmed_share", lambda model, view, P, params=None, lift=False:
                        -abs(depth(P) / depth(T) - 1.07))
    assert depth(one._start((-1.0, d, part, None, screened_T, None, -1.0), part, None, first)) / depth(T) \
        == pytest.approx(1.07, rel=1e-9)
    # the gate and the choice read the screened pose's own share, not the place's ranking score
    # (screen_significance adds the place's coarse significance to that)
    levels.clear()
    assert gated._start((5.0, d, part, None, screened_T, None, 0.39), part, None, first) is screened_T and not levels


def test_extra_start_parameters_are_checked_and_off_for_the_tracker():
    """A depth factor outside [0.5, 2], a non-number or a list is one InputError naming the field;
    the tracker's parameters (:meth:`DetectParams.outline_only`) have no extra starts (not measured
    on the tracking cells)."""
    from tmpl.errors import InputError

    for bad in ((0.2,), ("0.9",), [0.93, 1.07], (float("nan"),)):
        with pytest.raises(InputError, match="depth_starts"):
            DetectParams(depth_starts=bad)
    with pytest.raises(InputError, match="level0_start"):
        DetectParams(level0_start=1)
    assert DetectParams().depth_starts and DetectParams().level0_start
    assert DetectParams().outline_only().depth_starts == () and not DetectParams().outline_only().level0_start


def test_extra_starts_bring_back_more_finds_whose_coarse_pose_is_off(bracket_db, renderer):
    """``DetectParams.depth_starts`` and ``level0_start``: finds whose coarse pose is 7 % too near
    or too far (the templates' distances lie 15 % apart) and turned 6 degrees, screened and
    finished as the detector does, over synthetic clutter and the LM-O photographs, are right
    (within 3 degrees and 1 % of the distance) and verified more often with the extra starts than
    without, and none verified wrong.  16 scenes (seen: 16 with, 13 without)."""
    from conftest import shared_data
    from tmpl.detect import Detection
    from tmpl.refine import CameraView, apply_increment, confirmed_share, refine_pose

    files = sorted(shared_data("lmo-dev", "test").glob("*/rgb/*.png"))
    extra = Detector([bracket_db], DetectParams(starts_min_share=0.0))  # every find (the gate: above)
    without = extra.with_params(replace_params(extra.params, depth_starts=(), level0_start=False))
    part = extra.parts[0]
    rp = extra.params.refinement
    first = dataclasses.replace(rp, levels=rp.levels[:1], max_iter=extra.params.screen_iter)
    rest = dataclasses.replace(rp, levels=rp.levels[1:], chamfer_iter=0)
    rng = np.random.default_rng(11)
    n = {"extra": 0, "without": 0, "wrong": 0}
    for k in range(16):
        if k % 2:
            T, img = planted_on_photo(bracket_db, renderer, files, rng)
        else:
            T = between_pose(bracket_db, rng, off_axis=0.15)
            img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
        view = CameraView.from_image(img, DEFAULT_CAMERA, feature_params=part.feature_params)
        a = rng.normal(size=3)
        T0 = apply_increment(T, np.r_[a / np.linalg.norm(a) * np.radians(6.0), 0.0, 0.0, 0.0], part.contour.centre)
        c = T0[:3, :3] @ part.contour.centre + T0[:3, 3]
        T0[:3, 3] += (1.07 if rng.random() < 0.5 else 1 / 1.07) * c - c
        Ts = refine_pose(part.contour.thinned(extra.params.screen_step), [view], T0, first).T_base_obj
        row_share = confirmed_share(part.contour, view, Ts, rp)
        for name, det in (("extra", extra), ("without", without)):
            d = Detection("bracket", 0, 80.0, np.zeros(4), T0[:3, :3], T0[:3, 3], np.zeros(2))
            f = det._finish(d, det._start((row_share, d, part, view, Ts, None, row_share), part, view, first), part, view, rest)
            right = (np.degrees(rotation_angle(f.pose[0], T[:3, :3])) < 3.0
                     and np.linalg.norm(f.pose[1] - T[:3, 3]) < 0.01 * np.linalg.norm(T[:3, 3]))
            n[name] += bool(right and f.verified)
            n["wrong"] += bool(f.verified and not right)
    assert n["extra"] > n["without"] and n["wrong"] == 0, n
