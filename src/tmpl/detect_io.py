"""Reading an image file for detection: PNG or JPEG, colour or grey, as tmpl's RGB uint8."""

from __future__ import annotations

from pathlib import Path

from .errors import InputError

__all__ = ["read_image"]


def read_image(path):
    """Read a PNG/JPEG as RGB (or grey) uint8; InputError when it cannot be read."""
    import cv2

    from .detect import as_rgb

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: image not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise InputError(f"{path}: not a readable image (expected PNG or JPEG)")
    if img.ndim == 3 and img.shape[2] >= 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    try:
        return as_rgb(img)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
