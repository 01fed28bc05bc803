"""Detect trained parts in an image: LINE-2D matching, NMS, coarse 6D poses, refined and verified.

``Detector(databases)`` prepares every database once; ``Detector.detect(image, camera)`` runs per
frame (the multi-camera pipeline calls it for every camera at every step).

Ranking.  A LINE-2D score is the mean similarity of a template's features; how much a score proves
depends on the template.  A small template (a far, edge-on view: a few short straight edges)
reaches 90 on clutter that a large one, off by a few degrees from the true pose, cannot reach on the
part itself.  Detections are therefore ranked by their *significance* (:func:`significance`): how
many standard deviations the score lies above what the same template scores at a random place of
the same image, counting features closer than ``evidence_cell_px`` as one piece of evidence.  The
threshold still applies to the score.  ``DetectParams(rank="score")`` ranks by score as plain
LINE-2D does.

Refinement (on by default, ``DetectParams(refine=False)`` for the coarse poses alone).  The best
``screen_top`` places after NMS (finds down to ``refine_margin`` below the threshold), each with up
to ``refine_alternatives`` templates of different viewpoints, are screened by a quick refinement;
the places, best screened first (by the lift of the screened contour over chance nearby), at most
``refine_top`` of them, are refined against the image's edges to the end (then once more within
``polish_px`` pixels) and verified
(:mod:`tmpl.refine`, :meth:`Detector._refine`) until ``refine_keep`` are kept; those that fail
verification are dropped (so they do not count towards ``refine_keep``, and on a cluttered image
every screened place may be refined; where a place's finished finds fit the outline and the
interior points refuse them, its other screened finds are finished too, ``finish_on_outline``)
and the rest ranked by their verification significance (each finished from the best of its
screened pose and a few other starts, ``depth_starts``); the ``rescue_top`` failed places that
confirm most are refined again from other starts and kept where verification and their interior
points confirm them (:meth:`Detector._rescue`).  Each place's verified best is refined once
more turned by each near-symmetry of its part (``turn_tol``), and the image decides between the
two where their contours differ.  Where the recall is lost and why these stages
exist: ``scripts/bench_detect.py --breakdown``.  A Detection keeps its coarse pose in ``R_cam_obj``/``t_cam_obj`` (their
meaning since detection JSON format 1) and carries the refined one beside it; :attr:`Detection.pose`
is the best available, the one consumers use.  Parts whose database predates contour models
(format 1) are not refined: their finds keep the coarse pose, after the verified ones.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import InputError
from .features import FeatureParams
from .frames import make_T
from .images import as_rgb
from .match import MAX_SIMILARITY, ImagePyramid, MatchParams, box_iou, nms, prepare_level, search
from .pose import coarse_pose
from .refine import (CameraView, ContourModel, GradientPyramid, RefineParams, confirmed_share, distinctive_shares,
                     projected_box, refine_pose, verify)
from .templates import TemplateDB, load_db

__all__ = ["DetectParams", "Detection", "Detector", "detect", "significance", "as_rgb", "nms", "box_iou"]
# nms and box_iou live in tmpl.match (the search); re-exported here where they were first.


@dataclass(frozen=True)
class DetectParams:
    """Detection parameters.

    Attributes
    ----------
    threshold : float
        Minimum final score (0-100) of a detection (of an unverified one, with refinement: see
        `refine_margin`).
    coarse_margin : float
        The coarsest level keeps candidates down to ``threshold - coarse_margin``.
    top_k : int
        Detections returned at most (after NMS), best first.
    nms_iou : float
        A detection overlapping a better one by more than this IoU is dropped (across positions,
        templates and parts).
    rank : {'significance', 'score'}
        What "better" means, for NMS and for the order of the detections (see the module notes).
    evidence_cell_px : int or None
        Features of a template within one cell of this size (level-0 pixels) count as one
        independent piece of evidence; None: twice the level-0 spreading size.
    match : MatchParams
    refine : bool
        Refine and verify the best finds (see the module notes).
    refine_top : int
        How many places are refined to the end at most (the best screened of the `screen_top`
        best finds after NMS); the detections are the verified among them (at most `top_k`).
    screen_top : int or None
        How many of the best finds after NMS are screened (their places; `refine_top` where
        that is more; None: `refine_top`, so that a lighter refinement, e.g. the tracker's in a
        region, screens as few).  Screening is cheap (a few iterations at the coarse level on every other
        contour point, under a millisecond per find), finishing is not; on the LM-O photographs
        the truth's place ranks 15th-35th by significance on about half the bracket's misses, and
        screens first among them on some (``scripts/bench_detect.py``, seeds 0-2).
    screen_rank : {'share', 'lift'}
        What orders the screened places for refinement: the share of the contour the image
        confirms at the screened pose, or that share's lift over verification's local chance
        model (:attr:`tmpl.refine.Verification.lift`: on dense texture, chance nearby confirms
        much of any contour).  Over seeds 0-2 of ``scripts/bench_detect.py`` (12 images per part
        and background, every finished find polished, ``polish_min_share`` 0): 24 places screened by share 6 false finds in the top 5 (the
        8 by share before: 4), by lift 4, 16 by lift 3, with as many or more right ones; 16 by
        lift cost 29-32 % more CPU per image on the photographs (with the gated polish), so the
        default stays 8 by share.
    screen_significance : float
        Added to each screened find's score (`screen_rank`): this weight times its place's coarse
        significance (that of the place's find kept by NMS; within a place the screened scores
        alone decide), so that the screening re-weighs the search's own ranking by the contour
        rather than replacing it; 0: the screened score alone.  Why it is not the default: on
        the LM-O photographs the coarse significance ranks the truth's place better than every
        contour score tried (``scripts/screen_ranks.py``: bracket over photographs, seeds 0-1,
        the truth's place within the first 8 places on 16 of 19 images by significance, 13 by
        today's screened share, 4-6 by the share at the coarse pose unrefined, 14 by the share
        of edges within 3 pixels lifted over the contour shifted by 7), and mixing the two
        (0.1-0.2 with 16 or 24 places screened and 6 finished, dev seeds 0-2 of
        ``scripts/bench_detect.py``) won one image of 36 on the bracket over photographs and lost
        one or two of T-LESS obj 05's on either background; on the LM-O frames it won on the
        frames it was chosen on and lost on the next ones (:class:`tmpl.dataset.run.DatasetDetectConfig`).
    refinement : tmpl.refine.RefineParams
    refine_alternatives : int
        Templates refined per place at most: the best find kept by NMS and the best of those it
        suppressed whose templates turn the part by at least `alternative_min_deg` from every one
        chosen before (another viewpoint of the same place: the best-scoring template of a place is
        often a flipped or far-off view of a part whose true view scores a little lower); the
        place keeps its best-verified refinement.  1: the kept find alone.
    alternative_min_deg : float
    refine_margin : float
        With refinement, finds scoring down to ``threshold - refine_margin`` are refined too, and
        those that pass verification are detections whatever their score: a part seen between
        two template poses scores below the best template's, and the verification at the
        refined pose, not the coarse score, is then the evidence.  Finds below the threshold that
        fail verification are dropped even with `keep_unverified`.
    refine_keep : int
        Places kept at most: the screened places are refined to the end and verified, best
        screened first, until this many are kept (verified ones; with `keep_unverified`, any), see
        :meth:`Detector._refine`.
    screen_step, screen_iter : int
        Screening refines with every `screen_step`-th contour point, at most `screen_iter`
        iterations.
    turn_tol : float
        Each place's best refined find, where it confirms at least ``min_confirmed`` of its
        contour (:class:`tmpl.refine.RefineParams`), is also refined turned by
        every near-symmetry of its part (:meth:`tmpl.refine.ContourModel.near_symmetries` with
        this tolerance; 0: none), and the place keeps the better of the two where the image
        confirms more of what tells them apart (:meth:`_best_of_place`): a part whose outline is
        nearly symmetric is found by templates of either turn alike, and the matcher's best is
        often the wrong one (T-LESS obj 05 turned by 180 degrees about its axis was the top find
        on 5 of 24 analysis scenes, seed 100 of the benchmark's scene generator).
    turn_finish_top : int
        Of a place's turned starts (``turn_tol``), only this many are refined: those the image
        confirms most where each differs from the place's best find
        (:func:`tmpl.refine.distinctive_shares` at the turned start, before any refinement);
        0: every one.  A near-round part has many turns (the flange 7, T-LESS obj 02 and 04 7),
        and finishing every one cost the flange 18 % of its time per image.  2 (set before any
        run; `scripts/bench_detect.py --seed 7`, recall@1 synthetic / photographs against all
        turns finished): T-LESS obj 02 0.67 / 0.67 -> 0.58 / 0.75, obj 04 0.67 / 0.50 -> 0.67 /
        0.67, the flange 0.17 / 0.33 -> 0.25 / 0.33, obj 05 and 06 (5 turns) unchanged (0.92 /
        0.67, 0.75 / 0.50); the flange's time 1.52x -> 1.43x linemod's ``match`` on synthetic
        clutter, 0.95x -> 0.86x over photographs (`scripts/bench_against.py`, interleaved).
    chamfer_retry : int
        A place's refined find that fails verification is refined again from its coarse pose with
        the directional chamfer stage first (:mod:`tmpl.chamfer`, this many iterations; the
        refinement's other settings) and takes the new pose where it verifies with a lift at least
        `retry_lift` above ``min_lift`` (a second start fits clutter too); 0: no retry.  Only
        the place's best screened find is retried.  Off by default: on ``scripts/bench_detect.py``'s
        scenes (seeds 0 and 7, 12 images per part and background, 96 in all) 10 iterations and
        `retry_lift` 0.2 gained the bracket over real photos one image per seed (0.58 -> 0.67),
        lost T-LESS obj 05 over real photos one (seed 0), let two more false finds through and
        cost 1-46 % more time per image (interleaved; the distance tensor is most of it).  With
        the stage in every screening instead, recall fell (bracket 0.83 -> 0.75 synthetic,
        0.58 -> 0.50 real, seed 0).
    retry_lift : float
        See `chamfer_retry` (a share, 0..1; 0.1 let 6 more false finds through on the 96 images).
    interior_retry_scale : float
        A refined find whose outline passes verification and whose interior points fail it
        (:attr:`tmpl.refine.RefineParams.min_interior_lift`) is refined once more at level 0 with
        this `start_scale` (:class:`tmpl.refine.RefineParams`: the polar points' robust scale wide
        at first, so that they pull from afar) and kept so where it then passes; 0: never.  Such
        finds were 8-12 degrees off (the outline fitted, the creases not): on seed 0 of
        ``scripts/bench_detect.py``'s scenes 2 of the 3 that the interior check refused came back
        within a degree.
    finish_on_outline : bool
        Where none of a place's finished finds verifies but one passes the outline's checks (its
        interior points refuse it: the part turned so that its outline stays, T-LESS obj 05 by 38
        degrees about its axis, say), the place's other screened finds are finished too (the
        screening ranks by the outline, which cannot tell such turns apart): on seed 0 of
        ``scripts/bench_detect.py``'s scenes a find 20 degrees off, screened third, came back.
        With the interior check off (:meth:`outline_only`) it never applies.
    polish_px : int
        A place's find, once refined at the refinement's levels, is refined once more at level 0
        searching only +- this many pixels along each normal (0: no such stage): the levels'
        search (``refinement.search_px``) takes the strongest edge in reach, which on dense
        texture can be a neighbouring one; within a pixel or two of the truth, the nearest edge
        is the part's own.  From the coarse poses over the truth within 15 degrees
        (``scripts/bench_detect.py``'s scenes over the LM-O photographs, seeds 0-2), screened and
        finished as the detector does, 0.64 of the bracket's and 0.61 of T-LESS obj 05's were
        right and verified, 0.76 and 0.67 with a polish of 2 px (0.70 for the bracket with 6 more
        iterations at the levels' search instead); on synthetic clutter unchanged (0.84).
    polish_min_share : float
        Only finds whose contour the image confirms this share of at the levels' pose are
        polished (:func:`tmpl.refine.confirmed_share`; verification asks ``min_confirmed``): on
        the photographs most finished finds lie on clutter, and polishing every one cost 15-17 %
        more CPU time per image (``scripts/bench_detect.py``'s scenes, seed 0).
    twin_interior : bool
        The choice between a place's find and its near-symmetric turn
        (:func:`tmpl.refine.distinctive_shares`) counts the interior points too.
    rescue_top : int
        Where no finished place passes verification, the `rescue_top` whose best find confirms
        most (at least `rescue_min_share` of its contour) are refined again from other starts
        (:meth:`Detector._rescue`): from the find's coarse pose at level 0 alone, and where that
        fails, from its refined pose turned by +-`rescue_turn_deg` about each camera axis (the
        six screened, the best finished); a rescued pose counts where it verifies and its interior
        points lift at least `rescue_interior_lift` (a second start fits clutter too: without that
        bar 3 clutter finds of 36 photographs got through, each with an interior lift of 0.23-0.40,
        the rescued true ones 0.87-0.95).  0: no rescue (:meth:`outline_only`: none, not measured
        on the tracking cells).  Why: on ``scripts/bench_detect.py``'s scenes (seeds 0-2) 19 of
        the 45 misses had the truth's place refined, from coarse starts 8-17 degrees off, to a
        wrong pose (``--breakdown``: "wrong pose: none in pool"), and the refiner kept the truth
        from the truth itself: the starts, not the image, were at fault; most ended 5-14 degrees
        off, in a false minimum that the first level's search (+-8 of its pixels, +-16 at level 0)
        had reached on texture edges.  With 2 (seeds 0-2, 36 images per part and background): the
        bracket 28 -> 29 right on synthetic clutter and 20 -> 21 over photographs, T-LESS obj 05
        unchanged (31, 20), false finds unchanged; 0.90-1.06 times the CPU time (interleaved,
        under contention).  Rescuing where a place had verified too cost 14-22 % more time for
        nothing (``scripts/bench_against.py``, seed 7).
    rescue_min_share, rescue_turn_deg, rescue_interior_lift : float
        See `rescue_top`.
    depth_starts : tuple of float
        Each screened find that is finished starts from the best of several starts
        (:meth:`Detector._start`): its screened pose; its coarse pose moved along the ray through
        the part's centre to the distance times each of these factors, screened as screening does;
        and (`level0_start`) its coarse pose screened at level 0 instead of the first level; the
        start whose screened contour the image confirms most (:func:`tmpl.refine.confirmed_share`)
        is finished.  () and False: the screened pose alone, as before.  Why: a coarse pose's
        distance is its template's (the trained distances lie 15-19 % apart) and its rotation 8-17
        degrees off; over ``scripts/bench_detect.py``'s scenes (seeds 0-2) the coarse finds on the
        truth's box were a median 6 % (90th percentile 14 %) of the distance off in translation,
        and from such starts the first level's wide search (+-8 of its pixels) settles on edges
        nearby: from the best three such starts per image the bracket over the photographs came
        back right and verified 50 of 81 times, 55 with the depth starts 0.93 and 1.07 (0.9 and
        1.1: 49, five depths: 53); level 0 alone (+-8 px, the interior points too) keeps starts
        that the coarser level's search pulls off (on 11 of the 43 images lost on seeds 0-2,
        ``--breakdown``'s refinement from the truth drifted at the levels and stayed, verified, at
        level 0 alone).  With both, the detector over seeds 0-2 (36 images per part and
        background): the bracket 29 -> 31 right on synthetic clutter and 21 -> 20 over photographs,
        T-LESS obj 05 31 -> 31 and 20 -> 23, false finds in the top 5 unchanged (4); the depth
        starts alone 101 -> 103 of 144, the level-0 start alone 101 -> 102, both for the place's
        best screened find only 102.  The cost, three more screenings per finished find, was more
        than 15 % for every find (hence `starts_min_share`): CPU per image (``scripts/bench_against.py``, seed 7, 10
        images, one thread, interleaved, under heavy contention) the bracket 32.9 -> 39.0 ms on
        synthetic clutter (+19 %) and 59.5 -> 77.6 ms over photographs (+30 %, where most places
        are finished), T-LESS obj 05 32.4 -> 36.5 ms (+13 %) and 71.2 -> 89.6 ms (+26 %).  Off in
        :meth:`outline_only` (the tracker: not measured on the tracking cells).
    level0_start : bool
        See `depth_starts`.
    starts_min_share : float
        Only finds whose screened contour the image confirms this share of (0..1; 0: every find)
        get the extra starts of `depth_starts`: on the photographs most finished places lie on
        clutter.  Over seeds 0-2 with 0.4: as many right (105 of 144, against 101 without extra
        starts) and false finds (4), the bracket 31 and 22, T-LESS obj 05 31 and 21; wall time
        summed over the images (interleaved, under heavy contention) against no extra starts:
        bracket +21 % on synthetic clutter and +7 % over photographs, T-LESS obj 05 +5 % and +2 %
        (every find: +30 %, +16 %, +6 %, +9 %).  CPU per image with 0.4 against session 10's
        tree (``scripts/bench_against.py``, seed 7, 10 images, one thread, idle machine): the
        bracket 24.3 -> 25.7 ms on synthetic clutter (+6 %; 1.31x -> 1.40x linemod's match) and
        43.1 -> 47.4 ms over photographs (+10 %; 0.72x -> 0.78x), T-LESS obj 05 23.6 -> 24.6 ms
        (+4 %; 1.20x -> 1.22x) and 50.8 -> 55.9 ms (+10 %; 0.93x -> 0.99x).
    keep_unverified : bool
        Keep the refined finds that fail verification, after the verified ones (``verified``
        False), instead of dropping them, and after them the places refinement did not finish
        (beyond `refine_keep` or `refine_top`, up to `top_k`) with their coarse pose.  Dropping
        removes clutter finds on synthetic scenes; on the LM-O frames (occlusion, dense texture) verification separates poorly and dropping lowered
        the detected share from 0.10 to 0.03, so a consumer that prefers recall can keep them.
    """

    threshold: float = 70.0
    coarse_margin: float = 5.0
    top_k: int = 10
    nms_iou: float = 0.5
    rank: str = "significance"
    evidence_cell_px: int | None = None
    match: MatchParams = field(default_factory=MatchParams)
    refine: bool = True
    refine_top: int = 8
    screen_top: int | None = None
    screen_rank: str = "share"
    screen_significance: float = 0.0
    refinement: RefineParams = field(default_factory=RefineParams)
    keep_unverified: bool = False
    refine_alternatives: int = 3
    alternative_min_deg: float = 20.0
    refine_margin: float = 10.0
    refine_keep: int = 4
    screen_step: int = 2
    screen_iter: int = 4
    turn_tol: float = 0.03
    turn_finish_top: int = 2
    chamfer_retry: int = 0
    retry_lift: float = 0.2
    interior_retry_scale: float = 0.04
    polish_px: int = 2
    polish_min_share: float = 0.5
    twin_interior: bool = True
    finish_on_outline: bool = True
    rescue_top: int = 2
    rescue_min_share: float = 0.5
    rescue_turn_deg: float = 6.0
    rescue_interior_lift: float = 0.6
    depth_starts: tuple = (0.93, 1.07)
    level0_start: bool = True
    starts_min_share: float = 0.4

    def __post_init__(self):
        # One check per kind of field (tmpl.checks): each bad value, a string included, raises
        # InputError (a ValueError) naming the field.
        from .checks import integer, number

        if self.rank not in ("significance", "score"):
            raise InputError(f"rank: expected 'significance' or 'score', got {self.rank!r}")
        if self.screen_rank not in ("share", "lift"):
            raise InputError(f"screen_rank: expected 'share' or 'lift', got {self.screen_rank!r}")
        ints = [("top_k", 1), ("chamfer_retry", 0), ("refine_top", 1), ("refine_alternatives", 1), ("refine_keep", 1),
                ("screen_step", 1), ("screen_iter", 1), ("polish_px", 0), ("rescue_top", 0), ("turn_finish_top", 0)]
        for name in ("evidence_cell_px", "screen_top"):
            if getattr(self, name) is not None:
                ints.append((name, 1))
        for name, lo in ints:
            v = getattr(self, name)
            if isinstance(v, float):  # a count, used as one: 5.0 is refused as "5" is
                raise InputError(f"{name}: expected an integer, got {v!r}")
            integer(v, name, lo)
        for name, lo, hi in (("threshold", 0.0, 100.0), ("coarse_margin", 0.0, 100.0), ("nms_iou", 0.0, 1.0),
                             ("alternative_min_deg", 0.0, 180.0), ("refine_margin", 0.0, math.inf),
                             ("turn_tol", 0.0, math.inf), ("retry_lift", 0.0, 1.0), ("rescue_turn_deg", 0.0, 90.0),
                             ("rescue_min_share", 0.0, 1.0), ("starts_min_share", 0.0, 1.0), ("rescue_interior_lift", 0.0, 1.0), ("polish_min_share", 0.0, 1.0), ("interior_retry_scale", 0.0, 1.0),
                             ("screen_significance", 0.0, math.inf)):
            number(getattr(self, name), name, lo, hi)
        if not isinstance(self.depth_starts, tuple):
            raise InputError(f"depth_starts: expected a tuple of numbers, got {self.depth_starts!r}")
        for s in self.depth_starts:
            number(s, "depth_starts", 0.5, 2.0)
        for name in ("refine", "keep_unverified", "twin_interior", "finish_on_outline", "level0_start"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise InputError(f"{name}: expected true or false, got {getattr(self, name)!r}")

    def outline_only(self):
        """These parameters with verification on the outline alone, as before the interior points
        counted (``refinement.min_interior_lift`` 0, no `interior_retry_scale`, no
        `twin_interior`), and no `polish_px` stage (``tmpl track`` and ``tmpl detect --dataset``
        use these: with the polish, the flange's cell fl1 of the lead's tracking cells locked its
        fused estimate on a wrong turn, 156 degrees median over the last half, 0.6 without), and
        every near-symmetric turn refined (`turn_finish_top` 0: the tracker chooses among turns
        over time; with 2, flange seed 1's fused estimate 0.4 mm / 0.49 deg -> 0.8 / 0.80)."""
        return replace(self, refinement=replace(self.refinement, min_interior_lift=0.0), interior_retry_scale=0.0,
                       twin_interior=False, polish_px=0, rescue_top=0, depth_starts=(), level0_start=False,
                       turn_finish_top=0)

    @property
    def cell_px(self):
        """The evidence cell size in use (level-0 pixels)."""
        return self.evidence_cell_px or 2 * self.match.T_at(0)


@dataclass
class Detection:
    """One find.

    Attributes
    ----------
    object : str
    template_id : int
        Index of the template in its database.
    score : float
        0-100.
    bbox : ndarray, shape (4,)
        ``[x, y, w, h]`` pixels, x/y the top-left corner.
    R_cam_obj : ndarray, shape (3, 3)
    t_cam_obj : ndarray, shape (3,)
        Metres, camera frame.
    centre_px : ndarray, shape (2,)
        Where the part's centre (the point its templates look at) was found.
    significance : float
        Standard deviations above chance (:func:`significance`); NaN where not computed.
    intrinsics : tmpl.camera.Camera or None
        The camera the pose was computed with (the test camera, or this part's training camera).
    R_cam_obj_refined : ndarray, shape (3, 3), or None
    t_cam_obj_refined : ndarray, shape (3,), or None
        The refined pose (metres, camera frame); None where not refined.
    verification : float
        Share (0-1) of the refined pose's projected contour the image confirms; NaN where not
        verified.
    verification_significance : float
        Standard deviations of that share above its share at random places of the image.
    verified : bool
        The refined pose passed verification.
    outline_verified : bool
        It passed the outline's checks (``verified`` but for the interior points:
        :attr:`tmpl.refine.Verification.outline_passed`).
    """

    object: str
    template_id: int
    score: float
    bbox: np.ndarray
    R_cam_obj: np.ndarray
    t_cam_obj: np.ndarray
    centre_px: np.ndarray
    significance: float = float("nan")
    intrinsics: object = None
    R_cam_obj_refined: np.ndarray | None = None
    t_cam_obj_refined: np.ndarray | None = None
    verification: float = float("nan")
    verification_significance: float = float("nan")
    verified: bool = False
    outline_verified: bool = False

    @property
    def refined(self):
        """Whether the detection carries a refined pose."""
        return self.R_cam_obj_refined is not None

    @property
    def pose(self):
        """The best available pose, ``(R_cam_obj (3, 3), t_cam_obj (3,))``: refined, else coarse."""
        if self.refined:
            return self.R_cam_obj_refined, self.t_cam_obj_refined
        return self.R_cam_obj, self.t_cam_obj

    @property
    def T_cam_obj(self):
        """The best available pose as a (4, 4) transform."""
        return make_T(*self.pose)

    def to_dict(self, format=3):
        """The detection record of the detection JSON (tmpl.formats): format 2 is format 1 plus
        ``significance``; format 3 adds ``intrinsics`` (where known), the refined pose and the
        verification (null where absent)."""
        z = float(self.significance)
        out = {"object": self.object, "template_id": int(self.template_id), "score": round(float(self.score), 2),
               "significance": _round_or_none(z),
               "bbox": [round(float(v), 1) for v in self.bbox],
               "R_cam_obj": np.asarray(self.R_cam_obj).tolist(), "t_cam_obj": np.asarray(self.t_cam_obj).tolist()}
        if format >= 3:
            if self.intrinsics is not None:
                out["intrinsics"] = self.intrinsics.to_dict()
            out["R_cam_obj_refined"] = np.asarray(self.R_cam_obj_refined).tolist() if self.refined else None
            out["t_cam_obj_refined"] = np.asarray(self.t_cam_obj_refined).tolist() if self.refined else None
            out["verification"] = _round_or_none(self.verification, 3)
            out["verification_significance"] = _round_or_none(self.verification_significance)
            out["verified"] = bool(self.verified)
        return out


def _round_or_none(x, digits=2):
    x = float(x)
    return round(x, digits) if np.isfinite(x) else None



def significance(score, hist, n_eff, background):
    """How many standard deviations scores lie above what their templates score by chance.

    The null model: each feature of orientation o lands on a random place of this image and scores
    what the response map of o holds there (mean m_o, variance v_o over the image).  A template
    with ``hist[o]`` features of orientation o then scores, in the mean, ``mu = 100 / 4 * sum_o
    hist[o] m_o / n``; features that lie close together see the same image structure (spreading
    and blur correlate neighbours), so the mean varies like that of `n_eff` independent ones:
    ``sigma = 100 / 4 * sqrt(sum_o hist[o] v_o / n / n_eff)``.  The significance is
    ``(score - mu) / sigma``.

    Parameters
    ----------
    score : ndarray, shape (N,)
        0-100.
    hist : ndarray, shape (N, 8)
        Features per orientation bin of each template (level 0).
    n_eff : ndarray, shape (N,)
        Independent pieces of evidence of each template (occupied cells).
    background : (ndarray, ndarray)
        Per-orientation mean and variance of the image's response maps
        (:func:`tmpl.match.background_stats`).

    Returns
    -------
    z : ndarray, shape (N,)
    """
    mean, var = background
    n = hist.sum(1)
    k = 100.0 / MAX_SIMILARITY
    mu = k * (hist @ mean) / n
    sigma = k * np.sqrt((hist @ var) / n / n_eff)
    return (score - mu) / np.maximum(sigma, 1e-9)


def evidence_cells(features, cell):
    """Cells of ``cell x cell`` pixels holding at least one feature, per template.

    Parameters
    ----------
    features : list of ndarray, shape (n, 3)
        (x, y, bin) of each template.
    cell : int

    Returns
    -------
    n_eff : ndarray of float, shape (N,)
    """
    out = np.ones(len(features))
    for i, f in enumerate(features):
        if len(f):
            c = f[:, :2].astype(np.int64) // cell
            out[i] = len(np.unique(c[:, 0] * (1 << 32) + c[:, 1]))
    return out


class _Prepared:
    """One database, flattened for the matcher."""

    def __init__(self, db, cell):
        self.db = db
        self.levels = [prepare_level(f) for f in db.features]
        self.n = [lvl.n_features for lvl in self.levels]
        self.hist = np.array([np.bincount(f[:, 2], minlength=8) for f in db.features[0]], float).reshape(-1, 8)
        self.n_eff = evidence_cells(db.features[0], cell)
        fp = db.meta.get("features", {})
        self.feature_params = FeatureParams(**{k: fp[k] for k in FeatureParams.__dataclass_fields__ if k in fp})
        self.offset_px = db.centre_px - db.bbox[:, :2]  # centre relative to the bbox corner, level 0
        self.contour = ContourModel.from_db(db)


class Detector:
    """Template matching over one or more part databases.

    Parameters
    ----------
    databases : sequence of TemplateDB or path-like
        Loaded once here.
    params : DetectParams
    """

    def __init__(self, databases, params=DetectParams()):
        databases = _check_detector_args(databases, params)
        self.params = params
        self.parts = [_Prepared(db if isinstance(db, TemplateDB) else load_db(db), params.cell_px) for db in databases]
        if not self.parts:
            raise InputError("detect: no database given")
        for p in self.parts:
            if params.refine and p.contour is None:
                warnings.warn(f"{p.db.path or p.db.name}: database format {p.db.meta.get('format', 1)} has no contour "
                              f"models; finds of {p.db.name!r} keep their coarse pose (retrain to refine them)",
                              stacklevel=2)

    def warm_up(self):
        """Load (or compile) the numba kernels now, so that the first real frame is timed and served
        like every later one: a small noise image at threshold 0, where every template is a
        candidate, runs every stage (a blank image would stop before the refinement)."""
        noise = np.random.default_rng(0).integers(0, 256, (96, 96, 3), dtype=np.uint8)
        self.detect(noise, threshold=0.0, top_k=1)
        return self

    @property
    def n_templates(self):
        return sum(len(p.db) for p in self.parts)

    def with_params(self, params):
        """This detector (its loaded databases shared, nothing reloaded) with other parameters."""
        import copy

        if not isinstance(params, DetectParams):
            raise TypeError(f"params: expected DetectParams, got {type(params).__name__}")
        other = copy.copy(self)
        other.params = params
        return other

    def subset(self, names):
        """This detector restricted to the parts named `names` (their loaded databases shared);
        InputError naming any name it has no database of."""
        import copy

        names = set(names)
        unknown = names - {p.db.name for p in self.parts}
        if unknown:
            raise InputError(f"detect: no database of {', '.join(sorted(unknown))} "
                             f"(have {', '.join(p.db.name for p in self.parts)})")
        other = copy.copy(self)
        other.parts = [p for p in self.parts if p.db.name in names]
        return other

    def detect(self, image, camera=None, threshold=None, top_k=None, params=None, objects=None):
        """Detect every part in one image.

        Parameters
        ----------
        image : ndarray, shape (H, W[, 3]), uint8
            RGB (or grey), any size.
        camera : tmpl.camera.Camera, optional
            The test camera; its size must be the image's.  Default each database's training
            camera (each detection records the camera its pose was computed with).
        threshold : float, optional
            Overrides ``params.threshold``.
        top_k : int, optional
            Overrides ``params.top_k``.
        params : DetectParams, optional
            Overrides the detector's parameters for this image (e.g. a lighter refinement in a
            tracked region, :class:`tmpl.pipeline.TrackParams`).
        objects : collection of str, optional
            Detect only these parts (database names; :meth:`subset`): each gets the whole
            refinement budget, and no other part's finds compete with its own in NMS.

        Returns
        -------
        detections : list of Detection
            Best first (by significance, or by score with ``params.rank == "score"``), after
            non-maximum suppression across positions, templates and parts.
        """
        threshold, top_k, objects = _check_detect_args(camera, threshold, top_k, params, objects)
        if objects is not None:
            return self.subset(objects).detect(image, camera, threshold, top_k, params)
        if params is not None and params != self.params:
            return self.with_params(params).detect(image, camera, threshold, top_k)
        img = as_rgb(image)
        if camera is not None:
            camera.check_image(img.shape)
        thr = self.params.threshold if threshold is None else float(threshold)
        k = self.params.top_k if top_k is None else int(top_k)
        pyramids = {}
        found = []  # per part: (part, template, score, significance, corner x, corner y) arrays
        for i, part in enumerate(self.parts):
            key = (part.feature_params, len(part.levels))
            if key not in pyramids:
                pyramids[key] = ImagePyramid(img, len(part.levels), part.feature_params, self.params.match)
            t, score, x, y = search(pyramids[key], part.levels, thr - self._refine_margin(part),
                                    self.params.coarse_margin, self.params.match)
            z = significance(score, part.hist[t], part.n_eff[t], pyramids[key].background)
            found.append((np.full(len(t), i), t, score, z, x, y))
        part_i, t, score, z, x, y = (np.concatenate(a) for a in zip(*found))
        size = np.zeros((len(t), 2))
        for i, part in enumerate(self.parts):
            size[part_i == i] = part.db.bbox[t[part_i == i], 2:]
        boxes = np.column_stack([x, y, size])
        rank = z if self.params.rank == "significance" else score
        reach = max(self.params.refine_top, self.params.screen_top or 0)  # the places screened
        limit = (max(reach, k) if self.params.keep_unverified else reach) if self.params.refine else k
        keep = nms(boxes, rank, self.params.nms_iou, limit)

        def make(j):
            return self._detection(self.parts[part_i[j]], int(t[j]), float(score[j]), float(z[j]), float(x[j]),
                                   float(y[j]), camera or self.parts[part_i[j]].db.camera)

        if not self.params.refine:
            return [make(j) for j in keep][:k]
        groups = [[make(j) for j in g] for g in self._alternatives(keep[:reach], boxes, rank, part_i, t)]
        dets = self._refine(groups, [self.parts[part_i[j]] for j in keep[:reach]], pyramids, camera)
        if self.params.keep_unverified:
            # The places refinement did not finish (beyond refine_keep or refine_top) keep their
            # coarse pose, after the refined ones, where no refined find covers them.
            rest = [g[0] for g in groups if not any(d.refined for d in g)] + [make(j) for j in keep[reach:]]
            dets += [d for d in rest if all(box_iou(d.bbox, r.bbox) <= self.params.nms_iou for r in dets)]
        # Below the threshold only what verification confirms.
        return [d for d in dets if d.verified or d.score >= thr][:k]

    def _refine_margin(self, part):
        """How far below the threshold this part's finds are searched (those that refinement and
        verification can confirm)."""
        return self.params.refine_margin if self.params.refine and part.contour is not None else 0.0

    def _alternatives(self, keep, boxes, rank, part_i, t):
        """Per find kept by NMS, the finds it suppressed (same part, overlapping it by more than
        ``nms_iou``) whose templates turn the part by at least ``alternative_min_deg`` from every
        one chosen before, best first: up to ``refine_alternatives`` per place, the kept one first.

        Returns
        -------
        groups : list of list of int
            Indices into the search's finds.
        """
        n_alt = self.params.refine_alternatives
        cos_min = np.cos(np.radians(self.params.alternative_min_deg))
        x0, y0, x1, y1 = boxes[:, 0], boxes[:, 1], boxes[:, 0] + boxes[:, 2], boxes[:, 1] + boxes[:, 3]
        area = boxes[:, 2] * boxes[:, 3]
        groups = []
        for j in keep:
            group = [j]
            if n_alt > 1:
                inter = (np.clip(np.minimum(x1, x1[j]) - np.maximum(x0, x0[j]), 0, None)
                         * np.clip(np.minimum(y1, y1[j]) - np.maximum(y0, y0[j]), 0, None))
                near = np.flatnonzero((inter / (area + area[j] - inter + 1e-12) > self.params.nms_iou)
                                      & (part_i == part_i[j]))
                R = self.parts[part_i[j]].db.R_cam_obj
                chosen = [R[t[j]]]
                for i in near[np.argsort(-rank[near], kind="stable")]:
                    # cos of the angle between two rotations: (trace(Ra' Rb) - 1) / 2
                    if all((np.sum(Rc * R[t[i]]) - 1) / 2 < cos_min for Rc in chosen):
                        group.append(int(i))
                        chosen.append(R[t[i]])
                        if len(group) >= n_alt:
                            break
            groups.append(group)
        return groups

    def _refine(self, groups, parts, pyramids, camera):
        """Refine and verify the finds of each place, in two stages.

        Screening: every find is refined at the first of the refinement's levels alone and
        scored by the share of its contour the image confirms there (``screen_rank`` "share", the
        default), or that share's lift over verification's local chance model ("lift"), plus
        ``screen_significance`` times its place's coarse significance.  (With the 8 places
        screened before, the share less the local chance share lost one of 12 synthetic scenes and
        won none; with 16 places screened the lift let fewer false finds through than the share,
        ``scripts/bench_detect.py``'s scenes, seeds 0-2.)  Finds whose screened contours overlap by
        more than ``nms_iou`` are one place.  Places, by their best screened score, at most
        ``refine_top`` of them, are refined on (the remaining levels) and verified until
        ``refine_keep`` are kept (a dropped place does not count), each with its two best finds turned at least
        ``alternative_min_deg`` apart, and the better of them, where it confirms ``min_confirmed``, turned
        by each near-symmetry of the part (``turn_tol``); each place keeps its best
        (:meth:`_best_of_place`).

        Returns the verified places by verification significance, then (with
        ``keep_unverified``) the failed ones likewise, then those of parts without contour models.
        """
        rp = self.params.refinement
        first = replace(rp, levels=tuple(rp.levels[:1]), max_iter=self.params.screen_iter)
        rest = replace(rp, levels=tuple(rp.levels[1:]), chamfer_iter=0)  # the chamfer stage: screening's
        views = {}
        screened, unrefined = [], []  # screened: [share, detection, part, view, pose, box]
        for group, part in zip(groups, parts):
            if part.contour is None:
                unrefined.append(group[0])
                continue
            key = (part.feature_params, len(part.levels))
            cam = camera or part.db.camera
            if (key, cam) not in views:
                views[key, cam] = CameraView(GradientPyramid.from_matcher(pyramids[key], part.feature_params), cam)
            view = views[key, cam]
            # The place's coarse significance (its NMS-kept find's) orders it among the places;
            # within a place its finds' screened scores alone decide.
            z = group[0].significance
            bonus = self.params.screen_significance * z if self.params.screen_significance and math.isfinite(z) else 0.0
            for d in group:
                T = refine_pose(part.contour.thinned(self.params.screen_step), [view], make_T(d.R_cam_obj, d.t_cam_obj),
                                first).T_base_obj
                share = confirmed_share(part.contour, view, T, rp, lift=self.params.screen_rank == "lift")
                screened.append((share + bonus, d, part, view, T, projected_box(part.contour, view, T),
                                 share if self.params.screen_rank == "share" else None))
        screened.sort(key=lambda r: -r[0])
        verified, failed = [], []
        taken = np.zeros(len(screened), bool)
        cos_min = np.cos(np.radians(self.params.alternative_min_deg))
        finished = 0  # places refined to the end
        for i, (_, _, part, view, _, box, _) in enumerate(screened):
            if taken[i]:
                continue
            kept = len(verified) + (len(failed) if self.params.keep_unverified else 0)
            if kept >= self.params.refine_keep or finished >= self.params.refine_top:
                break
            finished += 1
            same = [j for j in range(i, len(screened)) if not taken[j] and screened[j][2] is part
                    and box_iou(screened[j][5], box) > self.params.nms_iou]
            taken[same] = True
            chosen = [same[0]] + [j for j in same[1:] if (np.sum(screened[j][4][:3, :3] * screened[i][4][:3, :3]) - 1) / 2
                                  < cos_min][:1]
            place = [self._finish(screened[j][1], self._start(screened[j], part, view, first), part, view, rest,
                                  retry=j == chosen[0]) for j in chosen]
            if self.params.finish_on_outline and not any(d.verified for d in place) \
                    and any(d.outline_verified for d in place):
                # The outline fits and the interior refuses it: a turn of the part with the same
                # outline.  The place's other screened finds may hold the true turn.
                place += [self._finish(screened[j][1], screened[j][4], part, view, rest)
                          for j in same if j not in chosen]
            turns = part.contour.near_symmetries(self.params.turn_tol) if self.params.turn_tol > 0 else ()
            lead = min(place, key=lambda d: (not d.verified, -d.verification))
            # A turn of a find the image hardly confirms confirms about as little: tried where the
            # find passes or only its chance checks fail it (a wrong turn can fail the lift).
            if len(turns) and (lead.verified or lead.verification >= rp.min_confirmed):
                place += [self._finish(replace(lead), T, part, view, rest)
                          for T in self._turned_starts(lead, turns, part, view)]
            best = self._best_of_place(place, part, view)
            if best.verified or self.params.keep_unverified or self.params.rescue_top:
                (verified if best.verified else failed).append((best, part, view))
        # Where no place verified: the failed places confirming most, rescued from other starts
        # (see rescue_top).
        near = [] if verified else sorted((f for f in failed if f[0].verification >= self.params.rescue_min_share),
                                          key=lambda f: -f[0].verification)[:self.params.rescue_top]
        for f in near:
            if self._rescue(*f, rest).verified:
                failed.remove(f)
                verified.append(f)
        verified = [f[0] for f in verified]
        failed = [f[0] for f in failed] if self.params.keep_unverified else []
        verified.sort(key=lambda d: -d.verification_significance)
        failed.sort(key=lambda d: -d.verification_significance)
        return verified + failed + unrefined

    def _turned_starts(self, lead, turns, part, view):
        """A place's best find `lead` turned by each near-symmetry in `turns` ``(K, 4, 4)``, the
        ``turn_finish_top`` of them the image confirms most where each differs from `lead`
        (:func:`tmpl.refine.distinctive_shares`; all of them where ``turn_finish_top`` is 0 or
        there are no more).  Returns a list of ``T_cam_obj``."""
        starts = [lead.T_cam_obj @ S for S in turns]
        top = self.params.turn_finish_top
        if top == 0 or len(starts) <= top:
            return starts
        gain = []
        for T in starts:
            a, b = distinctive_shares(part.contour, view, lead.T_cam_obj, T, self.params.refinement,
                                      interior=self.params.twin_interior)
            gain.append(b - a)
        return [starts[i] for i in np.argsort(-np.asarray(gain), kind="stable")[:top]]

    def _start(self, row, part, view, first):
        """Where a screened find is finished from: its screened pose, or its coarse pose at another
        depth (the distance to the part's centre times each of ``depth_starts``) screened as
        screening does (`first`, the thinned contour), or (``level0_start``) its coarse pose
        screened so at level 0, whichever the image confirms most of
        (:func:`tmpl.refine.confirmed_share`; the screened pose on ties, and where its share is
        below ``starts_min_share``).  `row`: the find's
        screening row ``(score, detection, part, view, pose, box, share)`` (`share`: the screened
        pose's confirmed share, None where screening ranked by another score).  Returns
        ``T_cam_obj``."""
        d, T = row[1], row[4]
        if not self.params.depth_starts and not self.params.level0_start:
            return T
        rp = self.params.refinement
        best = (row[6] if row[6] is not None else confirmed_share(part.contour, view, T, rp), T)
        if self.params.starts_min_share > 0 and best[0] < self.params.starts_min_share:
            return T  # a find the image hardly confirms: clutter, most of them (see starts_min_share)
        thin = part.contour.thinned(self.params.screen_step)
        coarse = make_T(d.R_cam_obj, d.t_cam_obj)
        c = coarse[:3, :3] @ part.contour.centre + coarse[:3, 3]  # the part's centre, camera frame
        starts = []
        for s in self.params.depth_starts:
            T0 = coarse.copy()
            T0[:3, 3] += (s - 1.0) * c  # along the ray through the centre: the same image, scaled
            starts.append((T0, first))
        if self.params.level0_start:
            starts.append((coarse, replace(first, levels=(0,))))
        return _best_screened(part.contour, thin, view, starts, rp, best)[1]

    def _finish(self, d, T, part, view, rest, retry=False):
        """Refine `d` from `T` at the remaining levels (`rest`), verify it, record both in `d`; with
        `retry` and ``chamfer_retry``, a find failing verification is refined again from its coarse
        pose with the directional chamfer stage first and takes that pose where it verifies (with
        ``retry_lift`` more lift).  Returns `d`."""
        return self._finished(d, T, part, view, rest, retry)[0]

    def _finished(self, d, T, part, view, rest, retry=False):
        """:meth:`_finish`, returning ``(d, verification)`` (:class:`tmpl.refine.Verification`
        of the pose recorded in `d`)."""
        T = refine_pose(part.contour, [view], T, rest).T_base_obj if rest.levels else T
        if self.params.polish_px and confirmed_share(part.contour, view, T, self.params.refinement) \
                >= self.params.polish_min_share:
            T = refine_pose(part.contour, [view], T, replace(self.params.refinement, levels=(0,), chamfer_iter=0,
                                                             search_px=self.params.polish_px)).T_base_obj
        ver = verify(part.contour, view, T, self.params.refinement)
        if not ver.passed and ver.outline_passed and self.params.interior_retry_scale > 0:
            # The outline fits and the interior points do not: refined again at level 0, the
            # polarity-matched points' robust scale wide at first (they may pull from afar).
            wide = replace(self.params.refinement, levels=(0,), start_scale=self.params.interior_retry_scale)
            T2 = refine_pose(part.contour, [view], T, wide).T_base_obj
            ver2 = verify(part.contour, view, T2, self.params.refinement)
            if ver2.passed:
                T, ver = T2, ver2
        if retry and not ver.passed and self.params.chamfer_retry:
            wide = replace(self.params.refinement, chamfer_iter=self.params.chamfer_retry)
            T2 = refine_pose(part.contour, [view], make_T(d.R_cam_obj, d.t_cam_obj), wide).T_base_obj
            ver2 = verify(part.contour, view, T2, self.params.refinement)
            if ver2.passed and ver2.lift >= self.params.refinement.min_lift + self.params.retry_lift:
                T, ver = T2, ver2
        d.R_cam_obj_refined, d.t_cam_obj_refined = T[:3, :3].copy(), T[:3, 3].copy()
        d.verification, d.verification_significance = ver.confirmed, ver.significance
        d.verified = ver.passed
        d.outline_verified = ver.outline_passed
        return d, ver

    def _rescue(self, d, part, view, rest):
        """Refine a place's failed find `d` again from other starts, in place where one verifies:
        first from its coarse pose at level 0 alone (the coarser level's wider search can take
        texture edges for the part's and leave a good start), then from its refined pose turned by
        +-``rescue_turn_deg`` about each camera axis, screened, the best screened finished.
        Returns `d`."""
        rp = self.params.refinement
        level0 = replace(rp, levels=(0,), chamfer_iter=0)
        r, ver = self._finished(replace(d), make_T(d.R_cam_obj, d.t_cam_obj), part, view, level0)
        if not r.verified and self.params.rescue_turn_deg > 0:
            first = replace(level0, max_iter=self.params.screen_iter)
            thin = part.contour.thinned(self.params.screen_step)
            starts = [(T0, first) for T0 in turned_starts(d.T_cam_obj, part.contour.centre, self.params.rescue_turn_deg)]
            r, ver = self._finished(replace(d), _best_screened(part.contour, thin, view, starts, rp)[1], part, view,
                                    level0)
        # A second start fits clutter too: the interior must confirm it.
        if r.verified and ver.interior_lift >= self.params.rescue_interior_lift:
            for name in ("R_cam_obj_refined", "t_cam_obj_refined", "verification", "verification_significance",
                         "verified", "outline_verified"):
                setattr(d, name, getattr(r, name))
        return d

    def _best_of_place(self, group, part, view):
        """The best refined find of one place: verified first, then by the share confirmed,
        except that a verified find turned by at least ``alternative_min_deg`` from the leader
        replaces it when the image confirms more of what distinguishes the two
        (:func:`tmpl.refine.distinctive_shares`): near-identical outlines verify alike."""
        # Within a place the confirmed share decides (its significance depends on each contour's
        # chance spread, which on a plain background is near zero and makes it arbitrary).
        ranked = sorted(group, key=lambda d: (not d.verified, -d.verification, -d.verification_significance))
        best = ranked[0]
        cos_min = np.cos(np.radians(self.params.alternative_min_deg))
        for d in ranked[1:]:
            if not (best.verified and d.verified) or (np.sum(best.R_cam_obj_refined * d.R_cam_obj_refined) - 1) / 2 > cos_min:
                continue
            a, b = distinctive_shares(part.contour, view, best.T_cam_obj, d.T_cam_obj, self.params.refinement,
                                      interior=self.params.twin_interior)
            if b > a:
                best = d
        # Finds refined to the same pose (within 2 degrees and 1 % of the distance) are one: the
        # best coarse find among them carries it (its template, score and coarse pose).
        R, t = best.pose
        same = [d for d in group if d.verified == best.verified
                and (np.sum(R * d.R_cam_obj_refined) - 1) / 2 > np.cos(np.radians(2.0))
                and np.linalg.norm(d.t_cam_obj_refined - t) < 0.01 * np.linalg.norm(t)]
        return max(same, key=lambda d: d.significance if self.params.rank == "significance" else d.score)

    @staticmethod
    def _detection(part, ti, score, z, corner_x, corner_y, camera):
        db = part.db
        u = corner_x + part.offset_px[ti, 0]
        v = corner_y + part.offset_px[ti, 1]
        R, tvec = coarse_pose(db.R_cam_obj[ti], db.model_centre, db.distance_m[ti], u, v, camera, db.camera)
        bbox = np.array([corner_x, corner_y, db.bbox[ti, 2], db.bbox[ti, 3]], float)
        return Detection(db.name, ti, score, bbox, R, tvec, np.array([u, v]), z, camera)


def _best_screened(contour, thin, view, starts, rp, best=(-math.inf, None)):
    """The best of `starts` (``[(T_cam_obj, RefineParams), ...]``), each refined with the thinned
    contour `thin` and scored by the share of `contour` the image confirms at the refined pose
    (:func:`tmpl.refine.confirmed_share`): ``(share, T_cam_obj)``; `best` where none confirms
    more (the first of equal ones wins)."""
    for T0, how in starts:
        T1 = refine_pose(thin, [view], T0, how).T_base_obj
        share = confirmed_share(contour, view, T1, rp)
        if share > best[0]:
            best = (share, T1)
    return best


def turned_starts(T_cam_obj, centre_obj, deg):
    """The pose turned by +-`deg` degrees about each camera axis through the part's centre: six
    more starting poses for the refinement around one coarse pose.

    Parameters
    ----------
    T_cam_obj : ndarray, shape (4, 4)
    centre_obj : ndarray, shape (3,)
        The part's centre in the object frame (metres).
    deg : float

    Returns
    -------
    list of ndarray, shape (4, 4)
        ``T_cam_obj`` turned, the part's centre where it was (camera frame).
    """
    from .frames import exp_so3

    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    c = R @ centre_obj + t
    out = []
    for axis in np.eye(3):
        for sign in (1.0, -1.0):
            D = exp_so3(sign * math.radians(deg) * axis)
            out.append(make_T(D @ R, c - D @ (c - t)))
    return out


def detect(image, databases, camera=None, params=DetectParams()):
    """One-shot convenience: ``Detector(databases, params).detect(image, camera)``, timed.

    Returns
    -------
    detections : list of Detection
    time_ms : float
        Wall time of the detection itself (database loading excluded).
    """
    det = databases if isinstance(databases, Detector) else Detector(databases, params)
    t0 = time.perf_counter()
    out = det.detect(image, camera)
    return out, 1000.0 * (time.perf_counter() - t0)


def _check_detector_args(databases, params):
    """`Detector`'s arguments at the library's boundary: a list of databases (one path alone, a
    string, was read as a list of one-letter paths), DetectParams; returns the databases as a list."""
    from os import PathLike

    if isinstance(databases, (str, bytes, PathLike, TemplateDB)):
        databases = [databases]
    if not isinstance(params, DetectParams):
        raise InputError(f"detect: params: expected DetectParams, got {type(params).__name__}")
    return list(databases)


def _check_detect_args(camera, threshold, top_k, params, objects):
    """`Detector.detect`'s options at the library's boundary (a NaN threshold reached a cast in the
    matcher, a top_k of 0 or 1.5 returned nothing, a K matrix for the camera an AttributeError, one
    part's name as a string was read as its letters); returns (threshold, top_k, objects)."""
    from .checks import integer, number

    if camera is not None and not _camera_like(camera):
        raise InputError(f"detect: camera: expected a tmpl.camera.Camera (Camera.from_K(K, width, height) "
                         f"for a 3x3 K), got {type(camera).__name__}")
    if params is not None and not isinstance(params, DetectParams):
        raise InputError(f"detect: params: expected DetectParams, got {type(params).__name__}")
    if threshold is not None:
        threshold = number(threshold, "detect: threshold", 0.0, 100.0)
    if top_k is not None:
        top_k = integer(top_k, "detect: top_k", 1, 10 ** 6)
    if isinstance(objects, str):
        objects = (objects,)
    return threshold, top_k, objects


def _camera_like(camera):
    """Whether `camera` is a :class:`tmpl.camera.Camera` or has its shape (``K``, ``width``,
    ``height``): a benchmark's second copy of tmpl (``scripts/bench_against.py``) hands its own
    class's cameras across."""
    from .camera import Camera

    return isinstance(camera, Camera) or all(hasattr(camera, a) for a in ("K", "width", "height"))
