import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dslam.geometry import (
    PinholeCamera,
    is_se3,
    relative_se3,
    rotation_angle,
    se3,
    se3_from_vec6,
    se3_inverse,
    so3_exp,
    so3_log,
    vec6_from_se3,
)

finite = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
vec6s = st.tuples(*[finite] * 6).map(np.array)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    return se3_from_vec6(np.concatenate([rng.normal(size=3) * 5, rng.normal(size=3)]))


@given(vec6s)
@settings(max_examples=200, deadline=None)
def test_exp_log_round_trip(vec):
    rot = so3_exp(vec[3:])
    assert is_se3(se3(rot))
    assert np.allclose(so3_exp(so3_log(rot)), rot, atol=1e-8)
    assert np.isclose(rotation_angle(rot), np.linalg.norm(so3_log(rot)), atol=1e-6)


def test_log_near_pi_keeps_axis():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    for theta in (np.pi - 1e-6, np.pi - 1e-3, np.pi):
        rot = so3_exp(axis * theta)
        assert np.allclose(so3_exp(so3_log(rot)), rot, atol=1e-6)


def test_inverse_and_relative():
    rng = np.random.default_rng(0)
    world_from_a, world_from_b = random_pose(rng), random_pose(rng)
    assert np.allclose(se3_inverse(world_from_a) @ world_from_a, np.eye(4))
    a_from_b = relative_se3(world_from_a, world_from_b)
    assert np.allclose(world_from_a @ a_from_b, world_from_b)
    stack = np.stack([world_from_a, world_from_b])
    assert np.allclose(se3_inverse(stack)[1], se3_inverse(world_from_b))


def test_vec6_round_trip_and_convention():
    vec = np.array([1.0, -2.0, 0.5, 0.1, 0.2, -0.3])
    transform = se3_from_vec6(vec)
    assert np.allclose(transform[:3, 3], vec[:3])  # translation first
    assert np.allclose(vec6_from_se3(transform), vec)


def test_is_se3_rejects():
    assert not is_se3(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2
    assert not is_se3(bad)
    reflect = np.diag([1.0, 1.0, -1.0, 1.0])
    assert not is_se3(reflect)
    nan = np.eye(4)
    nan[0, 3] = np.nan
    assert not is_se3(nan)


def test_camera_project_backproject_and_scale():
    cam = PinholeCamera(718.856, 718.856, 607.1928, 185.2157, 1241, 376)
    pts = np.array([[1.0, -0.5, 10.0], [-3.0, 1.2, 25.0]])
    uv = cam.project(pts)
    assert np.allclose(cam.backproject(uv, pts[:, 2]), pts)
    small = cam.scaled(608, 160)
    assert small.width == 608 and small.height == 160
    assert np.isclose(small.fx, 718.856 * 608 / 1241)
    # The same ray lands on the corresponding (resized) pixel: u' = (u + 0.5) * s - 0.5.
    uv_small = small.project(pts)
    assert np.allclose(uv_small[:, 0], (uv[:, 0] + 0.5) * 608 / 1241 - 0.5)
    assert np.isclose(small.hfov_deg, cam.hfov_deg, atol=0.1)
    assert np.allclose(PinholeCamera.from_K(cam.K, 1241, 376).K, cam.K)


@pytest.mark.parametrize("theta", [0.0, 1e-9, 0.3, 2.0])
def test_rotation_angle(theta):
    assert np.isclose(rotation_angle(so3_exp([0.0, 0.0, theta])), theta, atol=1e-6)


def test_chain_motions_composes_from_the_origin():
    from dslam.geometry import chain_motions, se3_from_vec6

    step = se3_from_vec6([0.0, 0.0, 1.0, 0.0, np.radians(10.0), 0.0])
    motions = np.stack([se3_from_vec6([5.0, 0, 0, 0, 0, 0]), step, step, step])  # the first is ignored
    poses = chain_motions(motions)
    np.testing.assert_allclose(poses[0], np.eye(4))
    np.testing.assert_allclose(poses[3], step @ step @ step, atol=1e-12)
    with pytest.raises(ValueError, match="chain_motions"):
        chain_motions(np.eye(4))
