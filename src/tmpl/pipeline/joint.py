"""The refinements against several cameras' images at once that the :class:`~tmpl.pipeline.tracker.Tracker`
makes: the joint measurement of the fixed cameras (:func:`joint_refine`, module notes 4 of
:mod:`tmpl.pipeline.tracker`) and the tests of a held pose against its near-symmetric twins
(:func:`twin_gains`, :func:`refit_gains`; notes 6).  The refiner (:mod:`tmpl.refine`, numba) loads
where used."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..errors import InputError

__all__ = ["joint_refine", "joint_refine_params", "ScatterPool", "twin_gains", "refit_gains"]


JOINT_RESAMPLE_ITER = 2  # iterations of each further sampling of joint_refine (it starts converged)
JOINT_REPEAT_MOST = 4  # a camera's most repeats in the per-camera weighed stack (_replicated)


def joint_refine_params():
    """The joint refinement's default settings (:attr:`TrackParams.joint_refine`): level 0 only, at
    most 4 iterations (it starts from estimator I's prediction, within a few pixels), the
    refiner's other defaults."""
    from ..refine import RefineParams

    return RefineParams(levels=(0,), max_iter=4)


def joint_refine(model, views, T_base_obj, params=None, inflation=1.0, min_sigma_m=0.0, min_sigma_rad=0.0,
                 samplings=1, per_camera=False, camera_map=map, pool_scatter=None):
    """One ``T_base_obj`` refined against several cameras' images together, with its covariance.

    The refiner fits each camera's image with the contour of the training view nearest to the
    pose (:meth:`tmpl.refine.ContourModel.nearest`), a view up to half the viewpoint spacing away
    whose silhouette is not quite the one the camera sees: a bias of a few tenths of a degree
    that repeats at every step.  With `samplings` > 1 the pose is refined again that many times
    in all, each time with the views used so far excluded (the next nearest: another sampling of
    the same contour, :meth:`tmpl.refine.ContourModel.excluding`), and the poses are averaged;
    their scatter (divided by their number) joins the covariance.  On the bracket's main cell
    (steps 120, 150, 180, refined from the truth) the nearest views alone erred 0.35-0.59
    degrees, the mean of 3 samplings 0.23-0.31, of 5 0.19-0.23.

    Parameters
    ----------
    model : tmpl.refine.ContourModel
    views : sequence of tmpl.refine.CameraView
        Each with its ``T_cam_base``.
    T_base_obj : ndarray, shape (4, 4)
        The start (e.g. estimator I's prediction).
    params : tmpl.refine.RefineParams, optional
        Default :func:`joint_refine_params`.
    inflation : float
        The Gauss-Newton covariance (:func:`tmpl.refine.pose_covariance`) is scaled by its square.
    min_sigma_m, min_sigma_rad : float
        Floors of the standard deviations along the covariance's principal axes (m, rad).
    samplings : int
        Refinements averaged, each with other training views (1: the nearest only).
    per_camera : bool
        Weigh each camera by its own contour samplings' agreement (:func:`_camera_weights`):
        the residuals of a camera whose poses refined alone with different training views
        scatter more (its training views fit what it sees worse) pull less (the others' views
        are repeated in the stack, :func:`_replicated`).
    camera_map : callable
        ``camera_map(f, views)``, an iterable of ``f(view)`` in order: how the cameras' own
        refinements of `per_camera` run (e.g. a thread pool's ``map``: the refiner's kernels
        release the GIL); the built-in ``map`` by default.  The result does not depend on it.
    pool_scatter : callable, optional
        With `per_camera`: ``pool_scatter(var) -> var``, each camera's rotation scatter of this
        call (rad^2, ndarray (n_views,), one per view in order) mapped to the scatter its weight
        is drawn from (e.g. :class:`ScatterPool`: pooled with the same cameras' earlier ones).
        None: this call's alone.

    Returns
    -------
    (T_base_obj (4, 4), P_t (3, 3), P_v (3, 3)) or None
        The refined pose; the covariance of its origin's position (m^2) and of its orientation
        (rad^2, left perturbation in the base frame); None when the refinement ran out of
        correspondences or the covariance is undefined.
    """
    from ..frames import skew

    params = params or joint_refine_params()
    weights = None
    if per_camera and len(views) > 1:
        weights = _camera_weights(model, views, T_base_obj, params, samplings, camera_map, pool_scatter)
    out = _sampled(model, views, T_base_obj, params, samplings, weights, inflation)
    if out is None:
        return None
    T, C, _ = out
    # xi = (omega, v) turns about the centre c and moves it: the origin moves by v - [t - c]x omega.
    c = T[:3, :3] @ model.centre + T[:3, 3]
    A = np.hstack([-skew(T[:3, 3] - c), np.eye(3)])
    P_t, P_v = A @ C @ A.T, C[:3, :3]
    return T, _floored(P_t, min_sigma_m), _floored(P_v, min_sigma_rad)


def _sampled(model, views, T_base_obj, params, samplings, weights=None, inflation=1.0):
    """:func:`joint_refine`'s refinement and the mean over its `samplings`: ``(T_base_obj, C,
    scatter)`` with C (6, 6) the covariance of ``xi = (omega, v)`` about the part's centre (the
    Gauss-Newton one, :func:`_covariance`, plus the samplings' scatter over their number, times
    `inflation` squared) and `scatter`
    the variance of the samplings' rotations (rad^2, the trace; 0 with one), or None.  `weights`
    (one per view) repeat each view in the stacked refinement in proportion (:func:`_replicated`)."""
    from ..frames import log_so3
    from ..refine import refine_pose

    stacked = views if weights is None else _replicated(views, weights)

    def refine(m, T, p):
        return refine_pose(m, stacked, T, p)

    res = refine(model, T_base_obj, params)
    if res.n_inliers < params.min_points:
        return None
    T = res.T_base_obj
    C = _covariance(model, views, T, params, weights)
    if C is None:
        return None
    scatter = 0.0
    if samplings > 1:
        # xi of each sampling's pose from the first, about the part's centre (apply_increment's)
        c0 = T[:3, :3] @ model.centre + T[:3, 3]
        xis, used, m = [np.zeros(6)], set(), model
        again = replace(params, max_iter=min(params.max_iter, JOINT_RESAMPLE_ITER))  # from T: a few tenths of a degree
        for _ in range(samplings - 1):
            used |= {m.nearest(*_rt(v.T_cam_base @ res.T_base_obj)) for v in views}
            m = model.excluding(used)
            res = refine(m, T, again)
            if res.n_inliers < params.min_points:
                continue
            Ti = res.T_base_obj
            xis.append(np.r_[log_so3(Ti[:3, :3] @ T[:3, :3].T), Ti[:3, :3] @ model.centre + Ti[:3, 3] - c0])
        xis = np.array(xis)
        if len(xis) > 1:
            S = np.cov(xis.T)
            C = C + S / len(xis)
            scatter = float(np.trace(S[:3, :3]))
        T = _moved(T, xis.mean(0), model.centre)
    # The samplings' scatter is inflated with the rest: it measures how much the contour's views
    # move the pose, a part of the error the Gauss-Newton covariance does not see, not all of it.
    C = C * inflation ** 2
    return T, C, scatter


def _covariance(model, views, T, params, weights=None):
    """The Gauss-Newton covariance (6, 6) of `T` (:func:`tmpl.refine.pose_covariance`, all views
    stacked), or with `weights` each view's information (its own) times its weight, summed and
    inverted: a view weighed ``a`` counts as one whose residuals scatter ``1 / sqrt(a)`` times
    more.  None where undefined."""
    from ..refine import pose_covariance

    level = min(params.levels)
    if weights is None:
        return pose_covariance(model, views, T, params, level=level)[0]
    H = np.zeros((6, 6))
    for v, a in zip(views, weights):
        C, _ = pose_covariance(model, [v], T, params, level=level)
        if C is None:
            return None
        H += a * np.linalg.inv(C)
    try:
        C = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    return 0.5 * (C + C.T)


def _moved(T, xi, centre):
    """`T` turned by ``xi[:3]`` (rad, base frame) about the part's centre and the centre moved by
    ``xi[3:]`` (m)."""
    from ..frames import exp_so3

    c = T[:3, :3] @ centre + T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = exp_so3(xi[:3]) @ T[:3, :3]
    out[:3, 3] = c + xi[3:] - out[:3, :3] @ centre
    return out


def _camera_weights(model, views, T_base_obj, params, samplings, camera_map=map, pool=None):
    """Each camera's weight in the joint refinement (:func:`joint_refine`'s `per_camera`): the
    camera alone is refined from `T_base_obj` with its nearest training views and the next
    nearest (:func:`_sampled`, `samplings` of them, at least 3), and weighed by the inverse of
    the variance of those poses' rotations (through `pool` where given: :func:`joint_refine`'s
    `pool_scatter`), the least scattered camera's weight 1; all 1 where a camera fails or none
    scatters.  The cameras' refinements run through `camera_map`."""
    var = []
    for out in list(camera_map(lambda v: _sampled(model, [v], T_base_obj, params, max(samplings, 3)), views)):
        if out is None:
            return None
        var.append(out[2])
    var = np.array(var)
    if pool is not None:
        var = np.asarray(pool(var), float)
    if not np.all(var > 0):
        return None
    return var.min() / var


class ScatterPool:
    """Each fixed camera's contour-sampling scatter pooled over its recent joint measurements
    (:attr:`tmpl.pipeline.tracker.TrackParams.joint_weight_steps`): the weight of a camera in the
    joint refinement (:func:`_camera_weights`) is drawn from the median of its last `steps`
    scatters instead of this step's alone.

    A variance from 3-5 samplings is itself a noisy estimate (``n - 1`` degrees of freedom: its
    relative standard deviation is ``sqrt(2 / (n - 1))``, 70-100 %), and the weights, replicated
    to whole views (:func:`_replicated`), turn that noise into a choice between near-alike poses:
    on T-LESS obj 05 seed 1 the torso camera's weight flipped between about 0.85 and 0.13 from
    one joint measurement to the next, and the joint pose with it between 0.55 and 1.4 degrees
    off (the left camera alone, which the low weight lets dominate, 1.47).  A fixed camera sees a
    part at rest the same way at every step, so its fit's scatter is a property of its view that
    several steps estimate better than one; the median keeps one wild step from moving it.

    Parameters
    ----------
    steps : int
        Scatters kept per camera (1: this step's alone, as without the pool).
    """

    def __init__(self, steps):
        if not (isinstance(steps, (int, np.integer)) and steps >= 1):
            raise InputError(f"joint_weight_steps: expected an integer >= 1, got {steps!r}")
        self.steps = int(steps)
        self.history = {}

    def clear(self):
        """Forget every camera's scatters (a restarted track)."""
        self.history = {}

    def for_cameras(self, names):
        """``pool(var) -> var`` for :func:`joint_refine`'s `pool_scatter`, the views being the
        cameras `names` in order: each camera's scatter of this call joins its history, and the
        median of its last `steps` is returned."""
        def pool(var):
            var = np.asarray(var, float)
            if var.shape != (len(names),):
                raise ValueError(f"ScatterPool: {var.shape[0] if var.ndim else 0} scatters for {len(names)} cameras")
            out = []
            for n, v in zip(names, var):
                h = self.history.setdefault(n, [])
                h.append(float(v))
                del h[:-self.steps]
                out.append(float(np.median(h)))
            return np.array(out)
        return pool


def _replicated(views, weights, most=JOINT_REPEAT_MOST):
    """`views` each repeated in proportion to its weight (the least weighed once, at most `most`
    times), for the refiner's stacked residuals (:func:`tmpl.refine.refine_pose`: its kernel,
    one robust scale for all)."""
    n = np.clip(np.round(np.asarray(weights, float) / min(weights)), 1, most).astype(int)
    return [v for v, k in zip(views, n) for _ in range(k)]


def _rt(T):
    return T[:3, :3], T[:3, 3]


def _floored(P, sigma):
    """A symmetric covariance whose principal standard deviations are at least `sigma`."""
    w, V = np.linalg.eigh(0.5 * (P + P.T))
    P = (V * np.maximum(w, sigma * sigma)) @ V.T
    return 0.5 * (P + P.T)


def twin_gains(model, views, T_base_obj, twins, radius_px=2.5, min_distinct=3, camera_map=map):
    """How much better the images confirm each near-symmetric twin of a pose than the pose itself,
    where the poses differ.

    A pose and its twin ``T_base_obj @ S`` project nearly the same contour (that is what makes it a
    twin: the flange's bolt holes land on bolt holes), so the share of the whole contour each
    confirms is decided by the few points that differ (the flange's notch: 4 of 128) and drowned
    by the sampling of the training views nearest to each (the two poses see the part from
    directions 60 degrees apart, so their contour points are different samples: in the flange's
    cell, at steps 40-180, a wrong twin placed at the truth's exact turn confirmed more of its
    contour in the left camera than the true pose at all 8 steps tested, and 6 of 8 when each was
    refined).  Only the distinctive points count here (:func:`tmpl.refine.distinctive_shares`):
    every pair of hypotheses (the pose and its twins) is compared in every camera that has enough
    of them, each hypothesis scores the mean of its share less the other's over its pairs (a round
    robin: two wrong twins of the flange differ at the notch as much as a wrong twin and the truth
    do, and a held wrong twin compared with the others alone switched to another wrong one in 2
    of 5 tests), and the gain of a twin is half its score less the pose's (with one twin: its
    distinctive share less the pose's, averaged over the cameras).

    Parameters
    ----------
    model : tmpl.refine.ContourModel
    views : list of tmpl.refine.CameraView
    T_base_obj : ndarray, shape (4, 4)
        The held pose (refined against `views`).
    twins : ndarray, shape (n, 4, 4)
        ``T_obj_obj``.
    radius_px, min_distinct :
        Of :func:`tmpl.refine.distinctive_shares`.
    camera_map : callable
        ``camera_map(f, views)``: how each camera's comparisons run (:func:`joint_refine`'s); the
        result does not depend on it.

    Returns
    -------
    gains : ndarray, shape (n,)
        NaN for a twin that no camera tells from any other hypothesis.
    """
    from ..refine import distinctive_shares

    poses = [T_base_obj] + [T_base_obj @ S for S in twins]
    n = len(poses)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    shares = list(camera_map(lambda v: [distinctive_shares(model, v, poses[i], poses[j], radius_px=radius_px,
                                                           min_distinct=min_distinct) for i, j in pairs], views))
    diff = [[] for _ in range(n)]
    for q, (i, j) in enumerate(pairs):
        for per_view in shares:  # each pair's cameras in turn, as the means add them up
            a, b = per_view[q]
            if a == a:
                diff[i].append(a - b)
                diff[j].append(b - a)
    score = np.array([np.mean(d) if d else np.nan for d in diff])
    return 0.5 * (score[1:] - (score[0] if score[0] == score[0] else 0.0))


def refit_gains(model, views, T_base_obj, twins, min_cameras=2):
    """How much better the images confirm each near-symmetric twin of a pose than the pose itself,
    each refined on its own, over their whole outlines: the test of :meth:`Tracker._test_twins`
    where :func:`twin_gains` finds no distinctive points.

    T-LESS obj 05's half-turn moves its surface by 0.3 mm on average and 6 mm at most, the
    points that move most lying inside the outline: projected, the pose and its twin differ by
    less than a pixel all round the outline, so no camera has distinctive points, and the
    interior (polar) points mislead (T-LESS seed 1, every 10th step, the whole model's distinctive
    points: the torso camera preferred the twin at 19 of 20 steps, the left the truth at 20).  Each
    hypothesis refined against every view converges to its own fit, and the share of the
    outline each confirms there is higher for the truth in most cameras (seed 1, the truth
    against its twin at every 10th step: the left camera 20 of 20 steps, the torso 18, the hand
    8; never two cameras for the twin); a twin's gain counts only where `min_cameras` prefer it.

    Parameters
    ----------
    model : tmpl.refine.ContourModel
    views : list of tmpl.refine.CameraView
    T_base_obj : ndarray, shape (4, 4)
        The held pose (refined against `views`).
    twins : ndarray, shape (n, 4, 4)
        ``T_obj_obj``.
    min_cameras : int

    Returns
    -------
    gains : ndarray, shape (n,)
        Mean over the views of the twin's confirmed share less the pose's; NaN where fewer than
        `min_cameras` views prefer the twin.
    """
    from ..refine import confirmed_share, refine_pose

    held = np.array([confirmed_share(model, v, T_base_obj) for v in views])
    out = np.full(len(twins), np.nan)
    for i, S in enumerate(twins):
        T = refine_pose(model, views, T_base_obj @ S).T_base_obj
        d = np.array([confirmed_share(model, v, T) for v in views]) - held
        if (d > 0).sum() >= min_cameras:
            out[i] = float(d.mean())
    return out
