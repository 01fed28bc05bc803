"""A template match -> coarse 6D pose ``T_cam_obj``.

Every template was rendered with the part's centre on the training camera's optical axis, at
distance ``d``.  Found at pixel ``(u, v)`` of a test camera, the part is seen along the ray
``r = K_test^-1 [u, v, 1]`` instead: the same image (up to a small homography) arises from the
training view with the camera turned about its centre by the rotation taking the optical axis onto
``r``.  So::

    R_cam_obj = R_corr @ R_tmpl                   R_corr: z axis -> r (smallest rotation)
    centre_cam = d * (f_test / f_train) * r       same apparent size: range scales with focal length
    t_cam_obj = centre_cam - R_cam_obj @ centre_obj

The template's in-plane rotation is part of ``R_tmpl`` (templates are rendered at each in-plane angle).
"""

from __future__ import annotations

import numpy as np

from .frames import rotation_between

__all__ = ["coarse_pose", "focal_ratio"]


def focal_ratio(test_camera, train_camera):
    """``f_test / f_train`` with f the mean of fx and fy."""
    return 0.5 * (test_camera.fx + test_camera.fy) / (0.5 * (train_camera.fx + train_camera.fy))


def coarse_pose(R_tmpl, centre_obj, distance_m, u, v, test_camera, train_camera):
    """Pose of a part whose template (rendered on the optical axis) matched with its centre at (u, v).

    Parameters
    ----------
    R_tmpl : ndarray, shape (3, 3)
        The template's ``R_cam_obj``.
    centre_obj : ndarray, shape (3,)
        The point the template looked at, object frame (m).
    distance_m : float
        The template's camera-to-centre distance (m).
    u, v : float
        Pixel where the centre was found in the test image.
    test_camera, train_camera : tmpl.camera.Camera

    Returns
    -------
    R_cam_obj : ndarray, shape (3, 3)
    t_cam_obj : ndarray, shape (3,)
        Metres, test camera frame.
    """
    r = test_camera.ray(u, v)
    R = rotation_between([0.0, 0.0, 1.0], r) @ R_tmpl
    centre_cam = distance_m * focal_ratio(test_camera, train_camera) * r
    return R, centre_cam - R @ np.asarray(centre_obj, dtype=float)
