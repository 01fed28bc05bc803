import numpy as np
import pytest

from tmpl.camera import DEFAULT_CAMERA
from tmpl.frames import rotation_angle
from tmpl.viewsphere import (angular_spacing, default_distances, icosphere_viewpoints, inplane_angles,
                             look_at_pose, sample_views)


@pytest.mark.parametrize("level", [0, 1, 2, 3, 4])
def test_full_sphere_counts_follow_icosahedron_subdivision(level):
    # An icosahedron subdivided `level` times has 10 * 4**level + 2 vertices.
    dirs = icosphere_viewpoints(level, "full")
    assert len(dirs) == 10 * 4 ** level + 2
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("level", [0, 1, 2, 3, 4])
def test_upper_hemisphere_is_the_z_nonnegative_half(level):
    full = icosphere_viewpoints(level, "full")
    upper = icosphere_viewpoints(level, "upper")
    assert np.all(upper[:, 2] >= -1e-9)
    n_equator = int((np.abs(full[:, 2]) < 1e-9).sum())
    assert len(upper) == (len(full) - n_equator) // 2 + n_equator


def test_level4_upper_hemisphere_matches_the_bop_training_set():
    # BOP's LM/LM-O training renders: "1313 per object" over the upper hemisphere (dataset_info.md).
    assert len(icosphere_viewpoints(4, "upper")) == 1313


def test_angular_spacing_halves_per_level():
    # Icosahedron: neighbouring vertices are arctan(2) = 63.43 degrees apart.
    s0 = np.degrees(angular_spacing(icosphere_viewpoints(0, "full")))
    np.testing.assert_allclose(s0, np.degrees(np.arctan(2.0)), atol=1e-9)
    prev = s0.mean()
    for level in range(1, 5):
        s = np.degrees(np.median(angular_spacing(icosphere_viewpoints(level, "full"))))
        assert 0.45 < s / prev < 0.55
        prev = s


def test_inplane_angles():
    np.testing.assert_allclose(np.degrees(inplane_angles(15, 30)), [-30, -15, 0, 15, 30])
    np.testing.assert_allclose(np.degrees(inplane_angles(10, 0)), [0])
    full = np.degrees(inplane_angles(90, 180))
    assert len(full) == 4 and np.ptp(full) == 270


def test_look_at_pose_puts_centre_on_axis_and_up_up(rng):
    centre = np.array([0.01, -0.02, 0.03])
    for d in rng.normal(size=(20, 3)):
        d /= np.linalg.norm(d)
        R, t = look_at_pose(d, 0.4, 0.3, centre)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ centre + t, [0, 0, 0.4], atol=1e-12)
    # Side view, no in-plane rotation: object +z points up in the image (camera -y).
    R, _ = look_at_pose([1, 0, 0], 0.5, 0.0)
    np.testing.assert_allclose(R @ [0, 0, 1], [0, -1, 0], atol=1e-12)
    # In-plane rotation turns the camera about its optical axis by exactly that angle.
    R0, _ = look_at_pose([0.3, 0.2, 0.9], 0.5, 0.0)
    R1, _ = look_at_pose([0.3, 0.2, 0.9], 0.5, 0.25)
    assert rotation_angle(R0, R1) == pytest.approx(0.25)


def test_sample_views_product_and_default_distances():
    v = sample_views(1, [0.3, 0.5], 15, 15, "upper")
    assert len(v) == 25 * 2 * 3
    assert set(np.unique(v.distance_index)) == {0, 1}
    d = default_distances(0.05, DEFAULT_CAMERA, fractions=(0.5,))
    # The bounding sphere's diameter spans half of the 480-pixel side at that distance.
    f = 0.5 * (DEFAULT_CAMERA.fx + DEFAULT_CAMERA.fy)
    assert f * 0.1 / d[0] == pytest.approx(240.0)
