"""The fixed cameras' joint measurement (one T_base_obj refined against their images together):
its place in estimator I, its measurements JSONL lines (format 2) and `tmpl fuse` on them."""

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from tmpl.cli import app
from tmpl.estimation.estimators import BaseEstimator, EstimatorParams
from tmpl.estimation.run import run_estimation
from tmpl.estimation.types import JointMeasurement, Measurement, Step
from tmpl.formats import measurement_records, read_measurements, write_json_atomic, write_jsonl_atomic
from tmpl.frames import exp_so3, invert_T, rotation_angle
from tmpl.sim.cell import default_workspace, simulate_approach

from test_cli_fuse import refused


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _joint(T, rng, sigma_m=3e-4, sigma_rad=2e-3, cameras=("torso", "side")):
    """A joint measurement of the true pose `T` with drawn noise and its covariance."""
    R = exp_so3(rng.normal(0, sigma_rad, 3)) @ T[:3, :3]
    return JointMeasurement(tuple(cameras), "", R, T[:3, 3] + rng.normal(0, sigma_m, 3),
                            np.eye(3) * sigma_m ** 2, np.eye(3) * sigma_rad ** 2)


def _biased(ws, T, depth_m):
    """Each fixed camera's measurement of `T`, off by `depth_m` along its own line of sight (what
    a single view gets wrong: its depth), the same at every step."""
    out = []
    for n in ws.fixed:
        T_cam_obj = invert_T(ws.cameras[n].T_base_cam) @ T
        t = T_cam_obj[:3, 3] * (1 + depth_m / np.linalg.norm(T_cam_obj[:3, 3]))
        out.append(Measurement(n, "", 90.0, T_cam_obj[:3, :3], t, 20.0))
    return out


@pytest.fixture(scope="module")
def cell():
    ws = default_workspace()
    sim = simulate_approach(ws, 40, np.random.default_rng(5))
    return ws, sim


def test_joint_measurement_replaces_the_fixed_cameras_own_in_estimator_i(cell):
    """At a step with a joint measurement estimator I takes it in place of the fixed cameras'
    own (they stay in the step, not fed): the estimates equal those of the steps without the
    fixed cameras' measurements; the fused estimate's fixed source is the joint filter alone."""
    ws, sim = cell
    rng = np.random.default_rng(1)
    joint = [s if k == 0 else replace(s, joint=_joint(T, rng)) for k, (s, T) in enumerate(zip(sim.steps, sim.truth))]
    alone = [s if k == 0 else replace(s, detections=[d for d in s.detections if d.camera == ws.hand])
             for k, s in enumerate(joint)]
    a, base, _ = run_estimation(joint, ws)
    b, _, _ = run_estimation(alone, ws)
    for ea, eb in zip(a, b):
        assert np.array_equal(ea.base.t, eb.base.t) and np.array_equal(ea.fused.q, eb.fused.q)
    plain, _, _ = run_estimation(sim.steps, ws)
    assert not np.allclose(a[-1].base.t, plain[-1].base.t, atol=1e-7)
    assert len(base.camera_estimates()) == 1 and base.joint[0] == ("torso", "side")


def test_joint_filter_goes_stale_and_the_cameras_own_come_back(cell):
    """joint_stale_after steps without a joint measurement accepted: the cameras it covered are
    the fusion's sources again (their own filters, fed at the steps without one)."""
    ws, sim = cell
    rng = np.random.default_rng(2)
    est = BaseEstimator(ws, replace(EstimatorParams(), joint_stale_after=3))
    for k, (s, T) in enumerate(zip(sim.steps[:12], sim.truth)):
        est.step(replace(s, joint=_joint(T, rng)) if k < 6 else s)
        n = len(est.camera_estimates())
        assert n == (1 if k < 6 + 3 else 2), (k, n)


def test_joint_measurement_beats_cameras_off_along_their_lines_of_sight(cell):
    """Both fixed cameras 15 mm off along their own lines of sight at every step (a persistent
    error no fusion of their poses removes): fed a joint measurement (unbiased, 0.3 mm), estimate
    I and the fused estimate are within 1 mm; fed the cameras' own, several mm off."""
    ws, sim = cell
    rng = np.random.default_rng(3)
    own, joint = [], []
    for s, T in zip(sim.steps, sim.truth):
        dets = _biased(ws, T, 0.015)
        own.append(Step(s.k, s.stamp, s.T_base_hand, dets))
        joint.append(Step(s.k, s.stamp, s.T_base_hand, dets, joint=_joint(T, rng)))
    T = sim.truth[-1]
    e_own, _, _ = run_estimation(own, ws)
    e_joint, _, _ = run_estimation(joint, ws)
    assert np.linalg.norm(e_own[-1].base.t - T[:3, 3]) > 0.005
    for e in (e_joint[-1].base, e_joint[-1].fused):
        assert np.linalg.norm(e.t - T[:3, 3]) < 0.001
        assert rotation_angle(e.T[:3, :3], T[:3, :3]) < np.radians(0.5)


def test_measurements_jsonl_format_2_round_trip_and_fuse(cell, tmp_path):
    """A joint measurement is written as "joint" on a line marked "format": 2 (lines without one
    stay as before), read back to the same numbers, and `tmpl fuse` runs on it as estimation does."""
    ws, sim = cell
    rng = np.random.default_rng(4)
    steps = [replace(s, joint=_joint(T, rng)) if k % 2 else s for k, (s, T) in enumerate(zip(sim.steps, sim.truth))]
    recs = measurement_records(steps)
    assert all(("format" in r) == (k % 2 == 1) for k, r in enumerate(recs))
    assert all(r["format"] == 2 and set(r["joint"]) == {"cameras", "object", "R_base_obj", "t_base_obj", "P_t", "P_v"}
               for r in recs[1::2])
    write_jsonl_atomic(recs, tmp_path / "m.jsonl")
    back = read_measurements(tmp_path / "m.jsonl", ws.cameras)
    for s, r in zip(steps, back):
        assert (s.joint is None) == (r.joint is None)
        if s.joint is not None:
            for key in ("R_base_obj", "t_base_obj", "P_t", "P_v"):
                assert np.array_equal(getattr(s.joint, key), getattr(r.joint, key))
            assert r.joint.cameras == s.joint.cameras
    write_json_atomic(ws.to_dict(), tmp_path / "ws.json")
    res = invoke("fuse", tmp_path / "m.jsonl", "--workspace", tmp_path / "ws.json", "-o", tmp_path / "e.jsonl")
    assert res.exit_code == 0, res.output
    mine, _, _ = run_estimation(back, ws)
    last = json.loads((tmp_path / "e.jsonl").read_text().splitlines()[-1])
    assert np.allclose(last["base"]["t"], mine[-1].base.t, rtol=0, atol=1e-12)


def test_bad_joint_lines_are_refused_in_one_line(cell, tmp_path):
    ws, sim = cell
    rng = np.random.default_rng(6)
    recs = measurement_records([replace(s, joint=_joint(T, rng)) for s, T in zip(sim.steps[:4], sim.truth)])
    write_json_atomic(ws.to_dict(), tmp_path / "ws.json")

    def fuse(mutate, name):
        rs = json.loads(json.dumps(recs))
        mutate(rs[2])
        p = tmp_path / f"{name}.jsonl"
        p.write_text("".join(json.dumps(r) + "\n" for r in rs))
        return invoke("fuse", p, "--workspace", tmp_path / "ws.json", "-o", tmp_path / "never.jsonl")

    refused(fuse(lambda r: r.pop("format"), "noformat"), "noformat.jsonl:3", "'joint' needs", "format")
    refused(fuse(lambda r: r.update(format=3), "newer"), "newer.jsonl:3", "format 3 is newer")
    refused(fuse(lambda r: r["joint"].update(cameras=["torso", "ceiling"]), "cam"), "cam.jsonl:3",
            "unknown camera 'ceiling'")
    refused(fuse(lambda r: r["joint"].update(P_t=[[1e-6, 0, 0], [0, -1e-6, 0], [0, 0, 1e-6]]), "cov"), "cov.jsonl:3",
            "P_t", "positive definite")
    refused(fuse(lambda r: r["joint"].pop("R_base_obj"), "miss"), "miss.jsonl:3", "missing 'R_base_obj'")
    assert not (tmp_path / "never.jsonl").exists()


def test_per_camera_weights_keep_the_joint_pose_near_the_unbiased_view(tmp_path):
    """Two views of the fixture block: A exactly from a trained view, B from between trained
    viewpoints of a part 4 % larger than the trained one (its silhouette fits no training view:
    alone it errs 12 mm in depth).  Stacked under one robust scale the joint pose follows B's
    misfit (1.0 degree, 1.4 mm); each camera weighed by its own contour samplings' scatter
    (``per_camera``: A's view repeated in the stack) it errs less than half that (0.43 degrees,
    0.1 mm; A alone 0.23, 0.2 mm)."""
    import math

    from conftest import make_fixture_part
    from tmpl.camera import DEFAULT_CAMERA
    from tmpl.frames import make_T
    from tmpl.pipeline.joint import joint_refine
    from tmpl.refine import CameraView, ContourModel
    from tmpl.render import Renderer
    from tmpl.sim.scenes import between_pose, clutter, plant
    from tmpl.train import TrainConfig, train

    mesh = make_fixture_part()
    mesh.export(tmp_path / "block.stl")
    db = train(tmp_path / "block.stl", TrainConfig(level=2, distances=(0.30,), inplane_step_deg=10.0,
                                                   inplane_range_deg=20.0), workers=1).db
    model = ContourModel.from_db(db)
    rng = np.random.default_rng(0)
    T_base_obj = make_T(exp_so3([0.4, -0.3, 0.2]), [0.1, -0.05, 0.02])
    k = int(rng.integers(len(db.R_cam_obj)))
    poses = (make_T(db.R_cam_obj[k], db.t_cam_obj[k]), between_pose(db, rng, off_axis=0.05))
    views = []
    for T_cam_obj, scale in zip(poses, (0.001, 0.00104)):
        m = mesh.copy()
        m.apply_scale(scale)
        img, _ = plant(Renderer(m), T_cam_obj, DEFAULT_CAMERA, clutter(rng), rng, noise=3.0)
        views.append(CameraView.from_image(img, DEFAULT_CAMERA, T_cam_obj @ invert_T(T_base_obj)))

    def errors(per_camera):
        T = joint_refine(model, views, T_base_obj, samplings=5, per_camera=per_camera)[0]
        return (math.degrees(rotation_angle(T[:3, :3], T_base_obj[:3, :3])),
                1000 * float(np.linalg.norm(T[:3, 3] - T_base_obj[:3, 3])))

    stacked, weighed = errors(False), errors(True)
    assert stacked[0] > 0.6, stacked  # the biased view pulls the stack
    assert weighed[0] < 0.5 * stacked[0] and weighed[1] <= stacked[1], (weighed, stacked)

    # `pool_scatter` (TrackParams.joint_weight_steps) decides the weights: a pool that reports
    # both cameras alike (a history in which B's view fitted as well as A's) discounts B no
    # longer, and the pose is the stacked one; one that passes this call's scatters through
    # changes nothing.
    seen = []

    def alike(var):
        seen.append(np.array(var))
        return np.full(len(var), float(np.max(var)))

    weighed_T = joint_refine(model, views, T_base_obj, samplings=5, per_camera=True)[0]
    stacked_T = joint_refine(model, views, T_base_obj, samplings=5, per_camera=False)[0]
    np.testing.assert_allclose(joint_refine(model, views, T_base_obj, samplings=5, per_camera=True,
                                            pool_scatter=alike)[0], stacked_T, atol=1e-9)
    assert len(seen) == 1 and seen[0].shape == (2,) and seen[0][1] > seen[0][0]  # B scatters more
    np.testing.assert_allclose(joint_refine(model, views, T_base_obj, samplings=5, per_camera=True,
                                            pool_scatter=lambda v: v)[0], weighed_T, atol=1e-12)

    # The inflation scales the whole covariance, the samplings' scatter included.
    (_, P_t1, P_v1), (_, P_t2, P_v2) = (joint_refine(model, views, T_base_obj, samplings=5, inflation=f)
                                        for f in (1.0, 2.0))
    np.testing.assert_allclose(P_t2, 4 * P_t1, rtol=1e-6)
    np.testing.assert_allclose(P_v2, 4 * P_v1, rtol=1e-6)
