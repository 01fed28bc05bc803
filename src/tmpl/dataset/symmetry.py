"""A part's rotational symmetries, found from its mesh, for ``models_info.json``.

A rotation ``T_obj_obj`` about an axis through the part's centre is a symmetry when it maps the
surface onto itself: every query point (up to 1000 of the mesh's vertices and 1000 area-uniform surface samples), turned
by it, lies within ``tol`` (default 1% of the diameter) of the surface.  Distances to the surface are
measured point to triangle, to the faces near the point (found through a dense area-uniform sample of
the surface in a scipy cKDTree; trimesh's own closest-point query needs rtree, which tmpl does not
depend on).

Candidate axes are the principal axes of the surface's second moments about the centre and the axes
of the oriented bounding box.  About each axis: a *continuous* symmetry if turns by several unrelated
angles all pass; otherwise the *discrete* turns ``2 pi k / n`` (n up to 12) that pass.  Flips about
axes perpendicular to a continuous axis are found by the same test.  The discrete symmetries are then
closed under composition (a box's three half-turns), identity left out, as BOP lists them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..frames import exp_so3, rotation_angle

__all__ = ["SymmetryParams", "find_symmetries", "surface_deviation"]


@dataclass(frozen=True)
class SymmetryParams:
    """Parameters of :func:`find_symmetries`.

    Attributes
    ----------
    tol : float
        Largest surface deviation of a symmetry, in diameters.
    orders : tuple of int
        The discrete orders n tried about each axis (turns ``2 pi k / n``).
    continuous_angles : tuple of float
        Angles (rad) that must all pass for a continuous symmetry.
    n_query, n_surface : int
        Surface samples queried (and as many vertices at most) and the dense sample measured to.
    seed : int
    """

    tol: float = 0.01
    orders: tuple = (2, 3, 4, 5, 6, 8, 10, 12)
    continuous_angles: tuple = (0.1234, 0.7, 1.9, 2.71)
    n_query: int = 1000
    n_surface: int = 30000
    seed: int = 0


class _Surface:
    def __init__(self, mesh, params):
        import trimesh
        from scipy.spatial import cKDTree

        dense, self.faces = trimesh.sample.sample_surface(mesh, params.n_surface, seed=params.seed)
        self.triangles = np.asarray(mesh.triangles, float)
        query, _ = trimesh.sample.sample_surface(mesh, params.n_query, seed=params.seed + 1)
        verts = np.unique(np.asarray(mesh.vertices, float), axis=0)
        if len(verts) > params.n_query:
            verts = verts[np.random.default_rng(params.seed).choice(len(verts), params.n_query, replace=False)]
        self.tree = cKDTree(np.asarray(dense, float))
        self.query = np.concatenate([np.asarray(query, float), verts])
        self.centre = np.asarray(mesh.center_mass if mesh.is_watertight else mesh.centroid, float)
        self.reach = float(np.sqrt(mesh.area / params.n_surface))  # the dense sample's spacing

    def deviation(self, R, t=None, stop=np.inf):
        """Largest distance (m) from a query point turned by R about the centre (or moved by R, t) to
        the surface: to the nearest dense sample, and where that exceeds `stop` (without one: a fifth
        of the samples' spacing), exactly (point to triangle) to the faces of the 16 nearest samples;
        returns early, with a value above `stop`, once one point is farther than `stop`."""
        p = (self.query - self.centre) @ R.T + self.centre if t is None else self.query @ R.T + t
        d = self.tree.query(p, k=1)[0]
        # d is an upper bound of the true distance: only points above `stop` need the exact one
        far = np.nonzero(d > min(stop, 0.2 * self.reach) if np.isinf(stop) else d > stop)[0]
        far = far[np.argsort(-d[far])]
        for i in range(0, len(far), 256):
            d[far[i:i + 256]] = self._exact(p[far[i:i + 256]])
            if d[far[i:i + 256]].max() > stop:
                return float(d[far[i:i + 256]].max())
        return float(d.max())

    def _exact(self, p, k=16):
        from trimesh.triangles import closest_point

        _, idx = self.tree.query(p, k=k)
        faces = self.faces[idx]  # (m, k)
        tri = self.triangles[faces.reshape(-1)]
        q = closest_point(tri, np.repeat(p, k, axis=0))
        return np.linalg.norm(q - np.repeat(p, k, axis=0), axis=1).reshape(-1, k).min(axis=1)


def surface_deviation(mesh, T, params=SymmetryParams()):
    """Largest distance (m) from the surface turned by ``T`` (4, 4) to the surface (diagnostics)."""
    return _Surface(mesh, params).deviation(T[:3, :3], T[:3, 3])


def _candidate_axes(mesh, centre):
    """Unit axes to try, exact ones first: principal axes of inertia (a closed mesh), the object
    frame's axes, the oriented bounding box's, and the surface's second moments (any mesh)."""
    axes = list(np.asarray(mesh.principal_inertia_vectors, float)) if mesh.is_watertight else []
    axes += list(np.eye(3)) + list(np.asarray(mesh.bounding_box_oriented.primitive.transform)[:3, :3].T)
    pts = np.asarray(mesh.vertices, float) - centre
    axes += list(np.linalg.eigh(pts.T @ pts)[1].T)
    out = []
    for a in axes:
        a = a / np.linalg.norm(a)
        if all(abs(a @ b) < 0.9999 for b in out):
            out.append(a)
    return out


def _close_group(rots, continuous=(), max_size=120):
    """The rotations' closure under composition (identity first), one per class of rotations that
    differ by less than 1e-3 rad or by a turn about a continuous axis."""
    group = [np.eye(3)]

    def add(R):
        if not any(_same_modulo(R, G, continuous) for G in group):
            group.append(R)
            return True
        return False

    for R in rots:
        add(R)
    grew = True
    while grew and len(group) < max_size:
        grew = False
        for A in list(group):
            for B in list(group):
                grew |= add(A @ B)
    return group


def _same_modulo(A, B, continuous):
    """Whether A and B differ by a turn about a continuous axis (or not at all)."""
    D = A.T @ B
    return rotation_angle(D, np.eye(3)) < 1e-3 or any(np.linalg.norm(D @ a - a) < 1e-3 for a in continuous)


def find_symmetries(mesh, diameter, params=SymmetryParams()):
    """The rotational symmetries of a part.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Object frame, metres.
    diameter : float
        The part's diameter (m).
    params : SymmetryParams

    Returns
    -------
    discrete : ndarray, shape (S, 4, 4)
        ``T_obj_obj`` (m), identity excluded.
    continuous : list of (axis (3,), offset (3,) m)
        The line of each continuous symmetry: through `offset` along unit `axis`.
    """
    s = _Surface(mesh, params)
    tol = params.tol * diameter
    ok = lambda R: s.deviation(R, stop=tol) <= tol  # noqa: E731
    axes = _candidate_axes(mesh, s.centre)
    continuous, rots = [], []
    for a in axes:
        if ok(exp_so3(a * params.continuous_angles[0])) and all(ok(exp_so3(a * t)) for t in params.continuous_angles):
            continuous.append(a)
    for a in axes:
        if any(abs(a @ c) > 0.999 for c in continuous):
            continue
        for n in params.orders:
            if ok(exp_so3(a * (2 * np.pi / n))):
                rots.append(exp_so3(a * (2 * np.pi / n)))
    if len(continuous) > 1:  # turns about two axes: a sphere; BOP lists one axis (and flips)
        continuous = continuous[:1]
    discrete = []
    for R in _close_group(rots, continuous)[1:]:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = s.centre - R @ s.centre
        discrete.append(T)
    return np.array(discrete).reshape(-1, 4, 4), [(a, s.centre.copy()) for a in continuous]
