"""Images: reading PNG and JPEG files (also BMP, TIFF, PPM) as RGB or grey uint8, and validating
image arrays (:func:`as_rgb`, used by the detector on every frame).

Decoded with Pillow rather than OpenCV: Pillow reads the header first, so an image's size is known
(and capped, :data:`MAX_PIXELS`) before a byte of pixels is allocated, and it reports every damage
(truncated data, bad chunks) as an exception instead of printing libpng's or libjpeg's own lines
on stderr, as ``cv2.imread`` does.  Pillow decodes a PNG cut short after its last pixel row
without complaint, so PNGs are also verified (chunk checksums up to a whole IEND chunk).  Every
failure is one :class:`~tmpl.errors.InputError` line.  Pixels are the same as OpenCV's (checked
for PNG and JPEG: both use libpng and libjpeg-turbo).
"""

from __future__ import annotations

import warnings

import numpy as np

from .errors import InputError, input_file, one_line

__all__ = ["read_image", "as_rgb", "MAX_PIXELS", "FORMATS"]

MAX_PIXELS = 1 << 26
"""Largest image read (67 megapixels: 8192 x 8192): a detection needs several bytes per pixel and
orientation, so a header claiming 10^10 pixels is refused before decoding."""

FORMATS = ("PNG", "JPEG", "MPO", "BMP", "TIFF", "PPM")


def read_image(path):
    """Read an image file as validated uint8 RGB ``(H, W, 3)`` or grey ``(H, W)``.

    16-bit images keep their upper 8 bits; palette, grey+alpha, CMYK and other modes are converted
    to RGB; an alpha channel is dropped.  EXIF orientation is not applied (pixels as stored).

    Raises
    ------
    InputError
        Missing, not an image, damaged or truncated, larger than MAX_PIXELS, or an unsupported pixel
        type; the message names the file.
    """
    from PIL import Image

    path = input_file(path, "image")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                _check_header(path, im)
                arr = _pixels(path, im)
            if im.format == "PNG":
                _check_png_complete(path)
    except InputError:
        raise
    except Image.DecompressionBombError:
        raise InputError(f"{path}: image is larger than {MAX_PIXELS} pixels") from None
    except Exception as e:  # the decoder's damage reports: OSError, SyntaxError, ValueError, EOFError...
        raise InputError(f"{path}: not a readable image (expected PNG or JPEG; {one_line(e)})") from None
    try:
        return as_rgb(arr)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None


def as_rgb(image):
    """Validate an image and return it as contiguous uint8 (H, W, 3) RGB or (H, W) grey.

    Accepts (H, W), (H, W, 1), (H, W, 3) RGB and (H, W, 4) RGBA; uint16 is scaled to 8 bits.
    """
    img = np.asarray(image)
    if img.size == 0 or img.ndim not in (2, 3) or min(img.shape[:2]) < 8:
        raise InputError(f"image: expected (H, W[, 3]) with H, W >= 8, got shape {img.shape}")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InputError(f"image: expected uint8 or uint16 pixels, got {img.dtype}")
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[..., 0]
        elif img.shape[2] == 4:
            img = img[..., :3]
        elif img.shape[2] != 3:
            raise InputError(f"image: expected 1, 3 or 4 channels, got {img.shape[2]}")
    return np.ascontiguousarray(img)


def _check_header(path, im):
    if im.format not in FORMATS:
        raise InputError(f"{path}: unsupported image format {im.format} (expected PNG or JPEG)")
    w, h = im.size
    if w * h > MAX_PIXELS:
        raise InputError(f"{path}: image header says {w}x{h} pixels, more than the {MAX_PIXELS} tmpl reads")


_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def _check_png_complete(path):
    """A PNG whose pixels decoded may still be cut short (its last checksums, its end chunk):
    check every chunk's CRC up to IEND, and that IEND is whole."""
    from PIL import Image

    with Image.open(path) as im:
        im.verify()
    with open(path, "rb") as f:
        f.seek(0, 2)
        f.seek(max(0, f.tell() - 64))
        if _IEND not in f.read():
            raise InputError(f"{path}: not a readable image (PNG is truncated: no end chunk)")


def _pixels(path, im):
    """The decoded pixels: uint8 L/RGB/RGBA, or uint16 grey."""
    im.load()
    if im.mode in ("L", "RGB", "RGBA"):
        return _packed(im)
    if im.mode.startswith("I;16") or im.mode == "I":
        a = np.asarray(im)
        return np.clip(a, 0, 65535).astype(np.uint16)
    if im.mode in ("1", "LA"):
        return np.asarray(im.convert("L"))
    if im.mode == "F":
        raise InputError(f"{path}: floating-point pixels are not supported (expected 8 or 16 bits)")
    return np.asarray(im.convert("RGB"))


def _packed(im):
    """A loaded L, RGB or RGBA image's pixels as a read-only uint8 ``(H, W[, C])`` array: the bytes
    of ``Image.tobytes()`` (Pillow's raw packer), packed in one piece.

    ``np.asarray(im)`` takes the same bytes from ``tobytes()``, which packs them in 64 KiB pieces
    and joins them: for a 640x480 RGB image 0.9 ms of a JPEG read's 2.3 (the decode 1.3), here
    0.2.  Where Pillow lacks its raw encoder (a private name), ``np.asarray``."""
    from PIL import Image

    w, h = im.size
    channels = len(im.getbands())
    if w == 0 or h == 0:
        return np.asarray(im)
    try:
        encoder = Image._getencoder(im.mode, "raw", im.mode)
    except AttributeError:
        return np.asarray(im)
    encoder.setimage(im.im, (0, 0, w, h))
    chunks = []
    while True:  # as Image.tobytes does, with room for every row at once (one call where it works)
        _, err, data = encoder.encode(w * h * channels + 64)
        chunks.append(data)
        if err:
            break
    if err < 0:
        raise OSError(f"encoder error {err} packing the pixels")
    data = chunks[0] if len(chunks) == 1 else b"".join(chunks)
    shape = (h, w) if channels == 1 else (h, w, channels)
    return np.frombuffer(data, np.uint8).reshape(shape)
