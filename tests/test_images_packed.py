"""read_image's one-piece packing of the decoded pixels (:func:`tmpl.images._packed`) gives the
pixels of ``np.asarray`` on the same Pillow image exactly, for every mode it serves and for JPEG and
PNG files (a speed change: the pixels must not move)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from tmpl.images import _packed, read_image


@pytest.mark.parametrize("mode, channels", [("L", 1), ("RGB", 3), ("RGBA", 4)])
@pytest.mark.parametrize("size", [(8, 8), (641, 479), (1031, 77)])
def test_packed_equals_asarray(mode, channels, size):
    rng = np.random.default_rng(sum(size) + channels)
    w, h = size
    arr = rng.integers(0, 256, (h, w, channels) if channels > 1 else (h, w), dtype=np.uint8)
    im = Image.fromarray(arr, mode)
    out = _packed(im)
    ref = np.asarray(im)
    assert out.dtype == np.uint8 and out.shape == ref.shape and np.array_equal(out, ref)
    assert np.array_equal(out, arr)
    assert not out.flags.writeable  # as np.asarray's view of Pillow's bytes


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
@pytest.mark.parametrize("grey", [False, True])
def test_read_image_pixels_are_pillows(tmp_path, suffix, grey):
    """A decoded file's pixels are those np.asarray reads from Pillow (what read_image returned
    before the packing changed)."""
    rng = np.random.default_rng(3)
    y, x = np.mgrid[0:480, 0:640]
    base = (np.sin(x / 17.0) * 90 + np.cos(y / 11.0) * 60 + 128).astype(np.uint8)
    arr = base if grey else np.dstack([base, base[::-1], rng.integers(0, 256, base.shape, dtype=np.uint8)])
    path = tmp_path / f"img{suffix}"
    Image.fromarray(arr).save(path)
    with Image.open(path) as im:
        ref = np.asarray(im)
    out = read_image(path)
    assert out.shape == ref.shape and np.array_equal(out, ref)
