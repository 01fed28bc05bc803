import numpy as np
import pytest

from tmpl.features import FeatureParams, extract_features, quantized_orientations, spread


def step_edge(angle_rad, size=64, colour=(200, 200, 200), bg=(30, 30, 30)):
    """An image whose intensity steps across a line through the centre; the gradient points along
    `angle_rad` (x right, y down)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(float) - (size - 1) / 2
    side = xx * np.cos(angle_rad) + yy * np.sin(angle_rad) > 0
    img = np.empty((size, size, 3), np.uint8)
    img[side] = colour
    img[~side] = bg
    return img


@pytest.mark.parametrize("b", range(8))
def test_planted_edge_orientation_lands_in_its_bin(b):
    angle = (b + 0.5) * np.pi / 8  # the centre of bin b
    bits, mag = quantized_orientations(step_edge(angle))
    inner = np.zeros_like(mag, bool)
    inner[8:-8, 8:-8] = True  # away from the image border, where the filters replicate pixels
    strong = bits[(mag > 100) & inner]
    assert strong.size > 20
    assert np.all(strong == (1 << b))


@pytest.mark.parametrize("b", [0, 3, 6])
def test_polarity_is_ignored(b):
    angle = (b + 0.5) * np.pi / 8
    bits_a, mag = quantized_orientations(step_edge(angle))
    bits_b, _ = quantized_orientations(step_edge(angle + np.pi))
    sel = mag > 100
    sel[:8], sel[-8:], sel[:, :8], sel[:, -8:] = False, False, False, False
    assert np.all(bits_a[sel] == bits_b[sel])


def test_strongest_colour_channel_decides():
    # Only the red channel carries the edge; a grey conversion would see a weak edge.
    img = step_edge(0.1, colour=(220, 40, 40), bg=(20, 40, 40))
    bits, mag = quantized_orientations(img)
    assert np.all(bits[8:-8, 8:-8][mag[8:-8, 8:-8] > 100] == 1)


def test_flat_and_noisy_regions_get_no_orientation(rng):
    flat = np.full((40, 40, 3), 128, np.uint8)
    assert not quantized_orientations(flat)[0].any()
    # Salt noise below the weak threshold after smoothing gives nothing; the 3x3 vote rejects
    # isolated orientations.
    noise = (128 + rng.integers(-2, 3, size=(40, 40, 3))).astype(np.uint8)
    assert quantized_orientations(noise)[0].sum() == 0


def test_features_are_scattered_strong_and_counted():
    img = np.zeros((120, 160, 3), np.uint8)
    mask = np.zeros((120, 160), bool)
    mask[20:100, 30:130] = True
    img[mask] = 180
    img[50:70, 60:100] = 90  # an inner edge
    params = FeatureParams(num_features=40)
    feats = extract_features(img, mask, params)
    assert feats.shape == (40, 3) and feats.dtype == np.int16
    _, mag = quantized_orientations(img, params)
    assert np.all(mag[feats[:, 1], feats[:, 0]] > params.strong_threshold)
    # On the silhouette (grown by a pixel) or inside it.
    assert np.all((feats[:, 0] >= 29) & (feats[:, 0] <= 130) & (feats[:, 1] >= 19) & (feats[:, 1] <= 100))
    # Spread out: the closest pair is far apart for 40 points on a 360-pixel rim + inner box.
    d = np.sqrt(((feats[:, None, :2] - feats[None, :, :2]).astype(float) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 5
    # Both the outer rim and the inner box get features.
    inner = (feats[:, 0] > 50) & (feats[:, 0] < 110) & (feats[:, 1] > 40) & (feats[:, 1] < 80)
    assert 0 < inner.sum() < 40
    # Their orientation bins agree with the image's quantised orientation there.
    bits, _ = quantized_orientations(img, params)
    assert np.all(bits[feats[:, 1], feats[:, 0]] == (1 << feats[:, 2].astype(np.uint8)))


def test_fewer_candidates_than_requested_returns_them_all():
    img = np.zeros((40, 40, 3), np.uint8)
    mask = np.zeros((40, 40), bool)
    mask[14:26, 14:26] = True
    img[mask] = 255
    feats = extract_features(img, mask, FeatureParams(num_features=500))
    assert 0 < len(feats) < 500


def test_spread_ors_forward_window():
    bits = np.zeros((8, 8), np.uint8)
    bits[4, 4] = 0b100
    bits[5, 6] = 0b001
    s = spread(bits, 3)
    assert s[4, 4] == 0b101 and s[2, 2] == 0b100 and s[3, 4] == 0b101
    assert s[5, 5] == 0b001 and s[1, 4] == 0  # 4 - 1 > 2: outside the window
    assert s[4, 5] == 0b001
