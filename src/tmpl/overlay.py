"""Draw detections on an image: box, the model's projected outline at its pose, axes, score and
significance ("z")."""

from __future__ import annotations

import cv2
import numpy as np

from .frames import transform_points

__all__ = ["draw_detections"]

_COLOURS = [(40, 220, 40), (240, 160, 20), (40, 160, 250), (230, 60, 200), (250, 240, 40)]


def _outline(uv, shape, radius):
    """Contour of the projected vertices grown into a blob (the silhouette's outline)."""
    h, w = shape
    mask = np.zeros((h, w), np.uint8)
    pts = np.round(uv).astype(int)
    ok = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
    for x, y in pts[ok]:
        cv2.circle(mask, (int(x), int(y)), radius, 255, -1)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return contours


def draw_detections(image, detections, camera, models):
    """An RGB copy of `image` with every detection drawn.

    Parameters
    ----------
    image : ndarray, shape (H, W[, 3]), uint8
    detections : list of tmpl.detect.Detection
    camera : tmpl.camera.Camera
        The camera the poses are expressed in, where a detection does not carry its own
        (``Detection.intrinsics``).
    models : dict
        ``name -> (surface points (S, 3) m in the object frame, diameter m)``.

    Returns
    -------
    out : ndarray, shape (H, W, 3), uint8
    """
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if image.ndim == 2 else image.copy()
    h, w = out.shape[:2]
    for i, d in enumerate(detections):
        col = _COLOURS[i % len(_COLOURS)]
        verts, diameter = models[d.object]
        T = d.T_cam_obj  # the best available pose: refined where there is one
        p = transform_points(T, verts)
        front = p[:, 2] > 1e-3
        cam = d.intrinsics if getattr(d, "intrinsics", None) is not None else camera
        if front.any():
            uv = cam.project(p[front])
            radius = max(2, int(0.02 * d.bbox[2:].mean()))
            cv2.drawContours(out, _outline(uv, (h, w), radius), -1, col, 2)
        x, y, bw, bh = [int(round(v)) for v in d.bbox]
        cv2.rectangle(out, (x, y), (x + bw, y + bh), col, 1)
        axes = transform_points(T, np.vstack([np.zeros(3), 0.5 * diameter * np.eye(3)]))
        if np.all(axes[:, 2] > 1e-3):
            a = cam.project(axes).round().astype(int)
            for k, c in enumerate([(255, 0, 0), (0, 255, 0), (0, 0, 255)]):
                cv2.line(out, tuple(map(int, a[0])), tuple(map(int, a[k + 1])), c, 2)
        label = f"{d.object} {d.score:.0f}" + (f" z{d.significance:.0f}" if np.isfinite(d.significance) else "")
        cv2.putText(out, label, (x, max(12, y - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1, cv2.LINE_AA)
    return out
