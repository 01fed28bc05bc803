"""Pinhole camera intrinsics, BOP ``camera.json`` I/O, projection, and the OpenGL<->OpenCV flip.

Cameras follow the OpenCV convention: x right, y down, z forward (the optical axis).  Pixel
coordinates are ``(x = column, y = row)`` with a pixel's centre at integer coordinates.  Nothing
here imports the rest of tmpl except the error type.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import InputError, read_json

__all__ = ["Camera", "DEFAULT_CAMERA", "load_camera", "camera_from_dict", "T_cv_gl", "gl_pose_from_cv"]

_FIELDS = ("fx", "fy", "cx", "cy", "width", "height")
MAX_SIDE_PX = 65535
"""Largest image side a camera may have (pixels)."""
MAX_FOCAL_PX = 1e6


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics (pixels) and image size.

    Attributes
    ----------
    fx, fy : float
        Focal lengths in pixels.
    cx, cy : float
        Principal point in pixels (x = column, y = row).
    width, height : int
        Image size in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        vals = [self.fx, self.fy, self.cx, self.cy, self.width, self.height]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vals):
            raise InputError(f"camera: every field must be a finite number, got {vals}")
        if not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in (self.width, self.height)):
            raise InputError(f"camera: width and height must be integers, got {self.width!r}, {self.height!r}")
        if self.fx <= 0 or self.fy <= 0 or self.width <= 0 or self.height <= 0:
            raise InputError(f"camera: fx, fy, width and height must be positive, got {vals}")

    def check_image(self, shape, where="image"):
        """Refuse an image whose size is not this camera's.

        Parameters
        ----------
        shape : tuple
            ``(H, W[, C])`` of the image.
        where : str
            Names the image and the camera in the message.
        """
        h, w = int(shape[0]), int(shape[1])
        if (w, h) != (self.width, self.height):
            raise InputError(f"{where}: image is {w}x{h} pixels but the camera is {self.width}x{self.height}")

    @property
    def K(self):
        """The 3x3 intrinsic matrix, float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K, width, height):
        """Build from a 3x3 intrinsic matrix (skew must be zero)."""
        from .checks import finite_array

        K = finite_array(K, (3, 3), "camera K")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def to_dict(self):
        """The BOP ``camera.json`` fields."""
        return {f: getattr(self, f) for f in _FIELDS}

    def shifted(self, x0, y0, width, height):
        """The same camera viewing only the window ``[x0, x0 + width) x [y0, y0 + height)``."""
        return replace(self, cx=self.cx - x0, cy=self.cy - y0, width=int(width), height=int(height))

    def project(self, p_cam):
        """Project points in the camera frame to pixels.

        Parameters
        ----------
        p_cam : array_like, shape (N, 3)
            Points in this camera's frame (metres), z > 0.

        Returns
        -------
        uv : ndarray, shape (N, 2)
            Pixel coordinates (x, y).
        """
        p = np.asarray(p_cam, dtype=float)
        z = p[:, 2]
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)

    def ray(self, u, v):
        """Unit direction (3,) in the camera frame of the ray through pixel (u, v)."""
        d = np.array([(u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0])
        return d / np.linalg.norm(d)


DEFAULT_CAMERA = Camera(fx=572.4114, fy=573.57043, cx=319.5, cy=239.5, width=640, height=480)
"""A 640x480 camera with a ~58 degree horizontal field of view (Kinect-like focal length)."""


def load_camera(path):
    """Read a BOP ``camera.json`` (fields fx, fy, cx, cy, width, height; optional depth_scale).

    Also accepts a ``{"cam_K": [9 values], "width", "height"}`` record.

    Raises
    ------
    InputError
        If the file is missing, not JSON, or lacks a field.
    """
    path = Path(path)
    return camera_from_dict(read_json(path, "camera file"), str(path))


def camera_from_dict(data, where):
    """Validate camera.json fields (or a ``cam_K`` record) and build the Camera.

    Every field must be a JSON number (not a string, not ``true``), finite; fx, fy in
    [1, 1e6] pixels; width and height integers in [1, 65535]; the principal point inside the image
    (``-0.5 <= cx <= width - 0.5``, likewise cy); ``depth_scale``, where given, positive.

    Parameters
    ----------
    data : object
        The parsed JSON.
    where : str
        Names the source (a file, a field of another file) in messages.

    Raises
    ------
    InputError
    """
    from .checks import finite_array, integer, mapping, number

    data = mapping(data, where, f"a JSON object with fields {', '.join(_FIELDS)}")
    if "cam_K" in data and "fx" not in data:
        K = finite_array(data["cam_K"], (9,), f"{where}: cam_K (9 numbers)").reshape(3, 3)
        if K[0, 1] != 0 or K[1, 0] != 0 or K[2].tolist() != [0.0, 0.0, 1.0]:
            raise InputError(f"{where}: cam_K must be [fx, 0, cx, 0, fy, cy, 0, 0, 1], got {K.ravel().tolist()}")
        data = dict(data, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2])
    missing = [f for f in _FIELDS if f not in data]
    if missing:
        raise InputError(f"{where}: camera lacks field(s) {', '.join(missing)}")
    fx, fy = (number(data[f], f"{where}: {f}", 1.0, MAX_FOCAL_PX) for f in ("fx", "fy"))
    w, h = (integer(data[f], f"{where}: {f}", 1, MAX_SIDE_PX) for f in ("width", "height"))
    cx = number(data["cx"], f"{where}: cx (principal point inside the {w}-pixel-wide image)", -0.5, w - 0.5)
    cy = number(data["cy"], f"{where}: cy (principal point inside the {h}-pixel-high image)", -0.5, h - 0.5)
    if "depth_scale" in data:
        number(data["depth_scale"], f"{where}: depth_scale", 0.0, lo_open=True)
    return Camera(fx, fy, cx, cy, w, h)


def T_cv_gl():
    """The OpenGL<->OpenCV camera flip, diag(1, -1, -1, 1); it is its own inverse.

    OpenGL cameras look down -z with y up; OpenCV cameras look down +z with y down.  So
    ``p_cv = T_cv_gl() @ p_gl`` for points in the two camera frames.  This is the only place the
    flip is written.
    """
    return np.diag([1.0, -1.0, -1.0, 1.0])


def gl_pose_from_cv(T_cam_obj):
    """The OpenGL camera pose in the object (world) frame for an OpenCV ``T_cam_obj``.

    pyrender places cameras by ``T_obj_glcam``; ``T_obj_glcam = inv(T_cam_obj) @ T_cv_gl``.
    """
    from .frames import invert_T

    return invert_T(T_cam_obj) @ T_cv_gl()
