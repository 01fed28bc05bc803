"""Pose errors and recalls of the BOP benchmark, to bop_toolkit's definitions.

Errors (Hodaň et al., "BOP challenge 2020 on 6D object localization", ECCVW 2020, Sec. 2.2; bop_toolkit
``pose_error.py``):

- VSD, visible surface discrepancy: the share of the visible surface (estimated or true) whose distance
  to the camera differs by ``tau`` or more between the two renders, with visibility from the test
  depth at tolerance ``delta``;
- MSSD, maximum symmetry-aware surface distance: ``min_S max_x ||T_est x - T_gt S x||`` (metres);
- MSPD, maximum symmetry-aware projection distance: the same in the image (pixels);
- ADD / ADD-S (Hinterstoisser et al., ACCV 2012): the mean model-point distance, for symmetric parts
  to the closest point;
- RE / TE: rotation angle (degrees) and translation distance.

Recall (bop_toolkit ``pose_matching.py``, ``score.py``): per image and object, the estimates, ranked by
score, are greedily matched to not yet matched *valid* ground truths whose error is below the
threshold, each to the one with the lowest error; recall = matched valid ground truths / valid ground
truths.  Under BOP19 (``visib_gt_min = -1``) the valid ground truths of an object in an image are its
``inst_count`` most visible instances (the targets file counts instances at least 10% visible).

Metres inside; the errors JSON that bop_toolkit writes is in mm and is produced by
:mod:`tmpl.dataset.evaluate`.
"""

from __future__ import annotations

import math

import numpy as np

from ..frames import exp_so3

__all__ = ["symmetry_transforms", "mssd", "mspd", "add", "adi", "re_deg", "te", "vsd", "dist_image",
           "overlapping_sphere_projections", "match_poses", "valid_gt_mask", "localization_scores",
           "bop_thresholds"]


def bop_thresholds(start, stop, step):
    """BOP's threshold grid, ``np.arange(start, stop, step)`` exactly as bop_toolkit builds it.

    The BOP19 grids are ``bop_thresholds(0.05, 0.51, 0.05)`` (VSD tau and threshold, MSSD in
    diameters) and ``bop_thresholds(5, 51, 5)`` (MSPD, pixels at 640 px width).
    """
    return [float(v) for v in np.arange(start, stop, step)]


def symmetry_transforms(info, max_sym_disc_step=0.01):
    """The symmetry transformations of a model, as bop_toolkit's ``get_symmetry_transformations``.

    The identity and the discrete symmetries, each composed with the continuous ones discretised into
    ``n = ceil(pi / max_sym_disc_step)`` rotations ``i * 2 pi / n``, ``i = 0..n-1`` (so the point
    farthest from the axis travels at most ``max_sym_disc_step`` diameters per step).

    Parameters
    ----------
    info : tmpl.dataset.bop.ModelInfo
    max_sym_disc_step : float

    Returns
    -------
    S : ndarray, shape (K, 4, 4)
        ``T_obj_obj`` (m), identity first.
    """
    disc = [np.eye(4)] + [np.asarray(T, float) for T in info.symmetries_discrete]
    cont = []
    for axis, offset in info.symmetries_continuous:
        axis = np.asarray(axis, float) / np.linalg.norm(axis)
        n = int(np.ceil(np.pi / max_sym_disc_step))
        for i in range(n):
            T = np.eye(4)
            T[:3, :3] = exp_so3(axis * (i * 2.0 * np.pi / n))
            T[:3, 3] = offset - T[:3, :3] @ offset  # rotation about the line through offset
            cont.append(T)
    if not cont:
        return np.array(disc)
    return np.array([C @ D for D in disc for C in cont])


def _pts_in_cam(pts, R, t):
    return pts @ np.asarray(R).T + np.asarray(t).reshape(1, 3)


def _sym_gt_poses(R_gt, t_gt, syms):
    """``T_gt @ S`` for every symmetry: rotations (K, 3, 3), translations (K, 3)."""
    R = np.einsum("ij,kjl->kil", R_gt, syms[:, :3, :3])
    t = syms[:, :3, 3] @ np.asarray(R_gt).T + np.asarray(t_gt).reshape(1, 3)
    return R, t


def _max_dist_over_syms(a, pts, R_s, t_s, project=None, chunk=64):
    best = np.inf
    for k in range(0, len(R_s), chunk):
        b = np.einsum("nj,kij->kni", pts, R_s[k:k + chunk]) + t_s[k:k + chunk, None, :]
        if project is not None:
            b = project(b)
        best = min(best, float(np.linalg.norm(a[None] - b, axis=2).max(axis=1).min()))
    return best


def mssd(R_est, t_est, R_gt, t_gt, pts, syms):
    """Maximum symmetry-aware surface distance.

    Parameters
    ----------
    R_est, R_gt : array_like, shape (3, 3)
        ``R_cam_obj`` estimated and true.
    t_est, t_gt : array_like, shape (3,)
        ``t_cam_obj`` (m).
    pts : ndarray, shape (N, 3)
        Model points, object frame (m).
    syms : ndarray, shape (K, 4, 4)
        From :func:`symmetry_transforms` (identity included).

    Returns
    -------
    float
        ``min_S max_x ||T_est x - T_gt S x||`` (m).
    """
    R_s, t_s = _sym_gt_poses(np.asarray(R_gt, float), t_gt, syms)
    return _max_dist_over_syms(_pts_in_cam(pts, R_est, t_est), pts, R_s, t_s)


def _projector(K):
    K = np.asarray(K, float)

    def project(p):
        q = p @ K.T
        return q[..., :2] / q[..., 2:3]
    return project


def mspd(R_est, t_est, R_gt, t_gt, K, pts, syms):
    """Maximum symmetry-aware projection distance (pixels).

    Parameters as :func:`mssd`, and `K` (3, 3) the image's intrinsics.
    """
    project = _projector(K)
    R_s, t_s = _sym_gt_poses(np.asarray(R_gt, float), t_gt, syms)
    return _max_dist_over_syms(project(_pts_in_cam(pts, R_est, t_est)), pts, R_s, t_s, project)


def add(R_est, t_est, R_gt, t_gt, pts):
    """ADD: mean distance between corresponding model points (m)."""
    d = _pts_in_cam(pts, R_est, t_est) - _pts_in_cam(pts, R_gt, t_gt)
    return float(np.linalg.norm(d, axis=1).mean())


def adi(R_est, t_est, R_gt, t_gt, pts):
    """ADD-S (ADI): mean distance from each true model point to the nearest estimated one (m)."""
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(_pts_in_cam(pts, R_est, t_est)).query(_pts_in_cam(pts, R_gt, t_gt), k=1)
    return float(dist.mean())


def re_deg(R_est, R_gt):
    """Rotation error (degrees): the angle of ``R_est R_gt^-1``, as bop_toolkit computes it."""
    c = 0.5 * (np.trace(np.asarray(R_est) @ np.linalg.inv(R_gt)) - 1.0)
    return math.degrees(math.acos(min(1.0, max(-1.0, float(c)))))


def te(t_est, t_gt):
    """Translation error ``||t_gt - t_est||`` (the translations' unit)."""
    return float(np.linalg.norm(np.asarray(t_gt, float).reshape(3) - np.asarray(t_est, float).reshape(3)))


def overlapping_sphere_projections(radius, p1, p2):
    """Whether the images of two spheres of `radius` at centres `p1`, `p2` (camera frame) overlap.

    bop_toolkit's approximation (its VSD shortcut: no overlap gives VSD = 1 without rendering).
    """
    p1, p2 = np.asarray(p1, float).reshape(3), np.asarray(p2, float).reshape(3)
    if p1[2] == 0 or p2[2] == 0:
        return False
    d = np.linalg.norm(p1[:2] / p1[2] - p2[:2] / p2[2])
    return bool(d < radius * (1.0 / p1[2] + 1.0 / p2[2]))


def dist_image(depth, K):
    """Distance from the camera centre per pixel, (H, W) float64, from a z-depth image (same unit).

    Pixel ``(x, y)`` (centre at integer coordinates) holds ``depth * ||((x - cx) / fx, (y - cy) / fy, 1)||``.
    """
    h, w = depth.shape
    xs = (np.arange(w) - K[0, 2]) / np.float64(K[0, 0])
    ys = (np.arange(h) - K[1, 2]) / np.float64(K[1, 1])
    d = depth.astype(np.float64)
    return np.sqrt((xs[None, :] * d) ** 2 + (ys[:, None] * d) ** 2 + d ** 2)


def _visible(d_test, d_model, delta):
    """BOP19 visibility: the model is visible where it is not behind the test surface by more than
    `delta`, or where the test depth is missing (float32 difference, as bop_toolkit)."""
    diff = d_model.astype(np.float32) - d_test.astype(np.float32)
    return ((diff <= delta) | (d_test == 0)) & (d_model > 0)


def vsd(depth_test, depth_est, depth_gt, K, delta, taus, diameter):
    """Visible surface discrepancy for each tolerance in `taus` (step cost, normalised by diameter).

    Parameters
    ----------
    depth_test : ndarray, shape (H, W)
        The test image's depth, 0 where missing.
    depth_est, depth_gt : ndarray, shape (H, W)
        The model rendered at the estimated and the true pose, 0 off the model.
    K : ndarray, shape (3, 3)
    delta : float
        Visibility tolerance.
    taus : sequence of float
        Misalignment tolerances, in diameters.
    diameter : float
        The model's diameter.  The depths, `delta` and `diameter` share one unit (the evaluation uses
        millimetres, as bop_toolkit does, so the float32 visibility test rounds alike).

    Returns
    -------
    list of float
        One error in [0, 1] per tau (1 when neither pose shows any visible surface).
    """
    d_test, d_gt, d_est = (dist_image(d, K) for d in (depth_test, depth_gt, depth_est))
    vis_gt = _visible(d_test, d_gt, delta)
    vis_est = _visible(d_test, d_est, delta) | (vis_gt & (d_est > 0))
    inter = vis_gt & vis_est
    union = int((vis_gt | vis_est).sum())
    if union == 0:
        return [1.0] * len(taus)
    dists = np.abs(d_gt[inter] - d_est[inter]) / diameter
    comp = union - int(inter.sum())
    return [float((np.sum(dists >= tau) + comp) / float(union)) for tau in taus]


def match_poses(errs, thresholds, gt_valid):
    """Greedy matching of one image's estimates of one object to its ground truths (bop_toolkit).

    Parameters
    ----------
    errs : list of dict
        ``{"est_id", "score", "errors": {gt_id: [e, ...]}}`` (one error element per threshold).
    thresholds : sequence of float
        An estimate matches a ground truth when every error element is strictly below its threshold.
    gt_valid : sequence of bool
        Per gt_id of the image: whether it may be matched.

    Returns
    -------
    list of dict
        ``{"est_id", "gt_id", "score", "error"}`` per match, in order of decreasing score; each
        estimate takes the valid, unmatched ground truth with the lowest error (all elements lower).
    """
    matched, out = set(), []
    for e in sorted(errs, key=lambda e: e["score"], reverse=True):  # stable: ties keep file order
        best_gt, best = -1, list(thresholds)
        for gt_id, err in e["errors"].items():
            if not gt_valid[gt_id] or gt_id in matched:
                continue
            if all(err[i] < best[i] for i in range(len(thresholds))):
                best_gt, best = gt_id, err
        if best_gt >= 0:
            matched.add(best_gt)
            out.append({"est_id": e["est_id"], "gt_id": best_gt, "score": e["score"], "error": best})
    return out


def valid_gt_mask(gt_obj_ids, visib_fracts, inst_counts, visib_gt_min=-1.0):
    """Which ground truths of an image count (BOP19: the `inst_count` most visible of each target).

    Parameters
    ----------
    gt_obj_ids : sequence of int
        Per gt_id.
    visib_fracts : sequence of float
        Per gt_id.
    inst_counts : dict
        ``{obj_id: inst_count}`` of the image's targets.
    visib_gt_min : float
        Negative (BOP19): the `inst_count` most visible instances (ties by gt_id); otherwise every
        instance of a target object with ``visib_fract >= visib_gt_min``.

    Returns
    -------
    list of bool
    """
    if visib_gt_min >= 0:
        return [o in inst_counts and v >= visib_gt_min for o, v in zip(gt_obj_ids, visib_fracts)]
    left = dict(inst_counts)
    valid = [False] * len(gt_obj_ids)
    for gt_id in sorted(range(len(gt_obj_ids)), key=lambda i: visib_fracts[i], reverse=True):
        o = gt_obj_ids[gt_id]
        if left.get(o, 0) > 0:
            valid[gt_id] = True
            left[o] -= 1
    return valid


def localization_scores(gt_records):
    """Recall overall and per object (bop_toolkit ``calc_localization_scores``, ``n_top = -1``).

    Parameters
    ----------
    gt_records : iterable of (obj_id, valid, matched)
        One per ground-truth instance of the evaluated images.

    Returns
    -------
    recall : float
        Matched valid instances over valid instances (0 when there are none).
    obj_recalls : dict
        ``{obj_id: recall}`` for each object with a valid instance.
    counts : dict
        ``{obj_id: (matched, valid)}``.
    """
    counts = {}
    for obj_id, valid, matched in gt_records:
        if valid:
            tp, n = counts.get(obj_id, (0, 0))
            counts[obj_id] = (tp + bool(matched), n + 1)
    tps = sum(c[0] for c in counts.values())
    total = sum(c[1] for c in counts.values())
    return (tps / float(total) if total else 0.0,
            {o: tp / float(n) for o, (tp, n) in sorted(counts.items())}, counts)
