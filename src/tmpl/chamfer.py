"""A wide-basin first stage of pose refinement: Levenberg-Marquardt on the directional chamfer
distance (D2CO).

The moving-edges refiner (:mod:`tmpl.refine`) searches a few pixels along each projected normal
for the strongest edge of matching orientation: its basin ends where the true edge leaves that
line or a stronger wrong one enters it, and from the template poses (5-14 degrees off a part
planted between them) it often ends short of the truth.  This stage pulls the pose in first.

Cost.  The image's thin edges at one pyramid level (Canny's non-maximum suppression,
:func:`tmpl.refine._thin_edges`, magnitude at least ``chamfer_min_magnitude``) are binned by
orientation (``chamfer_bins`` bins over 180 degrees, polarity ignored); each bin gets its
distance transform (``cv2.distanceTransform``, L2), and the bins are joined into a directional
distance tensor, ``D(x, b) = min_b' DT_b'(x) + lambda |b - b'|`` (circular in b, ``lambda`` =
``chamfer_orient_px`` pixels per bin; two passes of Felzenszwalb's lower envelope around the
circle, Liu et al. 2010), truncated at ``chamfer_trunc_px``.  Computed once per image and level
and kept on its :class:`tmpl.refine.GradientPyramid`: every hypothesis of the image shares it.
Each model point contributes ``r = D(pi(p), theta(n))``, bilinear in the pixel and linear
between the two bins nearest to the projected normal's orientation; its gradient is the central
difference of the same interpolation one pixel either side (the tensor's orientation is held
fixed for the Jacobian).  A point with no edge of its orientation within the truncation sits on
the plateau and pulls nothing: clutter away from the part is ignored, not averaged in.

Solver.  Levenberg-Marquardt on SE(3) with the refiner's increment (:func:`tmpl.refine.apply_increment`:
a turn about the part's current centre, then a translation), the same trust region
(``max_step_deg``), a step kept only where it lowers the summed squared distance (else the
damping grows fourfold, up to 6 tries), at most ``chamfer_iter`` iterations, the model view
nearest to the pose picked again at every iteration.  Then the moving-edges refinement takes
over for precision (sub-pixel edges, Tukey weights).

Chosen (Imperoli & Pretto, "D2CO: Fast and Robust Registration of 3D Textureless Objects Using
the Directional Chamfer Distance", ICVS 2015; Liu, Tuzel, Veeraraghavan, Chellappa, "Fast
Directional Chamfer Matching", CVPR 2010) because the distance transform gives every model point a
pull toward its nearest edge of its orientation from anywhere within the truncation, in two
dimensions (not only along the normal), and the orientation term keeps the rim off the clutter's
edges crossing it; the tensor is computed once per image, so each hypothesis costs only a few
hundred samples per iteration.

Measured (``scripts/bench_basin.py --images 12 --seed 0``: planted parts, starts turned by 5, 10,
15, 20 degrees and 3 mm off; share within 2 degrees and 2 mm, 10 iterations, 16 bins): the
bracket over real photographs 0.83 / 0.67 / 0.50 / 0.50 with the moving edges alone, 0.92 / 0.83
/ 0.83 / 0.75 with this stage first (synthetic clutter 0.92 / 0.83 / 0.67 / 0.67 and 0.92 / 0.83
/ 0.75 / 0.92); T-LESS obj 05, whose moving-edges basin is already wide (correct by ADD from 20
degrees on synthetic clutter), gains nothing and loses precision on real photographs (0.58 / 0.42
/ 0.58 / 0.25 and 0.42 / 0.42 / 0.33 / 0.42): the distance pulls the outline onto the texture
beside it.  8 bins (half the tensor's cost) widened the bracket's basin less at 15-20 degrees,
level 2 no better than level 1.  The detector therefore uses the stage only to retry a find that
failed verification (:attr:`tmpl.detect.DetectParams.chamfer_retry`, off by default).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numba import njit

from .refine import _increment_kernel, _level_K, _mm, _mv, _nearest_kernel, _pose_row, _project, _thin_edges

__all__ = ["directional_distance", "chamfer_residuals", "chamfer_align"]


def directional_distance(grads, level, params):
    """The truncated directional distance tensor of one image at one pyramid level.

    Parameters
    ----------
    grads : tmpl.refine.GradientPyramid
    level : int
    params : tmpl.refine.RefineParams
        ``chamfer_bins``, ``chamfer_orient_px``, ``chamfer_trunc_px``, ``chamfer_min_magnitude``.

    Returns
    -------
    D : ndarray, shape (B, H_l, W_l), float32
        Level pixels: ``D[b, y, x]`` is the distance from pixel (x, y) to the nearest thin edge whose
        orientation lies in bin b (``[b, b + 1) * 180 / B`` degrees, x right, y down, polarity
        ignored), plus ``chamfer_orient_px`` per bin of orientation difference to a nearer edge of
        another bin, at most ``chamfer_trunc_px``.  Kept on `grads` (read it, never write).
    """
    key = (int(level), int(params.chamfer_bins), float(params.chamfer_orient_px), float(params.chamfer_trunc_px),
           float(params.chamfer_min_magnitude))
    cache = grads.__dict__.setdefault("_chamfer", {})
    if key not in cache:
        if len(cache) >= 4:  # a pyramid kept for long (several settings): bounded
            cache.clear()
        grads.level(level)
        gx, gy, mag = grads.grads[level][:3]
        thin = np.empty(gx.shape, np.uint8)
        _thin_edges(gx, gy, mag, float(params.chamfer_min_magnitude), thin)
        B = int(params.chamfer_bins)
        bins = np.empty(gx.shape, np.uint8)
        _edge_bins(gx, gy, thin, B, bins)
        D = np.empty((B,) + gx.shape, np.float32)
        for b in range(B):  # the distance to the nearest edge of bin b: the others are free
            D[b] = cv2.distanceTransform(cv2.compare(bins, b, cv2.CMP_NE), cv2.DIST_L2, cv2.DIST_MASK_5)
        _orientation_envelope(D, float(params.chamfer_orient_px), float(params.chamfer_trunc_px))
        cache[key] = D
    return cache[key]


@njit(cache=True, nogil=True)
def _edge_bins(gx, gy, thin, n_bins, out):
    """Per pixel the orientation bin (``[b, b + 1) * 180 / n_bins`` degrees, polarity ignored) of a
    thin edge (`thin` non-zero), else 255."""
    h, w = gx.shape
    for y in range(h):
        for x in range(w):
            if thin[y, x] == 0:
                out[y, x] = 255
            else:
                a = math.atan2(gy[y, x], gx[y, x]) % math.pi
                out[y, x] = min(int(a * n_bins / math.pi), n_bins - 1)


@njit(cache=True, nogil=True)
def _orientation_envelope(D, lam, trunc):
    """In place, per pixel: ``D[b] <- min(min_b' D[b'] + lam * |b - b'|, trunc)``, the bin distance
    circular (Felzenszwalb's lower envelope of cones: twice around the circle each way)."""
    B, h, w = D.shape
    lam32 = np.float32(lam)
    for _ in range(2):
        for step in (1, -1):
            for i in range(B):
                b = i if step == 1 else B - 1 - i
                a = (b - step) % B
                for y in range(h):
                    for x in range(w):
                        D[b, y, x] = min(D[b, y, x], D[a, y, x] + lam32)
    t32 = np.float32(trunc)
    for b in range(B):
        for y in range(h):
            for x in range(w):
                D[b, y, x] = min(D[b, y, x], t32)


@njit(cache=True, inline="always")
def _sample(D, b, x, y):
    """Bilinear ``D[b]`` at (x, y), clamped to the image."""
    h, w = D.shape[1], D.shape[2]
    x = min(max(x, 0.0), w - 1.001)
    y = min(max(y, 0.0), h - 1.001)
    x0, y0 = int(x), int(y)
    ax, ay = x - x0, y - y0
    return ((1 - ax) * (1 - ay) * D[b, y0, x0] + ax * (1 - ay) * D[b, y0, x0 + 1]
            + (1 - ax) * ay * D[b, y0 + 1, x0] + ax * ay * D[b, y0 + 1, x0 + 1])


@njit(cache=True, inline="always")
def _distance_at(D, x, y, nu, nv):
    """Directional distance at (x, y) for the edge orientation of normal (nu, nv), linear between
    the two nearest bins, and its central differences one pixel either side in x and y."""
    B = D.shape[0]
    f = (math.atan2(nv, nu) % math.pi) * B / math.pi - 0.5
    fl = math.floor(f)
    wb = f - fl
    b0 = int(fl) % B
    b1 = (b0 + 1) % B
    r = (1 - wb) * _sample(D, b0, x, y) + wb * _sample(D, b1, x, y)
    gu = ((1 - wb) * (_sample(D, b0, x + 1.0, y) - _sample(D, b0, x - 1.0, y))
          + wb * (_sample(D, b1, x + 1.0, y) - _sample(D, b1, x - 1.0, y))) * 0.5
    gv = ((1 - wb) * (_sample(D, b0, x, y + 1.0) - _sample(D, b0, x, y - 1.0))
          + wb * (_sample(D, b1, x, y + 1.0) - _sample(D, b1, x, y - 1.0))) * 0.5
    return r, gu, gv


@njit(cache=True, nogil=True)
def _chamfer_kernel(P, Q, R_bo, t_bo, R_cb, t_cb, c_b, K, D, trunc, out_e, out_J):
    """Directional chamfer residuals (level pixels) of one camera's points and their Jacobian rows
    ``d r / d xi``; a point off the image or behind the camera gets `trunc` and a zero row."""
    h, w = D.shape[1], D.shape[2]
    for k in range(P.shape[0]):
        pb0, pb1, pb2, X, Y, Z, u, v, nu, nv, ok = _project(P[k], Q[k], R_bo, t_bo, R_cb, t_cb, K)
        out_e[k] = trunc
        out_J[k, :] = 0.0
        if not ok or not (1.0 <= u <= w - 2.0 and 1.0 <= v <= h - 2.0):
            continue
        r, gu, gv = _distance_at(D, u, v, nu, nv)
        out_e[k] = r
        _pose_row(gu, gv, X, Y, Z, K, R_cb, pb0 - c_b[0], pb1 - c_b[1], pb2 - c_b[2], out_J[k])


@njit(cache=True, nogil=True)
def _stacked(Pall, Qall, count, picked, T_bo, T_cb, K, Ds, centre, trunc, e, J):
    """Every camera's residuals and rows into `e`, `J` (the views in `picked`); returns how many."""
    c0, c1, c2 = _mv(T_bo, centre[0], centre[1], centre[2])
    c_b = np.array([c0 + T_bo[0, 3], c1 + T_bo[1, 3], c2 + T_bo[2, 3]])
    n = 0
    for c in range(T_cb.shape[0]):
        m = count[picked[c]]
        _chamfer_kernel(Pall[picked[c], :m], Qall[picked[c], :m], T_bo[:3, :3], T_bo[:3, 3], T_cb[c, :3, :3],
                        T_cb[c, :3, 3], c_b, K[c], Ds[c], trunc, e[n:n + m], J[n:n + m])
        n += m
    return n


@njit(cache=True, nogil=True)
def _chamfer_lm_kernel(Pall, Qall, count, centre, vdirs, vdist, T_bo, T_cb, K, Ds, trunc, max_iter, damping,
                       max_step, tol_rad, tol_rel):
    """Levenberg-Marquardt on the summed squared directional distance; `T_bo` updated in place.

    Returns (iterations, final cost per point)."""
    n_cam = T_cb.shape[0]
    p_max = Pall.shape[1]
    e = np.empty(n_cam * p_max)
    J = np.empty((n_cam * p_max, 6))
    picked = np.full(n_cam, -1, np.int64)
    mu = damping
    cost, n = 0.0, 1
    it = 0
    for it in range(max_iter):
        for c in range(n_cam):
            T_co = _mm(T_cb[c], T_bo, 4)
            picked[c] = _nearest_kernel(T_co[:3, :3], T_co[:3, 3], centre, vdirs, vdist, picked[c], 0.003)
        n = _stacked(Pall, Qall, count, picked, T_bo, T_cb, K, Ds, centre, trunc, e, J)
        cost = 0.0
        H = np.zeros((6, 6))
        g = np.zeros(6)
        for k in range(n):
            cost += e[k] * e[k]
            for i in range(6):
                g[i] += J[k, i] * e[k]
                for j in range(6):
                    H[i, j] += J[k, i] * J[k, j]
        T_c0 = _mm(T_cb[0], T_bo, 4)
        d0, d1, d2 = _mv(T_c0, centre[0], centre[1], centre[2])
        dist = math.sqrt((d0 + T_c0[0, 3]) ** 2 + (d1 + T_c0[1, 3]) ** 2 + (d2 + T_c0[2, 3]) ** 2)
        accepted = False
        small = False
        for _ in range(6):
            A = H.copy()
            for i in range(6):
                A[i, i] += mu * H[i, i] + 1e-9 * (H[0, 0] + H[1, 1] + H[2, 2] + H[3, 3] + H[4, 4] + H[5, 5]) + 1e-300
            xi = -np.linalg.solve(A, g)
            big = max(math.sqrt(xi[0] ** 2 + xi[1] ** 2 + xi[2] ** 2),
                      math.sqrt(xi[3] ** 2 + xi[4] ** 2 + xi[5] ** 2) / dist) / max_step
            if big > 1.0:
                xi /= big
            T_try = T_bo.copy()
            _increment_kernel(T_try, xi, centre)
            m = _stacked(Pall, Qall, count, picked, T_try, T_cb, K, Ds, centre, trunc, e, J)
            c_try = 0.0
            for k in range(m):
                c_try += e[k] * e[k]
            if c_try < cost:
                T_bo[:, :] = T_try
                cost = c_try
                mu = max(mu / 3.0, 1e-6)
                accepted = True
                small = (math.sqrt(xi[0] ** 2 + xi[1] ** 2 + xi[2] ** 2) < tol_rad
                         and math.sqrt(xi[3] ** 2 + xi[4] ** 2 + xi[5] ** 2) < tol_rel * dist)
                break
            mu *= 4.0
        if not accepted or small:
            return it + 1, cost / max(n, 1)
    return max_iter, cost / max(n, 1)


def _stage_model(model, params):
    """The points the stage aligns: the outline at levels coarser than ``interior_max_level``."""
    return model if params.chamfer_level <= params.interior_max_level else model.outline()


def chamfer_residuals(model, view, T_base_obj, params, index=None, D=None):
    """Directional chamfer residuals of one camera (what the stage's kernel computes).

    Parameters
    ----------
    model : tmpl.refine.ContourModel
    view : tmpl.refine.CameraView
    T_base_obj : ndarray, shape (4, 4)
    params : tmpl.refine.RefineParams
        At ``chamfer_level``.
    index : int, optional
        The view of the model to use; default the one nearest to the pose.
    D : ndarray, shape (B, H_l, W_l), float32, optional
        The distance tensor to sample (tests); default the image's (:func:`directional_distance`).

    Returns
    -------
    r : ndarray, shape (P,)
        Level pixels (``chamfer_trunc_px`` for points off the image).
    J : ndarray, shape (P, 6)
        ``d r / d xi`` for :func:`tmpl.refine.apply_increment` (omega in rad, v in m).
    """
    m = _stage_model(model, params)
    T_cam_obj = view.T_cam_base @ T_base_obj
    i = m.nearest(T_cam_obj[:3, :3], T_cam_obj[:3, 3]) if index is None else index
    P, Q = m.view(i)
    D = directional_distance(view.grads, params.chamfer_level, params) if D is None else D
    r, J = np.empty(len(P)), np.empty((len(P), 6))
    c_b = T_base_obj[:3, :3] @ model.centre + T_base_obj[:3, 3]
    _chamfer_kernel(P, Q, T_base_obj[:3, :3], T_base_obj[:3, 3], view.T_cam_base[:3, :3], view.T_cam_base[:3, 3],
                    c_b, _level_K(view.camera, params.chamfer_level), D, float(params.chamfer_trunc_px), r, J)
    return r, J


def chamfer_align(model, views, T_base_obj, params):
    """Align a pose to the images' edges by the directional chamfer distance (the module notes).

    Parameters
    ----------
    model : tmpl.refine.ContourModel
    views : sequence of tmpl.refine.CameraView
        Each with its ``T_cam_base`` (stacked residuals, one ``T_base_obj``).
    T_base_obj : ndarray, shape (4, 4)
        The start (e.g. a coarse pose).
    params : tmpl.refine.RefineParams
        ``chamfer_*`` and ``max_step_deg``, ``damping``, ``tol_rad``, ``tol_rel``.

    Returns
    -------
    T_base_obj : ndarray, shape (4, 4)
        A new array.
    """
    T = np.array(T_base_obj, dtype=np.float64)
    m = _stage_model(model, params)
    T_cb = np.ascontiguousarray(np.stack([v.T_cam_base for v in views]), dtype=np.float64)
    lvl = int(params.chamfer_level)
    Ds = tuple(directional_distance(v.grads, lvl, params) for v in views)
    K = np.stack([_level_K(v.camera, lvl) for v in views])
    scale = 1 << lvl
    _chamfer_lm_kernel(m.points, m.normals, m.count, model.centre, model.view_dirs, model.distance, T, T_cb, K, Ds,
                       float(params.chamfer_trunc_px), int(params.chamfer_iter), float(params.damping),
                       math.radians(params.max_step_deg), scale * float(params.tol_rad), scale * float(params.tol_rel))
    return T
