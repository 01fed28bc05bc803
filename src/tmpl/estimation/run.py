"""Both estimators and their fusion over a sequence of measurement steps."""

from __future__ import annotations

from .estimators import BaseEstimator, EstimatorParams, HandEstimator
from .fusion import fuse, to_base
from .types import StepEstimate

__all__ = ["StepEstimate", "run_estimation"]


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
    out = []
    for s in steps:
        e1 = base.step(s) if base else None
        e2 = hand.step(s) if hand else None
        e2b = to_base(e2, s.T_base_hand) if e2 is not None else None
        out.append(StepEstimate(s.k, s.stamp, e1, e2b, fuse(e1, e2b)))
    return out, base, hand
