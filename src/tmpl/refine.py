"""6-DoF pose refinement and verification against the image's edges, one camera or several.

Model.  Every training view carries a sparse contour model (:func:`tmpl.features.extract_contour`):
up to 128 silhouette and 64 interior (crease, hole) points in the object frame, each with the 3-D
direction that projects onto its 2-D edge normal, the interior ones *polar* (the render says which
side of the edge is brighter; database format 3).  At a pose the refiner uses the model of the training view
nearest to it (:meth:`ContourModel.nearest`: the viewing direction from the part's centre, then the
distance) and picks it again at every iteration, as the pose moves.  This is the sparse viewpoint
model of SRT3D (Stoiber et al., "SRT3D: A Sparse Region-Based 3D Object Tracking Approach for the
Real World", IJCV 2022), built from the renders that training makes anyway.

Correspondences: moving edges.  Each model point is projected with its normal; the image gradient
is sampled along the normal (``+-search_px`` pixels, bilinear, one-pixel steps) and the sample
whose gradient has the largest component along the normal, among those within ``max_angle_deg`` of
it and above ``min_magnitude``, is the point's edge, placed to sub-pixel by a parabola through its
neighbours.  A silhouette point ignores polarity (the background is unknown).  A polar point takes
only an edge of its polarity, up to one sign per image (:func:`_correspond_kernel`: the polar points
vote with the sign of their strongest edge within 2 pixels; decided on a majority of a third):
the render's lights move with its camera, the cell's are fixed, and in the flange's cells 80-100 %
of the polar points showed the render's contrast reversed, the bolt holes all of them, so the
render's sign alone would be wrong and a per-image one is right for most.  This is what keeps a
bolt hole's model edge off the image's other edge of the same hole (the two are parallel, one
hole diameter, 15 degrees about the flange's axis, apart, and have opposite polarities): without
it the flange had false minima at +-15 degrees about its axis.  Chosen over nearest-edge and
multiple-hypothesis matching (ViSP's moving edges keep several candidates per line): at the false
minimum the nearest edge is the wrong one, and several hypotheses leave the choice to the robust
weights, which follow the majority, the rim, blind to the turn; polarity removes the wrong edge
from the line.  The residual is the signed distance
along the normal, ``e = n . (x_edge - pi(p))`` (RAPID's point-to-line distance, Harris 1990; ViSP's
moving edges, Comport et al., IEEE TVCG 2006).  Chosen over SRT3D's region-based correspondence
lines because tmpl's parts are untextured and often the colour of their surroundings: what the
image reliably shows of them is edges (the very evidence LINE-2D matched on), not a
foreground/background colour difference; and the image gradients are already computed for
matching, so the search costs a few hundred bilinear samples per iteration.

Solver.  Damped Gauss-Newton on SE(3) (iteratively reweighted least squares with Tukey's biweight,
c = 3 robust standard deviations, scale from the MAD of the residuals; stricter than the textbook
4.685 because a wrong edge along the normal is the common outlier, not heavy-tailed noise),
optionally (``start_scale`` > 0; off by default) the polarity-matched points' scale floored at
first at ``start_scale`` of the part's projected diameter, halving every iteration to the
others' (the rim and hub, symmetric about the flange's
axis, fit at any turn and set a MAD of a fraction of a pixel, which rejected the holes' true
edges 10 pixels away as outliers; a polar edge cannot be the hole's other side, so it may pull
from afar; on 4 planted flange scenes x 7 turns of -15..15 degrees 24 of 28 came back within 2
degrees with both (``start_scale`` 0.08), 8 with polarity alone and 8 with neither; but at 0.08
the bracket refined from an exact template pose on black went 2.8 degrees astray and failed
verification, and its s1 cell fused 2.6 mm against 1.3, hence off), a trust region
(``max_step_deg``), coarse to fine over the image pyramid (levels 1 and 0 by default,
searching +-8 pixels of each: +-16 at level 0 at first; level 2 blurs thin parts away and led
converged poses astray; residuals in each level's pixels; the interior points join at level
``interior_max_level``, 0: at coarser levels the bracket's creases, seen from 1.2 m, blur into
each other, and refined with them from its coarse poses it went astray in half of the torso
camera's images, in none without), correspondences searched again at every
iteration, at most ``max_iter`` iterations per level, a level ending when the step falls below
``tol_rad`` and ``tol_rel`` of the distance (times 2**level).  The increment
``xi = (omega, v)`` acts in the base frame about the part's current centre ``c``::

    p_base <- c + exp(omega) (p_base - c) + v          (so d p_base = omega x (p_base - c) + v)

which keeps rotation and translation decoupled whatever the object origin, and serves several
cameras at once: camera i sees ``T_cam_i_base @ T_base_obj`` and contributes its rows to one normal
equation (:func:`refine_pose`; one camera is the case ``T_cam_base = I``).

A wider basin (``chamfer_iter`` > 0; off by default): a directional chamfer stage
(:mod:`tmpl.chamfer`, D2CO) aligns the pose first, Levenberg-Marquardt on the truncated distance
of the projected outline to the image's thin edges of its orientation, a tensor computed once per
image and shared by every hypothesis; the moving edges then refine it.  The detector uses it only
to retry a find that failed verification (:attr:`tmpl.detect.DetectParams.chamfer_retry`).

Verification (:func:`verify`): at the refined pose, the share of the model's projected outline
(its silhouette points: interior edges show only where the lighting makes their faces differ, and
the thresholds below were set on outlines) points with an orientation-consistent *thin* edge
within a pixel (Canny's non-maximum suppression
of the gradient magnitude, :meth:`GradientPyramid.edge_orientations`, in the matcher's 8 bins, the
two nearest to the projected normal).  The matcher's own orientations mark a blurred edge over a
band several pixels wide and, on real photographs, texture nearly everywhere; against them a
contour shifted by 3 pixels kept 80-90 % of its share and clutter hypotheses confirmed up to 0.92.
Three chance checks follow: (1) the shares the same projected contour reaches at
``verify_placements`` random places and in-plane rotations of the image (the significance
``(confirmed - mean) / std``); (2) a *local* chance model, the mean share of the same contour
shifted by ``perturb_px`` in 8 directions and turned by ``+-perturb_deg``: a pose fitted to long
straight clutter edges keeps its share when slid along them, a true one loses it (its
``margin``, confirmed less local, must reach ``min_margin``); (3) *coverage*, the share of 8
angular sectors about the contour's centre that are at least half confirmed (evidence spread
around the contour, not concentrated on one segment).  On the bracket planted over LM-O
photographs and synthetic clutter (``out``-of-tree analysis, 16 images, 8 hypotheses each) true
poses confirmed 0.88-0.99 with margins 0.41-0.58; false ones at most 0.77, and the README demo's
clutter triangle 0.64 (it passed the old check at 0.70).  (4) the *lift*, the margin as a share of
what the local chance model leaves unconfirmed, ``(confirmed - local) / (1 - local)``: on a plain
background ``local`` is about 0.3-0.4 and a lift of 0.6 asks about the old 0.75 confirmed, on
dense texture (``local`` 0.45-0.55 on the LM-O photographs) it asks 0.78-0.82, where clutter
hypotheses fitted by the refiner confirmed 0.75-0.85.  With it ``min_confirmed`` is a floor (0.65)
rather than the deciding check: on analysis scenes (seed 100 of ``scripts/bench_detect.py``'s
generator, not the benchmark's seed), true poses on plain backgrounds confirming 0.70-0.73 pass,
and T-LESS obj 05 hypotheses on LM-O clutter confirming 0.76-0.79 (lift 0.54-0.59) fail.
(5) The *interior* points (creases, hole rims: database format 3) must be confirmed too.  A
pure silhouette is easy to confirm on clutter: the refiner fits it to whatever edges lie near,
and on T-LESS obj 05 (a near-rectangular outline) over the LM-O photographs false finds
confirmed 0.77-0.94 of their outline with lifts of 0.62-0.87, as much as true poses.  Their
interior points, which land on the clutter unfitted, hardly beat their own chance nearby: with
their polarity (:meth:`GradientPyramid.signed_edge_orientations`, the better of the image's two
signs, as :func:`_correspond_kernel`'s vote lets the lighting decide; each of the local chance model's
placements, shifted and turned with the outline, takes its own better sign) their lift was
0.01-0.16 on every false find over the photographs and 0.32 at most on synthetic clutter, against
0.35-0.98 for most true poses.  The check is one-sided and local, as the outline's lift: a
hypothesis' own interior points against the same points placed nearby, Moisan and Desolneux's
a-contrario idea of a chance model made from the observation itself (a share rather than their
binomial tail: neighbouring contour points see the same edge, and are not independent).  A
pose passes with an interior lift of ``min_interior_lift`` (0.2), or else a polarity-free one of
``min_interior_free_lift`` (0.45; the bracket planted on synthetic clutter had true poses whose
creases the lighting reversed one by one: 0.18 with polarity, 0.64 without).  Chosen over pooling
the interior points with the outline's (an outline of 128 points confirmed at 0.9 outweighs 64
interior points at chance) and over per-sector coverage of the interior (too few points per
sector).  Poses whose interior points are too few (``min_interior_points``) keep the outline's
decision.  The interior also relieves the outline: a pose whose interior points (32 or more)
reach a lift of ``strong_interior_lift`` (0.6) passes with an outline lift of ``strong_min_lift``
(0.45) instead of ``min_lift`` (0.6), its other checks unchanged.  The outline's bar was set on
outlines alone; true T-LESS obj 05 poses over the LM-O photographs confirmed 0.70-0.75 of their
outline against a local chance of 0.44-0.51 (lifts 0.46-0.49) with interior lifts of 0.52-0.68.
Of the 1212 wrong hypotheses refined on ``scripts/bench_detect.py``'s seeds 0 and 1, those with
such an interior lift were half turns of the part on the part itself (the twin choice's to
decide) but one with 12 interior points (hence the count); with 0.5 instead of 0.6, a half-turned
bracket overlapping the true one by IoU 0.34 passed at 0.53, a false find.  A true pose 8-12
degrees off in rotation (the refiner stopped on the outline, the interior points wrong) fails
here where it passed before; :class:`tmpl.detect.DetectParams`'s ``interior_retry_scale`` refines
such a pose once more with the polar points' wide start scale.
On real textured frames (LM-O) the interior points of vertex-coloured models, shading and texture
edges of the renders, are confirmed at chance even at the true pose, so there the check refuses
what the outline alone passed.
A symmetric part's equivalent poses
project the same contour, so they verify alike; a part whose outline is nearly symmetric (a flip
about an axis of its outline) verifies alike too, and :func:`distinctive_shares` decides between
two such poses on the contour points that tell them apart; :meth:`ContourModel.near_symmetries`
finds the turns that make such pairs, so that the detector can try both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction
from functools import lru_cache

import cv2
import numpy as np

from ._numba import njit, prange
from .features import FeatureParams, gradients, near_3x3, quantize, signed_bits
from .frames import exp_so3

__all__ = ["RefineParams", "ContourModel", "GradientPyramid", "CameraView", "RefineResult", "Verification",
           "refine_pose", "verify", "confirmed_share", "lift_over_chance", "distinctive_shares",
           "projected_box", "contour_residuals", "apply_increment", "pose_covariance"]


@dataclass(frozen=True)
class RefineParams:
    """Refinement and verification parameters (see the module notes).

    Attributes
    ----------
    levels : tuple of int
        Pyramid levels, coarse to fine (level l is the image downsampled 2**l times).
    search_px : int
        Correspondence search along each normal, +- this many pixels of the level.
    max_iter : int
        Iterations per level at most.
    tol_rad, tol_rel : float
        A level ends when the step rotates less than `tol_rad` and moves less than `tol_rel` of the
        part's distance.
    min_magnitude : float
        Gradient magnitude (Sobel units, as the features' weak threshold) an edge needs.
    max_angle_deg : float
        Largest angle between the image gradient and the projected normal of an edge (mod 180).
    tukey_c : float
        Tukey's biweight constant, in robust standard deviations.
    min_scale_px : float
        Floor of the robust scale (level pixels): residuals below it are never down-weighted.
    damping : float
        Levenberg-style damping, as a share of the normal matrix's diagonal.
    min_points : int
        Correspondences needed for a step; fewer stops the refinement (not converged).
    max_step_deg : float
        Trust region: a step turns the part by at most this (degrees) and moves it by at most the
        same share of its distance in radians (4 degrees: 7 % of the distance).
    verify_placements : int
        Random placements of the contour that estimate what chance confirms in the image.
    min_confirmed, min_significance : float
        A verified pose has at least this share of its contour confirmed, and that many standard
        deviations above the share at random placements.  Refinement fits a hypothesis to
        whatever edges lie near, so random placements (not fitted) are a lenient chance model:
        the local one (`min_margin`) and the coverage carry the rest of the decision.
    thin_edges : bool
        Confirm against thin edges (:meth:`GradientPyramid.edge_orientations`); False: against
        the matcher's orientation bands (the check before; kept for comparison).
    verify_sectors : int
        Angular sectors of the coverage.
    min_coverage : float
        Share of the sectors a verified pose has at least half confirmed.
    perturb_px, perturb_deg : float
        The local chance model's shifts (level-0 pixels) and turns (degrees).
    min_margin : float
        Confirmed share less the local chance model's that a verified pose reaches.
    min_lift : float
        The margin as a share of what the local chance model leaves unconfirmed,
        ``(confirmed - local) / (1 - local)``, that a verified pose reaches (0: no such check).
        On dense texture chance nearby confirms much (``local`` 0.4-0.5 on the LM-O photographs),
        and a pose fitted to it can clear `min_margin` with a high share; the lift asks the same
        of every background: that the pose confirm most of what chance nearby does not.
    min_interior_lift, min_interior_free_lift : float
        The interior (polar) points' own lift over their local chance share that a verified pose
        reaches besides the outline's checks, with their polarity (`min_interior_lift`; 0: no
        interior check) or else in either polarity (`min_interior_free_lift`, the higher bar: the
        lighting can reverse one crease and not another, where one sign per image fits neither).
        See the module notes.
    min_interior_points : int
        A view with fewer interior points inside the image is verified on its outline alone.
    strong_interior_lift, strong_min_lift : float
    strong_interior_points : int
        A pose whose interior points, `strong_interior_points` of them at least inside the image,
        reach a lift (with their polarity) of `strong_interior_lift` needs an outline lift of
        `strong_min_lift` only, instead of `min_lift`, its other checks unchanged
        (`strong_min_lift` at `min_lift` or above: no such relief; the interior check off: none
        either).  The outline's lift bar was set on outlines alone, before the interior points
        were measured; two independent pieces of evidence, each well above its chance nearby,
        are together as unlikely on clutter as the outline's bar alone.  See the module notes.
    polarity : bool
        Match the model's polar (interior) edges only to image edges of their polarity (False:
        every edge polarity-free, as before database format 3; for comparison).
    start_scale : float
        The robust scale's floor for the polarity-matched points at a level's first iteration, as
        a share of the part's projected diameter (in the first camera); it halves every
        iteration down to `min_scale_px`, and a level ends by the tolerance only once it has
        (0, the default: the floor is `min_scale_px` throughout, as before; 0.08 brings the
        flange back from 15 degrees about its axis but sends the bracket astray).
    interior_max_level : int
        The interior (polar) points join the refinement at this pyramid level and finer; coarser
        levels refine the outline alone.
    chamfer_iter : int
        Levenberg-Marquardt iterations of the directional chamfer stage that runs before the
        levels (:mod:`tmpl.chamfer`: a wider basin than the moving edges'); 0 (the default): no
        such stage (it widens the bracket's basin on real photographs and costs T-LESS obj 05
        precision there: the module's notes).
    chamfer_level : int
        The pyramid level it aligns at.
    chamfer_bins : int
        Orientation bins of its distance tensor over 180 degrees.
    chamfer_orient_px : float
        Its cost of one bin of orientation difference, in level pixels.
    chamfer_trunc_px : float
        Its distances are truncated here (level pixels): a point with no edge of its
        orientation nearer pulls nothing.
    chamfer_min_magnitude : float
        Gradient magnitude (Sobel units) of the thin edges it aligns to.
    """

    levels: tuple = (1, 0)
    search_px: int = 8
    max_iter: int = 6
    tol_rad: float = 1e-3
    tol_rel: float = 5e-4
    min_magnitude: float = 10.0
    max_angle_deg: float = 30.0
    tukey_c: float = 3.0
    min_scale_px: float = 0.3
    damping: float = 1e-3
    min_points: int = 12
    max_step_deg: float = 4.0
    verify_placements: int = 32
    min_confirmed: float = 0.65
    min_significance: float = 3.0
    thin_edges: bool = True
    verify_sectors: int = 8
    min_coverage: float = 0.75
    perturb_px: float = 3.0
    perturb_deg: float = 4.0
    min_margin: float = 0.25
    min_lift: float = 0.6
    min_interior_lift: float = 0.2
    min_interior_free_lift: float = 0.45
    min_interior_points: int = 8
    strong_interior_lift: float = 0.6
    strong_min_lift: float = 0.45
    strong_interior_points: int = 32
    polarity: bool = True
    start_scale: float = 0.0
    interior_max_level: int = 0
    chamfer_iter: int = 0
    chamfer_level: int = 1
    chamfer_bins: int = 16
    chamfer_orient_px: float = 2.0
    chamfer_trunc_px: float = 15.0
    chamfer_min_magnitude: float = 10.0

    def __post_init__(self):
        # The checks below run once per set of checked values: the detector and the tracker
        # derive parameters with dataclasses.replace per hypothesis (38 -> 4 us a copy).
        try:
            key = tuple((type(v), v) for v in (getattr(self, n) for n in _CHECKED))
            if key in _CHECKED_OK:
                return
        except TypeError:  # an unhashable value: checked (and refused) below
            key = None
        self._check()
        if key is not None:
            if len(_CHECKED_OK) >= 256:
                _CHECKED_OK.clear()
            _CHECKED_OK.add(key)

    def _check(self):
        from .checks import integer, number
        from .errors import InputError

        for name in ("min_confirmed", "min_coverage", "min_margin", "min_lift", "min_interior_lift",
                     "min_interior_free_lift", "strong_interior_lift", "strong_min_lift"):  # shares of a contour
            number(getattr(self, name), name, 0.0, 1.0)
        integer(self.min_interior_points, "min_interior_points", 0)
        integer(self.strong_interior_points, "strong_interior_points", 0)
        number(self.start_scale, "start_scale", 0.0, 1.0)  # a share of the projected diameter
        integer(self.interior_max_level, "interior_max_level", 0)
        for name, lo in (("chamfer_iter", 0), ("chamfer_level", 0), ("chamfer_bins", 2)):
            integer(getattr(self, name), name, lo)
        for name in ("chamfer_orient_px", "chamfer_trunc_px", "chamfer_min_magnitude"):
            number(getattr(self, name), name, 0.0, lo_open=name == "chamfer_trunc_px")
        if not isinstance(self.polarity, (bool, np.bool_)):
            raise InputError(f"polarity: expected true or false, got {self.polarity!r}")


# The fields RefineParams checks, and the value sets that passed (keys of (type, value) pairs:
# True and 1 differ there, as they do to the checks).
_CHECKED = ("min_confirmed", "min_coverage", "min_margin", "min_lift", "min_interior_lift", "min_interior_free_lift",
            "strong_interior_lift", "strong_min_lift", "min_interior_points", "strong_interior_points", "start_scale",
            "interior_max_level", "chamfer_iter", "chamfer_level", "chamfer_bins", "chamfer_orient_px",
            "chamfer_trunc_px", "chamfer_min_magnitude", "polarity")
_CHECKED_OK = set()


def _mean_distance_within(tree, q, bound, chunk=4096):
    """``tree.query(q)[0].mean() <= bound``, the queries in chunks: False as soon as the distances
    queried sum past ``bound * len(q)`` (with a margin of 1e-9 of it, far above the sums'
    rounding: then the whole mean exceeds `bound` too); else the mean of them all, as before.
    Most turns tried are no near-symmetry and end within a chunk or two (the flange's model:
    2.7 s to 1 s)."""
    d = np.empty(len(q))
    limit = bound * len(q) * (1.0 + 1e-9)
    total = 0.0
    for s in range(0, len(q), chunk):
        d[s:s + chunk] = tree.query(q[s:s + chunk])[0]
        total += float(d[s:s + chunk].sum())
        if total > limit:
            return False
    return bool(d.mean() <= bound)


class ContourModel:
    """The contour models of one part's training views, padded for the kernels.

    Parameters
    ----------
    points, normals : list of ndarray, shape (P_i, 3)
        Per view, object frame (m; unit directions).
    R_cam_obj : ndarray, shape (N, 3, 3)
    t_cam_obj : ndarray, shape (N, 3)
        The views' poses (m).
    centre_obj : ndarray, shape (3,)
        The point the views look at (m).
    polar : list of ndarray, shape (P_i,), bool, optional
        Per view, the points whose edge polarity is known (the image brighter along +normal:
        :func:`tmpl.features.extract_contour`); default none (every edge polarity-free).
    """

    def __init__(self, points, normals, R_cam_obj, t_cam_obj, centre_obj, polar=None):
        n = len(points)
        p_max = max(1, max(len(p) for p in points))
        self.points = np.zeros((n, p_max, 3))
        self.normals = np.zeros((n, p_max, 3))
        self.polar = np.zeros((n, p_max), np.bool_)
        self.count = np.array([len(p) for p in points], np.int64)
        for i, (p, q) in enumerate(zip(points, normals)):
            self.points[i, : len(p)] = p
            self.normals[i, : len(q)] = q
            if polar is not None:
                self.polar[i, : len(p)] = polar[i]
        self.centre = np.asarray(centre_obj, float)
        cam_obj = -np.einsum("nji,nj->ni", R_cam_obj, t_cam_obj)  # camera centres in the object frame
        d = cam_obj - self.centre
        self.distance = np.linalg.norm(d, axis=1)
        self.view_dirs = d / self.distance[:, None]
        self.radius = float(np.linalg.norm(self.points - self.centre, axis=2).max(initial=0.0))

    @classmethod
    def from_db(cls, db):
        """The model of a :class:`tmpl.templates.TemplateDB`; None for a database without one.

        One view per viewpoint and distance (the in-plane rotation nearest zero): the in-plane
        copies see the same contour, and one point set per viewing direction keeps the refiner from
        switching between near-identical samplings as the pose moves.
        """
        if db.contour_points is None:
            return None
        key = db.viewpoint_index.astype(np.int64) * (1 << 20) + db.distance_index
        order = np.lexsort((np.abs(db.inplane_index - np.median(db.inplane_index)), key))
        _, first = np.unique(key[order], return_index=True)
        keep = np.sort(order[first])
        polar = None if db.contour_polar is None else [db.contour_polar[i] for i in keep]
        return cls([db.contour_points[i] for i in keep], [db.contour_normals[i] for i in keep],
                   db.R_cam_obj[keep], db.t_cam_obj[keep], db.model_centre, polar)

    def nearest(self, R_cam_obj, t_cam_obj, current=-1, margin=0.003):
        """Index of the view nearest to a pose: most aligned viewing direction, then distance.

        With `current` given, that view stays unless another is better by `margin` (in cosine of
        the viewing directions' angle), so that the choice does not flicker at a boundary.
        """
        o = -R_cam_obj.T @ t_cam_obj - self.centre
        dist = math.sqrt(float(o.dot(o)))  # np.linalg.norm's float, without its dispatch
        key = self.view_dirs @ (o / dist) - 0.01 * np.abs(np.log(self.distance / dist))
        best = int(np.argmax(key))
        if current >= 0 and key[best] < key[current] + margin:
            return current
        return best

    def near_symmetries(self, tol=0.03):
        """Turns of the part that map its edges nearly onto themselves: ``(K, 4, 4)`` transforms
        ``S`` (object frame) with ``T_cam_obj @ S`` the turned pose.

        The candidates are turns by 360/n degrees, n = 2, 3, 4, 6, about the principal axes of the
        cloud of every view's contour points, through its centroid; a turn is kept where the
        turned points lie, in the mean, within `tol` of the cloud's extent (its bounding box's
        diagonal) of the nearest point of the cloud, and with it its powers (by k 360/n degrees,
        k < n: a find on the truth turned by 120 degrees is turned back by 240), each turn once
        (a near-round part, the flange, has 7; the detector refines the
        ``DetectParams.turn_finish_top`` of them the image prefers at each verified place).  Such
        a turn projects nearly the outline of the pose it turns (T-LESS obj 05 turned by 180
        degrees about its axis: 0.6 % of its extent, its details 7 % at most), so the matcher's templates and the refiner find either
        alike; :func:`distinctive_shares` tells them apart on the image.  An exact symmetry is
        kept too (its turned pose verifies alike and changes nothing).  The cloud is the views'
        silhouette points (those not polar): the outline the matcher's templates mostly see.
        Made once per `tol`.
        """
        from scipy.spatial import cKDTree

        cache = self.__dict__.setdefault("_symmetries", {})
        if tol not in cache:
            # the outline: the silhouette points (interior edges, polar, are the details a near
            # symmetry moves; a model without polarity flags has all its points here)
            outline = self.outline()
            pts = np.concatenate([outline.view(i)[0] for i in range(len(outline.count))]).astype(np.float64)
            out = []
            if len(pts) >= 3:
                c = pts.mean(0)
                p = pts - c
                extent = float(np.linalg.norm(p.max(0) - p.min(0)))
                tree = cKDTree(p)
                for axis in np.linalg.eigh(p.T @ p)[1].T:
                    turns = []  # k / n of a full turn about this axis
                    for n in (2, 3, 4, 6):
                        if _mean_distance_within(tree, p @ exp_so3(axis * 2 * np.pi / n).T, tol * extent):
                            # every power of a kept turn: a find on the turn by 1/n of the truth
                            # needs the turn by (n-1)/n back (by 1/n it lands 2/n off)
                            turns += [Fraction(k, n) for k in range(1, n) if Fraction(k, n) not in turns]
                    for f in turns:
                        R = exp_so3(axis * 2 * np.pi * float(f))
                        S = np.eye(4)
                        S[:3, :3], S[:3, 3] = R, c - R @ c
                        out.append(S)
            cache[tol] = np.array(out).reshape(-1, 4, 4)
        return cache[tol]

    def thinned(self, step):
        """This model with every `step`-th contour point of each view (a cheaper screening model;
        the views, their poses and the centre are shared).  Made once per step."""
        cache = self.__dict__.setdefault("_thinned", {})
        if step not in cache:
            m = object.__new__(ContourModel)
            m.__dict__.update({k: v for k, v in self.__dict__.items() if k not in ("_thinned", "_outline")})
            m.points = np.ascontiguousarray(self.points[:, ::step])
            m.normals = np.ascontiguousarray(self.normals[:, ::step])
            m.polar = np.ascontiguousarray(self.polar[:, ::step])
            m.count = -(-self.count // step)
            cache[step] = m
        return cache[step]

    def excluding(self, views):
        """This model with the training views `views` (indices) never the nearest to a pose (their
        viewing directions turned away; the points, poses and centre shared): the refiner then
        takes the next nearest, a different sampling of the same contour."""
        m = object.__new__(ContourModel)
        m.__dict__.update({k: v for k, v in self.__dict__.items()
                           if k not in ("_thinned", "_outline", "_symmetries", "_siblings")})
        m.view_dirs = self.view_dirs.copy()
        m.view_dirs[np.asarray(list(views), np.int64)] *= -1.0
        return m

    def outline(self):
        """This model with each view's silhouette points only (those not polar; the views, their
        poses and the centre shared): what a near-symmetric turn of the part maps onto itself
        (:meth:`near_symmetries`).  The model itself where no point is polar.  Made once."""
        hit = self.__dict__.get("_outline")
        if hit is not None:
            return hit
        if not self.polar.any():
            self.__dict__["_outline"] = self  # (polar is never written after construction)
            return self
        if "_outline" not in self.__dict__:
            m = object.__new__(ContourModel)
            m.__dict__.update({k: v for k, v in self.__dict__.items() if k not in ("_thinned", "_symmetries")})
            keep = [np.flatnonzero(~self.polarity(i)) for i in range(len(self.count))]
            p_max = max(1, max(len(k) for k in keep))
            m.points, m.normals = np.zeros((len(keep), p_max, 3)), np.zeros((len(keep), p_max, 3))
            m.polar = np.zeros((len(keep), p_max), np.bool_)
            m.count = np.array([len(k) for k in keep], np.int64)
            for i, k in enumerate(keep):
                m.points[i, : len(k)], m.normals[i, : len(k)] = self.points[i, k], self.normals[i, k]
            self.__dict__["_outline"] = m
        return self.__dict__["_outline"]

    def siblings(self, i):
        """Indices of the views along view i's viewing direction (i among them: the other
        distances of its viewpoint, each a sampling of its own of nearly the same edges)."""
        cache = self.__dict__.setdefault("_siblings", {})
        if i not in cache:
            cache[i] = np.flatnonzero(self.view_dirs @ self.view_dirs[i] > 1.0 - 1e-9)
        return cache[i]

    def view(self, i):
        """``(points, normals)`` of view i, ``(P_i, 3)`` each."""
        k = self.count[i]
        return self.points[i, :k], self.normals[i, :k]

    def polarity(self, i):
        """View i's polarity flags, ``(P_i,)`` bool (True: the edge's polarity is known)."""
        return self.polar[i, : self.count[i]]


class GradientPyramid:
    """Gradients of one image at pyramid levels 0, 1, ... and its orientations near each pixel,
    each made on first use.

    Parameters
    ----------
    image : ndarray, shape (H, W[, 3]), uint8
    feature_params : tmpl.features.FeatureParams
        The database's (blur, weak threshold, vote).
    images, grads, bits : list, optional
        Levels already computed (the matcher's :class:`tmpl.match.ImagePyramid` has them).
    """

    def __init__(self, image, feature_params=FeatureParams(), images=None, grads=None, bits=None):
        self.params = feature_params
        self.images = list(images) if images else [image]
        self.grads = list(grads) if grads else []
        self._bits0 = bits[0] if bits else None
        self._near = None
        self._edges = None
        self._signed = None

    @classmethod
    def from_matcher(cls, pyr, feature_params):
        """Share the levels an :class:`tmpl.match.ImagePyramid` already computed."""
        return cls(pyr.images[0], feature_params, pyr.images, pyr.grads, pyr.bits)

    def level(self, level):
        """``(gx, gy)`` float32 arrays of that level."""
        while len(self.images) <= level:
            self.images.append(cv2.pyrDown(self.images[-1]))
        while len(self.grads) <= level:
            self.grads.append(gradients(self.images[len(self.grads)], self.params.blur_ksize))
        return self.grads[level][:2]

    def edge_orientations(self, min_magnitude):
        """Level 0, ``(H, W)`` uint8: bit b set where a thin edge of orientation bin b lies within one
        pixel (the 3x3 neighbourhood).  A thin edge is a pixel whose gradient magnitude is at least
        `min_magnitude` and no smaller than its two neighbours along the gradient (Canny's
        non-maximum suppression); its bin is that of its own gradient (the 8 bins of
        :func:`tmpl.features.quantize`).  Unlike the matcher's orientations, which a blurred edge
        marks over a band several pixels wide, this marks each edge once, at its centre."""
        key = float(min_magnitude)
        if self._edges is None or self._edges[0] != key:
            self.level(0)
            gx, gy, mag = self.grads[0][:3]
            thin = np.empty(gx.shape, np.uint8)
            _thin_edges(gx, gy, mag, key, thin)
            self._edges = (key, near_3x3(thin), thin)
        return self._edges[1]

    def signed_edge_orientations(self, min_magnitude):
        """Level 0, ``(H, W)`` uint16: :meth:`edge_orientations` with the polarity kept, bit b of 16
        set where a thin edge whose gradient points into ``[b, b + 1) * 22.5`` degrees (over 360,
        so that an edge and its reverse differ) lies within one pixel.  Bin b of the folded map is
        bin b or b + 8 here (b + 8 where the gradient points into the lower half-plane)."""
        key = float(min_magnitude)
        if self._signed is None or self._signed[0] != key:
            self.edge_orientations(key)
            gx, gy = self.grads[0][:2]
            self._signed = (key, near_3x3(signed_bits(self._edges[2], gx, gy)))  # the fold of _thin_edges
        return self._signed[1]

    def near_orientations(self):
        """Level 0, ``(H, W)`` uint8: bit b set where orientation bin b occurs within one pixel
        (the 3x3 neighbourhood) in the quantised orientations (:func:`tmpl.features.quantize`)."""
        if self._near is None:
            if self._bits0 is None:
                self.level(0)
                self._bits0 = quantize(*self.grads[0], self.params)
            self._near = near_3x3(self._bits0)
        return self._near


@njit(cache=True, parallel=True, nogil=True)
def _thin_edges(gx, gy, mag, min_mag, out):
    """Orientation bits (``1 << bin``, 8 bins over 180 degrees) of the pixels whose magnitude is at
    least `min_mag` and not below either neighbour along the gradient (4 directions), else 0.

    Written with selects, no branches (every pixel computes its bin and both neighbours, the
    weak ones dropped at the end), so that the row loop vectorises: the values of the branching
    loop it replaced (tests/test_kernel_equivalence.py)."""
    h, w = mag.shape
    t1, t3 = math.tan(math.pi / 8), math.tan(3 * math.pi / 8)  # 22.5 and 67.5 degrees as slopes
    out[:1] = 0
    out[h - 1:] = 0
    for y in prange(1, h - 1):
        m0, m1, m2 = mag[y - 1], mag[y], mag[y + 1]
        rx, ry, o = gx[y], gy[y], out[y]
        o[:1] = 0
        o[w - 1:] = 0
        for x in range(1, w - 1):
            m = m1[x]
            ax, ay = rx[x], ry[x]
            flip = (ay < 0) | ((ay == 0) & (ax < 0))  # polarity ignored: the upper half-plane
            ax, ay = (-ax if flip else ax), (-ay if flip else ay)
            r = ay / max(abs(ax), 1e-12)  # tan of the angle to the x axis, folded into [0, 90]
            # bin b covers [b, b + 1) * 22.5 degrees; past 90, 180 degrees less the angle: the
            # boundaries belong to the bin above
            up = np.int64(r >= t1) + np.int64(r >= 1.0) + np.int64(r >= t3)
            down = 7 - (np.int64(r > t1) + np.int64(r > 1.0) + np.int64(r > t3))
            b = up if ax > 0 else down
            # the neighbours along the gradient: the nearest of 0, 45, 90, 135 degrees
            diag = ax >= 0
            d1 = m0[x - 1] if diag else m0[x + 1]
            d2 = m2[x + 1] if diag else m2[x - 1]
            flat, steep = r < t1, r >= t3
            n1 = m1[x - 1] if flat else (m0[x] if steep else d1)
            n2 = m1[x + 1] if flat else (m2[x] if steep else d2)
            keep = (m >= min_mag) & (m >= n1) & (m >= n2)
            o[x] = np.uint8(1 << b) if keep else np.uint8(0)


@dataclass
class CameraView:
    """One camera's image for the refiner: its gradients, intrinsics and extrinsics.

    Attributes
    ----------
    grads : GradientPyramid
    camera : tmpl.camera.Camera
    T_cam_base : ndarray, shape (4, 4)
        Maps base-frame points into this camera (identity: the camera is the base frame).
    """

    grads: GradientPyramid
    camera: object
    T_cam_base: np.ndarray = field(default_factory=lambda: np.eye(4))

    @classmethod
    def from_image(cls, image, camera, T_cam_base=None, feature_params=FeatureParams()):
        """A view of an RGB (or grey) uint8 image."""
        return cls(GradientPyramid(np.ascontiguousarray(image), feature_params), camera,
                   np.eye(4) if T_cam_base is None else np.asarray(T_cam_base, float))


@dataclass
class RefineResult:
    """What :func:`refine_pose` found.

    Attributes
    ----------
    T_base_obj : ndarray, shape (4, 4)
        The refined pose (in a single camera's frame when that camera is the base).
    converged : bool
        The finest level ended by the tolerance, not by `max_iter` or too few correspondences.
    iterations : int
        Over all levels.
    n_inliers : int
        Correspondences with non-zero weight at the last iteration.
    """

    T_base_obj: np.ndarray
    converged: bool
    iterations: int
    n_inliers: int


@dataclass
class Verification:
    """How much of a pose's projected contour the image confirms (:func:`verify`).

    Attributes
    ----------
    confirmed : float
        Share of the contour points (inside the image) with an orientation-consistent edge.
    chance : float
        Mean share at random placements of the same projected contour in the same image.
    significance : float
        ``(confirmed - chance) / std`` over the random placements.
    n_points : int
        Contour points inside the image.
    passed : bool
    coverage : float
        Share of the angular sectors about the contour's centre (those with 3 points or more)
        at least half confirmed.
    balanced : float
        Mean confirmed share over those sectors.
    local : float
        Mean share of the contour shifted by ``perturb_px`` and turned by ``perturb_deg``
        (``confirmed - local`` is the margin).
    lift : float
        ``(confirmed - local) / (1 - local)`` (:attr:`RefineParams.min_lift`).
    n_interior : int
        Interior (polar) contour points inside the image.
    interior, interior_local, interior_lift : float
        Their share confirmed with their polarity, its local chance share, and the lift of the one
        over the other (:attr:`RefineParams.min_interior_lift`); NaN where fewer than
        ``min_interior_points`` are inside.  With ``min_interior_lift`` 0 (the check off) they are
        not measured: ``n_interior`` 0 and NaN shares.
    interior_free_lift : float
        The lift of their share confirmed in either polarity over its local chance share
        (:attr:`RefineParams.min_interior_free_lift`).
    outline_passed : bool
        The outline's checks passed (`passed` but for the interior points' lift).
    """

    confirmed: float
    chance: float
    significance: float
    n_points: int
    passed: bool
    coverage: float = float("nan")
    balanced: float = float("nan")
    local: float = float("nan")
    lift: float = float("nan")
    n_interior: int = 0
    interior: float = float("nan")
    interior_local: float = float("nan")
    interior_lift: float = float("nan")
    interior_free_lift: float = float("nan")
    outline_passed: bool = False


def lift_over_chance(confirmed, local):
    """``(confirmed - local) / (1 - local)``: the margin over chance nearby as a share of what that
    chance leaves unconfirmed (0 where chance confirms everything)."""
    return (confirmed - local) / (1.0 - local) if local < 1.0 else 0.0


# --- kernels --------------------------------------------------------------------------------------

# The kernels (here, in tmpl.features, tmpl.match and tmpl.chamfer) release the GIL
# (nogil=True): several threads, e.g. one per camera, refine, verify and search at once.  The
# parallel ones (prange) then must not be entered from two threads under numba's workqueue
# threading layer, its fallback where neither OpenMP nor TBB is installed: the tracker's camera
# threads fall back to one there (tmpl.pipeline.Tracker._camera_pool).

# The helpers the kernels inline (inline="always") that take arrays are written without an early
# return (selects instead): inlined with one, numba keeps a reference-count increment and a call
# to decrement it per array per call, which in the moving-edge search cost more than the
# bilinear samples themselves (a refinement at level 0 took 2.4 times as long).

@njit(cache=True, inline="always")
def _grad_at(gx, gy, x, y):
    """Bilinear gradient at (x, y); (0, 0, False) outside the image."""
    h, w = gx.shape
    inside = (0.0 <= x) & (x <= w - 1.001) & (0.0 <= y) & (y <= h - 1.001)
    sx, sy = _bilinear(gx, gy, x if inside else 0.0, y if inside else 0.0)  # outside (or NaN): pixel
    return (sx if inside else 0.0), (sy if inside else 0.0), inside  # (0, 0) is read, the result dropped


@njit(cache=True, inline="always")
def _bilinear(gx, gy, x, y):
    """The bilinear gradient at (x, y), a place inside the image (``0 <= x <= w - 1.001``, and y
    alike), in float64."""
    x0, y0 = int(x), int(y)
    ax, ay = x - x0, y - y0
    w00, w01, w10, w11 = (1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay
    return (w00 * gx[y0, x0] + w01 * gx[y0, x0 + 1] + w10 * gx[y0 + 1, x0] + w11 * gx[y0 + 1, x0 + 1],
            w00 * gy[y0, x0] + w01 * gy[y0, x0 + 1] + w10 * gy[y0 + 1, x0] + w11 * gy[y0 + 1, x0 + 1])


@njit(cache=True, inline="always")
def _samples_along(gx, gy, u, v, nu, nv, search, sx, sy, inside):
    """Into `sx`, `sy`, `inside` ``(2 search + 1,)``: :func:`_grad_at` at ``(u, v) + i (nu, nv)``,
    ``i = -search..search`` (the same floats), the image's bounds and the point's scalars hoisted
    out of the loop (the moving-edge search's samples, most of a refinement's time: refine_pose
    0.94-0.96x of its time calling :func:`_grad_at` per sample, interleaved, the same poses)."""
    h, w = gx.shape
    x_max, y_max = w - 1.001, h - 1.001
    for j in range(2 * search + 1):
        x = u + (j - search) * nu
        y = v + (j - search) * nv
        ok = (0.0 <= x) & (x <= x_max) & (0.0 <= y) & (y <= y_max)
        a, b = _bilinear(gx, gy, x if ok else 0.0, y if ok else 0.0)  # (as in _grad_at)
        sx[j] = a if ok else 0.0
        sy[j] = b if ok else 0.0
        inside[j] = ok


@njit(cache=True, inline="always")
def _response(sx, sy, inside, nu, nv, min_mag, cos_min, sign):
    """:func:`_edge_response` of a gradient (sx, sy) sampled already (`inside`: within the image)."""
    m = math.sqrt(sx * sx + sy * sy)
    r = sign * (sx * nu + sy * nv) if sign != 0 else abs(sx * nu + sy * nv)
    keep = inside & (m >= min_mag) & (r >= cos_min * m)  # (outside: g = 0)
    return r if keep else 0.0


@njit(cache=True, inline="always")
def _edge_response(gx, gy, x, y, nu, nv, min_mag, cos_min, sign):
    """|g . n| where the gradient at (x, y) is strong enough and within the angle of n, else 0;
    with `sign` +-1, ``sign * g . n`` within the angle of ``sign * n`` only (one polarity)."""
    sx, sy, inside = _grad_at(gx, gy, x, y)
    return _response(sx, sy, inside, nu, nv, min_mag, cos_min, sign)


@njit(cache=True, inline="always")
def _mv(R, x0, x1, x2):
    """``R @ (x0, x1, x2)`` as three scalars."""
    return (R[0, 0] * x0 + R[0, 1] * x1 + R[0, 2] * x2, R[1, 0] * x0 + R[1, 1] * x1 + R[1, 2] * x2,
            R[2, 0] * x0 + R[2, 1] * x1 + R[2, 2] * x2)


@njit(cache=True, inline="always")
def _project(p, q, R_bo, t_bo, R_cb, t_cb, K):
    """Point and normal (object frame) -> base point, camera point, pixel, unit image normal, ok."""
    b0, b1, b2 = _mv(R_bo, p[0], p[1], p[2])
    b0, b1, b2 = b0 + t_bo[0], b1 + t_bo[1], b2 + t_bo[2]
    X, Y, Z = _mv(R_cb, b0, b1, b2)
    X, Y, Z = X + t_cb[0], Y + t_cb[1], Z + t_cb[2]
    m0, m1, m2 = _mv(R_bo, q[0], q[1], q[2])
    n0, n1, n2 = _mv(R_cb, m0, m1, m2)
    front = not Z < 1e-6  # behind the camera: no pixel (selects, no early return: see _grad_at)
    Zs = Z if front else 1.0
    u = K[0] * X / Zs + K[2]
    v = K[1] * Y / Zs + K[3]
    du = K[0] * (n0 * Zs - X * n2) / (Zs * Zs)
    dv = K[1] * (n1 * Zs - Y * n2) / (Zs * Zs)
    nn = math.sqrt(du * du + dv * dv)
    ok = front & (not nn < 1e-12)  # a normal along the line of sight: no image normal
    nns = nn if ok else 1.0
    return (b0, b1, b2, X, Y, Z, u if front else 0.0, v if front else 0.0, du / nns if ok else 0.0,
            dv / nns if ok else 0.0, ok)


@njit(cache=True, inline="always")
def _pose_row(gu, gv, X, Y, Z, K, R_cb, q0, q1, q2, out):
    """Into `out` (6,): ``d r / d xi`` of a residual whose derivative along the pixel is (gu, gv),
    at camera point (X, Y, Z), base-frame point ``c + q`` (``c`` the centre the increment turns
    about): ``d r / d p_cam = (gu, gv) d pi / d p_cam`` =: a, ``b = a R_cam_base``, then
    ``d r / d omega = q x b`` and ``d r / d v = b``."""
    a0 = gu * K[0] / Z
    a1 = gv * K[1] / Z
    a2 = -(gu * K[0] * X + gv * K[1] * Y) / (Z * Z)
    b0 = a0 * R_cb[0, 0] + a1 * R_cb[1, 0] + a2 * R_cb[2, 0]
    b1 = a0 * R_cb[0, 1] + a1 * R_cb[1, 1] + a2 * R_cb[2, 1]
    b2 = a0 * R_cb[0, 2] + a1 * R_cb[1, 2] + a2 * R_cb[2, 2]
    out[0] = q1 * b2 - q2 * b1
    out[1] = q2 * b0 - q0 * b2
    out[2] = q0 * b1 - q1 * b0
    out[3] = b0
    out[4] = b1
    out[5] = b2


@njit(cache=True, inline="always")
def _vote(sx, sy, ok, nu, nv, search, half, min_mag, cos_min):
    """One polar point's vote on the image's polarity (:func:`_correspond_kernel`): ``g . n`` (its
    sign the vote) of its strongest orientation-consistent edge within `half` pixels of the middle
    of its ``2 search + 1`` samples along its normal (gradients `sx`, `sy`, inside flags `ok`);
    0.0 where it has none."""
    best, s_best = 0.0, 0.0
    for i in range(-half, half + 1):
        j = i + search
        d = sx[j] * nu + sy[j] * nv
        m = math.sqrt(sx[j] * sx[j] + sy[j] * sy[j])
        if ok[j] and m >= min_mag and abs(d) >= cos_min * m and abs(d) > best:
            best, s_best = abs(d), d
    return s_best


@njit(cache=True, inline="always")
def _edge_offset(sx, sy, inside, nu, nv, search, min_mag, cos_min, pol):
    """One point's edge along its normal from its ``2 search + 1`` samples (:func:`_samples_along`):
    the strongest response (:func:`_response` with polarity `pol`; the first of equals), its offset
    refined by the parabola through it and its neighbours (within +-0.5), and whether there is
    one, ``(offset, found)`` (the offset undefined where not found)."""
    best, i_best = 0.0, 0
    r_prev, r_here = 0.0, _response(sx[0], sy[0], inside[0], nu, nv, min_mag, cos_min, pol)
    r_lo = r_hi = 0.0
    for i in range(-search, search + 1):
        j = i + search + 1
        r_next = _response(sx[j], sy[j], inside[j], nu, nv, min_mag, cos_min, pol) if i < search else 0.0
        if r_here > best:
            best, i_best, r_lo, r_hi = r_here, i, r_prev, r_next
        r_prev, r_here = r_here, r_next
    den = r_lo - 2.0 * best + r_hi  # (no early return: see _grad_at; 0 where none was found)
    return i_best + (min(max(0.5 * (r_lo - r_hi) / den, -0.5), 0.5) if den < 0.0 else 0.0), best > 0.0


@njit(cache=True, inline="always")
def _sign_of_votes(votes, voters):
    """The image's polarity of the polar points relative to the render's from their votes: +1 (as
    rendered), -1 (reversed: the lighting differs) or 0 (undecided: no voter, or a majority under
    a third of the voters)."""
    if 3 * abs(votes) < voters or voters == 0:
        return 0
    return 1 if votes > 0 else -1


@njit(cache=True, nogil=True)
def _correspond_kernel(P, Q, W, R_bo, t_bo, R_cb, t_cb, c_b, K, gx, gy, search, min_mag, cos_min,
                       fixed_s, out_e, out_J, out_ok, out_polar):
    """Moving-edge residuals and their Jacobian rows for one camera (see the module notes).

    `W` (P,) bool: the points whose edge polarity is known up to one sign for the image, matched
    only to edges of that polarity; the others, either.  The sign: a vote of the polar points,
    each the sign of ``g . n`` of its strongest orientation-consistent edge within
    ``min(search, 2)`` pixels along its normal (:func:`_vote`), decided where the majority is at
    least a third of the points voting (:func:`_sign_of_votes`).  `out_polar`: the points matched
    with their polarity (polar, and the image's sign decided).  With ``fixed_s`` finite, no
    search: every valid point's edge is placed at that offset (tests).

    In two passes: every point is projected and its gradient sampled at the ``2 search + 1``
    places along its normal once, the vote taken from the middle ``2 min(search, 2) + 1`` of
    those samples, then each point's strongest edge found among them (the floats of the kernel
    before, which projected and sampled each polar point again for the vote; a refinement 4 %
    faster: tests/test_kernel_equivalence.py).  The points of either polarity (not in `W`) need
    no vote: their edges are found in the first pass, from samples still in the cache (only the
    polar points' samples are kept for the second; the same floats, refine_pose 0.85-0.90x of its
    time, session 12: bracket and T-LESS obj 05, both backgrounds).
    """
    n = P.shape[0]
    search_on = not math.isfinite(fixed_s)
    ns = 2 * search + 1 if search_on else 0
    half = min(search, 2)
    sxs, sys_, ins = np.empty((n, ns)), np.empty((n, ns)), np.empty((n, ns), np.bool_)
    pr = np.empty((n, 10))  # per point: base point, camera point, image normal; pr[k, 9] < 0: not ok
    votes, voters = 0, 0
    sx1, sy1, in1 = np.empty(ns), np.empty(ns), np.empty(ns, np.bool_)  # a polarity-free point's samples
    for k in range(n):
        out_ok[k] = False
        out_polar[k] = False
        pb0, pb1, pb2, X, Y, Z, u, v, nu, nv, ok = _project(P[k], Q[k], R_bo, t_bo, R_cb, t_cb, K)
        pr[k, 0], pr[k, 1], pr[k, 2], pr[k, 3], pr[k, 4], pr[k, 5] = pb0, pb1, pb2, X, Y, Z
        pr[k, 6], pr[k, 7], pr[k, 8] = nu, nv, 1.0 if ok else -1.0
        if not ok or not search_on:
            continue
        if W[k]:  # kept for the second pass (its edge's polarity waits for the vote)
            sx, sy, inside = sxs[k], sys_[k], ins[k]
            _samples_along(gx, gy, u, v, nu, nv, search, sx, sy, inside)
            s_best = _vote(sx, sy, inside, nu, nv, search, half, min_mag, cos_min)
            if s_best != 0.0:
                voters += 1
                votes += 1 if s_best > 0.0 else -1
        else:  # either polarity: its edge found now, from samples still in the cache
            _samples_along(gx, gy, u, v, nu, nv, search, sx1, sy1, in1)
            s_best, found = _edge_offset(sx1, sy1, in1, nu, nv, search, min_mag, cos_min, 0)
            if found:
                _pose_row(-nu, -nv, X, Y, Z, K, R_cb, pb0 - c_b[0], pb1 - c_b[1], pb2 - c_b[2], out_J[k])
                out_e[k] = s_best
                out_ok[k] = True
    sign = _sign_of_votes(votes, voters) if search_on else 0
    for k in range(n):
        if pr[k, 8] < 0.0 or (search_on and not W[k]):  # (the polarity-free points' done)
            continue
        nu, nv = pr[k, 6], pr[k, 7]
        if not search_on:
            s_best = fixed_s
        else:
            pol = sign  # (a polar point)
            out_polar[k] = pol != 0
            s_best, found = _edge_offset(sxs[k], sys_[k], ins[k], nu, nv, search, min_mag, cos_min, pol)
            if not found:
                continue
        # e = n . (x_edge - pi(p)); de/dp_cam = -(nu dpi_u/dp + nv dpi_v/dp)
        _pose_row(-nu, -nv, pr[k, 3], pr[k, 4], pr[k, 5], K, R_cb, pr[k, 0] - c_b[0], pr[k, 1] - c_b[1],
                  pr[k, 2] - c_b[2], out_J[k])
        out_e[k] = s_best
        out_ok[k] = True


# --- refinement -----------------------------------------------------------------------------------

@njit(cache=True, nogil=True)
def _nearest_kernel(R_co, t_co, centre, vdirs, vdist, current, margin):
    """:meth:`ContourModel.nearest` for the kernels (same rule, same hysteresis)."""
    o0 = -(R_co[0, 0] * t_co[0] + R_co[1, 0] * t_co[1] + R_co[2, 0] * t_co[2]) - centre[0]
    o1 = -(R_co[0, 1] * t_co[0] + R_co[1, 1] * t_co[1] + R_co[2, 1] * t_co[2]) - centre[1]
    o2 = -(R_co[0, 2] * t_co[0] + R_co[1, 2] * t_co[1] + R_co[2, 2] * t_co[2]) - centre[2]
    d = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
    best, k_best, k_cur = -1e300, 0, -1e300
    for i in range(len(vdist)):
        a = (vdirs[i, 0] * o0 + vdirs[i, 1] * o1 + vdirs[i, 2] * o2) / d
        # the key is a less a non-negative term, so no larger than a (rounded, too): a view whose a
        # does not beat the best cannot, and its logarithm is not needed (but the current view's)
        if a <= best and i != current:
            continue
        k = a - 0.01 * abs(math.log(vdist[i] / d))
        if k > best:
            best, k_best = k, i
        if i == current:
            k_cur = k
    if current >= 0 and best < k_cur + margin:
        return current
    return k_best


@njit(cache=True, nogil=True)
def _mm(A, B, n):
    """``A[:n, :n] @ B[:n, :n]`` for small matrices of any layout."""
    out = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += A[i, k] * B[k, j]
            out[i, j] = acc
    return out


@njit(cache=True, nogil=True)
def _increment_kernel(T, xi, centre):
    """In place: ``p_base <- c + exp(omega) (p_base - c) + v`` (see :func:`apply_increment`)."""
    c0, c1, c2 = _mv(T, centre[0], centre[1], centre[2])
    c0, c1, c2 = c0 + T[0, 3], c1 + T[1, 3], c2 + T[2, 3]
    th = math.sqrt(xi[0] ** 2 + xi[1] ** 2 + xi[2] ** 2)
    R = np.eye(3)
    if th > 1e-12:  # Rodrigues
        k = xi[:3] / th
        K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        R = R + math.sin(th) * K + (1.0 - math.cos(th)) * _mm(K, K, 3)
    R_new = _mm(R, T, 3)
    d0, d1, d2 = _mv(R, T[0, 3] - c0, T[1, 3] - c1, T[2, 3] - c2)
    T[:3, :3] = R_new
    T[0, 3], T[1, 3], T[2, 3] = d0 + c0 + xi[3], d1 + c1 + xi[4], d2 + c2 + xi[5]


@njit(cache=True, nogil=True)
def _irls_increment(e, J, wide, tukey_c, min_scale, wide_scale, damping):
    """Tukey-weighted, damped Gauss-Newton step ``-(J' W J + D)^-1 J' W e`` and the inlier count;
    the residuals flagged `wide` are weighed with a scale of at least `wide_scale`."""
    med = np.median(e)
    scale = max(1.4826 * np.median(np.abs(e - med)), min_scale)
    H = np.zeros((6, 6))
    g = np.zeros(6)
    inliers = 0
    for k in range(len(e)):
        r = e[k] / (tukey_c * (max(scale, wide_scale) if wide[k] else scale))
        if abs(r) >= 1.0:
            continue
        w = (1.0 - r * r) ** 2
        inliers += 1
        for i in range(6):
            g[i] += w * J[k, i] * e[k]
            for j in range(i, 6):
                H[i, j] += w * J[k, i] * J[k, j]
    tr = 0.0
    for i in range(6):
        tr += H[i, i]
        for j in range(i):
            H[i, j] = H[j, i]
    for i in range(6):
        H[i, i] = H[i, i] * (1.0 + damping) + 1e-12 * tr + 1e-300
    return -np.linalg.solve(H, g), inliers


@njit(cache=True, nogil=True)
def _refine_level_kernel(Pall, Qall, Wall, count, centre, vdirs, vdist, T_bo, T_cb, K, gxs, gys, picked, search,
                         min_mag, cos_min, tukey_c, min_scale, damping, min_points, max_iter, tol_rad,
                         tol_rel, max_step, start_scale):
    """Gauss-Newton iterations at one level over every camera; `T_bo` and `picked` updated in place.

    `gxs`, `gys`: the cameras' gradients, the ``len(T_cb)`` first of the tuples (:func:`_slots`).
    Returns (iterations, converged, inliers, failed).
    """
    n_cam = T_cb.shape[0]
    p_max = Pall.shape[1]
    e = np.empty(n_cam * p_max)
    J = np.empty((n_cam * p_max, 6))
    ok = np.empty(p_max, np.bool_)
    pol = np.empty(p_max, np.bool_)
    wide = np.empty(n_cam * p_max, np.bool_)
    e1 = np.empty(p_max)
    J1 = np.empty((p_max, 6))
    c_b = np.empty(3)
    inliers = 0
    for it in range(max_iter):
        c0, c1, c2 = _mv(T_bo, centre[0], centre[1], centre[2])
        c_b[0], c_b[1], c_b[2] = c0 + T_bo[0, 3], c1 + T_bo[1, 3], c2 + T_bo[2, 3]
        n = 0
        for c in range(n_cam):
            T_co = _mm(T_cb[c], T_bo, 4)
            picked[c] = _nearest_kernel(T_co[:3, :3], T_co[:3, 3], centre, vdirs, vdist, picked[c], 0.003)
            m = count[picked[c]]
            _correspond_kernel(Pall[picked[c], :m], Qall[picked[c], :m], Wall[picked[c], :m], T_bo[:3, :3], T_bo[:3, 3],
                               T_cb[c, :3, :3],
                               T_cb[c, :3, 3], c_b, K[c], gxs[c], gys[c], search, min_mag, cos_min, math.nan,
                               e1, J1, ok, pol)
            for k in range(m):
                if ok[k]:
                    e[n] = e1[k]
                    J[n] = J1[k]
                    wide[n] = pol[k]
                    n += 1
        if n < min_points:
            return it + 1, False, n, True
        # the polarity-matched points' robust scale starts at start_scale and halves every
        # iteration to the others' (their edge cannot be the hole's other side)
        xi, inliers = _irls_increment(e[:n], J[:n], wide[:n], tukey_c, min_scale, start_scale * 0.5 ** it, damping)
        d0, d1, d2 = _mv(T_cb[0], c_b[0], c_b[1], c_b[2])  # the part's distance from the first camera
        dist = math.sqrt((d0 + T_cb[0, 0, 3]) ** 2 + (d1 + T_cb[0, 1, 3]) ** 2 + (d2 + T_cb[0, 2, 3]) ** 2)
        # Trust region: no step turns more than max_step rad or moves more than max_step * distance.
        big = max(math.sqrt(xi[0] ** 2 + xi[1] ** 2 + xi[2] ** 2),
                  math.sqrt(xi[3] ** 2 + xi[4] ** 2 + xi[5] ** 2) / dist) / max_step
        if big > 1.0:
            xi /= big
        _increment_kernel(T_bo, xi, centre)
        # converged: a small step once every weight is the robust scale's (the wide floor ended)
        if start_scale * 0.5 ** it <= min_scale and math.sqrt(xi[0] ** 2 + xi[1] ** 2 + xi[2] ** 2) < tol_rad and \
                math.sqrt(xi[3] ** 2 + xi[4] ** 2 + xi[5] ** 2) < tol_rel * dist:
            return it + 1, True, inliers, False
    return max_iter, False, inliers, False


def _level_K(camera, level):
    s = 1.0 / (1 << level)  # pyrDown: level pixel j sits on level-0 pixel 2j
    return np.array([camera.fx * s, camera.fy * s, camera.cx * s, camera.cy * s])


def _search_args(params):
    return int(params.search_px), float(params.min_magnitude), math.cos(math.radians(params.max_angle_deg))


def contour_residuals(model, view, T_base_obj, level, params=RefineParams(), index=None, fixed_s=math.nan):
    """Moving-edge residuals of one camera at one pyramid level (what the solver's kernel computes).

    Parameters
    ----------
    model : ContourModel
    view : CameraView
    T_base_obj : ndarray, shape (4, 4)
    level : int
    params : RefineParams
    index : int, optional
        The view of `model` to use; default the one nearest to the pose.
    fixed_s : float
        For tests: skip the search and place every edge this many pixels along its normal.

    Returns
    -------
    e : ndarray, shape (M,)
        Signed distances (level pixels) from the projected points to their edges, along the normal.
    J : ndarray, shape (M, 6)
        ``d e / d xi`` for the increment of :func:`apply_increment` (omega in rad, v in m).
    """
    T_cam_base = view.T_cam_base
    T_cam_obj = T_cam_base @ T_base_obj
    i = model.nearest(T_cam_obj[:3, :3], T_cam_obj[:3, 3]) if index is None else index
    P, Q = model.view(i)
    W = model.polarity(i) & params.polarity
    gx, gy = view.grads.level(level)
    n = len(P)
    e, J, ok, polar = np.empty(n), np.empty((n, 6)), np.empty(n, np.bool_), np.empty(n, np.bool_)
    c_b = T_base_obj[:3, :3] @ model.centre + T_base_obj[:3, 3]
    _correspond_kernel(P, Q, np.ascontiguousarray(W), T_base_obj[:3, :3], T_base_obj[:3, 3], T_cam_base[:3, :3],
                       T_cam_base[:3, 3], c_b,
                       _level_K(view.camera, level), gx, gy, *_search_args(params), float(fixed_s), e, J, ok, polar)
    return e[ok], J[ok]


def apply_increment(T_base_obj, xi, centre_obj):
    """``p_base <- c + exp(omega) (p_base - c) + v`` with ``c`` the part's centre in the base frame.

    Parameters
    ----------
    T_base_obj : ndarray, shape (4, 4)
    xi : ndarray, shape (6,)
        ``(omega, v)``: rotation vector (rad, base frame) and translation (m).
    centre_obj : ndarray, shape (3,)

    Returns
    -------
    T_base_obj : ndarray, shape (4, 4)
        A new array.
    """
    out = np.array(T_base_obj, dtype=np.float64)
    _increment_kernel(out, np.asarray(xi, np.float64), np.asarray(centre_obj, np.float64))
    return out


def _stack(arrays):
    """``np.stack(arrays)``, a view of the one array where there is one (a single camera: the
    detector's every call)."""
    return arrays[0][None] if len(arrays) == 1 else np.stack(arrays)


_VIEW_SLOTS = 8
"""The stacked refinement kernel takes every camera's gradients as a tuple of this many arrays (a
multiple of it past 8 cameras), the cameras' own first and 1x1 placeholders after: numba compiles a
kernel per tuple length, so that one kernel serves one to eight cameras (one per number of cameras
before: on a cold cache each compiled mid-run, a stall of seconds)."""


def _slots(arrays):
    """`arrays` (each camera's ``(H, W)`` gradient component, float32) as a tuple padded to a
    multiple of :data:`_VIEW_SLOTS` with 1x1 arrays of their dtype (never read: the kernel reads
    the first ``len(T_cb)``)."""
    n = -(-len(arrays) // _VIEW_SLOTS) * _VIEW_SLOTS
    pad = np.zeros((1, 1), arrays[0].dtype)
    return tuple(arrays) + (pad,) * (n - len(arrays))


def refine_pose(model, views, T_base_obj, params=RefineParams()):
    """Refine one pose against the edges of one or more images (stacked residuals).

    Parameters
    ----------
    model : ContourModel
    views : sequence of CameraView
        Each with its ``T_cam_base``; one camera whose frame is the base: ``T_cam_base = I``.
    T_base_obj : ndarray, shape (4, 4)
        Initial pose (e.g. a detection's coarse pose, mapped into the base frame).
    params : RefineParams

    Returns
    -------
    RefineResult
    """
    T = np.array(T_base_obj, dtype=np.float64)
    if params.chamfer_iter:
        from .chamfer import chamfer_align  # (its kernels import this module's)

        T = chamfer_align(model, views, T, params)
    T_cb = np.ascontiguousarray(_stack([v.T_cam_base for v in views]), dtype=np.float64)
    picked = np.full(len(views), -1, np.int64)
    search = _search_args(params)
    iterations, inliers, converged = 0, 0, False
    for level in params.levels:
        grads = [v.grads.level(level) for v in views]
        K = _stack([_level_K(v.camera, level) for v in views])
        start = 0.0  # the part's projected diameter in the first camera, times start_scale
        if params.start_scale:
            c_cam = T_cb[0] @ T @ np.append(model.centre, 1.0)
            start = params.start_scale * 2.0 * model.radius * K[0, 0] / max(float(c_cam[2]), 1e-6)
        scale = 1 << level  # a coarse level needs no finer step than its pixels show
        m = model if level <= params.interior_max_level else model.outline()
        polar = m.polar if params.polarity else np.zeros_like(m.polar)
        it, converged, inliers, failed = _refine_level_kernel(
            m.points, m.normals, polar, m.count, model.centre, model.view_dirs, model.distance, T, T_cb,
            K, _slots([g[0] for g in grads]), _slots([g[1] for g in grads]), picked, *search, float(params.tukey_c),
            float(params.min_scale_px), float(params.damping), int(params.min_points), int(params.max_iter),
            scale * float(params.tol_rad), scale * float(params.tol_rel), math.radians(params.max_step_deg),
            float(start))
        iterations += it
        if failed:
            return RefineResult(T, False, iterations, inliers)
    return RefineResult(T, bool(converged), iterations, int(inliers))


# --- verification ---------------------------------------------------------------------------------

def _projected_contour(model, view, T_base_obj, interior=False):
    """Level-0 pixels and unit normals of the nearest view's outline points inside the image
    (:meth:`ContourModel.outline`: verification and the twin tests count the silhouette, whose
    edges show against any background under any light; the interior edges a model adds for
    refinement show where the lighting makes their faces differ, and the verification thresholds
    were set on outlines); with `interior`, of its interior (polar) points instead.

    Kept on the view per model and pose (screening, verification and the choice within a place
    project the same poses again); the arrays returned are shared: read them, never write."""
    cache = view.__dict__.setdefault("_projected", {})
    key = (id(model), interior if interior == "all" else bool(interior), np.asarray(T_base_obj, float).tobytes(),
           np.asarray(view.T_cam_base, float).tobytes())
    hit = cache.get(key)
    if hit is not None and hit[0] is model:
        return hit[1]
    seen = cache.get(key[:1] + key[2:])  # the nearest view, found for the outline or interior already
    if seen is not None and seen[0] is model:
        i = seen[1]
    else:
        T_cam_obj = view.T_cam_base @ T_base_obj
        i = model.nearest(T_cam_obj[:3, :3], T_cam_obj[:3, 3])
    out = _project_contour(model, view, T_base_obj, interior, i)
    if len(cache) >= 256:  # a view kept for long (many poses): bounded
        cache.clear()
    cache[key] = (model, out)
    cache[key[:1] + key[2:]] = (model, i)
    return out


def _project_contour(model, view, T_base_obj, interior=False, index=None):
    """:func:`_projected_contour`, computed (`interior` "all": the interior points of every view
    along the nearest one's viewing direction, :meth:`ContourModel.siblings`; `index`: the
    nearest view, found before)."""
    T_cam_obj = view.T_cam_base @ T_base_obj
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    i = model.nearest(R, t) if index is None else index  # the outline's views are the model's
    if interior == "all":
        P = np.concatenate([model.view(j)[0][model.polarity(j)] for j in model.siblings(i)])
        Q = np.concatenate([model.view(j)[1][model.polarity(j)] for j in model.siblings(i)])
    elif interior:
        P, Q = model.view(i)
        P, Q = P[model.polarity(i)], Q[model.polarity(i)]
    else:
        P, Q = model.outline().view(i)
    cam = view.camera
    # the rotations by numpy (BLAS: its sums are the reference's), the pixels by the kernel
    return _pixels(P @ R.T + t, Q @ R.T, float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy),
                   int(cam.width), int(cam.height))


@njit(cache=True, nogil=True)
def _pixels(pc, nc, fx, fy, cx, cy, width, height):
    """Camera-frame points `pc` and normals `nc` ``(P, 3)`` -> ``(u, v, nu, nv)`` of those in front
    of the camera and inside the image (unit image normals), the same floats as the numpy
    expressions ``u = fx * X / Z + cx``, ``du = fx * (n_x Z - X n_z) / Z ** 2``, ``nn =
    max(hypot(du, dv), 1e-12)``, ``du / nn`` (element by element, in that order)."""
    n = pc.shape[0]
    u, v, nu, nv = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    m = 0
    for k in range(n):
        X, Y, z = pc[k, 0], pc[k, 1], pc[k, 2]
        if not z > 0:
            continue
        uk = fx * X / z + cx
        vk = fy * Y / z + cy
        if not (uk >= 0 and vk >= 0 and uk <= width - 1 and vk <= height - 1):
            continue
        du = fx * (nc[k, 0] * z - X * nc[k, 2]) / (z * z)
        dv = fy * (nc[k, 1] * z - Y * nc[k, 2]) / (z * z)
        nn = math.hypot(du, dv)
        nn = 1e-12 if nn < 1e-12 else nn  # (np.maximum: NaN stays NaN)
        u[m], v[m], nu[m], nv[m] = uk, vk, du / nn, dv / nn
        m += 1
    return u[:m], v[:m], nu[:m], nv[:m]


def _confirming_edges(view, params):
    """The orientation map verification confirms against (see :class:`RefineParams`)."""
    if params.thin_edges:
        return view.grads.edge_orientations(params.min_magnitude)
    return view.grads.near_orientations()


# The local chance model's 8 shift directions (multiples of 45 degrees).
_SHIFT_COS = np.cos(np.arange(8) * np.pi / 4)
_SHIFT_SIN = np.sin(np.arange(8) * np.pi / 4)


def _local_placements(cu, cv, params, own=False):
    """The local chance model's placements of a contour whose mean is (cu, cv): that mean shifted
    by ``perturb_px`` in 8 directions, then turned by ``+-perturb_deg`` about it in place;
    ``(theta, ou, ov)``, (10,) each; with `own`, (11,): the contour's own placement first (no
    shift, no turn)."""
    k = int(own)
    ou, ov, th = np.empty(10 + k), np.empty(10 + k), np.zeros(10 + k)
    ou[:k], ov[:k] = cu, cv
    ou[k:k + 8] = cu + params.perturb_px * _SHIFT_COS
    ov[k:k + 8] = cv + params.perturb_px * _SHIFT_SIN
    ou[k + 8:], ov[k + 8:] = cu, cv
    th[k + 8:] = _local_turns(params.perturb_deg)
    return th, ou, ov


@lru_cache(maxsize=8)
def _local_turns(perturb_deg):
    """``radians([-perturb_deg, perturb_deg])``, made once per value (read-only)."""
    out = np.radians([-perturb_deg, perturb_deg])
    out.flags.writeable = False
    return out


def _local_share(near, u, v, nu, nv, params, centre=None):
    """Chance nearby: the mean share of the contour shifted by ``perturb_px`` in 8 directions and
    turned by ``+-perturb_deg`` about its mean (`centre`: ``(u.mean(), v.mean())`` computed
    already)."""
    th, ou, ov = _local_placements(*((u.mean(), v.mean()) if centre is None else centre), params)
    return float(_placement_shares(near, u, v, nu, nv, th, ou, ov, ou, ov).mean())


def _interior_evidence(model, view, T_base_obj, cu, cv, params):
    """The pose's interior (polar) points inside the image, ``(n, confirmed, local, confirmed_free,
    local_free)``: how many; the share confirmed with their polarity (the better of the image's two
    signs; of either polarity with ``params.polarity`` False) and the mean of that share over the
    local chance model's placements (:func:`_local_placements` of the whole pose, turned about the
    outline's mean (cu, cv)); the same two of either polarity.  NaN shares where fewer than
    ``min_interior_points`` are inside."""
    ui, vi, nui, nvi = _projected_contour(model, view, T_base_obj, interior=True)
    if len(ui) < max(params.min_interior_points, 1):
        return (len(ui),) + (float("nan"),) * 4
    th, ou, ov = _local_placements(cu, cv, params, own=True)
    signed = view.grads.signed_edge_orientations(params.min_magnitude)
    free, polar = _interior_shares(signed, ui, vi, nui, nvi, cu, cv, th, ou, ov)
    if not params.polarity:
        polar = free
    return len(ui), float(polar[0]), float(polar[1:].mean()), float(free[0]), float(free[1:].mean())


@lru_cache(maxsize=8)
def _placement_draws(m):
    """The far chance model's `m` in-plane turns and place fractions, ``(theta, fu, fv)``: the
    draws of ``np.random.default_rng(0)`` (the same placements every call), made once per `m`
    (read-only arrays)."""
    rng = np.random.default_rng(0)
    out = (rng.uniform(0, 2 * np.pi, m), rng.random(m), rng.random(m))
    for a in out:
        a.flags.writeable = False
    return out


def confirmed_share(model, view, T_base_obj, params=RefineParams(), lift=False):
    """Share of a pose's projected contour points (inside the image) the image confirms, as
    :func:`verify` counts them, without its chance models; 0 where no point is inside.  With
    `lift`, that share's lift over verification's local chance model instead
    (:func:`lift_over_chance`, as :attr:`Verification.lift`: -inf where no point is inside)."""
    u, v, nu, nv = _projected_contour(model, view, T_base_obj)
    if len(u) == 0:
        return -math.inf if lift else 0.0
    hits = np.empty(len(u), np.bool_)
    near = _confirming_edges(view, params)
    cu, cv = float(u.mean()), float(v.mean())
    share = float(_contour_hits(near, u, v, nu, nv, 1.0, 0.0, cu, cv, hits))
    return lift_over_chance(share, _local_share(near, u, v, nu, nv, params, (cu, cv))) if lift else share


def projected_box(model, view, T_base_obj):
    """``[x, y, w, h]`` (level-0 pixels) of the pose's projected contour points inside the image
    (zeros where none is)."""
    u, v, _, _ = _projected_contour(model, view, T_base_obj)
    if len(u) == 0:
        return np.zeros(4)
    return np.array([u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1])


# Directions of the boundaries between the pairs of bins a contour normal accepts (11.25 + 22.5 k
# degrees, k = 0..7), for the quick pair choice of `_bin_pair`.
_PAIR_COS = np.cos(np.radians(11.25 + 22.5 * np.arange(8)))
_PAIR_SIN = np.sin(np.radians(11.25 + 22.5 * np.arange(8)))


@njit(cache=True, inline="always")
def _bin_pair(ny, nx, pair_cos, pair_sin):
    """``floor(a / 22.5 - 0.5)`` with ``a = degrees(atan2(ny, nx)) % 180``: the lower of the two
    bins whose centres lie within 22.5 degrees of the direction (-1..7).

    Counted by cross products with the boundaries (polarity folded into the upper half-plane), the
    same integer as the angle gives; a direction within 1e-9 (of its length, about 6e-8 degrees)
    of a boundary, where rounding could tell the two apart, takes the angle itself."""
    fx, fy = nx, ny
    if fy < 0 or (fy == 0 and fx < 0):
        fx, fy = -fx, -fy
    tol = 1e-9 * (abs(fx) + abs(fy))
    # The count of boundaries below the direction, by bisection: the cross products' signs are
    # monotone in the boundary (all of them lie in (0, 180) degrees), and the two boundaries
    # about the direction, the only ones it can lie within `tol` of, are always among those tried.
    lo, hi = 0, 8
    near = False
    while lo < hi:
        mid = (lo + hi) // 2
        cr = pair_cos[mid] * fy - pair_sin[mid] * fx
        near |= abs(cr) <= tol
        if cr > 0:
            lo = mid + 1
        else:
            hi = mid
    return int(math.floor((math.degrees(math.atan2(ny, nx)) % 180.0) / 22.5 - 0.5)) if near else lo - 1


@njit(cache=True, nogil=True)
def _contour_hits(near, u, v, nu, nv, cos_t, sin_t, ou, ov, out):
    """Per contour point (in `out`): confirmed, with the contour turned by (cos_t, sin_t) about its
    mean and its mean moved to (ou, ov) (cos 1, sin 0 and the mean itself: the contour as it is).
    Returns the share confirmed."""
    h, w = near.shape
    n = len(u)
    cu, cv = u.mean(), v.mean()
    hits = 0
    for k in range(n):
        x = min(max(int(round(cos_t * (u[k] - cu) - sin_t * (v[k] - cv) + ou)), 0), w - 1)
        y = min(max(int(round(sin_t * (u[k] - cu) + cos_t * (v[k] - cv) + ov)), 0), h - 1)
        # the two bins whose centres lie within 22.5 degrees of the turned normal
        lo = _bin_pair(sin_t * nu[k] + cos_t * nv[k], cos_t * nu[k] - sin_t * nv[k], _PAIR_COS, _PAIR_SIN)
        out[k] = (near[y, x] & ((1 << (lo % 8)) | (1 << ((lo + 1) % 8)))) != 0
        hits += out[k]
    return hits / n


@njit(cache=True, nogil=True)
def _placement_shares(near, u, v, nu, nv, theta, ou, ov, fu, fv):
    """Shares confirmed with the contour turned by each `theta` about its mean and its mean moved
    to (`ou`, `ov`), or where `ou` is NaN, to the fractions (`fu`, `fv`) of the range of places
    at which it fits in the image.

    :func:`_contour_hits` per placement, its mean and each point's offset from it computed once
    and each turned point once (for the range and the hits): the same floats."""
    h, w = near.shape
    n = len(u)
    cu, cv = u.mean(), v.mean()
    du, dv, ru, rv = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for k in range(n):
        du[k], dv[k] = u[k] - cu, v[k] - cv
    out = np.empty(len(theta))
    for i in range(len(theta)):
        c, s = math.cos(theta[i]), math.sin(theta[i])
        for k in range(n):
            ru[k] = c * du[k] - s * dv[k]
            rv[k] = s * du[k] + c * dv[k]
        x, y = ou[i], ov[i]
        if math.isnan(x):
            lo_u, hi_u, lo_v, hi_v = 1e300, -1e300, 1e300, -1e300
            for k in range(n):
                lo_u, hi_u, lo_v, hi_v = min(lo_u, ru[k]), max(hi_u, ru[k]), min(lo_v, rv[k]), max(hi_v, rv[k])
            x = -lo_u + fu[i] * max(w - 1 - hi_u + lo_u, 0.0)
            y = -lo_v + fv[i] * max(h - 1 - hi_v + lo_v, 0.0)
        hits = 0
        for k in range(n):
            xi = min(max(int(round(ru[k] + x)), 0), w - 1)
            yi = min(max(int(round(rv[k] + y)), 0), h - 1)
            lo = _bin_pair(s * nu[k] + c * nv[k], c * nu[k] - s * nv[k], _PAIR_COS, _PAIR_SIN)
            hits += (near[yi, xi] & ((1 << (lo % 8)) | (1 << ((lo + 1) % 8)))) != 0
        out[i] = hits / n
    return out


@njit(cache=True, nogil=True)
def _polar_hits(signed, u, v, nu, nv, sign, cos_t, sin_t, cu, cv, ou, ov, out):
    """Per interior point (in `out`): confirmed by a thin edge of its polarity, ``sign`` (+-1)
    times its normal's direction within the two nearest of the 16 signed bins
    (:meth:`GradientPyramid.signed_edge_orientations`; `sign` 0: either polarity, as
    :func:`_contour_hits` confirms), the points turned by (cos_t, sin_t) about (cu, cv) and that
    centre moved to (ou, ov).  Returns the share confirmed."""
    h, w = signed.shape
    hits = 0
    for k in range(len(u)):
        x = min(max(int(round(cos_t * (u[k] - cu) - sin_t * (v[k] - cv) + ou)), 0), w - 1)
        y = min(max(int(round(sin_t * (u[k] - cu) + cos_t * (v[k] - cv) + ov)), 0), h - 1)
        ny, nx = sin_t * nu[k] + cos_t * nv[k], cos_t * nu[k] - sin_t * nv[k]
        lo = _bin_pair(ny, nx, _PAIR_COS, _PAIR_SIN)  # of the folded direction
        fx, fy = sign * nx, sign * ny
        if fy < 0 or (fy == 0 and fx < 0):  # the signed direction lies in the lower half-plane
            lo += 8
        bits = (1 << (lo % 16)) | (1 << ((lo + 1) % 16))
        if sign == 0:
            bits |= (1 << ((lo + 8) % 16)) | (1 << ((lo + 9) % 16))
        out[k] = (signed[y, x] & bits) != 0
        hits += out[k]
    return hits / max(len(u), 1)


@njit(cache=True, nogil=True)
def _interior_shares(signed, u, v, nu, nv, cu, cv, theta, ou, ov):
    """Per placement (the points turned by `theta` about (cu, cv), that centre moved to (ou, ov)):
    the share of the interior points confirmed in either polarity, and with their polarity, the
    better of the two signs (the image's lighting decides the sign, :func:`_correspond_kernel`; each
    placement gets its best, so that chance gets the same choice as the pose); ``(free, polar)``.

    :func:`_polar_hits` with `sign` 0, then the larger of its shares with `sign` +1 and -1, in one
    pass: each point's place and bin pair are computed once for the three."""
    h, w = signed.shape
    n = len(u)
    free = np.empty(len(theta))
    polar = np.empty(len(theta))
    for i in range(len(theta)):
        c, s = math.cos(theta[i]), math.sin(theta[i])
        h0 = hp = hm = 0
        for k in range(n):
            x = min(max(int(round(c * (u[k] - cu) - s * (v[k] - cv) + ou[i])), 0), w - 1)
            y = min(max(int(round(s * (u[k] - cu) + c * (v[k] - cv) + ov[i])), 0), h - 1)
            ny, nx = s * nu[k] + c * nv[k], c * nu[k] - s * nv[k]
            lo = _bin_pair(ny, nx, _PAIR_COS, _PAIR_SIN)  # of the folded direction
            # the signed direction of +n lies in the lower half-plane: its bins are lo + 8, lo + 9
            # (those of -n lo, lo + 1); of either polarity, all four
            low = ny < 0 or (ny == 0 and nx < 0)
            fm, fp = -nx, -ny
            low_m = fp < 0 or (fp == 0 and fm < 0)
            b = signed[y, x]
            lp = lo + 8 if low else lo
            lm = lo + 8 if low_m else lo
            pair_p = (1 << (lp % 16)) | (1 << ((lp + 1) % 16))
            pair_m = (1 << (lm % 16)) | (1 << ((lm + 1) % 16))
            either = (1 << (lo % 16)) | (1 << ((lo + 1) % 16)) | (1 << ((lo + 8) % 16)) | (1 << ((lo + 9) % 16))
            h0 += (b & either) != 0
            hp += (b & pair_p) != 0
            hm += (b & pair_m) != 0
        free[i] = h0 / max(n, 1)
        polar[i] = max(hp / max(n, 1), hm / max(n, 1))
    return free, polar


def _sector_shares(u, v, hits, sectors, min_points=3, centre=None):
    """Confirmed share per angular sector about the contour's mean (`centre`: ``(u.mean(),
    v.mean())`` computed already; sectors with at least `min_points` points), ``(S,)``."""
    cu, cv = (u.mean(), v.mean()) if centre is None else centre
    a = np.arctan2(v - cv, u - cu)
    s = np.minimum(((a + np.pi) / (2 * np.pi) * sectors).astype(np.int64), sectors - 1)
    n = np.bincount(s, minlength=sectors)
    k = np.bincount(s, weights=hits, minlength=sectors)
    ok = n >= min_points
    return k[ok] / n[ok]


def verify(model, view, T_base_obj, params=RefineParams()):
    """Score a pose by the share of its projected contour the image confirms, against chance.

    A contour point is confirmed when the image has a thin edge (``params.thin_edges``; else the
    matcher's quantised orientations, :func:`tmpl.features.quantize`) within one pixel of it, in
    one of the two bins nearest to its projected normal's direction (so within about 34 degrees).
    The far chance model places the same projected contour at ``params.verify_placements`` random
    places and in-plane rotations of the same image (seeded: the same placements every call); the
    local one shifts and turns it a little (see the module notes).  A pose passes with at least
    ``min_confirmed`` confirmed, ``min_significance`` standard deviations above the far chance,
    ``min_margin`` above the local chance, a lift of ``min_lift`` over it and ``min_coverage`` of
    the sectors confirmed.

    Parameters
    ----------
    model : ContourModel
    view : CameraView
    T_base_obj : ndarray, shape (4, 4)
        ``T_cam_obj`` when the camera is the base frame.
    params : RefineParams

    Returns
    -------
    Verification
    """
    u, v, nu, nv = _projected_contour(model, view, T_base_obj)
    if len(u) < params.min_points:
        return Verification(0.0, float("nan"), float("nan"), len(u), False)
    near = _confirming_edges(view, params)
    hits = np.empty(len(u), np.bool_)
    cu, cv = float(u.mean()), float(v.mean())
    confirmed = _contour_hits(near, u, v, nu, nv, 1.0, 0.0, cu, cv, hits)
    # Chance far away: random places and in-plane turns of the image (seeded).
    m = params.verify_placements
    nan = np.full(m, np.nan)
    theta, fu, fv = _placement_draws(m)
    shares = _placement_shares(near, u, v, nu, nv, theta, nan, nan, fu, fv)
    chance = float(shares.mean())
    floor = math.sqrt(max(chance * (1 - chance), 1e-4) / len(u))  # never below a binomial spread
    z = (confirmed - chance) / max(float(shares.std(ddof=1)), floor)
    local = _local_share(near, u, v, nu, nv, params, (cu, cv))
    sector = _sector_shares(u, v, hits.astype(float), params.verify_sectors, centre=(cu, cv))
    coverage = float(np.mean(sector >= 0.5)) if len(sector) else 0.0
    lift = lift_over_chance(confirmed, local)
    rest_ok = (confirmed >= params.min_confirmed and z >= params.min_significance and coverage >= params.min_coverage
               and confirmed - local >= params.min_margin)
    ok = rest_ok and lift >= params.min_lift
    if params.min_interior_lift > 0:
        n_in, c_in, l_in, c_free, l_free = _interior_evidence(model, view, T_base_obj, cu, cv, params)
    else:  # the interior check is off (outline only: tmpl track, tmpl detect --dataset): not measured
        n_in, c_in, l_in, c_free, l_free = 0, *(float("nan"),) * 4
    lift_in = lift_over_chance(c_in, l_in) if math.isfinite(c_in) else float("nan")
    lift_free = lift_over_chance(c_free, l_free) if math.isfinite(c_free) else float("nan")
    outline_ok = ok
    if params.min_interior_lift > 0 and math.isfinite(lift_in) and lift_in < params.min_interior_lift \
            and not lift_free >= params.min_interior_free_lift:
        ok = False
    elif (params.min_interior_lift > 0 and n_in >= params.strong_interior_points
          and lift_in >= params.strong_interior_lift and lift >= params.strong_min_lift):
        ok = rest_ok  # the interior's strong evidence lowers the outline's lift bar
    return Verification(confirmed, chance, float(z), len(u), bool(ok), coverage, float(np.mean(sector)), local, lift,
                        n_in, c_in, l_in, lift_in, lift_free, bool(outline_ok))


def distinctive_shares(model, view, T_a, T_b, params=RefineParams(), radius_px=2.0, min_distinct=5,
                       interior=False):
    """Which of two poses the image prefers where their projected contours differ.

    Two poses can project nearly the same contour (a part turned by 180 degrees about an axis of
    its outline's symmetry, whose details differ): both then verify alike.  Here only the points
    that tell them apart count: a contour point of one pose is *distinctive* when no point of the
    other lies within `radius_px` pixels with a normal within ``max_angle_deg``; each pose
    scores the share of its distinctive points the image confirms (as :func:`verify` confirms).

    Parameters
    ----------
    model : ContourModel
    view : CameraView
    T_a, T_b : ndarray, shape (4, 4)
        ``T_base_obj`` of the two poses.
    params : RefineParams
    radius_px : float
        Level-0 pixels (verification confirms within one).
    min_distinct : int
        Fewer distinctive points than this on either side: no preference (NaN shares).
    interior : bool
        Count the interior (polar) points too, each pose's with their polarity (its better sign,
        as :func:`verify` counts them; the outline alone before), those of every view along the
        nearest one's viewing direction (:meth:`ContourModel.siblings`: the other distances'
        samplings of the same creases; a near-symmetric turn differs in details that one view's
        64 interior points hardly sample).  On the half-turn pairs of T-LESS obj 05 that verify
        alike (both refined from the truth, seeds 0-2 of ``scripts/bench_detect.py``'s scenes,
        55 pairs) the true pose won 49 with the siblings' points, 43 with the nearest view's alone
        (3 undecided).

    Returns
    -------
    share_a, share_b : float
        NaN where undecided.
    """
    ua, va, nua, nva = _projected_contour(model, view, T_a)
    ub, vb, nub, nvb = _projected_contour(model, view, T_b)
    na, nb = len(ua), len(ub)  # the outline's points; the interior ones follow
    if interior:
        ua, va, nua, nva = (np.r_[x, y] for x, y in zip((ua, va, nua, nva),
                                                         _projected_contour(model, view, T_a, interior="all")))
        ub, vb, nub, nvb = (np.r_[x, y] for x, y in zip((ub, vb, nub, nvb),
                                                         _projected_contour(model, view, T_b, interior="all")))
    if min(na, nb) == 0:
        return float("nan"), float("nan")
    only_a, only_b = np.empty(len(ua), np.bool_), np.empty(len(ub), np.bool_)
    _distinct_points(ua, va, nua, nva, ub, vb, nub, nvb, float(radius_px ** 2),
                     math.cos(math.radians(params.max_angle_deg)), only_a, only_b)
    if min(only_a.sum(), only_b.sum()) < min_distinct:
        return float("nan"), float("nan")
    near = _confirming_edges(view, params)
    signed = view.grads.signed_edge_orientations(params.min_magnitude) if interior else None
    out = []
    for u, v, nu, nv, only, n in ((ua, va, nua, nva, only_a, na), (ub, vb, nub, nvb, only_b, nb)):
        hits = np.empty(len(u), np.bool_)
        _contour_hits(near, u[:n], v[:n], nu[:n], nv[:n], 1.0, 0.0, float(u[:n].mean()), float(v[:n].mean()), hits[:n])
        if len(u) > n:  # the interior points with their polarity, the pose's better sign
            cu = cv = 0.0  # no turn, no shift
            best = -1.0
            for sign in ((1.0, -1.0) if params.polarity else (0.0,)):
                h = np.empty(len(u) - n, np.bool_)
                share = _polar_hits(signed, u[n:], v[n:], nu[n:], nv[n:], sign, 1.0, 0.0, cu, cv, cu, cv, h)
                if share > best:
                    best, hits[n:] = share, h
        out.append(float(hits[only].mean()))
    return out[0], out[1]


@njit(cache=True, nogil=True)
def _distinct_points(ua, va, nua, nva, ub, vb, nub, nvb, r2, cos_min, only_a, only_b):
    """Into `only_a`, `only_b`: the points of each contour with no point of the other within
    ``sqrt(r2)`` pixels whose normal is within the angle of `cos_min` (either sign): the numpy
    definition ``same = (d2 <= r2) & (|n_a . n_b| >= cos_min)`` over every pair, ``~same.any``
    along each axis, with ``d2 = (u_a - u_b) ** 2 + (v_a - v_b) ** 2``, without the pair matrices."""
    only_a[:] = True
    only_b[:] = True
    for i in range(len(ua)):
        for j in range(len(ub)):
            if (ua[i] - ub[j]) ** 2 + (va[i] - vb[j]) ** 2 <= r2 and \
                    abs(nua[i] * nub[j] + nva[i] * nvb[j]) >= cos_min:
                only_a[i] = False
                only_b[j] = False


def pose_covariance(model, views, T_base_obj, params=RefineParams(), level=0):
    """The Gauss-Newton covariance of a refined pose, from the moving-edge residuals of every view.

    At `T_base_obj` each view's residuals and Jacobian (:func:`contour_residuals`) are weighted as
    the refiner weighs them (Tukey's biweight, ``tukey_c`` robust standard deviations, the scale
    from the MAD of all residuals, at least ``min_scale_px``); the covariance of the increment
    ``xi = (omega, v)`` (:func:`apply_increment`) is ``s^2 (J^T W J)^-1`` with ``s^2 = sum w e^2 /
    (sum w - 6)`` (level pixels squared).  It treats the residuals as independent, which they are
    not (neighbouring points share an edge, and the model's sampling errs alike at every step):
    a consumer inflates it.

    Parameters
    ----------
    model : ContourModel
    views : sequence of CameraView
    T_base_obj : ndarray, shape (4, 4)
    params : RefineParams
    level : int
        Pyramid level of the residuals.

    Returns
    -------
    C : ndarray, shape (6, 6) or None
        Rows and columns ``(omega (rad, base frame), v (m))``: the rotation about the part's
        centre and the centre's translation; None with fewer than ``min_points`` inliers or a
        singular information matrix.
    n_inliers : int
    """
    es, Js = [], []
    for v in views:
        e, J = contour_residuals(model, v, T_base_obj, level, params)
        es.append(e)
        Js.append(J)
    e, J = np.concatenate(es), np.concatenate(Js)
    if len(e) < params.min_points:
        return None, int(len(e))
    scale = max(1.4826 * float(np.median(np.abs(e - np.median(e)))), params.min_scale_px)
    r = e / (params.tukey_c * scale)
    w = np.where(np.abs(r) < 1.0, (1.0 - r * r) ** 2, 0.0)
    n = int(np.count_nonzero(w))
    if n < max(params.min_points, 7):
        return None, n
    H = (J * w[:, None]).T @ J
    s2 = max(float(np.sum(w * e * e) / (np.sum(w) - 6.0)), params.min_scale_px ** 2)
    try:
        C = s2 * np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None, n
    if not np.all(np.isfinite(C)) or np.linalg.eigvalsh(0.5 * (C + C.T))[0] <= 0:
        return None, n
    return 0.5 * (C + C.T), n
