"""Unscented Kalman filter on unit quaternions (paper eq. 16-31).

The state is a unit quaternion ``q`` (w, x, y, z) and a 3x3 covariance ``P`` of the rotation-vector
error ``dv`` of a *left* perturbation, ``R_true = exp(dv) R_est`` (CONVENTIONS.md), in the frame
the estimate is expressed in.

- Sigma points: the columns of the Cholesky factor of ``(n + kappa) P`` (n = 3), as perturbation
  quaternions ``exp(+-s_i) * q`` plus q itself (eq. 16-18).
- Mean of quaternions: the intrinsic (Karcher) mean by gradient descent,
  ``q <- exp(sum_i W_i log(q_i * q^-1)) * q`` until the step is below `tol` or after `max_iter`
  iterations (eq. 20-21).
- Covariances from error quaternions mapped to rotation vectors (eq. 22-24); several cameras' residuals
  are stacked into one 3m-vector (eq. 26-29) with block-diagonal noise.
- Update ``dv = K nu``, ``q = exp(dv) * q_prior``, ``P = P - K S K^T`` (eq. 30-31).
"""

from __future__ import annotations

import math

import numpy as np

from ..frames import quat_canonical, quat_conj, quat_from_rotvec, quat_mul, quat_to_matrix, quat_to_rotvec
from .kalman import block_diag3, symmetrize

__all__ = ["QuatUKF", "sigma_points", "intrinsic_mean", "left_error", "MAX_STD_RAD"]

MAX_STD_RAD = 0.7
"""Orientation std is capped here (per principal axis) so that sigma points stay well inside the
rotation-vector chart (|s| = sqrt(n + kappa) * std < pi)."""


def left_error(qs, q_ref):
    """Rotation vectors ``log(q_i * q_ref^-1)``, shape (N, 4) -> (N, 3)."""
    return quat_to_rotvec(quat_mul(qs, quat_conj(q_ref)))


def sigma_points(q, P, kappa=1.0):
    """Sigma quaternions of (q, P) and their weights.

    Parameters
    ----------
    q : ndarray, shape (4,)
    P : ndarray, shape (3, 3)
    kappa : float
        Spread: ``W_0 = kappa / (n + kappa)``, ``W_i = 1 / (2 (n + kappa))``.

    Returns
    -------
    Q : ndarray, shape (7, 4)
        ``q``, then ``exp(s_i) * q`` and ``exp(-s_i) * q`` for the columns s_i of
        ``chol((n + kappa) P)``.
    W : ndarray, shape (7,)
    """
    n = 3
    L = _chol3((n + kappa) * P)
    s = np.empty((2 * n + 1, n))
    s[0] = 0.0
    s[1:n + 1] = L.T
    s[n + 1:] = -L.T
    W = np.full(2 * n + 1, 0.5 / (n + kappa))
    W[0] = kappa / (n + kappa)
    return quat_mul(quat_from_rotvec(s), q), W


def intrinsic_mean(qs, W, q0=None, tol=1e-12, max_iter=30):
    """Weighted intrinsic mean of quaternions by gradient descent.

    Parameters
    ----------
    qs : ndarray, shape (N, 4)
    W : ndarray, shape (N,)
        Weights summing to 1.
    q0 : ndarray, shape (4,), optional
        Starting point (default ``qs[0]``).
    tol : float
        Stop when the update's rotation angle (rad) falls below this.
    max_iter : int

    Returns
    -------
    q : ndarray, shape (4,)
        Canonical (w >= 0).
    E : ndarray, shape (N, 3)
        Error rotation vectors ``log(q_i * q^-1)`` at the returned mean.
    """
    q = qs[0] if q0 is None else q0
    for _ in range(max_iter):
        E = left_error(qs, q)
        step = W @ E
        if step @ step < tol * tol:
            # Converged: the errors at q are those at the mean to within tol.
            return quat_canonical(q), E
        q = quat_mul(quat_from_rotvec(step), q)
    q = quat_canonical(q)
    return q, left_error(qs, q)


def _chol3(A):
    """Lower Cholesky factor of a symmetric positive definite 3x3 matrix (closed form; falls back to
    numpy, which raises LinAlgError, when A is not positive definite)."""
    (a, b, c), (_, d, e), (_, _, f) = A.tolist()
    if a > 0:
        l00 = math.sqrt(a)
        l10, l20 = b / l00, c / l00
        r = d - l10 * l10
        if r > 0:
            l11 = math.sqrt(r)
            l21 = (e - l20 * l10) / l11
            r2 = f - l20 * l20 - l21 * l21
            if r2 > 0:
                return np.array([[l00, 0.0, 0.0], [l10, l11, 0.0], [l20, l21, math.sqrt(r2)]])
    return np.linalg.cholesky(A)


def _spd3(P):
    """Sylvester's criterion for a symmetric 3x3 matrix, with a small margin."""
    (a, b, c), (_, d, e), (_, _, f) = P.tolist()
    m2 = a * d - b * b
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    return a > 1e-18 and m2 > 1e-36 and det > 1e-54


def _cap(P):
    """Symmetrise; clip eigenvalues into [1e-18, MAX_STD_RAD**2] when needed."""
    P = symmetrize(P)
    if np.trace(P) < MAX_STD_RAD ** 2 and _spd3(P):  # the largest eigenvalue is below the trace
        return P
    w, V = np.linalg.eigh(P)
    if w.min() > 1e-18 and w.max() <= MAX_STD_RAD ** 2:
        return P
    w = np.clip(w, 1e-18, MAX_STD_RAD ** 2)
    return symmetrize((V * w) @ V.T)


class QuatUKF:
    """UKF for an orientation on unit quaternions.

    Parameters
    ----------
    q : array_like, shape (4,)
    P : array_like, shape (3, 3)
        rad^2, left-perturbation rotation vector.
    kappa : float
    tol, max_iter :
        For the intrinsic mean.
    """

    def __init__(self, q, P, kappa=1.0, tol=1e-12, max_iter=30):
        self.q = quat_canonical(np.asarray(q, dtype=float))
        self.P = _cap(np.asarray(P, dtype=float))
        self.kappa, self.tol, self.max_iter = kappa, tol, max_iter
        self.nu = None
        self.S = None

    def predict(self, q_u=None, Q=None, unscented=False):
        """Prediction ``q -> q_u * q`` plus process noise Q (eq. 19-24).

        Both estimators' process models are rotations known exactly (the identity for estimator I,
        the camera displacement for II), for which the unscented transform is exact:
        ``q = q_u * q``, ``P = R_u P R_u^T + Q``.  That closed form is used unless `unscented` asks
        for the sigma-point propagation (the two agree to rounding; see the tests).
        """
        if not unscented:
            if q_u is not None:
                R_u = quat_to_matrix(q_u)
                self.q = quat_canonical(quat_mul(q_u, self.q))
                self.P = R_u @ self.P @ R_u.T
            self.P = _cap(self.P if Q is None else self.P + Q)
            return
        Qs, W = sigma_points(self.q, self.P, self.kappa)
        if q_u is not None:
            Qs = quat_mul(q_u, Qs)
        self.q, E = intrinsic_mean(Qs, W, Qs[0], self.tol, self.max_iter)
        P = (E * W[:, None]).T @ E
        self.P = _cap(P if Q is None else P + Q)

    def innovation(self, zs, Rs):
        """Stacked innovation and its covariance for measurements of the state quaternion.

        Parameters
        ----------
        zs : ndarray, shape (m, 4)
            Measured quaternions, in the estimate's frame.
        Rs : ndarray, shape (m, 3, 3)
            Their covariances (rad^2).

        Returns
        -------
        nu : ndarray, shape (3m,)
            ``log(z_j * zhat_j^-1)`` stacked.
        S : ndarray, shape (3m, 3m)
        Pxz : ndarray, shape (3, 3m)
        """
        m = len(zs)
        Qs, W = sigma_points(self.q, self.P, self.kappa)
        # Measurement model h_j(q) = q for every camera (measurements already in this frame):
        # predicted measurement mean = intrinsic mean of the sigma points (eq. 26), started at q.
        zhat, Z = intrinsic_mean(Qs, W, self.q, self.tol, self.max_iter)
        E = Z if zhat @ self.q > 1 - 1e-15 else left_error(Qs, self.q)   # state deviations (eq. 25)
        # Stacked residuals (eq. 27): every camera's block is Z, so S and Pxz tile one 3x3 block.
        ZW = Z * W[:, None]
        S = np.tile(ZW.T @ Z, (m, m)) + block_diag3(Rs)   # eq. 28
        Pxz = np.tile((E * W[:, None]).T @ Z, (1, m))     # eq. 29
        nu = left_error(zs, zhat).ravel()
        return nu, symmetrize(S), Pxz

    def mahalanobis2(self, z, R):
        """Squared Mahalanobis distance of one measured quaternion (3 dof), for gating."""
        nu, S, _ = self.innovation(np.asarray(z)[None], np.asarray(R)[None])
        return float(nu @ np.linalg.solve(S, nu))

    def update(self, zs, Rs):
        """Measurement update with m stacked quaternion measurements (eq. 30-31)."""
        self.update_from(*self.innovation(np.asarray(zs, float), np.asarray(Rs, float)))

    def update_from(self, nu, S, Pxz):
        """The update (eq. 30-31) from an innovation computed by `innovation` (or a subset of its
        rows: gating computes the innovation once and drops the rejected cameras' blocks)."""
        K = np.linalg.solve(S, Pxz.T).T                # K = Pxz S^-1 (S symmetric)
        dv = K @ nu
        self.q = quat_canonical(quat_mul(quat_from_rotvec(dv), self.q))
        self.P = _cap(self.P - K @ S @ K.T)
        self.nu, self.S = nu, S

