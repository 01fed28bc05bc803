"""Linear Kalman filter for position (paper eq. 12-15), textbook names (filterpy's).

State ``x`` (n,), covariance ``P`` (n, n).  Prediction ``x = F x + u``, ``P = F P F^T + Q``; update
with the Joseph form ``P = (I - K H) P (I - K H)^T + K R K^T``, which keeps P symmetric positive
definite where the short form ``(I - K H) P`` can lose it.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["KalmanFilter", "symmetrize", "block_diag3", "tile3", "chol3_s", "mahalanobis3_s"]


def symmetrize(P):
    """``(P + P^T) / 2``."""
    S = P + P.T
    S *= 0.5
    return S


def block_diag3(blocks, fill=None):
    """Block-diagonal (3m, 3m) matrix of m (3, 3) blocks (stacked cameras' noise), plus `fill`
    (3, 3) tiled over every block when given."""
    m = len(blocks)
    out = np.zeros((3 * m, 3 * m)) if fill is None else tile3(fill, m, m)
    for j, B in enumerate(blocks):
        out[3 * j:3 * j + 3, 3 * j:3 * j + 3] += B
    return out


def tile3(A, m, n):
    """``np.tile(A, (m, n))`` for a (3, 3) block, without np.tile's overhead."""
    out = np.empty((m, 3, n, 3))
    out[...] = A[None, :, None, :]
    return out.reshape(3 * m, 3 * n)


def chol3_s(A):
    """Lower Cholesky factor (row-major 9-tuple) of a symmetric 3x3 matrix given row-major (any
    9-sequence of floats); raises numpy's LinAlgError when A is not positive definite."""
    a, b, c, _, d, e, _, _, f = A
    if a > 0:
        l00 = math.sqrt(a)
        l10, l20 = b / l00, c / l00
        r = d - l10 * l10
        if r > 0:
            l11 = math.sqrt(r)
            l21 = (e - l20 * l10) / l11
            r2 = f - l20 * l20 - l21 * l21
            if r2 > 0:
                return (l00, 0.0, 0.0, l10, l11, 0.0, l20, l21, math.sqrt(r2))
    raise np.linalg.LinAlgError("Matrix is not positive definite")


def mahalanobis3_s(y, A):
    """``y^T A^-1 y`` for a 3-sequence y and a symmetric positive definite row-major 9-sequence A
    (by the Cholesky factor: ``|L^-1 y|^2``)."""
    l00, _, _, l10, l11, _, l20, l21, l22 = chol3_s(A)
    w0 = y[0] / l00
    w1 = (y[1] - l10 * w0) / l11
    w2 = (y[2] - l20 * w0 - l21 * w1) / l22
    return w0 * w0 + w1 * w1 + w2 * w2


class KalmanFilter:
    """Linear Kalman filter.

    Parameters
    ----------
    x : array_like, shape (n,)
        Initial state.
    P : array_like, shape (n, n)
        Initial covariance.

    Attributes
    ----------
    x, P : ndarray
        Current state and covariance.
    y, S : ndarray or None
        Innovation (m,) and its covariance (m, m) of the last update.
    """

    def __init__(self, x, P):
        self.x = np.array(x, dtype=float)
        self.P = np.array(P, dtype=float)
        n = self.x.shape[0] if self.x.ndim == 1 else -1
        if n < 1 or self.P.shape != (n, n) or not (np.isfinite(self.x).all() and np.isfinite(self.P).all()):
            from ..errors import InputError

            raise InputError(f"KalmanFilter: expected a finite state x (n,) and covariance P (n, n), got shapes "
                             f"{self.x.shape} and {self.P.shape}" + ("" if n < 1 or self.P.shape != (n, n) else
                                                                       " with NaN or infinite values"))
        self.y = None
        self.S = None
        self._I = np.eye(len(self.x))

    def predict(self, F=None, u=None, Q=None):
        """``x = F x + u``; ``P = F P F^T + Q`` (eq. 12).  None means identity / zero."""
        if F is not None:
            self.x = F @ self.x
            self.P = symmetrize(F @ self.P @ F.T)
        if u is not None:
            self.x = self.x + u
        if Q is not None:
            self.P = self.P + Q    # P and Q symmetric: so is the sum, to the bit

    def innovation(self, z, H, R):
        """Innovation ``y = z - H x`` and its covariance ``S = H P H^T + R``."""
        return z - H @ self.x, H @ self.P @ H.T + R

    def update(self, z, H, R):
        """Measurement update (eq. 13-15).

        Parameters
        ----------
        z : ndarray, shape (m,)
        H : ndarray, shape (m, n)
        R : ndarray, shape (m, m)
        """
        self.update_from(*self.innovation(z, H, R), H, R)

    def update_from(self, y, S, H, R):
        """The update (eq. 13-15) from an innovation computed by `innovation` (or the rows of it
        that gating kept), so that it is not computed twice."""
        K = np.linalg.solve(S, H @ self.P).T          # K = P H^T S^-1 (eq. 13); S and P symmetric
        self.x = self.x + K @ y                       # eq. 14
        I_KH = self._I - K @ H
        self.P = symmetrize(I_KH @ self.P @ I_KH.T + K @ R @ K.T)   # eq. 15, Joseph form
        self.y, self.S = y, S
