"""The track's start without betting on one find: several hypotheses tracked side by side.

Before the Tracker's estimators have a pose, every camera's candidates (the most significant
detections of the tracked part in its whole image) seed hypotheses.  Each hypothesis is a pose of
the part with estimators of its own (:class:`~tmpl.estimation.estimators.BaseEstimator`,
:class:`~tmpl.estimation.estimators.HandEstimator`, as the Tracker's), fed at each step, per camera,
the candidate its gate accepts best (the Tracker's own rule, module notes 3 of
:mod:`tmpl.pipeline.tracker`), and scored by the log-likelihood ratio of a track (Sittler's
sequential track score, as multiple-hypothesis trackers rank tracks: Blackman and Popoli,
*Design and Analysis of Modern Tracking Systems*, 1999, 6.2):

- a camera whose candidate the hypothesis gated in adds
  ``ln P_D + ln N(nu; 0, S) - ln beta`` (the candidate's innovation ``nu``, 6 dof, with covariance
  ``S = P + R``, against clutter of density ``beta`` per m^3 rad^3 in pose space), plus
  ``verified_llr`` where the find passed verification (the amplitude term: verification tells the
  part from clutter more often than chance);
- a camera that saw nothing the hypothesis gates in adds ``ln (1 - P_D)``.

A hypothesis with a vague prediction gains little from a find (``N`` is low where ``S`` is wide),
one that keeps re-finding its part where it predicts it gains the most, one whose "finds" are
scattered clutter misses and loses.  Where a gated-in find scores below a miss, the hypothesis
takes the miss and is not updated: of the two branches a track-oriented MHT would carry on, the
better is kept (one branch per hypothesis, no branching).  A seed starts its estimators with
``init_scale`` (2) times its measurement sigmas, not the Tracker's 10: that wide, every hypothesis
gated in whatever lay near it for several steps.  A seed is joined at its step by the other
cameras' candidates it gates in (the fixed cameras first), so that cameras seeing one part make
one hypothesis.  Hypotheses that picked the same candidates at a step are one (the lower score is
dropped: track coalescence); those more than ``drop_llr`` below the best, and beyond the
``max_hypotheses`` best, are pruned.

The best is chosen (M-of-N confirmation: at least ``confirm_hits`` finds over the steps and
cameras) once it leads the runner-up by ``margin_llr``, from the ``min_steps``-th step of the bank
on, or at the ``max_steps``-th anyway, at a step where it was found; a hypothesis without a rival
at once (as the first find started the track before).  The Tracker's estimators then start from
that hypothesis's measurements of that step: the measurements JSONL carries what they were fed,
so ``tmpl fuse`` reproduces the estimates (the hypotheses' own filters feed nothing to the file;
nothing is fed while they run).  Started from one measurement with ``EstimatorParams.init_scale``,
the estimators are vaguer than the chosen hypothesis, which goes on choosing each camera's
measurement while they are (``guide_ratio``).  A track lost later (the gate rejecting every
measurement fed) runs a bank of its own; where the estimator would restart from its newest
measurement (``EstimatorParams.reinit_after``), it is fed the best hypothesis's instead
(:meth:`tmpl.pipeline.tracker.Tracker._restart`).

Why the LLR and not a plain M-of-N count or a consensus over frames: on LM-O's static scene a
consensus over frames was tried (session 10) and failed, as a clutter find is as stable in the base
frame as the part; an M-of-N count alone treats a vague hypothesis's lucky hit like a sharp one's.
The LLR weighs each re-find by how sharply it was predicted, and carries the detector's verification
as evidence, so the comparison between hypotheses of different ages stays fair.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import InputError
from ..estimation.estimators import BaseEstimator, HandEstimator
from ..estimation.fusion import to_base, to_hand
from ..estimation.run import Reconciler, kinematics

__all__ = ["HypothesisParams", "Hypothesis", "HypothesisBank", "hit_llr"]

_LN_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class HypothesisParams:
    """Settings of the hypotheses' start (:class:`HypothesisBank`; ``TrackParams.hypotheses``).

    Attributes
    ----------
    max_hypotheses : int
        Hypotheses kept at most (the best scores); 0 switches the bank off (the first step's most
        significant find starts the track, as before).
    seed_steps : int
        Candidates seed new hypotheses during this many steps of the bank (from its first seed).
    min_steps, max_steps : int
        The best is chosen at the `min_steps`-th step of the bank or later where it leads by
        `margin_llr`, and at the `max_steps`-th anyway (each at a step where it was found).
        LM-O (``scripts/lmo_track.py``): every start chosen on a lead was right (duck at step 5,
        can at 4), every one forced at the 8th step wrong (driller, ape, glue, cat: the right pose
        among the top 5 in 0-6 of the first frames); seeding and waiting for a lead up to the
        30th step (both 30, not 3 and 8) started ape at 63 mm / 11 deg (400 / 125 forced), glue
        60 / 30 (223 / 173), driller 371 / 138 (441 / 175), cat 447 / 90 (625 / 34), duck and
        can as before.  No estimate before a clear lead is better than a guessed one.
    margin_llr : float
        The lead (natural log units) over the runner-up that decides before `max_steps`.
    drop_llr : float
        Hypotheses this far below the best are dropped.
    confirm_hits : int
        Finds a hypothesis must have gathered (over the steps and cameras, its seed's included)
        before it can be chosen: M-of-N confirmation, where two cameras seeing it at one step
        confirm it as two steps of one camera do.
    detect_prob : float
        ``P_D``: the chance that a camera's candidates hold the part where it is.
    clutter_density : float
        ``beta``: false finds per m^3 rad^3 of pose space (e.g. 4 false finds spread over a
        0.8 m cube and all orientations, 8 pi^2 rad^3: about 0.1).
    verified_llr : float
        Added where the gated-in find passed the detector's verification.
    init_scale : float
        A hypothesis's estimators start from its seed with this many times the seed's measurement
        sigmas (the Tracker's start with ``EstimatorParams.init_scale``, 10: that wide, every
        hypothesis gated in whatever lay near it for several steps, a find on clutter pulled the
        part's hypothesis off it, and the score could not tell them apart).  The hypotheses' own
        filters feed nothing to the file, so their start may differ from the estimators'.
    """

    max_hypotheses: int = 12
    seed_steps: int = 30
    min_steps: int = 1
    max_steps: int = 30
    margin_llr: float = 6.0
    drop_llr: float = 40.0
    confirm_hits: int = 2
    detect_prob: float = 0.5
    clutter_density: float = 0.1
    verified_llr: float = 1.0
    init_scale: float = 2.0
    guide_ratio: float = 2.0

    def __post_init__(self):
        for name in ("max_hypotheses", "seed_steps", "min_steps", "max_steps", "confirm_hits"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 0):
                raise InputError(f"hypotheses.{name}: expected an integer >= 0, got {v!r}")
        if not 1 <= self.min_steps <= self.max_steps:
            raise InputError(f"hypotheses: expected 1 <= min_steps <= max_steps, got {self.min_steps!r}, "
                             f"{self.max_steps!r}")
        if not 0.0 < self.detect_prob < 1.0:
            raise InputError(f"hypotheses.detect_prob: expected a probability in (0, 1), got {self.detect_prob!r}")
        if not 0.0 < self.clutter_density < float("inf"):
            raise InputError(f"hypotheses.clutter_density: expected a density > 0, got {self.clutter_density!r}")
        if not 1.0 <= self.init_scale < float("inf"):
            raise InputError(f"hypotheses.init_scale: expected a finite factor >= 1, got {self.init_scale!r}")
        for name in ("margin_llr", "drop_llr", "verified_llr", "guide_ratio"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise InputError(f"hypotheses.{name}: expected a finite number >= 0, got {getattr(self, name)!r}")


def hit_llr(d2, P_t, P_v, R_t, R_v, params):
    """The log-likelihood ratio (part against clutter) of one gated-in find.

    Parameters
    ----------
    d2 : float
        Squared Mahalanobis distance of the find from the prediction (6 dof).
    P_t, P_v : ndarray, shape (3, 3)
        The prediction's position (m^2) and orientation (rad^2) covariances.
    R_t, R_v : ndarray, shape (3, 3)
        The find's measurement covariances, in the same frame.
    params : HypothesisParams

    Returns
    -------
    float
        ``ln P_D + ln N(nu; 0, S) - ln beta`` with ``S = P + R`` (block-diagonal: position and
        orientation), ``ln N = -3 ln 2 pi - ln|S| / 2 - d2 / 2``.
    """
    logdet = np.linalg.slogdet(P_t + R_t)[1] + np.linalg.slogdet(P_v + R_v)[1]
    ln_n = -3.0 * _LN_2PI - 0.5 * logdet - 0.5 * d2
    return float(np.log(params.detect_prob) + ln_n - np.log(params.clutter_density))


@dataclass
class Hypothesis:
    """One seed tracked on its own: estimators, score and what it was fed at the last step.

    Attributes
    ----------
    base, hand : BaseEstimator, HandEstimator or None
    score : float
        The track's log-likelihood ratio (module notes).
    hits : int
        Finds gated in, over the steps and cameras (the seed's included).
    born : int
        The step it was seeded at.
    fed : dict of str -> Measurement
        Per camera, the measurement gated in at the last step.
    picked : dict of str -> int
        Per camera, the index of that measurement among the camera's candidates.
    """

    base: BaseEstimator | None
    hand: HandEstimator | None
    reconcile: Reconciler
    score: float = 0.0
    hits: int = 0
    born: int = 0
    fed: dict = field(default_factory=dict)
    picked: dict = field(default_factory=dict)

    def estimator(self, name, ws):
        return self.hand if name == ws.hand else self.base


class HypothesisBank:
    """Hypotheses tracked side by side until one is chosen (module notes).

    Parameters
    ----------
    workspace : tmpl.workspace.Workspace
    estimator_params : EstimatorParams
        The Tracker's (each hypothesis's estimators are built as its own).
    params : HypothesisParams
    obj : str
    confident : callable
        ``confident(PoseEstimate) -> bool``: whether one estimator's pose is sharp enough to judge
        another camera's candidates (the Tracker's ``prior_max_std_m``/``_rad``).
    """

    def __init__(self, workspace, estimator_params, params, obj, confident):
        self.ws, self.params, self.obj, self.confident = workspace, params, obj, confident
        self.ep = replace(estimator_params, init_scale=params.init_scale)
        self.hypotheses = []
        self.age = 0
        self.chosen = None   # the hypothesis chosen (its measurements started the estimators)
        self._missed = 0

    def _new(self, k):
        ws = self.ws
        return Hypothesis(BaseEstimator(ws, self.ep, self.obj) if ws.fixed else None,
                          HandEstimator(ws, self.ep, self.obj) if ws.hand else None, Reconciler(self.ep), born=k)

    def step(self, step, ms, strong, verified):
        """One step of every hypothesis; returns the chosen one's measurements of this step
        (``{camera: Measurement}``) when one is chosen now, else None.

        Parameters
        ----------
        step : tmpl.estimation.types.Step
            This step (its index and ``T_base_hand``; its detections are not read).
        ms : dict of str -> list of Measurement
            Each camera with an image: its candidates, most significant first.
        strong : dict of str -> list of bool
            Per candidate, whether it may go in on its own (``Tracker._strong``: weak finds never
            seed nor feed a hypothesis).
        verified : dict of str -> list of bool
            Per candidate, whether it passed the detector's verification (``verified_llr``).
        """
        self._verified = verified
        p = self.params
        if not self.hypotheses:
            self.age = 0  # the bank's steps count from its first seed (the part may come into view late)
        for h in self.hypotheses:
            for est in (h.base, h.hand):
                if est is not None:
                    est.predict(step)
            self._update(h, step, ms, strong)
        if self.age < p.seed_steps:
            self._seed(step, ms, strong)
        self._prune()
        self.age += 1
        return self._decide()

    def _update(self, h, step, ms, strong):
        """Hypothesis `h` fed, per camera, the candidate its gate accepts best; its score updated."""
        h.fed, h.picked = {}, {}
        gain = 0.0
        for est, names in ((h.base, self.ws.fixed), (h.hand, [self.ws.hand] if self.ws.hand else [])):
            if est is None:
                continue
            picks = []
            for n in names:
                if n not in ms:
                    continue
                best = self._associate(h, n, ms[n], strong[n], step.T_base_hand)
                if best is None:
                    gain += np.log(1.0 - self.params.detect_prob)
                    continue
                i, llr = best
                gain += llr
                picks.append(ms[n][i])
                h.fed[n], h.picked[n] = ms[n][i], i
            est.update(picks)
        h.reconcile(h.base, h.hand, step.T_base_hand)
        h.score += gain
        h.hits += len(h.fed)

    def _associate(self, h, name, ms, strong, T_base_hand, exclude=()):
        """``(index, llr)`` of the strong candidate of camera `name` (not in `exclude`) that `h`
        gates in best, or None.

        The camera's estimator of `h` judges where it has a pose; else `h`'s other estimator's
        pose (mapped into its frame), where confident; else none."""
        est = h.estimator(name, self.ws)
        idx = [i for i, s in enumerate(strong) if s and i not in exclude]
        if not idx:
            return None
        if est.filter.ready:
            pred = est.filter.estimate()
            d2 = est.distances([ms[i] for i in idx])
        else:
            pred = self._prior(h, name, T_base_hand)
            if pred is None or not self.confident(pred):
                return None
            d2 = est.distances([ms[i] for i in idx], pred)
        j = int(np.argmin(d2))
        if not d2[j] <= self.ep.gate_chi2:
            return None
        m = ms[idx[j]]
        z = est.measurement(m)
        llr = hit_llr(float(d2[j]), pred.P_t, pred.P_v, z[2], z[3], self.params) + self._amplitude(name, idx[j])
        if llr < np.log(1.0 - self.params.detect_prob):
            return None  # a worse explanation than a miss (the better branch of the two is kept)
        return idx[j], llr

    def _amplitude(self, name, i):
        """The amplitude term of camera `name`'s candidate `i` (``verified_llr`` where verified)."""
        return self.params.verified_llr if self._verified[name][i] else 0.0

    def _prior(self, h, name, T_base_hand):
        """`h`'s other estimator's pose in the frame of camera `name`'s estimator, or None."""
        other = h.base if name == self.ws.hand else h.hand
        e = other.filter.estimate() if other is not None else None
        if e is None:
            return None
        kin = kinematics(self.ws)
        return to_hand(e, T_base_hand, kin) if name == self.ws.hand else to_base(e, T_base_hand, kin)

    def _seed(self, step, ms, strong):
        """A hypothesis from each strong candidate no hypothesis picked at this step, joined by
        the candidates of the other cameras that it gates in best (and no other took), so that
        the cameras seeing one part at the start make one hypothesis (the fixed cameras first:
        their pose judges the eye-in-hand camera's candidates, as in the Tracker)."""
        taken = {(n, i) for h in self.hypotheses for n, i in h.picked.items()}
        order = [n for n in [*self.ws.fixed, self.ws.hand] if n in ms]  # the fixed cameras' pose judges the hand's
        for n in order:
            for i, (m, s) in enumerate(zip(ms[n], strong[n])):
                if not s or (n, i) in taken:
                    continue
                h = self._new(step.k)
                for e in (h.base, h.hand):
                    if e is not None:
                        e.predict(step)
                h.estimator(n, self.ws).update([m])
                h.fed, h.picked, h.score = {n: m}, {n: i}, self._amplitude(n, i)
                taken.add((n, i))
                for n2 in order:
                    best = None if n2 == n else self._associate(h, n2, ms[n2], strong[n2], step.T_base_hand,
                                                                {j for c, j in taken if c == n2})
                    if best is not None:
                        j, llr = best
                        h.estimator(n2, self.ws).update([ms[n2][j]])
                        h.fed[n2], h.picked[n2] = ms[n2][j], j
                        h.score += llr
                        taken.add((n2, j))
                h.hits = len(h.fed)
                self.hypotheses.append(h)

    def _prune(self):
        """Coalesced hypotheses (the same candidates picked at this step) and weak ones dropped."""
        p = self.params
        hs = sorted(self.hypotheses, key=lambda h: -h.score)
        keep, seen = [], set()
        for h in hs:
            key = tuple(sorted(h.picked.items()))
            if key and key in seen:
                continue
            seen.add(key)
            keep.append(h)
        if keep:
            keep = [h for h in keep if h.score >= keep[0].score - p.drop_llr]
        self.hypotheses = keep[:p.max_hypotheses]

    def _decide(self):
        """The chosen hypothesis's measurements of this step, or None (module notes)."""
        p = self.params
        if not self.hypotheses or not self.hypotheses[0].fed:
            return None
        best = self.hypotheses[0]
        if len(self.hypotheses) > 1:  # with no rival there is nothing to choose between
            if self.age < p.min_steps or best.hits < p.confirm_hits:
                return None
            if best.score - self.hypotheses[1].score < p.margin_llr and self.age < p.max_steps:
                return None
        self.chosen = best
        fed = dict(best.fed)
        # An estimator the chosen hypothesis has no camera's find for (e.g. the fixed cameras'
        # where the eye-in-hand camera's find chose it and it gates in none of theirs) starts
        # from the best other hypothesis fed by its cameras at this step (as the old start took
        # their most significant find): otherwise it waited for the other estimate's pose to
        # gate its candidates in (TrackParams.prior_patience; on the flange cells, whose fixed
        # cameras' first finds flip between bolt-pattern twins, estimator I 18-25 steps).
        for names in (self.ws.fixed, [self.ws.hand] if self.ws.hand else []):
            if any(n in fed for n in names):
                continue
            other = next((h for h in self.hypotheses[1:] if any(n in h.fed for n in names)), None)
            if other is not None:
                fed.update({n: other.fed[n] for n in names if n in other.fed})
        return fed

    def best(self):
        """The best hypothesis where it was found at the last step and confirmed (``confirm_hits``,
        or without a rival), whatever its lead; else None."""
        if not self.hypotheses or not self.hypotheses[0].fed:
            return None
        h = self.hypotheses[0]
        return h if len(self.hypotheses) == 1 or h.hits >= self.params.confirm_hits else None

    def guide(self, step, ms, strong, verified, base, hand, lost_after):
        """After the choice: the chosen hypothesis's measurement per camera it has an estimator
        with a pose for (``{camera: Measurement or None}``, None: it gates in none), while the
        Tracker's estimators `base`, `hand` are vaguer than it (``guide_ratio``); None once they
        are not, or once it found nothing for `lost_after` steps (the guide is then dropped)."""
        h = self.chosen
        if h is None or not self.params.guide_ratio or not self._vaguer(h, base, hand):
            self.chosen = None
            return None
        self._verified = verified
        for est in (h.base, h.hand):
            if est is not None:
                est.predict(step)
        self._update(h, step, ms, strong)
        self._missed = 0 if h.fed else self._missed + 1
        if self._missed >= lost_after:
            self.chosen = None
            return None
        return {n: h.fed.get(n) for n in ms if h.estimator(n, self.ws).filter.ready}

    def _vaguer(self, h, base, hand):
        """Whether one of the Tracker's estimators is vaguer than the same of hypothesis `h`
        (its covariance traces beyond ``guide_ratio`` times the hypothesis's)."""
        r = self.params.guide_ratio
        for mine, its in ((base, h.base), (hand, h.hand)):
            if mine is None or its is None or not (mine.filter.ready and its.filter.ready):
                continue
            a, b = mine.filter.estimate(), its.filter.estimate()
            if np.trace(a.P_t) > r * np.trace(b.P_t) or np.trace(a.P_v) > r * np.trace(b.P_v):
                return True
        return False

    def scores(self):
        """``[(score, hits, born), ...]`` of the hypotheses, best first (for reports and tests)."""
        return [(h.score, h.hits, h.born) for h in self.hypotheses]
