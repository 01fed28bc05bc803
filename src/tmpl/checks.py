"""Validators for values that come from users: JSON fields, HDF5 attributes, CLI options.

Each takes the value as it came (any JSON type), a ``where`` naming it for the message
("cam.json: fx", "--gate"), and returns it canonicalised or raises :class:`~tmpl.errors.InputError`
with one line.  Numbers must be finite and inside a sane range: a boundary that lets NaN, infinity,
``true`` or 1e200 through only moves the failure to a traceback (or a silent wrong answer) deeper down.

The sane ranges of the cell's geometry live here, once:

- ``MAX_TRANSLATION_M``: no pose of a part, camera or hand lies farther than 1 km from its frame's
  origin (a robot cell is metres; anything beyond is a unit or file error).
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from .errors import InputError

__all__ = ["MAX_TRANSLATION_M", "number", "integer", "finite_array", "rigid", "mapping"]

MAX_TRANSLATION_M = 1e3


def _describe(value, limit=60):
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def number(value, where, lo=-math.inf, hi=math.inf, lo_open=False, hi_open=False):
    """A finite real number (not a bool, not a string) in ``[lo, hi]`` (ends open where asked).

    Returns
    -------
    float
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise InputError(f"{where}: expected a number, got {_describe(value)}")
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"{where}: expected a finite number, got {v!r}")
    if v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi):
        raise InputError(f"{where}: expected a number in {'(' if lo_open else '['}{lo:g}, {hi:g}"
                         f"{')' if hi_open else ']'}, got {v:g}")
    return v


def integer(value, where, lo=-math.inf, hi=math.inf):
    """An integer (a JSON integer or an integral float like 640.0; not a bool, not "640") in
    ``[lo, hi]``."""
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise InputError(f"{where}: expected an integer, got {_describe(value)}")
    v = int(value)
    if v < lo or v > hi:
        raise InputError(f"{where}: expected an integer in [{lo:g}, {hi:g}], got {v}")
    return v


def finite_array(value, shape, where):
    """A float64 array of exactly `shape` with finite entries (from nested JSON lists of numbers)."""
    if isinstance(value, (str, bytes, dict, bool)) or value is None:
        raise InputError(f"{where}: expected numbers of shape {shape}, got {_describe(value)}")
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{where}: expected numbers of shape {shape}, got {_describe(value)}") from None
    if a.shape != tuple(shape):
        raise InputError(f"{where}: expected shape {tuple(shape)}, got {a.shape}")
    if not _all_numbers(value):
        raise InputError(f"{where}: expected numbers, got {_describe(value)}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}: contains NaN or infinite values")
    return a


def _all_numbers(value):
    """Every leaf of nested lists is a real number (not a bool, not a string such as "0.5", which
    NumPy would convert)."""
    if isinstance(value, (list, tuple)):
        return all(_all_numbers(v) for v in value)
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "iuf"
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def rigid(value, where, tol=1e-4):
    """A 4x4 rigid transform: finite, rotation within `tol`, last row [0 0 0 1], translation within
    ``MAX_TRANSLATION_M``.  Returns float64 (4, 4)."""
    from .frames import check_rigid

    T = finite_array(value, (4, 4), where)
    try:
        check_rigid(T, where, tol)
    except ValueError as e:
        raise InputError(str(e)) from None
    translation(T[:3, 3], where)
    return T


def translation(t, where):
    """Refuse a translation (3,) farther than ``MAX_TRANSLATION_M`` from the origin; returns it."""
    t = np.asarray(t, dtype=float)
    big = float(np.abs(t).max(initial=0.0))  # first, so that the norm cannot overflow
    n = big if big > MAX_TRANSLATION_M else float(np.linalg.norm(t))
    if n > MAX_TRANSLATION_M:
        raise InputError(f"{where}: translation of {n:.3g} m is beyond the {MAX_TRANSLATION_M:g} m "
                         f"a cell spans (units?)")
    return t


def mapping(value, where, what="a JSON object"):
    """`value` itself when it is a dict, else an InputError naming `where`."""
    if not isinstance(value, dict):
        raise InputError(f"{where}: expected {what}, got {type(value).__name__} {_describe(value, 30)}")
    return value
