"""Pose refinement and verification (tmpl.refine): Jacobian, planted parts, symmetry, clutter,
several cameras."""

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from tmpl.camera import DEFAULT_CAMERA
from tmpl.detect import DetectParams, Detector
from tmpl.frames import exp_so3, invert_T, log_so3, make_T, rotation_angle
from tmpl.refine import CameraView, ContourModel, RefineParams, apply_increment, contour_residuals, refine_pose, verify
from tmpl.sim.scenes import between_pose, clutter, plant

from conftest import make_fixture_part


def _train(mesh, tmp_path_factory, name, **kw):
    from tmpl.train import TrainConfig, train

    path = tmp_path_factory.mktemp(name) / f"{name}.stl"
    mesh.export(path)
    cfg = TrainConfig(**{"level": 2, "distances": (0.30,), "inplane_step_deg": 10.0, "inplane_range_deg": 20.0,
                         **kw})
    return train(path, cfg, workers=1).db


@pytest.fixture(scope="module")
def block(tmp_path_factory):
    """The fixture block (hole, notch: no symmetry), 15.9-degree viewpoints, in-plane step 10."""
    from tmpl.render import Renderer

    db = _train(make_fixture_part(), tmp_path_factory, "block")
    return db, ContourModel.from_db(db), Renderer(_metres(make_fixture_part()))


def _metres(mesh):
    m = mesh.copy()
    m.apply_scale(0.001)
    return m


def pose_errors(T_est, T_true):
    """(rotation error in degrees, translation error in mm)."""
    return (math.degrees(rotation_angle(T_est[:3, :3], T_true[:3, :3])),
            1000 * float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])))


def _perturb(T, rng, deg, mm, centre):
    xi = np.concatenate([_random_axis(rng) * math.radians(deg), _random_axis(rng) * mm / 1000])
    return apply_increment(T, xi, centre)


def _random_axis(rng):
    a = rng.normal(size=3)
    return a / np.linalg.norm(a)


# --- the Jacobian -----------------------------------------------------------------------------------

def _project(T_cam_obj, p, camera):
    pc = p @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    return np.stack([camera.fx * pc[:, 0] / pc[:, 2] + camera.cx, camera.fy * pc[:, 1] / pc[:, 2] + camera.cy], 1)


@pytest.mark.parametrize("level", [0, 1])
def test_jacobian_matches_finite_differences(block, rng, level):
    """d e / d xi of the kernel against central differences of the residual with its edges held
    fixed, through `apply_increment`, for a camera that is not the base frame."""
    db, model, _ = block
    T_cam_base = make_T(exp_so3([0.3, -0.2, 0.5]), [0.05, -0.02, 0.1])
    view = CameraView.from_image(clutter(rng), DEFAULT_CAMERA, T_cam_base)
    i = 40
    T_cam_obj = make_T(db.R_cam_obj[i], db.t_cam_obj[i])
    T_base_obj = invert_T(T_cam_base) @ T_cam_obj
    s = 0.7  # every edge 0.7 px along its normal
    e, J = contour_residuals(model, view, T_base_obj, level, index=model.nearest(*_rt(T_cam_obj)), fixed_s=s)
    P, Q = model.view(model.nearest(*_rt(T_cam_obj)))
    assert len(e) == len(P) and np.allclose(e, s)
    cam = DEFAULT_CAMERA
    scale = 2.0 ** -level
    uv0 = _project(T_cam_obj, P, cam) * scale
    n0 = (_project(T_cam_obj, P + 1e-4 * Q, cam) * scale - uv0)
    n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
    edge = uv0 + s * n0
    J_fd = np.empty_like(J)
    for k in range(6):
        h = 1e-6 if k < 3 else 1e-7
        xi = np.zeros(6)
        xi[k] = h
        up = _project(T_cam_base @ apply_increment(T_base_obj, xi, model.centre), P, cam) * scale
        dn = _project(T_cam_base @ apply_increment(T_base_obj, -xi, model.centre), P, cam) * scale
        J_fd[:, k] = (np.sum(n0 * (edge - up), 1) - np.sum(n0 * (edge - dn), 1)) / (2 * h)
    np.testing.assert_allclose(J, J_fd, rtol=1e-4, atol=1e-3 * np.abs(J_fd).max())


def _rt(T):
    return T[:3, :3], T[:3, 3]


def test_increment_rotates_about_the_centre(block):
    _, model, _ = block
    T = make_T(exp_so3([0.1, 0.2, -0.3]), [0.01, 0.02, 0.3])
    c = T[:3, :3] @ model.centre + T[:3, 3]
    T2 = apply_increment(T, np.array([0.0, 0.0, 0.4, 0.0, 0.0, 0.0]), model.centre)
    np.testing.assert_allclose(T2[:3, :3] @ model.centre + T2[:3, 3], c, atol=1e-12)  # the centre stays
    assert math.degrees(rotation_angle(T2[:3, :3], T[:3, :3])) == pytest.approx(math.degrees(0.4))
    T3 = apply_increment(T, np.array([0, 0, 0, 0.01, -0.02, 0.03]), model.centre)
    np.testing.assert_allclose(T3[:3, 3] - T[:3, 3], [0.01, -0.02, 0.03], atol=1e-15)


# --- planted parts ----------------------------------------------------------------------------------

def test_planted_between_templates_refined_to_2_deg_and_2_mm(block):
    """Parts rendered between the template poses over clutter, started from the detector's coarse
    pose: refined to within 2 degrees and 2 mm (coarse: up to about 10 degrees and 10 mm)."""
    db, model, renderer = block
    det = Detector([db], DetectParams(threshold=70, top_k=1, refine=False))
    rng = np.random.default_rng(3)
    coarse, fine = [], []
    for _ in range(10):
        T = between_pose(db, rng, off_axis=0.1)
        img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
        found = det.detect(img)
        assert found
        T0 = make_T(found[0].R_cam_obj, found[0].t_cam_obj)
        res = refine_pose(model, [CameraView.from_image(img, DEFAULT_CAMERA)], T0)
        coarse.append(pose_errors(T0, T))
        fine.append(pose_errors(res.T_base_obj, T))
    coarse, fine = np.array(coarse), np.array(fine)
    # Where the matcher picked a template of the right view (not one of the block's near-flips,
    # 50-180 degrees away, which no local refinement undoes): refined to 2 degrees and 2 mm, all
    # but one in eight, none beyond 3.5 (seen: one at 2.2 degrees with the contour models before
    # format 3; at 3.02 since, level 1 refining the outline alone: 0.06 with the interior there too).
    near = coarse[:, 0] < 20.0
    good = (fine[:, 0] < 2.0) & (fine[:, 1] < 2.0)
    table = np.column_stack([coarse, fine]).round(2).tolist()
    assert near.sum() >= 5 and good[near].mean() >= 0.85 and fine[near].max() < 3.5, table
    assert np.median(coarse[near, 0]) > 3.0  # the test starts where refinement has work to do


def test_detector_refines_and_verifies_by_default(block):
    db, model, renderer = block
    rng = np.random.default_rng(11)
    T = between_pose(db, rng, off_axis=0.1)
    img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
    d = Detector([db], DetectParams(threshold=70, top_k=3)).detect(img)[0]
    assert d.refined and d.verified and d.verification > 0.6 and d.verification_significance > 3
    rot, mm = pose_errors(d.T_cam_obj, T)
    assert rot < 2.0 and mm < 2.0
    assert d.pose[0] is d.R_cam_obj_refined  # the best available pose is the refined one
    assert pose_errors(make_T(d.R_cam_obj, d.t_cam_obj), T)[0] > rot  # the coarse one is kept beside it


def test_several_cameras_refine_one_base_pose(block):
    """Two cameras with known extrinsics, 45 degrees apart, each seeing the part (from a trained
    viewing direction, between the in-plane steps): one T_base_obj from their stacked residuals."""
    db, model, renderer = block
    rng = np.random.default_rng(7)
    T_base_obj = make_T(exp_so3([0.4, -0.3, 0.2]), [0.1, -0.05, 0.02])
    dirs = -db.R_cam_obj[:, 2, :]  # the views' directions from the part to the camera, object frame
    i = int(np.argmax(dirs[:, 2]))  # the view from the top, and one 45 degrees away from it
    j = int(np.argmin(np.abs(dirs @ dirs[i] - np.cos(np.radians(45)))))
    views = []
    for k in (i, j):
        T_cam_obj = make_T(exp_so3([0, 0, np.radians(5)]) @ db.R_cam_obj[k], db.t_cam_obj[k])
        T_cam_base = T_cam_obj @ invert_T(T_base_obj)
        img, _ = plant(renderer, T_cam_obj, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
        views.append(CameraView.from_image(img, DEFAULT_CAMERA, T_cam_base))
    for _ in range(3):
        start = _perturb(T_base_obj, rng, 6.0, 8.0, model.centre)
        both = refine_pose(model, views, start)
        rot, mm = pose_errors(both.T_base_obj, T_base_obj)
        assert rot < 1.0 and mm < 1.0, (rot, mm)
        for v in views:  # each verifies the common pose in its own image
            assert verify(model, v, both.T_base_obj).passed


# --- symmetry ---------------------------------------------------------------------------------------

def test_symmetric_box_converges_to_an_equivalent_pose(tmp_path_factory):
    """A 60 x 40 x 25 mm box: started near a pose turned 180 degrees about its z axis (the same
    box), the refiner lands on that equivalent, which verifies as well as the truth.  Its outline
    verifies at once; its creases (interior points) may not, 1.3 degrees off, until the second
    refinement the detector gives such a pose (``DetectParams.interior_retry_scale``), after which
    it lies within 0.5 degrees (before the interior points counted in verification: the first
    refinement, within 2 degrees, verified)."""
    import trimesh

    from tmpl.render import Renderer

    box = trimesh.creation.box(extents=[60, 40, 25])
    db = _train(box, tmp_path_factory, "box", level=1, inplane_step_deg=20.0)
    model = ContourModel.from_db(db)
    renderer = Renderer(_metres(box))
    rng = np.random.default_rng(2)
    T = between_pose(db, rng, off_axis=0.05)
    img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
    view = CameraView.from_image(img, DEFAULT_CAMERA)
    flips = [make_T(exp_so3(np.pi * a), np.zeros(3)) for a in np.eye(3)] + [np.eye(4)]
    for flip in flips[2:]:
        start = _perturb(T @ flip, rng, 5.0, 4.0, model.centre)
        res = refine_pose(model, [view], start)
        errs = [pose_errors(res.T_base_obj, T @ f) for f in flips]
        best = min(errs)
        assert best[0] < 2.0 and best[1] < 2.0, errs
        v = verify(model, view, res.T_base_obj)
        assert v.outline_passed, v
        if not v.passed:
            wide = RefineParams(levels=(0,), start_scale=DetectParams().interior_retry_scale)
            again = refine_pose(model, [view], res.T_base_obj, wide).T_base_obj
            assert verify(model, view, again).passed
            assert min(pose_errors(again, T @ f) for f in flips)[0] < 0.5


# --- verification -----------------------------------------------------------------------------------

def test_hypotheses_on_clutter_fail_verification(block):
    """The part's contour laid on clutter (no part there) fails; the same image with the part
    planted passes at the true pose and fails at a pose 10 degrees off."""
    db, model, renderer = block
    rng = np.random.default_rng(21)
    passed = []
    for _ in range(10):
        bg = clutter(rng)
        T = between_pose(db, rng, off_axis=0.2)
        passed.append(verify(model, CameraView.from_image(bg, DEFAULT_CAMERA), T).passed)
        img, _ = plant(renderer, T, DEFAULT_CAMERA, bg, rng, noise=3.0)
        view = CameraView.from_image(img, DEFAULT_CAMERA)
        v = verify(model, view, T)
        assert v.passed and v.confirmed > 0.8 and v.significance > 5, v
        off = verify(model, view, _perturb(T, rng, 10.0, 0.0, model.centre))
        assert off.confirmed < v.confirmed
    assert not any(passed)


def test_a_flat_patch_of_the_outline_on_clutter_fails_where_the_part_passes(block):
    """The outline alone cannot tell the part from a flat patch of its silhouette's shape: the part
    planted over clutter with everything inside its silhouette (2 px in from it) painted over in
    one flat shade, its outline's edges kept and no crease or hole rim left inside, passes the
    outline's checks at the true pose but fails on its interior points, which find no edge of
    theirs; the part itself, planted at the same pose over the same clutter, passes both."""
    import cv2

    db, model, renderer = block
    rng = np.random.default_rng(3)
    outline_only = RefineParams(min_interior_lift=0.0)
    tried = skipped = 0
    while tried < 4:
        bg = clutter(rng)
        T = between_pose(db, rng, off_axis=0.2)
        img, mask = plant(renderer, T, DEFAULT_CAMERA, bg, rng, noise=3.0)
        view = CameraView.from_image(img, DEFAULT_CAMERA)
        if verify(model, view, T).n_interior < RefineParams().min_interior_points:
            continue  # a view with (almost) no interior edges: the outline is all there is
        v = verify(model, view, T)
        assert v.passed and v.interior_lift > RefineParams().min_interior_lift + 0.2, v
        inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        flat = img.copy()
        flat[inner] = np.median(img[inner], axis=0).astype(np.uint8)
        patch = CameraView.from_image(flat, DEFAULT_CAMERA)
        if not verify(model, patch, T, outline_only).passed:
            # a face seen edge-on, a strip along the silhouette: the patch paints over part of
            # the outline's own edges too
            skipped += 1
            assert skipped <= 2
            continue
        tried += 1
        v = verify(model, patch, T)
        assert not v.passed and v.interior_lift < RefineParams().min_interior_lift, v


def _box_model(stripe_normals):
    """A 240 x 200 px rectangle of DEFAULT_CAMERA's image (identity pose, depth 0.5 m): its outline
    (120 points, normals inward, polarity free) and three vertical interior lines at u = 280, 320
    and 360 (20 points each, polar) with the given normals' x components."""
    cam, z = DEFAULT_CAMERA, 0.5
    t = np.linspace(0.0, 1.0, 30, endpoint=False)
    sides = [(200 + 240 * t, np.full(30, 140.0), 0.0, 1.0), (200 + 240 * t, np.full(30, 340.0), 0.0, -1.0),
             (np.full(30, 200.0), 140 + 200 * t, 1.0, 0.0), (np.full(30, 440.0), 140 + 200 * t, -1.0, 0.0)]
    lines = [(np.full(20, u), np.linspace(170, 310, 20), nx, 0.0) for u, nx in zip((280.0, 320.0, 360.0), stripe_normals)]
    P, Q, W = [], [], []
    for polar, group in ((False, sides), (True, lines)):
        for u, v, nx, ny in group:
            P.append(np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, np.full(len(u), z)], 1))
            Q.append(np.tile([nx, ny, 0.0], (len(u), 1)))
            W.append(np.full(len(u), polar))
    return ContourModel([np.concatenate(P)], [np.concatenate(Q)], np.eye(3)[None], np.zeros((1, 3)),
                        np.array([0.0, 0.0, z]), [np.concatenate(W)])


def test_interior_points_confirm_only_edges_of_their_polarity_up_to_one_sign():
    """A grey rectangle holding a bright stripe between u = 280 and 360: the model's interior
    lines at its edges say so (their normals point into the stripe), a third line between them
    finds no edge.  Verification confirms the two, and the two again with the image reversed
    (other lighting: one sign per pose); where the stripe is a step of a staircase instead (both
    of its edges brighter to the right) only one of them has its polarity, whichever the sign,
    while polarity-free verification confirms both, so that an interior lift that the stripe
    passes the staircase fails (the polarity-free lift's bar, which lets a pose whose creases the
    lighting reversed one by one pass, set out of reach)."""
    cam = DEFAULT_CAMERA
    model = _box_model((1.0, 1.0, -1.0))
    base = np.full((cam.height, cam.width), 30, np.uint8)
    base[140:340, 200:440] = 120
    stripe, stairs = base.copy(), base.copy()
    stripe[140:340, 280:360] = 220
    stairs[140:340, 280:360] = 170
    stairs[140:340, 360:440] = 220
    strict = RefineParams(min_interior_lift=0.4, min_interior_free_lift=0.95)
    free = RefineParams(min_interior_lift=0.4, min_interior_free_lift=0.95, polarity=False)
    for img, share in ((stripe, 2 / 3), (255 - stripe, 2 / 3), (stairs, 1 / 3), (255 - stairs, 1 / 3)):
        view = CameraView.from_image(np.dstack([img] * 3), cam)
        v = verify(model, view, np.eye(4), strict)
        assert v.n_interior == 60 and v.confirmed > 0.9 and v.interior == pytest.approx(share), v
        assert v.passed == (share > 0.5) and v.interior_free_lift < 0.95, v
        loose = verify(model, view, np.eye(4), free)
        assert loose.interior == pytest.approx(2 / 3) and loose.passed, loose


def test_interior_local_chance_counts_only_edges_of_the_points_polarity():
    """The interior points' local chance share is measured with their polarity, as their own share
    is: the grey rectangle's three interior lines (normals +x, -x, +x) each on a step of their
    polarity, with steps 3 px (the local model's shift) to either side, those beside the outer two
    lines of the opposite polarity and those beside the middle one of its own.  Shifted sideways, the
    lines land on two edges of one polarity and one of the other: polarity-free chance confirms all
    three, chance with polarity (the better sign) two.  The pose's own share is the same either way
    (every line on its edge), so a local share taken polarity-free would lower the interior lift
    of every pose whose interior lies beside edges of the other polarity."""
    cam = DEFAULT_CAMERA
    model = _box_model((1.0, -1.0, 1.0))
    img = np.full((cam.height, cam.width), 30, np.uint8)
    # from each u on, the brightness b (to u = 440, the rectangle's right side)
    for u, b in ((200, 90), (277, 60), (280, 200), (283, 160), (317, 140), (320, 110), (323, 80), (357, 50),
                 (360, 180), (363, 140)):
        img[140:340, u:440] = b
    for im in (img, 255 - img):
        view = CameraView.from_image(np.dstack([im] * 3), cam)
        v = verify(model, view, np.eye(4), RefineParams())
        free = verify(model, view, np.eye(4), RefineParams(polarity=False))
        assert v.passed and v.n_interior == 60 and v.interior == 1.0 and free.interior == 1.0, v
        # one placement in 11 is the pose itself; the two sideways shifts and the turns differ
        assert v.interior_local < free.interior_local - 0.1, (v, free)
        assert v.interior_lift == 1.0 and free.interior_lift == 1.0


@pytest.mark.parametrize("case", ["on", "off", "partial"])
def test_strong_interior_evidence_lowers_the_outline_lift_bar(case):
    """The grey rectangle with gaps in its outline (6 px of every 20 as bright as the part: an
    outline lift of about 0.55, under ``min_lift``) and its three interior lines on steps of
    their polarity: the interior's lift (1.0) over ``strong_interior_lift`` lets it pass at
    ``strong_min_lift``, without that relief it fails ("on"); with the steps 10 px off the lines
    (the same outline) the interior refuses it ("off"); with the third line's step alone 10 px off
    ("partial") the interior's lift (about 0.5) neither refuses it nor reaches
    ``strong_interior_lift``: no relief, it fails."""
    cam = DEFAULT_CAMERA
    model = _box_model((1.0, -1.0, 1.0))
    img = np.full((cam.height, cam.width), 30, np.uint8)
    img[140:340, 200:440] = 120
    shifts = {"on": (0, 0, 0), "off": (10, 10, 10), "partial": (0, 0, 10)}[case]
    for (u, b), shift in zip(((280, 200), (320, 90), (360, 170)), shifts):
        img[140:340, u + shift:440] = b
    gaps = np.zeros(img.shape, bool)
    for k in range(0, 640, 20):
        gaps[130:150, k:k + 6] = gaps[330:350, k:k + 6] = gaps[k:k + 6, 190:210] = gaps[k:k + 6, 430:450] = True
    img[gaps & (img == 30)] = 120
    view = CameraView.from_image(np.dstack([img] * 3), cam)
    p = RefineParams()
    v = verify(model, view, np.eye(4), p)
    assert p.strong_min_lift + 0.05 < v.lift < p.min_lift and not v.outline_passed, v
    assert v.coverage == 1.0 and v.confirmed - v.local > p.min_margin, v
    if case == "on":
        assert v.interior_lift >= p.strong_interior_lift and v.passed, v
        assert not verify(model, view, np.eye(4), RefineParams(strong_min_lift=p.min_lift)).passed
        # the relief needs its number of interior points too
        assert not verify(model, view, np.eye(4), RefineParams(strong_interior_points=v.n_interior + 1)).passed
    elif case == "off":
        assert v.interior_lift < p.min_interior_lift and not v.passed, v
    else:
        assert p.min_interior_lift <= v.interior_lift < p.strong_interior_lift and not v.passed, v
        assert v.n_interior >= p.strong_interior_points, v
        # what refuses it is the interior's lift alone: with the bar at that lift it passes
        assert verify(model, view, np.eye(4), RefineParams(strong_interior_lift=v.interior_lift)).passed


def _two_distance_model(with_sibling=True):
    """The grey rectangle's outline (:func:`_box_model`) seen from 0.5 m (view 0, no interior
    points) and, along the same direction from 0.6 m, the same outline with one polar line at
    u = 250 (view 1, normal +x; left out without `with_sibling`)."""
    cam, z = DEFAULT_CAMERA, 0.5
    t = np.linspace(0.0, 1.0, 30, endpoint=False)
    sides = [(200 + 240 * t, np.full(30, 140.0), 0.0, 1.0), (200 + 240 * t, np.full(30, 340.0), 0.0, -1.0),
             (np.full(30, 200.0), 140 + 200 * t, 1.0, 0.0), (np.full(30, 440.0), 140 + 200 * t, -1.0, 0.0)]
    line = [(np.full(20, 250.0), np.linspace(170, 310, 20), 1.0, 0.0)]

    def points(groups):
        P = [np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, np.full(len(u), z)], 1)
             for u, v, _, _ in groups]
        return np.concatenate(P), np.concatenate([np.tile([nx, ny, 0.0], (len(u), 1)) for u, _, nx, ny in groups])

    P0, Q0 = points(sides)
    P1, Q1 = points(sides + line)
    views = [(P0, Q0, np.zeros(len(P0), bool), 0.0)]
    if with_sibling:
        views.append((P1, Q1, np.r_[np.zeros(len(P0), bool), np.ones(20, bool)], 0.1))  # camera 0.1 m farther
    return ContourModel([v[0] for v in views], [v[1] for v in views], np.tile(np.eye(3), (len(views), 1, 1)),
                        np.array([[0.0, 0.0, v[3]] for v in views]), np.array([0.0, 0.0, z]), [v[2] for v in views])


def test_twin_choice_counts_the_interior_points_of_every_distance_along_the_view():
    """A pose and its half turn about the optical axis project the same rectangle; only the line
    that view 1 (the same direction, 0.1 m farther) samples tells them apart, and the image has its
    edge where the pose puts it.  The nearest view (0) has no interior points: with its points alone
    the two are undecided, with its siblings' the pose wins."""
    from tmpl.refine import distinctive_shares

    cam = DEFAULT_CAMERA
    img = np.full((cam.height, cam.width), 30, np.uint8)
    img[140:340, 200:440] = 100
    img[140:340, 250:440] = 180
    view = CameraView.from_image(np.dstack([img] * 3), cam)
    turn = np.diag([-1.0, -1.0, 1.0, 1.0])  # half a turn about the optical axis through the centre
    model = _two_distance_model()
    assert model.nearest(np.eye(3), np.zeros(3)) == 0 and list(model.siblings(0)) == [0, 1]
    a, b = distinctive_shares(model, view, np.eye(4), turn, interior=True)
    assert a > 0.8 and b == 0.0, (a, b)
    assert np.isnan(distinctive_shares(model, view, np.eye(4), turn, interior=False)).all()
    assert np.isnan(distinctive_shares(_two_distance_model(False), view, np.eye(4), turn, interior=True)).all()
    assert list(model.excluding([1]).siblings(0)) == [0]  # an excluded view is nobody's sibling


def test_track_and_dataset_detection_verify_on_the_outline_alone():
    """``tmpl track`` and ``tmpl detect --dataset`` keep the outline's verification (the cells'
    lights and the BOP photographs show the renders' creases otherwise): the grey rectangle
    without its stripe, whose interior lines find no edge, fails with the detector's defaults and
    passes with theirs, which retry and choose twins on the outline alone too."""
    from tmpl.dataset.run import DatasetDetectConfig
    from tmpl.pipeline import tracking_detect_params

    cam = DEFAULT_CAMERA
    model = _box_model((1.0, 1.0, -1.0))
    img = np.full((cam.height, cam.width), 30, np.uint8)
    img[140:340, 200:440] = 120
    view = CameraView.from_image(np.dstack([img] * 3), cam)
    v = verify(model, view, np.eye(4), DetectParams().refinement)
    assert v.outline_passed and not v.passed and v.interior == 0.0, v
    for params in (tracking_detect_params(), DatasetDetectConfig().detect_params()):
        w = verify(model, view, np.eye(4), params.refinement)
        assert w.passed and params.interior_retry_scale == 0.0 and not params.twin_interior
        # the interior points are not measured with the check off (a cost per hypothesis), and the
        # outline's figures are those of the full check
        assert w.n_interior == 0 and np.isnan(w.interior) and np.isnan(w.interior_lift), w
        assert (w.confirmed, w.lift, w.local) == (v.confirmed, v.lift, v.local)


def test_detector_on_clutter_alone_returns_nothing_verified(block):
    db, _, _ = block
    det = Detector([db], DetectParams(threshold=60, top_k=5))
    raw = Detector([db], DetectParams(threshold=60, top_k=5, refine=False))
    keep = Detector([db], DetectParams(threshold=60, top_k=5, keep_unverified=True))
    rng = np.random.default_rng(8)
    n_raw = n_verified = 0
    for _ in range(4):
        img = clutter(rng)
        n_raw += len(raw.detect(img))
        n_verified += len(det.detect(img))
        kept = keep.detect(img)  # kept but marked as failing: the refined first, then unfinished places
        assert not any(d.verified for d in kept)
        refined = [d.refined for d in kept]
        assert refined == sorted(refined, reverse=True)
    assert n_raw > 0 and n_verified == 0, (n_raw, n_verified)


def test_format_1_database_is_detected_unrefined_with_one_warning(block):
    from dataclasses import replace

    db, _, renderer = block
    old = replace(db, contour_points=None, contour_normals=None)
    with pytest.warns(UserWarning, match="no contour models") as rec:
        det = Detector([old], DetectParams(threshold=70, top_k=1))
    assert len(rec) == 1 and len(str(rec[0].message).splitlines()) == 1
    T = make_T(db.R_cam_obj[40], db.t_cam_obj[40])
    d = det.detect(renderer.render(T, DEFAULT_CAMERA).colour)[0]
    assert not d.refined and np.isnan(d.verification) and d.pose[0] is d.R_cam_obj


def test_thin_edges_mark_each_edge_once_in_the_matchers_bin():
    """A blurred disc (every orientation): the thin-edge map marks about one pixel per ray across
    the rim (not the blurred band the matcher's orientations mark), each in the bin the matcher's
    quantisation gives its gradient."""
    import cv2

    from tmpl.features import FeatureParams, _bin_of, _BOUNDS, gradients
    from tmpl.refine import _thin_edges

    img = np.zeros((200, 200, 3), np.uint8)
    cv2.circle(img, (100, 100), 60, (200, 200, 200), -1, lineType=cv2.LINE_AA)
    gx, gy, mag = gradients(img, FeatureParams().blur_ksize)
    bits = np.empty(gx.shape, np.uint8)
    _thin_edges(gx, gy, mag, 10.0, bits)
    ys, xs = np.nonzero(bits)
    r = np.hypot(xs - 100, ys - 100)
    assert np.all(np.abs(r - 60) < 2.0)  # on the rim only
    band = np.count_nonzero(mag >= 10.0)
    assert len(xs) < 0.35 * band and len(xs) > 0.8 * 2 * np.pi * 60, (len(xs), band)  # thin, and closed
    for x, y in zip(xs, ys):
        assert bits[y, x] == 1 << _bin_of(gx[y, x], gy[y, x], _BOUNDS)


def test_distinctive_shares_prefer_the_true_pose_over_its_near_flip(block):
    """Seen from the top, the block turned by 180 degrees about its long axis shows nearly the
    same outline (its hole goes through; only the notch moves to the other corner): where the two
    contours differ, the image confirms the true pose's points and not the flip's."""
    from tmpl.refine import distinctive_shares

    db, model, renderer = block
    rng = np.random.default_rng(4)
    i = int(np.argmax(-db.R_cam_obj[:, 2, 2]))  # the view from the top: the notch's corner shows
    T = make_T(db.R_cam_obj[i], db.t_cam_obj[i])
    img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
    view = CameraView.from_image(img, DEFAULT_CAMERA)
    c = model.centre
    flip = make_T(exp_so3([np.pi, 0, 0]), c - exp_so3([np.pi, 0, 0]) @ c)  # about the x axis through the centre
    a, b = distinctive_shares(model, view, T, T @ flip)
    assert a > 0.8 and b < 0.5, (a, b)
    b2, a2 = distinctive_shares(model, view, T @ flip, T)
    assert (a2, b2) == (a, b)
    assert np.isnan(distinctive_shares(model, view, T, T)[0])  # the same contour: nothing to tell apart


# --- near-symmetries ----------------------------------------------------------------------------------

def _edge_cloud(extents, step=0.002, bump=None):
    """Points along the 12 edges of a box (m) centred on the origin, with normals (unused here),
    optionally with a bump: extra points on a short segment off one corner."""
    h = np.asarray(extents) / 2
    pts = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for s0 in (-1, 1):
            for s1 in (-1, 1):
                t = np.arange(-h[axis], h[axis] + 1e-9, step)
                p = np.zeros((len(t), 3))
                p[:, axis] = t
                p[:, others[0]], p[:, others[1]] = s0 * h[others[0]], s1 * h[others[1]]
                pts.append(p)
    if bump is not None:
        t = np.arange(0.0, bump, step)
        pts.append(np.column_stack([h[0] + t, np.full(len(t), h[1]), np.full(len(t), h[2])]))
    return np.concatenate(pts)


def _cloud_model(points):
    """A ContourModel of one view holding `points` (the near-symmetries look at the points alone)."""
    return ContourModel([points], [np.tile([1.0, 0, 0], (len(points), 1))], np.eye(3)[None], np.array([[0, 0, 0.5]]),
                        points.mean(0))


def test_near_symmetries_of_a_box_and_of_a_box_with_a_bump():
    """A 60 x 40 x 25 mm box's edges: the three half turns about its axes map them onto themselves
    (and no third or quarter turn does); with a 30 mm bump off one corner none is within 3 % of the
    extent, and a looser tolerance admits the turns that keep the box and move the bump."""
    box = _edge_cloud([0.06, 0.04, 0.025])
    S = _cloud_model(box).near_symmetries(0.03)
    assert len(S) == 3
    for T in S:
        assert math.degrees(rotation_angle(T[:3, :3], np.eye(3))) == pytest.approx(180.0, abs=0.5)
        np.testing.assert_allclose(T[:3, :3] @ box.mean(0) + T[:3, 3], box.mean(0), atol=1e-12)  # about the centroid
    bumped = _cloud_model(_edge_cloud([0.06, 0.04, 0.025], bump=0.03))
    assert len(bumped.near_symmetries(0.03)) == 0
    assert len(bumped.near_symmetries(0.15)) >= 1


@pytest.mark.parametrize("sides, turns", [(3, [120, 240]), (6, [60, 120, 180, 240, 300])])
def test_near_symmetries_hold_every_power_of_a_kept_turn(sides, turns):
    """A prism on a regular polygon (20 mm to its corners, 60 mm long): its edges map onto
    themselves by every k/sides of a turn about its axis; a find on the truth turned by 120 degrees
    comes back by 240, so each power is tried, each once (a turn about -axis by 120 is the one by
    240), and a hexagon's sixth of a turn is among the candidates."""
    step, L = 0.001, 0.06
    corners = [np.array([0.02 * math.cos(a), 0.02 * math.sin(a)])
               for a in np.radians(90 + 360 / sides * np.arange(sides))]
    pts = []
    for z in (-L / 2, L / 2):  # the two end faces' edges
        for a, b in zip(corners, corners[1:] + corners[:1]):
            t = np.arange(0.0, 1.0, step / np.linalg.norm(b - a))[:, None]
            pts.append(np.column_stack([a + t * (b - a), np.full(len(t), z)]))
    for a in corners:  # the long edges
        t = np.arange(-L / 2, L / 2, step)
        pts.append(np.column_stack([np.tile(a, (len(t), 1)), t]))
    prism = np.concatenate(pts)
    S = _cloud_model(prism).near_symmetries(0.03)
    about_z = [T for T in S if abs(abs(log_so3(T[:3, :3])[2]) - np.linalg.norm(log_so3(T[:3, :3]))) < 1e-6]
    assert sorted(round(math.degrees(math.atan2(T[1, 0], T[0, 0])) % 360) for T in about_z) == turns
    assert len({tuple(np.round(T[:3, :3], 6).ravel()) for T in S}) == len(S)  # each turn once


def test_a_find_of_the_turned_view_is_turned_back(block):
    """The block seen from 45 degrees above, turned 180 degrees about its vertical axis (seen from
    the other side), shows nearly the same outline (the notch and the hole's side move): with only
    the turned view's templates to match, the detector's find is the turned pose unless it tries
    the part's near-symmetries (`turn_tol`), which turn it back to the truth, verified."""
    from dataclasses import replace

    db, model, renderer = block
    S = model.near_symmetries(DetectParams().turn_tol)
    assert len(S) >= 1
    i = int(np.argmin(np.abs(-db.R_cam_obj[:, 2, 2] - 0.7)))  # a view from about 45 degrees above
    T = make_T(exp_so3([0, 0, math.radians(5)]) @ db.R_cam_obj[i], db.t_cam_obj[i])  # between in-plane steps
    rng = np.random.default_rng(6)
    img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
    turned = [T @ s for s in S]
    near = [k for k in range(len(db))
            if min(rotation_angle(db.R_cam_obj[k], t[:3, :3]) for t in turned) < np.radians(25)]
    per_template = ("R_cam_obj", "t_cam_obj", "bbox", "centre_px", "viewpoint_index", "distance_index",
                    "inplane_index", "distance_m")
    sub = replace(db, **{f: getattr(db, f)[near] for f in per_template},
                  features=[[lvl[k] for k in near] for lvl in db.features],
                  contour_points=[db.contour_points[k] for k in near],
                  contour_normals=[db.contour_normals[k] for k in near],
                  contour_polar=[db.contour_polar[k] for k in near])
    errs = {}
    for tol in (0.0, DetectParams().turn_tol):
        det = Detector([sub], DetectParams(threshold=60, top_k=1, turn_tol=tol, keep_unverified=True))
        assert len(det.parts[0].db) == len(near) < 20  # only the turned view's templates
        det.parts[0].contour = model  # the refiner knows every view; the matcher only the turned ones
        found = det.detect(img)
        assert found and found[0].refined, tol
        errs[tol] = (found[0].verified, *pose_errors(found[0].T_cam_obj, T))
    assert errs[0.0][1] > 170.0, errs  # the turned pose (confirming 0.75 of its contour, failing the lift)
    verified, rot, mm = errs[DetectParams().turn_tol]
    assert verified and rot < 2.0 and mm < 2.0, errs


@pytest.mark.parametrize("name, value", [("min_lift", float("nan")), ("min_lift", 2.0), ("min_confirmed", -0.1),
                                         ("min_coverage", ""), ("min_margin", float("inf")),
                                         ("min_interior_lift", 1.5), ("min_interior_points", 2.5)])
def test_verification_thresholds_are_shares_of_the_contour(name, value):
    from tmpl.errors import InputError

    with pytest.raises(InputError, match=f"^{name}: expected"):
        RefineParams(**{name: value})


# --- polarity and the flange's turn about its axis -------------------------------------------------

def _line_model(n, u_px, z=0.5, polar=True):
    """n points on a vertical image line at column `u_px` of DEFAULT_CAMERA (identity pose, depth
    `z`), their normals along +x (image +u), polar or not."""
    cam = DEFAULT_CAMERA
    v = np.linspace(60, cam.height - 60, n)
    P = np.stack([np.full(n, (u_px - cam.cx) / cam.fx * z), (v - cam.cy) / cam.fy * z, np.full(n, z)], 1)
    Q = np.tile([1.0, 0.0, 0.0], (n, 1))
    return P, Q, np.full(n, polar)


def test_polar_points_match_the_edge_of_their_polarity_up_to_one_sign_per_image():
    """A synthetic profile along each search line: 40 reference points on a single dark-to-bright
    step (their polarity as rendered) and 10 test points whose line crosses a dark band, its
    bright-to-dark edge 2.5 px along the normal and its dark-to-bright one 8.5 px.  Polarity-free,
    the test points take the first of the two equal edges; polar, the one of their polarity.  With
    the image's intensities reversed (other lighting) the reference points vote the sign round and
    the test points still take the far edge, now the bright-to-dark one."""
    cam = DEFAULT_CAMERA
    u0 = 300.0
    img = np.full((cam.height, cam.width), 200, np.uint8)
    img[:, :200] = 60  # reference lines (u = 150): dark-to-bright step at u = 150 + 0.5
    img[:, 150 + 1:200] = 200
    img[:, int(u0) + 3:int(u0) + 9] = 60  # test lines: a band between u0 + 2.5 and u0 + 8.5
    Pa, Qa, Wa = _line_model(40, 150.0)
    Pb, Qb, Wb = _line_model(10, u0)
    T = np.eye(4)
    for reverse in (False, True):
        image = np.dstack([255 - img if reverse else img] * 3)
        view = CameraView.from_image(image, cam)
        for polar, expect in ((False, 2.5), (True, 8.5)):
            model = ContourModel([np.r_[Pa, Pb]], [np.r_[Qa, Qb]], np.eye(3)[None], np.array([[0.0, 0.0, 0.5]]),
                                 np.zeros(3), [np.r_[Wa, Wb] & polar])
            e, _ = contour_residuals(model, view, T, 0, RefineParams(search_px=12), index=0)
            assert len(e) == 50
            np.testing.assert_allclose(e[:40], 0.5, atol=0.3)
            np.testing.assert_allclose(e[40:], expect, atol=0.5, err_msg=f"reverse {reverse} polar {polar}")


@pytest.fixture(scope="module")
def flange():
    """The flange of cad/ (metres), its renderer, and a contour model of 9 views around 40 degrees
    of tilt at 0.45 m (the refiner's nearest-view model, views 6 degrees apart) built with
    :func:`tmpl.features.extract_contour` as training builds it."""
    import trimesh

    from tmpl.features import extract_contour
    from tmpl.render import Renderer
    from tmpl.viewsphere import look_at_pose

    mesh = trimesh.load(Path(__file__).resolve().parents[1] / "cad" / "flange.stl")
    mesh.apply_scale(0.001)
    renderer = Renderer(mesh)
    centre = np.array([0.0, 0.0, 0.015])
    pts, nrm, pol, Rs, ts = [], [], [], [], []
    for dt in (-6, 0, 6):
        for da in (-6, 0, 6):
            tilt, az = np.radians(40 + dt), np.radians(20 + da)
            R, t = look_at_pose([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], 0.45, 0.0, centre)
            r = renderer.render(make_T(R, t), DEFAULT_CAMERA)
            p, q, w = extract_contour(r.colour, r.depth, DEFAULT_CAMERA, make_T(R, t))
            pts.append(p), nrm.append(q), pol.append(w), Rs.append(R), ts.append(t)
    model = ContourModel(pts, nrm, np.array(Rs), np.array(ts), centre, pol)
    tilt, az = np.radians(43), np.radians(23)  # between the model's views
    R, t = look_at_pose([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], 0.45, 0.1, centre)
    return renderer, model, make_T(R, t)


def _axis_turn(T_cam_obj, deg):
    return T_cam_obj @ make_T(exp_so3([0.0, 0.0, math.radians(deg)]), np.zeros(3))


@pytest.mark.parametrize("deg", [-15.0, 15.0])
def test_flange_turned_a_bolt_hole_about_its_axis_refines_back(flange, deg):
    """The flange over clutter, started turned by 15 degrees about its axis (one bolt-hole
    diameter along the bolt circle: where each hole's model edge lies on the image's other edge of
    the same hole): polar matching with the robust scale's floor starting wide (``start_scale``
    0.08; off by default, as it led the bracket astray) refines it back to within 2 degrees and
    2 mm.  The refiner before (polarity-free, the floor at 0.3 px from the
    first iteration) stays turned: the false minimum the tracker's flange measurements clustered
    at.  (On 4 scenes, seeds 11-14, x 7 starts -15..15 degrees: 24 of 28 within 2 degrees, 8
    before, 8 with polarity alone; seed 11 at +15 stays at 4 degrees.)"""
    renderer, model, T = flange
    rng = np.random.default_rng(14)
    img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
    view = CameraView.from_image(img, DEFAULT_CAMERA)
    T0 = _axis_turn(T, deg)
    polar = refine_pose(model, [view], T0, RefineParams(start_scale=0.08)).T_base_obj
    rot, mm = pose_errors(polar, T)
    assert rot < 2.0 and mm < 2.0, (rot, mm)
    before = refine_pose(model, [view], T0, RefineParams(polarity=False, start_scale=0.0)).T_base_obj
    assert pose_errors(before, T)[0] > 5.0  # the test starts in the false minimum


def test_flange_from_its_true_pose_stays_there(flange):
    """Started at the truth the refined flange stays within 1 degree and 1 mm."""
    renderer, model, T = flange
    rng = np.random.default_rng(12)
    img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
    rot, mm = pose_errors(refine_pose(model, [CameraView.from_image(img, DEFAULT_CAMERA)], T).T_base_obj, T)
    assert rot < 1.0 and mm < 1.0, (rot, mm)


def test_oblique_flange_contour_keeps_its_bolt_holes_polar(flange):
    """At 34-46 degrees of tilt (the cell's cameras) each view of the flange keeps its bolt holes
    (points within 4.5 mm of a hole's axis, on the disc: before, the render's faces saturated when
    the silhouette was lifted and 2-3 hole points of 128 were left), their edges against the
    hole's own wall polar (where a hole shows the background through it, that edge is
    silhouette), and the half of the outer rim that borders the background is not polar."""
    _, model, _ = flange
    a = np.radians(np.arange(0, 360, 60) + 30)
    holes = 0.030 * np.stack([np.cos(a), np.sin(a)], 1)
    for i in range(len(model.count)):
        P, _ = model.view(i)
        W = model.polarity(i)
        near = np.linalg.norm(P[:, None, :2] - holes[None], axis=2).min(1) < 0.0045
        assert near.sum() >= 12 and W[near].sum() >= 8, (i, near.sum(), W[near].sum())
        rim = np.hypot(P[:, 0], P[:, 1]) > 0.0395  # the disc's outer rim (half of it the silhouette)
        assert (~W[rim]).sum() >= 30


# --- several cameras: the joint measurement of tmpl track ------------------------------------------

def _two_cameras(db, renderer, T_base_obj, rng, noise=3.0):
    """Two cameras about 70 degrees apart viewing the part from trained directions (5 degrees
    in-plane between templates), each a CameraView with its T_cam_base; and their optical axes
    in the base frame."""
    dirs = -db.R_cam_obj[:, 2, :]
    i = int(np.argmax(dirs[:, 2]))
    j = int(np.argmin(np.abs(dirs @ dirs[i] - np.cos(np.radians(70)))))
    views, axes = [], []
    for k in (i, j):
        T_cam_obj = make_T(exp_so3([0, 0, np.radians(5)]) @ db.R_cam_obj[k], db.t_cam_obj[k])
        T_cam_base = T_cam_obj @ invert_T(T_base_obj)
        img, _ = plant(renderer, T_cam_obj, DEFAULT_CAMERA, clutter(rng), rng, noise=noise)
        views.append(CameraView.from_image(img, DEFAULT_CAMERA, T_cam_base))
        axes.append(invert_T(T_cam_base)[:3, 2])
    return views, axes


def test_joint_refinement_recovers_what_each_camera_gets_wrong_along_its_line_of_sight(block):
    """Each camera's pose 8 mm off along its own line of sight (a single view's poorly constrained
    direction: its depth): refined against both images together from either, the pose comes back
    to within 1 mm and 0.5 degrees.  The covariance says why: one camera alone knows its depth
    worst (the largest position std lies along its line of sight), the two together know every
    direction better than that."""
    from tmpl.pipeline import joint_refine
    from tmpl.refine import pose_covariance

    db, model, renderer = block
    rng = np.random.default_rng(11)
    T_base_obj = make_T(exp_so3([0.3, 0.2, -0.4]), [0.05, 0.02, -0.01])
    views, axes = _two_cameras(db, renderer, T_base_obj, rng)
    for axis in axes:
        start = T_base_obj.copy()
        start[:3, 3] += 0.008 * axis  # this camera's measurement: off along its line of sight
        T, P_t, P_v = joint_refine(model, views, start, RefineParams(levels=(1, 0)))
        rot, mm = pose_errors(T, T_base_obj)
        assert rot < 0.5 and mm < 1.0, (rot, mm)
    for v, axis in zip(views, axes):
        C, n = pose_covariance(model, [v], T_base_obj)
        w, V = np.linalg.eigh(C[3:, 3:])  # the centre's position
        assert abs(V[:, -1] @ axis) > 0.95, (V[:, -1], axis)
        assert w[-1] > 1.5 * w[-2], w
        C2, _ = pose_covariance(model, views, T_base_obj)
        print(w, np.linalg.eigvalsh(C2[3:, 3:]))
        assert np.linalg.eigvalsh(C2[3:, 3:])[-1] < 0.25 * w[-1]


def test_joint_covariance_follows_the_origin_and_has_floors(block):
    """joint_refine's P_t is the covariance of the object's origin (the centre's plus the turn
    about it: v - [t - c]x omega), inflated by the factor squared and floored per principal axis."""
    from tmpl.pipeline import joint_refine
    from tmpl.refine import apply_increment, pose_covariance

    db, block_model, renderer = block
    # the block's centre is its origin, where the turn moves nothing: a centre off it (the same
    # views and points) makes the mapping matter
    model = copy.copy(block_model)
    model.centre = block_model.centre + np.array([0.02, -0.015, 0.01])
    rng = np.random.default_rng(12)
    T_base_obj = make_T(exp_so3([0.3, 0.2, -0.4]), [0.05, 0.02, -0.01])
    views, _ = _two_cameras(db, renderer, T_base_obj, rng)
    T, P_t, P_v = joint_refine(model, views, T_base_obj, RefineParams(levels=(0,), max_iter=1), inflation=2.0)
    C, _ = pose_covariance(model, views, T, RefineParams(levels=(0,), max_iter=1))
    # d origin / d xi by central differences of the refiner's own increment (not the formula);
    # atol 0: the variances here are ~1e-9 m^2, below allclose's default absolute tolerance
    A = np.zeros((3, 6))
    for i in range(6):
        dx = np.zeros(6)
        dx[i] = 1e-6
        A[:, i] = (apply_increment(T, dx, model.centre)[:3, 3] - apply_increment(T, -dx, model.centre)[:3, 3]) / 2e-6
    assert np.abs(A[:, :3]).max() > 1e-3  # the origin is off the centre: the turn moves it
    assert np.allclose(P_t, 4.0 * A @ C @ A.T, rtol=1e-5, atol=0) and np.allclose(P_v, 4.0 * C[:3, :3], rtol=1e-6, atol=0)
    _, P_t, P_v = joint_refine(model, views, T_base_obj, RefineParams(levels=(0,), max_iter=1), 1.0, 0.01, 0.1)
    assert np.allclose(np.linalg.eigvalsh(P_t), 1e-4) and np.allclose(np.linalg.eigvalsh(P_v), 1e-2)


# --- the directional chamfer stage (tmpl.chamfer) ----------------------------------------------------

def test_chamfer_jacobian_matches_finite_differences(block, rng):
    """d r / d xi of the chamfer kernel against central differences of its residual through
    `apply_increment`, for a camera that is not the base frame, on a tensor that bilinear
    sampling and one-pixel central differences reproduce exactly (bilinear in x and y, the same
    in every bin: the orientation, which the Jacobian holds fixed, then changes nothing)."""
    from tmpl.chamfer import chamfer_residuals

    db, model, _ = block
    T_cam_base = make_T(exp_so3([0.3, -0.2, 0.5]), [0.05, -0.02, 0.1])
    view = CameraView.from_image(clutter(rng), DEFAULT_CAMERA, T_cam_base)
    params = RefineParams(chamfer_iter=5, chamfer_level=1)
    y, x = np.mgrid[:240, :320].astype(np.float64)
    D = np.broadcast_to(3.0 + 0.05 * x - 0.03 * y + 2e-4 * x * y, (params.chamfer_bins, 240, 320))
    D = np.ascontiguousarray(D, np.float32)
    T_base_obj = invert_T(T_cam_base) @ make_T(db.R_cam_obj[40], db.t_cam_obj[40])
    i = model.outline().nearest(*_rt(T_cam_base @ T_base_obj))
    r, J = chamfer_residuals(model, view, T_base_obj, params, index=i, D=D)
    cam = DEFAULT_CAMERA
    uv = _project(T_cam_base @ T_base_obj, model.outline().view(i)[0], cam) / 2
    np.testing.assert_allclose(r, 3.0 + 0.05 * uv[:, 0] - 0.03 * uv[:, 1] + 2e-4 * uv[:, 0] * uv[:, 1], rtol=1e-4)
    J_fd = np.empty_like(J)
    for k in range(6):
        h = 1e-5 if k < 3 else 1e-6
        xi = np.zeros(6)
        xi[k] = h
        up = chamfer_residuals(model, view, apply_increment(T_base_obj, xi, model.centre), params, index=i, D=D)[0]
        dn = chamfer_residuals(model, view, apply_increment(T_base_obj, -xi, model.centre), params, index=i, D=D)[0]
        J_fd[:, k] = (up.astype(float) - dn) / (2 * h)
    np.testing.assert_allclose(J, J_fd, rtol=2e-3, atol=2e-3 * np.abs(J_fd).max())


def test_directional_distance_of_a_line():
    """One vertical dark-to-bright step: in the bin of its orientation (gradient along x, 0
    degrees) the distance grows by a pixel per pixel away from it; in the bin at 90 degrees it is
    the distance plus the orientation cost of the bins between; truncated."""
    from tmpl.chamfer import directional_distance

    img = np.full((120, 160), 40, np.uint8)
    img[:, 80:] = 200
    params = RefineParams(chamfer_level=0, chamfer_bins=8, chamfer_orient_px=1.5, chamfer_trunc_px=10.0)
    D = directional_distance(CameraView.from_image(np.dstack([img] * 3), DEFAULT_CAMERA).grads, 0, params)
    assert D.shape == (8, 120, 160)
    row = D[0, 60]
    edge = int(np.argmin(row))
    assert abs(edge - 79.5) <= 1 and row[edge] == 0
    np.testing.assert_allclose(row[edge - 6:edge], np.arange(6, 0, -1), atol=0.1)
    np.testing.assert_allclose(D[4, 60, edge - 3], 3 + 4 * 1.5, atol=0.1)  # four bins apart
    assert D.max() == pytest.approx(10.0) and D[0, 60, 20] == pytest.approx(10.0)


@pytest.mark.parametrize("name, value", [("chamfer_iter", -1), ("chamfer_iter", 2.5), ("chamfer_bins", 1),
                                         ("chamfer_trunc_px", 0.0), ("chamfer_orient_px", float("nan"))])
def test_chamfer_parameters_are_checked(name, value):
    from tmpl.errors import InputError

    with pytest.raises(InputError, match=f"^{name}: expected"):
        RefineParams(**{name: value})


@pytest.fixture(scope="module")
def bracket():
    """The bracket of cad/ (metres, thin plates: the part whose moving-edges basin is narrowest),
    its renderer, a contour model of 9 views around 40 degrees of tilt at 0.4 m (8 degrees apart)
    built as training builds it, and a pose between the views."""
    import trimesh

    from tmpl.features import extract_contour
    from tmpl.render import Renderer
    from tmpl.viewsphere import look_at_pose

    mesh = trimesh.load(Path(__file__).resolve().parents[1] / "cad" / "bracket.stl")
    mesh.apply_scale(0.001)
    renderer = Renderer(mesh)
    centre = np.asarray(mesh.bounding_box.centroid)
    pts, nrm, pol, Rs, ts = [], [], [], [], []

    def pose(tilt_deg, az_deg, inplane=0.0):
        tilt, az = np.radians(tilt_deg), np.radians(az_deg)
        return look_at_pose([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], 0.4, inplane, centre)

    for dt in (-8, 0, 8):
        for da in (-8, 0, 8):
            R, t = pose(40 + dt, 20 + da)
            r = renderer.render(make_T(R, t), DEFAULT_CAMERA)
            p, q, w = extract_contour(r.colour, r.depth, DEFAULT_CAMERA, make_T(R, t))
            pts.append(p), nrm.append(q), pol.append(w), Rs.append(R), ts.append(t)
    return renderer, ContourModel(pts, nrm, np.array(Rs), np.array(ts), centre, pol), make_T(*pose(44, 24, 0.1))


def test_chamfer_stage_brings_the_bracket_back_from_13_degrees(bracket):
    """The bracket over clutter, started 13 degrees (about random axes) and 3 mm off: with the
    directional chamfer stage first every start refines to within 1 degree and 2 mm of where the
    refinement from the truth ends (the same minimum); the moving edges alone leave at least half
    of them more than 5 degrees off (seen: 6 of 8; with the stage 8 of 8; two scenes, seeds 0
    and 4 of clutter, chosen as ones where the moving edges fail)."""
    renderer, model, T = bracket
    with_stage = RefineParams(chamfer_iter=10)
    alone = RefineParams(chamfer_iter=0)
    far = []
    for seed in (0, 4):
        rng = np.random.default_rng(seed)
        img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
        view = CameraView.from_image(img, DEFAULT_CAMERA)
        home = refine_pose(model, [view], T, alone).T_base_obj
        for _ in range(4):
            T0 = _perturb(T, rng, 13.0, 3.0, model.centre)
            rot, mm = pose_errors(refine_pose(model, [view], T0, with_stage).T_base_obj, home)
            assert rot < 1.0 and mm < 2.0, (seed, rot, mm)
            far.append(pose_errors(refine_pose(model, [view], T0, alone).T_base_obj, home)[0] > 5.0)
    assert sum(far) >= 4, far


def test_chamfer_retry_changes_only_finds_that_failed_verification(block):
    """With ``chamfer_retry`` a detector returns every find the one without it verifies, at the
    same pose (the retry runs only where verification failed); on clutter alone it verifies
    nothing more."""
    db, _, renderer = block
    plain = Detector([db], DetectParams(threshold=70, top_k=3))
    retry = Detector([db], DetectParams(threshold=70, top_k=3, chamfer_retry=10))
    rng = np.random.default_rng(11)
    for _ in range(2):
        T = between_pose(db, rng, off_axis=0.1)
        img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
        a, b = plain.detect(img), retry.detect(img)
        assert a and a[0].verified
        for d in a:
            assert any(e.verified and np.allclose(e.T_cam_obj, d.T_cam_obj) for e in b)
    assert not any(d.verified for d in retry.detect(clutter(rng)))
    with pytest.raises(ValueError, match="^chamfer_retry: expected"):
        DetectParams(chamfer_retry=-1)
    with pytest.raises(ValueError, match="^retry_lift: expected"):
        DetectParams(retry_lift=float("nan"))


def test_chamfer_stage_stacks_two_cameras(bracket):
    """The chamfer stage alone (no moving edges) with two cameras of known extrinsics, 20 degrees
    apart, refines one base pose: from starts 12 degrees and 3 mm off it places the bracket within
    5 mm in all of them (the second view fixes the depth one camera's outline hardly tells; seen
    at most 3.9 mm, one camera alone a median of 17 mm) and turns it to within 8 degrees (seen 0.4-1.7)."""
    from tmpl.chamfer import chamfer_align
    from tmpl.viewsphere import look_at_pose

    renderer, model, T = bracket
    tilt, az = np.radians(36), np.radians(14)
    T2 = make_T(*look_at_pose([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], 0.45, -0.2,
                              model.centre))
    params = RefineParams(chamfer_iter=15)
    one, both = [], []
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        views = []
        for T_cam_obj in (T, T2):  # the base frame is the first camera's
            img, _ = plant(renderer, T_cam_obj, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
            views.append(CameraView.from_image(img, DEFAULT_CAMERA, T_cam_obj @ invert_T(T)))
        for _ in range(3):
            T0 = _perturb(T, rng, 12.0, 3.0, model.centre)
            one.append(pose_errors(chamfer_align(model, views[:1], T0, params), T))
            both.append(pose_errors(chamfer_align(model, views, T0, params), T))
    one, both = np.array(one), np.array(both)
    assert both[:, 1].max() < 5.0 and both[:, 0].max() < 8.0, both.round(2).tolist()
    assert np.median(both[:, 1]) < 0.5 * np.median(one[:, 1]), (both.round(2).tolist(), one.round(2).tolist())
