"""The filters' soak (tmpl.sim.stress): hostile random runs, every estimate of every step checked.

The full 10^6-step soak is `scripts/soak_filters.py --steps 1000000`; here 1 000 steps (quick) and
10^5 steps (slow), and the check itself is shown to catch what it is meant to catch.
"""

import numpy as np
import pytest

from tmpl.estimation import kalman
from tmpl.estimation.estimators import PoseEstimate
from tmpl.sim.cell import default_workspace
from tmpl.sim.stress import check_estimate, soak, stress_steps


def _sound():
    return PoseEstimate(np.zeros(3), np.array([1.0, 0, 0, 0]), np.eye(3) * 1e-4, np.eye(3) * 1e-4)


def test_the_check_catches_nan_asymmetry_indefiniteness_and_non_unit_quaternions():
    assert check_estimate(_sound(), "x") == []
    e = _sound()
    e.t[1] = np.nan
    assert check_estimate(e, "x") == ["x: non-finite pose"]
    e = _sound()
    e.q = e.q * (1 + 1e-6)
    assert "|q|" in check_estimate(e, "x")[0]
    e = _sound()
    e.P_t[0, 1] = 1e-20
    assert check_estimate(e, "x") == ["x: P_t not symmetric"]
    e = _sound()
    e.P_v[2, 2] = -1e-9
    assert check_estimate(e, "x")[0].startswith("x: P_v not positive definite")
    e = _sound()
    e.P_v[0, 0] = np.inf
    assert check_estimate(e, "x") == ["x: P_v not finite"]


def test_stress_steps_hold_what_the_soak_promises():
    steps = list(stress_steps(default_workspace(), 3000, np.random.default_rng(1), outlier_rate=0.2))
    dets = [d for s in steps for d in s.detections]
    depths = np.array([d.t_cam_obj[2] for d in dets])
    assert depths.min() > 0 and depths.min() < 1e-3 and depths.max() > 100
    assert {0.0, 100.0} <= {d.score for d in dets}
    assert sum(not s.detections for s in steps) > 300  # dropouts and blind stretches


def test_a_soak_of_1000_steps_finds_every_estimate_sound():
    rep = soak(1000, seed=11, outlier_rate=0.2)
    assert rep.ok, rep.problems
    assert rep.n_detections > 1000 and rep.n_rejected > 50


def test_the_soak_catches_a_filter_that_stops_symmetrising(monkeypatch):
    def short_form(self, y, S, H, R):  # P = (I - K H) P: not symmetric to the bit
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ y
        self.P = (self._I - K @ H) @ self.P

    monkeypatch.setattr(kalman.KalmanFilter, "update_from", short_form)
    rep = soak(300, seed=11)
    assert not rep.ok and "not symmetric" in rep.problems[0]


@pytest.mark.slow
@pytest.mark.parametrize("n_steps, ws", [(100_000, {}),
                                         (20_000, {"sigma_t": 1e-6, "sigma_v": 1e-6, "process_t": 0.0, "process_v": 0.0})],
                         ids=["default cell", "tiny noise, no process noise"])
def test_a_long_soak_finds_every_estimate_sound(n_steps, ws):
    rep = soak(n_steps, seed=5, workspace=default_workspace(**ws))
    assert rep.ok, rep.problems
