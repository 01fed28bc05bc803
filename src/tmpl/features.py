"""Hinterstoisser's colour-gradient (LINE-2D) features.

Pipeline (Hinterstoisser et al., "Gradient Response Maps for Real-Time Detection of Texture-Less
Objects", PAMI 2012, Sec. 3):

1. Gaussian smoothing, Sobel gradients on each colour channel; per pixel keep the channel with the
   largest gradient magnitude (eq. 3).
2. Quantise the orientation into 8 bins over [0, pi), ignoring polarity (22.5 degrees each).
3. Keep a pixel only if its magnitude exceeds a threshold and at least `vote` of the 9 pixels of its
   3x3 neighbourhood fall in the same bin (majority vote); it takes that bin.
4. Template features: strong gradients (a higher threshold, local maxima of magnitude) on and inside
   the silhouette, scattered over the template by farthest-point selection.

Orientation maps are returned as bit masks (``1 << bin``, 0 for none), the form that spreading
(OR over a T x T neighbourhood) works on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
from ._numba import njit, prange

__all__ = ["FeatureParams", "ContourParams", "quantized_orientations", "quantize", "gradients", "extract_features",
           "extract_contour", "spread", "near_3x3", "signed_bits", "N_BINS"]

N_BINS = 8


@dataclass(frozen=True)
class FeatureParams:
    """Gradient and feature-selection parameters (stored in every database).

    Attributes
    ----------
    blur_ksize : int
        Gaussian kernel size (odd, pixels) applied before the Sobel filter.
    weak_threshold : float
        Minimum gradient magnitude (Sobel 3x3 units on 8-bit images) for a pixel's orientation.
    strong_threshold : float
        Minimum magnitude for a template feature.
    vote : int
        Pixels of the 3x3 neighbourhood that must share the bin (of 9).
    num_features : int
        Features per template at pyramid level 0; level l takes ``num_features >> l`` (half as many
        per halving of the resolution, as OpenCV's LINE does).
    pyramid_levels : int
        Pyramid levels (level l is the image downsampled 2**l times).
    """

    blur_ksize: int = 7
    weak_threshold: float = 10.0
    strong_threshold: float = 55.0
    vote: int = 5
    num_features: int = 63
    pyramid_levels: int = 2

    def to_dict(self):
        return asdict(self)


@dataclass(frozen=True)
class ContourParams:
    """How the contour model of a training view is sampled (stored in every database).

    Attributes
    ----------
    n_points : int
        Silhouette points per view at most (farthest-point selection over the view's edge pixels
        that border the background).
    low, high : float
        Canny hysteresis thresholds (Sobel 3x3 units) on the render with its silhouette lifted
        (see :func:`extract_contour`): the silhouette always passes; a crease passes where the flat
        shading of the faces meeting there differs enough to show in an image.
    n_interior : int
        Interior (polar) points per view at most, besides the `n_points` of the silhouette.
    polar_px : int
        An edge is polar where the part lies this many pixels along its normal on both sides.
    """

    n_points: int = 128
    low: float = 60.0
    high: float = 120.0
    n_interior: int = 64
    polar_px: int = 2

    def to_dict(self):
        return asdict(self)


# Boundaries between the 8 bins over [0, 180) degrees: unit vectors at k * 22.5 degrees, k = 1..7.
_BOUNDS = np.array([[np.cos(k * np.pi / 8), np.sin(k * np.pi / 8)] for k in range(1, 8)])


@njit(cache=True, inline="always")
def _bin_of(gx, gy, bounds):
    """Orientation bin (0..7, polarity ignored) of the gradient (gx, gy), x right, y down."""
    if gy < 0 or (gy == 0 and gx < 0):
        gx, gy = -gx, -gy
    b = 0
    for k in range(7):
        # angle(g) >= k-th boundary  <=>  cross(boundary, g) >= 0, both in the upper half-plane
        if bounds[k, 0] * gy - bounds[k, 1] * gx >= 0:
            b += 1
    return b


@njit(cache=True, inline="always")
def _sobel_at(r0, r1, r2, xm, x, xp):
    """OpenCV's 3x3 Sobel derivatives (dx, dy), int32, of the rows above, at and below a pixel at
    columns xm, x, xp (the border replicated by the caller's choice of rows and columns)."""
    a0, a1, a2 = np.int32(r0[xm]), np.int32(r0[x]), np.int32(r0[xp])
    c0, c1, c2 = np.int32(r2[xm]), np.int32(r2[x]), np.int32(r2[xp])
    dx = (a2 - a0) + 2 * (np.int32(r1[xp]) - np.int32(r1[xm])) + (c2 - c0)
    dy = (c0 + 2 * c1 + c2) - (a0 + 2 * a1 + a2)
    return dx, dy


@njit(cache=True, inline="always")
def _strongest3(p, y0, y1, y2, xm, x, xp):
    """Of the three channels of `p` ``(3, H, W)``, the Sobel derivatives of the one of largest
    squared magnitude (the first of equals) and that squared magnitude."""
    x0, y0_ = _sobel_at(p[0, y0], p[0, y1], p[0, y2], xm, x, xp)
    x1, y1_ = _sobel_at(p[1, y0], p[1, y1], p[1, y2], xm, x, xp)
    x2, y2_ = _sobel_at(p[2, y0], p[2, y1], p[2, y2], xm, x, xp)
    m0, m1, m2 = x0 * x0 + y0_ * y0_, x1 * x1 + y1_ * y1_, x2 * x2 + y2_ * y2_
    s1 = m1 > m0
    bm, bx, by = (m1, x1, y1_) if s1 else (m0, x0, y0_)
    s2 = m2 > bm
    return (m2, x2, y2_) if s2 else (bm, bx, by)


@njit(cache=True, parallel=True, boundscheck=False, nogil=True)
def _sobel_strongest(p, out_gx, out_gy, out_mag):
    """Per pixel, OpenCV's 3x3 Sobel derivatives (borders replicated: ``cv2.Sobel(...,
    borderType=cv2.BORDER_REPLICATE)``'s values) of the channel with the largest magnitude (the
    first of equals): its (gx, gy) and magnitude.  `p` is ``(C, H, W)`` uint8, the channels as
    planes.  Squared magnitudes in int32: exact, as 3x3 Sobel responses of 8-bit images stay below
    2**24 squared and summed, so the float32 magnitudes are the correctly rounded roots."""
    nc, h, w = p.shape
    for y in prange(h):
        ya, yb = max(y - 1, 0), min(y + 1, h - 1)
        ogx, ogy, om = out_gx[y], out_gy[y], out_mag[y]
        if nc == 3:  # RGB: the interior columns in one vectorisable loop, the two borders apart
            for x in range(1, w - 1):
                bm, bx, by = _strongest3(p, ya, y, yb, x - 1, x, x + 1)
                ogx[x], ogy[x], om[x] = bx, by, np.sqrt(np.float32(bm))
            for x in (0, w - 1):
                if x >= 0:
                    bm, bx, by = _strongest3(p, ya, y, yb, max(x - 1, 0), x, min(x + 1, w - 1))
                    ogx[x], ogy[x], om[x] = bx, by, np.sqrt(np.float32(bm))
        else:
            for x in range(w):
                xm, xp = max(x - 1, 0), min(x + 1, w - 1)
                bx, by = _sobel_at(p[0, ya], p[0, y], p[0, yb], xm, x, xp)
                bm = bx * bx + by * by
                for c in range(1, nc):
                    gx, gy = _sobel_at(p[c, ya], p[c, y], p[c, yb], xm, x, xp)
                    m = gx * gx + gy * gy
                    if m > bm:
                        bm, bx, by = m, gx, gy
                ogx[x], ogy[x], om[x] = bx, by, np.sqrt(np.float32(bm))


@njit(cache=True, inline="always")
def _bin(gx, gy):
    """:func:`_bin_of` with the bounds `_BOUNDS`, read as a module constant (frozen into the
    kernel: faster than an argument read per pixel, 540 -> 341 us per 640x480 image in the
    one-hot pass as measured in session 9)."""
    return _bin_of(gx, gy, _BOUNDS)


@njit(cache=True, parallel=True, nogil=True)
def _quantize(gx, gy, mag, weak, vote, out_bits):
    h, w = gx.shape
    if 2 * vote <= 9:
        _quantize_counted(gx, gy, mag, weak, vote, out_bits)
        return
    # A bin reaching `vote` > 4.5 of the 9 is the only one: count every bin at once, one byte
    # counter per bin in a uint64 (1 << 8 b per pixel, summed over the 3x3 window: at most 9 per
    # counter, no carry), then add 128 - vote to each counter: its top bit is set exactly where it
    # reached `vote` (119 .. 136: no carry either).
    raw = np.empty((h, w), np.uint8)  # the bins (a uint8 pass: an eighth of one-hot words' memory)
    for y in prange(h):
        for x in range(w):
            raw[y, x] = _bin(gx[y, x], gy[y, x])
    lift = np.uint64((128 - vote) * 0x0101010101010101)
    one = np.uint64(1)
    for y in prange(h):
        r0, r1, r2 = raw[max(y - 1, 0)], raw[y], raw[min(y + 1, h - 1)]  # borders replicated
        col = np.empty(w, np.uint64)  # the one-hot words of the 3 rows, summed per column
        for x in range(w):
            col[x] = (one << np.uint64(8 * r0[x])) + (one << np.uint64(8 * r1[x])) + (one << np.uint64(8 * r2[x]))
        win = np.empty(w, np.uint64)  # the 3x3 sums of the row
        for x in range(1, w - 1):
            win[x] = col[x - 1] + col[x] + col[x + 1]
        win[0] = col[0] + col[0] + col[min(1, w - 1)]
        if w > 1:
            win[w - 1] = col[w - 2] + col[w - 1] + col[w - 1]
        mr, o = mag[y], out_bits[y]
        for x in range(w):
            m = ((win[x] + lift) >> np.uint64(7)) & np.uint64(0x0101010101010101)
            # byte b's bit to bit b: its product with 2 ** (56 - 7 b) lands on bit 56 + b, the
            # other products on bits of their own below 56 or past 63 (no carries)
            bits = np.uint8((m * np.uint64(0x0102040810204080)) >> np.uint64(56))
            o[x] = bits if mr[x] > weak else np.uint8(0)


@njit(cache=True, parallel=True, nogil=True)
def _quantize_counted(gx, gy, mag, weak, vote, out_bits):
    """`_quantize` for a vote of at most 4 of the 9: the most frequent bin, the lowest of equals."""
    h, w = gx.shape
    raw = np.empty((h, w), np.uint8)
    for y in prange(h):
        for x in range(w):
            raw[y, x] = _bin(gx[y, x], gy[y, x])
    for y in prange(h):
        r0, r1, r2 = raw[max(y - 1, 0)], raw[y], raw[min(y + 1, h - 1)]  # borders replicated
        mr, o = mag[y], out_bits[y]
        counts = np.zeros(8, np.int32)
        for x in range(w):
            o[x] = 0
            if mr[x] <= weak:
                continue
            xm, xp = max(x - 1, 0), min(x + 1, w - 1)
            counts[:] = 0
            for v in (r0[xm], r0[x], r0[xp], r1[xm], r1[x], r1[xp], r2[xm], r2[x], r2[xp]):
                counts[v] += 1
            b = 0
            for k in range(1, 8):
                if counts[k] > counts[b]:
                    b = k
            if counts[b] >= vote:
                o[x] = 1 << b


def _gradients(image, blur_ksize):
    """Per-pixel strongest-channel Sobel gradient: (gx, gy, magnitude), float32 (H, W) each.

    Gaussian blur, then OpenCV's 3x3 Sobel on every channel (borders replicated; the values of
    ``cv2.Sobel``, computed with the choice of channel in one pass, :func:`_sobel_strongest`),
    then the channel with the largest magnitude per pixel.
    """
    img = np.asarray(image)
    smooth = cv2.GaussianBlur(img, (blur_ksize, blur_ksize), 0, borderType=cv2.BORDER_REPLICATE)
    h, w = smooth.shape[:2]
    if smooth.ndim == 2:
        planes = smooth[None]
    else:
        planes = np.empty((smooth.shape[2], h, w), np.uint8)
        cv2.split(smooth, list(planes))  # into the planes (no copy after)
    gx = np.empty((h, w), np.float32)
    gy = np.empty((h, w), np.float32)
    mag = np.empty((h, w), np.float32)
    _sobel_strongest(np.ascontiguousarray(planes), gx, gy, mag)
    return gx, gy, mag


def gradients(image, blur_ksize):
    """Strongest-channel Sobel gradient of a blurred image (what orientations are quantised from).

    Parameters
    ----------
    image : ndarray, shape (H, W[, 3]), uint8
    blur_ksize : int
        Gaussian kernel size (odd).

    Returns
    -------
    gx, gy, magnitude : ndarray, shape (H, W), float32
        x right, y down; Sobel 3x3 units.
    """
    return _gradients(image, blur_ksize)


def quantized_orientations(image, params=FeatureParams()):
    """Quantised gradient orientations of an image.

    Parameters
    ----------
    image : ndarray, shape (H, W[, 3]), uint8
        RGB or grey.
    params : FeatureParams

    Returns
    -------
    bits : ndarray, shape (H, W), uint8
        ``1 << bin`` where the pixel has a reliable orientation, else 0.  Bin ``b`` covers
        orientations ``[b, b + 1) * 22.5`` degrees modulo 180 (x right, y down).
    magnitude : ndarray, shape (H, W), float32
        Gradient magnitude of the strongest channel.
    """
    gx, gy, mag = _gradients(image, params.blur_ksize)
    return quantize(gx, gy, mag, params), mag


def quantize(gx, gy, mag, params=FeatureParams()):
    """The orientation bits of :func:`quantized_orientations` from gradients already computed."""
    bits = np.empty(gx.shape, np.uint8)
    _quantize(gx, gy, mag, np.float32(params.weak_threshold), params.vote, bits)
    return bits


@njit(cache=True, nogil=True)
def _vote_at_kernel(gx, gy, ys, xs, vote, out):
    h, w = gx.shape
    counts = np.zeros(8, np.int32)
    for i in range(len(ys)):
        counts[:] = 0
        for yy in range(ys[i] - 1, ys[i] + 2):
            for xx in range(xs[i] - 1, xs[i] + 2):
                cy, cx = min(max(yy, 0), h - 1), min(max(xx, 0), w - 1)
                counts[_bin(gx[cy, cx], gy[cy, cx])] += 1
        b = 0
        for k in range(1, 8):
            if counts[k] > counts[b]:
                b = k
        out[i] = b if counts[b] >= vote else 255


def _vote_at(gx, gy, ys, xs, vote):
    """The 3x3 majority-vote bin at selected pixels, exactly as `quantized_orientations` gives it.

    Returns
    -------
    bins : ndarray of uint8, shape (M,)
        The winning bin, or 255 where fewer than `vote` neighbours agree.
    """
    out = np.empty(len(ys), np.uint8)
    _vote_at_kernel(gx, gy, ys.astype(np.int64), xs.astype(np.int64), vote, out)
    return out


def _scatter(xy, strength, n):
    """Farthest-point selection of `n` of the candidate points, strongest first.

    Parameters
    ----------
    xy : ndarray, shape (M, 2)
    strength : ndarray, shape (M,)
        Tie-breaker: among equally distant candidates the stronger wins.

    Returns
    -------
    idx : ndarray of int, shape (min(n, M),)
    """
    m = len(xy)
    if m <= n:
        return np.argsort(-strength, kind="stable")
    x = xy[:, 0].astype(np.float64)
    y = xy[:, 1].astype(np.float64)
    bias = 1e-3 * strength / max(float(strength.max()), 1e-9)
    chosen = np.empty(n, np.int64)
    chosen[0] = int(np.argmax(strength))
    d2 = (x - x[chosen[0]]) ** 2 + (y - y[chosen[0]]) ** 2
    tmp = np.empty_like(d2)
    for k in range(1, n):
        nxt = int(np.argmax(np.sqrt(d2, out=tmp) + bias))
        chosen[k] = nxt
        np.minimum(d2, (x - x[nxt]) ** 2 + (y - y[nxt]) ** 2, out=d2)
    return chosen


def extract_features(image, mask, params=FeatureParams(), num_features=None):
    """Template features of one rendered view at one pyramid level.

    Parameters
    ----------
    image : ndarray, shape (H, W[, 3]), uint8
        The rendered view (RGB), background black.
    mask : ndarray, shape (H, W), bool
        Where the part is.
    params : FeatureParams
    num_features : int, optional
        Overrides ``params.num_features``.

    Returns
    -------
    features : ndarray, shape (N, 3), int16
        ``(x, y, bin)`` per feature, pixel coordinates of `image`; ``N <= num_features`` (fewer when
        the view has fewer strong gradients).  Candidates lie on the silhouette (the mask grown by one
        pixel) or inside it, are local maxima of the gradient magnitude above the strong threshold,
        and have a reliable orientation; the orientation is the one `quantized_orientations` gives.
    """
    n = params.num_features if num_features is None else num_features
    dx, dy, mag = _gradients(image, params.blur_ksize)
    region = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    local_max = mag >= cv2.dilate(mag, np.ones((3, 3), np.uint8))
    ys, xs = np.nonzero(region & local_max & (mag > params.strong_threshold))
    bins = _vote_at(dx, dy, ys, xs, params.vote)
    ok = bins != 255
    ys, xs, bins = ys[ok], xs[ok], bins[ok]
    if len(xs) == 0:
        return np.zeros((0, 3), np.int16)
    idx = _scatter(np.stack([xs, ys], 1), mag[ys, xs], n)
    return np.stack([xs[idx], ys[idx], bins[idx]], axis=1).astype(np.int16)


def spread(bits, T, T_y=None):
    """OR the orientation bits over a T x T neighbourhood (Hinterstoisser eq. 4).

    Pixel ``(x, y)`` of the result holds every orientation present in
    ``[x, x + T) x [y, y + T)`` of the input (the window starts at the pixel, as in the paper and
    OpenCV), so a template feature matches an image orientation up to T - 1 pixels right or below.

    Parameters
    ----------
    bits : ndarray, shape (H, W), uint8
    T : int
    T_y : int, optional
        Rows spread over instead of T (``[y, y + T_y)``).

    Returns
    -------
    spread : ndarray, shape (H, W), uint8
    """
    out = bits.copy()
    _or_forward(out, T, 1)  # separable: OR along x, then along y
    _or_forward(out, T if T_y is None else T_y, 0)
    return out


def _or_forward(a, n, axis):
    """In place: ``a[i]`` = OR of ``a[i : i + n]`` along `axis` (what lies past the end: none),
    by doubling runs (``ceil(log2 n)`` passes, not ``n - 1``: a run of `have` ORed with itself
    moved by ``step <= have`` is the run of ``have + step``)."""
    m = a.shape[axis]
    have = 1
    while have < n:
        step = min(have, n - have)
        if step >= m:
            break
        if axis == 0:
            a[: m - step] |= a[step:]  # overlapping: numpy buffers it (the result of a copy)
        else:
            a[:, : m - step] |= a[:, step:]
        have += step


@njit(cache=True, inline="always")
def _or3(src, dst, n):
    """``dst[i]`` = OR of ``src[j]`` over ``[max(i - 1, 0), max(i - 1, 0) + 3)`` within ``[0, n)``."""
    if n == 1:
        dst[0] = src[0]
        return
    dst[0] = src[0] | src[1] | src[min(2, n - 1)]
    for i in range(1, n - 1):
        dst[i] = src[i - 1] | src[i] | src[i + 1]
    dst[n - 1] = src[n - 2] | src[n - 1]


@njit(cache=True, parallel=True, nogil=True)
def _near_3x3(bits, out):
    h, w = bits.shape
    rows = np.empty_like(bits)
    for y in prange(h):
        _or3(bits[y], rows[y], w)
    for y in prange(h):
        y0 = max(y - 1, 0)
        a, o = rows[y0], out[y]
        if y0 + 1 < h:
            b, c = rows[y0 + 1], rows[min(y0 + 2, h - 1)]
            for x in range(w):
                o[x] = a[x] | b[x] | c[x]
        else:
            o[:] = a


def near_3x3(bits):
    """The orientations within one pixel: ``out[y, x]`` ORs `bits` over rows
    ``[max(y - 1, 0), max(y - 1, 0) + 3)`` and columns likewise, within the image (the 3x3
    neighbourhood centred on the pixel; on the first row and column the window starts there).
    Equal to ``spread(bits, 3)`` moved one pixel down and right, the border rows and columns
    keeping their own (what verification confirms against), in one pass.

    Parameters
    ----------
    bits : ndarray, shape (H, W), uint8 or uint16

    Returns
    -------
    near : ndarray, shape (H, W), the dtype of `bits`
    """
    bits = np.ascontiguousarray(bits)
    out = np.empty_like(bits)
    if bits.size:
        _near_3x3(bits, out)
    return out


@njit(cache=True, parallel=True, nogil=True)
def _signed_bits(bits, gx, gy, out):
    h, w = bits.shape
    for y in prange(h):
        b, ax, ay, o = bits[y], gx[y], gy[y], out[y]
        for x in range(w):
            flip = (ay[x] < 0) | ((ay[x] == 0) & (ax[x] < 0))
            o[x] = np.uint16(b[x]) << np.uint16(8 if flip else 0)


def signed_bits(bits, gx, gy):
    """Orientation bits over 360 degrees: bit b of 8 (``1 << b``, the folded bin of
    :func:`quantize` and :func:`tmpl.refine.GradientPyramid.edge_orientations`) moved to bit
    b + 8 where the gradient points into the lower half-plane (``gy < 0``, or ``gy == 0`` and
    ``gx < 0``: the fold of :func:`_bin_of`).

    Parameters
    ----------
    bits : ndarray, shape (H, W), uint8
    gx, gy : ndarray, shape (H, W), float32

    Returns
    -------
    signed : ndarray, shape (H, W), uint16
    """
    out = np.empty(bits.shape, np.uint16)
    _signed_bits(np.ascontiguousarray(bits), np.ascontiguousarray(gx), np.ascontiguousarray(gy), out)
    return out


def extract_contour(colour, depth, camera, T_cam_obj, params=ContourParams()):
    """The contour model of one rendered view: its silhouette and crease points in 3-D.

    Edge pixels are Canny edges of the grey render plus 100 grey levels inside the silhouette, so
    that the silhouette always shows whatever the shading (kept unclipped, as 16-bit Sobel
    gradients: clipped to 8 bits, a bright part's faces all saturated at 255 and its holes and
    creases vanished from the model; the flange at 45 degrees kept 2 bolt-hole points of 128).
    Each kept pixel is lifted to 3-D at the front-most depth of its 3x3 neighbourhood (a
    silhouette pixel outside the mask takes its neighbour's; a depth edge takes the occluding
    side), and its 2-D edge normal (the gradient direction, which points to the brighter side) is
    lifted to the 3-D direction ``(n_x, n_y, 0)`` in the camera frame, which projects onto that
    normal at the point's depth.

    An edge whose both sides (``polar_px`` pixels along the normal either way) lie on the part is
    *polar*: the render says which side is brighter (the normal's side), a hole's near and far
    rims pointing opposite ways, and the refiner (:func:`tmpl.refine.refine_pose`) matches it only
    to an image edge of the same polarity (up to one sign per image: the lighting decides).  The
    silhouette borders the unknown background: its polarity is free.  The two are sampled apart,
    by farthest-point selection: at most ``n_points`` silhouette points (the outline that
    verification counts) and at most ``n_interior`` interior ones (the flange's bolt holes and
    notch, which alone fix its turn about its axis).

    Parameters
    ----------
    colour : ndarray, shape (H, W, 3), uint8
        The render.
    depth : ndarray, shape (H, W), float32
        Camera-frame z (m), 0 off the part.
    camera : tmpl.camera.Camera
        The camera the view was rendered with (a window's shifted camera is fine).
    T_cam_obj : ndarray, shape (4, 4)
    params : ContourParams

    Returns
    -------
    points : ndarray, shape (P, 3), float32
        Object frame, metres; ``P <= params.n_points + params.n_interior``, the silhouette's first.
    normals : ndarray, shape (P, 3), float32
        Unit edge normals, object frame.
    polar : ndarray, shape (P,), bool
        The edge's polarity is known: the part is brighter along +normal in an image (interior
        edges); False on the silhouette.
    """
    mask = depth > 0
    lifted = colour.astype(np.float32).mean(2) + np.float32(100.0) * mask
    dxf = cv2.Sobel(lifted, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    dyf = cv2.Sobel(lifted, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    dx, dy = np.rint(dxf).astype(np.int16), np.rint(dyf).astype(np.int16)  # |.| <= 4 * 355
    edges = cv2.Canny(dx, dy, params.low, params.high, L2gradient=True) > 0
    front = cv2.erode(np.where(mask, depth, np.float32(np.inf)).astype(np.float32), np.ones((3, 3), np.uint8))
    ys, xs = np.nonzero(edges & np.isfinite(front))
    empty = np.zeros((0, 3), np.float32)
    if len(xs) == 0:
        return empty, empty, np.zeros(0, bool)
    gx, gy = dxf[ys, xs].astype(np.float64), dyf[ys, xs].astype(np.float64)
    mag = np.hypot(gx, gy)
    nx, ny = gx / mag, gy / mag
    polar = _on_part(mask, xs, ys, nx, ny, params.polar_px)
    xy = np.stack([xs, ys], 1)
    outer, inner = np.flatnonzero(~polar), np.flatnonzero(polar)
    idx = np.r_[outer[_scatter(xy[outer], mag[outer], params.n_points)],
                inner[_scatter(xy[inner], mag[inner], params.n_interior)]].astype(np.int64)
    z = front[ys[idx], xs[idx]].astype(np.float64)
    nx, ny = nx[idx], ny[idx]
    u, v = _subpixel_edge(np.hypot(dxf, dyf), xs[idx], ys[idx], nx, ny)
    p_cam = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], 1)
    n_cam = np.stack([nx, ny, np.zeros(len(idx))], 1)
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    return ((p_cam - t) @ R).astype(np.float32), (n_cam @ R).astype(np.float32), polar[idx]


def _on_part(mask, xs, ys, nx, ny, reach):
    """Per edge pixel: the part's mask holds at every whole pixel from `reach` before it to `reach`
    after it along its normal (both sides of the edge are the part), ``(M,)`` bool."""
    h, w = mask.shape
    out = np.ones(len(xs), bool)
    for s in range(-reach, reach + 1):
        x = np.clip(np.rint(xs + s * nx).astype(np.int64), 0, w - 1)
        y = np.clip(np.rint(ys + s * ny).astype(np.int64), 0, h - 1)
        out &= mask[y, x]
    return out


def _subpixel_edge(mag, xs, ys, nx, ny):
    """Edge pixels moved along their normal to the peak of a parabola through the magnitude at
    -1, 0, +1 pixel (sampled bilinearly): the edge between two pixels, not on either."""
    def at(s):
        mx = (xs + s * nx).astype(np.float32).reshape(1, -1)
        my = (ys + s * ny).astype(np.float32).reshape(1, -1)
        return cv2.remap(mag, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0].astype(np.float64)

    lo, mid, hi = at(-1.0), at(0.0), at(1.0)
    den = lo - 2.0 * mid + hi
    off = np.where(den < 0, 0.5 * (lo - hi) / np.where(den < 0, den, -1.0), 0.0).clip(-0.5, 0.5)
    return xs + off * nx, ys + off * ny
