"""Load and validate a CAD part (STL, PLY, OBJ) in metres.

A CAD file carries no units; the caller says which (``mm`` by default, the CAD norm).  Every
problem with the file is an :class:`~tmpl.errors.InputError` naming the file and what was wrong.
"""

from __future__ import annotations

import hashlib
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError, input_file

__all__ = ["Part", "load_part", "UNITS", "SUPPORTED_SUFFIXES"]

UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
SUPPORTED_SUFFIXES = (".stl", ".ply", ".obj")
_MIN_SIZE_M, _MAX_SIZE_M = 5e-3, 5.0  # outside: a warning
_HARD_MIN_M, _HARD_MAX_M = 1e-4, 100.0  # outside: an error
_MAX_COORD_M = 1e3


@dataclass
class Part:
    """A validated part in its own frame (``obj``), in metres.

    Attributes
    ----------
    name : str
        The file's stem, used as the object's name in detections.
    path : pathlib.Path
    sha256 : str
        Hex digest of the file's bytes (provenance).
    units : str
        The units the file was read in (``mm``, ``cm`` or ``m``).
    mesh : trimesh.Trimesh
        Vertices in metres, in the object frame.
    """

    name: str
    path: Path
    sha256: str
    units: str
    mesh: object

    @property
    def diameter(self):
        """Largest distance between two vertices (m), as BOP defines a model's diameter.

        Over the convex hull's vertices when the mesh has many (more than 3000 of them are
        subsampled); a flat part (a sheet, a single triangle) has no 3-D hull, and then the
        vertices themselves are used.
        """
        from scipy.spatial.distance import pdist

        pts = np.unique(np.asarray(self.mesh.vertices, dtype=float), axis=0)
        if len(pts) > 3000:
            try:
                pts = np.asarray(self.mesh.convex_hull.vertices, dtype=float)
            except Exception:  # qhull: flat or degenerate point sets have no 3-D hull
                pass
        if len(pts) > 3000:
            pts = pts[np.linspace(0, len(pts) - 1, 3000).astype(int)]
        return float(pdist(pts).max()) if len(pts) > 1 else 0.0

    @property
    def has_colour(self):
        """Whether the mesh carries vertex colours or a texture of its own."""
        kind = getattr(self.mesh.visual, "kind", None)
        return kind in ("vertex", "texture", "face")

    def surface_samples(self, n=3000, seed=0):
        """`n` points spread uniformly (by area) over the surface (m, object frame), shape (n, 3)."""
        import trimesh

        pts, _ = trimesh.sample.sample_surface(self.mesh, n, seed=seed)
        return np.asarray(pts, dtype=float)

    def vertex_subsample(self, n=2000, seed=0):
        """Up to `n` points on the surface (m, object frame), shape (n, 3), for overlays and metrics."""
        verts = np.asarray(self.mesh.vertices)
        if len(verts) <= n:
            return verts.copy()
        rng = np.random.default_rng(seed)
        return verts[np.sort(rng.choice(len(verts), n, replace=False))]


def _sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_stl_bytes(path, data):
    """Refuse empty, truncated and non-STL files before trimesh guesses at them."""
    if len(data) == 0:
        raise InputError(f"{path}: file is empty")
    head = data[:512].lstrip().lower()
    if head.startswith(b"solid") and b"facet" in data[:4096].lower():
        text = data.decode("ascii", errors="replace").lower()
        if "endsolid" not in text[-4096:]:
            raise InputError(f"{path}: ASCII STL is truncated (no 'endsolid')")
        return
    if len(data) < 84:
        raise InputError(f"{path}: not an STL file ({len(data)} bytes, shorter than a binary STL header)")
    (n,) = struct.unpack("<I", data[80:84])
    expected = 84 + 50 * n
    if len(data) < expected:
        if _looks_like_text(data):
            raise InputError(f"{path}: not an STL file (text that is not ASCII STL)")
        raise InputError(f"{path}: binary STL is truncated: header says {n} triangles "
                         f"({expected} bytes), file has {len(data)} bytes")
    if n == 0:
        raise InputError(f"{path}: STL has no faces")


def _looks_like_text(data):
    sample = data[:4096]
    try:
        sample.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def text_name(name):
    """A file name as text that UTF-8 files (HDF5 attributes, JSON) can hold: itself, or, for a
    name whose bytes are not UTF-8 (Latin-1 from an old archive), those bytes escaped (``bl\\xf6ck``)."""
    import os

    try:
        name.encode("utf-8")
        return name
    except UnicodeEncodeError:
        return os.fsencode(name).decode("utf-8", "backslashreplace")


def _loadable(path, data):
    """What trimesh loads: the path, or the bytes already read where the path cannot be encoded
    (a file name that is not UTF-8, e.g. Latin-1 from an old archive: trimesh encodes it)."""
    import io

    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:
        return io.BytesIO(data)
    return path


def _check_extent(path, verts, units):
    """Refuse coordinates no part has: beyond 1 km from the origin, or a part larger than 100 m or
    smaller than 0.1 mm (computed without squaring, so 1e200 does not overflow)."""
    scale = UNITS[units]
    far = float(np.abs(verts).max()) * scale
    size = float((verts.max(0) - verts.min(0)).max()) * scale
    if far > _MAX_COORD_M:
        raise InputError(f"{path}: vertex coordinates reach {far:.3g} m in {units}, beyond the "
                         f"{_MAX_COORD_M:g} m a part can be from its origin")
    if not _HARD_MIN_M <= size <= _HARD_MAX_M:
        raise InputError(f"{path}: part is {size:.3g} m across in {units}; tmpl trains parts of "
                         f"{_HARD_MIN_M * 1000:g} mm to {_HARD_MAX_M:g} m (is --units right?)")


def load_part(path, units="mm"):
    """Load a CAD part and convert it to metres.

    Parameters
    ----------
    path : str or path-like
        An STL, PLY or OBJ file.
    units : {'mm', 'cm', 'm'}
        The unit the file's coordinates are in.

    Returns
    -------
    Part

    Raises
    ------
    InputError
        Missing or unreadable file, unsupported suffix, empty or truncated STL, text that is not a
        mesh, NaN/infinite vertices, no faces, unknown units, coordinates beyond 1 km, or a part
        smaller than 0.1 mm or larger than 100 m.

    Warns
    -----
    UserWarning
        When the part's size after conversion is below 5 mm or above 5 m.
    """
    import trimesh

    path = Path(path)
    if units not in UNITS:
        raise InputError(f"--units: expected one of {', '.join(UNITS)}, got {units!r}")
    if path.suffix.lower() not in SUPPORTED_SUFFIXES:
        raise InputError(f"{path}: unsupported model format {path.suffix!r} (expected STL, PLY or OBJ)")
    input_file(path, "model file")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"{path}: cannot read model file ({e.strerror})") from None
    if path.suffix.lower() == ".stl":
        _check_stl_bytes(path, data)
    elif len(data) == 0:
        raise InputError(f"{path}: file is empty")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mesh = trimesh.load(_loadable(path, data), file_type=path.suffix.lower()[1:], force="mesh", process=False)
    except Exception as e:  # trimesh raises many types on malformed files
        raise InputError(f"{path}: cannot parse mesh ({type(e).__name__}: {e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{path}: mesh has no faces")
    verts = np.asarray(mesh.vertices, dtype=float)
    if not np.all(np.isfinite(verts)):
        bad = int((~np.isfinite(verts).all(axis=1)).sum())
        raise InputError(f"{path}: {bad} vertex/vertices are NaN or infinite")
    if np.any(mesh.faces >= len(verts)) or np.any(mesh.faces < 0):
        raise InputError(f"{path}: faces index vertices that do not exist")
    _check_extent(path, verts, units)
    mesh.apply_scale(UNITS[units])
    if mesh.area <= 0:
        raise InputError(f"{path}: mesh has zero surface area (degenerate faces only)")
    part = Part(name=text_name(path.stem), path=path, sha256=_sha256(path), units=units, mesh=mesh)
    size = float(np.max(mesh.extents))
    if size < _MIN_SIZE_M or size > _MAX_SIZE_M:
        warnings.warn(f"{path}: part is {size * 1000:.1f} mm across after reading it in {units}; "
                      f"is --units right?", UserWarning, stacklevel=2)
    return part
