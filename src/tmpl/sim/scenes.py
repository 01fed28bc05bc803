"""Planted-target scenes: a part rendered at a known pose over clutter, with noise and occlusion.

Used by the detection tests and benchmarks; the ground truth is the pose that was rendered.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..frames import make_T
from ..viewsphere import icosphere_viewpoints, look_at_pose

__all__ = ["clutter", "between_pose", "plant", "mask_bbox"]


def clutter(rng, h=480, w=640):
    """A cluttered background: ellipses, polygons and lines of random colours on a flat field."""
    img = np.empty((h, w, 3), np.uint8)
    img[:] = rng.integers(40, 200, 3)
    for _ in range(60):
        col = tuple(int(c) for c in rng.integers(0, 256, 3))
        kind = rng.integers(3)
        if kind == 0:
            c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            ax = (int(rng.integers(5, 50)), int(rng.integers(5, 50)))
            cv2.ellipse(img, c, ax, float(rng.uniform(0, 180)), 0, 360, col, -1)
        elif kind == 1:
            pts = rng.normal(size=(int(rng.integers(3, 6)), 2)) * rng.uniform(8, 40) + rng.integers(0, [w, h])
            cv2.fillPoly(img, [pts.astype(np.int32)], col)
        else:
            p0 = rng.integers(0, [w, h])
            p1 = p0 + rng.integers(-120, 120, 2)
            cv2.line(img, tuple(int(v) for v in p0), tuple(int(v) for v in p1), col, int(rng.integers(1, 4)))
    return img


def between_pose(db, rng, off_axis=0.12):
    """A pose between the database's template poses: a viewpoint halfway between two neighbouring
    viewpoints, an in-plane angle between two steps, a distance between the trained ones, and the
    part moved off the optical axis by up to `off_axis` of its distance."""
    dirs = icosphere_viewpoints(db.meta["sampling"]["level"], db.meta["sampling"]["sphere"])
    i = int(rng.integers(len(dirs)))
    c = dirs @ dirs[i]
    c[i] = -2
    j = int(np.argmax(c))
    d = dirs[i] + dirs[j]
    d /= np.linalg.norm(d)
    inplane = np.deg2rad(db.meta["sampling"]["inplane_step_deg"]) * (rng.integers(-1, 1) + 0.5)
    dist = rng.uniform(db.distance_m.min(), db.distance_m.max())
    R, t = look_at_pose(d, dist, inplane, db.model_centre)
    t = t + np.array([*rng.uniform(-off_axis, off_axis, 2) * dist, 0.0])
    return make_T(R, t)


def mask_bbox(mask):
    """``[x, y, w, h]`` of a boolean mask (zeros when empty)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return np.zeros(4)
    return np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], float)


def plant(renderer, T_cam_obj, camera, background, rng, noise=4.0, occlude=0.0):
    """Composite the part over `background` (alpha-blended at its antialiased silhouette); optionally
    hide a share `occlude` of its box.

    Parameters
    ----------
    renderer : tmpl.render.Renderer
    T_cam_obj : ndarray, shape (4, 4)
    camera : tmpl.camera.Camera
    background : ndarray, shape (H, W, 3), uint8
    rng : numpy.random.Generator
    noise : float
        Standard deviation of the added Gaussian pixel noise.
    occlude : float
        Share of the part's box width hidden by a rectangle of random colour on its right.

    Returns
    -------
    image : ndarray, shape (H, W, 3), uint8
    mask : ndarray, shape (H, W), bool
        Where the part was rendered (before occlusion).
    """
    r = renderer.render(T_cam_obj, camera, alpha=True)
    # Alpha compositing: the antialiased silhouette blends into this background, not into black.
    a = r.alpha[..., None]
    img = (r.colour + (1.0 - a) * background).round().clip(0, 255).astype(np.uint8)
    if occlude > 0:
        ys, xs = np.nonzero(r.mask)
        x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
        w = int((x1 - x0) * occlude)
        col = tuple(int(c) for c in rng.integers(0, 256, 3))
        cv2.rectangle(img, (int(x1 - w), int(y0)), (int(x1), int(y1)), col, -1)
    noisy = img.astype(np.float32) + rng.normal(0, noise, img.shape)
    return np.clip(noisy, 0, 255).astype(np.uint8), r.mask
