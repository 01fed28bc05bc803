"""Estimate II into the base frame, and the inverse-covariance fusion of two estimates (eq. 32-34).

Position: ``P = (P1^-1 + P2^-1)^-1``, ``t = P (P1^-1 t1 + P2^-1 t2)``.  Orientation on the manifold:
in the tangent space at estimate 1, estimate 2 sits at ``d = log(q2 * q1^-1)`` (the left
perturbation of CONVENTIONS.md); the fused tangent vector is ``P P2^-1 d`` and the fused orientation
``exp(P P2^-1 d) * q1``.  No rotation vector is ever taken about the identity, so estimates near a
rotation of pi fuse as well as any other.
"""

from __future__ import annotations

import numpy as np

from ..frames import quat_canonical, quat_from_matrix, quat_from_rotvec, quat_mul, quat_to_matrix
from .estimators import PoseEstimate
from .quat_ukf import left_error

__all__ = ["to_base", "fuse"]


def to_base(est_hand, T_base_hand):
    """Map ``T_hand_obj`` with its covariances into the base frame (eq. 32).

    Parameters
    ----------
    est_hand : PoseEstimate
        In the hand frame.
    T_base_hand : ndarray, shape (4, 4)

    Returns
    -------
    PoseEstimate
        ``T_base_obj = T_base_hand @ T_hand_obj``; covariances rotated by ``R_base_hand``.
    """
    R = T_base_hand[:3, :3]
    t = R @ est_hand.t + T_base_hand[:3, 3]
    q = quat_canonical(quat_from_matrix(R @ quat_to_matrix(est_hand.q)))
    return PoseEstimate(t, q, R @ est_hand.P_t @ R.T, R @ est_hand.P_v @ R.T)


def fuse(a, b):
    """Inverse-covariance weighted fusion of two estimates in the same frame (eq. 33-34).

    Either may be None; the other is then returned.
    """
    if a is None or b is None:
        return a if b is None else b
    Ia_t, Ib_t = np.linalg.inv(a.P_t), np.linalg.inv(b.P_t)
    P_t = np.linalg.inv(Ia_t + Ib_t)
    t = P_t @ (Ia_t @ a.t + Ib_t @ b.t)
    Ia_v, Ib_v = np.linalg.inv(a.P_v), np.linalg.inv(b.P_v)
    P_v = np.linalg.inv(Ia_v + Ib_v)
    d = left_error(b.q[None], a.q)[0]
    q = quat_canonical(quat_mul(quat_from_rotvec(P_v @ Ib_v @ d), a.q))
    return PoseEstimate(t, q, 0.5 * (P_t + P_t.T), 0.5 * (P_v + P_v.T))
