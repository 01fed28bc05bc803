"""LINE-2D matching: spread orientations, response maps, linearized memories, coarse-to-fine search.

Hinterstoisser et al., PAMI 2012, Sec. 3-4.  For one image:

1. An image pyramid (``cv2.pyrDown``); at each level the quantised orientations
   (:func:`tmpl.features.quantized_orientations`) are spread over a T x T window (eq. 4).
2. Eight response maps per level: ``S_o(x) = max_{b in spread(x)} LUT[|o - b|]`` (eq. 5), the
   similarity of template orientation o with the best orientation near x, in 0..4.
3. At the coarsest level the response maps are linearized (T x T interleaved memories, Sec. 4.2) so
   that one template feature adds a contiguous run of memory to the score of every grid position
   (stride T): all templates at all positions in one numba kernel.
4. Candidates above the threshold are refined level by level in a small window at stride 1 on the
   (non-linearized) response maps of that level.

:func:`search` runs 3-4 for one part's templates; :func:`nms` then suppresses overlapping finds
across positions, templates and parts.

The score of a template at a position is ``100 * sum_f S_{o_f}(x + p_f) / (4 * n)``: 100 when every
feature finds its own orientation nearby.  :func:`similarity_bruteforce` evaluates that definition
directly, for tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from ._numba import njit, prange

from .features import FeatureParams, gradients, quantize, quantized_orientations, spread

__all__ = ["MatchParams", "LUT", "MAX_SIMILARITY", "ImagePyramid", "PreparedLevel", "prepare_level",
           "response_maps", "background_stats", "linearize", "coarse_scores", "best_per_position", "refine",
           "search", "coarse_candidates", "nms", "box_iou", "similarity_bruteforce"]

MAX_SIMILARITY = 4
# Similarity of a template orientation with an image orientation, by circular bin distance 0..4:
# the same bin scores 4, a neighbouring bin 1, others 0 (OpenCV's LINE uses the same).  Stricter
# than Hinterstoisser's |cos| so that clutter, which has every orientation somewhere nearby, does
# not score high; on planted scenes it beat (4, 2, 0, 0, 0) and (4, 3, 0, 0, 0).
_BY_DISTANCE = np.array([4, 1, 0, 0, 0], np.uint8)


def _build_lut():
    lut = np.zeros((8, 256), np.uint8)
    for o in range(8):
        for v in range(256):
            best = 0
            for b in range(8):
                if v & (1 << b):
                    d = abs(o - b)
                    best = max(best, _BY_DISTANCE[min(d, 8 - d)])
            lut[o, v] = best
    return lut


LUT = _build_lut()
"""``LUT[o, bits]``: similarity (0..4) of template orientation o with a spread orientation set."""


@dataclass(frozen=True)
class MatchParams:
    """Matching parameters.

    Attributes
    ----------
    T : tuple of int
        Spreading size per pyramid level (level 0 first); levels beyond the tuple use the last.
    candidates_per_position : int
        At the coarsest level, the best templates kept per grid position.
    max_candidates : int
        Candidates refined at finer levels (the best by coarse score).
    """

    T: tuple = (5, 8)
    candidates_per_position: int = 3
    max_candidates: int = 1000

    def T_at(self, level):
        return self.T[min(level, len(self.T) - 1)]


def response_maps(spread_bits):
    """The eight response maps of a spread orientation image.

    Parameters
    ----------
    spread_bits : ndarray, shape (H, W), uint8

    Returns
    -------
    maps : ndarray, shape (8, H, W), uint8
        ``maps[o, y, x] = LUT[o, spread_bits[y, x]]``.
    """
    out = np.empty((8,) + spread_bits.shape, np.uint8)
    for o in range(8):
        cv2.LUT(spread_bits, LUT[o], dst=out[o])
    return out


@njit(cache=True, boundscheck=False)
def _map_moments(maps, h, w, ystep, xstep):
    s1 = np.zeros(8)
    s2 = np.zeros(8)
    n = 0
    for y in range(0, h, ystep):
        for x in range(0, w, xstep):
            n += 1
            for o in range(8):
                v = maps[o, y, x]
                s1[o] += v
                s2[o] += v * v
    return s1, s2, n


def background_stats(maps, h, w, step=2):
    """Per orientation, the mean and variance of the response over the image.

    What one template feature of orientation o scores at a random place of this image: the null
    model against which a match's significance is measured (:func:`tmpl.detect.significance`).

    Parameters
    ----------
    maps : ndarray, shape (8, H, W), uint8
        Response maps (0..MAX_SIMILARITY).
    h, w : int
        The image part of the (padded) maps.
    step : int
        Sample every `step`-th row and column.

    Returns
    -------
    mean, var : ndarray, shape (8,)
        In similarity units (0..MAX_SIMILARITY).
    """
    return _moments_to_stats(*_map_moments(maps, h, w, step, step))


def _moments_to_stats(s1, s2, n):
    mean = s1 / max(n, 1)
    return mean, np.maximum(s2 / max(n, 1) - mean * mean, 0.0)


def linearize(maps, T):
    """Linearized memories of response maps (Hinterstoisser Sec. 4.2).

    Parameters
    ----------
    maps : ndarray, shape (8, H, W), uint8
        H and W multiples of T.
    T : int

    Returns
    -------
    lin : ndarray, shape (8, T, T, (H // T) * (W // T)), uint8
        ``lin[o, ry, rx, gy * (W // T) + gx] = maps[o, gy * T + ry, gx * T + rx]``.
    """
    n, h, w = maps.shape
    hs, ws = h // T, w // T
    return np.ascontiguousarray(
        maps.reshape(n, hs, T, ws, T).transpose(0, 2, 4, 1, 3).reshape(n, T, T, hs * ws))


class ImagePyramid:
    """Spread response maps of one image at every level, computed once and shared by all parts.

    Attributes
    ----------
    maps : list of ndarray, shape (8, H_l, W_l), uint8
        Made on first use at the finer levels, which keep them split by column parity
        (:meth:`column_halves`: what the window search reads).
    lin : list
        Linearized memories of the coarsest level (None at the others): views of `lin_padded`.
    lin_padded : ndarray, shape (8, T, T, L + 64), uint8
        The coarsest level's linearized memories with 64 zeros past each row (the coarse kernel
        adds whole vector blocks).
    shape : list of (h, w)
    padded_shape : list of (H, W)
        Each level's size padded to multiples of its T (the maps' size).
    background : (ndarray, ndarray), shape (8,) each
        Mean and variance of each response map at level 0 over the image (see `background_stats`).
    images : list of ndarray
        The image at each level (level 0 the input).
    grads : list of (gx, gy, magnitude)
        Each level's gradients (:func:`tmpl.features.gradients`), for pose refinement.
    bits : list of ndarray, shape (H_l, W_l), uint8
        Each level's quantised orientations before spreading.

    Parameters
    ----------
    image : ndarray, shape (H, W[, 3]), uint8
    levels : int
    feature_params : FeatureParams
        Gradient thresholds (from the database).
    match_params : MatchParams
    """

    def __init__(self, image, levels, feature_params, match_params):
        self.levels = levels
        self.params = match_params
        self.lin = []
        self.shape = []
        self.padded_shape = []
        self.images, self.grads, self.bits = [], [], []
        # The coarsest level's maps are linearized; the finer levels' are searched at stride 2
        # first and kept split by column parity (`column_halves`), the full maps made on demand.
        self._maps, self._halves = [], []
        img = image
        for level in range(levels):
            if level:
                img = cv2.pyrDown(img)
            T = match_params.T_at(level)
            grad = gradients(img, feature_params.blur_ksize)
            bits = quantize(*grad, feature_params)
            self.images.append(img)
            self.grads.append(grad)
            self.bits.append(bits)
            h, w = bits.shape
            H, W = -(-h // T) * T, -(-w // T) * T  # pad to multiples of T (no orientation there)
            padded = np.zeros((H, W), np.uint8)
            padded[:h, :w] = bits
            spread_bits = spread(padded, T)
            top = level == levels - 1
            self._maps.append(response_maps(spread_bits) if top else None)
            self._halves.append(None if top else _response_halves(spread_bits))
            self.shape.append((h, w))
            self.padded_shape.append((H, W))
            if level == 0:  # every other row and column: the even columns' half
                self.background = (background_stats(self._maps[0], h, w) if top else
                                   _moments_to_stats(*_map_moments(self._halves[0][0], h, (w + 1) // 2, 2, 1)))
            if top:  # rows padded with zeros for the coarse kernel; `lin` holds the views
                n, H_, W_ = self._maps[level].shape
                L = (H_ // T) * (W_ // T)
                self.lin_padded = np.zeros((n, T, T, L + _LIN_PAD), np.uint8)
                self.lin_padded[..., :L] = linearize(self._maps[level], T)
            self.lin.append(self.lin_padded[..., :L] if top else None)

    @property
    def maps(self):
        """Each level's response maps, ``(8, H_l, W_l)`` uint8 (the padded size)."""
        for level, halves in enumerate(self._halves):
            if self._maps[level] is None:
                H, W = self.padded_shape[level]
                full = np.empty((halves.shape[1], H, W), np.uint8)
                full[:, :, 0::2] = halves[0, :, :, : (W + 1) // 2]
                full[:, :, 1::2] = halves[1, :, :, : W // 2]
                self._maps[level] = full
        return self._maps

    def column_halves(self, level):
        """The level's response maps split by column parity, ``(2, 8, H_l, ceil(W_l / 2))``:
        ``[p, o, y, j] = maps[o, y, 2 j + p]`` (0 past the last column), what the window search
        reads (a stride-2 pass reads contiguous runs)."""
        if self._halves[level] is None:
            maps = self._maps[level]
            n, H, W = maps.shape
            out = np.zeros((2, n, H, (W + 1) // 2), np.uint8)
            out[0] = maps[:, :, 0::2]
            out[1, :, :, : W // 2] = maps[:, :, 1::2]
            self._halves[level] = out
        return self._halves[level]


def _response_halves(spread_bits):
    """:func:`response_maps` of the even and of the odd columns, ``(2, 8, H, ceil(W / 2))`` (0 past
    the last column)."""
    H, W = spread_bits.shape
    half = np.zeros((2, H, (W + 1) // 2), np.uint8)
    half[0] = spread_bits[:, 0::2]
    half[1, :, : W // 2] = spread_bits[:, 1::2]
    out = np.empty((2, 8, H, (W + 1) // 2), np.uint8)
    for p in range(2):
        for o in range(8):
            cv2.LUT(half[p], LUT[o], dst=out[p, o])
    return out


@dataclass
class PreparedLevel:
    """One pyramid level's features of every template, flattened for the kernels.

    Attributes
    ----------
    fx, fy, fo : ndarray of int32, shape (M,)
        Feature offsets (>= 0) from the template's anchor and orientation bins.
    offsets : ndarray of int64, shape (N + 1,)
    width, height : ndarray of int32, shape (N,)
        Extent of the features (max offset + 1).
    shift : ndarray of int32, shape (N, 2)
        The anchor's position relative to the level's bbox corner: stored features minus ``shift``.
    """

    fx: np.ndarray
    fy: np.ndarray
    fo: np.ndarray
    offsets: np.ndarray
    width: np.ndarray
    height: np.ndarray
    shift: np.ndarray

    @property
    def n_features(self):
        return np.diff(self.offsets).astype(np.int32)

    def grid_split(self, T):
        """``(fx // T, fy // T, fx % T, fy % T)``, int32 (M,) each: the features on a grid of
        spacing T (the linearized memories'), computed once per T."""
        cache = self.__dict__.setdefault("_grid", {})
        if T not in cache:
            cache[T] = tuple(np.ascontiguousarray(a, np.int32) for a in (self.fx // T, self.fy // T, self.fx % T,
                                                                          self.fy % T))
        return cache[T]


def prepare_level(features):
    """Flatten a list of (n, 3) feature arrays (x, y, bin) into a PreparedLevel."""
    counts = np.array([len(f) for f in features], np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    allf = np.concatenate(features).astype(np.int32) if len(features) else np.zeros((0, 3), np.int32)
    shift = np.array([f[:, :2].min(0) if len(f) else (0, 0) for f in features], np.int32).reshape(-1, 2)
    rep = np.repeat(np.arange(len(features)), counts)
    fx = allf[:, 0] - shift[rep, 0]
    fy = allf[:, 1] - shift[rep, 1]
    width = np.array([fx[offsets[i]:offsets[i + 1]].max() + 1 if counts[i] else 1 for i in range(len(features))], np.int32)
    height = np.array([fy[offsets[i]:offsets[i + 1]].max() + 1 if counts[i] else 1 for i in range(len(features))], np.int32)
    return PreparedLevel(fx.astype(np.int32), fy.astype(np.int32), allf[:, 2].astype(np.int32), offsets,
                         width, height, shift)


_LIN_PAD = 64  # zero bytes past each row of the coarse search's linearized memories


@njit(parallel=True, cache=True, boundscheck=False)
def _coarse_kernel(lin, T, hs, ws, qx, qy, rx, ry, fo, offsets, width, height, out, out_max):
    """`lin`: linearized memories whose rows carry _LIN_PAD zeros past the L positions."""
    n_t = len(offsets) - 1
    L = hs * ws
    block = 16  # templates per task: one scratch row each
    for b in prange((n_t + block - 1) // block):
        acc8 = np.empty(L + _LIN_PAD, np.uint8)
        for t in range(b * block, min((b + 1) * block, n_t)):
            acc = out[t]
            acc[:] = 0
            k0 = offsets[t]
            while k0 < offsets[t + 1]:
                # Up to 63 features of at most 4 each sum within a byte: add bytes (wide SIMD), then widen.
                k1 = min(k0 + 63, offsets[t + 1])
                acc8[:] = 0
                for k in range(k0, k1):
                    # the feature's grid cell (qx, qy) and its place in the cell (rx, ry): x = qx T + rx
                    start = qy[k] * ws + qx[k]
                    # L - start positions, rounded up to whole vector blocks over the zero padding:
                    # no scalar tail (on a small crop the tail was most of the work).
                    n = (L - start + _LIN_PAD - 1) // _LIN_PAD * _LIN_PAD
                    # Local slices let LLVM see contiguous, in-bounds runs and vectorise the loop.
                    dst = acc8[:n]
                    src = lin[fo[k], ry[k], rx[k], start:start + n]
                    for i in range(n):
                        dst[i] = dst[i] + src[i]
                for i in range(L):
                    acc[i] = acc[i] + acc8[i]
                k0 = k1
            # Positions where the template does not fit inside the image score nothing.
            gw = ws - (width[t] - 1) // T
            gh = hs - (height[t] - 1) // T
            for gy in range(hs):  # whole rows below gh, the row's tail right of gw
                acc[gy * ws + (max(gw, 0) if gy < gh else 0): (gy + 1) * ws] = 0
            top = 0
            for i in range(L):
                top = max(top, acc[i])
            out_max[t] = top


def coarse_scores(pyr, prepared):
    """Raw similarity sums of every template at every grid position of the coarsest level.

    Returns
    -------
    sums : ndarray, shape (N, hs, ws), uint16
        ``sums[t, gy, gx]`` is template t's summed similarity with its anchor at level pixel
        ``(gx * T, gy * T)``.
    """
    return _coarse_scores(pyr, prepared)[0]


def _coarse_scores(pyr, prepared):
    """:func:`coarse_scores` and each template's best sum over the grid, ``(N,)`` uint16."""
    level = pyr.levels - 1
    T = pyr.params.T_at(level)
    lin = pyr.lin_padded
    H, W = pyr.padded_shape[level]
    hs, ws = H // T, W // T
    n_t = len(prepared.offsets) - 1
    out = np.empty((n_t, hs * ws), np.uint16)
    top = np.empty(n_t, np.uint16)
    qx, qy, rx, ry = prepared.grid_split(T)
    _coarse_kernel(lin, T, hs, ws, qx, qy, rx, ry, prepared.fo, prepared.offsets, prepared.width, prepared.height,
                   out, top)
    return out.reshape(n_t, hs, ws), top


@njit(parallel=True, cache=True)
def _best_per_position_kernel(sums, n_feat, need, active, k, out_t, out_s):
    P = sums.shape[1]
    block = 64  # positions per task: rows of `sums` are read contiguously
    for b in prange((P + block - 1) // block):
        p0, p1 = b * block, min((b + 1) * block, P)
        for p in range(p0, p1):
            for j in range(k):
                out_t[p, j] = -1
                out_s[p, j] = -1.0
        for t in active:  # ascending: equal scores keep the lower template first
            row = sums[t, p0:p1]
            nt = need[t]
            inv = 1.0 / n_feat[t]
            for q in range(p1 - p0):
                v = row[q]
                if v < nt:
                    continue
                p = p0 + q
                sc = v * inv
                if sc <= out_s[p, k - 1]:
                    continue
                j = k - 1  # insertion into the sorted top-k list
                while j > 0 and out_s[p, j - 1] < sc:
                    out_s[p, j] = out_s[p, j - 1]
                    out_t[p, j] = out_t[p, j - 1]
                    j -= 1
                out_s[p, j] = sc
                out_t[p, j] = t


def best_per_position(sums, n_features, threshold, k, top=None):
    """The `k` best templates at each coarse grid position, among those scoring >= `threshold`.

    Parameters
    ----------
    sums : ndarray, shape (N, hs, ws), uint16
        From :func:`coarse_scores`.
    n_features : ndarray of int, shape (N,)
        Features per template at that level.
    threshold : float
        Minimum score, 0-100.
    k : int
    top : ndarray, shape (N,), optional
        Each template's best sum over the grid (:func:`coarse_scores` computes it beside the sums):
        templates that reach the threshold nowhere are skipped.

    Returns
    -------
    t, gy, gx : ndarray of int64, shape (C,)
        Template index and grid position of each candidate.
    score : ndarray of float64, shape (C,)
        Coarse score, 0-100.
    """
    n_t, hs, ws = sums.shape
    need = np.ceil(threshold / 100.0 * MAX_SIMILARITY * n_features - 1e-9).astype(np.int64)
    out_t = np.empty((hs * ws, k), np.int64)
    out_s = np.empty((hs * ws, k), np.float64)
    active = np.arange(n_t) if top is None else np.flatnonzero(top >= need)
    _best_per_position_kernel(sums.reshape(n_t, hs * ws), n_features.astype(np.float64), need, active, k, out_t, out_s)
    pos, j = np.nonzero(out_t >= 0)
    t = out_t[pos, j]
    return t, pos // ws, pos % ws, out_s[pos, j] * (100.0 / MAX_SIMILARITY)


@njit(parallel=True, cache=True, boundscheck=False)
def _refine_kernel(halves, h, w, cand_t, cand_x, cand_y, order, win, step, fx, fy, fo, offsets, width, height,
                   best_sum, best_x, best_y):
    nw = (win + step - 1) // step
    for i in prange(len(order)):
        c = order[i]  # candidates in image order: neighbours read the same rows of the maps
        t = cand_t[c]
        x0, y0 = cand_x[c], cand_y[c]
        # Window positions (as multiples of `step`) where the whole template fits in the image.
        ix0 = max(0, (-x0 + step - 1) // step)
        ix1 = min(nw, (w - width[t] - x0) // step + 1)
        iy0 = max(0, (-y0 + step - 1) // step)
        iy1 = min(nw, (h - height[t] - y0) // step + 1)
        best_sum[c] = -1
        if ix1 <= ix0 or iy1 <= iy0:
            continue
        acc = np.zeros((nw, nw), np.int32)
        n = ix1 - ix0
        for k in range(offsets[t], offsets[t + 1]):
            base = x0 + fx[k] + ix0 * step  # >= 0
            if step == 2:  # the window's columns are every other pixel: contiguous in one half
                plane = halves[base & 1, fo[k]]
                b = base >> 1
                for iy in range(iy0, iy1):   # feature-major: rows of the response map in order
                    src = plane[y0 + iy * step + fy[k], b:b + n]
                    dst = acc[iy, ix0:ix1]
                    for j in range(n):
                        dst[j] += src[j]
            else:  # stride 1: the columns alternate between the halves
                even, odd = halves[0, fo[k]], halves[1, fo[k]]
                for iy in range(iy0, iy1):
                    yy = y0 + iy * step + fy[k]
                    re, ro = even[yy], odd[yy]
                    dst = acc[iy, ix0:ix1]
                    for j in range(n):
                        x = base + j
                        dst[j] += ro[x >> 1] if x & 1 else re[x >> 1]
        bs = -1
        sx = 0.0
        sy = 0.0
        nt = 0
        for iy in range(iy0, iy1):
            for ix in range(ix0, ix1):
                v = acc[iy, ix]
                if v > bs:
                    bs = v
                    sx = x0 + ix * step
                    sy = y0 + iy * step
                    nt = 1
                elif v == bs:
                    sx += x0 + ix * step
                    sy += y0 + iy * step
                    nt += 1
        best_sum[c] = bs
        best_x[c] = sx / nt
        best_y[c] = sy / nt


def refine(pyr, level, prepared, cand_t, cand_x, cand_y, win):
    """Best position of each candidate in a ``win x win`` window at one level.

    The window is searched at stride 2 first (spreading by T >= 2 makes every score plateau at least
    two pixels wide, so the stride cannot step over it), then at stride 1 around the best.

    Parameters
    ----------
    cand_t : ndarray of int, shape (C,)
        Template indices.
    cand_x, cand_y : ndarray of int, shape (C,)
        Top-left of each search window (level pixels, anchor coordinates).
    win : int

    Returns
    -------
    sums : ndarray of int32, shape (C,)
        Best summed similarity (-1 where the template fits nowhere in the window).
    x, y : ndarray of float64, shape (C,)
        Anchor position of the best score (mean over ties: spreading makes plateaus).
    """
    t = cand_t.astype(np.int64)
    x, y = cand_x.astype(np.int64), cand_y.astype(np.int64)
    if win > 5:
        _, bx, by = _refine_pass(pyr, level, prepared, t, x, y, win, 2)
        x = np.round(bx).astype(np.int64) - 2
        y = np.round(by).astype(np.int64) - 2
        win = 5
    return _refine_pass(pyr, level, prepared, t, x, y, win, 1)


def _refine_pass(pyr, level, prepared, t, x, y, win, step):
    h, w = pyr.shape[level]
    c = len(t)
    best_sum = np.empty(c, np.int32)
    bx = x.astype(np.float64)
    by = y.astype(np.float64)
    _refine_kernel(pyr.column_halves(level), h, w, t, x, y, np.lexsort((x, y)), win, step, prepared.fx, prepared.fy,
                   prepared.fo, prepared.offsets, prepared.width, prepared.height, best_sum, bx, by)
    return best_sum, bx, by


def coarse_candidates(pyr, levels, threshold, params):
    """Candidates at the coarsest level scoring >= `threshold`, the best `params.max_candidates`.

    Parameters
    ----------
    pyr : ImagePyramid
    levels : list of PreparedLevel
        One part's templates, level 0 first.
    threshold : float
        0-100.
    params : MatchParams

    Returns
    -------
    t, x, y : ndarray of int64, shape (C,)
        Template and anchor position (coarsest-level pixels, multiples of T).
    sums : ndarray of int32, shape (C,)
        Summed similarity.
    """
    top = len(levels) - 1
    T = params.T_at(top)
    sums, best = _coarse_scores(pyr, levels[top])
    t, gy, gx, score = best_per_position(sums, levels[top].n_features, threshold, params.candidates_per_position, best)
    if len(t) > params.max_candidates:
        sel = np.argsort(-score, kind="stable")[: params.max_candidates]
        t, gy, gx = t[sel], gy[sel], gx[sel]
    return t, gx * T, gy * T, sums[t, gy, gx].astype(np.int32)


def search(pyr, levels, threshold, coarse_margin, params):
    """Every template position of one part scoring >= `threshold`: coarse candidates (down to
    ``threshold - coarse_margin``), then refinement level by level to level 0.

    Parameters
    ----------
    pyr : ImagePyramid
    levels : list of PreparedLevel
        One part's templates, level 0 first.
    threshold : float
        0-100.
    coarse_margin : float
    params : MatchParams

    Returns
    -------
    t : ndarray of int64, shape (C,)
        Template indices.
    score : ndarray, shape (C,)
        0-100, at level 0.
    x, y : ndarray, shape (C,)
        The top-left corner of each template's level-0 bbox in the image (pixels, sub-pixel where
        spreading leaves a plateau).
    """
    top = len(levels) - 1
    n0 = levels[0].n_features
    t, ax, ay, sums = coarse_candidates(pyr, levels, max(0.0, threshold - coarse_margin), params)
    if len(t) == 0:
        return t, np.zeros(0), np.zeros(0), np.zeros(0)
    # Anchors at the coarsest level: the true anchor lies in [a, a + T) (forward spreading).
    # lo_x, lo_y track "anchor estimate - 1" so that each window starts one pixel early.
    span = params.T_at(top)
    lo_x = ax + (span - 1) / 2.0 - 1.0
    lo_y = ay + (span - 1) / 2.0 - 1.0
    if top > 0:
        lo_x, lo_y = ax.astype(float), ay.astype(float)
    for level in range(top - 1, -1, -1):
        s_up, s_lo = levels[level + 1].shift[t], levels[level].shift[t]
        # Anchor range at this level from the bbox corner at the level above (x2, +1 rounding).
        x0 = np.floor(2 * (lo_x - s_up[:, 0]) + s_lo[:, 0]).astype(np.int64) - 1
        y0 = np.floor(2 * (lo_y - s_up[:, 1]) + s_lo[:, 1]).astype(np.int64) - 1
        win = int(2 * span + 3)
        sums, bx, by = refine(pyr, level, levels[level], t, x0, y0, win)
        T = params.T_at(level)
        # Spreading over [x, x + T) makes a plateau ending at the true anchor: correct the mean.
        lo_x, lo_y = bx + (T - 1) / 2.0 - 1.0, by + (T - 1) / 2.0 - 1.0
        span = 2
        keep = sums >= 0
        t, lo_x, lo_y, sums = t[keep], lo_x[keep], lo_y[keep], sums[keep]
    score = 100.0 * sums / (MAX_SIMILARITY * n0[t])
    ok = score >= threshold
    t, score = t[ok], score[ok]
    cx = lo_x[ok] + 1.0 - levels[0].shift[t, 0]
    cy = lo_y[ok] + 1.0 - levels[0].shift[t, 1]
    return t, score, cx, cy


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


def similarity_bruteforce(image, features, x, y, T, feature_params=FeatureParams()):
    """The similarity score (0-100) of one template at one anchor position, straight from its
    definition, with no response maps or linear memories (for tests).

    Parameters
    ----------
    image : ndarray, shape (H, W[, 3]), uint8
    features : ndarray, shape (n, 3)
        (x, y, bin) relative to the anchor.
    x, y : int
        Anchor position (pixels of `image`).
    T : int
        Spreading size.
    """
    bits, _ = quantized_orientations(image, feature_params)
    h, w = bits.shape
    total = 0
    for fx, fy, o in features:
        best = 0
        px, py = x + fx, y + fy
        for yy in range(py, min(py + T, h)):
            for xx in range(px, min(px + T, w)):
                v = bits[yy, xx]
                for b in range(8):
                    if v & (1 << b):
                        d = abs(int(o) - b)
                        best = max(best, int(_BY_DISTANCE[min(d, 8 - d)]))
        total += best
    return 100.0 * total / (MAX_SIMILARITY * len(features))
