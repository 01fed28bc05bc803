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
   (non-linearized) response maps of that level.  At level 0, where only the candidates that reach
   the threshold are kept, a candidate is dropped unsearched where an upper bound on its window's
   best stays below the threshold, and its search stops as soon as the features left cannot lift
   it there (Hinterstoisser's early termination): the same finds, less work.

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


@njit(cache=True, boundscheck=False, nogil=True)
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


_HALVES_SLACK = 64  # bytes past the end of the column halves (the window kernel's vector blocks)


def _linearized_responses(spread_bits, T, row_len):
    """``linearize(response_maps(spread_bits), T)`` with each row zero-padded to `row_len`
    positions, ``(8, T, T, row_len)`` uint8: the spread sets linearized once (a copy of one byte
    per pixel), then the eight similarities of each by bit operations where they are the table's
    (:data:`_BITWISE_LUT`), contiguous runs."""
    H, W = spread_bits.shape
    hs, ws = H // T, W // T
    L = hs * ws
    out = np.zeros((8, T, T, row_len), np.uint8)
    if _BITWISE_LUT:
        sets = np.ascontiguousarray(spread_bits.reshape(hs, T, ws, T).transpose(1, 3, 0, 2)).reshape(T, T, L)
        _linearized_kernel(sets, out)
    else:
        out[..., :L] = linearize(response_maps(spread_bits), T)
    return out


@njit(cache=True, boundscheck=False, nogil=True)
def _linearized_kernel(sets, out):
    """``out[o, ry, rx, :L]`` = the similarity (:func:`_similarity`) of orientation o with each
    spread set of ``sets[ry, rx]`` ``(T, T, L)``."""
    T, _, L = sets.shape
    for o in range(8):
        so, up, down = np.uint8(o), np.uint8((o + 1) & 7), np.uint8((o - 1) & 7)
        for ry in range(T):
            for rx in range(T):
                src, dst = sets[ry, rx], out[o, ry, rx, :L]
                for i in range(L):
                    dst[i] = _similarity(src[i], so, up, down)


class ImagePyramid:
    """Spread response maps of one image at every level, computed once and shared by all parts.

    Attributes
    ----------
    maps : list of ndarray, shape (8, H_l, W_l), uint8
        Made on first use (the finer levels keep them split by column parity,
        :meth:`column_halves`, what the window search reads; the coarsest its linearized
        memories).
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
        self._padded, self._wide = [], {}  # each level's padded orientations; the wider-spread halves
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
            self._maps.append(None)  # the top level's made on demand (`maps`) from its spread bits
            self._halves.append(None if top else _response_halves(spread_bits))
            self._padded.append(padded)
            self.shape.append((h, w))
            self.padded_shape.append((H, W))
            if level == 0:  # every other row and column
                self.background = _spread_background(spread_bits, h, w)
            if top:  # rows padded with zeros for the coarse kernel; `lin` holds the views
                self._top_spread = spread_bits
                L = (H // T) * (W // T)
                self.lin_padded = _linearized_responses(spread_bits, T, L + _LIN_PAD)
            self.lin.append(self.lin_padded[..., :L] if top else None)

    @property
    def maps(self):
        """Each level's response maps, ``(8, H_l, W_l)`` uint8 (the padded size)."""
        for level, halves in enumerate(self._halves):
            if halves is None:  # the coarsest level
                self._top_maps()
            elif self._maps[level] is None:
                H, W = self.padded_shape[level]
                halves = self.column_halves(level)
                full = np.empty((halves.shape[1], H, W), np.uint8)
                full[:, :, 0::2] = halves[0, :, :, : (W + 1) // 2]
                full[:, :, 1::2] = halves[1, :, :, : W // 2]
                self._maps[level] = full
        return self._maps

    def _top_maps(self):
        """The coarsest level's response maps (made on first use: the search reads its linearized
        memories)."""
        if self._maps[-1] is None:
            self._maps[-1] = response_maps(self._top_spread)
        return self._maps[-1]

    def column_halves(self, level):
        """The level's response maps split by column parity, ``(2, 8, H_l, ceil(W_l / 2))``:
        ``[p, o, y, j] = maps[o, y, 2 j + p]`` (0 past the last column), what the window search
        reads (a stride-2 pass reads contiguous runs)."""
        flat, H, Wh = self.flat_halves(level)
        return flat[: 2 * 8 * H * Wh].reshape(2, 8, H, Wh)

    def wide_halves(self, level, rows, slack=_HALVES_SLACK):
        """:meth:`flat_halves` of the level's orientations spread over ``T + 1`` columns and
        ``T + rows - 1`` rows instead of T x T (made on first use): at any pixel at least the
        response of every pixel of the block of 2 columns and `rows` rows it starts
        (:func:`search`'s bound on a window's best)."""
        have = self._wide.get((level, rows))
        if have is None or len(have[0]) < 16 * have[1] * have[2] + slack:
            T = self.params.T_at(level)
            have = _response_halves(spread(self._padded[level], T + 1, T + rows - 1))
            if len(have[0]) < 16 * have[1] * have[2] + slack:
                have = _grown(have, slack)
            self._wide[level, rows] = have
        return have

    def flat_halves(self, level, slack=_HALVES_SLACK):
        """:meth:`column_halves` as one flat array with at least `slack` bytes past its end (the
        window kernel reads whole vector blocks), and its rows and row length ``(flat, H, Wh)``."""
        if self._halves[level] is None or len(self._halves[level][0]) < 16 * self._halves[level][1] \
                * self._halves[level][2] + slack:
            if self._halves[level] is not None:
                self._halves[level] = _grown(self._halves[level], slack)
            else:
                self._halves[level] = _halves_of_maps(self._top_maps(), slack)  # only it has none
        return self._halves[level]


def _flat_halves(n, H, Wh, slack):
    """A zeroed flat buffer for ``(2, n, H, Wh)`` column halves and `slack` bytes more."""
    return np.zeros(2 * n * H * Wh + slack, np.uint8)


def _grown(halves, slack):
    flat, H, Wh = halves
    out = _flat_halves(8, H, Wh, slack)
    out[: 16 * H * Wh] = flat[: 16 * H * Wh]
    return out, H, Wh


def _halves_of_maps(maps, slack):
    n, H, W = maps.shape
    Wh = (W + 1) // 2
    flat = _flat_halves(n, H, Wh, slack)
    out = flat[: 2 * n * H * Wh].reshape(2, n, H, Wh)
    out[0] = maps[:, :, 0::2]
    out[1, :, :, : W // 2] = maps[:, :, 1::2]
    return flat, H, Wh


def _response_halves(spread_bits):
    """:func:`response_maps` of the even and of the odd columns as :meth:`ImagePyramid.flat_halves`
    holds them: ``(flat, H, ceil(W / 2))``, ``flat[: 16 H Wh]`` the ``(2, 8, H, Wh)`` halves (0 past
    the last column)."""
    H, W = spread_bits.shape
    Wh = (W + 1) // 2
    if _BITWISE_LUT:
        # the kernel writes every byte of the halves (their last odd column's 0 too): only the
        # slack is zeroed (np.zeros cleared 2.5 MB of reused heap per 640x480 level first)
        flat = np.empty(16 * H * Wh + _HALVES_SLACK, np.uint8)
        flat[16 * H * Wh:] = 0
        _halves_kernel(np.ascontiguousarray(spread_bits), flat, Wh)
        return flat, H, Wh
    flat = _flat_halves(8, H, Wh, _HALVES_SLACK)
    half = np.zeros((2, H, Wh), np.uint8)
    half[0] = spread_bits[:, 0::2]
    half[1, :, : W // 2] = spread_bits[:, 1::2]
    out = flat[: 16 * H * Wh].reshape(2, 8, H, Wh)
    for p in range(2):
        for o in range(8):
            cv2.LUT(half[p], LUT[o], dst=out[p, o])
    return flat, H, Wh


# LUT as bit operations (what _halves_kernel computes): 4 where the spread set holds o itself, else 1
# where it holds a neighbouring bin; tests/test_kernel_equivalence.py checks it against LUT.
_BITWISE_LUT = tuple(_BY_DISTANCE) == (4, 1, 0, 0, 0)


@njit(cache=True, inline="always")
def _similarity(v, so, up, down):
    """:data:`LUT` ``[o, v]`` by bit operations (`so` = o, `up`, `down` its neighbouring bins, uint8):
    4 where the spread set `v` holds o, else 1 where it holds a neighbour, else 0."""
    own = (v >> so) & np.uint8(1)
    near = ((v >> up) | (v >> down)) & np.uint8(1)
    return (own << np.uint8(2)) | (near & (own ^ np.uint8(1)))


@njit(cache=True, parallel=True, boundscheck=False, nogil=True)
def _halves_kernel(spread_bits, flat, Wh):
    H, W = spread_bits.shape
    plane = H * Wh
    for y in prange(H):
        row = spread_bits[y]
        half = np.zeros(Wh, np.uint8)
        for p in range(2):
            nv = (W - p + 1) // 2  # the columns of this parity
            for j in range(nv):
                half[j] = row[2 * j + p]
            half[nv:] = 0
            for o in range(8):
                base = (p * 8 + o) * plane + y * Wh
                dst = flat[base: base + Wh]
                so, up, down = np.uint8(o), np.uint8((o + 1) & 7), np.uint8((o - 1) & 7)
                for j in range(Wh):
                    dst[j] = _similarity(half[j], so, up, down)


@njit(cache=True, boundscheck=False, nogil=True)
def _histogram(spread_bits, h, w, step, hist):
    """``hist[v]`` += the count of value v over rows and columns ``0, step, ...`` below (h, w)
    (``np.bincount`` of that slice, without its copy)."""
    for y in range(0, h, step):
        row = spread_bits[y]
        for x in range(0, w, step):
            hist[row[x]] += 1


def _spread_background(spread_bits, h, w, step=2):
    """:func:`background_stats` of the response maps of `spread_bits` (over its ``h x w`` image
    part, every `step`-th row and column) from the histogram of the spread sets: the same sums."""
    hist = np.zeros(256, np.int64)
    _histogram(spread_bits, h, w, step, hist)
    lut = LUT.astype(np.int64)
    return _moments_to_stats((lut @ hist).astype(np.float64), ((lut * lut) @ hist).astype(np.float64),
                             int(hist.sum()))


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


@njit(parallel=True, cache=True, boundscheck=False, nogil=True)
def _coarse_kernel(lin, T, hs, ws, qx, qy, rx, ry, fo, offsets, width, height, need, out, out_max, hit_pos, hit_val,
                   n_hit):
    """`lin`: linearized memories whose rows carry _LIN_PAD zeros past the L positions.  Each
    template's sums go to ``out[t]`` where `out` has rows (a ``(0, L)`` `out`: none kept), its best
    to ``out_max[t]``, and the positions where its sum reaches ``need[t]``, with those sums, to
    ``hit_pos[t, :n_hit[t]]`` and ``hit_val[t, :n_hit[t]]`` (ascending; `hit_pos` may have no
    rows where `need` is out of reach everywhere)."""
    n_t = len(offsets) - 1
    L = hs * ws
    dense = out.shape[0] > 0
    block = 16  # templates per task: one scratch row each
    for b in prange((n_t + block - 1) // block):
        acc8 = np.empty(L + _LIN_PAD, np.uint8)
        scratch = np.empty(L, np.uint16)
        for t in range(b * block, min((b + 1) * block, n_t)):
            gw = ws - (width[t] - 1) // T  # positions where the template fits inside the image
            gh = hs - (height[t] - 1) // T
            if offsets[t + 1] - offsets[t] <= 63 and not dense:
                # Up to 63 features of at most 4 each sum within a byte: the bytes are the sums.
                _fitting_sums(acc8, lin, ws, L, qx, qy, rx, ry, fo, offsets[t], offsets[t + 1])
                _scan(acc8, L, ws, hs, gw, gh, need[t], t, out_max, hit_pos, hit_val, n_hit)
                continue
            acc = out[t] if dense else scratch
            acc[:] = 0
            k0 = offsets[t]
            while k0 < offsets[t + 1]:
                # Up to 63 features in bytes (wide SIMD), then widened.
                k1 = min(k0 + 63, offsets[t + 1])
                _add_features(acc8, lin, ws, L, qx, qy, rx, ry, fo, k0, k1)
                for i in range(L):
                    acc[i] = acc[i] + acc8[i]
                k0 = k1
            _scan(acc, L, ws, hs, gw, gh, need[t], t, out_max, hit_pos, hit_val, n_hit)


@njit(cache=True, inline="always", boundscheck=False)
def _add_features(acc8, lin, ws, L, qx, qy, rx, ry, fo, k0, k1):
    """``acc8[:L]`` = the sum of features k0..k1 at every grid position (bytes)."""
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


@njit(cache=True, inline="always", boundscheck=False)
def _fitting_sums(acc8, lin, ws, L, qx, qy, rx, ry, fo, k0, k1):
    """``acc8[i]`` = the sum of features k0..k1 (bytes) at every grid position i where the
    template fits, four features per pass; at the others the bytes are left for :func:`_scan`
    to zero (those of ``[n, L)`` zeroed here).

    Where the template fits every feature lies inside the image: ``i + start_k < L`` for each
    feature's start ``start_k = qy ws + qx``, so ``i < L - max_k start_k``; the passes cover that
    many positions, n, rounded up to whole vector blocks (``_LIN_PAD``), reading at most
    ``_LIN_PAD - 1`` bytes past a row's L positions, into its zero padding (the sums of
    :func:`_add_features`, less work: the rows a template cannot reach are not summed, and the
    sums are loaded and stored once per four features)."""
    s_max = 0
    for k in range(k0, k1):
        s_max = max(s_max, qy[k] * ws + qx[k])
    n = max(L - s_max + _LIN_PAD - 1, 0) // _LIN_PAD * _LIN_PAD  # (no early return: see refine.py)
    dst = acc8[:n]
    dst[:] = 0
    k = k0
    while k + 3 < k1:  # four features' runs per pass over the sums (bytes, wrapping: never above 252)
        s0, s1 = qy[k] * ws + qx[k], qy[k + 1] * ws + qx[k + 1]
        s2, s3 = qy[k + 2] * ws + qx[k + 2], qy[k + 3] * ws + qx[k + 3]
        a = lin[fo[k], ry[k], rx[k], s0:s0 + n]
        b = lin[fo[k + 1], ry[k + 1], rx[k + 1], s1:s1 + n]
        c = lin[fo[k + 2], ry[k + 2], rx[k + 2], s2:s2 + n]
        d = lin[fo[k + 3], ry[k + 3], rx[k + 3], s3:s3 + n]
        for i in range(n):
            dst[i] = np.uint8(np.uint8(dst[i] + a[i]) + np.uint8(b[i] + c[i])) + d[i]
        k += 4
    while k < k1:
        s0 = qy[k] * ws + qx[k]
        a = lin[fo[k], ry[k], rx[k], s0:s0 + n]
        for i in range(n):
            dst[i] = dst[i] + a[i]
        k += 1
    acc8[n:L] = 0


@njit(cache=True, inline="always", boundscheck=False)
def _scan(acc, L, ws, hs, gw, gh, nt, t, out_max, hit_pos, hit_val, n_hit):
    """Zero the positions where template t does not fit, record its best and its hits."""
    for gy in range(hs):  # whole rows below gh, the row's tail right of gw
        acc[gy * ws + (max(gw, 0) if gy < gh else 0): (gy + 1) * ws] = 0
    top = 0
    for i in range(L):
        top = max(top, acc[i])
    out_max[t] = top
    m = 0
    if top >= nt:  # rare: most templates reach the threshold nowhere
        for i in range(L):
            if acc[i] >= nt:
                hit_pos[t, m] = i
                hit_val[t, m] = acc[i]
                m += 1
    n_hit[t] = m


@njit(cache=True, nogil=True)
def _best_of_hits(hit_pos, hit_val, n_hit, n_feat, P, k, out_t, out_s, out_v):
    """Per position the `k` best templates among the hits (templates ascending: equal scores keep
    the lower template first), their scores ``sum / n`` and sums."""
    for p in range(P):
        for j in range(k):
            out_t[p, j] = -1
            out_s[p, j] = -1.0
            out_v[p, j] = 0
    for t in range(len(n_hit)):
        inv = 1.0 / n_feat[t]
        for m in range(n_hit[t]):
            p = hit_pos[t, m]
            v = hit_val[t, m]
            sc = v * inv
            if sc <= out_s[p, k - 1]:
                continue
            j = k - 1  # insertion into the sorted top-k list
            while j > 0 and out_s[p, j - 1] < sc:
                out_s[p, j] = out_s[p, j - 1]
                out_t[p, j] = out_t[p, j - 1]
                out_v[p, j] = out_v[p, j - 1]
                j -= 1
            out_s[p, j] = sc
            out_t[p, j] = t
            out_v[p, j] = v


def _needed_coarse(n_features, threshold):
    """The least sum per template at the coarsest level (as the candidates have always been cut)."""
    return np.ceil(threshold / 100.0 * MAX_SIMILARITY * n_features - 1e-9).astype(np.int64)


def coarse_scores(pyr, prepared):
    """Raw similarity sums of every template at every grid position of the coarsest level.

    Returns
    -------
    sums : ndarray, shape (N, hs, ws), uint16
        ``sums[t, gy, gx]`` is template t's summed similarity with its anchor at level pixel
        ``(gx * T, gy * T)``.
    """
    return _coarse_scores(pyr, prepared)[0]


def _coarse_scores(pyr, prepared, threshold=None):
    """:func:`coarse_scores` and each template's best sum over the grid, ``(N,)`` uint16; with a
    `threshold`, instead of the sums, the hits ``(hit_pos, hit_val, n_hit)`` at or above it."""
    level = pyr.levels - 1
    T = pyr.params.T_at(level)
    lin = pyr.lin_padded
    H, W = pyr.padded_shape[level]
    hs, ws = H // T, W // T
    n_t = len(prepared.offsets) - 1
    L = hs * ws
    top = np.empty(n_t, np.uint16)
    n_hit = np.empty(n_t, np.int64)
    qx, qy, rx, ry = prepared.grid_split(T)
    if threshold is None:
        out = np.empty((n_t, L), np.uint16)
        need = np.full(n_t, 1 << 40, np.int64)
        hit_pos, hit_val = np.empty((0, 0), np.int32), np.empty((0, 0), np.uint16)
    else:
        out = np.empty((0, L), np.uint16)
        need = _needed_coarse(prepared.n_features, threshold)
        hit_pos, hit_val = np.empty((n_t, L), np.int32), np.empty((n_t, L), np.uint16)  # touched where hit
    _coarse_kernel(lin, T, hs, ws, qx, qy, rx, ry, prepared.fo, prepared.offsets, prepared.width, prepared.height,
                   need, out, top, hit_pos, hit_val, n_hit)
    if threshold is None:
        return out.reshape(n_t, hs, ws), top
    return (hit_pos, hit_val, n_hit), top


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
        Each template's best sum over the grid: not needed (kept for callers that pass it).

    Returns
    -------
    t, gy, gx : ndarray of int64, shape (C,)
        Template index and grid position of each candidate.
    score : ndarray of float64, shape (C,)
        Coarse score, 0-100.
    """
    _, hs, ws = sums.shape
    t, gy, gx, score, _ = _top_per_position(_hits_of_sums(sums, n_features, threshold), n_features, hs, ws, k)
    return t, gy, gx, score


# Hit slots the coarse kernel may address (templates x grid positions; allocated lazily, touched
# only where a template hits): beyond it the hits are taken from the dense sums.
_MAX_HIT_SLOTS = 1 << 25


def _hits_of_sums(sums, n_features, threshold):
    """The hits of :func:`_coarse_scores` found in its dense sums ``(N, hs, ws)``."""
    n_t = sums.shape[0]
    need = _needed_coarse(n_features, threshold)
    flat = sums.reshape(n_t, -1)
    hit = flat >= need[:, None]
    n_hit = hit.sum(1)
    hit_pos = np.zeros((n_t, max(int(n_hit.max(initial=0)), 1)), np.int32)
    hit_val = np.zeros(hit_pos.shape, np.uint16)
    ti, pos = np.nonzero(hit)  # templates ascending, positions ascending within each
    col = np.arange(len(ti)) - np.repeat(np.cumsum(n_hit) - n_hit, n_hit)
    hit_pos[ti, col], hit_val[ti, col] = pos, flat[ti, pos]
    return hit_pos, hit_val, n_hit


def _top_per_position(hits, n_features, hs, ws, k):
    """:func:`best_per_position` from the hits of :func:`_coarse_scores`, and the candidates' sums."""
    P = hs * ws
    out_t = np.empty((P, k), np.int64)
    out_s = np.empty((P, k), np.float64)
    out_v = np.empty((P, k), np.int32)
    _best_of_hits(*hits, np.asarray(n_features, np.float64), P, k, out_t, out_s, out_v)
    pos, j = np.nonzero(out_t >= 0)
    t = out_t[pos, j]
    return t, pos // ws, pos % ws, out_s[pos, j] * (100.0 / MAX_SIMILARITY), out_v[pos, j]


_WIN_LANES = 16  # window columns summed per vector step (uint16 lanes)


@njit(parallel=True, cache=True, boundscheck=False, nogil=True)
def _refine_kernel(flat, H, Wh, h, w, cand_t, cand_x, cand_y, order, win, step, win_y, step_y, fx, fy, fo, offsets,
                   width, height, need, best_sum, best_x, best_y):
    """The window search over the column halves held flat (`flat`: ``halves.ravel()`` with at least
    `_WIN_LANES` * ceil(nw / _WIN_LANES) bytes of slack past the end, `H` rows of `Wh` bytes per
    plane).  At stride 2 each window row of a feature is summed as whole blocks of `_WIN_LANES`
    columns read contiguously from one half: lanes past the window's columns are read (from the
    row or the next one) and never looked at.  At stride 1 the columns alternate between the
    halves and are added one by one.  With ``need[t] >= 0`` a candidate is dropped (sum -1) as
    soon as its best sum so far plus 4 per feature left cannot reach ``need[t]``.  Rows: `win_y`
    at stride `step_y` (1 or more)."""
    nw = (win + step - 1) // step
    nwy = (win_y + step_y - 1) // step_y
    nl = (nw + _WIN_LANES - 1) // _WIN_LANES * _WIN_LANES
    plane_size = H * Wh
    for i in prange(len(order)):
        c = order[i]  # candidates in image order: neighbours read the same rows of the maps
        t = cand_t[c]
        x0, y0 = cand_x[c], cand_y[c]
        # Window positions (as multiples of `step`) where the whole template fits in the image.
        ix0 = max(0, (-x0 + step - 1) // step)
        ix1 = min(nw, (w - width[t] - x0) // step + 1)
        iy0 = max(0, (-y0 + step_y - 1) // step_y)
        iy1 = min(nwy, (h - height[t] - y0) // step_y + 1)
        best_sum[c] = -1
        if ix1 <= ix0 or iy1 <= iy0:
            continue
        n = ix1 - ix0
        acc = np.zeros((nwy, nl), np.uint16)
        k0, k1 = offsets[t], offsets[t + 1]
        nt = need[t]
        dropped = False
        for k in range(k0, k1):
            base = x0 + fx[k] + ix0 * step  # >= 0: the window's first column
            if step == 2:  # the window's columns are every other pixel: contiguous in one half
                src0 = ((base & 1) * 8 + fo[k]) * plane_size + (base >> 1) + (y0 + fy[k]) * Wh
                for iy in range(iy0, iy1):
                    src = flat[src0 + iy * step_y * Wh: src0 + iy * step_y * Wh + nl]
                    dst = acc[iy]
                    for j in range(nl):
                        dst[j] += src[j]
            else:  # stride 1: the columns alternate between the halves
                even = fo[k] * plane_size + (y0 + fy[k]) * Wh
                odd = even + 8 * plane_size
                for iy in range(iy0, iy1):
                    row = iy * step_y * Wh
                    dst = acc[iy]
                    for j in range(n):
                        x = base + j
                        dst[j] += flat[(odd if x & 1 else even) + row + (x >> 1)]
            if nt >= 0 and (k - k0) % 16 == 15 and k + 1 < k1:
                top = 0
                for iy in range(iy0, iy1):
                    for j in range(n):
                        top = max(top, acc[iy, j])
                if top + MAX_SIMILARITY * (k1 - k - 1) < nt:
                    dropped = True
                    break
        if dropped:
            continue
        bs = -1
        sx = 0.0
        sy = 0.0
        nties = 0
        for iy in range(iy0, iy1):
            for j in range(n):
                v = np.int32(acc[iy, j])
                px = x0 + (ix0 + j) * step
                if v > bs:
                    bs = v
                    sx = px
                    sy = y0 + iy * step_y
                    nties = 1
                elif v == bs:
                    sx += px
                    sy += y0 + iy * step_y
                    nties += 1
        if nt >= 0 and bs < nt:
            continue
        best_sum[c] = bs
        best_x[c] = sx / nties
        best_y[c] = sy / nties


def refine(pyr, level, prepared, cand_t, cand_x, cand_y, win, need=None):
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
    need : ndarray of int, shape (N,), optional
        Per template, the least sum wanted: a candidate whose best sum is below it gets sum -1
        (its stride-1 pass stops as soon as the features left cannot lift it there, as
        Hinterstoisser's search stops a template).  Default: every candidate's best sum.

    Returns
    -------
    sums : ndarray of int32, shape (C,)
        Best summed similarity (-1 where the template fits nowhere in the window, or its sum is
        below `need`).
    x, y : ndarray of float64, shape (C,)
        Anchor position of the best score (mean over ties: spreading makes plateaus); undefined
        where the sum is -1.
    """
    t = cand_t.astype(np.int64)
    x, y = cand_x.astype(np.int64), cand_y.astype(np.int64)
    if need is not None and win > 5:
        return _screened(pyr, level, prepared, t, x, y, win, need)
    if win > 5:
        _, bx, by = _refine_pass(pyr, level, prepared, t, x, y, win, 2)
        x = np.round(bx).astype(np.int64) - 2
        y = np.round(by).astype(np.int64) - 2
        win = 5
    return _refine_pass(pyr, level, prepared, t, x, y, win, 1, need)


def _refine_pass(pyr, level, prepared, t, x, y, win, step, need=None, wide=None):
    """One pass of :func:`refine`'s window search; `wide` ``(win_y, step_y)``: the bound's pass
    over :meth:`ImagePyramid.wide_halves` (blocks of 2 columns and `step_y` rows), its rows
    `win_y` at stride `step_y`."""
    h, w = pyr.shape[level]
    c = len(t)
    best_sum = np.empty(c, np.int32)
    bx = x.astype(np.float64)
    by = y.astype(np.float64)
    nw = -(-win // step)
    slack = -(-nw // _WIN_LANES) * _WIN_LANES
    win_y, step_y = (win, step) if wide is None else wide
    flat, H, Wh = pyr.flat_halves(level, slack) if wide is None else pyr.wide_halves(level, step_y, slack)
    if need is None:
        need = np.full(len(prepared.offsets) - 1, -1, np.int64)
    _refine_kernel(flat, H, Wh, h, w, t, x, y, np.lexsort((x, y)), win, step, win_y, step_y, prepared.fx, prepared.fy,
                   prepared.fo, prepared.offsets, prepared.width, prepared.height, np.asarray(need, np.int64),
                   best_sum, bx, by)
    return best_sum, bx, by


_SCREEN_TRIAL = 128  # candidates screened first; the rest only where most of them were dropped
_BOUND_ROWS = 12  # rows of the bound's blocks (its columns: 2)


def _screened(pyr, level, prepared, t, x, y, win, need):
    """:func:`refine` with a `need` (`win` > 5), candidates that cannot reach it dropped first.

    The two passes settle on a position within 2 pixels of the stride-2 window's, so inside
    ``[x - 2, x + win + 1]`` (and likewise in y).  Over the level's orientations spread over
    T + 1 columns and T + `_BOUND_ROWS` - 1 rows, a position's score is at least the T-spread
    score of every pixel of the block of 2 columns and `_BOUND_ROWS` rows it starts (the
    similarity of a set of orientations is that of its best, and the wider spread holds every
    orientation the T-spread holds anywhere in the block): a pass over those blocks from
    ``(x - 2, y - 2)`` (2 rows of 12 blocks for the 19-pixel window, each row one vector add per
    feature) bounds every position the passes can settle on, and a candidate whose bound stays
    below its need is dropped unsearched.  Candidates whose bound's window starts outside the
    image (a block there starts where the template does not fit) are searched as they are.  Where
    the first `_SCREEN_TRIAL` candidates were mostly kept (a textured photograph), the bound costs
    more than it saves and the others are searched as they are: the result is the same either way.
    """
    c = len(t)
    sums = np.full(c, -1, np.int32)
    bx = x.astype(np.float64)
    by = y.astype(np.float64)
    inside = (x >= 2) & (y >= 2)
    todo = np.flatnonzero(inside)
    keep = ~inside
    for i, part in enumerate((todo[:_SCREEN_TRIAL], todo[_SCREEN_TRIAL:])):
        if len(part) == 0:
            continue
        bound = _refine_pass(pyr, level, prepared, t[part], x[part] - 2, y[part] - 2, win + 4, 2, need,
                             wide=(win + 4, _BOUND_ROWS))[0]
        keep[part] = bound >= 0
        if i == 0 and keep[part].mean() > 0.5:
            keep[todo[_SCREEN_TRIAL:]] = True
            break
    j = np.flatnonzero(keep)
    if len(j):
        _, px, py = _refine_pass(pyr, level, prepared, t[j], x[j], y[j], win, 2)
        sx = np.round(px).astype(np.int64) - 2
        sy = np.round(py).astype(np.int64) - 2
        sums[j], bx[j], by[j] = _refine_pass(pyr, level, prepared, t[j], sx, sy, 5, 1, need)
    return sums, bx, by


def needed_sums(n_features, threshold):
    """Per template, the least summed similarity s whose score ``100 * s / (4 n)``, computed as
    :func:`search` computes it, reaches `threshold` (``(N,)`` int64; a template without features
    never scores: its need is out of reach)."""
    n = np.asarray(n_features, np.int64)
    safe = np.maximum(n, 1)
    s = np.maximum(np.floor(threshold / 100.0 * MAX_SIMILARITY * safe).astype(np.int64) - 2, 0)
    for _ in range(5):  # the score is monotone in s: step up to the first that passes
        s += 100.0 * s / (MAX_SIMILARITY * safe) < threshold
    return np.where(n > 0, s, np.int64(1) << 40)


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
    H, W = pyr.padded_shape[top]
    n_t = len(levels[top].offsets) - 1
    if n_t * (H // T) * (W // T) <= _MAX_HIT_SLOTS:
        hits, _ = _coarse_scores(pyr, levels[top], threshold)
    else:  # a huge image or database: the hits found in the dense sums (the same hits)
        hits = _hits_of_sums(_coarse_scores(pyr, levels[top])[0], levels[top].n_features, threshold)
    t, gy, gx, score, sums = _top_per_position(hits, levels[top].n_features, H // T, W // T,
                                               params.candidates_per_position)
    if len(t) > params.max_candidates:
        sel = np.argsort(-score, kind="stable")[: params.max_candidates]
        t, gy, gx, sums = t[sel], gy[sel], gx[sel], sums[sel]
    return t, gx * T, gy * T, sums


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
        # At level 0 a candidate below the threshold is dropped: its search may stop early.
        need = needed_sums(n0, threshold) if level == 0 else None
        sums, bx, by = refine(pyr, level, levels[level], t, x0, y0, win, need)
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
