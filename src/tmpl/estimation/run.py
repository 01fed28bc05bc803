"""Both estimators and their fusion over a sequence of measurement steps."""

from __future__ import annotations

from dataclasses import dataclass

from .estimators import BaseEstimator, EstimatorParams, HandEstimator
from .fusion import fuse, to_base

__all__ = ["StepEstimate", "run_estimation"]


@dataclass
class StepEstimate:
    """The three estimates of ``T_base_obj`` at one step (each a PoseEstimate or None)."""

    k: int
    stamp: float
    base: object
    hand: object
    fused: object

    def as_dict(self):
        return {key: (None if e is None else e.as_tuple())
                for key, e in (("base", self.base), ("hand", self.hand), ("fused", self.fused))}


def run_estimation(steps, workspace, params=EstimatorParams(), obj=None):
    """Run estimator I, estimator II and the fusion over `steps`.

    Parameters
    ----------
    steps : list of tmpl.formats.Step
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
