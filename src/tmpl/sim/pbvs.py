"""Position-based visual servoing (PBVS): the control law, free of any simulator.

The feature is ViSP's eye-in-hand PBVS feature (``vpFeatureTranslation(cdMc)`` and
``vpFeatureThetaU(cdRc)``): the camera's pose in its desired pose's frame, ``T_cd_c``, as

    s = (t, theta u),   t = t_cd_c (m),   theta u = log(R_cd_c) (rad),

with the desired feature s* = 0.  Its interaction matrix (Chaumette and Hutchinson, *Visual servo
control I*, IEEE RAM 2006, eq. 27-28) for the camera's velocity ``(v, w)`` in its own frame is

    L = [[R_cd_c, 0], [0, L_thetau]],   L_thetau = I + theta/2 [u]x + (1 - sinc(theta) / sinc^2(theta/2)) [u]x^2,

and the law v = -lambda L^-1 s becomes ``v = -lambda R_cd_c^T t``, ``w = -lambda theta u``
(``L_thetau^-1 theta u = theta u``).  Then ds/dt = -lambda s: each error decays as exp(-lambda t)
and the camera's origin moves on a straight line in the desired frame.  Speeds are saturated by
scaling the whole twist, so that its direction (and the straight line) is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..frames import exp_so3, log_so3, make_T, skew

__all__ = ["PBVSParams", "pbvs_error", "interaction_matrix", "pbvs_velocity", "saturate", "converged",
           "integrate_camera"]


@dataclass(frozen=True)
class PBVSParams:
    """The law's settings.

    Attributes
    ----------
    gain : float
        lambda (1/s): the error decays as exp(-gain t) while unsaturated.
    v_max : float
        Largest translation speed (m/s).
    w_max : float
        Largest rotation speed (rad/s).
    tol_m, tol_rad : float
        The pose is reached within these (5 mm, 3 degrees).
    """

    gain: float = 1.5
    v_max: float = 0.15
    w_max: float = 0.8
    tol_m: float = 0.005
    tol_rad: float = float(np.deg2rad(3.0))


def pbvs_error(T_cd_c):
    """s = (t_cd_c, theta u of R_cd_c), shape (6,) (m, rad), from ``T_cd_c`` (4, 4)."""
    return np.concatenate([T_cd_c[:3, 3], log_so3(T_cd_c[:3, :3])])


def _L_thetau(tu):
    theta = float(np.linalg.norm(tu))
    if theta < 1e-12:
        return np.eye(3)
    u = skew(tu / theta)
    sinc = np.sinc(theta / np.pi)  # numpy's sinc is sin(pi x) / (pi x)
    sinc2 = np.sinc(theta / (2 * np.pi))
    return np.eye(3) + 0.5 * theta * u + (1.0 - sinc / sinc2 ** 2) * (u @ u)


def interaction_matrix(T_cd_c):
    """L (6, 6) with ds/dt = L @ (v, w), the camera's twist in its own frame (m/s, rad/s)."""
    L = np.zeros((6, 6))
    L[:3, :3] = T_cd_c[:3, :3]
    L[3:, 3:] = _L_thetau(log_so3(T_cd_c[:3, :3]))
    return L


def saturate(twist, v_max, w_max):
    """`twist` (6,) scaled down as a whole so that |v| <= v_max and |w| <= w_max."""
    nv, nw = np.linalg.norm(twist[:3]), np.linalg.norm(twist[3:])
    scale = min(1.0, v_max / nv if nv > 0 else np.inf, w_max / nw if nw > 0 else np.inf)
    return twist * scale


def pbvs_velocity(T_cd_c, params=PBVSParams()):
    """The camera's twist ``(v, w)`` (6,) in its own frame: -lambda L^-1 s, saturated.

    Parameters
    ----------
    T_cd_c : ndarray, shape (4, 4)
        The camera's pose in the frame of its desired pose.
    params : PBVSParams
    """
    s = pbvs_error(T_cd_c)
    twist = -params.gain * np.linalg.solve(interaction_matrix(T_cd_c), s)
    return saturate(twist, params.v_max, params.w_max)


def converged(T_cd_c, params=PBVSParams()):
    """Whether the camera is within ``tol_m`` and ``tol_rad`` of its desired pose."""
    s = pbvs_error(T_cd_c)
    return bool(np.linalg.norm(s[:3]) <= params.tol_m and np.linalg.norm(s[3:]) <= params.tol_rad)


def integrate_camera(T_base_c, twist, dt):
    """The camera's pose after moving with the constant body twist (6,) for `dt` s.

    Rotation and translation are integrated separately over the step (the translation along the
    rotating axes to first order), as a velocity-controlled arm tracks them.
    """
    R = exp_so3(twist[3:] * dt)
    return T_base_c @ make_T(R, twist[:3] * dt)
