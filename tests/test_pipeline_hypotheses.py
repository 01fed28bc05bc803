"""The track's start from several hypotheses side by side (tmpl.pipeline.hypotheses): a clutter find
that comes first and stays put loses to the part within a few steps; the log-likelihood ratio's
terms; the settings refused in one line."""

from dataclasses import replace

import numpy as np
import pytest

from test_track import SMALL, TARGET, _PlantedDetector
from tmpl.errors import InputError
from tmpl.frames import exp_so3, invert_T, make_T, rotation_angle
from tmpl.sim.cell import camera_looking_at, isotropic_workspace

STEPS = 10


def _approach(k):
    """The eye-in-hand camera's pose at step k: approaching the part from 0.5 m, circling it."""
    a = 0.08 * k
    eye = TARGET + (0.5 - 0.015 * k) * np.array([np.cos(a) * 0.3, np.sin(a) * 0.3, 0.95])
    return camera_looking_at(eye, TARGET)


def _finds(k, T_base_obj, T_base_clutter, rng):
    """Step k's finds in the hand camera: the part's (its pose with 2 mm / 0.01 rad of noise,
    significance 18) and a clutter find's (significance 30; its fitted orientation swinging by
    0.2-0.3 rad from step to step)."""
    T_hand_base = invert_T(_approach(k))
    T_part = T_hand_base @ T_base_obj
    swing = exp_so3(rng.normal(0, 1, 3) * 0.15 + [0.25 * (-1) ** k, 0.0, 0.0])
    T_clut = T_hand_base @ T_base_clutter @ make_T(swing, rng.normal(0, 0.002, 3))
    part = (T_part[:3, :3] @ exp_so3(rng.normal(0, 0.01, 3)), T_part[:3, 3] + rng.normal(0, 0.002, 3), 18.0)
    return part, (T_clut[:3, :3], T_clut[:3, 3], 30.0)


def _clutter_first_plan(rng, empty=0):
    """Per step the hand camera's finds, best first: a clutter find (more significant, at one place
    in the base frame 6 cm from the part, but its fitted orientation swinging by 0.2-0.3 rad from
    step to step, as a template fitted to clutter does when the view changes; missed at every
    fourth step) and the part (its true pose, 2 mm / 0.01 rad of noise); no finds at the first
    `empty` steps."""
    T_base_obj = make_T(exp_so3([0.2, -0.1, 0.4]), TARGET)
    T_base_clutter = make_T(exp_so3([2.0, 0.5, 0.0]), TARGET + [0.06, 0.03, 0.0])
    plan = []
    for k in range(STEPS):
        part, clutter = _finds(k, T_base_obj, T_base_clutter, rng)
        plan.append([] if k < empty else [clutter, part] if (k - empty) % 4 != 3 else [part])
    return plan, T_base_obj


def _track(params, plan, steps=STEPS):
    from tmpl.pipeline import Tracker

    ws = isotropic_workspace({"hand": None}, 0.01, 0.02, 0.001, 0.001, SMALL.to_dict())
    tracker = Tracker(_PlantedDetector([list(p) for p in plan]), ws, params)
    img = np.zeros((240, 320, 3), np.uint8)
    return tracker, [tracker.step({"hand": img}, _approach(k), 0.1 * k) for k in range(steps)]


def _errors(out, T_base_obj):
    """Per step with an estimate: (position error m, rotation error rad) of the fused T_base_obj."""
    errs = []
    for o in out:
        e = o.estimate.fused
        if e is not None:
            errs.append((np.linalg.norm(e.t - T_base_obj[:3, 3]), rotation_angle(e.T[:3, :3], T_base_obj[:3, :3])))
    return np.array(errs)


def test_the_start_picks_the_part_over_clutter_that_came_first_and_stays_put(rng):
    """The clutter find is the most significant at step 0 and stays put in the base frame: the
    old start (the first step's best find) holds it to the end; the hypotheses start on the part
    within a few steps, and nothing is fed before."""
    from tmpl.pipeline import TrackParams
    from tmpl.pipeline.hypotheses import HypothesisParams

    plan, T_base_obj = _clutter_first_plan(rng)
    p = TrackParams(region_max_fraction=1.0)
    old, out_old = _track(replace(p, hypotheses=HypothesisParams(max_hypotheses=0)), plan)
    e_old = _errors(out_old, T_base_obj)
    assert len(e_old) == STEPS and np.all(e_old[-3:, 0] > 0.04), e_old  # held on the clutter
    new, out_new = _track(p, plan)
    fed = [k for k, o in enumerate(out_new) if o.step.detections]
    assert fed and fed[0] <= p.hypotheses.max_steps, fed
    assert all(not o.step.detections and o.estimate.fused is None for o in out_new[:fed[0]])
    assert new.n_starts == 1
    first = out_new[fed[0]].step.detections[0]
    assert first.significance == 18.0  # the part's find, not the clutter's
    e_new = _errors(out_new, T_base_obj)
    assert np.all(e_new[:, 0] < 0.02) and np.all(e_new[-3:, 1] < 0.05), e_new
    # what was fed (the chosen hypothesis's measurements) reproduces the estimates, as tmpl fuse does
    from tmpl.estimation.run import run_estimation

    again, _, _ = run_estimation([o.step for o in out_new], new.ws, p.estimator, "p")
    for a, b in zip(again, out_new):
        assert (a.fused is None) == (b.estimate.fused is None)
        assert a.fused is None or (np.array_equal(a.fused.t, b.estimate.fused.t)
                                   and np.array_equal(a.fused.q, b.estimate.fused.q))


def test_a_lost_track_restarts_from_the_hypotheses_not_the_most_significant_find(rng):
    """The part alone for 6 steps (the track starts at once), then moved 10 cm, and a clutter
    find, more significant, beside it: the gate rejects both for ``reinit_after`` steps; the
    estimator restarted from the most significant find holds the clutter, the restart from the
    hypotheses the part, guided by the chosen hypothesis after."""
    from tmpl.pipeline import TrackParams
    from tmpl.pipeline.hypotheses import HypothesisParams

    T_base_obj = make_T(exp_so3([0.2, -0.1, 0.4]), TARGET)
    T_moved = make_T(exp_so3([0.2, -0.1, 1.4]), TARGET + [-0.1, 0.0, 0.0])
    T_base_clutter = make_T(exp_so3([2.0, 0.5, 0.0]), TARGET + [-0.1, 0.06, 0.0])
    steps, moved = 18, 6
    plan = []
    for k in range(steps):
        part, clutter = _finds(k, T_base_obj if k < moved else T_moved, T_base_clutter, rng)
        plan.append([part] if k < moved else [clutter, part])
    p = TrackParams(region_max_fraction=1.0)
    _, out_old = _track(replace(p, hypotheses=HypothesisParams(max_hypotheses=0)), plan, steps)
    tracker, out_new = _track(p, plan, steps)
    for out in (out_old, out_new):
        assert all(o.accepted == {"hand"} for o in out[:moved])
        assert all(not o.accepted for o in out[moved:moved + p.estimator.reinit_after - 1])
    e_old, e_new = _errors(out_old, T_moved), _errors(out_new, T_moved)
    assert np.all(e_old[-3:, 0] > 0.04), e_old  # restarted on the clutter
    assert np.all(e_new[-3:, 0] < 0.01) and np.all(e_new[-3:, 1] < 0.05), e_new
    assert tracker.n_starts == 2  # the start (a lone find) and the restart


def test_a_lone_find_starts_the_track_at_once():
    """With no rival hypothesis (one find per step) the track starts at the first step, as before."""
    from tmpl.pipeline import TrackParams

    R, t = exp_so3([0.3, 0.2, 0.1]), np.array([0.0, 0.0, 0.3])
    plan = [[(R, t, 20.0)] for _ in range(3)]
    ws = isotropic_workspace({"hand": None}, 0.01, 0.02, 0.001, 0.001, SMALL.to_dict())
    from tmpl.pipeline import Tracker

    tracker = Tracker(_PlantedDetector(plan), ws, TrackParams(region_max_fraction=1.0))
    img = np.zeros((240, 320, 3), np.uint8)
    out = tracker.step({"hand": img}, np.eye(4), 0.0)
    assert len(out.step.detections) == 1 and out.estimate.fused is not None


def test_the_hypotheses_wait_for_the_part_to_come_into_view(rng):
    """No finds at all for the first steps (the part out of view): the hypotheses' seeding
    counts from their first seed, so the clutter-first plan after four empty steps starts on the
    part as it does from step 0."""
    from tmpl.pipeline import TrackParams

    empty = 4
    plan, T_base_obj = _clutter_first_plan(rng, empty)
    _, out = _track(TrackParams(region_max_fraction=1.0), plan)
    fed = [k for k, o in enumerate(out) if o.step.detections]
    assert fed and empty < fed[0] <= empty + TrackParams().hypotheses.max_steps, fed
    assert out[fed[0]].step.detections[0].significance == 18.0
    e = _errors(out, T_base_obj)
    assert len(e) and np.all(e[:, 0] < 0.02), e


def test_hit_llr_is_the_gaussian_density_against_clutter():
    """hit_llr = ln P_D + ln N(nu; 0, P + R) - ln beta, checked against scipy's 6-D normal density;
    a vaguer prediction gains less from the same find."""
    from scipy.stats import multivariate_normal

    from tmpl.pipeline.hypotheses import HypothesisParams, hit_llr

    hp = HypothesisParams()
    P_t, P_v = np.diag([1e-4, 2e-4, 3e-4]), np.diag([1e-2, 2e-2, 1e-2])
    R_t, R_v = np.diag([4e-4, 4e-4, 1e-3]), np.diag([5e-3, 5e-3, 5e-3])
    S = np.zeros((6, 6))
    S[:3, :3], S[3:, 3:] = P_t + R_t, P_v + R_v
    nu = np.array([0.01, -0.02, 0.03, 0.05, -0.1, 0.02])
    d2 = float(nu @ np.linalg.solve(S, nu))
    want = np.log(hp.detect_prob) + multivariate_normal(np.zeros(6), S).logpdf(nu) - np.log(hp.clutter_density)
    assert hit_llr(d2, P_t, P_v, R_t, R_v, hp) == pytest.approx(want, abs=1e-9)
    assert hit_llr(d2, 100 * P_t, 100 * P_v, R_t, R_v, hp) < hit_llr(d2, P_t, P_v, R_t, R_v, hp)


@pytest.mark.parametrize("bad", [{"min_steps": 0}, {"min_steps": 5, "max_steps": 4}, {"detect_prob": 1.0},
                                 {"clutter_density": 0.0}, {"margin_llr": float("nan")}, {"max_hypotheses": -1}])
def test_hypothesis_params_refuse_bad_settings_in_one_line(bad):
    from tmpl.pipeline.hypotheses import HypothesisParams

    with pytest.raises(InputError) as e:
        HypothesisParams(**bad)
    assert "\n" not in str(e.value) and "hypotheses" in str(e.value)


def test_an_estimator_the_chosen_hypothesis_lacks_starts_from_the_best_other_one(rng):
    """Where the chosen hypothesis holds only one estimator's cameras (the eye-in-hand camera's find,
    which gates in none of the fixed cameras' finds: here no pose is ever confident enough to
    join them), the other estimator starts at the same step from the best other hypothesis
    fed by its cameras, instead of waiting for the first estimate to gate its finds in."""
    from tmpl.estimation.types import Measurement, Step
    from tmpl.pipeline import TrackParams
    from tmpl.pipeline.hypotheses import HypothesisBank, HypothesisParams

    T_base_left = camera_looking_at(TARGET + np.array([0.6, 0.0, 0.5]), TARGET)
    ws = isotropic_workspace({"hand": None, "left": T_base_left}, 0.01, 0.02, 0.001, 0.001, SMALL.to_dict())
    T_base_obj = make_T(exp_so3([0.2, -0.1, 0.4]), TARGET)
    bank = HypothesisBank(ws, TrackParams().estimator, HypothesisParams(max_steps=3), "part", lambda pred: False)
    chosen = None
    for k in range(6):
        T_base_hand = _approach(k)
        ms = {}
        for name, T_base_cam in (("hand", T_base_hand), ("left", T_base_left)):
            T = invert_T(T_base_cam) @ T_base_obj
            ms[name] = [Measurement(name, "part", 90.0, T[:3, :3] @ exp_so3(rng.normal(0, 0.005, 3)),
                                    T[:3, 3] + rng.normal(0, 0.001, 3), 20.0)]
        chosen = bank.step(Step(k=k, stamp=0.1 * k, T_base_hand=T_base_hand, detections=[]), ms,
                           {n: [True] for n in ms}, {n: [True] for n in ms})
        if chosen is not None:
            break
    assert chosen is not None and k < 6
    assert set(chosen) == {"hand", "left"}
    assert len({id(h) for h in bank.hypotheses if h.fed}) == 2  # two hypotheses, one camera each
