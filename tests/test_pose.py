"""The coarse pose of a template match (tmpl.pose): the ray correction and the focal ratio."""

import math

import numpy as np
import pytest

from tmpl.camera import DEFAULT_CAMERA, Camera
from tmpl.frames import exp_so3, rotation_angle, rotation_between
from tmpl.pose import coarse_pose


@pytest.mark.parametrize("test_fx", [DEFAULT_CAMERA.fx, 1.5 * DEFAULT_CAMERA.fx])
def test_coarse_pose_turns_the_template_onto_the_ray_it_was_found_on(test_fx):
    """A template (part centre on the optical axis) found near an image corner: the pose is the
    template's turned by the rotation taking the axis onto that pixel's ray, and the range scaled by
    the focal ratio.  Without the correction the rotation would be off by the ray's angle (~25 deg)."""
    train_cam = DEFAULT_CAMERA
    test_cam = Camera(test_fx, test_fx, 300.0, 250.0, 640, 480)
    R_tmpl = exp_so3([0.3, -1.1, 0.4])
    centre_obj = np.array([0.004, -0.002, 0.011])
    d = 0.4
    u, v = 600.0, 60.0
    R, t = coarse_pose(R_tmpl, centre_obj, d, u, v, test_cam, train_cam)
    r = test_cam.ray(u, v)
    assert math.degrees(rotation_angle(rotation_between([0, 0, 1], r), np.eye(3))) > 20
    # The centre lands on the ray at the focal-scaled range and projects onto (u, v).
    c = R @ centre_obj + t
    np.testing.assert_allclose(c, d * test_fx / (0.5 * (train_cam.fx + train_cam.fy)) * r, atol=1e-9)
    np.testing.assert_allclose(test_cam.project(c[None])[0], [u, v], atol=1e-6)
    # Seen along its ray the part shows the template's view: the rotation taking the ray back onto
    # the optical axis undoes the correction exactly.
    back = rotation_between(r, [0, 0, 1]) @ R
    assert math.degrees(rotation_angle(back, R_tmpl)) < 1e-6
    assert math.degrees(rotation_angle(R, R_tmpl)) > 20  # the uncorrected template rotation is far off
