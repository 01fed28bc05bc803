"""Linear Kalman filter for position (paper eq. 12-15), textbook names (filterpy's).

State ``x`` (n,), covariance ``P`` (n, n).  Prediction ``x = F x + u``, ``P = F P F^T + Q``; update
with the Joseph form ``P = (I - K H) P (I - K H)^T + K R K^T``, which keeps P symmetric positive
definite where the short form ``(I - K H) P`` can lose it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["KalmanFilter", "symmetrize", "block_diag3"]


def symmetrize(P):
    """``(P + P^T) / 2``."""
    return 0.5 * (P + P.T)


def block_diag3(blocks):
    """Block-diagonal (3m, 3m) matrix of m (3, 3) blocks (stacked cameras' noise)."""
    m = len(blocks)
    out = np.zeros((3 * m, 3 * m))
    for j, B in enumerate(blocks):
        out[3 * j:3 * j + 3, 3 * j:3 * j + 3] = B
    return out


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
        self.y = None
        self.S = None

    def predict(self, F=None, u=None, Q=None):
        """``x = F x + u``; ``P = F P F^T + Q`` (eq. 12).  None means identity / zero."""
        if F is not None:
            self.x = F @ self.x
            self.P = F @ self.P @ F.T
        if u is not None:
            self.x = self.x + u
        if Q is not None:
            self.P = self.P + Q
        self.P = symmetrize(self.P)

    def innovation(self, z, H, R):
        """Innovation ``y = z - H x`` and its covariance ``S = H P H^T + R``."""
        return z - H @ self.x, H @ self.P @ H.T + R

    def mahalanobis2(self, z, H, R):
        """Squared Mahalanobis distance ``y^T S^-1 y`` of a measurement (for gating)."""
        y, S = self.innovation(z, H, R)
        return float(y @ np.linalg.solve(S, y))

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
        I_KH = np.eye(len(self.x)) - K @ H
        self.P = symmetrize(I_KH @ self.P @ I_KH.T + K @ R @ K.T)   # eq. 15, Joseph form
        self.y, self.S = y, S
