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
``refine_top`` finds after NMS are refined against the image's edges and verified
(:mod:`tmpl.refine`); those that fail verification are dropped and the rest ranked by their
verification significance.  A Detection keeps its coarse pose in ``R_cam_obj``/``t_cam_obj`` (their
meaning since detection JSON format 1) and carries the refined one beside it; :attr:`Detection.pose`
is the best available, the one consumers use.  Parts whose database predates contour models
(format 1) are not refined: their finds keep the coarse pose, after the verified ones.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .features import FeatureParams
from .frames import make_T
from .images import as_rgb
from .match import MAX_SIMILARITY, ImagePyramid, MatchParams, box_iou, nms, prepare_level, search
from .pose import coarse_pose
from .refine import CameraView, ContourModel, GradientPyramid, RefineParams, refine_pose, verify
from .templates import TemplateDB, load_db

__all__ = ["DetectParams", "Detection", "Detector", "detect", "significance", "as_rgb", "nms", "box_iou"]
# nms and box_iou live in tmpl.match (the search); re-exported here where they were first.


@dataclass(frozen=True)
class DetectParams:
    """Detection parameters.

    Attributes
    ----------
    threshold : float
        Minimum final score (0-100) of a detection.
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
        How many of the best finds after NMS are refined; the detections are the verified among
        them (at most `top_k`).
    refinement : tmpl.refine.RefineParams
    keep_unverified : bool
        Keep the refined finds that fail verification, after the verified ones (``verified``
        False), instead of dropping them.  Dropping removes clutter finds on synthetic scenes; on the
        LM-O frames (occlusion, dense texture) verification separates poorly and dropping lowered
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
    refine_top: int = 5
    refinement: RefineParams = field(default_factory=RefineParams)
    keep_unverified: bool = False

    def __post_init__(self):
        if self.rank not in ("significance", "score"):
            raise ValueError(f"rank: expected 'significance' or 'score', got {self.rank!r}")
        if not 0.0 <= self.threshold <= 100.0:  # also refuses NaN
            raise ValueError(f"threshold: expected 0..100, got {self.threshold!r}")
        if not (isinstance(self.top_k, int) and self.top_k >= 1):
            raise ValueError(f"top_k: expected an integer >= 1, got {self.top_k!r}")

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

    def detect(self, image, camera=None, threshold=None, top_k=None):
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

        Returns
        -------
        detections : list of Detection
            Best first (by significance, or by score with ``params.rank == "score"``), after
            non-maximum suppression across positions, templates and parts.
        """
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
            t, score, x, y = search(pyramids[key], part.levels, thr, self.params.coarse_margin, self.params.match)
            z = significance(score, part.hist[t], part.n_eff[t], pyramids[key].background)
            found.append((np.full(len(t), i), t, score, z, x, y))
        part_i, t, score, z, x, y = (np.concatenate(a) for a in zip(*found))
        size = np.zeros((len(t), 2))
        for i, part in enumerate(self.parts):
            size[part_i == i] = part.db.bbox[t[part_i == i], 2:]
        boxes = np.column_stack([x, y, size])
        limit = self.params.refine_top if self.params.refine else k
        keep = nms(boxes, z if self.params.rank == "significance" else score, self.params.nms_iou, limit)
        dets = [self._detection(self.parts[part_i[j]], int(t[j]), float(score[j]), float(z[j]), float(x[j]),
                                float(y[j]), camera or self.parts[part_i[j]].db.camera) for j in keep]
        if self.params.refine:
            dets = self._refine(dets, [self.parts[part_i[j]] for j in keep], pyramids, camera)
        return dets[:k]

    def _refine(self, dets, parts, pyramids, camera):
        """Refine and verify each detection; the verified ones by verification significance, then
        (with ``keep_unverified``) the failed ones likewise, then those of parts without contour
        models."""
        rp = self.params.refinement
        views = {}
        verified, failed, unrefined = [], [], []
        for d, part in zip(dets, parts):
            if part.contour is None:
                unrefined.append(d)
                continue
            key = (part.feature_params, len(part.levels))
            cam = camera or part.db.camera
            if (key, cam) not in views:
                views[key, cam] = CameraView(GradientPyramid.from_matcher(pyramids[key], part.feature_params), cam)
            view = views[key, cam]
            res = refine_pose(part.contour, [view], make_T(d.R_cam_obj, d.t_cam_obj), rp)
            ver = verify(part.contour, view, res.T_base_obj, rp)
            if not (ver.passed or self.params.keep_unverified):
                continue
            d.R_cam_obj_refined, d.t_cam_obj_refined = res.T_base_obj[:3, :3].copy(), res.T_base_obj[:3, 3].copy()
            d.verification, d.verification_significance = ver.confirmed, ver.significance
            d.verified = ver.passed
            (verified if ver.passed else failed).append(d)
        verified.sort(key=lambda d: -d.verification_significance)
        failed.sort(key=lambda d: -d.verification_significance)
        return verified + failed + unrefined

    @staticmethod
    def _detection(part, ti, score, z, corner_x, corner_y, camera):
        db = part.db
        u = corner_x + part.offset_px[ti, 0]
        v = corner_y + part.offset_px[ti, 1]
        R, tvec = coarse_pose(db.R_cam_obj[ti], db.model_centre, db.distance_m[ti], u, v, camera, db.camera)
        bbox = np.array([corner_x, corner_y, db.bbox[ti, 2], db.bbox[ti, 3]], float)
        return Detection(db.name, ti, score, bbox, R, tvec, np.array([u, v]), z, camera)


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
