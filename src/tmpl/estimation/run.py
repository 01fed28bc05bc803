"""Both estimators and their fusion over a sequence of measurement steps."""

from __future__ import annotations

import numpy as np

from .estimators import BaseEstimator, EstimatorParams, HandEstimator, _turn
from .fusion import fuse, robust_fuse, to_base, to_hand
from .types import StepEstimate

__all__ = ["StepEstimate", "run_estimation", "Reconciler", "step_estimate", "kinematics", "turn_estimators", "fused_estimate"]


class Reconciler:
    """Keeps estimates I and II consistent (``EstimatorParams.reconcile_after``).

    After each step: the squared Mahalanobis distance between estimate I (the fixed cameras'
    robust fusion, :meth:`BaseEstimator.consensus`, whose covariance counts their persistent
    errors: the stacked filter's, confident after a hundred steps of one camera's repeated error,
    would call an estimate II a few degrees from a biased camera inconsistent) and estimate II
    mapped into the base frame, with their covariances summed (6 dof); when it exceeds ``gate_chi2`` for
    ``reconcile_after`` consecutive steps, the estimator whose orientation covariance has the larger
    trace (estimator I's stacked filter's, the one that restarts, against estimate II's in the base
    frame) restarts from the other's estimate (estimator II from the consensus; mapped into its
    frame, with its covariances and the arm's kinematic error, :func:`kinematics`).  The
    consensus's covariance judges the disagreement, not which filter restarts: since session 10 it
    is its robust fusion's honest one (the sandwich, :func:`tmpl.estimation.fusion.robust_fuse`),
    several times the t's information it was before, and compared with estimate II's it restarted
    flange seed 1's estimator I from estimate II at two more steps (estimate I's median NEES 6.3
    against 4.3, ``tmpl fuse`` over session 9's measurements); the stacked filters' own
    covariances chose as before there.  Without
    it, an estimator that started on a wrong template (a near-symmetric flip of the part) keeps
    gating in measurements that agree with its mistake, and the fusion averages the two.
    """

    def __init__(self, params):
        self.params, self.disagree, self.n_resets = params, 0, 0

    def __call__(self, base, hand, T_base_hand):
        p = self.params
        if not (p.reconcile_after and base and hand and base.filter.ready and hand.filter.ready):
            return
        kin = kinematics(hand.ws)
        e1, e2 = base.consensus(), to_base(hand.filter.estimate(), T_base_hand, kin)
        d2 = base.filter.distances_to(e1, [(e2.t, e2.q, e2.P_t, e2.P_v)])[0]
        self.disagree = self.disagree + 1 if d2 > p.gate_chi2 else 0
        if self.disagree < p.reconcile_after:
            return
        self.disagree = 0
        self.n_resets += 1
        if np.trace(base.filter.estimate().P_v) >= np.trace(e2.P_v):
            base.filter.reset(e2)
        else:
            hand.filter.reset(to_hand(e1, T_base_hand, kin))


def turn_estimators(base, hand, S):
    """Turn the part held by both estimators (and estimator I's per-camera filters) by ``S =
    T_obj_obj`` (4, 4) in its own frame: ``T <- T @ S``, covariances kept (a left perturbation is
    unchanged by a turn on the right)."""
    if base is not None:
        base.turn(S)
    if hand is not None:
        _turn(hand.filter, S)


def kinematics(workspace):
    """The arm's kinematic error std ``(sigma_t (3,), sigma_v (3,))`` of a workspace, or None when exact."""
    if not (np.any(workspace.kinematics_t) or np.any(workspace.kinematics_v)):
        return None
    return workspace.kinematics_t, workspace.kinematics_v


def step_estimate(step, base, hand):
    """The StepEstimate (I, II in the base frame, fused) of the estimators after `step`: estimate II
    mapped through the arm's kinematics carries their error's covariance (:func:`kinematics`)."""
    e1 = base.filter.estimate() if base else None
    e2 = hand.filter.estimate() if hand else None
    e2b = to_base(e2, step.T_base_hand, kinematics(hand.ws)) if e2 is not None else None
    return StepEstimate(step.k, step.stamp, e1, e2b, fused_estimate(base, e1, e2b))


def fused_estimate(base, e1, e2b):
    """The fused ``T_base_obj``: with ``EstimatorParams.consensus_dof`` finite, the robust fusion
    (:func:`tmpl.estimation.fusion.robust_fuse`) of each fixed camera's own estimate (with its
    persistent error, :meth:`BaseEstimator.camera_estimates`) and estimate II; else, or before any
    fixed camera has one, the paper's inverse-covariance fusion of estimates I and II."""
    dof = base.params.consensus_dof if base is not None else float("inf")
    sources = base.camera_estimates() if base is not None and np.isfinite(dof) else []
    if not sources:
        return fuse(e1, e2b)
    return robust_fuse(sources + ([] if e2b is None else [e2b]), dof)


def run_estimation(steps, workspace, params=EstimatorParams(), obj=None):
    """Run estimator I, estimator II and the fusion over `steps`.

    Parameters
    ----------
    steps : list of tmpl.estimation.types.Step
    workspace : tmpl.workspace.Workspace
    params : EstimatorParams
    obj : str, optional
        Track only this object's detections (default: every detection).

    Returns
    -------
    estimates : list of StepEstimate
        One per step, all in the base frame.
    base, hand : BaseEstimator, HandEstimator or None
        The estimators (for their rejection counts).
    """
    base = BaseEstimator(workspace, params, obj) if workspace.fixed else None
    hand = HandEstimator(workspace, params, obj) if workspace.hand else None
    reconcile = Reconciler(params)
    out = []
    for s in steps:
        for est in (base, hand):
            if est is not None:
                est.step(s)
        reconcile(base, hand, s.T_base_hand)
        if s.twin is not None:
            turn_estimators(base, hand, s.twin)
        out.append(step_estimate(s, base, hand))
    return out, base, hand
