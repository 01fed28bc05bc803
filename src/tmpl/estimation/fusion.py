"""Estimate II into the base frame, and the inverse-covariance fusion of two estimates (eq. 32-34).

Position: ``P = (P1^-1 + P2^-1)^-1``, ``t = P (P1^-1 t1 + P2^-1 t2)``.  Orientation on the manifold:
in the tangent space at estimate 1, estimate 2 sits at ``d = log(q2 * q1^-1)`` (the left
perturbation of CONVENTIONS.md); the fused tangent vector is ``P P2^-1 d`` and the fused orientation
``exp(P P2^-1 d) * q1``.  No rotation vector is ever taken about the identity, so estimates near a
rotation of pi fuse as well as any other.

:func:`robust_fuse` generalises it to several sources with Student-t errors (the maximum-likelihood
pose by iteratively reweighted inverse-covariance fusion), which ``tmpl track`` and ``tmpl fuse``
use for the fused estimate (:func:`tmpl.estimation.run.fused_estimate`).
"""

from __future__ import annotations

import numpy as np

from ..frames import q_from_R_s, qcanon_s, qconj_s, qexp_s, qlog_s, qmul_s
from .kalman import symmetrize
from .types import PoseEstimate

__all__ = ["to_base", "to_hand", "fuse", "robust_fuse", "kinematic_covariance"]


def kinematic_covariance(t_hand_obj, kinematics):
    """The covariances (3, 3) x 2 a pose of the part in the hand frame takes on from the arm's error.

    With ``T_true = T_reported @ exp(e)`` (``e = (e_t, e_v)``, hand frame, std `kinematics`), the
    part's pose mapped through the reported kinematics errs by ``e_t - [t]x e_v`` in position and
    ``e_v`` in orientation (first order, hand axes; ``t = t_hand_obj``: the rotation error's lever arm).

    Parameters
    ----------
    t_hand_obj : ndarray, shape (3,)
    kinematics : (ndarray (3,), ndarray (3,))
        Std of ``e_t`` (m) and ``e_v`` (rad).

    Returns
    -------
    C_t, C_v : ndarray, shape (3, 3)
        m^2 and rad^2, hand axes.
    """
    s_t, s_v = (np.asarray(k, float) for k in kinematics)
    x, y, z = np.asarray(t_hand_obj, float)
    skew = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    C_v = np.diag(s_v ** 2)
    return np.diag(s_t ** 2) + skew @ C_v @ skew.T, C_v


def to_base(est_hand, T_base_hand, kinematics=None):
    """Map ``T_hand_obj`` with its covariances into the base frame (eq. 32).

    Parameters
    ----------
    est_hand : PoseEstimate
        In the hand frame.
    T_base_hand : ndarray, shape (4, 4)
    kinematics : (ndarray (3,), ndarray (3,)), optional
        Std of the arm's kinematic error (m, rad; hand frame, :attr:`tmpl.workspace.Workspace.kinematics_t`):
        its covariance (:func:`kinematic_covariance`) is added; None: exact kinematics.

    Returns
    -------
    PoseEstimate
        ``T_base_obj = T_base_hand @ T_hand_obj``; covariances rotated by ``R_base_hand``.
    """
    R = T_base_hand[:3, :3]
    t = R @ est_hand.t + T_base_hand[:3, 3]
    q = np.array(qcanon_s(qmul_s(q_from_R_s(R.ravel().tolist()), est_hand.q.tolist())))
    P_t, P_v = est_hand.P_t, est_hand.P_v
    if kinematics is not None:
        C_t, C_v = kinematic_covariance(est_hand.t, kinematics)
        P_t, P_v = P_t + C_t, P_v + C_v
    return PoseEstimate(t, q, symmetrize(R @ P_t @ R.T), symmetrize(R @ P_v @ R.T))


def to_hand(est_base, T_base_hand, kinematics=None):
    """Map ``T_base_obj`` with its covariances into the hand frame, the inverse of :func:`to_base`
    (the kinematic error's covariance, where given, is added in the hand frame).

    Returns
    -------
    PoseEstimate
        ``T_hand_obj = inv(T_base_hand) @ T_base_obj``.
    """
    e = to_base(est_base, np.linalg.inv(T_base_hand))
    if kinematics is None:
        return e
    C_t, C_v = kinematic_covariance(e.t, kinematics)
    return PoseEstimate(e.t, e.q, symmetrize(e.P_t + C_t), symmetrize(e.P_v + C_v))


def fuse(a, b):
    """Inverse-covariance weighted fusion of two estimates in the same frame (eq. 33-34).

    Either may be None; the other is then returned.

    Computed as ``K = P_a (P_a + P_b)^-1``, ``x = x_a + K (x_b - x_a)``, ``P = (I - K) P_a``, which
    equals ``P = (P_a^-1 + P_b^-1)^-1``, ``x = P (P_a^-1 x_a + P_b^-1 x_b)`` with one 3x3 solve per
    part instead of three inverses (``(P_a^-1 + P_b^-1)^-1 P_b^-1 = P_a (P_a + P_b)^-1``).
    """
    if a is None or b is None:
        return a if b is None else b
    # Both parts' gains in one batched solve: K^T = (P_a + P_b)^-1 P_a (all symmetric).
    A, B = np.empty((2, 3, 3)), np.empty((2, 3, 3))
    A[0], A[1], B[0], B[1] = a.P_t + b.P_t, a.P_v + b.P_v, a.P_t, a.P_v
    Kt = np.linalg.solve(A, B)
    K_t, K_v = Kt[0].T, Kt[1].T
    t = a.t + K_t @ (b.t - a.t)
    d = qlog_s(qmul_s(b.q.tolist(), qconj_s(a.q.tolist())))     # b in the tangent space at a
    q = np.array(qcanon_s(qmul_s(qexp_s((K_v @ d).tolist()), a.q.tolist())))
    return PoseEstimate(t, q, symmetrize(a.P_t - K_t @ a.P_t), symmetrize(a.P_v - K_v @ a.P_v))


def robust_fuse(estimates, dof, tol=1e-10, max_iter=50):
    """The fusion of several independent estimates of one pose whose errors are Student-t: a
    source may be off by far more than its covariance says (a camera held at a false minimum).

    Each source k is an estimate with covariance ``C_k`` (the scale matrix of a multivariate t
    with `dof` degrees of freedom, position and orientation together, 6 dof); the fused pose is
    the maximum-likelihood estimate, found by iteratively reweighted inverse-covariance fusion (the
    EM algorithm for the t): a source at squared Mahalanobis distance ``d2_k = dt^T C_t^-1 dt +
    dv^T C_v^-1 dv`` from the current fused pose weighs ``w_k = (dof + 6) / (dof + d2_k)``,
    the position is ``(sum w_k C_t,k^-1)^-1 sum w_k C_t,k^-1 t_k`` and the orientation the
    weighted intrinsic mean (Gauss-Newton steps ``exp(sum w_k C_v,k^-1 dv_k / ...)`` on the left,
    ``dv_k = log(q_k q^-1)``), from the plain fusion of them all until the step is below `tol`.
    With all sources agreeing within their covariances every weight is near 1 and the result is
    near the plain fusion; a source that disagrees with the others counts less the further it lies.

    The fused covariances are those of the weighted combination the pose is, with the final
    weights and the sources' own covariances ``C_k`` (the sandwich ``A^-1 B A^-1``, ``A = sum w_k
    C_k^-1``, ``B = sum w_k^2 C_k^-1``): the plain fusion's ``(sum C_k^-1)^-1`` where the weights
    are alike, about the dominant source's own where one source outweighs the rest.  Not the t's
    observed information at the fused pose, ``(dof + 8) / (dof + 6) (sum w_k S_k^-1)^-1`` with
    the scale matrices ``S_k = C_k (dof - 2) / dof``, as before session 10: the sources nearest to
    the fused pose weigh up to ``(dof + 6) / dof`` (3 at 3 dof), and with the two sources of
    ``tmpl track``'s fused estimate (the joint measurements' filter and estimate II) the pose lands
    on the sharper one, whose covariance that formula then divided by about seven (Gaussian
    sources drawn from their covariances: median NEES 36-39 against 5.4-5.6 with the sandwich, 5.35
    if consistent; session 9's ten cells: the fused median NEES 5.7-19.1 against estimate I's
    1.7-10.4).

    Parameters
    ----------
    estimates : list of PoseEstimate or None
        In one frame; None entries are skipped.
    dof : float
        Degrees of freedom of the t (> 2: a covariance ``C`` is the scale matrix times
        ``dof / (dof - 2)``); ``inf``: the Gaussian, i.e. the plain fusion (:func:`fuse`, in turn).

    Returns
    -------
    PoseEstimate or None
        None when no estimate is given; the estimate itself when one is.
    """
    ests = [e for e in estimates if e is not None]
    if len(ests) <= 1:
        return ests[0] if ests else None
    x = ests[0]
    for e in ests[1:]:
        x = fuse(x, e)
    if not np.isfinite(dof):
        return x
    c = dof / (dof - 2.0)       # covariance -> the t's scale matrix: C (dof - 2) / dof
    I_t = c * np.linalg.inv(np.array([e.P_t for e in ests]))
    I_v = c * np.linalg.inv(np.array([e.P_v for e in ests]))
    T = np.array([e.t for e in ests])
    t, q = x.t, x.q.tolist()
    for _ in range(max_iter):
        q_inv = qconj_s(q)
        dv = np.array([qlog_s(qmul_s(e.q.tolist(), q_inv)) for e in ests])
        dt = T - t
        d2 = np.einsum("ki,kij,kj->k", dt, I_t, dt) + np.einsum("ki,kij,kj->k", dv, I_v, dv)
        w = (dof + 6.0) / (dof + d2)
        A_t, A_v = np.einsum("k,kij->ij", w, I_t), np.einsum("k,kij->ij", w, I_v)
        t_new = np.linalg.solve(A_t, np.einsum("k,kij,kj->i", w, I_t, T))
        step = np.linalg.solve(A_v, np.einsum("k,kij,kj->i", w, I_v, dv))
        q = qcanon_s(qmul_s(qexp_s(step.tolist()), q))
        moved = max(float(np.abs(t_new - t).max()), float(np.abs(step).max()))
        t = t_new
        if moved < tol:
            break
    return PoseEstimate(t, np.array(q), _sandwich(w, I_t / c), _sandwich(w, I_v / c))


def _sandwich(w, I):
    """The covariance (3, 3) of ``A^-1 sum_k w_k I_k x_k`` (``A = sum_k w_k I_k``) for independent
    ``x_k`` of covariances ``I_k^-1``: ``A^-1 (sum_k w_k^2 I_k) A^-1``.  `w` (n,), `I` (n, 3, 3)."""
    A_inv = np.linalg.inv(np.einsum("k,kij->ij", w, I))
    return symmetrize(A_inv @ np.einsum("k,kij->ij", w * w, I) @ A_inv)
