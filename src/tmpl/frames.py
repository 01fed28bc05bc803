"""Rigid transforms, rotations and unit quaternions: the frame convention, once.

Convention
----------
``T_a_b`` is a 4x4 float64 rigid transform mapping points expressed in frame *b* into frame *a*::

    p_a = T_a_b @ p_b          T_a_c = T_a_b @ T_b_c          T_b_a = invert(T_a_b)

``R_a_b`` (3, 3) and ``t_a_b`` (3,) are its rotation and translation.  Unit quaternions are
``(w, x, y, z)`` with the Hamilton product and are returned with ``w >= 0``.  Rotation vectors are
``v = theta * axis`` with theta in [0, pi].  An orientation error ``dv`` is a *left* perturbation:
``R_true = exp(dv) @ R_est``.

Worked example (tested in ``tests/test_frames.py``): a camera 1 m above the base looking straight
down has ``T_base_cam = make_T(exp_so3([pi, 0, 0]), [0, 0, 1])``; an object 0.4 m in front of the
camera, ``p_cam = [0, 0, 0.4]``, is at ``T_base_cam @ [0, 0, 0.4, 1] = [0, 0, 0.6, 1]`` in the base.

Every function accepts leading batch dimensions where noted ("(..., 3)").  Nothing here imports
the rest of tmpl.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "skew", "exp_so3", "log_so3", "make_T", "invert_T", "transform_points", "check_rotation",
    "check_rigid", "quat_mul", "quat_conj", "quat_canonical", "quat_from_rotvec", "quat_to_rotvec",
    "quat_from_matrix", "quat_to_matrix", "rotation_angle", "rotation_between",
]

_EPS = 1e-12


def skew(v):
    """Cross-product matrix: ``skew(a) @ b == cross(a, b)``.

    Parameters
    ----------
    v : array_like, shape (..., 3)

    Returns
    -------
    S : ndarray, shape (..., 3, 3)
    """
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def exp_so3(v):
    """Rotation matrix of a rotation vector (Rodrigues' formula).

    Parameters
    ----------
    v : array_like, shape (..., 3)
        Rotation vectors ``theta * axis`` (rad).

    Returns
    -------
    R : ndarray, shape (..., 3, 3)
    """
    v = np.asarray(v, dtype=float)
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    K = skew(v)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def log_so3(R):
    """Rotation vector of a rotation matrix, theta in [0, pi], stable near 0 and pi.

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)

    Returns
    -------
    v : ndarray, shape (..., 3)
    """
    return quat_to_rotvec(quat_from_matrix(R))


def make_T(R, t):
    """Assemble ``T_a_b`` (4, 4) from ``R_a_b`` (3, 3) and ``t_a_b`` (3,) (metres)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_T(T):
    """Inverse of a rigid transform: ``T_b_a`` from ``T_a_b``, shape (..., 4, 4)."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -(Rt @ T[..., :3, 3, None])[..., 0]
    Ti[..., 3, 3] = 1.0
    return Ti


def transform_points(T_a_b, p_b):
    """Map points from frame b into frame a.

    Parameters
    ----------
    T_a_b : array_like, shape (4, 4)
    p_b : array_like, shape (N, 3)

    Returns
    -------
    p_a : ndarray, shape (N, 3)
    """
    T_a_b = np.asarray(T_a_b, dtype=float)
    return np.asarray(p_b, dtype=float) @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def check_rotation(R, name="rotation", tol=1e-6):
    """Validate a rotation matrix at a public boundary.

    Raises
    ------
    ValueError
        With a message naming `name`, when `R` is not a finite (3, 3) orthonormal matrix with
        determinant +1 within `tol`.
    """
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"{name}: expected shape (3, 3), got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    if np.abs(R).max() > 1.0 + tol:  # before R @ R.T, which would overflow for entries near 1e200
        raise ValueError(f"{name}: not a rotation (an entry of {np.abs(R).max():.3g} is beyond +-1)")
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > tol or abs(np.linalg.det(R) - 1.0) > tol:
        raise ValueError(f"{name}: not a rotation (|R R^T - I| = {err:.2e}, det = {np.linalg.det(R):.6f})")
    return R


def check_rigid(T, name="transform", tol=1e-6):
    """Validate a 4x4 rigid transform; returns it as float64 (4, 4).  Raises ValueError."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected shape (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    check_rotation(T[:3, :3], name, tol)
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def _left_matrix(p):
    """4x4 matrix L with ``p * q == L @ q`` (Hamilton)."""
    w, x, y, z = p
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def _right_matrix(q):
    """4x4 matrix R with ``p * q == R @ p`` (Hamilton)."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def quat_mul(p, q):
    """Hamilton product ``p * q`` of quaternions (w, x, y, z), shape (..., 4).

    One operand may be a single quaternion (4,) and the other a batch (N, 4): the product is then one
    matrix product (the filters' sigma points use this form).
    """
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    if p.ndim == 1 and q.ndim == 1:
        return np.array(qmul_s(p.tolist(), q.tolist()))
    if p.ndim == 1 and q.ndim == 2:
        return q @ _left_matrix(p).T
    if q.ndim == 1 and p.ndim == 2:
        return p @ _right_matrix(q).T
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ], axis=-1)


def quat_conj(q):
    """Conjugate (the inverse of a unit quaternion), shape (..., 4)."""
    q = np.array(q, dtype=float)
    q[..., 1:] *= -1.0
    return q


def quat_canonical(q):
    """Normalise and flip the sign so that ``w >= 0``, shape (..., 4)."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        return np.array(qcanon_s(q.tolist()))
    q = q / np.sqrt((q * q).sum(-1))[..., None]
    return np.where(q[..., :1] < 0, -q, q)


def quat_from_rotvec(v):
    """Unit quaternion of a rotation vector, shape (..., 3) -> (..., 4)."""
    v = np.asarray(v, dtype=float)
    if v.ndim == 1:
        return np.array(qexp_s(v.tolist()))
    theta = np.sqrt(np.einsum("...i,...i->...", v, v))
    half = 0.5 * theta
    # sin(theta / 2) / theta, with its series below 1e-8 rad
    k = np.divide(np.sin(half), theta, out=np.full_like(theta, 0.5), where=theta > 1e-8)
    out = np.empty(v.shape[:-1] + (4,))
    out[..., 0] = np.cos(half)
    out[..., 1:] = k[..., None] * v
    return out


def quat_to_rotvec(q):
    """Rotation vector (theta in [0, pi]) of a unit quaternion, shape (..., 4) -> (..., 3).

    ``q`` and ``-q`` give the same rotation vector.
    """
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        return np.array(qlog_s(q.tolist()))
    w = q[..., 0]
    xyz = q[..., 1:]
    s = np.sqrt(np.einsum("...i,...i->...", xyz, xyz))
    theta = 2.0 * np.arctan2(s, np.abs(w))   # w >= 0 side: theta <= pi; atan2 ignores the norm
    k = np.divide(theta, s, out=np.full_like(s, 2.0), where=s > 1e-8)
    k = np.where(w < 0, -k, k)
    return k[..., None] * xyz


def quat_from_matrix(R):
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method), (..., 3, 3) -> (..., 4)."""
    R = np.asarray(R, dtype=float)
    if R.ndim == 2:
        return np.array(q_from_R_s(R.ravel().tolist()))
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate formulas; pick the numerically largest pivot per matrix.
    cand = np.stack([
        np.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
        np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
        np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
        np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
    ], axis=-2)
    pivots = np.stack([tr, m00, m11, m22], -1)
    idx = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(cand, idx[..., None, None], axis=-2)[..., 0, :]
    return quat_canonical(q)


def quat_to_matrix(q):
    """Rotation matrix of a unit quaternion, (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        return np.array(R_from_q_s(q.tolist())).reshape(3, 3)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=-2)


def rotation_angle(R_a, R_b):
    """Geodesic angle (rad, [0, pi]) between rotations, shape (..., 3, 3) each."""
    R = np.swapaxes(np.asarray(R_a, float), -1, -2) @ np.asarray(R_b, float)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def rotation_between(a, b):
    """The smallest rotation taking direction `a` onto direction `b` (both (3,), any length).

    Returns
    -------
    R : ndarray, shape (3, 3)
        ``R @ a / |a| == b / |b|``; the rotation axis is ``a x b``.
    """
    a = np.asarray(a, dtype=float) / np.linalg.norm(a)
    b = np.asarray(b, dtype=float) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    c = float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Opposite directions: rotate by pi about any axis orthogonal to a.
        ortho = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(ortho) < 1e-6:
            ortho = np.cross(a, [0.0, 1.0, 0.0])
        return exp_so3(np.pi * ortho / np.linalg.norm(ortho))
    return exp_so3(axis / s * np.arctan2(s, c))


# --- Scalar forms on plain sequences of floats ----------------------------------------------------
# One quaternion (w, x, y, z), rotation vector (3) or row-major rotation matrix (9) at a time, in pure
# Python: for single 3-vectors numpy's per-call overhead costs more than the arithmetic, and the
# filters' per-step loop is made of such calls.  The array functions above use these for their
# single-element paths, so there is one definition of each formula.

def qmul_s(p, q):
    """Hamilton product ``p * q`` -> 4-tuple."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw)


def qconj_s(q):
    """Conjugate -> 4-tuple."""
    return (q[0], -q[1], -q[2], -q[3])


def qcanon_s(q):
    """Normalised, ``w >= 0`` -> 4-tuple."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    n = n if w >= 0 else -n
    return (w / n, x / n, y / n, z / n)


def qexp_s(v):
    """Unit quaternion of a rotation vector -> 4-tuple."""
    x, y, z = v
    theta = math.sqrt(x * x + y * y + z * z)
    k = math.sin(0.5 * theta) / theta if theta > 1e-8 else 0.5
    return (math.cos(0.5 * theta), k * x, k * y, k * z)


def qlog_s(q):
    """Rotation vector (theta in [0, pi]) of a unit quaternion; q and -q alike -> 3-tuple."""
    w, x, y, z = q
    s = math.sqrt(x * x + y * y + z * z)
    k = 2.0 * math.atan2(s, abs(w)) / s if s > 1e-8 else 2.0
    k = -k if w < 0 else k
    return (k * x, k * y, k * z)


def q_from_R_s(R):
    """Unit quaternion (w >= 0) of a row-major 9-sequence rotation (Shepperd) -> 4-tuple."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = R
    tr = m00 + m11 + m22
    best = max(tr, m00, m11, m22)
    if best == tr:
        q = (1 + tr, m21 - m12, m02 - m20, m10 - m01)
    elif best == m00:
        q = (m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20)
    elif best == m11:
        q = (m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21)
    else:
        q = (m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22)
    return qcanon_s(q)


def R_from_q_s(q):
    """Row-major rotation matrix (9-tuple) of a quaternion (normalised first)."""
    w, x, y, z = qcanon_s(q)
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
