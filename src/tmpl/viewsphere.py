"""Sample the viewing sphere: icosphere viewpoints x distances x in-plane rotations -> poses.

Viewpoints are the vertices of an icosahedron subdivided `level` times (Hinterstoisser et al.,
PAMI 2012, Sec. 5.1): 12, 42, 162, 642, ... vertices on the unit sphere.  The camera sits at
``centre + distance * viewpoint`` in the object frame and looks at the part's centre, with the
object's +z axis pointing up in the image (for views down the z axis, +y points down); an in-plane
rotation then turns the camera about its optical axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .frames import exp_so3

__all__ = ["ViewSet", "icosphere_viewpoints", "angular_spacing", "look_at_pose", "sample_views",
           "inplane_angles", "default_distances"]


def icosphere_viewpoints(level, hemisphere="upper"):
    """Unit viewpoint directions (object frame) of a subdivided icosahedron.

    Parameters
    ----------
    level : int
        Subdivision level, >= 0.  The full sphere has ``10 * 4**level + 2`` vertices.
    hemisphere : {'upper', 'full'}
        'upper' keeps viewpoints with z >= 0 (cameras above the part's xy plane).

    Returns
    -------
    dirs : ndarray, shape (V, 3)
        Unit vectors, in a fixed deterministic order.
    """
    import trimesh

    if level < 0:
        raise ValueError(f"subdivision level must be >= 0, got {level}")
    verts = np.asarray(trimesh.creation.icosphere(subdivisions=int(level), radius=1.0).vertices)
    verts = verts / np.linalg.norm(verts, axis=1, keepdims=True)
    if hemisphere == "upper":
        verts = verts[verts[:, 2] >= -1e-9]
    elif hemisphere != "full":
        raise ValueError(f"hemisphere: expected 'upper' or 'full', got {hemisphere!r}")
    return verts


def angular_spacing(dirs):
    """Angle (rad) from each viewpoint to its nearest neighbour, shape (V,)."""
    c = np.clip(dirs @ dirs.T, -1.0, 1.0)
    np.fill_diagonal(c, -1.0)
    return np.arccos(c.max(axis=1))


def inplane_angles(step_deg, range_deg):
    """In-plane rotation angles (rad) covering ``[-range, +range]`` in steps of `step_deg`.

    ``range_deg >= 180`` covers the full circle without repeating 360 == 0.
    """
    if step_deg <= 0:
        raise ValueError(f"in-plane step must be positive, got {step_deg}")
    if range_deg >= 180:
        n = max(1, int(round(360.0 / step_deg)))
        return np.deg2rad(np.arange(n) * 360.0 / n - 180.0 + (180.0 if n == 1 else 0.0))
    k = int(np.floor(range_deg / step_deg + 1e-9))
    return np.deg2rad(np.arange(-k, k + 1) * step_deg)


def look_at_pose(direction, distance, inplane, centre=np.zeros(3)):
    """Camera pose looking at `centre` from ``centre + distance * direction``.

    Parameters
    ----------
    direction : array_like, shape (3,)
        Unit viewpoint direction in the object frame.
    distance : float
        Camera-to-centre distance (m).
    inplane : float
        Rotation of the camera about its optical axis (rad).
    centre : array_like, shape (3,)
        The point looked at (object frame, m); it lands on the optical axis.

    Returns
    -------
    R_cam_obj : ndarray, shape (3, 3)
    t_cam_obj : ndarray, shape (3,)
        OpenCV camera (x right, y down, z forward); ``R_cam_obj @ centre + t_cam_obj == [0, 0, distance]``.
    """
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    z = -d
    up = np.array([0.0, 0.0, 1.0])
    if abs(d @ up) > 0.999:
        up = np.array([0.0, -1.0, 0.0]) if d[2] > 0 else np.array([0.0, 1.0, 0.0])
    y = -(up - (up @ z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R_obj_cam = np.stack([x, y, z], axis=1) @ exp_so3([0.0, 0.0, inplane])
    R_cam_obj = R_obj_cam.T
    C = np.asarray(centre, dtype=float) + distance * d
    return R_cam_obj, -R_cam_obj @ C


def default_distances(radius, camera, fractions=(0.5, 0.42, 0.35, 0.29, 0.24)):
    """Distances (m) at which the part's bounding sphere spans the given shares of the image.

    Parameters
    ----------
    radius : float
        Bounding-sphere radius of the part (m).
    camera : tmpl.camera.Camera
    fractions : sequence of float
        Shares of ``min(width, height)`` the part's diameter should span.
    """
    f = 0.5 * (camera.fx + camera.fy)
    side = min(camera.width, camera.height)
    return [float(f * 2.0 * radius / (fr * side)) for fr in fractions]


@dataclass
class ViewSet:
    """Every template view: poses and the indices that produced them.

    Attributes
    ----------
    R_cam_obj : ndarray, shape (N, 3, 3)
    t_cam_obj : ndarray, shape (N, 3)
        Metres.
    viewpoint_index, distance_index, inplane_index : ndarray of int32, shape (N,)
    viewpoints : ndarray, shape (V, 3)
        Unit directions, object frame.
    distances : ndarray, shape (D,)
        Metres.
    inplane : ndarray, shape (I,)
        Radians.
    """

    R_cam_obj: np.ndarray
    t_cam_obj: np.ndarray
    viewpoint_index: np.ndarray
    distance_index: np.ndarray
    inplane_index: np.ndarray
    viewpoints: np.ndarray
    distances: np.ndarray
    inplane: np.ndarray

    def __len__(self):
        return len(self.t_cam_obj)


def sample_views(level, distances, inplane_step_deg, inplane_range_deg, hemisphere="upper",
                 centre=np.zeros(3)):
    """All views, ordered distance-major, then viewpoint, then in-plane rotation.

    Returns
    -------
    ViewSet
    """
    dirs = icosphere_viewpoints(level, hemisphere)
    angles = inplane_angles(inplane_step_deg, inplane_range_deg)
    distances = np.asarray(distances, dtype=float)
    if distances.ndim != 1 or len(distances) == 0 or np.any(distances <= 0):
        raise ValueError(f"distances must be positive metres, got {distances.tolist()}")
    R, t, vi, di, ii = [], [], [], [], []
    for d_idx, dist in enumerate(distances):
        for v_idx, d in enumerate(dirs):
            for i_idx, a in enumerate(angles):
                Rc, tc = look_at_pose(d, dist, a, centre)
                R.append(Rc); t.append(tc); vi.append(v_idx); di.append(d_idx); ii.append(i_idx)
    return ViewSet(np.array(R), np.array(t), np.array(vi, np.int32), np.array(di, np.int32),
                   np.array(ii, np.int32), dirs, distances, angles)
