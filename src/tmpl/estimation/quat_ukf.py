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


import numpy as np

from ..frames import qcanon_s, qconj_s, qexp_s, qlog_s, qmul_s, quat_canonical, R_from_q_s
from .kalman import block_diag3, chol3_s, symmetrize, tile3

__all__ = ["QuatUKF", "sigma_points", "intrinsic_mean", "left_error", "MAX_STD_RAD"]

MAX_STD_RAD = 0.7
"""Orientation std is capped here (per principal axis) so that sigma points stay well inside the
rotation-vector chart (|s| = sqrt(n + kappa) * std < pi)."""

# The filter works on one 3x3 covariance and seven quaternions at a time; the per-quaternion algebra
# runs on plain tuples (``tmpl.frames``' scalar forms), which is several times faster than numpy
# calls on arrays this small.  The array functions below are thin wrappers over the same code.


def left_error(qs, q_ref):
    """Rotation vectors ``log(q_i * q_ref^-1)``, shape (N, 4) -> (N, 3)."""
    return np.array(_errors(np.asarray(qs, float).tolist(), np.asarray(q_ref, float).tolist())).reshape(-1, 3)


def _weights(kappa, n=3):
    """``W_0 = kappa / (n + kappa)``, ``W_i = 1 / (2 (n + kappa))`` (2n + 1 values)."""
    return [kappa / (n + kappa)] + [0.5 / (n + kappa)] * (2 * n)


def _sigma(q, P, kappa):
    """Sigma quaternions (list of 7 4-tuples) of q (4-sequence) and P (row-major 9-sequence)."""
    c = 3.0 + kappa
    l00, _, _, l10, l11, _, l20, l21, l22 = chol3_s([c * p for p in P])
    cols = ((l00, l10, l20), (0.0, l11, l21), (0.0, 0.0, l22))
    return ([tuple(q)] + [qmul_s(qexp_s(s), q) for s in cols]
            + [qmul_s(qexp_s((-s[0], -s[1], -s[2])), q) for s in cols])


def _errors(qs, q_ref):
    """``log(q_i * q_ref^-1)`` for a list of quaternions -> list of 3-tuples."""
    qi = qconj_s(q_ref)
    return [qlog_s(qmul_s(q, qi)) for q in qs]


def _mean(qs, W, q, tol, max_iter):
    """Intrinsic mean by gradient descent from q -> (canonical 4-tuple, list of error 3-tuples)."""
    tol2 = tol * tol
    for _ in range(max_iter):
        E = _errors(qs, q)
        sx = sy = sz = 0.0
        for w, (x, y, z) in zip(W, E):
            sx += w * x
            sy += w * y
            sz += w * z
        if sx * sx + sy * sy + sz * sz < tol2:
            # Converged: the errors at q are those at the mean to within tol.
            return qcanon_s(q), E
        q = qmul_s(qexp_s((sx, sy, sz)), q)
    q = qcanon_s(q)
    return q, _errors(qs, q)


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
    Qs = _sigma(np.asarray(q, float).tolist(), np.asarray(P, float).ravel().tolist(), kappa)
    return np.array(Qs), np.array(_weights(kappa))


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
    qs = np.asarray(qs, float).tolist()
    q, E = _mean(qs, np.asarray(W, float).tolist(), qs[0] if q0 is None else np.asarray(q0, float).tolist(),
                 tol, max_iter)
    return np.array(q), np.array(E).reshape(-1, 3)


def _spd3(P):
    """Sylvester's criterion for a symmetric 3x3 matrix, with a small margin."""
    (a, b, c), (_, d, e), (_, _, f) = P.tolist()
    m2 = a * d - b * b
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    return a > 1e-18 and m2 > 1e-36 and det > 1e-54


def _cap(P):
    """Symmetrise; clip eigenvalues into [1e-18, MAX_STD_RAD**2] when needed."""
    P = symmetrize(P)
    if P[0, 0] + P[1, 1] + P[2, 2] < MAX_STD_RAD ** 2 and _spd3(P):  # the largest eigenvalue is below the trace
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
        q, P = np.asarray(q, dtype=float), np.asarray(P, dtype=float)
        if (q.shape != (4,) or P.shape != (3, 3) or not (np.isfinite(q).all() and np.isfinite(P).all())
                or not np.linalg.norm(q) > 1e-12):
            from ..errors import InputError

            raise InputError(f"QuatUKF: expected a finite non-zero quaternion q (4,) and covariance P (3, 3), got "
                             f"shapes {q.shape} and {P.shape}")
        self.q = quat_canonical(q)
        self.P = _cap(P)
        self.kappa, self.tol, self.max_iter = kappa, tol, max_iter
        self._W = _weights(kappa)
        self._Wa = np.array(self._W)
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
                q_u = np.asarray(q_u, float).tolist()
                R_u = np.array(R_from_q_s(q_u)).reshape(3, 3)
                self.q = np.array(qcanon_s(qmul_s(q_u, self.q.tolist())))
                self.P = R_u @ self.P @ R_u.T
            self.P = _cap(self.P if Q is None else self.P + Q)
            return
        Qs = _sigma(self.q.tolist(), self.P.ravel().tolist(), self.kappa)
        if q_u is not None:
            q_u = np.asarray(q_u, float).tolist()
            Qs = [qmul_s(q_u, s) for s in Qs]
        q, E = _mean(Qs, self._W, Qs[0], self.tol, self.max_iter)
        E = np.array(E)
        self.q = np.array(q)
        P = (E.T * self._Wa) @ E
        self.P = _cap(P if Q is None else P + Q)

    def innovation(self, zs, Rs):
        """Stacked innovation and its covariance for measurements of the state quaternion.

        Parameters
        ----------
        zs : array_like, shape (m, 4)
            Measured quaternions, in the estimate's frame (an array or a list of 4-sequences).
        Rs : array_like, shape (m, 3, 3)
            Their covariances (rad^2).

        Returns
        -------
        nu : ndarray, shape (3m,)
            ``log(z_j * zhat_j^-1)`` stacked.
        S : ndarray, shape (3m, 3m)
        Pxz : ndarray, shape (3, 3m)
        """
        m = len(zs)
        q = self.q.tolist()
        Qs = _sigma(q, self.P.ravel().tolist(), self.kappa)
        # Measurement model h_j(q) = q for every camera (measurements already in this frame):
        # predicted measurement mean = intrinsic mean of the sigma points (eq. 26), started at q.
        zhat, Z = _mean(Qs, self._W, q, self.tol, self.max_iter)
        Za = np.array(Z)
        ZW = Za.T * self._Wa
        Szz = ZW @ Za                                                   # eq. 28, one camera's block
        if sum(a * b for a, b in zip(zhat, q)) > 1 - 1e-15:             # state deviations (eq. 25)
            Pxz = Szz
        else:
            Pxz = (np.array(_errors(Qs, q)).T * self._Wa) @ Za
        # Stacked residuals (eq. 27): every camera's block is Z, so S and Pxz tile one 3x3 block.
        S = block_diag3(Rs, fill=Szz)                                   # eq. 28
        zs = zs.tolist() if isinstance(zs, np.ndarray) else zs
        nu = np.array(_errors(zs, zhat)).ravel()
        return nu, symmetrize(S), (Pxz if m == 1 else tile3(Pxz, 1, m))  # eq. 29

    def update(self, zs, Rs):
        """Measurement update with m stacked quaternion measurements (eq. 30-31)."""
        self.update_from(*self.innovation(np.asarray(zs, float), np.asarray(Rs, float)))

    def update_from(self, nu, S, Pxz):
        """The update (eq. 30-31) from an innovation computed by `innovation` (or a subset of its
        rows: gating computes the innovation once and drops the rejected cameras' blocks)."""
        K = np.linalg.solve(S, Pxz.T).T                # K = Pxz S^-1 (S symmetric)
        dv = (K @ nu).tolist()
        self.q = np.array(qcanon_s(qmul_s(qexp_s(dv), self.q.tolist())))
        self.P = _cap(self.P - K @ Pxz.T)              # K S K^T = Pxz S^-1 Pxz^T = K Pxz^T
        self.nu, self.S = nu, S
