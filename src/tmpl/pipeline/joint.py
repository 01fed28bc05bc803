"""The refinements against several cameras' images at once that the :class:`~tmpl.pipeline.tracker.Tracker`
makes: the joint measurement of the fixed cameras (:func:`joint_refine`, module notes 4 of
:mod:`tmpl.pipeline.tracker`) and the tests of a held pose against its near-symmetric twins
(:func:`twin_gains`, :func:`refit_gains`; notes 6).  The refiner (:mod:`tmpl.refine`, numba) loads
where used."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

__all__ = ["joint_refine", "joint_refine_params", "twin_gains", "refit_gains"]


JOINT_RESAMPLE_ITER = 2  # iterations of each further sampling of joint_refine (it starts converged)


def joint_refine_params():
    """The joint refinement's default settings (:attr:`TrackParams.joint_refine`): level 0 only, at
    most 4 iterations (it starts from estimator I's prediction, within a few pixels), the
    refiner's other defaults."""
    from ..refine import RefineParams

    return RefineParams(levels=(0,), max_iter=4)


def joint_refine(model, views, T_base_obj, params=None, inflation=1.0, min_sigma_m=0.0, min_sigma_rad=0.0,
                 samplings=1):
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

    Returns
    -------
    (T_base_obj (4, 4), P_t (3, 3), P_v (3, 3)) or None
        The refined pose; the covariance of its origin's position (m^2) and of its orientation
        (rad^2, left perturbation in the base frame); None when the refinement ran out of
        correspondences or the covariance is undefined.
    """
    from ..frames import exp_so3, log_so3, skew
    from ..refine import pose_covariance, refine_pose

    params = params or joint_refine_params()
    res = refine_pose(model, views, T_base_obj, params)
    if res.n_inliers < params.min_points:
        return None
    T = res.T_base_obj
    C, _ = pose_covariance(model, views, T, params, level=min(params.levels))
    if C is None:
        return None
    C = C * inflation ** 2
    if samplings > 1:
        # xi of each sampling's pose from the first, about the part's centre (apply_increment's)
        c0 = T[:3, :3] @ model.centre + T[:3, 3]
        xis, used, m = [np.zeros(6)], set(), model
        again = replace(params, max_iter=min(params.max_iter, JOINT_RESAMPLE_ITER))  # from T: a few tenths of a degree
        for _ in range(samplings - 1):
            used |= {m.nearest(*_rt(v.T_cam_base @ res.T_base_obj)) for v in views}
            m = model.excluding(used)
            res = refine_pose(m, views, T, again)
            if res.n_inliers < params.min_points:
                continue
            Ti = res.T_base_obj
            xis.append(np.r_[log_so3(Ti[:3, :3] @ T[:3, :3].T), Ti[:3, :3] @ model.centre + Ti[:3, 3] - c0])
        xis = np.array(xis)
        mean = xis.mean(0)
        if len(xis) > 1:
            C = C + np.cov(xis.T) / len(xis)
        T_new = np.eye(4)
        T_new[:3, :3] = exp_so3(mean[:3]) @ T[:3, :3]
        T_new[:3, 3] = c0 + mean[3:] - T_new[:3, :3] @ model.centre
        T = T_new
    # xi = (omega, v) turns about the centre c and moves it: the origin moves by v - [t - c]x omega.
    c = T[:3, :3] @ model.centre + T[:3, 3]
    A = np.hstack([-skew(T[:3, 3] - c), np.eye(3)])
    P_t, P_v = A @ C @ A.T, C[:3, :3]
    return T, _floored(P_t, min_sigma_m), _floored(P_v, min_sigma_rad)


def _rt(T):
    return T[:3, :3], T[:3, 3]


def _floored(P, sigma):
    """A symmetric covariance whose principal standard deviations are at least `sigma`."""
    w, V = np.linalg.eigh(0.5 * (P + P.T))
    P = (V * np.maximum(w, sigma * sigma)) @ V.T
    return 0.5 * (P + P.T)


def twin_gains(model, views, T_base_obj, twins, radius_px=2.5, min_distinct=3):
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

    Returns
    -------
    gains : ndarray, shape (n,)
        NaN for a twin that no camera tells from any other hypothesis.
    """
    from ..refine import distinctive_shares

    poses = [T_base_obj] + [T_base_obj @ S for S in twins]
    n = len(poses)
    diff = [[] for _ in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            for v in views:
                a, b = distinctive_shares(model, v, poses[i], poses[j], radius_px=radius_px, min_distinct=min_distinct)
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
