"""The filters' soak: long random runs with outliers, dropouts and extreme values, checked every step.

`stress_steps` makes measurement steps that no real cell would give all at once but each of which a
`tmpl fuse` input may hold: detections missing for long stretches, wrong templates (any rotation,
positions off by up to 100 m), depths from a micrometre to 10 km, scores from 0 to 100, rotations
at and near pi, an arm that jumps.  `soak` runs both estimators and their fusion over them (as
`tmpl.estimation.run.run_estimation` does, one step at a time so that a million steps need no
memory) and checks after every step that every estimate is finite, its quaternion a unit one and
its covariances symmetric positive definite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..estimation.estimators import BaseEstimator, EstimatorParams, HandEstimator
from ..estimation.fusion import to_base
from ..estimation.run import fused_estimate
from ..estimation.kalman import chol3_s
from ..formats import Measurement, Step
from ..frames import exp_so3, make_T
from .cell import camera_looking_at, default_workspace, noisy_measurement

__all__ = ["stress_steps", "soak", "SoakReport", "check_estimate"]


def _random_rotation(rng, max_angle=np.pi):
    axis = rng.normal(size=3)
    angle = np.pi if rng.random() < 0.05 else rng.uniform(0.0, max_angle)  # exactly pi now and then
    return exp_so3(axis / np.linalg.norm(axis) * angle)


def _depth(rng):
    """Mostly a cell's depths; sometimes a micrometre to 10 cm, or 10 m to 10 km."""
    u = rng.random()
    if u < 0.05:
        return 10.0 ** rng.uniform(-6, -1)
    if u < 0.1:
        return 10.0 ** rng.uniform(1, 4)
    return rng.uniform(0.2, 2.0)


def stress_steps(workspace, n_steps, rng, outlier_rate=0.05, dropout_rate=0.3, burst_rate=1e-4):
    """Yield `n_steps` hostile but valid measurement steps (`tmpl.formats.Step`).

    Parameters
    ----------
    workspace : Workspace
    n_steps : int
    rng : numpy.random.Generator
    outlier_rate : float
        Probability that a detection is a wrong template: any rotation, position off by up to 1 m
        (100 m for one in ten), any depth (see `_depth`), any score.
    dropout_rate : float
        Probability that a camera sees nothing at a step.
    burst_rate : float
        Probability per step that every camera goes blind for 10 to 2000 steps.
    """
    T_obj = make_T(exp_so3([0.0, 0.0, np.pi / 6]), [0.6, 0.0, 0.0])
    blind = 0
    pos = T_obj[:3, 3] + [0.3, 0.3, 0.5]
    for k in range(n_steps):
        if rng.random() < 1e-3:  # the part is moved by hand: a new pose, anywhere in reach
            T_obj = make_T(_random_rotation(rng), rng.uniform(-1.0, 1.0, 3))
        if rng.random() < 1e-2:  # the arm jumps
            pos = T_obj[:3, 3] + rng.normal(size=3) * 0.8 + 1e-3
        else:
            pos = pos + rng.normal(size=3) * 0.01
        T_base_hand = camera_looking_at(pos, T_obj[:3, 3] + rng.normal(size=3) * 0.05,
                                        up=(0.0, 0.0, 1.0) if rng.random() < 0.5 else (0.0, 1.0, 0.0))
        if blind == 0 and rng.random() < burst_rate:
            blind = int(rng.integers(10, 2000))
        dets = []
        if blind:
            blind -= 1
        else:
            for name, spec in workspace.cameras.items():
                if rng.random() < dropout_rate:
                    continue
                R, t = noisy_measurement(workspace, spec, T_base_hand, T_obj, rng)
                score = 100.0
                if rng.random() < outlier_rate:
                    R = _random_rotation(rng) @ R
                    t = t + rng.uniform(-1.0, 1.0, 3) * (100.0 if rng.random() < 0.1 else 1.0)
                    t[2] = _depth(rng)
                    score = float(rng.choice([0.0, rng.uniform(0, 100), 100.0]))
                if t[2] <= 0:  # behind the camera: no detection (the reader refuses z <= 0)
                    continue
                dets.append(Measurement(name, "part", score, R, t))
        yield Step(k, 0.1 * k, T_base_hand, dets)


def check_estimate(e, where):
    """Problems of one PoseEstimate (list of str; empty when it is sound).

    Sound: finite position and quaternion, ``| |q| - 1 | < 1e-9``, covariances finite, exactly
    symmetric (the filters symmetrise every covariance they make) and positive definite (a
    Cholesky factor exists).
    """
    if e is None:
        return []
    out = []
    t, q = e.t.tolist(), e.q.tolist()
    if not all(map(math.isfinite, t + q)):
        out.append(f"{where}: non-finite pose")
    elif abs(math.sqrt(sum(x * x for x in q)) - 1.0) > 1e-9:
        out.append(f"{where}: |q| = {np.linalg.norm(e.q)!r}")
    for name, P in (("P_t", e.P_t), ("P_v", e.P_v)):
        a = P.ravel().tolist()
        if not all(map(math.isfinite, a)):
            out.append(f"{where}: {name} not finite")
            continue
        if a[1] != a[3] or a[2] != a[6] or a[5] != a[7]:  # every filter step symmetrises: exactly
            out.append(f"{where}: {name} not symmetric")
        try:
            chol3_s(a)
        except np.linalg.LinAlgError:
            out.append(f"{where}: {name} not positive definite (eigenvalues {np.linalg.eigvalsh(P)})")
    return out


@dataclass
class SoakReport:
    """What a soak found.

    Attributes
    ----------
    n_steps : int
    n_detections, n_rejected : int
        Detections given, and rejected by the gate (both estimators).
    problems : list of str
        The first problems found (at most 20), each naming the step and the estimate.
    n_problem_steps : int
    max_std_t_m, max_std_v_rad : float
        The largest position and orientation standard deviation seen.
    """

    n_steps: int = 0
    n_detections: int = 0
    n_rejected: int = 0
    problems: list = field(default_factory=list)
    n_problem_steps: int = 0
    max_std_t_m: float = 0.0
    max_std_v_rad: float = 0.0

    @property
    def ok(self):
        return self.n_problem_steps == 0


def soak(n_steps, seed=0, workspace=None, params=EstimatorParams(), progress=None, **stress):
    """Run estimators I, II and the fusion over `stress_steps`, checking every estimate of every step.

    Parameters
    ----------
    n_steps : int
    seed : int
    workspace : Workspace, optional
        Default `tmpl.sim.cell.default_workspace()` (an eye-in-hand and two fixed cameras).
    params : EstimatorParams
    progress : callable, optional
        Called with the number of steps done, every 10 000 steps.
    **stress
        Passed to `stress_steps` (outlier_rate, dropout_rate, burst_rate).

    Returns
    -------
    SoakReport
    """
    ws = workspace or default_workspace()
    base, hand = BaseEstimator(ws, params), HandEstimator(ws, params)
    rep = SoakReport()
    for s in stress_steps(ws, n_steps, np.random.default_rng(seed), **stress):
        e1, e2 = base.step(s), hand.step(s)
        e2b = to_base(e2, s.T_base_hand) if e2 is not None else None
        found = []
        for label, e in (("base", e1), ("hand", e2), ("hand in base", e2b), ("fused", fused_estimate(base, e1, e2b))):
            found += check_estimate(e, f"step {s.k}: {label}")
            if e is not None and not found:
                rep.max_std_t_m = max(rep.max_std_t_m, float(np.sqrt(np.diag(e.P_t).max())))
                rep.max_std_v_rad = max(rep.max_std_v_rad, float(np.sqrt(np.diag(e.P_v).max())))
        if found:
            rep.n_problem_steps += 1
            rep.problems += found[:20 - len(rep.problems)]
        rep.n_steps += 1
        rep.n_detections += len(s.detections)
        if progress is not None and rep.n_steps % 10000 == 0:
            progress(rep.n_steps)
    rep.n_rejected = base.filter.n_rejected + hand.filter.n_rejected
    return rep
