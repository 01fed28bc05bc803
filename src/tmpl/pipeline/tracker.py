"""Where detection and estimation meet: the paper's system (its Fig. 3) for a live cell or a recording.

A :class:`Tracker` holds the detector (databases loaded once) and the two estimators of
:mod:`tmpl.estimation`.  Per step it takes every camera's image (or None) and the arm's
``T_base_hand``, and returns the step's estimates with the measurements it fed the filters:

1. Prediction: estimator I's random walk, estimator II's arm displacement (eq. 7-8, 12).
2. Detection per camera.  Once a camera's estimator has a pose and the camera (or, for a fixed
   camera, another fixed one) saw the part at one of the last ``lost_after`` steps, only a region around the predicted projection of the part is
   searched (a crop of side ``region_scale`` times the part's projected diameter plus a margin,
   detected with the camera shifted to the crop, the boxes shifted back); otherwise the whole image.
   With ``follow`` (tracking by refinement, as model-based trackers reach camera rate), a fixed
   camera (with ``follow_hand`` the eye-in-hand one too) whose last measurement the gate accepted
   is not searched between its searches (every
   ``follow_search_every`` steps): its part's contour is refined from the predicted pose against
   the region and verified, and where that fails verification the region is searched at once.
   Started from the prediction, a followed measurement is not independent of it: it goes in with
   ``follow_inflation`` times its noise-law covariance, and no joint measurement (4) is made of
   followed cameras alone (``follow_joint_searched``).  Where the Tracker has near-symmetries (6),
   a region is searched without the detector's turns of its finds (``region_turns``): the
   candidate's twin nearest to the prediction is refined and verified instead.
3. Choosing the measurement, one per camera: among the ``candidates`` most significant detections
   of the tracked part, the one the camera's estimator's gate accepts best (least squared
   Mahalanobis distance from its prediction), so that a wrong template loses to the right one.
   Before that estimator has a pose, the other estimator's (mapped into its frame, with its
   covariance) judges the candidates the same way: the fixed cameras pick the eye-in-hand
   camera's first measurement and vice versa; a camera waits (feeds nothing, for at most
   ``prior_patience`` steps) while that estimate is still vague (its largest std above
   ``prior_max_std_m``/``prior_max_std_rad``) and while its candidates all contradict it.  With no pose at all,
   hypotheses decide the start (``hypotheses``, :mod:`tmpl.pipeline.hypotheses`): every
   camera's candidates seed hypotheses tracked side by side with estimators of their own and
   scored by a track's log-likelihood ratio; nothing is fed until the best is chosen (after a few
   steps, at once where it has no rival), the estimators start from its measurements, and it
   chooses each camera's measurement while they are vaguer than it.  When the camera's own gate
   accepts none, the most significant detection goes in (the gate rejects it); a track lost for
   ``reinit_after`` steps restarts, from the best of the hypotheses run while it was lost where
   one is confirmed, else from that detection.  With
   ``init_agree_m`` the first estimate waits for cameras that agree in the base frame; with
   ``corroborate_unverified`` finds that failed verification come too, and count only where
   another camera corroborates them (:class:`TrackParams`).
4. Joint measurement (``joint``): once estimator I has a pose, the fixed cameras that gave a
   measurement this step (two at least) are refined together: one ``T_base_obj``, from estimator
   I's prediction, against their images at once (:func:`tmpl.refine.refine_pose`, stacked
   residuals, level 0: :func:`joint_refine`).  A camera's poorly constrained directions (its depth,
   the turn about its line of sight) are well constrained in another's image, which fusing the
   cameras' separate poses cannot use (``joint_per_camera``: each camera weighed by its own
   contour samplings' agreement).  Its covariance comes from the Gauss-Newton information
   matrix at the refined pose, inflated (``joint_inflation``).  When the gate of estimator I
   accepts it, the step carries it (:attr:`tmpl.estimation.types.Step.joint`) and estimator I
   takes it in place of the fixed cameras' own measurements (recorded beside it, not fed: the
   same images counted twice would be over-confident); the eye-in-hand camera stays out (its
   ``T_base_hand`` carries the arm's kinematic error, a few mm in the base frame) and feeds
   estimator II, an independent source for the fusion.
5. Update, reconciliation of inconsistent estimates and fusion with the same code as ``tmpl fuse``
   (:mod:`tmpl.estimation.run`): the measurements returned, written as measurements JSONL, make
   ``tmpl fuse`` reproduce the estimates exactly.

6. Near-symmetric parts (``near_symmetries``: turns that map the part's surface within a few
   per cent of its diameter onto itself, such as the flange's six bolt positions or a T-LESS part's
   half-turn): a detection cannot be trusted to tell a pose from its twins, so once an estimator
   has a pose each candidate stands for itself and its twins, and the one nearest to the
   prediction is fed; which twin the estimators hold is decided on the images.  Every
   ``hypothesis_every`` steps the held pose is refined against every camera's image at once (one
   ``T_base_obj``, :func:`tmpl.refine.refine_pose`) and compared with each twin on the contour
   points that tell the two apart (:func:`twin_gains`; where no camera has such points, each twin
   refined on its own and compared on its whole outline, :func:`refit_gains`); a twin that wins by
   ``hypothesis_margin`` in ``hypothesis_votes`` consecutive tests replaces the held pose in both
   estimators; the step records the turn (:attr:`tmpl.estimation.types.Step.twin`, written as
   ``"twin"`` in the measurements JSONL), so that ``tmpl fuse`` turns its estimators there too.

Every detection's pose goes to the estimators through one function, :func:`detection_pose`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import InputError
from ..estimation.estimators import BaseEstimator, EstimatorParams, HandEstimator
from ..estimation.fusion import to_base, to_hand
from ..estimation.run import Reconciler, kinematics, step_estimate, turn_estimators
from ..estimation.types import JointMeasurement, Measurement, Step, StepEstimate
from ..frames import invert_T, make_T
from .hypotheses import HypothesisBank, HypothesisParams
from .joint import ScatterPool, joint_refine, joint_refine_params, refit_gains, twin_gains

__all__ = ["TrackParams", "TrackStep", "Tracker", "detection_pose", "to_measurement"]


@dataclass(frozen=True)
class TrackParams:
    """Tracking settings (the defaults of ``tmpl track``).

    Attributes
    ----------
    candidates : int
        Detections per camera and step considered (the most significant first).
    threshold : float or None
        Detection score threshold; None: the detector's.
    region_scale : float
        The searched region's side in projected part diameters (the part's bounding sphere about
        the predicted centre).
    region_margin_px : int
        Added on each side of the region (pixels).
    region_max_fraction : float
        A region covering more than this share of the image is not worth cropping.
    region_refine_top, region_refine_alternatives, region_refine_keep : int
        Inside a tracked region the detector's refinement is capped at these (places screened,
        templates per place, places refined to the end: :class:`tmpl.detect.DetectParams`): the
        crop holds the part and little else, and the filters' gate chooses among the finds.  The
        whole-image search keeps the detector's own settings.  Two places since session 11 (three
        before): a region then screens 4 finds instead of 6 and finishes 2 places at most (the
        third was reached only where one of the first two failed verification).  On the ten
        tracking cells (``/tmp/lead/track_v3.sh``, 200 steps, the last half) the fused estimate
        moved by at most 0.1 mm and 0.03 degrees (flange seed 0 0.23 degrees against 0.20, bracket
        seed 2 0.50 against 0.51, flange seed 2 0.45 against 0.48) and stayed closer than every
        camera on all ten; estimate II of the bracket's README cell 2.22 degrees against 1.24 (its
        hand measurements 1.89 against 1.93).  One template per place instead (alternatives 1,
        tried) cost the flange's hand camera 1.83 degrees against 1.36 (seed 1).  CPU steps/s
        over 60 steps, one process, loaded machine: flange seed 1 25.9 against 22.1, the bracket's
        README cell 33.6 against 25.9.
    region_turns : bool
        Inside a tracked region, whether the detector also refines and verifies each place's best
        find turned by every near-symmetry of the part (:attr:`tmpl.detect.DetectParams.turn_tol`)
        where the Tracker has near-symmetries of its own: it then feeds, of each candidate and its
        twins, the one nearest to the prediction, and tests the held pose against its twins on the
        images (module notes, 6), so the detector's turns there only decided which of the twins
        came first.  The candidate the gate picks, where it is a twin (the detector's pose turned),
        is refined from the turned pose against the region (level 0) and verified instead
        (:meth:`_refine_twin`; kept turned where that fails): without it the flange's cameras fed
        the turn of another turn's fit (seed 0's torso camera 9.4 mm / 3.1 deg against 4.6 / 0.8
        with the detector's turns; with the refined twin 2.4 / 0.43).  Off by default (where the
        Tracker has no near-symmetries the detector turns as before, so the bracket's cells track
        exactly as with it): on flange seed 1 (60 steps, cProfile) the five turns were 545 of the
        regions' 1340 finished refinements and verifications, and ``scripts/bench_track.py`` with
        follow off gave 16.1 CPU steps/s against main's 13.1 (interleaved, loaded machine).
    lost_after : int
        Steps without an accepted measurement after which a camera searches its whole image
        again, once its estimator has accepted no other camera's either (with `held_region`).
    held_region : bool
        A camera whose finds the gate has rejected for ``lost_after`` steps goes on searching a
        region while its estimator has accepted another camera's measurement within them
        (:meth:`Tracker._region`).  False: its whole image, as before.  Flange seed 1: the torso
        camera searched its whole image at 36 of 60 steps, three times the cost of a region
        (fused, last half: 0.8 mm / 1.14 deg with, 0.9 / 1.06 without); bracket seed 2's torso
        camera measures 19.6 mm / 18.9 deg in its region against 15.6 / 14.2 on its whole image
        (fused 1.0 / 1.05 against 0.9 / 1.00).  The detector's whole refinement in such a region
        (tried) cost the flange most of the gain and put the bracket's first hand-camera finds
        astray (estimate II 1.70 deg against 1.21).
    prior_patience : int
        Steps a camera without a pose of its own waits for a candidate that agrees with the other
        estimator's pose, before its most significant detection starts its estimator anyway.
    prior_max_std_m, prior_max_std_rad : float
        The other estimator's pose judges candidates once its largest position and orientation
        std are below these.
    near_symmetry_tol : float
        ``tmpl track``: turns of the part that move its surface by at most this share of its
        diameter count as its near-symmetries (:func:`near_symmetries`; 0: none); the exact ones
        (1 %) are among them.
    hypothesis_every : int
        With near-symmetries given to the Tracker: every this many steps, once estimator I or II
        has a pose, the pose is refined against every camera's image together
        (:func:`tmpl.refine.refine_pose`, one ``T_base_obj``) and compared with each of its
        near-symmetric twins on the contour points that tell the two apart (:func:`twin_gains`);
        0 never.
    hypothesis_margin : float
        A twin that gains this much over the held pose (:func:`twin_gains`: with one twin, the
        share of its distinctive points the images confirm less the held pose's, mean over the
        cameras) ...
    hypothesis_votes : int
        ... in this many consecutive tests replaces it in both estimators.
    hypothesis_radius_px, hypothesis_min_distinct :
        A contour point is distinctive when no point of the other pose lies within this many
        pixels (with a like normal); a camera with fewer distinctive points on either side does
        not vote (:func:`tmpl.refine.distinctive_shares`).
    hypothesis_refit_margin, hypothesis_refit_cameras :
        Where no camera has distinctive points for any twin (a twin within a pixel of the pose
        all round its outline, as T-LESS obj 05's half-turn: the points it moves lie inside the
        outline), each twin is refined on its own and scores the share of its whole outline the
        images confirm less the held pose's, mean over the cameras (:func:`refit_gains`); it
        votes where that exceeds this margin and at least this many cameras prefer it.
    init_agree_m : float or None
        Before either estimator has a pose: start them only from the candidates of two cameras
        whose parts lie within this distance of each other in the base frame (such a pair plus
        each other camera's candidate nearest to it: the hypothesis with the most cameras, then
        the closest pair; the eye-in-hand camera's through ``T_base_hand``); while none agree
        (also while fewer than two cameras found anything), feed none (for at most
        ``prior_patience`` steps, then each camera's most significant).  None: each camera's most
        significant, as before.  A distractor seen by one camera then no longer pulls the first
        estimate off the part.
    corroborate_unverified : bool
        Ask the detector for the refined finds that fail verification too
        (:attr:`tmpl.detect.DetectParams.keep_unverified`; the coarse finds refinement did not
        reach stay out) and let such a *weak* find stand in for a verified one only where another
        camera corroborates it: as a member of the first estimate's agreeing pair
        (``init_agree_m``) whose other member is verified (or as a third camera joining them), and
        as a candidate that the other estimator's pose gates in before this camera's estimator has
        a pose of its own.  Never as the most significant fallback (after ``prior_patience``, or
        when the gate accepts none), nor under the camera's own estimator's gate.  For cameras
        whose images come from another renderer than the templates' (a domain gap: ``tmpl
        servo``'s TinyRenderer), verification drops true finds, and a distractor was then the only
        candidate left.  False: verified finds only, as the detector returns them.
    weak_min_confirmed : float
        With ``corroborate_unverified``, a find that failed verification is weak (usable where
        corroborated) only with at least this share of its contour confirmed
        (:attr:`tmpl.detect.Detection.verification`), else dropped.  Verification itself asks for
        more than a share (:class:`tmpl.refine.RefineParams`: a floor of ``min_confirmed``, a
        margin and a lift over the local chance model, coverage); in the servo cell the true finds
        that fail it confirm 0.6-0.8 (they fail on the local chance model), clutter fitted by
        refinement often below 0.5.
    threads : int or None
        Threads of the detection kernels (numba) while tracking; None leaves numba's default (all
        cores).  One by default: the crops are small, and on a loaded 2-core machine the parallel
        kernels cost more than they give (a 200x200 crop: 17 ms on one thread, 127 ms on two
        threads beside other work).
    camera_threads : int
        Python threads that run a step's cameras at once (each camera's following, else its
        search, module notes 2): the cameras' work is independent until the estimators, and the
        refiner's, matcher's and OpenCV's kernels release the GIL; so do the joint measurement's
        refinements of each camera alone (``joint_per_camera``) and the twin test's gradients and
        comparisons per camera.  The estimates are those of one thread exactly (each camera's work
        is the same; the threads only overlap it).  1: one camera after another; also where numba's
        threading layer is not thread-safe (``workqueue``); with a ``detect_many`` given to the
        Tracker its followings and searches run as with 1.  Each thread runs the kernels on
        ``threads`` threads.  One by default: on this project's 2-core machine, idle, one thread
        tracked as fast or faster (``scripts/bench_track.py --serial``, 60 steps, two rounds,
        wall-clock steps/s: bracket 29.6 / 26.7 with 3 threads against 40.3 / 29.8 with 1, flange
        seed 1 18.0 / 20.3 against 22.0 / 21.0, at less CPU); only under heavy load did 3 threads
        gain, by taking more of the scheduler (load 30-35: 3.9-6.5 against 2.4-3.6).  A step's
        gain is bounded by the hand camera's search, the longest of its camera work, and by the
        Python between the kernels, which holds the GIL; give it the number of cameras on a
        machine with cores to spare.
    joint : bool
        Refine one ``T_base_obj`` against the fixed cameras' images together each step and feed
        that to estimator I in place of their own measurements (module notes, 4).  On by
        default: on the cells it was tuned on (bracket seeds 0-2, T-LESS obj 05, flange seed 1;
        ``/tmp/lead/track_v3.sh``) the fused estimate came within 0.2-0.9 mm and 0.18-0.52 degrees,
        closer than every camera in all five (without it: two of five).
    joint_refine : tmpl.refine.RefineParams or None
        The joint refinement's settings; None: :func:`joint_refine_params` (level 0 only, a few
        iterations: it starts from the prediction).
    joint_inflation : float
        The joint measurement's covariance is the Gauss-Newton one (residual scale squared times
        the inverse information matrix) times this squared, plus the scatter of its samplings
        (:func:`joint_refine`): the contour points' errors are not independent (neighbours share
        an edge, and the model's sampling errs alike at every step).  With 3 the median NEES of
        the joint measurements against the truth (6 if consistent) was 1.0-8.5 on the bracket and
        flange cells and 14 on T-LESS obj 05, whose remaining error (a 1 mm offset that both
        cameras' images agree on) no image-based covariance sees.
    joint_min_sigma_m, joint_min_sigma_rad : float
        Floors of the joint measurement's standard deviations (per axis of its covariance).
    joint_samplings : int
        The joint refinement is averaged over this many samplings of the contour (the nearest
        training views, then the next nearest: :func:`joint_refine`).  5 chosen over 1 and 3 on
        the tuning cells: with 1 the bracket's seed 0 fused 0.51 degrees (its left camera alone
        0.28) and T-LESS obj 05 1.2 mm (left 1.0); with 3, 0.27 degrees and 1.1 mm; with 5, 0.18
        and 0.9.
    joint_per_camera : bool
        Weigh each fixed camera inside the joint refinement by its own contour samplings'
        agreement (:func:`joint_refine`'s `per_camera`): a camera whose pose refined alone with
        its nearest training views and the next nearest scatters more pulls less.  On T-LESS
        obj 05 the torso camera (alone 1.3 degrees off, its samplings' rotations scattered 0.64
        degrees against the left camera's 0.27) pulls the stacked joint measurement to 0.32
        degrees (left alone 0.18).  On by default since session 10, with the samplings' scatter
        inflated by ``joint_inflation`` like the rest of the joint covariance: over the ten
        cells the fused estimate is closer than every camera on all ten (8 without), fused
        rotation 0.10-0.51 degrees against 0.19-0.51 (bracket seed 3 0.10 against 0.25, T-LESS
        obj 05 0.8 mm / 0.13 against 0.9 / 0.22, its seed 1 0.25 against 0.51); bracket seed 2
        0.7 mm / 0.51 against 0.6 / 0.44 (its torso camera, weakly constraining there, scatters
        more and is discounted where it helped), flange seed 2 0.48 against 0.43.  The joint
        step costs 2-3 ms more (each camera refined alone over its samplings).
    joint_weight_steps : int
        With `joint_per_camera`: each camera's weight is drawn from the median of its samplings'
        scatter over its last this many joint refinements (:class:`tmpl.pipeline.joint.ScatterPool`;
        forgotten when estimator I's filter restarts or is reset: a reinitialisation, the
        reconciliation, a twin's turn), not this step's alone (1, as before): a variance of
        3-5 samplings is too noisy to weigh by, and on T-LESS obj 05 seed 1 the torso camera's
        weight flipped between about 0.85 and 0.13 from one joint measurement to the next, and
        the joint pose with it between 0.55 and 1.4 degrees off.  9 (set before any run): on the
        ten cells (``scripts/cells.sh``, last half) the fused estimate is closer than every camera
        on all ten (nine with 1), T-LESS seed 1 0.64 mm / 0.19 deg against 0.80 / 0.24, the others
        within 0.02 mm and 0.02 deg or closer (docs/results.md); on T-LESS seed 1, 15 and 30 alike,
        5 not enough (0.8 / 0.23).
    follow : bool
        Tracking by refinement (module notes, 2): a fixed camera (see `follow_hand`) whose last
        measurement the gate accepted is not searched; the part's contour is refined from its predicted pose against
        the region (:func:`tmpl.refine.refine_pose`, the detector's refinement settings at level
        0 alone, then where that fails verification at the detector's levels) and verified (:func:`tmpl.refine.verify`), and the verified pose goes in as the camera's one
        candidate, with the score of its last searched measurement and its significance less
        `follow_inflation` (the noise law's).  Where it fails verification the region is searched
        at the same step.  On by default since session 9, with `follow_joint_searched` and
        `follow_inflation` (session 8 had it off: without them estimator I's median NEES against
        the truth rose 1.6-2.4 times on four cells, below).
    follow_search_every : int
        With `follow`, each camera's region is searched at least every this many steps (the
        cameras staggered), which catches a track held on a wrong template or twin.
    follow_hand : bool
        With `follow`, the eye-in-hand camera follows too.  Off by default: its measurements
        alone feed estimator II, and refined from that estimator's prediction they held a wrong
        one there (T-LESS obj 05: estimate II 5-6 degrees off from step 60 to 120, decaying only
        at the searches, where the search's measurements had it reconciled with estimate I at
        step 60; fused 0.25 degrees against 0.21).  The fixed cameras' own measurements reach
        estimator I only where their joint measurement fails (``joint``), which is refined from
        its prediction anyway.  Tried again with `follow_inflation` 4 (session 9, tuning cells):
        estimate II 2.07 degrees against 0.96 on T-LESS obj 05, 1.91 against 1.21 on the bracket's
        main cell, though its NEES fell (the hand camera held its own errors).
    follow_joint_searched : bool
        With `follow` and ``joint``: no joint measurement at a step where every camera it would
        cover was followed.  Refined from estimator I's prediction against cameras refined from
        that prediction too, it re-measures the prediction (a fixed camera sees a part at rest the
        same way at every step) and was fed as new at every such step: session 8's follow fed
        bracket seed 2's joint measurement at 67 of 100 steps against 35 without follow, and
        estimator I's median NEES rose from 6.6 to 16.0 (T-LESS seed 1: 10.3 to 23.5; flange seeds
        1, 2: 6.3 to 10.2, 4.0 to 8.1), the errors unchanged: more confident, not more right.
    follow_inflation : float
        With `follow`, a followed measurement's covariance is its noise law's times this (its
        significance divided by the square root, recorded in the measurements so that ``tmpl
        fuse`` reproduces it; less where that reaches ``EstimatorParams.significance_floor``): the ``follow_search_every - 1`` followed measurements between two
        searches, started from the prediction, count together as one.  4 chosen over 1 on the
        tuning cells (main, bracket seeds 1-2, T-LESS obj 05, flange seeds 0-1): estimator I's
        median NEES 1.8-5.8 against 2.2-5.7, errors alike or closer (flange seed 0: estimate I
        0.3 mm / 0.25 deg against 0.4 / 0.30).

        Measured with the defaults against session 8's main (``/tmp/lead/track_v3.sh``, ten
        cells, steps 100-199; main's runs ``/tmp/cells/out/integ8_*``): the median 6-dof NEES of
        estimate I, II and fused at most 1.23 times main's on every cell (estimate I 0.20-1.04
        times, T-LESS obj 05 3.9 against 19.3; fused 0.13-1.21 times), every cell's fused
        estimate within 10 mm and 5 degrees and closer than every camera wherever main's was
        (all but bracket seed 3 and T-LESS obj 05, where neither was); fused medians within
        0.1 mm and 0.02 degrees of main's (flange seed 1 0.40 mm / 0.47 deg against 0.57 / 0.61;
        bracket seed 3 0.34 / 0.25 against 0.24 / 0.24).  ``scripts/bench_track.py --steps 60
        --rounds 3 --no-off --follow --baseline MAIN_SRC`` (interleaved, CPU steps/s, a machine
        loaded by other work, load 5-8): flange seed 1 17.4-20.5 against main's 10.5-13.4 (follow
        off, regions without turns: 14.2-14.8); the bracket's README cell 24.4-26.9 against
        12.8-15.9 (follow off: 15.1-15.4, as main).
    hypotheses : tmpl.pipeline.hypotheses.HypothesisParams
        The track's start (module notes, 3): before either estimator has a pose, every camera's
        candidates seed hypotheses tracked side by side, each with estimators of its own, scored
        by the log-likelihood ratio of a track (:mod:`tmpl.pipeline.hypotheses`); the estimators
        start from the best one's measurements once it is chosen, and feed nothing before.
        ``max_hypotheses`` 0: the first step's most significant find starts them, as before;
        with ``init_agree_m`` the agreement decides instead.
    estimator : EstimatorParams
    """

    candidates: int = 5
    threshold: float | None = None
    region_scale: float = 2.0
    region_margin_px: int = 24
    region_max_fraction: float = 0.5
    region_refine_top: int = 2
    region_refine_alternatives: int = 2
    region_refine_keep: int = 2
    lost_after: int = 3
    held_region: bool = True
    prior_patience: int = 30
    prior_max_std_m: float = 0.02
    prior_max_std_rad: float = 0.1
    near_symmetry_tol: float = 0.06
    hypothesis_every: int = 10
    hypothesis_margin: float = 0.1
    hypothesis_votes: int = 2
    hypothesis_radius_px: float = 2.5
    hypothesis_min_distinct: int = 3
    hypothesis_refit_margin: float = 0.005
    hypothesis_refit_cameras: int = 2
    threads: int | None = 1
    camera_threads: int = 1
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    init_agree_m: float | None = None
    corroborate_unverified: bool = False
    weak_min_confirmed: float = 0.6
    joint: bool = True
    joint_refine: object = None
    joint_inflation: float = 3.0
    joint_min_sigma_m: float = 2e-4
    joint_min_sigma_rad: float = 1e-3
    joint_samplings: int = 5
    joint_per_camera: bool = True
    joint_weight_steps: int = 9
    region_turns: bool = False
    follow: bool = True
    follow_search_every: int = 5
    follow_hand: bool = False
    follow_joint_searched: bool = True
    follow_inflation: float = 4.0
    hypotheses: HypothesisParams = field(default_factory=HypothesisParams)

    def __post_init__(self):
        if not (isinstance(self.camera_threads, (int, np.integer)) and self.camera_threads >= 1):
            raise InputError(f"camera_threads: expected an integer >= 1, got {self.camera_threads!r}")
        if not isinstance(self.joint, bool):
            raise InputError(f"joint: expected true or false, got {self.joint!r}")
        if not 1.0 <= self.joint_inflation < float("inf"):  # also refuses NaN
            raise InputError(f"joint_inflation: expected a finite factor >= 1, got {self.joint_inflation!r}")
        if not (isinstance(self.joint_samplings, (int, np.integer)) and 1 <= self.joint_samplings <= 16):
            raise InputError(f"joint_samplings: expected an integer 1..16, got {self.joint_samplings!r}")
        for name in ("joint_min_sigma_m", "joint_min_sigma_rad"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise InputError(f"{name}: expected a standard deviation in (0, 1), got {getattr(self, name)!r}")
        if not (isinstance(self.joint_weight_steps, (int, np.integer)) and self.joint_weight_steps >= 1):
            raise InputError(f"joint_weight_steps: expected an integer >= 1, got {self.joint_weight_steps!r}")
        if not 1.0 <= self.follow_inflation < float("inf"):  # also refuses NaN
            raise InputError(f"follow_inflation: expected a finite factor >= 1, got {self.follow_inflation!r}")
        for name in ("follow", "follow_hand", "follow_joint_searched", "region_turns", "joint_per_camera"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        if not (isinstance(self.follow_search_every, (int, np.integer)) and self.follow_search_every >= 1):
            raise InputError(f"follow_search_every: expected an integer >= 1, got {self.follow_search_every!r}")
        if not isinstance(self.corroborate_unverified, bool):
            raise InputError(f"corroborate_unverified: expected true or false, got {self.corroborate_unverified!r}")
        if self.init_agree_m is not None and not self.init_agree_m > 0.0:  # also refuses NaN
            raise InputError(f"init_agree_m: expected a distance > 0 (m) or None, got {self.init_agree_m!r}")
        if not np.isfinite(self.hypothesis_refit_margin):
            raise InputError(f"hypothesis_refit_margin: expected a finite share difference, got "
                             f"{self.hypothesis_refit_margin!r}")
        if not (isinstance(self.hypothesis_refit_cameras, (int, np.integer)) and self.hypothesis_refit_cameras >= 1):
            raise InputError(f"hypothesis_refit_cameras: expected an integer >= 1, got {self.hypothesis_refit_cameras!r}")
        if not 0.0 <= self.weak_min_confirmed <= 1.0:  # also refuses NaN
            raise InputError(f"weak_min_confirmed: expected a share in 0..1, got {self.weak_min_confirmed!r}")


def detection_pose(det):
    """The pose a detection contributes to the estimators: ``(R_cam_obj (3, 3), t_cam_obj (3,))``.

    The refined pose where the detector refined it (:attr:`tmpl.detect.Detection.pose`), else its
    coarse pose (the template's, corrected for the ray).
    """
    return det.pose


def to_measurement(camera, det):
    """A :class:`tmpl.detect.Detection` of `camera` as the estimators' Measurement."""
    R, t = detection_pose(det)
    return Measurement(camera, det.object, float(det.score), np.asarray(R, float), np.asarray(t, float),
                       float(det.significance))


@dataclass
class TrackStep:
    """What one step of the tracker gave.

    Attributes
    ----------
    estimate : StepEstimate
        ``T_base_obj`` estimates I, II and fused.
    step : Step
        The measurements fed to the filters (one per camera at most).
    detections : dict of str -> list of Detection
        Each camera's detections of the tracked part (full-image coordinates), best first.
    regions : dict of str -> (x0, y0, w, h) or None
        The region searched per camera (None: the whole image).
    accepted : set of str
        Cameras whose measurement the gate accepted.
    seconds : dict of str -> float
        Time per stage: 'detect' (all cameras), 'estimate'.
    followed : dict of str -> float
        The cameras tracked by refinement at this step (``TrackParams.follow``, not searched) and
        the seconds each took.
    searched : dict of str -> float
        The cameras searched at this step (a region or the whole image) and the seconds each
        detection took (with a failed following before it not counted); empty where the Tracker
        was given its own ``detect_many``.
    """

    estimate: StepEstimate
    step: Step
    detections: dict
    regions: dict
    accepted: set
    seconds: dict
    followed: dict = field(default_factory=dict)
    searched: dict = field(default_factory=dict)


class Tracker:
    """One part tracked with every camera of a workspace (the paper's Fig. 3).

    Parameters
    ----------
    detector : tmpl.detect.Detector
        Its databases; detections of other parts are ignored.
    workspace : tmpl.workspace.Workspace
    params : TrackParams
    obj : str, optional
        The tracked part's name (default: the detector's first database's part).
    detect_many : callable, optional
        ``detect_many([(image, camera, kwargs), ...]) -> [detections, ...]``: how a step's cameras
        are detected, e.g. in parallel (:class:`tmpl.cluster.DetectorPool`); default one after
        another with `detector`, here.
    prior : callable, optional
        ``prior(T_base_cam (4, 4), T_base_obj (4, 4)) -> T_base_obj (4, 4) or None``: what the cell
        knows of where the part can be (resting on the table in its stable pose, in the work area).
        A detection it refuses (None) is dropped before the choice; one it returns a pose for goes
        on with that pose (e.g. slid along the camera's ray onto the table).  None keeps every
        detection as it is.
    near_symmetries : ndarray, shape (n, 4, 4), optional
        ``T_obj_obj`` that turn the part into a near copy of itself (:func:`near_symmetries`), the
        identity left out.  Each candidate then stands for its twins too (the one nearest to the
        prediction is fed), and the held pose is tested against its twins on the images (module
        notes, 5).
    """

    def __init__(self, detector, workspace, params=TrackParams(), obj=None, near_symmetries=None, detect_many=None,
                 prior=None):
        _check_tracker_args(detector, workspace, params)
        self.detector, self.ws, self.params, self.prior = detector, workspace, params, prior
        self._own_detect = detect_many is None  # each camera's detection its own call (timed, threaded)
        self.detect_many = detect_many or (lambda reqs: [detector.detect(im, cam, **kw) for im, cam, kw in reqs])
        self._pool = None          # camera_threads: the threads running a step's cameras (made at the first step)
        self._step_views = {}      # this step's refinement view per camera (its request's image), shared
        names = [p.db.name for p in detector.parts]
        self.obj = obj or names[0]
        if self.obj not in names:
            raise InputError(f"track: no database for part {self.obj!r} (given: {', '.join(names)})")
        part = next(p for p in detector.parts if p.db.name == self.obj)
        db = part.db
        dp = getattr(detector, "params", None)  # a detector of another kind keeps its own settings
        # Weak finds (refined, failed verification) exist only where the part has a contour model.
        self._weak = params.corroborate_unverified and dp is not None and getattr(part, "contour", None) is not None
        keep = dp is not None and (dp.keep_unverified or self._weak)
        self._full_params = replace(dp, keep_unverified=True) if self._weak and not dp.keep_unverified else None
        self.twins = np.zeros((0, 4, 4)) if near_symmetries is None else np.asarray(near_symmetries, float).reshape(-1, 4, 4)
        self._region_params = None if dp is None else replace(
            dp, refine_top=min(dp.refine_top, params.region_refine_top),
            refine_alternatives=min(dp.refine_alternatives, params.region_refine_alternatives),
            refine_keep=min(dp.refine_keep, params.region_refine_keep), keep_unverified=keep,
            turn_tol=dp.turn_tol if params.region_turns or not len(self.twins) else 0.0)
        self._region_turns_off = self._region_params is not None and self._region_params.turn_tol != dp.turn_tol
        self._centre, self._radius = np.asarray(db.model_centre, float), 0.5 * db.diameter
        self.base = BaseEstimator(workspace, params.estimator, self.obj) if workspace.fixed else None
        self.hand = HandEstimator(workspace, params.estimator, self.obj) if workspace.hand else None
        self.reconcile = Reconciler(params.estimator)
        self.k = 0
        self.misses = {n: params.lost_after for n in workspace.cameras}
        self._est_misses = {"base": params.lost_after, "hand": params.lost_after}  # per estimator, any camera
        self._model = None
        self._scatter = ScatterPool(params.joint_weight_steps)  # joint_weight_steps: per camera
        self._scatter_generation = None  # estimator I's filter generation the pool's scatters are of
        self._votes = (None, 0)    # (twin index, consecutive tests it won)
        self.n_switches = 0
        self._part = part
        # follow needs the part's contour model and the detector's refinement settings
        self._can_follow = params.follow and getattr(part, "contour", None) is not None and hasattr(dp, "refinement")
        self._quality = {}         # follow: per camera (score, significance) of its last searched measurement
        self._bank = None          # the hypotheses of the start (module notes, 3), while they run
        self._rebank = None        # the hypotheses of a lost track's restart, while it is lost
        self.n_starts = 0          # starts chosen from the hypotheses

    def warm_up(self):
        """Load (or compile) now the kernels this tracker calls beyond the detector's
        (:meth:`tmpl.detect.Detector.warm_up`): the refinement against several cameras at once
        (the joint measurement's, the twin test's: one kernel for one to eight stacked views,
        :data:`tmpl.refine._VIEW_SLOTS`, which the detector's single camera loads too; one more per
        further eight, which the per-camera weighed joint stack reaches with three fixed cameras or
        more, each repeated up to ``JOINT_REPEAT_MOST`` times) and the twin test's distinctive
        points, on a noise image, so that the first steps are timed like the rest (a cold cache
        compiled them at the first joint measurement and twin test: several seconds).  Returns
        the tracker."""
        from ..refine import _VIEW_SLOTS, CameraView, distinctive_shares, refine_pose
        from .joint import JOINT_REPEAT_MOST

        model = self._contour_model()
        if model is None:
            return self
        cam = self._part.db.camera
        noise = np.random.default_rng(0).integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8)
        view = CameraView.from_image(noise, cam)
        T = make_T(np.eye(3), [0.0, 0.0, float(np.median(model.distance))] - model.centre)  # ahead, at a training distance
        weighed = JOINT_REPEAT_MOST * len(self.ws.fixed) if self.params.joint_per_camera else 0
        most = max(2, len(self.ws.cameras), weighed)  # the most views the tracker stacks
        for k in range(-(-most // _VIEW_SLOTS)):  # one kernel per multiple of _VIEW_SLOTS stacked views
            refine_pose(model, [view] * min(most, (k + 1) * _VIEW_SLOTS), T, joint_refine_params())
        if len(self.twins):
            distinctive_shares(model, view, T, T @ self.twins[0])
        return self

    def step(self, frames, T_base_hand=None, stamp=None, cameras=None):
        """Process one time step.

        Parameters
        ----------
        frames : dict of str -> ndarray (H, W[, 3]) uint8 or None
            Each camera's image; None or absent: no image (that camera skips the step).
        T_base_hand : ndarray, shape (4, 4), optional
            The eye-in-hand camera's pose from the arm's kinematics (required with one).
        stamp : float, optional
            Seconds (default: the step index).
        cameras : dict of str -> Camera, optional
            Intrinsics per camera; default the workspace's ``camera`` fields, else the training
            camera.

        Returns
        -------
        TrackStep
        """
        T_base_hand, stamp = _check_step_args(self.ws, frames, T_base_hand, stamp, cameras)
        k = self.k
        self.k += 1
        if self.hand is not None and T_base_hand is None:
            raise InputError(f"track: step {k} has no T_base_hand (the workspace has an eye-in-hand camera)")
        step = Step(k, float(k if stamp is None else stamp), None if T_base_hand is None else np.asarray(T_base_hand, float))
        t0 = time.perf_counter()
        for est in (self.base, self.hand):
            if est is not None:
                est.predict(step)
        t1 = time.perf_counter()
        regions, requests = {}, {}
        for name in self.ws.cameras:
            img = frames.get(name)
            if img is None:
                continue
            cam = self._camera(name, cameras)
            regions[name] = self._region(name, cam, step.T_base_hand)
            requests[name] = self._request(img, cam, regions[name])
        self._step_views = {}
        followed, found, searched = self._cameras(requests, regions, k)
        found = {n: self._own([followed[n][0]] if n in followed else found[n], regions[n]) for n in requests}
        if self.prior is not None:
            for name in found:
                found[name] = self._apply_prior(found[name], self._T_base_cam(name, step.T_base_hand))
        t2 = time.perf_counter()
        accepted = set()
        agreed = None
        ms = {n: [to_measurement(n, d) for d in found[n]] for n in found}
        strong = {n: [self._strong(d) for d in found[n]] for n in found}
        verified = {n: [bool(d.verified) for d in found[n]] for n in found}  # (the hypotheses' amplitude term)
        if self._needs_agreement():
            agreed = self._agreeing({n: ms[n] for n in ms if ms[n]}, step.T_base_hand, strong)
        elif self._needs_hypotheses():
            agreed = self._hypotheses(step, ms, strong, verified)
        guided = self._guided(step, ms, strong, verified) if agreed is None else {}
        guided = {**guided, **self._restart(step, ms, strong, verified)} if agreed is None else guided
        # Fixed cameras first: their estimate (this step's) judges the eye-in-hand camera's
        # candidates until estimator II has a pose of its own.
        t_joint = 0.0
        for est, names in ((self.base, self.ws.fixed), (self.hand, [self.ws.hand])):
            if est is None:
                continue
            if agreed is not None:
                picks = [agreed[n] for n in names if n in agreed]
            else:
                picks = [guided[n] if n in guided else self._choose(n, ms[n], step.T_base_hand, strong[n])
                         for n in names if n in found]
            picks = [m for m in picks if m is not None]
            if self._region_turns_off:
                picks = [self._refine_twin(m, ms[m.camera], requests[m.camera], regions[m.camera]) for m in picks]
            step.detections += picks
            if est is self.base and self.params.joint:
                tj = time.perf_counter()
                step.joint = self._joint(picks, requests, followed)
                t_joint = time.perf_counter() - tj
            took = est.update(picks, step.joint) if est is self.base else est.update(picks)
            for m in picks:
                if m.camera in took and m.camera not in followed:
                    self._quality[m.camera] = (m.score, m.significance)
            accepted |= took
            key = "hand" if est is self.hand else "base"
            self._est_misses[key] = 0 if took else self._est_misses[key] + 1
        for name in found:
            self.misses[name] = 0 if name in accepted else self.misses[name] + 1
        self.reconcile(self.base, self.hand, step.T_base_hand)
        t3 = time.perf_counter()
        p = self.params
        if len(self.twins) and p.hypothesis_every and k % p.hypothesis_every == 0:
            self._test_twins(frames, cameras, step)
        t4 = time.perf_counter()
        estimate = step_estimate(step, self.base, self.hand)
        self._step_views = {}
        return TrackStep(estimate, step, found, regions, accepted,
                         {"detect": t2 - t1, "estimate": (t1 - t0) + (t3 - t2) - t_joint, "joint": t_joint,
                          "twins": t4 - t3}, {n: v[1] for n, v in followed.items()}, searched)

    def _cameras(self, requests, regions, k):
        """Each camera's work of step `k` up to the estimators (module notes, 2): followed where
        :meth:`_may_follow` lets it and the following verifies, else its request detected.
        Returns ``(followed {camera: (Detection, seconds)}, found {camera: detections} of the
        searched ones, searched {camera: seconds of its detection}`` (empty with the Tracker's
        own ``detect_many``, which detects the searched cameras in one call after the
        followings)).  With ``camera_threads`` the cameras run at once, each camera's work as
        one after another would do it."""
        may = {n: self._may_follow(n, regions[n], k + i) for i, n in enumerate(requests)}
        if not self._own_detect:
            followed = {}
            for name in requests:
                if may[name]:
                    tf = time.perf_counter()
                    det = self._follow(name, requests[name][0], requests[name][1])[0]
                    if det is not None:
                        followed[name] = (det, time.perf_counter() - tf)
            rest = [n for n in requests if n not in followed]
            return followed, dict(zip(rest, self.detect_many([requests[n] for n in rest]))), {}
        pool = self._camera_pool() if len(requests) > 1 else None
        run = pool.map if pool is not None else map
        done = dict(zip(requests, run(lambda n: self._camera_work(n, requests[n], may[n]), requests)))
        followed = {n: (d, dt) for n, (kind, d, dt) in done.items() if kind == "followed"}
        found = {n: d for n, (kind, d, _) in done.items() if kind == "searched"}
        return followed, found, {n: dt for n, (kind, _, dt) in done.items() if kind == "searched"}

    def _camera_work(self, name, request, may_follow):
        """One camera's :meth:`_cameras` work: ``("followed", Detection, seconds)`` or
        ``("searched", detections, seconds of the detection)``."""
        t0 = time.perf_counter()
        if may_follow:
            det = self._follow(name, request[0], request[1])[0]
            if det is not None:
                return "followed", det, time.perf_counter() - t0
            t0 = time.perf_counter()
        img, cam, kw = request
        return "searched", self.detector.detect(img, cam, **kw), time.perf_counter() - t0

    def _camera_pool(self):
        """The threads of ``camera_threads`` (made once, each running numba's kernels on as many
        threads as the thread that made them), or None: one thread, or numba's threading layer
        is not thread-safe (``workqueue`` aborts the process on concurrent parallel kernels)."""
        n = min(self.params.camera_threads, len(self.ws.cameras))
        if n <= 1:
            return None
        if self._pool is None:
            import weakref
            from concurrent.futures import ThreadPoolExecutor

            import numba

            kernels = numba.get_num_threads()  # (starts numba's threading layer)
            if numba.threading_layer() == "workqueue":
                self._pool = False
            else:
                self._pool = ThreadPoolExecutor(n, thread_name_prefix="tmpl-camera",
                                                initializer=numba.set_num_threads, initargs=(kernels,))
                weakref.finalize(self, self._pool.shutdown, wait=False)
        return self._pool or None

    def _view(self, name, request):
        """Camera `name`'s refinement view of this step (:class:`tmpl.refine.CameraView` of its
        request's image, the region where one is searched, with the part's feature settings; its
        ``T_cam_base`` the identity), made once per step and shared by the following, the twin's
        refinement and the joint measurement (its gradients computed once)."""
        if name not in self._step_views:
            from ..refine import CameraView, GradientPyramid

            self._step_views[name] = CameraView(GradientPyramid(request[0], self._part.feature_params), request[1])
        return self._step_views[name]

    def _may_follow(self, name, region, phase):
        """Whether camera `name` is tracked by refinement at this step (``follow``): its region
        comes from its own estimator's prediction, the gate accepted its last measurement (and one
        of a search before), and `phase` (the step index plus the camera's, which staggers the
        cameras' searches) is no multiple of ``follow_search_every``."""
        if not self._can_follow or region is None or name not in self._quality or self.misses[name] > 0:
            return False
        if name == self.ws.hand and not self.params.follow_hand:
            return False
        return phase % self.params.follow_search_every != 0 and self._estimator(name).filter.ready

    def _follow(self, name, image, camera):
        """Camera `name`'s part refined from its predicted pose against `image` (its region, with
        the shifted `camera`) and verified: ``(Detection or None, CameraView)``; None where it
        failed verification (or ran out of correspondences).  The view is the step's (:meth:`_view`)."""
        from ..detect import Detection
        from ..refine import projected_box

        model = self._contour_model()
        view = self._view(name, (image, camera))
        # Level 0 alone first: the prediction lies within a pixel or two, and from it the coarse
        # level turned the bracket's part by 7 degrees in seed 4's left camera (level 0 alone: 0.5,
        # verified).  Where that fails verification, the detector's levels: flange seed 1's left
        # camera, level 0 alone 0.75 of the contour confirmed (lift 0.5), the levels 0.89.
        found = self._refine_verified(model, view, self.predicted_T_cam_obj(name),
                                      [(0,), tuple(self.detector.params.refinement.levels)])
        if found is None:
            return None, view
        T, ver = found
        score, sig = self._quality[name]
        sig = sig / np.sqrt(self.params.follow_inflation)
        c = T[:3, :3] @ self._centre + T[:3, 3]
        det = Detection(self.obj, -1, score, projected_box(model, view, T), T[:3, :3].copy(), T[:3, 3].copy(),
                        camera.project(c[None])[0], sig, camera, T[:3, :3].copy(), T[:3, 3].copy(),
                        float(ver.confirmed), float(ver.significance), True)
        return det, view

    def _refine_verified(self, model, view, T0, levels):
        """`T0` (4, 4) refined against one camera's `view` with the detector's refinement settings
        (no chamfer iterations) at each pyramid levels tuple of `levels` in turn, until one
        refinement keeps enough correspondences and passes verification: ``(T (4, 4),
        tmpl.refine.Verification)`` of that one, or None (the same levels are tried once)."""
        from ..refine import refine_pose, verify

        rp = self.detector.params.refinement
        for lv in dict.fromkeys(levels):
            res = refine_pose(model, [view], T0, replace(rp, levels=lv, chamfer_iter=0))
            if res.n_inliers < rp.min_points:
                continue
            ver = verify(model, view, res.T_base_obj, rp)
            if ver.passed:
                return res.T_base_obj, ver
        return None

    def _refine_twin(self, m, own, request, region):
        """Measurement `m` of a camera; where it is a near-symmetric twin of the camera's own
        measurements `own` (:meth:`_with_twins`: the detector's pose turned) from a region detected
        without the detector's turns (``region_turns``), that twin refined against the region
        (the detector's refinement at level 0 alone, from the turned pose) and verified, as the
        detector's turns were: the turned pose of another turn's refinement carries that
        refinement's fit of the other turn.  Kept turned where the refined one fails
        verification."""
        model = self._contour_model()
        if region is None or any(m is o for o in own) or model is None:
            return m
        view = self._view(m.camera, request)
        found = self._refine_verified(model, view, make_T(m.R_cam_obj, m.t_cam_obj), [(0,)])
        if found is None:
            return m
        T = found[0]
        return replace(m, R_cam_obj=T[:3, :3].copy(), t_cam_obj=T[:3, 3].copy())

    def _contour_model(self):
        """The tracked part's contour model (:class:`tmpl.refine.ContourModel`), or None without one."""
        if self._model is None:
            from ..refine import ContourModel

            db = next(p.db for p in self.detector.parts if p.db.name == self.obj)
            self._model = ContourModel.from_db(db) or False
        return self._model or None

    def _joint(self, picks, requests, followed=()):
        """This step's joint measurement of the fixed cameras whose own measurement estimator I's
        gate accepts (module notes, 4), or None: fewer than two of them, no pose or contour model
        yet, the refinement failed, or the joint pose contradicts the prediction or one of those
        cameras' own measurements (beyond the gate, their covariances summed).  Their own
        measurements then go in as without it, so a track that started on a wrong part restarts
        from them as before (the gate rejects them; ``reinit_after``): refined from a wrong
        prediction, the joint pose fits the wrong part in every image and would hold it there
        (T-LESS seed 1: a distractor 235 mm away that the left camera saw first)."""
        from ..estimation.estimators import _PoseFilter
        from ..estimation.types import PoseEstimate

        if not self.base.filter.ready:
            return None
        gate = self.params.estimator.gate_chi2
        own = [m for m in picks if m.object == self.obj and self.base.distances([m])[0] <= gate]
        names = [m.camera for m in own]
        if len(names) < 2 or (self.params.follow_joint_searched and all(n in followed for n in names)):
            return None
        model = self._contour_model()
        if model is None:
            return None
        # each camera's image as detected this step (`requests`): the searched crop, which holds the
        # part, where a region was searched (its gradients are all the refiner needs); the step's
        # view of it (:meth:`_view`), whose gradients a following or a twin's refinement made already
        views = [replace(self._view(n, requests[n]), T_cam_base=invert_T(self.ws.cameras[n].T_base_cam)) for n in names]
        p = self.params
        pool = self._camera_pool()
        if self._scatter_generation != self.base.filter.generation:  # restarted or reset: scatters of its own
            self._scatter.clear()
            self._scatter_generation = self.base.filter.generation
        scatter = self._scatter.for_cameras(names) if p.joint_weight_steps > 1 else None
        out = joint_refine(model, views, self.base.filter.estimate().T, p.joint_refine, p.joint_inflation,
                           p.joint_min_sigma_m, p.joint_min_sigma_rad, p.joint_samplings, p.joint_per_camera,
                           map if pool is None else pool.map, scatter)
        if out is None:
            return None
        T, P_t, P_v = out
        j = JointMeasurement(tuple(names), self.obj, T[:3, :3].copy(), T[:3, 3].copy(), P_t, P_v)
        z = self.base.joint_measurement(j)
        if self.base.filter.distances([z])[0] > gate:
            return None
        d2 = _PoseFilter.distances_to(PoseEstimate(*z), [self.base.measurement(m) for m in own])
        return j if np.all(d2 <= gate) else None

    def _camera(self, name, cameras):
        """Camera `name`'s intrinsics at this step: the recording's (`cameras`), else the workspace's."""
        return (cameras or {}).get(name) or self.ws.camera(name, self.detector.parts[0].db.camera)

    def _T_base_cam(self, name, T_base_hand):
        """Camera `name`'s pose in the base frame at a step: the forward kinematics `T_base_hand`
        for the eye-in-hand camera, the workspace's calibration for a fixed one."""
        return T_base_hand if name == self.ws.hand else self.ws.cameras[name].T_base_cam

    def _needs_agreement(self):
        """Whether the first estimate waits for two cameras that agree (``init_agree_m``): while
        neither estimator has a pose, for ``prior_patience`` steps, in a workspace of two cameras
        or more (a step where fewer than two cameras found the part then feeds nothing, rather
        than one camera's find alone starting an estimator)."""
        if self.params.init_agree_m is None or self.k > self.params.prior_patience or len(self.ws.cameras) < 2:
            return False
        return not any(e is not None and e.filter.ready for e in (self.base, self.hand))

    def _needs_hypotheses(self):
        """Whether the hypotheses choose this step's measurements (``TrackParams.hypotheses``):
        while neither estimator has a pose (the start), unless switched off."""
        if not self.params.hypotheses.max_hypotheses:
            return False
        return not any(e is not None and e.filter.ready for e in (self.base, self.hand))

    def _restart(self, step, ms, strong, verified):
        """A lost track's restart from hypotheses (``TrackParams.hypotheses``): while an
        estimator's gate has rejected every measurement fed since its last accepted one, every
        camera's candidates seed and feed hypotheses as at the start; at the step where the
        estimator restarts (its ``EstimatorParams.reinit_after``-th such step, from the last
        measurement fed: :meth:`tmpl.estimation.estimators._PoseFilter.update`), its cameras are
        fed the best hypothesis's measurements in place of their most significant finds, and that
        hypothesis guides the estimators after (:meth:`_guided`).  Returns ``{camera:
        measurement}`` at that step, else empty."""
        hp = self.params.hypotheses
        lost = [e for e in (self.base, self.hand) if e is not None and e.filter.ready and e.filter.rejected_steps > 0]
        if not hp.max_hypotheses or not lost:
            self._rebank = None
            return {}
        if self._rebank is None:
            self._rebank = HypothesisBank(self.ws, self.params.estimator, hp, self.obj, self._confident)
        self._rebank.step(step, ms, strong, verified)
        due = [e for e in lost if e.filter.rejected_steps >= self.params.estimator.reinit_after - 1]
        best = self._rebank.best()
        if not due or best is None:
            return {}
        names = {n for e in due for n in (self.ws.fixed if e is self.base else [self.ws.hand])}
        self._bank, self._rebank = self._rebank, None
        self._bank.chosen = best
        self.n_starts += 1
        return {n: m for n, m in best.fed.items() if n in names}

    def _guided(self, step, ms, strong, verified):
        """After the start's choice, ``{camera: measurement or None}`` of the chosen hypothesis
        while the estimators are vaguer than it (``HypothesisParams.guide_ratio``), else empty."""
        if self._bank is None or self._bank.chosen is None:
            return {}
        out = self._bank.guide(step, ms, strong, verified, self.base, self.hand, self.params.lost_after)
        if out is None:
            self._bank = None
            return {}
        return out

    def _hypotheses(self, step, ms, strong, verified):
        """This step of the start's hypotheses (:class:`tmpl.pipeline.hypotheses.HypothesisBank`):
        ``{camera: measurement}`` of the chosen one where one is chosen at this step, else empty
        (nothing is fed while they run)."""
        if self._bank is None:
            self._bank = HypothesisBank(self.ws, self.params.estimator, self.params.hypotheses, self.obj,
                                        self._confident)
        chosen = self._bank.step(step, ms, strong, verified)
        if chosen is None:
            return {}
        self.n_starts += 1
        return chosen

    def _strong(self, det):
        """Whether a detection may go in on its own (verified), or only where another camera
        corroborates it (``corroborate_unverified``: a refined find that failed verification)."""
        return not self._weak or bool(det.verified)

    def _agreeing(self, ms, T_base_hand, strong=None):
        """``{camera: measurement}`` of the cameras that agree (``init_agree_m``), or empty.

        Every pair of candidates of two cameras within ``init_agree_m`` of each other is a
        hypothesis, joined by each other camera's candidate nearest to the pair's midpoint where
        it lies within ``init_agree_m`` of it.  `strong` (per camera, a bool per measurement;
        default all True; :meth:`_strong`): a hypothesis needs one strong member, or three
        cameras.  The one with the most cameras wins, then the most strong members, then the
        closest pair.
        """
        pos = {}
        for n, v in ms.items():
            T = self._T_base_cam(n, T_base_hand)
            pos[n] = [T[:3, :3] @ m.t_cam_obj + T[:3, 3] for m in v]
        ok = {n: [True] * len(v) for n, v in ms.items()} if strong is None else strong
        names, tol = list(ms), self.params.init_agree_m
        best, best_key = {}, None
        for a in range(len(names)):
            for b in range(a + 1, len(names)):
                na, nb = names[a], names[b]
                for i, pa in enumerate(pos[na]):
                    for j, pb in enumerate(pos[nb]):
                        d = float(np.linalg.norm(pa - pb))
                        if d > tol:
                            continue
                        centre = 0.5 * (pa + pb)
                        pick = {na: i, nb: j}
                        for n in names:
                            if n not in pick:
                                dn = [float(np.linalg.norm(p - centre)) for p in pos[n]]
                                if min(dn) <= tol:
                                    pick[n] = int(np.argmin(dn))
                        n_strong = sum(ok[n][k] for n, k in pick.items())
                        if n_strong == 0 and len(pick) < 3:
                            continue
                        key = (len(pick), n_strong, -d)
                        if best_key is None or key > best_key:
                            best, best_key = {n: ms[n][k] for n, k in pick.items()}, key
        return best

    def _apply_prior(self, dets, T_base_cam):
        """The detections the prior keeps, each with the pose it gives (as the refined pose)."""
        out = []
        for d in dets:
            T = self.prior(T_base_cam, T_base_cam @ d.T_cam_obj)
            if T is not None:
                T_cam_obj = invert_T(T_base_cam) @ T
                out.append(replace(d, R_cam_obj_refined=T_cam_obj[:3, :3], t_cam_obj_refined=T_cam_obj[:3, 3]))
        return out

    def _estimator(self, name):
        return self.hand if name == self.ws.hand else self.base

    def predicted_T_cam_obj(self, name):
        """The predicted pose of the part in camera `name` (4, 4), or None before any estimate."""
        est = self._estimator(name).filter.estimate()
        if est is None:
            return None
        if name == self.ws.hand:
            return est.T
        return invert_T(self.ws.cameras[name].T_base_cam) @ est.T

    def _region(self, name, cam, T_base_hand=None):
        """The crop ``(x0, y0, w, h)`` to search, or None for the whole image.

        A camera whose own measurements the gate has not accepted for ``lost_after`` steps still
        searches a region while its estimator has accepted another camera's within them: the
        prediction is held there, and a camera whose finds the gate keeps rejecting (a fixed camera
        that sees the flange only at a wrong turn) found the same finds on its whole image at three
        times the cost (flange seed 1, torso camera: 36 of 60 steps).  Before its estimator has a
        pose, a camera searches about the other estimator's (as that pose judges its candidates
        then, module notes 3) where that is confident (``prior_max_std_m``/``_rad``) and has
        accepted a measurement within ``lost_after`` steps: the bracket's eye-in-hand camera,
        which finds nothing verified from afar, searched its whole image at the first 21 steps.
        A camera whose own track is lost (its estimator has accepted nothing for ``lost_after``
        steps either) searches about that other pose too, where it is confident: the eye-in-hand
        camera is its estimator's only camera, and on the bracket's README cell, with the
        detector's interior check on, it lost its first pose and searched its whole image at 33
        of the first 60 steps (72-81 ms each against 20-45 in a region)."""
        key, other = ("hand", "base") if name == self.ws.hand else ("base", "hand")
        T = self.predicted_T_cam_obj(name)
        if T is not None and self.misses[name] >= self.params.lost_after and (
                self._est_misses[key] >= self.params.lost_after or not self.params.held_region):
            T = None  # lost: about the other estimator's pose, as before a pose of its own
        if T is None:
            prior = self._prior(name, T_base_hand) if self._est_misses[other] < self.params.lost_after else None
            if prior is None or not self._confident(prior):
                return None
            T = prior.T if name == self.ws.hand else invert_T(self.ws.cameras[name].T_base_cam) @ prior.T
        c = T[:3, :3] @ self._centre + T[:3, 3]
        if c[2] <= self._radius:
            return None
        u, v = cam.project(c[None])[0]
        half = self.params.region_scale * 0.5 * (cam.fx + cam.fy) * self._radius / c[2] + self.params.region_margin_px
        align = 16  # the coarsest grid of the default pyramid (2 levels, T 8): crops keep the image's grid
        x0 = max(0, int(np.floor((u - half) / align)) * align)
        y0 = max(0, int(np.floor((v - half) / align)) * align)
        x1, y1 = min(cam.width, int(np.ceil(u + half))), min(cam.height, int(np.ceil(v + half)))
        w, h = x1 - x0, y1 - y0
        if w < 32 or h < 32:
            return None  # the prediction left the image: search it all
        if w * h > self.params.region_max_fraction * cam.width * cam.height:
            return None
        return (x0, y0, w, h)

    def _request(self, img, cam, region):
        """What to detect for one camera: ``(image or its crop, camera, detect kwargs)``."""
        kw = {"top_k": self.params.candidates}
        if self.params.threshold is not None:
            kw["threshold"] = self.params.threshold
        if region is None:
            if self._full_params is not None:
                kw["params"] = self._full_params
            return img, cam, kw
        if self._region_params is not None:
            kw["params"] = self._region_params
        x0, y0, w, h = region
        return np.ascontiguousarray(img[y0:y0 + h, x0:x0 + w]), cam.shifted(x0, y0, w, h), kw

    def _own(self, dets, region):
        """The tracked part's detections (best first, at most ``candidates``), in full-image pixels;
        with ``corroborate_unverified`` the refined ones only: verified, or weak with at least
        ``weak_min_confirmed`` of their contour confirmed (the coarse finds refinement did not
        reach, which ``keep_unverified`` returns too, stay out)."""
        if region is not None:
            x0, y0 = region[:2]
            dets = [replace(d, bbox=d.bbox + np.array([x0, y0, 0, 0], float), centre_px=d.centre_px + [x0, y0])
                    for d in dets]
        w = self.params.weak_min_confirmed
        return [d for d in dets if d.object == self.obj
                and (not self._weak or (d.refined and (d.verified or d.verification >= w)))]

    def _choose(self, name, ms, T_base_hand, strong=None):
        """The measurement of one camera (module notes, 3), or None.

        `strong` (a bool per measurement, default all True; :meth:`_strong`): a weak one goes in
        only where the other estimator's pose gates it in, before this camera's estimator has a
        pose (``corroborate_unverified``)."""
        strong = [True] * len(ms) if strong is None else list(strong)
        est = self._estimator(name)
        if len(self.twins) and (est.filter.ready or self._prior(name, T_base_hand) is not None):
            n_twins = 1 + len(self.twins)
            ms = [t for m in ms for t in self._with_twins(m)]
            strong = [s for s in strong for _ in range(n_twins)]
        first = next((m for m, s in zip(ms, strong) if s), None)  # the most significant strong one
        if est.filter.ready:
            ms = [m for m, s in zip(ms, strong) if s]  # the own gate takes strong measurements only
            if not ms:
                return None
            d2 = est.distances(ms)
        else:
            prior = self._prior(name, T_base_hand)
            if prior is None or self.misses[name] >= self.params.prior_patience:
                return first
            if not ms or not self._confident(prior):
                return None  # wait for the other estimate to settle
            d2 = est.distances(ms, prior)
        i = int(np.argmin(d2))
        if d2[i] <= self.params.estimator.gate_chi2:
            return ms[i]
        return None if not est.filter.ready else first

    def _with_twins(self, m):
        """A measurement and its near-symmetric twins ``T_cam_obj @ S`` (the measurement first)."""
        out = [m]
        for S in self.twins:
            out.append(replace(m, R_cam_obj=m.R_cam_obj @ S[:3, :3], t_cam_obj=m.R_cam_obj @ S[:3, 3] + m.t_cam_obj))
        return out

    def _views(self, frames, cameras, T_base_hand):
        """Every camera's image of this step as a refinement view (with its ``T_cam_base``)."""
        from ..refine import CameraView

        views = []
        for name, img in frames.items():
            if img is None:
                continue
            cam = self._camera(name, cameras)
            views.append(CameraView.from_image(img, cam, invert_T(self._T_base_cam(name, T_base_hand))))
        return views

    def _test_twins(self, frames, cameras, step):
        """The held pose against its near-symmetric twins on this step's images (module notes, 5)."""
        from ..refine import RefineParams, refine_pose

        held = step_estimate(step, self.base, self.hand).fused
        if held is None:
            return
        model = self._contour_model()
        views = self._views(frames, cameras, step.T_base_hand)
        if model is None or not views:
            return
        pool = self._camera_pool()
        if pool is not None:  # each image's gradients at the refiner's levels, at once
            levels = RefineParams().levels
            list(pool.map(lambda v: v.grads.level(max(levels)), views))
        T = refine_pose(model, views, held.T).T_base_obj
        p = self.params
        gains = twin_gains(model, views, T, self.twins, p.hypothesis_radius_px, p.hypothesis_min_distinct,
                           map if pool is None else pool.map)
        margin = p.hypothesis_margin
        if not np.isfinite(gains).any():   # no camera tells them apart where they differ
            gains = refit_gains(model, views, T, self.twins, p.hypothesis_refit_cameras)
            margin = p.hypothesis_refit_margin
        best = int(np.nanargmax(gains)) if np.isfinite(gains).any() else -1
        if best < 0 or gains[best] < margin:
            self._votes = (None, 0)
            return
        best += 1
        votes = self._votes[1] + 1 if self._votes[0] == best else 1
        self._votes = (best, votes)
        if votes < self.params.hypothesis_votes:
            return
        self._votes = (None, 0)
        self.n_switches += 1
        step.twin = self.twins[best - 1]      # recorded, so that tmpl fuse turns its estimators too
        turn_estimators(self.base, self.hand, step.twin)

    def _prior(self, name, T_base_hand):
        """The other estimator's pose in the frame of camera `name`'s estimator, or None."""
        other = self.base if name == self.ws.hand else self.hand
        e = other.filter.estimate() if other else None
        if e is None:
            return None
        kin = kinematics(self.ws)
        return to_hand(e, T_base_hand, kin) if name == self.ws.hand else to_base(e, T_base_hand, kin)

    def _confident(self, est):
        """Whether a pose estimate is sharp enough to judge another camera's candidates."""
        p = self.params
        return (np.sqrt(np.linalg.eigvalsh(est.P_t)[-1]) <= p.prior_max_std_m
                and np.sqrt(np.linalg.eigvalsh(est.P_v)[-1]) <= p.prior_max_std_rad)


def _check_tracker_args(detector, workspace, params):
    """`Tracker`'s arguments at the library's boundary (each was an AttributeError deep inside)."""
    for name, value, ok, hint in (
            ("detector", detector, hasattr(detector, "parts") and hasattr(detector, "detect"),
             "a tmpl.detect.Detector (Detector([db_path, ...]))"),
            ("workspace", workspace, all(hasattr(workspace, a) for a in ("cameras", "fixed", "hand")),
             "a tmpl.workspace.Workspace (load_workspace(path))"),
            ("params", params, isinstance(params, TrackParams), "TrackParams")):
        if not ok:
            raise InputError(f"track: {name}: expected {hint}, got {type(value).__name__}")


def _check_step_args(ws, frames, T_base_hand, stamp, cameras):
    """`Tracker.step`'s arguments at the library's boundary: `frames` and `cameras` keyed by the
    workspace's camera names (a misspelt name was silently a camera without an image), a rigid
    T_base_hand (a NaN or a 3x3 one went into the estimators), a finite stamp.  Returns
    (T_base_hand as (4, 4) float64 or None, stamp as float or None)."""
    from collections.abc import Mapping

    from ..checks import number, rigid
    from ..detect import _camera_like

    for what, d in (("frames", frames), ("cameras", cameras)):
        if d is None and what == "cameras":
            continue
        if not isinstance(d, Mapping):
            raise InputError(f"track: {what}: expected a dict keyed by camera name, got {type(d).__name__}")
        unknown = [str(n) for n in d if n not in ws.cameras]
        if unknown:
            raise InputError(f"track: {what}: no camera {', '.join(map(repr, unknown))} in the workspace "
                             f"(its cameras: {', '.join(ws.cameras)})")
    for name, cam in (cameras or {}).items():
        if cam is not None and not _camera_like(cam):
            raise InputError(f"track: cameras[{name!r}]: expected a tmpl.camera.Camera, got {type(cam).__name__}")
    if T_base_hand is not None:
        T_base_hand = rigid(T_base_hand, "track: T_base_hand")
    if stamp is not None:
        stamp = number(stamp, "track: stamp (s)")
    return T_base_hand, stamp
