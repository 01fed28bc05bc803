"""The speed-tuned kernels give exactly what the straightforward code they replaced gave.

Each reference below is the definition written plainly in numpy (what the kernel computed before it
was tuned); the kernels must agree bit for bit, and a whole detection run with the references
patched in must return the same detections (boxes, scores, poses, verification shares) as the
tuned code.
"""

from __future__ import annotations

import numpy as np
import pytest

import tmpl.features as F
import tmpl.match as M
import tmpl.refine as RF
from tmpl.camera import DEFAULT_CAMERA
from tmpl.sim.scenes import between_pose, clutter, plant


def ref_strongest_channel(d, out_gx, out_gy, out_mag):
    """Per pixel the channel of largest squared magnitude (the first of equals), float32; `d` holds
    each channel's x and y derivatives, ``(2 C, H, W)``."""
    gx = np.moveaxis(d[0::2], 0, -1).astype(np.float32)
    gy = np.moveaxis(d[1::2], 0, -1).astype(np.float32)
    m = gx * gx + gy * gy
    c = np.argmax(m, axis=2)[..., None]
    out_gx[:] = np.take_along_axis(gx, c, 2)[..., 0]
    out_gy[:] = np.take_along_axis(gy, c, 2)[..., 0]
    out_mag[:] = np.sqrt(np.take_along_axis(m, c, 2)[..., 0].astype(np.float64)).astype(np.float32)


def ref_sobel_strongest(p, out_gx, out_gy, out_mag):
    """`tmpl.features._sobel_strongest` as first written: cv2.Sobel (3x3, borders replicated) per
    channel plane of `p` ``(C, H, W)``, then the strongest channel."""
    d = [F.cv2.Sobel(ch, F.cv2.CV_16S, dx, 1 - dx, ksize=3, borderType=F.cv2.BORDER_REPLICATE)
         for ch in p for dx in (1, 0)]
    ref_strongest_channel(np.stack(d), out_gx, out_gy, out_mag)


def ref_bins(gx, gy, bounds):
    """`tmpl.features._bin_of` over an image."""
    gx, gy = gx.astype(np.float64), gy.astype(np.float64)
    flip = (gy < 0) | ((gy == 0) & (gx < 0))
    gx, gy = np.where(flip, -gx, gx), np.where(flip, -gy, gy)
    return sum((bounds[k, 0] * gy - bounds[k, 1] * gx >= 0).astype(np.uint8) for k in range(7))


def ref_quantize(gx, gy, mag, weak, vote, out_bits):
    """3x3 majority vote (borders replicated): the most frequent bin, the lowest of equals, where it
    has at least `vote` of the 9 and the magnitude exceeds `weak`."""
    raw = np.pad(ref_bins(gx, gy, F._BOUNDS), 1, mode="edge")
    h, w = gx.shape
    counts = np.zeros((8, h, w), np.int32)
    for dy in range(3):
        for dx in range(3):
            win = raw[dy:dy + h, dx:dx + w]
            for b in range(8):
                counts[b] += win == b
    best = np.argmax(counts, axis=0)
    n = np.take_along_axis(counts, best[None], 0)[0]
    out_bits[:] = np.where((mag > weak) & (n >= vote), (1 << best).astype(np.uint8), 0)


def ref_refine_pass(pyr, level, prepared, t, x, y, win, step, need=None, wide=None):
    """Every window position of every candidate summed from the response maps directly; with
    `need`, a candidate whose best sum is below its template's need gets -1; `wide` ``(win_y,
    step_y)``: over the maps of the orientations spread over T + 1 columns and T + step_y - 1
    rows, `win_y` rows at stride `step_y`."""
    maps = pyr.maps[level]
    win_y, step_y = (win, step) if wide is None else wide
    if wide is not None:
        T = pyr.params.T_at(level)
        maps = M.response_maps(F.spread(pyr._padded[level], T + 1, T + step_y - 1))
    h, w = pyr.shape[level]
    best_sum = np.empty(len(t), np.int32)
    bx, by = x.astype(np.float64), y.astype(np.float64)
    for c in range(len(t)):
        k = slice(prepared.offsets[t[c]], prepared.offsets[t[c] + 1])
        fx, fy, fo = prepared.fx[k], prepared.fy[k], prepared.fo[k]
        sums = {}
        for iy in range(0, win_y, step_y):
            for ix in range(0, win, step):
                px, py = x[c] + ix, y[c] + iy
                if px < 0 or py < 0 or px + prepared.width[t[c]] > w or py + prepared.height[t[c]] > h:
                    continue
                sums[px, py] = int(maps[fo, py + fy, px + fx].sum())
        best_sum[c] = -1
        if sums:
            top = max(sums.values())
            at = np.array([p for p, s in sums.items() if s == top], float)
            best_sum[c], bx[c], by[c] = top, at[:, 0].mean(), at[:, 1].mean()
            if need is not None and top < need[t[c]]:
                best_sum[c] = -1
    return best_sum, bx, by


def ref_contour_hits(near, u, v, nu, nv, cos_t, sin_t, ou, ov, out, mean=np.mean):
    """The confirmed share with the bin pair from the angle itself (atan2), as before (`mean`:
    how the contour's mean is taken)."""
    import math

    h, w = near.shape
    cu, cv = mean(u), mean(v)
    for k in range(len(u)):
        x = min(max(int(round(cos_t * (u[k] - cu) - sin_t * (v[k] - cv) + ou)), 0), w - 1)
        y = min(max(int(round(sin_t * (u[k] - cu) + cos_t * (v[k] - cv) + ov)), 0), h - 1)
        a = math.degrees(math.atan2(sin_t * nu[k] + cos_t * nv[k], cos_t * nu[k] - sin_t * nv[k])) % 180.0
        lo = int(math.floor(a / 22.5 - 0.5))
        out[k] = (near[y, x] & ((1 << (lo % 8)) | (1 << ((lo + 1) % 8)))) != 0
    return out.sum() / len(u)


def ref_placement_shares(near, u, v, nu, nv, theta, ou, ov, fu, fv, mean=np.mean):
    """`tmpl.refine._placement_shares` over `ref_contour_hits`."""
    import math

    h, w = near.shape
    cu, cv = mean(u), mean(v)
    out = np.empty(len(theta))
    for i in range(len(theta)):
        c, s = math.cos(theta[i]), math.sin(theta[i])
        x, y = ou[i], ov[i]
        if math.isnan(x):
            ru = c * (u - cu) - s * (v - cv)
            rv = s * (u - cu) + c * (v - cv)
            x = -ru.min() + fu[i] * max(w - 1 - ru.max() + ru.min(), 0.0)
            y = -rv.min() + fv[i] * max(h - 1 - rv.max() + rv.min(), 0.0)
        out[i] = ref_contour_hits(near, u, v, nu, nv, c, s, x, y, np.empty(len(u), np.bool_), mean)
    return out


def ref_local_share(near, u, v, nu, nv, params, centre=None):
    """The local chance model as first written: shifts and turns built per call."""
    a = np.arange(8) * np.pi / 4
    r = params.perturb_px
    ou = np.r_[u.mean() + r * np.cos(a), u.mean(), u.mean()]
    ov = np.r_[v.mean() + r * np.sin(a), v.mean(), v.mean()]
    th = np.r_[np.zeros(8), np.radians([-params.perturb_deg, params.perturb_deg])]
    return float(RF._placement_shares(near, u, v, nu, nv, th, ou, ov, ou, ov).mean())


def ref_placement_draws(m):
    """The far chance model's placements drawn afresh at every call, as first written."""
    rng = np.random.default_rng(0)
    return rng.uniform(0, 2 * np.pi, m), rng.random(m), rng.random(m)


def _image(rng, shape=(157, 203)):
    img = clutter(rng)[: shape[0], : shape[1]]
    return np.ascontiguousarray(img)


@pytest.mark.parametrize("grey", [False, True])
def test_gradients_and_quantisation_equal_their_definitions(grey):
    rng = np.random.default_rng(3)
    img = _image(rng)
    if grey:
        img = np.ascontiguousarray(img[..., 1])
    gx, gy, mag = F.gradients(img, 7)
    # cv2.Sobel per channel, as the gradients were computed before cv2.spatialGradient
    dx = F.cv2.Sobel(F.cv2.GaussianBlur(img, (7, 7), 0, borderType=F.cv2.BORDER_REPLICATE), F.cv2.CV_16S, 1, 0,
                     ksize=3, borderType=F.cv2.BORDER_REPLICATE)
    dy = F.cv2.Sobel(F.cv2.GaussianBlur(img, (7, 7), 0, borderType=F.cv2.BORDER_REPLICATE), F.cv2.CV_16S, 0, 1,
                     ksize=3, borderType=F.cv2.BORDER_REPLICATE)
    if dx.ndim == 2:
        dx, dy = dx[..., None], dy[..., None]
    ref = [np.empty_like(gx) for _ in range(3)]
    ref_strongest_channel(np.stack([v for c in range(dx.shape[2]) for v in (dx[..., c], dy[..., c])]), *ref)
    for a, b in zip((gx, gy, mag), ref):
        assert np.array_equal(a, b)
    assert (mag > 10).mean() > 0.05  # the image has edges to vote on
    for vote in (3, 4, 5, 6, 9):  # a strict majority (Boyer-Moore) and the counting path
        got = F.quantize(gx, gy, mag, F.FeatureParams(vote=vote))
        want = np.empty_like(got)
        ref_quantize(gx, gy, mag, np.float32(10.0), vote, want)
        assert np.array_equal(got, want), vote
        assert got.any()


def test_refine_windows_equal_their_definition(trained):
    """Both passes of the level search (stride 2 over the column halves, stride 1), candidates at
    and past the image borders included."""
    from tmpl.detect import Detector

    rng = np.random.default_rng(4)
    det = Detector([trained.db])
    part = det.parts[0]
    pyr = M.ImagePyramid(_image(rng, (301, 397)), 2, part.feature_params, det.params.match)
    for level in (0, 1):
        h, w = pyr.shape[level]
        n = 60
        t = rng.integers(0, len(trained.db), n).astype(np.int64)
        lvl = part.levels[level]
        x = (rng.random(n) * (w - lvl.width[t] + 16)).astype(np.int64) - 12
        y = (rng.random(n) * (h - lvl.height[t] + 16)).astype(np.int64) - 12
        for win, step, wide in ((19, 2, None), (20, 2, None), (5, 1, None), (7, 1, None), (23, 2, (23, 12)),
                                (23, 2, (24, 2)), (5, 1, (9, 3))):
            got = M._refine_pass(pyr, level, part.levels[level], t, x, y, win, step, wide=wide)
            want = ref_refine_pass(pyr, level, part.levels[level], t, x, y, win, step, wide=wide)
            assert (want[0] >= 0).sum() > 10
            for a, b in zip(got, want):
                assert np.array_equal(a, b), (level, win, step, wide)


def _records(dets):
    return [(d.object, d.template_id, d.score, tuple(d.bbox), d.significance, d.R_cam_obj.tobytes(),
             d.t_cam_obj.tobytes(), None if d.R_cam_obj_refined is None else d.R_cam_obj_refined.tobytes(),
             None if d.t_cam_obj_refined is None else d.t_cam_obj_refined.tobytes(), d.verification,
             d.verification_significance, d.verified) for d in dets]


def test_detections_equal_those_of_the_reference_kernels(trained, part_stl, monkeypatch):
    """A planted scene detected with the tuned kernels and with the references patched in: the same
    detections, bit for bit (refined poses and verification included)."""
    from tmpl.cad import load_part
    from tmpl.detect import DetectParams, Detector
    from tmpl.render import Renderer

    db = trained.db
    rng = np.random.default_rng(7)
    part = load_part(part_stl)
    renderer = Renderer(part.mesh)
    try:
        T = between_pose(db, rng)
        img, _ = plant(renderer, T, DEFAULT_CAMERA, clutter(rng), rng)
    finally:
        renderer.close()
    params = DetectParams(threshold=70, top_k=5, keep_unverified=True)
    fast = _records(Detector([db], params).detect(img, DEFAULT_CAMERA))
    monkeypatch.setattr(F, "_sobel_strongest", ref_sobel_strongest)
    monkeypatch.setattr(M, "coarse_candidates", ref_coarse_candidates)
    monkeypatch.setattr(F, "_quantize", ref_quantize)
    monkeypatch.setattr(M, "_refine_pass", ref_refine_pass)
    monkeypatch.setattr(RF, "_contour_hits", ref_contour_hits)
    monkeypatch.setattr(RF, "_placement_shares", ref_placement_shares)
    monkeypatch.setattr(RF, "_projected_contour", RF._project_contour)  # no cache
    monkeypatch.setattr(RF, "_local_share", ref_local_share)
    monkeypatch.setattr(RF, "_placement_draws", ref_placement_draws)
    slow = _records(Detector([db], params).detect(img, DEFAULT_CAMERA))
    assert fast and any(r[-1] for r in fast)  # something refined and verified to compare
    assert fast == slow


def test_verification_equals_that_of_the_chance_models_as_first_written(trained, monkeypatch):
    """Every field of :func:`tmpl.refine.verify` (the chance shares, the local model, the lift)
    with the placements drawn once per count and the local shifts precomputed, against the same
    built afresh per call, at several template poses over a random image."""
    db = trained.db
    model = RF.ContourModel.from_db(db)
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (DEFAULT_CAMERA.height, DEFAULT_CAMERA.width, 3), dtype=np.uint8)
    img[100:300, 200:420] = 200  # a bright block: edges to confirm
    view = RF.CameraView.from_image(img, DEFAULT_CAMERA)
    poses = [np.r_[np.c_[db.R_cam_obj[i], db.t_cam_obj[i]], [[0, 0, 0, 1]]] for i in range(0, len(db), max(1, len(db) // 6))]
    params = [RF.RefineParams(), RF.RefineParams(verify_placements=9, perturb_px=2.0, perturb_deg=6.0)]
    fast = [RF.verify(model, view, T, p) for T in poses for p in params]
    monkeypatch.setattr(RF, "_local_share", ref_local_share)
    monkeypatch.setattr(RF, "_placement_draws", ref_placement_draws)
    slow = [RF.verify(model, view, T, p) for T in poses for p in params]
    assert any(np.isfinite(f.local) for f in fast)
    for f, g in zip(fast, slow):
        assert repr(f) == repr(g)


@pytest.mark.parametrize("shape", [(1, 9, 3), (9, 1, 3), (2, 2, 3), (3, 5), (480, 640, 3)])
def test_gradients_equal_per_channel_sobel_at_any_size(shape):
    """cv2.spatialGradient (both derivatives in one pass) gives cv2.Sobel's values, borders
    included, at degenerate sizes too."""
    img = np.random.default_rng(1).integers(0, 256, shape, dtype=np.uint8)
    gx, gy, mag = F.gradients(img, 3)
    smooth = F.cv2.GaussianBlur(img, (3, 3), 0, borderType=F.cv2.BORDER_REPLICATE)
    dx = F.cv2.Sobel(smooth, F.cv2.CV_16S, 1, 0, ksize=3, borderType=F.cv2.BORDER_REPLICATE).reshape(shape[:2] + (-1,))
    dy = F.cv2.Sobel(smooth, F.cv2.CV_16S, 0, 1, ksize=3, borderType=F.cv2.BORDER_REPLICATE).reshape(shape[:2] + (-1,))
    ref = [np.empty_like(gx) for _ in range(3)]
    ref_strongest_channel(np.stack([v for c in range(dx.shape[2]) for v in (dx[..., c], dy[..., c])]), *ref)
    for a, b in zip((gx, gy, mag), ref):
        assert np.array_equal(a, b)


def test_bin_pair_equals_the_angle_formula():
    """The verification's bin pair by cross products equals ``floor(degrees(atan2) % 180 / 22.5 -
    0.5)``: random directions, the axes (signed zeros too), and directions on and within 1e-15 to
    1e-6 radians of every boundary, turned as the random placements turn them."""
    import math

    rng = np.random.default_rng(0)
    a = list(rng.uniform(-np.pi, np.pi, 20000))
    for k in range(16):
        b = math.radians(11.25 + 22.5 * k)
        a += [b + s * d for d in (0.0, 1e-15, 1e-12, 1e-9, 1e-7, 1e-6) for s in (-1, 1)]
    dirs = [(math.sin(t), math.cos(t)) for t in a]
    dirs += [(0.0, 1.0), (0.0, -1.0), (-0.0, 1.0), (-0.0, -1.0), (1.0, 0.0), (-1.0, 0.0), (1.0, -0.0), (-1.0, -0.0)]
    for th in (0.0, 0.3, 2.0):
        c, s = math.cos(th), math.sin(th)
        for ny, nx in dirs:
            y, x = s * nx + c * ny, c * nx - s * ny
            want = int(math.floor((math.degrees(math.atan2(y, x)) % 180.0) / 22.5 - 0.5))
            assert RF._bin_pair(y, x, RF._PAIR_COS, RF._PAIR_SIN) == want, (y, x)


def ref_centred_3x3(bits):
    """The verification's neighbourhood as first written: a forward 3x3 spread moved one pixel
    down and right, the border rows and columns keeping their own."""
    s = F.spread(bits, 3)
    near = np.zeros_like(s)
    near[1:, 1:] = s[:-1, :-1]
    near[0, 1:] = s[0, :-1]
    near[1:, 0] = s[:-1, 0]
    near[0, 0] = s[0, 0]
    return near


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (6, 1), (2, 2), (3, 3), (37, 53)])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_near_3x3_equals_the_shifted_spread(shape, dtype):
    rng = np.random.default_rng(5)
    bits = (np.left_shift(1, rng.integers(0, 16 if dtype == np.uint16 else 8, shape))
            * (rng.random(shape) < 0.3)).astype(dtype)
    got = F.near_3x3(bits)
    assert got.dtype == dtype and np.array_equal(got, ref_centred_3x3(bits))


def test_signed_bits_equal_the_masked_shift():
    rng = np.random.default_rng(6)
    gx = rng.integers(-3, 4, (41, 67)).astype(np.float32)  # zeros on both axes: the fold's ties
    gy = rng.integers(-3, 4, (41, 67)).astype(np.float32)
    bits = (np.left_shift(1, rng.integers(0, 8, gx.shape)) * (rng.random(gx.shape) < 0.5)).astype(np.uint8)
    want = bits.astype(np.uint16)
    want[(gy < 0) | ((gy == 0) & (gx < 0))] <<= np.uint16(8)
    assert np.array_equal(F.signed_bits(bits, gx, gy), want)


def test_quantisation_of_a_dense_texture_equals_its_definition():
    """The counters-in-a-word vote against the plain count where nearly every pixel has a
    gradient (random texture) and at every strict-majority vote."""
    rng = np.random.default_rng(8)
    img = F.cv2.GaussianBlur(rng.integers(0, 256, (97, 131, 3), dtype=np.uint8), (3, 3), 0)
    gx, gy, mag = F.gradients(img, 3)
    for vote in (5, 6, 7, 8, 9):
        got = F.quantize(gx, gy, mag, F.FeatureParams(vote=vote))
        want = np.empty_like(got)
        ref_quantize(gx, gy, mag, np.float32(10.0), vote, want)
        assert np.array_equal(got, want), vote
        assert got.any()


def ref_coarse_candidates(pyr, levels, threshold, params):
    """Coarse candidates from the dense sums: the top k per position by a stable sort, then (when
    more) the best `max_candidates` by score."""
    top = len(levels) - 1
    T = params.T_at(top)
    sums = M.coarse_scores(pyr, levels[top]).astype(np.int64)
    n = levels[top].n_features.astype(np.float64)
    need = np.ceil(threshold / 100.0 * M.MAX_SIMILARITY * n - 1e-9)
    n_t, hs, ws = sums.shape
    out = []
    for p in range(hs * ws):
        gy, gx = divmod(p, ws)
        v = sums[:, gy, gx]
        ok = np.flatnonzero(v >= need)
        sc = v[ok] * (1.0 / n[ok])  # the mean similarity, rounded as the matcher rounds it
        for i in np.argsort(-sc, kind="stable")[: params.candidates_per_position]:
            out.append((ok[i], gy, gx, sc[i] * (100.0 / M.MAX_SIMILARITY), v[ok[i]]))
    if not out:
        return [np.zeros(0, np.int64)] * 4
    t, gy, gx, score, s = (np.array(a) for a in zip(*out))
    if len(t) > params.max_candidates:  # else in position order
        sel = np.argsort(-score, kind="stable")[: params.max_candidates]
        t, gx, gy, s = t[sel], gx[sel], gy[sel], s[sel]
    return t, gx * T, gy * T, s


@pytest.mark.parametrize("threshold", [0.0, 40.0, 60.0])
@pytest.mark.parametrize("dense", [False, True])
def test_coarse_candidates_equal_the_dense_definition(trained, threshold, dense, monkeypatch):
    """The hits kept beside the coarse sums give the candidates the dense sums give (the top k
    per position, ties by template, then the best `max_candidates` by a stable sort); `dense`:
    through the fallback for huge images (hits found in the dense sums)."""
    from tmpl.detect import Detector

    if dense:
        monkeypatch.setattr(M, "_MAX_HIT_SLOTS", 0)
    rng = np.random.default_rng(9)
    det = Detector([trained.db])
    part = det.parts[0]
    for params in (M.MatchParams(), M.MatchParams(candidates_per_position=2, max_candidates=40)):
        pyr = M.ImagePyramid(_image(rng, (203, 251)), 2, part.feature_params, params)
        got = M.coarse_candidates(pyr, part.levels, threshold, params)
        want = ref_coarse_candidates(pyr, part.levels, threshold, params)
        assert len(want[0]) > 0
        if threshold == 0 and params.max_candidates == 40:
            assert len(want[0]) == 40  # the cut by score exercised
        for a, b in zip(got, want):
            assert np.array_equal(a, b), threshold


def _level0_candidates(trained, seed, n, reach):
    """A random image's pyramid, the level-0 templates and `n` random candidates ``(t, x, y)``,
    their windows up to `reach` pixels past the image's left and top borders."""
    from tmpl.detect import Detector

    rng = np.random.default_rng(seed)
    det = Detector([trained.db])
    part = det.parts[0]
    pyr = M.ImagePyramid(_image(rng, (301, 397)), 2, part.feature_params, det.params.match)
    lvl = part.levels[0]
    h, w = pyr.shape[0]
    t = rng.integers(0, len(trained.db), n).astype(np.int64)
    x = (rng.random(n) * (w - lvl.width[t] + reach + 4)).astype(np.int64) - reach
    y = (rng.random(n) * (h - lvl.height[t] + reach + 4)).astype(np.int64) - reach
    return pyr, lvl, t, x, y


def test_window_search_with_a_need_equals_its_definition(trained):
    """With a need per template, the candidates that reach it keep their sums and positions,
    the others get -1 (the early stop drops only those)."""
    pyr, lvl, t, x, y = _level0_candidates(trained, 10, 300, 4)
    n = len(t)
    full = ref_refine_pass(pyr, 0, lvl, t, x, y, 5, 1)
    scores = 100.0 * full[0][full[0] >= 0] / (M.MAX_SIMILARITY * lvl.n_features[t][full[0] >= 0])
    # thresholds between scores and on one exactly (the boundary: a score equal to it passes)
    for thr in (float(np.percentile(scores, 30)) + 1e-6, float(np.percentile(scores, 80)) - 1e-6,
                float(np.sort(scores)[-5])):
        need = M.needed_sums(lvl.n_features, thr)
        got = M._refine_pass(pyr, 0, lvl, t, x, y, 5, 1, need)
        keep = full[0] >= need[t]
        assert 0 < keep.sum() < n, thr
        assert np.array_equal(got[0], np.where(keep, full[0], -1))
        for a, b in zip(got[1:], full[1:]):
            assert np.array_equal(a[keep], b[keep])
        score = 100.0 * full[0] / (M.MAX_SIMILARITY * lvl.n_features[t])
        assert np.array_equal(keep, score >= thr)  # the need is the threshold's, exactly


@pytest.mark.parametrize("shape", [(1, 1), (3, 2), (5, 7), (40, 65), (16, 256)])
def test_response_halves_equal_the_lut(shape):
    """The bitwise response maps equal cv2.LUT of the similarity table, every spread set included
    (the (16, 256) image holds each of the 256 sets in every column parity)."""
    assert M._BITWISE_LUT
    rng = np.random.default_rng(11)
    sp = rng.integers(0, 256, shape).astype(np.uint8)
    if shape == (16, 256):
        sp[:] = np.arange(256, dtype=np.uint8)[None]
        sp[1::2] = np.roll(sp[1::2], 1, axis=1)
    flat, H, Wh = M._response_halves(sp)
    got = flat[: 16 * H * Wh].reshape(2, 8, H, Wh)
    H, W = shape
    for o in range(8):
        full = M.LUT[o][sp]
        assert np.array_equal(got[0, o, :, : (W + 1) // 2], full[:, 0::2])
        assert np.array_equal(got[1, o, :, : W // 2], full[:, 1::2])
        assert not got[1, o, :, W // 2:].any()  # nothing past the last odd column
    assert not flat[16 * H * Wh:].any()


def test_pyramid_background_equals_the_map_moments():
    """The background from the spread sets' histogram equals the moments of the response maps."""
    rng = np.random.default_rng(12)
    for levels in (1, 2):
        pyr = M.ImagePyramid(_image(rng, (123, 181)), levels, F.FeatureParams(), M.MatchParams())
        h, w = pyr.shape[0]
        want = M.background_stats(pyr.maps[0], h, w)
        for a, b in zip(pyr.background, want):
            assert np.array_equal(a, b)
        assert want[0].max() > 0


@pytest.mark.parametrize("trial", [M._SCREEN_TRIAL, 4])
def test_screened_window_search_equals_the_unscreened(trained, monkeypatch, trial):
    """The level-0 search with a need, its candidates screened by the wide bound first, keeps
    exactly the candidates (sums and positions) the two passes alone keep at that need, candidates
    at and past the image borders included; with a short trial the screening stops early or goes
    on, the result alike."""
    monkeypatch.setattr(M, "_SCREEN_TRIAL", trial)
    pyr, lvl, t, x, y = _level0_candidates(trained, 13, 400, 20)
    n = len(t)
    plain = M.refine(pyr, 0, lvl, t, x, y, 19)
    scores = 100.0 * plain[0][plain[0] >= 0] / (M.MAX_SIMILARITY * lvl.n_features[t][plain[0] >= 0])
    for thr in (float(np.percentile(scores, 50)), float(np.percentile(scores, 97))):
        need = M.needed_sums(lvl.n_features, thr)
        got = M.refine(pyr, 0, lvl, t, x, y, 19, need)
        keep = plain[0] >= need[t]
        assert 0 < keep.sum() < n
        assert np.array_equal(got[0], np.where(keep, plain[0], -1)), thr
        for a, b in zip(got[1:], plain[1:]):
            assert np.array_equal(a[keep], b[keep])


# --- refinement and verification kernels (written without early returns, fused) ---------------

def ref_grad_at(gx, gy, x, y):
    """The bilinear gradient as first written (an early return outside the image)."""
    h, w = gx.shape
    if not (0.0 <= x <= w - 1.001 and 0.0 <= y <= h - 1.001):
        return 0.0, 0.0, False
    x0, y0 = int(x), int(y)
    ax, ay = x - x0, y - y0
    w00, w01, w10, w11 = (1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay
    gx, gy = gx[y0:y0 + 2, x0:x0 + 2].astype(float), gy[y0:y0 + 2, x0:x0 + 2].astype(float)  # in float64
    sx = w00 * gx[0, 0] + w01 * gx[0, 1] + w10 * gx[1, 0] + w11 * gx[1, 1]
    sy = w00 * gy[0, 0] + w01 * gy[0, 1] + w10 * gy[1, 0] + w11 * gy[1, 1]
    return float(sx), float(sy), True


def ref_edge_response(gx, gy, x, y, nu, nv, min_mag, cos_min, sign):
    import math

    sx, sy, inside = ref_grad_at(gx, gy, x, y)
    if not inside:
        return 0.0
    m = math.sqrt(sx * sx + sy * sy)
    r = sign * (sx * nu + sy * nv) if sign != 0 else abs(sx * nu + sy * nv)
    if m < min_mag or r < cos_min * m:
        return 0.0
    return r


def ref_project(p, q, R_bo, t_bo, R_cb, t_cb, K):
    """Point and normal -> base point, camera point, pixel, unit image normal, ok; as first written
    (numpy float64 scalars, the kernel's order of operations)."""
    import math

    def mv(R, x0, x1, x2):
        return (R[0, 0] * x0 + R[0, 1] * x1 + R[0, 2] * x2, R[1, 0] * x0 + R[1, 1] * x1 + R[1, 2] * x2,
                R[2, 0] * x0 + R[2, 1] * x1 + R[2, 2] * x2)

    b0, b1, b2 = mv(R_bo, p[0], p[1], p[2])
    b0, b1, b2 = b0 + t_bo[0], b1 + t_bo[1], b2 + t_bo[2]
    X, Y, Z = mv(R_cb, b0, b1, b2)
    X, Y, Z = X + t_cb[0], Y + t_cb[1], Z + t_cb[2]
    n0, n1, n2 = mv(R_cb, *mv(R_bo, q[0], q[1], q[2]))
    if Z < 1e-6:
        return b0, b1, b2, X, Y, Z, 0.0, 0.0, 0.0, 0.0, False
    u = K[0] * X / Z + K[2]
    v = K[1] * Y / Z + K[3]
    du = K[0] * (n0 * Z - X * n2) / (Z * Z)
    dv = K[1] * (n1 * Z - Y * n2) / (Z * Z)
    nn = math.sqrt(du * du + dv * dv)
    if nn < 1e-12:
        return b0, b1, b2, X, Y, Z, u, v, 0.0, 0.0, False
    return b0, b1, b2, X, Y, Z, u, v, du / nn, dv / nn, True


def _jitted_helpers():
    from numba import njit

    @njit
    def grad_at(gx, gy, x, y):
        return RF._grad_at(gx, gy, x, y)

    @njit
    def edge_response(gx, gy, x, y, nu, nv, min_mag, cos_min, sign):
        return RF._edge_response(gx, gy, x, y, nu, nv, min_mag, cos_min, sign)

    @njit
    def project(p, q, R_bo, t_bo, R_cb, t_cb, K):
        return RF._project(p, q, R_bo, t_bo, R_cb, t_cb, K)

    return grad_at, edge_response, project


def test_moving_edge_helpers_equal_their_definitions():
    """The select-written bilinear gradient, edge response and projection (no early return) give
    the floats of the early-return code they replaced: inside, on and past every border, NaN
    places, both polarities and none; points behind the camera and normals along the line of
    sight."""
    import math

    grad_at, edge_response, project = _jitted_helpers()
    rng = np.random.default_rng(20)
    gx = rng.integers(-300, 300, (23, 31)).astype(np.float32)
    gy = rng.integers(-300, 300, (23, 31)).astype(np.float32)
    h, w = gx.shape
    xs = list(rng.uniform(-2, w + 1, 3000)) + [0.0, w - 1.001, w - 1.0, -0.0, math.nan, -1e-300]
    ys = list(rng.uniform(-2, h + 1, 3000)) + [h - 1.001, 0.0, h - 1.0, 5.0, 3.0, math.nan]
    inside = 0
    for x, y in zip(xs, ys):
        got, want = grad_at(gx, gy, x, y), ref_grad_at(gx, gy, x, y)
        assert got == want, (x, y)
        inside += want[2]
        a = rng.uniform(0, 2 * math.pi)
        for sign in (0.0, 1.0, -1.0):
            for mm in (10.0, 150.0):
                g = edge_response(gx, gy, x, y, math.cos(a), math.sin(a), mm, 0.866, sign)
                assert g == ref_edge_response(gx, gy, x, y, math.cos(a), math.sin(a), mm, 0.866, sign), (x, y)
    assert 1000 < inside < 3000
    K = np.array([500.0, 510.0, 320.0, 240.0])
    R_cb, t_cb = np.linalg.qr(rng.normal(size=(3, 3)))[0], np.array([0.01, -0.02, 0.0])
    for k in range(3000):
        R_bo = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        t_bo = np.array([0.0, 0.0, rng.choice([0.5, -0.5, 0.0])])
        p, q = rng.normal(size=3) * 0.1, rng.normal(size=3)
        if k % 7 == 0:  # the normal along the line of sight: no image normal
            X = R_cb @ (R_bo @ p + t_bo) + t_cb
            q = R_bo.T @ (R_cb.T @ X)
        if k % 11 == 0:  # Z exactly 0
            t_bo = np.zeros(3)
            p = np.zeros(3)
            t_cb = np.zeros(3)
        got = project(p, q, R_bo, t_bo, R_cb, t_cb, K)
        want = ref_project(p, q, R_bo, t_bo, R_cb, t_cb, K)
        assert np.array_equal(np.array(got, float), np.array(want, float), equal_nan=True), k
        t_cb = np.array([0.01, -0.02, 0.0])


def ref_polarity_sign(P, Q, W, R_bo, t_bo, R_cb, t_cb, K, gx, gy, search, min_mag, cos_min):
    """The image's polarity vote as first written (its own kernel, the polar points projected and
    sampled again): each polar point votes with the sign of ``g . n`` of its strongest
    orientation-consistent edge within `search` pixels along its normal; +1 / -1 where the majority
    is at least a third of the voters, else 0."""
    import math

    votes, voters = 0, 0
    for k in range(len(P)):
        if not W[k]:
            continue
        _, _, _, _, _, _, u, v, nu, nv, ok = ref_project(P[k], Q[k], R_bo, t_bo, R_cb, t_cb, K)
        if not ok:
            continue
        best, s_best = 0.0, 0.0
        for i in range(-search, search + 1):
            sx, sy, inside = ref_grad_at(gx, gy, u + i * nu, v + i * nv)
            d = sx * nu + sy * nv
            m = math.sqrt(sx * sx + sy * sy)
            if inside and m >= min_mag and abs(d) >= cos_min * m and abs(d) > best:
                best, s_best = abs(d), d
        if s_best != 0.0:
            voters += 1
            votes += 1 if s_best > 0.0 else -1
    if 3 * abs(votes) < voters or voters == 0:
        return 0
    return 1 if votes > 0 else -1


def ref_correspond(P, Q, W, R_bo, t_bo, R_cb, t_cb, c_b, K, gx, gy, search, min_mag, cos_min):
    """The moving-edge search as first written, per point in Python over the references (the
    polarity vote first, :func:`ref_polarity_sign`, then every point projected and searched)."""
    sign = ref_polarity_sign(P, Q, W, R_bo, t_bo, R_cb, t_cb, K, gx, gy, min(search, 2), min_mag, cos_min)
    n = len(P)
    e, ok, polar = np.zeros(n), np.zeros(n, bool), np.zeros(n, bool)
    for k in range(n):
        pb0, pb1, pb2, X, Y, Z, u, v, nu, nv, good = ref_project(P[k], Q[k], R_bo, t_bo, R_cb, t_cb, K)
        if not good:
            continue
        pol = sign if W[k] else 0
        polar[k] = pol != 0
        r = [ref_edge_response(gx, gy, u + i * nu, v + i * nv, nu, nv, min_mag, cos_min, pol)
             for i in range(-search, search + 1)] + [0.0]
        best, i_best, r_lo, r_hi = 0.0, 0, 0.0, 0.0
        for j, i in enumerate(range(-search, search + 1)):
            if r[j] > best:
                best, i_best, r_lo, r_hi = r[j], i, (r[j - 1] if j else 0.0), r[j + 1]
        if best <= 0.0:
            continue
        den = r_lo - 2.0 * best + r_hi
        e[k] = i_best + (min(max(0.5 * (r_lo - r_hi) / den, -0.5), 0.5) if den < 0.0 else 0.0)
        ok[k] = True
    return e, ok, polar


def test_moving_edge_search_equals_its_definition():
    """The correspondence kernel's residuals, flags and polarity flags against the plain search,
    a contour projected over a blurred random image (edges of both polarities), partly outside."""
    import math

    rng = np.random.default_rng(21)
    img = F.cv2.GaussianBlur(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), (9, 9), 0)
    img[30:90, 40:120] = 230
    gx, gy, _ = F.gradients(img, 5)
    n = 150
    a = rng.uniform(0, 2 * math.pi, n)
    P = np.c_[0.05 * np.cos(a), 0.035 * np.sin(a), rng.normal(0, 0.003, n)]
    P[:10, 0] += 0.2  # some points past the image's border
    Q = np.c_[np.cos(a), np.sin(a), np.zeros(n)]
    W = rng.random(n) < 0.4
    K = np.array([300.0, 300.0, 80.0, 60.0])
    agree = 0
    for trial in range(6):
        R_bo = F.cv2.Rodrigues(rng.normal(0, 0.1, 3))[0]
        t_bo = np.array([rng.normal(0, 0.005), rng.normal(0, 0.005), 0.5])
        c_b = t_bo.copy()
        e, J, ok, pol = np.empty(n), np.empty((n, 6)), np.empty(n, np.bool_), np.empty(n, np.bool_)
        RF._correspond_kernel(P, Q, W, R_bo, t_bo, np.eye(3), np.zeros(3), c_b, K, gx, gy, 8, 10.0,
                              math.cos(math.radians(30.0)), math.nan, e, J, ok, pol)
        e_ref, ok_ref, pol_ref = ref_correspond(P, Q, W, R_bo, t_bo, np.eye(3), np.zeros(3), c_b, K, gx, gy, 8, 10.0,
                                                math.cos(math.radians(30.0)))
        assert np.array_equal(ok, ok_ref) and np.array_equal(e[ok], e_ref[ok])
        assert np.array_equal(pol[ok], pol_ref[ok])
        agree += ok.sum()
    assert agree > 200  # edges found to compare


def _edge_scene(rng, n=160):
    """A blurred random image with a bright rectangle (edges of both polarities) and its
    gradients; contour points along the rectangle's outline seen at 0.5 m (their normals
    outwards; jittered by up to 2 pixels), some moved past the image's border."""
    img = F.cv2.GaussianBlur(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), (9, 9), 0)
    img[30:90, 40:120] = 230
    gx, gy, _ = F.gradients(img, 5)
    s = rng.uniform(0, 1, n)
    side = np.arange(n) % 4
    hx, hy = 40 * 0.5 / 300, 30 * 0.5 / 300  # the rectangle's half sides (m) at 0.5 m, f = 300
    x = np.where(side < 2, np.where(side == 0, -hx, hx), (2 * s - 1) * hx)
    y = np.where(side < 2, (2 * s - 1) * hy, np.where(side == 2, -hy, hy))
    P = np.c_[x, y, np.zeros(n)] + rng.uniform(-0.003, 0.003, (n, 3))
    Q = np.c_[np.where(side < 2, np.where(side == 0, -1.0, 1.0), 0.0),
              np.where(side < 2, 0.0, np.where(side == 2, -1.0, 1.0)), np.zeros(n)]
    P[:10, 0] += 0.2  # past the image's border
    return gx, gy, P, Q


@pytest.mark.parametrize("search", [0, 1, 2, 3, 8])
def test_moving_edge_search_of_every_width_equals_its_definition(search):
    """The two-pass correspondence kernel (every point sampled once, the polarity vote from those
    samples) against the search with its own vote, at every search width (narrower than the vote's
    2 pixels too), with no polar point, all polar and some, points behind the camera and normals
    along the line of sight; residuals, Jacobian rows, flags and polarity flags; and the fixed
    offset of the tests (no search, no vote)."""
    import math

    rng = np.random.default_rng(30 + search)
    gx, gy, P, Q = _edge_scene(rng)
    n = len(P)
    K = np.array([300.0, 300.0, 80.0, 60.0])
    cos_min = math.cos(math.radians(30.0))
    found = polar_found = 0
    for trial in range(9):
        W = [np.zeros(n, bool), np.ones(n, bool), rng.random(n) < 0.4][trial % 3]
        R_bo = F.cv2.Rodrigues(rng.normal(0, 0.1, 3))[0]
        t_bo = np.array([rng.normal(0, 0.005), rng.normal(0, 0.005), 0.5])
        Pt, Qt = P.copy(), Q.copy()
        Pt[10:14, 2] = -0.6  # behind the camera
        X = R_bo @ Pt[14] + t_bo
        Qt[14] = R_bo.T @ X  # its normal along the line of sight: no image normal
        c_b = t_bo + rng.normal(0, 0.01, 3)
        args = (Pt, Qt, W, R_bo, t_bo, np.eye(3), np.zeros(3), c_b, K, gx, gy, search, 10.0, cos_min)
        e, J, ok, pol = np.empty(n), np.empty((n, 6)), np.empty(n, np.bool_), np.empty(n, np.bool_)
        RF._correspond_kernel(*args, math.nan, e, J, ok, pol)
        e_ref, ok_ref, pol_ref = ref_correspond(*args)
        assert np.array_equal(ok, ok_ref) and np.array_equal(e[ok], e_ref[ok]), trial
        assert np.array_equal(pol, pol_ref), trial  # (set where the point projects, edge or not)
        assert not ok[10:15].any()
        # the Jacobian rows: those of the plain expressions at each found point
        for k in np.flatnonzero(ok):
            pb0, pb1, pb2, Xc, Yc, Zc, _, _, nu, nv, _ = ref_project(Pt[k], Qt[k], R_bo, t_bo, np.eye(3), np.zeros(3), K)
            row = np.empty(6)
            RF._pose_row.py_func(-nu, -nv, Xc, Yc, Zc, K, np.eye(3), pb0 - c_b[0], pb1 - c_b[1], pb2 - c_b[2], row)
            assert np.array_equal(J[k], row), (trial, k)
        found += ok.sum()
        polar_found += (pol & ok).sum()
        # a fixed offset: every valid point placed there, none polar
        RF._correspond_kernel(*args, 0.25, e, J, ok, pol)
        valid = np.array([ref_project(Pt[k], Qt[k], R_bo, t_bo, np.eye(3), np.zeros(3), K)[-1] for k in range(n)])
        assert np.array_equal(ok, valid) and np.all(e[ok] == 0.25) and not pol.any()
    assert found > 400 and polar_found > 100  # edges found, polar ones matched with a sign


def ref_nearest_view(R_co, t_co, centre, vdirs, vdist, current, margin):
    """The nearest view's rule as first written (every view's key, its logarithm included)."""
    import math

    o = [-(R_co[0, j] * t_co[0] + R_co[1, j] * t_co[1] + R_co[2, j] * t_co[2]) - centre[j] for j in range(3)]
    d = math.sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2])
    best, k_best, k_cur = -1e300, 0, -1e300
    for i in range(len(vdist)):
        k = (vdirs[i, 0] * o[0] + vdirs[i, 1] * o[1] + vdirs[i, 2] * o[2]) / d - 0.01 * abs(math.log(vdist[i] / d))
        if k > best:
            best, k_best = k, i
        if i == current:
            k_cur = k
    if current >= 0 and best < k_cur + margin:
        return current
    return k_best


def test_nearest_view_kernel_equals_the_full_scan():
    """The nearest view skipping the logarithm of views that cannot win equals the scan of every
    key: random poses against a view sphere of repeated directions at several distances (equal
    keys: the first wins), with and without a current view (its hysteresis), the current view
    anywhere in the scan."""
    rng = np.random.default_rng(31)
    d = rng.normal(size=(60, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    vdirs = np.repeat(d, 4, axis=0)  # 4 distances per direction
    vdist = np.tile([0.3, 0.45, 0.67, 1.0], 60)
    vdirs = np.r_[vdirs, vdirs[:8]]  # exact duplicates: ties
    vdist = np.r_[vdist, vdist[:8]]
    centre = np.array([0.001, -0.002, 0.01])
    switched = 0
    for trial in range(3000):
        R = F.cv2.Rodrigues(rng.normal(0, 2.0, 3))[0]
        t = np.array([rng.normal(0, 0.05), rng.normal(0, 0.05), rng.uniform(0.2, 1.3)])
        current = int(rng.integers(-1, len(vdist)))
        margin = float(rng.choice([0.0, 0.003, 0.05]))
        got = RF._nearest_kernel(R, t, centre, vdirs, vdist, current, margin)
        assert got == ref_nearest_view(R, t, centre, vdirs, vdist, current, margin), trial
        switched += current >= 0 and got != current
    assert switched > 100  # the current view is left where another is better by the margin


def ref_bin_pair_count(ny, nx):
    """The bin pair by the count over all 8 boundaries, as first written."""
    import math

    fx, fy = nx, ny
    if fy < 0 or (fy == 0 and fx < 0):
        fx, fy = -fx, -fy
    tol = 1e-9 * (abs(fx) + abs(fy))
    c = 0
    for j in range(8):
        cr = RF._PAIR_COS[j] * fy - RF._PAIR_SIN[j] * fx
        if abs(cr) <= tol:
            return int(math.floor((math.degrees(math.atan2(ny, nx)) % 180.0) / 22.5 - 0.5))
        if cr > 0:
            c += 1
    return c - 1


def test_bin_pair_bisection_equals_the_full_count():
    """The bisection over the boundaries against the count over all 8, at random directions of
    random lengths, on and beside the boundaries, at zero and NaN."""
    import math

    rng = np.random.default_rng(22)
    a = list(rng.uniform(-np.pi, np.pi, 20000))
    for k in range(16):
        b = math.radians(11.25 + 22.5 * k)
        a += [b + s * d for d in (0.0, 1e-15, 1e-10, 1e-9, 1e-8) for s in (-1, 1)]
    r = 10 ** rng.uniform(-6, 3, len(a))
    cases = [(ri * math.sin(t), ri * math.cos(t)) for ri, t in zip(r, a)]
    cases += [(0.0, 0.0), (-0.0, 0.0), (math.nan, 1.0), (1.0, math.nan)]
    for ny, nx in cases:
        assert RF._bin_pair(ny, nx, RF._PAIR_COS, RF._PAIR_SIN) == ref_bin_pair_count(ny, nx), (ny, nx)


def test_fused_interior_shares_equal_the_polar_hits():
    """The interior shares of every placement in one pass (either polarity, and the better sign)
    against :func:`tmpl.refine._polar_hits` per sign, over a random signed edge map, axis-aligned
    normals (the fold's ties) included."""
    import math

    rng = np.random.default_rng(23)
    signed = (np.left_shift(1, rng.integers(0, 16, (60, 80))) * (rng.random((60, 80)) < 0.35)).astype(np.uint16)
    for n in (1, 9, 64):
        u, v = rng.uniform(-5, 85, n), rng.uniform(-5, 65, n)
        a = rng.uniform(0, 2 * math.pi, n)
        a[: n // 3] = rng.integers(0, 4, n // 3) * (math.pi / 2)
        nu, nv = np.cos(a), np.sin(a)
        nu[: n // 3], nv[: n // 3] = np.round(nu[: n // 3]), np.round(nv[: n // 3])
        cu, cv = float(u.mean()), float(v.mean())
        th = np.r_[0.0, rng.uniform(-0.2, 0.2, 10), math.pi / 2]
        ou, ov = cu + rng.normal(0, 3, 12), cv + rng.normal(0, 3, 12)
        free, polar = RF._interior_shares(signed, u, v, nu, nv, cu, cv, th, ou, ov)
        h = np.empty(n, np.bool_)
        for i in range(len(th)):
            c, s = math.cos(th[i]), math.sin(th[i])
            assert free[i] == RF._polar_hits(signed, u, v, nu, nv, 0.0, c, s, cu, cv, ou[i], ov[i], h)
            assert polar[i] == max(RF._polar_hits(signed, u, v, nu, nv, 1.0, c, s, cu, cv, ou[i], ov[i], h),
                                   RF._polar_hits(signed, u, v, nu, nv, -1.0, c, s, cu, cv, ou[i], ov[i], h))
        assert free.max() > 0 and polar.max() > 0


def ref_pixels(pc, nc, cam):
    """The projected contour's pixels and normals as first written (numpy, then the mask)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        z = pc[:, 2]
        u = cam.fx * pc[:, 0] / z + cam.cx
        v = cam.fy * pc[:, 1] / z + cam.cy
        du = cam.fx * (nc[:, 0] * z - pc[:, 0] * nc[:, 2]) / z ** 2
        dv = cam.fy * (nc[:, 1] * z - pc[:, 1] * nc[:, 2]) / z ** 2
        nn = np.maximum(np.hypot(du, dv), 1e-12)
        inside = (z > 0) & (u >= 0) & (v >= 0) & (u <= cam.width - 1) & (v <= cam.height - 1)
        return u[inside], v[inside], (du / nn)[inside], (dv / nn)[inside]


def test_projected_pixels_equal_the_numpy_expressions():
    """The projection kernel against the numpy expressions it replaced: points in front of,
    behind and on the camera's plane, inside, on and past the image's borders, normals along the
    line of sight (no image normal: the floor of 1e-12)."""
    cam = DEFAULT_CAMERA
    rng = np.random.default_rng(24)
    for n in (0, 1, 200):
        pc = np.c_[rng.normal(0, 0.3, n), rng.normal(0, 0.25, n), rng.uniform(-0.2, 1.0, n)]
        nc = rng.normal(size=(n, 3))
        if n > 10:
            pc[:5, 2] = 0.0
            nc[5:10] = pc[5:10]  # along the line of sight
            pc[10, :2] = [(0 - cam.cx) * pc[10, 2] / cam.fx, (cam.height - 1 - cam.cy) * pc[10, 2] / cam.fy]
        got = RF._pixels(pc, nc, float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy), cam.width, cam.height)
        want = ref_pixels(pc, nc, cam)
        for a, b in zip(got, want):
            assert np.array_equal(a, b)
        if n > 10:
            assert 20 < len(want[0]) < n


def test_local_placements_equal_their_definition():
    """The local chance model's placements, with and without the pose's own first, against the
    concatenations first written."""
    for p in (RF.RefineParams(), RF.RefineParams(perturb_px=2.0, perturb_deg=6.0)):
        for cu, cv in ((100.25, 200.5), (np.float64(3.1), np.float64(-7.0))):
            r = p.perturb_px
            ou = np.r_[cu + r * RF._SHIFT_COS, cu, cu]
            ov = np.r_[cv + r * RF._SHIFT_SIN, cv, cv]
            th = np.r_[np.zeros(8), np.radians([-p.perturb_deg, p.perturb_deg])]
            for a, b in zip(RF._local_placements(cu, cv, p), (th, ou, ov)):
                assert np.array_equal(a, b)
            for a, b in zip(RF._local_placements(cu, cv, p, own=True), (np.r_[0.0, th], np.r_[cu, ou], np.r_[cv, ov])):
                assert np.array_equal(a, b)


def test_distinct_points_equal_the_pair_matrices():
    """The distinctive points of two contours without the pair matrices, against the numpy
    definition over every pair, points on the radius and normals on the angle included."""
    import math

    rng = np.random.default_rng(25)
    for na, nb in ((1, 1), (40, 70), (300, 200)):
        ua, va = rng.uniform(0, 50, na), rng.uniform(0, 50, na)
        ub, vb = rng.uniform(0, 50, nb), rng.uniform(0, 50, nb)
        ub[: nb // 4] = np.round(ua[: nb // 4 % na + 1].repeat(nb)[: nb // 4]) + 2.0  # pairs on the radius
        aa, ab = rng.uniform(0, 2 * math.pi, na), rng.uniform(0, 2 * math.pi, nb)
        nua, nva, nub, nvb = np.cos(aa), np.sin(aa), np.cos(ab), np.sin(ab)
        for r, deg in ((2.0, 30.0), (5.0, 10.0), (0.5, 60.0)):
            cos_min = math.cos(math.radians(deg))
            d2 = (ua[:, None] - ub[None]) ** 2 + (va[:, None] - vb[None]) ** 2
            same = (d2 <= r ** 2) & (np.abs(nua[:, None] * nub[None] + nva[:, None] * nvb[None]) >= cos_min)
            oa, ob = np.empty(na, np.bool_), np.empty(nb, np.bool_)
            RF._distinct_points(ua, va, nua, nva, ub, vb, nub, nvb, float(r ** 2), cos_min, oa, ob)
            assert np.array_equal(oa, ~same.any(1)) and np.array_equal(ob, ~same.any(0))
        if na > 100:
            assert 0 < oa.sum() < na  # both kinds of points


def test_mean_distance_decision_equals_the_full_mean():
    """The near-symmetry test's chunked, early-ending decision against the mean of every
    distance, bounds just below, at and above the mean, chunks smaller than the cloud."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(26)
    p = rng.normal(size=(3000, 3))
    tree = cKDTree(p)
    for q in (p @ F.cv2.Rodrigues(np.array([0.0, 0.0, 0.05]))[0].T, rng.normal(size=(2500, 3)), p[:7] + 1e-3):
        mean = tree.query(q)[0].mean()
        for bound in (0.5 * mean, np.nextafter(mean, 0), mean, np.nextafter(mean, 1), 1.01 * mean, 2 * mean):
            for chunk in (1, 64, 4096):
                assert RF._mean_distance_within(tree, q, bound, chunk) == (mean <= bound), (bound, chunk)


def ref_spread(bits, T, T_y=None):
    """OR of the orientation bits over ``[x, x + T) x [y, y + T_y)`` (what lies past the image:
    none), pixel by pixel."""
    h, w = bits.shape
    ty = T if T_y is None else T_y
    out = np.zeros_like(bits)
    for y in range(h):
        for x in range(w):
            out[y, x] = np.bitwise_or.reduce(bits[y: y + ty, x: x + T], axis=None)
    return out


@pytest.mark.parametrize("shape", [(1, 1), (3, 2), (7, 5), (23, 41)])
def test_spread_by_doubling_equals_the_window_or(shape):
    """Spreading by doubling runs equals the OR over each pixel's window, windows longer than the
    image and of one pixel included."""
    rng = np.random.default_rng(14)
    bits = ((1 << rng.integers(0, 8, shape)) * (rng.random(shape) < 0.2)).astype(np.uint8)
    for T, T_y in ((1, None), (2, None), (5, None), (8, None), (6, 16), (3, 1), (9, 7), (70, 3)):
        assert np.array_equal(F.spread(bits, T, T_y), ref_spread(bits, T, T_y)), (T, T_y)


def ref_thin_edges(gx, gy, mag, min_mag, out):
    """`tmpl.refine._thin_edges` as first written (branches, pixel by pixel)."""
    import math

    h, w = mag.shape
    t1, t3 = math.tan(math.pi / 8), math.tan(3 * math.pi / 8)
    out[:] = 0
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            m = mag[y, x]
            if m < min_mag:
                continue
            ax, ay = gx[y, x], gy[y, x]
            if ay < 0 or (ay == 0 and ax < 0):
                ax, ay = -ax, -ay
            r = ay / max(abs(ax), 1e-12)
            if ax > 0:
                b = 0 if r < t1 else 1 if r < 1.0 else 2 if r < t3 else 3
            else:
                b = 7 - (0 if r <= t1 else 1 if r <= 1.0 else 2 if r <= t3 else 3)
            if r < t1:
                m1, m2 = mag[y, x - 1], mag[y, x + 1]
            elif r >= t3:
                m1, m2 = mag[y - 1, x], mag[y + 1, x]
            elif ax >= 0:
                m1, m2 = mag[y - 1, x - 1], mag[y + 1, x + 1]
            else:
                m1, m2 = mag[y - 1, x + 1], mag[y + 1, x - 1]
            if m >= m1 and m >= m2:
                out[y, x] = 1 << b


@pytest.mark.parametrize("shape", [(0, 0), (1, 1), (2, 5), (3, 3), (61, 83)])
def test_thin_edges_equal_the_branching_loop(shape):
    """The branch-free thin edges equal the loop they replaced: a blurred random image's gradients
    (magnitude ties between neighbours included) and integer gradients on every bin boundary
    (0, 45, 90 and 135 degrees exactly, both polarities, zeros)."""
    rng = np.random.default_rng(15)
    if shape[0] * shape[1]:
        img = F.cv2.GaussianBlur(rng.integers(0, 256, shape + (3,), dtype=np.uint8), (5, 5), 0)
        gx, gy, mag = F.gradients(img, 3)
    else:
        gx = gy = mag = np.zeros(shape, np.float32)
    edge = rng.choice(np.array([-8, -3, 0, 3, 8], np.float32), (2,) + shape)
    for a, b, m in ((gx, gy, mag), (edge[0], edge[1], np.hypot(edge[0], edge[1]).astype(np.float32))):
        got, want = np.empty(shape, np.uint8), np.empty(shape, np.uint8)
        RF._thin_edges(np.ascontiguousarray(a), np.ascontiguousarray(b), m, 4.0, got)
        ref_thin_edges(a, b, m, 4.0, want)
        assert np.array_equal(got, want)
    if shape == (61, 83):
        assert want.any()


@pytest.mark.parametrize("shape", [(17, 23), (45, 61), (90, 130), (131, 187)])
def test_coarse_hits_on_small_images_equal_the_dense_sums(trained, shape):
    """Where templates fit in few rows or nowhere (their features' runs then cover no position),
    the hits of the four-features-per-pass sums equal those of the dense sums, at thresholds where
    every position is a hit (0: those where a template does not fit, at sum 0, too) and above."""
    from tmpl.detect import Detector

    rng = np.random.default_rng(16)
    part = Detector([trained.db]).parts[0]
    pyr = M.ImagePyramid(_image(rng, shape), 2, part.feature_params, M.MatchParams())
    top = part.levels[-1]
    sums = M.coarse_scores(pyr, top)
    hs, ws = sums.shape[1:]
    fits = (hs - (top.height - 1) // 8 > 0) & (ws - (top.width - 1) // 8 > 0)
    for threshold in (0.0, 30.0, 60.0):
        (hit_pos, hit_val, n_hit), _ = M._coarse_scores(pyr, top, threshold)
        want_pos, want_val, want_n = M._hits_of_sums(sums, top.n_features, threshold)
        assert np.array_equal(n_hit, want_n), threshold
        for t in np.flatnonzero(n_hit):
            assert np.array_equal(hit_pos[t, : n_hit[t]], want_pos[t, : n_hit[t]])
            assert np.array_equal(hit_val[t, : n_hit[t]], want_val[t, : n_hit[t]])
    if shape == (90, 130):  # templates that fit in a few rows and templates that fit nowhere
        assert fits.any() and not fits.all()


@pytest.mark.parametrize("levels", [1, 2])
def test_linearized_memories_equal_the_linearized_response_maps(levels, monkeypatch):
    """The coarsest level's linear memories, made from the spread sets in one pass, equal
    ``linearize`` of its response maps (cv2.LUT of the table), zeros past each row's positions;
    and the table's path (a similarity table without the bitwise form) gives the same."""
    rng = np.random.default_rng(17)
    for shape in ((37, 45), (123, 181)):
        img = _image(rng, shape)
        pyr = M.ImagePyramid(img, levels, F.FeatureParams(), M.MatchParams())
        top = levels - 1
        T = M.MatchParams().T_at(top)
        lin = M.linearize(pyr.maps[top], T)
        L = lin.shape[-1]
        assert np.array_equal(pyr.lin_padded[..., :L], lin)
        assert not pyr.lin_padded[..., L:].any()
        assert lin.any()
        monkeypatch.setattr(M, "_BITWISE_LUT", False)
        assert np.array_equal(M.ImagePyramid(img, levels, F.FeatureParams(), M.MatchParams()).lin_padded,
                              pyr.lin_padded)
        monkeypatch.setattr(M, "_BITWISE_LUT", True)


def test_refinement_and_verification_from_threads_equal_the_serial_ones(trained):
    """The serial kernels release the GIL (nogil): refining and verifying the same poses from four
    threads at once, each with its own view of the same image, gives the floats of one thread
    (no kernel keeps state between calls), and the refinement kernel is compiled to release it."""
    from concurrent.futures import ThreadPoolExecutor

    import numba

    numba.get_num_threads()  # (starts numba's threading layer)
    if numba.threading_layer() == "workqueue":
        pytest.skip("numba's workqueue threading layer aborts on parallel kernels entered from two threads")
    db = trained.db
    model = RF.ContourModel.from_db(db)
    rng = np.random.default_rng(32)
    img = rng.integers(0, 256, (DEFAULT_CAMERA.height, DEFAULT_CAMERA.width, 3), dtype=np.uint8)
    img[100:300, 200:420] = 200
    poses = [np.r_[np.c_[db.R_cam_obj[i], db.t_cam_obj[i]], [[0, 0, 0, 1]]] for i in range(0, len(db), max(1, len(db) // 8))]

    def run(_):
        view = RF.CameraView.from_image(img, DEFAULT_CAMERA)
        out = []
        for T in poses:
            r = RF.refine_pose(model, [view], T)
            out.append((r.T_base_obj.tobytes(), r.iterations, r.n_inliers, repr(RF.verify(model, view, r.T_base_obj))))
        return out

    serial = run(None)
    with ThreadPoolExecutor(4) as ex:
        threaded = list(ex.map(run, range(8)))
    assert all(t == serial for t in threaded)
    assert any(s[2] > 0 for s in serial)  # correspondences found: the kernels ran
    for kernel in (RF._refine_level_kernel, RF._correspond_kernel, RF._placement_shares, RF._pixels):
        assert kernel.targetoptions.get("nogil") is True, kernel


def test_refine_params_checks_once_per_value_set_refuse_as_before():
    """RefineParams checks a set of values once (dataclasses.replace per hypothesis is then cheap),
    and still refuses every bad value after a good set has been seen: a share past 1, a bool for
    a count (True == 1 to a set, not to the checks), a number for the polarity flag; and every
    field its checks read is one the memo keys on."""
    from dataclasses import fields, replace

    from tmpl.errors import InputError

    good = RF.RefineParams(min_lift=0.5, min_interior_points=1)
    assert replace(good) == good
    for bad in ({"min_lift": 1.5}, {"min_interior_points": True}, {"polarity": 1}, {"chamfer_trunc_px": 0.0},
                {"min_lift": float("nan")}, {"start_scale": [0.1]}):
        with pytest.raises(InputError):
            replace(good, **bad)
        with pytest.raises(InputError):
            RF.RefineParams(**bad)
    for f in fields(RF.RefineParams):
        p = object.__new__(RF.RefineParams)
        for g in fields(RF.RefineParams):
            object.__setattr__(p, g.name, "bad" if g is f else g.default)
        try:
            p._check()
        except InputError:
            assert f.name in RF._CHECKED, f.name


def test_placement_shares_equal_the_contour_hits_per_placement():
    """The chance placements' shares (the mean, each point's offset and each turned point computed
    once per placement) against :func:`ref_placement_shares` per placement over the plain hits,
    the mean the kernel's own (numba's sum; numpy's pairwise sum may differ in the last bit):
    far placements (NaN: fitted into the image) and local ones, contours of 1 to 300 points, some
    larger than the image, some at its border."""
    from numba import njit

    nb_mean = njit(lambda a: a.mean())
    rng = np.random.default_rng(33)
    near = rng.integers(0, 256, (97, 131)).astype(np.uint8)
    h, w = near.shape
    for trial, n in enumerate((1, 2, 7, 60, 300, 300)):
        spread = (20.0, 150.0)[trial % 2]  # a contour smaller or larger than the image
        u = rng.uniform(0, w - 1, n) if trial < 5 else np.full(n, w - 1.0)  # the last along the border
        v = rng.normal(h / 2, spread, n)
        a = rng.uniform(0, 2 * np.pi, n)
        nu, nv = np.cos(a), np.sin(a)
        m = 16
        theta = np.r_[rng.uniform(0, 2 * np.pi, m), 0.0, -0.07, 0.07]
        ou = np.r_[np.full(m, np.nan), u.mean() + 3.0, u.mean(), u.mean()]
        ov = np.r_[np.full(m, np.nan), v.mean() - 3.0, v.mean(), v.mean()]
        fu, fv = rng.random(m + 3), rng.random(m + 3)
        got = RF._placement_shares(near, u, v, nu, nv, theta, ou, ov, fu, fv)
        assert np.array_equal(got, ref_placement_shares(near, u, v, nu, nv, theta, ou, ov, fu, fv, nb_mean)), n
        assert 0 < got.mean() < 1 or n < 3
