"""Estimation stage: cross-implementation, reduction, recovery and consistency tests."""

import numpy as np
import pytest
from scipy.stats import chi2

from tmpl.estimation.estimators import BaseEstimator, EstimatorParams, HandEstimator
from tmpl.estimation.fusion import fuse, to_base
from tmpl.estimation.kalman import KalmanFilter
from tmpl.estimation.quat_ukf import QuatUKF, intrinsic_mean, left_error, sigma_points
from tmpl.estimation.run import run_estimation
from tmpl.estimation.types import Measurement, PoseEstimate, Step
from tmpl.frames import (exp_so3, invert_T, log_so3, make_T, quat_from_matrix, quat_from_rotvec, quat_mul,
                         quat_to_matrix, quat_to_rotvec)
from tmpl.sim.cell import default_workspace, simulate_approach


def random_spd(rng, n, scale):
    A = rng.normal(size=(n, n)) * scale
    return A @ A.T + np.eye(n) * scale ** 2 * 0.1


def test_position_kf_equals_filterpy(rng):
    from filterpy.kalman import KalmanFilter as FPKalman

    x0, P0 = rng.normal(size=3), random_spd(rng, 3, 0.1)
    ours = KalmanFilter(x0, P0)
    ref = FPKalman(dim_x=3, dim_z=6)
    ref.x, ref.P = x0.copy(), P0.copy()
    for _ in range(50):
        F = exp_so3(rng.normal(size=3) * 0.2)
        u = rng.normal(size=3) * 0.05
        Q = random_spd(rng, 3, 0.01)
        ours.predict(F, u, Q)
        ref.predict(u=u, B=np.eye(3), F=F, Q=Q)
        H = np.tile(np.eye(3), (2, 1))
        R = np.zeros((6, 6))
        R[:3, :3], R[3:, 3:] = random_spd(rng, 3, 0.02), random_spd(rng, 3, 0.03)
        z = H @ ours.x + rng.normal(size=6) * 0.02
        ours.update(z, H, R)
        ref.update(z, R=R, H=H)
        np.testing.assert_allclose(ours.x, ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours.P, ref.P, rtol=0, atol=1e-9)


def test_sigma_points_recover_mean_and_covariance(rng):
    q = quat_from_rotvec(rng.normal(size=3))
    P = random_spd(rng, 3, 0.2)
    Qs, W = sigma_points(q, P, kappa=1.0)
    assert W.sum() == pytest.approx(1.0)
    mean, E = intrinsic_mean(Qs, W, q0=Qs[3])
    assert np.allclose(mean, q, atol=1e-12) or np.allclose(mean, -q, atol=1e-12)
    np.testing.assert_allclose((E * W[:, None]).T @ E, P, atol=1e-12)


def test_intrinsic_mean_is_the_karcher_mean(rng):
    centre = quat_from_rotvec([2.0, -1.0, 0.5])
    qs = quat_mul(quat_from_rotvec(rng.normal(size=(40, 3)) * 0.3), centre)
    W = np.full(40, 1 / 40)
    mean, E = intrinsic_mean(qs, W, tol=1e-14, max_iter=50)
    np.testing.assert_allclose(W @ E, 0.0, atol=1e-12)  # the defining property
    # A capped iteration still returns a unit quaternion closer to the answer than the start.
    rough, _ = intrinsic_mean(qs, W, max_iter=1)
    assert np.linalg.norm(left_error(rough[None], mean)) < np.linalg.norm(left_error(qs[:1], mean))


def test_quaternion_ukf_reduces_to_linear_kf_for_small_angles(rng):
    v0 = rng.normal(size=3) * 1e-4
    P0 = random_spd(rng, 3, 1e-4)
    ukf = QuatUKF(quat_from_rotvec(v0), P0)
    kf = KalmanFilter(v0, P0)
    Q = random_spd(rng, 3, 3e-5)
    ukf.predict(None, Q)
    kf.predict(Q=Q)
    zs = rng.normal(size=(2, 3)) * 1e-4
    Rs = np.array([random_spd(rng, 3, 5e-5), random_spd(rng, 3, 8e-5)])
    ukf.update(quat_from_rotvec(zs), Rs)
    R = np.zeros((6, 6))
    R[:3, :3], R[3:, 3:] = Rs
    kf.update(zs.ravel(), np.tile(np.eye(3), (2, 1)), R)
    np.testing.assert_allclose(quat_to_rotvec(ukf.q), kf.x, atol=1e-8)
    np.testing.assert_allclose(ukf.P, kf.P, rtol=1e-6, atol=1e-16)


def test_ukf_prediction_with_known_rotation_is_exact(rng):
    """The sigma-point propagation through a known rotation equals the closed form the filter uses."""
    q, P = quat_from_rotvec(rng.normal(size=3)), random_spd(rng, 3, 0.1)
    R_u = exp_so3(rng.normal(size=3))
    Q = random_spd(rng, 3, 0.01)
    for unscented in (True, False):
        ukf = QuatUKF(q, P)
        ukf.predict(quat_from_matrix(R_u), Q, unscented=unscented)
        np.testing.assert_allclose(quat_to_matrix(ukf.q), R_u @ quat_to_matrix(q), atol=1e-12)
        np.testing.assert_allclose(ukf.P, R_u @ P @ R_u.T + Q, atol=1e-12)


def test_tiny_covariance_measurement_pulls_the_state_onto_it(rng):
    ukf = QuatUKF(quat_from_rotvec([0.3, 0.2, -0.1]), np.eye(3) * 0.2 ** 2)
    z = quat_from_rotvec([-0.2, 0.4, 0.3])
    ukf.update(z[None], np.eye(3)[None] * 1e-14)
    assert np.linalg.norm(left_error(ukf.q[None], z)) < 1e-6
    assert np.all(np.linalg.eigvalsh(ukf.P) < 1e-12)
    kf = KalmanFilter([1.0, 2.0, 3.0], np.eye(3))
    kf.update(np.array([0.1, 0.2, 0.3]), np.eye(3), np.eye(3) * 1e-14)
    np.testing.assert_allclose(kf.x, [0.1, 0.2, 0.3], atol=1e-9)


@pytest.mark.parametrize("angle", [np.pi - 1e-3, np.pi, np.pi - 0.05])
def test_orientation_estimation_across_pi(rng, angle):
    axis = np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
    R_true = exp_so3(angle * axis)
    ukf = QuatUKF(quat_from_matrix(exp_so3(0.02 * rng.normal(size=3)) @ R_true), np.eye(3) * 0.05 ** 2)
    sigma = 0.01
    for _ in range(200):
        ukf.predict(None, np.eye(3) * 1e-8)
        z = quat_from_matrix(exp_so3(rng.normal(size=3) * sigma) @ R_true)  # either side of pi
        ukf.update(z[None], np.eye(3)[None] * sigma ** 2)
    err = np.linalg.norm(log_so3(quat_to_matrix(ukf.q) @ R_true.T))
    assert err < 4 * sigma / np.sqrt(200) + 1e-3
    # Fusing two estimates that sit on either side of pi stays between them, not at the identity.
    a = PoseEstimate(np.zeros(3), quat_from_matrix(exp_so3([0, 0, 0.01]) @ R_true), np.eye(3), np.eye(3) * 1e-4)
    b = PoseEstimate(np.zeros(3), quat_from_matrix(exp_so3([0, 0, -0.01]) @ R_true), np.eye(3), np.eye(3) * 1e-4)
    f = fuse(a, b)
    assert np.linalg.norm(log_so3(quat_to_matrix(f.q) @ R_true.T)) < 1e-6


def test_fusion_weights_by_inverse_covariance():
    a = PoseEstimate(np.array([0.0, 0, 0]), np.array([1.0, 0, 0, 0]), np.eye(3) * 1.0, np.eye(3) * 1.0)
    b = PoseEstimate(np.array([3.0, 0, 0]), quat_from_rotvec([0.3, 0, 0]), np.eye(3) * 2.0, np.eye(3) * 2.0)
    f = fuse(a, b)
    np.testing.assert_allclose(f.t, [1.0, 0, 0])  # (1/1 * 0 + 1/2 * 3) / (1 + 1/2)
    np.testing.assert_allclose(f.P_t, np.eye(3) * 2 / 3)
    np.testing.assert_allclose(quat_to_rotvec(f.q), [0.1, 0, 0], atol=1e-12)
    assert fuse(a, None) is a and fuse(None, b) is b


def test_fusion_equals_the_information_form_for_full_covariances(rng):
    """fuse() computes K = P_a (P_a + P_b)^-1; the paper's eq. 33-34 use inverses: same numbers."""
    for _ in range(20):
        a = PoseEstimate(rng.normal(size=3), quat_from_rotvec(rng.normal(size=3)), random_spd(rng, 3, 0.01),
                         random_spd(rng, 3, 0.01))
        d = rng.normal(size=3) * 0.1
        b = PoseEstimate(rng.normal(size=3), quat_mul(quat_from_rotvec(d), a.q), random_spd(rng, 3, 0.01),
                         random_spd(rng, 3, 0.01))
        f = fuse(a, b)
        inv = np.linalg.inv
        P_t = inv(inv(a.P_t) + inv(b.P_t))
        P_v = inv(inv(a.P_v) + inv(b.P_v))
        np.testing.assert_allclose(f.P_t, P_t, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(f.t, P_t @ (inv(a.P_t) @ a.t + inv(b.P_t) @ b.t), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(f.P_v, P_v, rtol=1e-9, atol=1e-15)
        expected = quat_mul(quat_from_rotvec(P_v @ inv(b.P_v) @ d), a.q)
        np.testing.assert_allclose(f.q, expected * np.sign(expected[0]), atol=1e-12)


def test_block_helpers_equal_numpy():
    from scipy.linalg import block_diag

    from tmpl.estimation.kalman import block_diag3, tile3

    A = np.arange(9.0).reshape(3, 3)
    Bs = [np.eye(3) * (j + 1) for j in range(3)]
    np.testing.assert_array_equal(tile3(A, 2, 3), np.tile(A, (2, 3)))
    np.testing.assert_array_equal(block_diag3(Bs), block_diag(*Bs))
    np.testing.assert_array_equal(block_diag3(Bs, fill=A), np.tile(A, (3, 3)) + block_diag(*Bs))


def test_hand_estimate_maps_into_base(rng):
    T_base_hand = make_T(exp_so3(rng.normal(size=3)), rng.normal(size=3))
    e = PoseEstimate(rng.normal(size=3), quat_from_rotvec(rng.normal(size=3)), random_spd(rng, 3, 0.1),
                     random_spd(rng, 3, 0.1))
    b = to_base(e, T_base_hand)
    np.testing.assert_allclose(b.T, T_base_hand @ e.T, atol=1e-12)
    R = T_base_hand[:3, :3]
    np.testing.assert_allclose(b.P_v, R @ e.P_v @ R.T)


def _nees(est, T_true):
    et = est.t - T_true[:3, 3]
    ev = log_so3(T_true[:3, :3] @ quat_to_matrix(est.q).T)  # R_true = exp(ev) R_est
    return et @ np.linalg.solve(est.P_t, et), ev @ np.linalg.solve(est.P_v, ev)


def test_monte_carlo_nees_within_95_percent_bounds():
    """30 runs of the simulated approach (hand 1.0 m -> 0.3 m, two fixed cameras ~1.2 m away,
    0.01 m / 0.01 rad at 1 m, the part random-walking by the process noise so that both filters'
    models hold): the run-averaged NEES of position and orientation, for each estimator, lies inside
    the two-sided 95% chi-square bounds (3N dof) at most steps (95% expected)."""
    ws = default_workspace()
    runs, n_steps = 30, 80
    nees = np.zeros((2, 2, runs, n_steps))  # estimator, (t, v), run, step
    for r in range(runs):
        sim = simulate_approach(ws, n_steps, np.random.default_rng(100 + r), random_walk=True)
        base, hand = BaseEstimator(ws), HandEstimator(ws)
        for k, (s, T) in enumerate(zip(sim.steps, sim.truth)):
            nees[0, :, r, k] = _nees(base.step(s), T)
            nees[1, :, r, k] = _nees(hand.step(s), invert_T(s.T_base_hand) @ T)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * runs) / runs
    avg = nees.mean(axis=2)[..., 5:]  # after the first steps
    inside = ((avg >= lo) & (avg <= hi)).mean(axis=-1)
    assert np.all(inside >= 0.85), inside
    # Steps of one run are correlated, so the time average gets the per-step bounds, not tighter ones.
    assert np.all((avg.mean(axis=-1) > lo) & (avg.mean(axis=-1) < hi)), avg.mean(axis=-1)


def test_fused_std_below_both_estimators():
    """White measurement noise (the stream's errors are new at every step, fixed cameras' too): the
    fusion, told so (``persistent_share`` 0: no error persists), is steadier than either estimate."""
    ws = default_workspace()
    sim = simulate_approach(ws, 200, np.random.default_rng(3))
    est, _, _ = run_estimation(sim.steps, ws, EstimatorParams(persistent_share=0.0))
    T = sim.truth[-1]
    half = est[100:]
    std = {}
    for key in ("base", "hand", "fused"):
        e = [getattr(x, key) for x in half]
        std[key] = np.array([x.t for x in e]).std(0), np.array([log_so3(quat_to_matrix(x.q) @ T[:3, :3].T) for x in e]).std(0)
    for i in range(2):
        assert np.all(std["fused"][i] < std["base"][i]) and np.all(std["fused"][i] < std["hand"][i]), std


def test_outlier_is_gated_and_a_lost_track_restarts():
    ws = default_workspace()
    sim = simulate_approach(ws, 60, np.random.default_rng(9))
    steps = sim.steps
    # A wrong template on the torso camera at step 30: turned by 90 degrees.
    d = next(d for d in steps[30].detections if d.camera == "torso")
    d.R_cam_obj = exp_so3([0, np.pi / 2, 0]) @ d.R_cam_obj
    base = BaseEstimator(ws)
    for s in steps[:31]:
        e = base.step(s)
    assert base.filter.n_rejected == 1
    assert np.linalg.norm(log_so3(quat_to_matrix(e.q) @ sim.truth[30][:3, :3].T)) < 0.02
    # The part is moved for good: after `reinit_after` rejected steps the filter restarts on it.
    moved = make_T(exp_so3([0, 0, 1.0]), [0.1, 0.1, 0]) @ sim.truth[0]
    for s in steps[31:]:
        for d in s.detections:
            if d.camera != "hand":
                T_c = invert_T(ws.cameras[d.camera].T_base_cam) @ moved
                d.R_cam_obj, d.t_cam_obj = T_c[:3, :3], T_c[:3, 3]
        e = base.step(s)
    assert np.linalg.norm(e.t - moved[:3, 3]) < 0.01


def random_steps(n, rng, ws):
    """Random arm poses, depths, noise, outliers (10%) and dropouts (30%)."""
    T_obj = make_T(exp_so3(rng.normal(size=3)), [0.6, 0, 0])
    steps = []
    for k in range(n):
        T_bh = make_T(exp_so3(rng.normal(size=3)), T_obj[:3, 3] + rng.normal(size=3) * 0.5)
        dets = []
        for name, spec in ws.cameras.items():
            if rng.random() < 0.3:
                continue
            T = invert_T(T_bh if spec.mount == "eye_in_hand" else spec.T_base_cam) @ T_obj
            R, t = T[:3, :3], T[:3, 3]
            if rng.random() < 0.1:
                R = exp_so3(rng.normal(size=3) * 2) @ R
                t = t + rng.normal(size=3) * 0.3
            t = t + rng.normal(size=3) * 0.01
            t[2] = abs(t[2]) + 0.05
            dets.append(Measurement(name, "p", float(rng.uniform(1, 100)), exp_so3(rng.normal(size=3) * 0.01) @ R, t))
        steps.append(Step(k, float(k), T_bh, dets))
    return steps


def _check_all(est):
    for e in est:
        for p in (e.base, e.hand, e.fused):
            if p is None:
                continue
            for M in (p.P_t, p.P_v):
                assert np.all(np.isfinite(M)) and np.allclose(M, M.T, atol=1e-15)
                assert np.linalg.eigvalsh(M).min() > 0
            assert np.all(np.isfinite(p.t)) and np.isclose(np.linalg.norm(p.q), 1.0) and p.q[0] >= 0


def test_random_steps_keep_covariances_spd_and_numbers_finite():
    ws = default_workspace()
    est, _, _ = run_estimation(random_steps(3000, np.random.default_rng(11), ws), ws)
    _check_all(est)


@pytest.mark.slow
def test_1e5_random_steps_keep_covariances_spd_and_numbers_finite():
    ws = default_workspace()
    rng = np.random.default_rng(12)
    for chunk in range(10):
        est, _, _ = run_estimation(random_steps(10_000, rng, ws), ws)
        _check_all(est)


def test_gate_distance_equals_hand_computed_mahalanobis(rng):
    from tmpl.estimation.estimators import _PoseFilter

    f = _PoseFilter(EstimatorParams())
    P_t, P_v = random_spd(rng, 3, 0.02), random_spd(rng, 3, 0.02)
    f.kf = KalmanFilter(np.array([0.1, 0.2, 0.5]), P_t)
    f.ukf = QuatUKF(quat_from_rotvec([0.3, -0.2, 0.1]), P_v)
    zs = []
    for _ in range(2):
        R_t, R_v = random_spd(rng, 3, 0.01), random_spd(rng, 3, 0.01)
        zs.append((f.kf.x + rng.normal(size=3) * 0.02, quat_mul(quat_from_rotvec(rng.normal(size=3) * 0.02), f.ukf.q),
                   R_t, R_v))
    expected = []
    for t, q, R_t, R_v in zs:
        y_t, y_v = t - f.kf.x, quat_to_rotvec(quat_mul(q, f.ukf.q * [1, -1, -1, -1]))
        expected.append(y_t @ np.linalg.inv(P_t + R_t) @ y_t + y_v @ np.linalg.inv(P_v + R_v) @ y_v)
    f.update(zs)
    np.testing.assert_allclose(f.last_d2, expected, rtol=1e-9)


def test_closed_form_cholesky_matches_numpy(rng):
    from tmpl.estimation.kalman import chol3_s

    def chol3(A):
        return np.array(chol3_s(A.ravel().tolist())).reshape(3, 3)

    for _ in range(50):
        A = random_spd(rng, 3, rng.uniform(1e-4, 1.0))
        np.testing.assert_allclose(chol3(A), np.linalg.cholesky(A), rtol=1e-10, atol=1e-15)
    with pytest.raises(np.linalg.LinAlgError):
        chol3(-np.eye(3))


def test_reconciler_restarts_the_less_certain_estimator_from_the_other():
    """Estimates I and II that disagree beyond the gate for reconcile_after steps: the one with the
    larger orientation covariance restarts from the other (mapped into its frame); consistent ones
    are left alone."""
    from tmpl.estimation.run import Reconciler
    from tmpl.frames import rotation_angle

    ws = default_workspace()
    params = EstimatorParams(reconcile_after=3)
    T_base_hand = make_T(exp_so3([0.2, -0.4, 0.1]), [0.3, -0.2, 0.7])
    T_base_obj = make_T(exp_so3([0.0, 0.0, 0.5]), [0.6, 0.0, 0.0])
    T_hand_obj = invert_T(T_base_hand) @ T_base_obj
    flipped = T_hand_obj @ make_T(exp_so3([0.0, 0.0, np.pi]), np.zeros(3))   # a near-symmetric flip

    def estimate(T, s_t, s_v):
        return PoseEstimate(T[:3, 3].copy(), quat_from_matrix(T[:3, :3]), np.eye(3) * s_t ** 2, np.eye(3) * s_v ** 2)

    for hand_pose, resets in ((T_hand_obj, 0), (flipped, 1)):
        base, hand = BaseEstimator(ws, params), HandEstimator(ws, params)
        base.filter.reset(estimate(T_base_obj, 0.002, 0.01))
        hand.filter.reset(estimate(hand_pose, 0.01, 0.05))
        rec = Reconciler(params)
        for _ in range(3):
            rec(base, hand, T_base_hand)
        assert rec.n_resets == resets
        got = hand.filter.estimate()
        assert np.allclose(got.t, T_hand_obj[:3, 3], atol=1e-9)
        assert rotation_angle(quat_to_matrix(got.q), T_hand_obj[:3, :3]) < 1e-6
        assert np.allclose(base.filter.estimate().t, T_base_obj[:3, 3])          # the sharper one stays
    assert np.allclose(got.P_v, T_base_hand[:3, :3].T @ (np.eye(3) * 0.01 ** 2) @ T_base_hand[:3, :3])


def test_reconciler_restarts_by_the_filters_own_covariances():
    """Which estimator restarts is judged by the stacked filter's orientation covariance against
    estimate II's, not by the consensus's (which may be wide where the fixed cameras disagree,
    while the stacked filter is sharp): a sharp estimator I and a vaguer, flipped estimator II
    with a consensus ten times vaguer still than II restart II; judged by the consensus, I
    restarted from II."""
    from tmpl.estimation.run import Reconciler

    ws = default_workspace()
    params = EstimatorParams(reconcile_after=2)
    T_base_hand = make_T(exp_so3([0.2, -0.4, 0.1]), [0.3, -0.2, 0.7])
    T_base_obj = make_T(exp_so3([0.0, 0.0, 0.5]), [0.6, 0.0, 0.0])
    flipped = invert_T(T_base_hand) @ T_base_obj @ make_T(exp_so3([0.0, 0.0, np.pi]), np.zeros(3))
    base, hand = BaseEstimator(ws, params), HandEstimator(ws, params)
    base.filter.reset(_pose_estimate(T_base_obj, 0.002, 0.01))
    hand.filter.reset(_pose_estimate(flipped, 0.01, 0.05))
    wide = _pose_estimate(T_base_obj, 0.02, 0.5)
    base.consensus = lambda: wide
    rec = Reconciler(params)
    for _ in range(2):
        rec(base, hand, T_base_hand)
    from tmpl.frames import rotation_angle

    assert rec.n_resets == 1
    assert rotation_angle(quat_to_matrix(base.filter.estimate().q), T_base_obj[:3, :3]) < 1e-6   # I kept
    T_hand_obj = invert_T(T_base_hand) @ T_base_obj
    assert rotation_angle(quat_to_matrix(hand.filter.estimate().q), T_hand_obj[:3, :3]) < 1e-6   # II unflipped


def _biased_camera_stream(seed, bias_deg=9.0):
    """Measurement steps of the simulated approach (the hand camera 1.0 m -> 0.3 m, fixed cameras
    'torso' and 'side'), with noise drawn here and not by the estimators' law: every fixed camera
    errs by a persistent offset (the 'side' camera by `bias_deg` about its x axis, the 'torso'
    camera by 0.3 degrees) plus 0.3 degrees / 0.5 mm of white noise per axis; the hand camera
    by white noise of 0.6 degrees / 1 mm per axis.  Returns the steps, the truth and each camera's
    rotation errors (rad, per step)."""
    ws = default_workspace(sigma_t=0.01, sigma_v=0.05)
    sim = simulate_approach(ws, 200, np.random.default_rng(seed))
    rng = np.random.default_rng(1000 + seed)
    offset = {"side": exp_so3([np.deg2rad(bias_deg), 0.0, 0.0]), "torso": exp_so3(rng.normal(size=3) * np.deg2rad(0.3) / np.sqrt(3))}
    steps, errors = [], {}
    for s, T in zip(sim.steps, sim.truth):
        dets = []
        for name, spec in ws.cameras.items():
            T_base_cam = s.T_base_hand if spec.mount == "eye_in_hand" else spec.T_base_cam
            T_cam_obj = invert_T(T_base_cam) @ T
            white_v, white_t = (0.6, 0.001) if spec.mount == "eye_in_hand" else (0.3, 0.0005)
            R = exp_so3(rng.normal(size=3) * np.deg2rad(white_v)) @ offset.get(name, np.eye(3)) @ T_cam_obj[:3, :3]
            t = T_cam_obj[:3, 3] + rng.normal(size=3) * white_t
            dets.append(Measurement(name, "part", 90.0, R, t))
            errors.setdefault(name, []).append(np.linalg.norm(log_so3(R @ T_cam_obj[:3, :3].T)))
        steps.append(Step(s.k, s.stamp, s.T_base_hand, dets))
    return ws, steps, sim.truth, errors


@pytest.mark.parametrize("seed", [0, 1])
def test_fusion_is_not_pulled_by_a_persistently_biased_fixed_camera(seed):
    """One fixed camera's orientation is off by a constant 9 degrees (a refinement's false
    minimum: it fits its image, and 9 degrees is within 3 of its sigmas): over the second half the
    fused orientation stays closer to the truth than the best unbiased camera's measurements.  The
    paper's fusion (``consensus_dof`` inf: estimator I stacks both fixed cameras as if each step's
    error were new, and its confident average of the two wins the fusion) does not."""
    ws, steps, truth, errors = _biased_camera_stream(seed)
    best = min(np.median(errors[n][100:]) for n in ("torso", "hand"))

    def fused_error(params):
        est, _, _ = run_estimation(steps, ws, params)
        return np.median([np.linalg.norm(log_so3(quat_to_matrix(e.fused.q) @ T[:3, :3].T))
                          for e, T in zip(est[100:], truth[100:])])

    assert fused_error(EstimatorParams()) < best
    assert fused_error(EstimatorParams(consensus_dof=float("inf"))) > best


def _pose_estimate(T, s_t, s_v):
    return PoseEstimate(T[:3, 3].copy(), quat_from_matrix(T[:3, :3]), np.eye(3) * s_t ** 2, np.eye(3) * s_v ** 2)


def test_robust_fuse_downweights_the_source_that_disagrees():
    """Three estimates of one pose: two agree, the third is 10 sigma off in orientation and 10
    sigma in position.  The paper's fusion (dof inf, which is `fuse` in turn) moves a third of the
    way to it; the Student-t fusion stays within a tenth of it of the two; one source comes back
    as it is, none as None."""
    from tmpl.estimation.fusion import robust_fuse

    sd_t, sd_v = 0.002, 0.01
    truth = make_T(exp_so3([0.3, -0.2, 2.9]), [0.5, 0.1, 0.0])
    off = make_T(exp_so3([10 * sd_v, 0.0, 0.0]), [0.0, 10 * sd_t, 0.0]) @ truth
    ests = [_pose_estimate(truth, sd_t, sd_v), _pose_estimate(truth, sd_t, sd_v), _pose_estimate(off, sd_t, sd_v)]
    plain = robust_fuse(ests, float("inf"))
    np.testing.assert_allclose(plain.t, fuse(fuse(ests[0], ests[1]), ests[2]).t)
    robust = robust_fuse(ests, 3.0)
    for e, lo, hi in ((plain, 0.3, 0.37), (robust, 0.0, 0.1)):
        ang = np.linalg.norm(log_so3(e.T[:3, :3] @ truth[:3, :3].T)) / (10 * sd_v)
        dist = np.linalg.norm(e.t - truth[:3, 3]) / (10 * sd_t)
        assert lo <= ang <= hi and lo <= dist <= hi, (ang, dist)
    # Agreeing sources: the t's fusion lands on the plain one.
    same = robust_fuse(ests[:2], 3.0)
    np.testing.assert_allclose(same.t, truth[:3, 3], atol=1e-12)
    assert np.linalg.norm(log_so3(same.T[:3, :3] @ truth[:3, :3].T)) < 1e-9
    assert robust_fuse(ests[:1], 3.0) is ests[0] and robust_fuse([None], 3.0) is None


def _fused_nees(n_sources, trials=600, seed=7):
    """NEES (6 dof) of `robust_fuse` (3 dof) of sources drawn from their own Gaussian covariances
    about one true pose: their median over the trials."""
    from tmpl.estimation.fusion import robust_fuse

    rng = np.random.default_rng(seed)
    truth = make_T(exp_so3([0.3, -0.2, 2.9]), [0.5, 0.1, 0.0])
    sds = [(0.001, 0.004), (0.003, 0.01), (0.002, 0.006)][:n_sources]
    out = []
    for _ in range(trials):
        ests = []
        for s_t, s_v in sds:
            T = make_T(exp_so3(rng.normal(0.0, s_v, 3)) @ truth[:3, :3], truth[:3, 3] + rng.normal(0.0, s_t, 3))
            ests.append(_pose_estimate(T, s_t, s_v))
        f = robust_fuse(ests, 3.0)
        dt, dv = f.t - truth[:3, 3], log_so3(f.T[:3, :3] @ truth[:3, :3].T)
        out.append(dt @ np.linalg.solve(f.P_t, dt) + dv @ np.linalg.solve(f.P_v, dv))
    return float(np.median(out))


@pytest.mark.parametrize("n_sources", [2, 3])
def test_robust_fuse_covariance_is_that_of_its_error(n_sources):
    """Sources that are what their covariances say (Gaussian, independent): the fused estimate's
    median NEES is the chi-square's (5.35, 6 dof; 5.4-5.6 measured), within the scatter of 600
    trials and the robust weights' own.  The t's information at the fused pose (session 9's
    covariance) claimed several times too little here: median NEES 36-39."""
    m = chi2.median(6)
    assert 0.8 * m <= _fused_nees(n_sources) <= 1.35 * m


def test_turn_and_restart_reach_the_fixed_cameras_own_filters():
    """A twin turn (`turn_estimators`) turns each fixed camera's own filter with the stacked one;
    a restart of the stacked filter from outside (the reconciliation's reset) drops them, and they
    restart from their cameras' next accepted measurements."""
    from tmpl.estimation.run import turn_estimators

    ws = default_workspace()
    sim = simulate_approach(ws, 12, np.random.default_rng(4))
    base, hand = BaseEstimator(ws), HandEstimator(ws)
    for s in sim.steps[:10]:
        base.step(s)
        hand.step(s)
    assert sorted(n for n in base.names if n in base.cams) == sorted(ws.fixed)
    before = [e.T for e in base.camera_estimates()]
    S = make_T(exp_so3([0.0, 0.0, np.pi]), [0.0, 0.0, 0.0])
    turn_estimators(base, hand, S)
    after = base.camera_estimates()
    assert len(after) == len(before)
    for T0, e in zip(before, after):
        np.testing.assert_allclose(e.T, T0 @ S, atol=1e-9)
    e = base.filter.estimate()
    T = e.T @ S      # turned back (S is its own inverse), so that the next measurements gate in
    base.filter.reset(PoseEstimate(T[:3, 3], quat_from_matrix(T[:3, :3]), e.P_t, e.P_v))
    assert base.camera_estimates() == []
    base.step(sim.steps[10])
    assert len(base.camera_estimates()) == len(ws.fixed)


def test_nees_of_estimates_whose_errors_follow_their_covariance():
    """``report.nees``: one hand-computed step (errors 1, 2, 3 std along the principal axes of a
    rotated covariance give 1 + 4 + 9), then 3000 estimates whose position and orientation errors
    (a left perturbation, ``R_est = exp(e_v) R_true``) are drawn from their own anisotropic,
    correlated covariances: medians of chi-square with 3 dof each (6 summed), and a covariance
    claimed 4 times too small reads 4 times higher.  Errors taken against the estimate's nearest
    symmetric twin of the truth where symmetries are given."""
    from tmpl.estimation.report import NEES_MEDIAN, nees
    from tmpl.estimation.types import StepEstimate

    rng = np.random.default_rng(7)
    T_true = make_T(exp_so3(np.array([0.3, -0.2, 1.0])), np.array([0.6, 0.1, 0.02]))
    Q = exp_so3(np.array([0.5, 0.4, -0.3]))
    P_t = Q @ np.diag([1e-6, 4e-6, 9e-6]) @ Q.T
    P_v = Q.T @ np.diag([1e-4, 4e-4, 2.5e-3]) @ Q
    e_t = Q @ np.array([1e-3, 2 * 2e-3, 3 * 3e-3])            # 1, 2, 3 std along P_t's axes
    e_v = Q.T @ np.array([0.0, 2e-2, 0.0])                       # 1 std along P_v's second axis
    one = PoseEstimate(T_true[:3, 3] + e_t, quat_from_matrix(exp_so3(e_v) @ T_true[:3, :3]), P_t, P_v)
    got = nees([StepEstimate(0, 0.0, one, None, None)], "base", T_true)
    np.testing.assert_allclose(got, [[1.0 + 4.0 + 9.0, 1.0]], rtol=1e-6)
    assert np.isnan(nees([StepEstimate(0, 0.0, one, None, None)], "hand", T_true)).all()

    n = 3000
    Lt, Lv = np.linalg.cholesky(P_t), np.linalg.cholesky(P_v)
    dt, dv = rng.normal(size=(n, 3)) @ Lt.T, rng.normal(size=(n, 3)) @ Lv.T
    Ts = np.repeat(T_true[None], n, axis=0)

    def estimates(scale):
        return [StepEstimate(k, float(k), None, None,
                             PoseEstimate(T_true[:3, 3] + a, quat_from_matrix(exp_so3(b) @ T_true[:3, :3]),
                                          P_t * scale, P_v * scale)) for k, (a, b) in enumerate(zip(dt, dv))]

    e = nees(estimates(1.0), "fused", Ts)
    med3 = chi2.median(3)
    assert abs(np.median(e[:, 0]) / med3 - 1) < 0.08 and abs(np.median(e[:, 1]) / med3 - 1) < 0.08, np.median(e, 0)
    assert abs(np.median(e.sum(axis=1)) / chi2.median(6) - 1) < 0.08
    np.testing.assert_allclose(NEES_MEDIAN, [chi2.median(6), chi2.median(3)], atol=0.01)
    np.testing.assert_allclose(nees(estimates(0.25), "fused", Ts), 4 * e, rtol=1e-9)
    # a symmetric part: the truth turned by a half-turn (a symmetry) scores as the truth
    S = np.stack([np.eye(4), make_T(exp_so3(np.array([0.0, 0.0, np.pi])), np.zeros(3))])
    np.testing.assert_allclose(nees(estimates(1.0)[:50], "fused", Ts[:50] @ S[1], S), e[:50], rtol=1e-6)
