import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tmpl import frames as F


def random_rotvecs(rng, n):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes * rng.uniform(0, np.pi, size=(n, 1))


def test_worked_example_from_module_docstring():
    T_base_cam = F.make_T(F.exp_so3([np.pi, 0, 0]), [0, 0, 1])
    p_base = T_base_cam @ np.array([0, 0, 0.4, 1])
    np.testing.assert_allclose(p_base, [0, 0, 0.6, 1], atol=1e-12)
    T_cam_base = F.invert_T(T_base_cam)
    np.testing.assert_allclose(T_cam_base @ p_base, [0, 0, 0.4, 1], atol=1e-12)


def test_exp_log_round_trip_and_scipy_agreement(rng):
    v = random_rotvecs(rng, 200)
    R = F.exp_so3(v)
    np.testing.assert_allclose(R, Rotation.from_rotvec(v).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(F.log_so3(R), v, atol=1e-9)


def test_quaternion_conventions_match_scipy_scalar_first(rng):
    v = random_rotvecs(rng, 100)
    q = F.quat_from_rotvec(v)
    ref = Rotation.from_rotvec(v).as_quat(scalar_first=True)
    ref = np.where(ref[:, :1] < 0, -ref, ref)
    np.testing.assert_allclose(F.quat_canonical(q), ref, atol=1e-12)
    np.testing.assert_allclose(F.quat_to_matrix(q), F.exp_so3(v), atol=1e-12)
    np.testing.assert_allclose(F.quat_from_matrix(F.exp_so3(v)), ref, atol=1e-9)


def test_hamilton_product_composes_like_matrices(rng):
    a, b = random_rotvecs(rng, 2)
    qa, qb = F.quat_from_rotvec(a), F.quat_from_rotvec(b)
    np.testing.assert_allclose(F.quat_to_matrix(F.quat_mul(qa, qb)), F.exp_so3(a) @ F.exp_so3(b), atol=1e-12)
    np.testing.assert_allclose(F.quat_mul(qa, F.quat_conj(qa)), [1, 0, 0, 0], atol=1e-12)


@pytest.mark.parametrize("theta", [np.pi, np.pi - 1e-7, np.pi - 1e-3, 1e-9, 0.0])
def test_rotvec_stable_near_pi_and_zero(theta):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    R = F.exp_so3(theta * axis)
    v = F.log_so3(R)
    assert np.linalg.norm(v) <= np.pi + 1e-12
    np.testing.assert_allclose(F.exp_so3(v), R, atol=1e-9)
    assert F.rotation_angle(R, F.exp_so3(v)) < 1e-7


def test_invert_twice_and_compose_with_inverse(rng):
    for v, t in zip(random_rotvecs(rng, 20), rng.normal(size=(20, 3))):
        T = F.make_T(F.exp_so3(v), t)
        np.testing.assert_allclose(F.invert_T(F.invert_T(T)), T, atol=1e-12)
        np.testing.assert_allclose(T @ F.invert_T(T), np.eye(4), atol=1e-12)


def test_rotation_between_maps_a_onto_b(rng):
    for a, b in rng.normal(size=(20, 2, 3)):
        R = F.rotation_between(a, b)
        np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
    R = F.rotation_between([0, 0, 1], [0, 0, -1])
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 0, -1], atol=1e-12)


def test_check_rigid_messages():
    with pytest.raises(ValueError, match=r"expected shape \(4, 4\), got \(3, 4\)"):
        F.check_rigid(np.zeros((3, 4)))
    bad = np.eye(4)
    bad[0, 0] = 2
    with pytest.raises(ValueError, match="not a rotation"):
        F.check_rigid(bad)
    nan = np.eye(4)
    nan[1, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        F.check_rigid(nan)

