"""Detect trained parts in an image: LINE-2D matching, NMS, coarse 6D poses.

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
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .features import FeatureParams
from .images import as_rgb
from .match import (MAX_SIMILARITY, ImagePyramid, MatchParams, best_per_position, coarse_scores,
                    prepare_level, refine)
from .pose import coarse_pose
from .templates import TemplateDB, load_db

__all__ = ["DetectParams", "Detection", "Detector", "detect", "significance", "as_rgb", "nms", "box_iou"]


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
    """

    threshold: float = 70.0
    coarse_margin: float = 5.0
    top_k: int = 10
    nms_iou: float = 0.5
    rank: str = "significance"
    evidence_cell_px: int | None = None
    match: MatchParams = field(default_factory=MatchParams)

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

    def to_dict(self):
        """The detection record of the detection JSON (format 3: format 1 plus ``significance`` and
        ``intrinsics``, see :mod:`tmpl.formats`)."""
        z = float(self.significance)
        d = {"object": self.object, "template_id": int(self.template_id), "score": round(float(self.score), 2),
             "significance": round(z, 2) if np.isfinite(z) else None,
             "bbox": [round(float(v), 1) for v in self.bbox],
             "R_cam_obj": np.asarray(self.R_cam_obj).tolist(), "t_cam_obj": np.asarray(self.t_cam_obj).tolist()}
        if self.intrinsics is not None:
            d["intrinsics"] = self.intrinsics.to_dict()
        return d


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
            t, score, x, y = self._match_part(part, pyramids[key], thr)
            z = significance(score, part.hist[t], part.n_eff[t], pyramids[key].background)
            found.append((np.full(len(t), i), t, score, z, x, y))
        part_i, t, score, z, x, y = (np.concatenate(a) for a in zip(*found))
        size = np.zeros((len(t), 2))
        for i, part in enumerate(self.parts):
            size[part_i == i] = part.db.bbox[t[part_i == i], 2:]
        boxes = np.column_stack([x, y, size])
        keep = nms(boxes, z if self.params.rank == "significance" else score, self.params.nms_iou, k)
        return [self._detection(self.parts[part_i[j]], int(t[j]), float(score[j]), float(z[j]), float(x[j]),
                                float(y[j]), camera or self.parts[part_i[j]].db.camera) for j in keep]

    def _match_part(self, part, pyr, thr):
        """Candidates of one part scoring >= `thr`: (template, score, bbox corner x, corner y)."""
        mp = self.params.match
        top = len(part.levels) - 1
        t, ax, ay, sums = self._coarse_candidates(part, pyr, max(0.0, thr - self.params.coarse_margin))
        if len(t) == 0:
            return t, np.zeros(0), np.zeros(0), np.zeros(0)
        # Anchors at the coarsest level: the true anchor lies in [a, a + T) (forward spreading).
        # lo_x, lo_y track "anchor estimate - 1" so that each window starts one pixel early.
        span = mp.T_at(top)
        lo_x = ax + (span - 1) / 2.0 - 1.0
        lo_y = ay + (span - 1) / 2.0 - 1.0
        if top > 0:
            lo_x, lo_y = ax.astype(float), ay.astype(float)
        for level in range(top - 1, -1, -1):
            s_up, s_lo = part.levels[level + 1].shift[t], part.levels[level].shift[t]
            # Anchor range at this level from the bbox corner at the level above (x2, +1 rounding).
            x0 = np.floor(2 * (lo_x - s_up[:, 0]) + s_lo[:, 0]).astype(np.int64) - 1
            y0 = np.floor(2 * (lo_y - s_up[:, 1]) + s_lo[:, 1]).astype(np.int64) - 1
            win = int(2 * span + 3)
            sums, bx, by = refine(pyr, level, part.levels[level], t, x0, y0, win)
            T = mp.T_at(level)
            # Spreading over [x, x + T) makes a plateau ending at the true anchor: correct the mean.
            lo_x, lo_y = bx + (T - 1) / 2.0 - 1.0, by + (T - 1) / 2.0 - 1.0
            span = 2
            keep = sums >= 0
            t, lo_x, lo_y, sums = t[keep], lo_x[keep], lo_y[keep], sums[keep]
        score = 100.0 * sums / (MAX_SIMILARITY * part.n[0][t])
        ok = score >= thr
        t, score = t[ok], score[ok]
        cx = lo_x[ok] + 1.0 - part.levels[0].shift[t, 0]
        cy = lo_y[ok] + 1.0 - part.levels[0].shift[t, 1]
        return t, score, cx, cy

    def _coarse_candidates(self, part, pyr, thr):
        """(template, anchor x, anchor y, summed similarity) at the coarsest level scoring >= `thr`."""
        mp = self.params.match
        top = len(part.levels) - 1
        T = mp.T_at(top)
        sums = coarse_scores(pyr, part.levels[top])
        t, gy, gx, score = best_per_position(sums, part.n[top], thr, mp.candidates_per_position)
        if len(t) > mp.max_candidates:
            sel = np.argsort(-score, kind="stable")[: mp.max_candidates]
            t, gy, gx = t[sel], gy[sel], gx[sel]
        return t, gx * T, gy * T, sums[t, gy, gx].astype(np.int32)

    @staticmethod
    def _detection(part, ti, score, z, corner_x, corner_y, camera):
        db = part.db
        u = corner_x + part.offset_px[ti, 0]
        v = corner_y + part.offset_px[ti, 1]
        R, tvec = coarse_pose(db.R_cam_obj[ti], db.model_centre, db.distance_m[ti], u, v, camera, db.camera)
        bbox = np.array([corner_x, corner_y, db.bbox[ti, 2], db.bbox[ti, 3]], float)
        return Detection(db.name, ti, score, bbox, R, tvec, np.array([u, v]), z, camera)


def box_iou(a, b):
    """Intersection over union of two ``[x, y, w, h]`` boxes."""
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[0] + a[2], b[0] + b[2]), min(a[1] + a[3], b[1] + b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    return inter / (a[2] * a[3] + b[2] * b[3] - inter + 1e-12)


def nms(boxes, scores, iou, limit):
    """Greedy non-maximum suppression.

    Parameters
    ----------
    boxes : ndarray, shape (N, 4)
        ``[x, y, w, h]``.
    scores : ndarray, shape (N,)
    iou : float
        Boxes overlapping a kept, better box by more than this are dropped.
    limit : int
        Stop after this many kept boxes.

    Returns
    -------
    keep : list of int
        Indices into `boxes`, best first.
    """
    order = np.argsort(-scores, kind="stable")
    x0, y0 = boxes[:, 0], boxes[:, 1]
    x1, y1 = x0 + boxes[:, 2], y0 + boxes[:, 3]
    area = boxes[:, 2] * boxes[:, 3]
    keep = []
    alive = np.ones(len(boxes), bool)
    for i in order:
        if not alive[i]:
            continue
        keep.append(int(i))
        if len(keep) >= limit:
            break
        iw = np.clip(np.minimum(x1, x1[i]) - np.maximum(x0, x0[i]), 0, None)
        ih = np.clip(np.minimum(y1, y1[i]) - np.maximum(y0, y0[i]), 0, None)
        inter = iw * ih
        alive &= inter / (area + area[i] - inter + 1e-12) <= iou
    return keep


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
