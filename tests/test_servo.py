"""Closed-loop servoing: the PBVS law (no simulator), the grasp, the pybullet cell's cameras and
physics, one short trial, and tmpl without pybullet."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from tmpl.frames import exp_so3, invert_T, log_so3, make_T
from tmpl.sim.pbvs import (PBVSParams, converged, integrate_camera, interaction_matrix, pbvs_error, pbvs_velocity,
                           saturate)
from tmpl.sim.servo import ServoConfig, TablePrior, grasp_from_mesh, wilson_interval
from tmpl.errors import InputError


def _random_T(rng, t_scale=0.3, angle=1.0):
    v = rng.normal(size=3)
    return make_T(exp_so3(angle * v / np.linalg.norm(v)), rng.normal(size=3) * t_scale)


# --- the control law ------------------------------------------------------------------------------------
def test_interaction_matrix_matches_the_numerical_derivative_of_the_feature(rng):
    for _ in range(5):
        T = _random_T(rng, angle=rng.uniform(0.1, 2.5))
        twist = rng.normal(size=6)
        h = 1e-6
        ds = (pbvs_error(T @ make_T(exp_so3(twist[3:] * h), twist[:3] * h)) - pbvs_error(T)) / h
        np.testing.assert_allclose(ds, interaction_matrix(T) @ twist, atol=1e-4)


def test_pbvs_error_decays_exponentially_for_a_kinematic_camera(rng):
    """v = -lambda L^-1 s on a pure-kinematic camera: |t| and theta decay as exp(-lambda t), and the
    camera's origin moves on a straight line in the desired frame."""
    params = PBVSParams(gain=2.0, v_max=1e9, w_max=1e9)
    T_base_cd = _random_T(rng)
    T_base_c = T_base_cd @ make_T(exp_so3([0.4, -0.9, 0.5]), [0.2, -0.1, 0.3])
    s0 = pbvs_error(invert_T(T_base_cd) @ T_base_c)
    dt, steps = 1e-3, 1500
    for k in range(1, steps + 1):
        T_base_c = integrate_camera(T_base_c, pbvs_velocity(invert_T(T_base_cd) @ T_base_c, params), dt)
        if k % 500 == 0:
            s = pbvs_error(invert_T(T_base_cd) @ T_base_c)
            expected = np.exp(-params.gain * k * dt)
            np.testing.assert_allclose(np.linalg.norm(s[:3]) / np.linalg.norm(s0[:3]), expected, rtol=0.01)
            np.testing.assert_allclose(np.linalg.norm(s[3:]) / np.linalg.norm(s0[3:]), expected, rtol=0.01)
            cos = s[:3] @ s0[:3] / np.linalg.norm(s[:3]) / np.linalg.norm(s0[:3])
            assert cos > 0.9999  # straight line towards the desired pose
    assert converged(make_T(exp_so3([0, 0, 0.05]), [0.003, 0, 0.004]), params)
    assert not converged(make_T(np.eye(3), [0.004, 0, 0.004]), params)  # 5.7 mm
    assert not converged(make_T(exp_so3([0, 0.054, 0]), np.zeros(3)), params)  # 3.1 degrees


def test_saturation_keeps_the_twist_direction():
    tw = np.array([0.3, 0.4, 0.0, 0.0, 0.0, 2.0])
    out = saturate(tw, 0.1, 0.5)
    assert np.linalg.norm(out[:3]) <= 0.1 + 1e-12 and np.linalg.norm(out[3:]) <= 0.5 + 1e-12
    np.testing.assert_allclose(out / np.linalg.norm(out), tw / np.linalg.norm(tw))
    np.testing.assert_allclose(saturate(tw * 0.01, 0.1, 0.5), tw * 0.01)


def test_velocity_is_minus_gain_times_the_error_in_the_camera_frame():
    T = make_T(exp_so3([0.0, 0.0, 0.3]), [0.1, 0.0, 0.0])
    tw = pbvs_velocity(T, PBVSParams(gain=1.0, v_max=10, w_max=10))
    np.testing.assert_allclose(tw[:3], -T[:3, :3].T @ T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(tw[3:], -log_so3(T[:3, :3]), atol=1e-12)


def test_wilson_interval_against_hand_computed_values():
    # Wilson (1927): centre (p + z^2/2n) / (1 + z^2/n), half-width z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n)
    lo, hi = wilson_interval(95, 100)
    assert lo == pytest.approx(0.88828, abs=1e-4) and hi == pytest.approx(0.97847, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.23659, abs=1e-4) and hi == pytest.approx(0.76341, abs=1e-4)


# --- grasp and prior -------------------------------------------------------------------------------------
def test_grasp_from_mesh_closes_across_the_narrowest_width_from_above():
    import trimesh

    from tmpl.sim.servo import _tool_goals

    box = trimesh.creation.box(extents=[0.06, 0.03, 0.04])
    T_rest = make_T(np.eye(3), [0, 0, 0.02])
    g = grasp_from_mesh(box, T_rest)
    assert g.width_m == pytest.approx(0.03, abs=1e-9)
    T_rest_tcp = T_rest @ g.T_obj_grasp
    np.testing.assert_allclose(T_rest_tcp[:3, 2], [0, 0, -1], atol=1e-9)  # fingers point down
    assert abs(T_rest_tcp[1, 1]) == pytest.approx(1.0)  # closing along the 30 mm side (y)
    np.testing.assert_allclose(T_rest_tcp[:3, 3], [0, 0, 0.02], atol=1e-9)  # 2 cm below the 4 cm top
    T_grasp, T_pre = _tool_goals(make_T(exp_so3([0, 0.2, 0]), [0.5, 0, 0.02]), g, np.eye(4))  # a tilted estimate
    np.testing.assert_allclose(T_grasp[:3, 2], [0, 0, -1], atol=1e-9)  # ... still grasped straight from above
    np.testing.assert_allclose(T_pre[:3, 3], T_grasp[:3, 3] + [0, 0, 0.10], atol=1e-9)
    assert not g.yaw_free
    with pytest.raises(InputError, match="too wide"):
        grasp_from_mesh(trimesh.creation.box(extents=[0.1, 0.09, 0.04]), T_rest)


def test_a_round_grasp_keeps_the_gripper_yaw():
    import trimesh

    from tmpl.sim.servo import _goal

    g = grasp_from_mesh(trimesh.creation.cylinder(radius=0.02, height=0.05, sections=64), make_T(np.eye(3), [0, 0, 0.025]))
    assert g.yaw_free and g.width_m == pytest.approx(0.04, abs=1e-3)
    T_goal = make_T(exp_so3([np.pi, 0, 0]) @ exp_so3([0, 0, 0.7]), [0.5, 0.1, 0.02])  # fingers down, some yaw
    T_now = make_T(exp_so3([np.pi, 0, 0]) @ exp_so3([0, 0, -0.4]), [0.3, 0.0, 0.3])
    out = _goal(T_goal, T_now, True)
    np.testing.assert_allclose(out[:3, 3], T_goal[:3, 3])
    np.testing.assert_allclose(out[:3, :3], T_now[:3, :3], atol=1e-12)  # the goal's axis is T_now's: only yaw differed
    flipped = _goal(T_goal, T_now, False)
    assert np.rad2deg(np.arccos((np.trace(flipped[:3, :3].T @ T_goal[:3, :3]) - 1) / 2)) in (pytest.approx(0, abs=1e-6),
                                                                                            pytest.approx(180, abs=1e-6))


def test_table_prior_puts_detections_on_the_table_and_refuses_tilted_and_far_ones():
    T_rest = make_T(exp_so3([np.pi / 2, 0, 0]), [0, 0, 0.01])  # the object's +y points up at rest
    prior = TablePrior(T_rest, (0.5, 0.0), 0.15)
    T_base_cam = make_T(np.eye(3), [0.2, -0.3, 0.6])  # only its position matters
    true = make_T(exp_so3([0, 0, 1.0]), [0.55, 0.05, 0.0]) @ T_rest
    np.testing.assert_allclose(prior(T_base_cam, true), true, atol=1e-12)
    ray = true[:3, 3] - T_base_cam[:3, 3]
    far = make_T(exp_so3([0.1, -0.05, 0.0]), np.zeros(3)) @ true  # 6 degrees of tilt ...
    far[:3, 3] = T_base_cam[:3, 3] + 1.2 * ray  # ... and 20 % too deep along the ray
    np.testing.assert_allclose(prior(T_base_cam, far)[:3, 3], true[:3, 3], atol=1e-12)  # back on the table
    assert np.rad2deg(np.arccos((np.trace(prior(T_base_cam, far)[:3, :3].T @ true[:3, :3]) - 1) / 2)) < 1.0
    deep = true.copy()
    deep[:3, 3] = T_base_cam[:3, 3] + 1.6 * ray
    assert prior(T_base_cam, deep) is None  # a slide of 1/1.6 is too far
    assert prior(T_base_cam, make_T(np.eye(3), [0.25, 0, 0]) @ true) is None  # off the work area
    assert prior(T_base_cam, true @ make_T(exp_so3([0.0, 2.0, 0.0]), np.zeros(3))) is not None  # about its up axis: a yaw
    assert prior(T_base_cam, true @ make_T(exp_so3([0.0, 0.0, 0.6]), np.zeros(3))) is None  # tilted 34 degrees


def test_unknown_fault_is_one_line():
    with pytest.raises(InputError, match="--fault"):
        ServoConfig(fault="earthquake")


# --- the pybullet cell -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cell():
    pytest.importorskip("pybullet", reason="the servo cell needs pybullet (pip install 'tmpl[sim]')")
    from tmpl.sim.arm import PandaCell

    with PandaCell() as c:
        yield c


def test_projection_round_trip_and_a_rendered_point_lands_where_the_camera_projects_it(cell):
    from tmpl.sim.arm import camera_from_projection, projection_matrix

    for name, cam in cell.cameras.items():
        back = camera_from_projection(projection_matrix(cam), cam.width, cam.height)
        np.testing.assert_allclose([back.fx, back.fy, back.cx, back.cy], [cam.fx, cam.fy, cam.cx, cam.cy], atol=1e-9)
    pb = cell.pb
    light, cell.light = cell.light, dict(cell.light, lightAmbientCoeff=1.0, lightDiffuseCoeff=0.0, lightSpecularCoeff=0.0)
    for p_base in ([0.55, 0.05, 0.03], [0.42, -0.08, 0.06]):
        vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=0.012, rgbaColor=[1, 0, 0, 1], physicsClientId=cell.cid)
        body = pb.createMultiBody(0, -1, vis, p_base, physicsClientId=cell.cid)
        try:
            for name in ("stand", "torso"):
                img = cell.render(name).astype(int)
                red = img[..., 0] - np.maximum(img[..., 1], img[..., 2]) > 60
                assert red.sum() >= 50, name
                ys, xs = np.nonzero(red)
                p_cam = (invert_T(cell.T_base_cam(name)) @ np.append(p_base, 1.0))[:3]
                u, v = cell.cameras[name].project(p_cam[None])[0]
                assert abs(xs.mean() - u) < 0.25 and abs(ys.mean() - v) < 0.25, (name, xs.mean(), ys.mean(), u, v)
        finally:
            pb.removeBody(body, physicsClientId=cell.cid)
    cell.light = light  # unlit above: shading would pull the centroid of the red pixels to the lit side


def test_jacobian_predicts_the_gripper_motion(cell):
    cell.reset_arm()
    J = cell.jacobian()
    T0 = cell.T_base_gripper()
    qdot = np.array([0.1, -0.1, 0.05, 0.1, -0.2, 0.1, 0.3])
    q0 = cell.joints()
    h = 1e-4
    for j, a in enumerate(q0 + h * qdot):
        cell.pb.resetJointState(cell.arm, j, a, physicsClientId=cell.cid)
    T1 = cell.T_base_gripper()
    v = (T1[:3, 3] - T0[:3, 3]) / h
    w = log_so3(T1[:3, :3] @ T0[:3, :3].T) / h
    np.testing.assert_allclose(np.concatenate([v, w]), J @ qdot, atol=2e-3)
    cell.reset_arm()


def test_grasp_holds_the_bracket_through_lift_and_hold(cell):
    """With the true pose, descend, close, lift 10 cm, hold 1 s: the bracket stays up (physics:
    finger friction and force)."""
    from pathlib import Path

    from tmpl.cad import load_part
    from tmpl.sim.servo import TrialResult, _T_GRIPPER_TCP, _move_tcp, _pick, _stable, _tool_goals

    path = Path(__file__).resolve().parent.parent / "cad" / "bracket.stl"
    part = load_part(path)
    T_rest = _stable(part.mesh)
    grasp = grasp_from_mesh(part.mesh, T_rest)
    cell.reset_arm()
    cell.add_mesh("part", path, make_T(exp_so3([0, 0, 0.7]), [0.52, 0.03, 0.002]) @ T_rest)
    try:
        cell.step(0.5)
        T0 = cell.pose("part")
        cfg = ServoConfig()
        pre = _tool_goals(T0, grasp, cell.T_base_gripper() @ _T_GRIPPER_TCP)[1]
        assert _move_tcp(cell, pre, cfg, 6.0)
        res = TrialResult(False, None, 0.0, 0.0, 0.0, np.zeros((0, 5)))
        _pick(cell, T0, grasp, cfg, np.eye(4), res, T0, False)
        assert res.success, res.cause
    finally:
        cell.remove("part")
        cell.reset_arm()


@pytest.fixture(scope="module")
def hand_db(part_stl, tmp_path_factory):
    from tmpl.sim.arm import HAND_CAMERA
    from tmpl.train import TrainConfig, train

    cfg = TrainConfig(level=1, distances=(0.3, 0.45), inplane_step_deg=20.0, inplane_range_deg=20.0, camera=HAND_CAMERA)
    return train(part_stl, cfg, tmp_path_factory.mktemp("servo") / "block.h5", workers=1).path


def test_one_trial_of_a_few_control_steps(cell, part_stl, hand_db):
    from tmpl.cad import load_part
    from tmpl.detect import Detector
    from tmpl.sim.servo import _stable, run_trial

    part = load_part(part_stl)
    grasp = grasp_from_mesh(part.mesh, _stable(part.mesh))
    res = run_trial(cell, Detector([hand_db]), grasp, part, part_stl, ServoConfig(), np.random.default_rng(3),
                    max_steps=3)
    assert res.history.shape == (3, 5)
    np.testing.assert_allclose(res.history[:, 0], [0.0, 0.1, 0.2])
    assert np.all(np.isfinite(res.history[:, 3:]))
    assert 0.05 < res.history[0, 3] < 1.0  # the true pre-grasp error at the start: the arm starts away
    T = cell.pose("part")
    assert abs(T[2, 3] - _stable(part.mesh)[2, 3]) < 0.01  # the part rests on the table


# --- without pybullet ------------------------------------------------------------------------------------
def test_tmpl_works_without_pybullet_and_servo_says_what_to_install(tmp_path, part_stl):
    code = ("import sys; sys.modules['pybullet'] = None; sys.modules['pybullet_data'] = None\n"
            "from tmpl.cli import main; sys.argv = ['tmpl'] + sys.argv[1:]; main()")
    res = subprocess.run([sys.executable, "-c", code, "servo", str(part_stl), "--db", str(tmp_path / "x.h5"),
                          "-o", str(tmp_path / "out")], capture_output=True, text=True)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == ["tmpl: error: servo needs pybullet: pip install 'tmpl[sim]' "
                                               "(or: pip install pybullet)"]
    assert not (tmp_path / "out").exists()
    ws = {"format": 1, "cameras": {"torso": {"mount": "fixed", "T_base_cam": np.eye(4).tolist(),
                                             "sigma_t": [0.01] * 3, "sigma_v": [0.01] * 3}},
          "process": {"hand": {"sigma_t": [0.001] * 3, "sigma_v": [0.001] * 3},
                      "base": {"sigma_t": [0.001] * 3, "sigma_v": [0.001] * 3}}}
    (tmp_path / "ws.json").write_text(json.dumps(ws))
    step = {"k": 0, "stamp": 0.0, "detections": [{"camera": "torso", "object": "p", "score": 90.0,
                                                  "R_cam_obj": np.eye(3).tolist(), "t_cam_obj": [0, 0, 0.5]}]}
    (tmp_path / "m.jsonl").write_text(json.dumps(step) + "\n")
    res = subprocess.run([sys.executable, "-c", code, "fuse", str(tmp_path / "m.jsonl"), "--workspace",
                          str(tmp_path / "ws.json"), "-o", str(tmp_path / "e.jsonl")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "e.jsonl").read_text().splitlines()[0])["fused"] is not None


def test_servo_command_refuses_bad_options_in_one_line(tmp_path, part_stl):
    from typer.testing import CliRunner

    from tmpl.cli import app

    for args, msg in ((["--fault", "earthquake"], "--fault: expected one of none, dark-camera, push, fk-bias"),
                      (["--trials", "0"], "--trials"), (["--rate", "0.5"], "--rate")):
        res = CliRunner().invoke(app, ["servo", str(part_stl), "--db", str(tmp_path / "x.h5"), "-o", str(tmp_path / "o"), *args])
        assert res.exit_code == 2, res.output
        lines = res.stderr.strip().splitlines() if hasattr(res, "stderr") else res.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("tmpl: error: ") and msg in lines[0], lines
    assert not (tmp_path / "o").exists()


def test_first_estimate_waits_for_two_cameras_that_agree():
    """TrackParams.init_agree_m: the pair of candidates (any two cameras) nearest to each other in
    the base frame starts the estimators, a distractor seen by one camera does not."""
    from tmpl.estimation.types import Measurement
    from tmpl.pipeline import TrackParams, Tracker
    from tmpl.sim.cell3d import paper_workspace

    ws = paper_workspace()
    tr = Tracker.__new__(Tracker)
    tr.ws, tr.params = ws, TrackParams(init_agree_m=0.04)
    part = np.array([0.6, 0.0, 0.02])
    T_base_hand = make_T(exp_so3([np.pi, 0, 0]), [0.5, 0.0, 0.5])

    def seen(name, p_base, T_base_cam=None):
        T = ws.cameras[name].T_base_cam if T_base_cam is None else T_base_cam
        return Measurement(name, "p", 90.0, np.eye(3), invert_T(T)[:3, :3] @ p_base + invert_T(T)[:3, 3], 20.0)

    ms = {"left": [seen("left", part + [0.15, 0.05, 0.0]), seen("left", part + [0.008, 0, 0])],
          "torso": [seen("torso", part + [-0.01, 0.01, 0.0])],
          "hand": [seen("hand", part + [0.2, -0.1, 0], T_base_hand), seen("hand", part, T_base_hand)]}
    out = tr._agreeing(ms, T_base_hand)
    assert set(out) == {"left", "torso", "hand"}
    assert out["left"] is ms["left"][1] and out["hand"] is ms["hand"][1]
    alone = {"left": ms["left"][:1], "torso": ms["torso"]}  # the left camera sees only a distractor
    assert tr._agreeing(alone, T_base_hand) == {}
    tr.params = TrackParams(init_agree_m=0.01)
    assert tr._agreeing(ms, T_base_hand) == {"left": ms["left"][1], "hand": ms["hand"][1]}  # 8 mm apart
    # strong flags (corroborate_unverified): a hypothesis needs a strong member or three cameras,
    # and the one with more cameras wins over one with more strong members
    tr.params = TrackParams(init_agree_m=0.04)
    junk = part + [0.15, 0.05, 0.0]
    ms = {"left": [seen("left", junk), seen("left", part + [0.008, 0, 0])], "torso": [seen("torso", junk)],
          "hand": [seen("hand", part, T_base_hand)]}
    strong = {"left": [True, False], "torso": [False], "hand": [False]}
    assert tr._agreeing(ms, T_base_hand, strong) == {"left": ms["left"][0], "torso": ms["torso"][0]}
    ms["torso"].append(seen("torso", part + [-0.01, 0.01, 0.0]))
    strong["torso"].append(False)
    assert tr._agreeing(ms, T_base_hand, strong) == {"left": ms["left"][1], "torso": ms["torso"][1],
                                                     "hand": ms["hand"][0]}  # three weak ones
    assert tr._agreeing({"left": ms["left"][1:], "hand": ms["hand"]}, T_base_hand,
                        {"left": [False], "hand": [False]}) == {}  # two weak ones


class _Part:
    """A planted detector's part: a database stub and a contour model (so that finds can fail verification)."""

    def __init__(self):
        from tmpl.sim.arm import HAND_CAMERA

        self.db = type("DB", (), {"name": "p", "model_centre": np.zeros(3), "diameter": 0.05, "camera": HAND_CAMERA})()
        self.contour = object()


class _PlantedDetector:
    """Per call (the cameras in the workspace's order, one step after another), the planted finds:
    ``(p_base, verified[, share confirmed])`` each, best first; each find's pose refined, upright, at p_base."""

    def __init__(self, poses, plan):
        from tmpl.detect import DetectParams

        self.parts, self.params, self.poses, self.plan, self.params_seen = [_Part()], DetectParams(), poses, plan, []

    def detect(self, image, camera, top_k=10, threshold=None, params=None):
        from tmpl.detect import Detection

        self.params_seen.append(params)
        name, finds = self.plan.pop(0)
        T_cam_base = invert_T(self.poses[name]())
        out = []
        for p, ok, *share in finds:
            R, t = T_cam_base[:3, :3], T_cam_base[:3, :3] @ p + T_cam_base[:3, 3]
            out.append(Detection("p", 0, 90.0, np.array([0, 0, 10, 10.0]), R, t, np.zeros(2), 20.0,
                                 R_cam_obj_refined=R, t_cam_obj_refined=t, verified=ok,
                                 verification=share[0] if share else (0.9 if ok else 0.7)))
        return out[:top_k]


def test_an_unverified_find_counts_only_where_another_camera_corroborates_it():
    """TrackParams.corroborate_unverified: finds that failed verification (weak, with at least
    weak_min_confirmed of their contour confirmed; others are dropped) come from the detector
    (keep_unverified); two weak finds that agree do not start the estimators, nor does one camera's
    verified find alone; a verified find and another camera's weak one that agree do.
    Then a fixed camera's weak find is not fed under its own estimator's gate, and the hand
    camera's weak find goes in where estimator I's pose gates it in."""
    from tmpl.pipeline import TrackParams, Tracker
    from tmpl.sim.arm import HAND_CAMERA
    from tmpl.sim.cell import camera_looking_at, isotropic_workspace

    part = np.array([0.55, 0.0, 0.02])
    junk = part + [0.15, 0.05, 0.0]   # a distractor that looks like the part
    T_a = camera_looking_at(part + [0.0, -0.5, 0.5], part)
    T_b = camera_looking_at(part + [-0.6, 0.1, 0.4], part)
    T_hand = camera_looking_at(part + [0.0, 0.05, 0.45], part)
    ws = isotropic_workspace({"a": T_a, "b": T_b, "hand": None}, 0.005, 0.02, 1e-4, 1e-4, HAND_CAMERA.to_dict())
    poses = {"a": lambda: T_a, "b": lambda: T_b, "hand": lambda: T_hand}
    plan = [("a", [(junk, True), (part, False)]), ("b", [(part, False)]), ("hand", []),   # weak + weak: wait
            ("a", [(junk, True)]), ("b", []), ("hand", []),                                # one camera alone: wait
            ("a", [(part, True), (junk, True)]), ("b", [(junk, False, 0.3), (part + [0.01, 0, 0], False)]),
            ("hand", []),                                  # agree: start (b's junk confirms too little to count)
            ("a", [(part, False)]), ("b", []), ("hand", [(part, False)])]   # own gate: strong only; hand: prior's
    det = _PlantedDetector(poses, [list(x) for x in plan])
    tr = Tracker(det, ws, TrackParams(init_agree_m=0.04, corroborate_unverified=True, region_max_fraction=0.0))
    img = np.zeros((240, 320, 3), np.uint8)
    frames = {"a": img, "b": img, "hand": img}
    fed = []
    for k in range(4):
        out = tr.step(frames, T_hand, 0.1 * k)
        fed.append({m.camera: _base_point(ws, T_hand, m) for m in out.step.detections})
    assert fed[0] == {} and fed[1] == {}
    assert set(fed[2]) == {"a", "b"}
    np.testing.assert_allclose(fed[2]["a"], part, atol=1e-9)   # the verified true find, not the distractor
    assert set(fed[3]) == {"hand"}
    np.testing.assert_allclose(tr.base.filter.estimate().t, part, atol=0.01)
    assert all(p is not None and p.keep_unverified for p in det.params_seen)
    # without it, the detector's own (verified) finds only, as before
    det = _PlantedDetector(poses, [])
    assert Tracker(det, ws, TrackParams(init_agree_m=0.04))._full_params is None


def _base_point(ws, T_base_hand, m):
    """A measurement's position in the base frame."""
    T = T_base_hand if m.camera == ws.hand else ws.cameras[m.camera].T_base_cam
    return T[:3, :3] @ m.t_cam_obj + T[:3, 3]


def test_servo_keeps_the_settings_its_trials_were_run_with():
    """``tmpl servo``'s detector has no polish and its tracker neither the joint measurement nor
    tracking by refinement (each chosen on tmpl track's pyrender cells, each now a default that
    reached the servo through its dataclass: with them TinyRenderer's bracket seed 29 was not
    detected); everything else is the defaults."""
    from dataclasses import replace

    from tmpl.detect import DetectParams
    from tmpl.pipeline import TrackParams
    from tmpl.sim.servo import servo_detect_params, servo_track_params

    assert servo_detect_params() == replace(DetectParams(), polish_px=0)
    cfg = ServoConfig()
    assert servo_track_params(cfg) == replace(TrackParams(), init_agree_m=cfg.init_agree_m,
                                              corroborate_unverified=cfg.corroborate_unverified,
                                              joint=False, follow=False)
