"""dslam.server.verify: forward-backward, plausibility and photometric checks on known poses."""
import cv2
import numpy as np
import pytest
import torch

from dslam.geometry import PinholeCamera, se3_from_vec6, se3_inverse
from dslam.server.verify import VerifyConfig, estimator_from_pose_net, photometric_errors, verify_candidate
from dslam.train.warping import inverse_warp

CAMERA = PinholeCamera(fx=100.0, fy=100.0, cx=63.5, cy=31.5, width=128, height=64)
WALL_M = 8.0  # a fronto-parallel textured wall this far in front of both cameras


def _texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (CAMERA.height, CAMERA.width, 3)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(noise, (0, 0), 2.0) * 3 - 255, 0, 255).astype(np.uint8)


def _view_from(img_a: np.ndarray, a_from_b: np.ndarray) -> np.ndarray:
    """Image b of the wall seen by img_a's camera (translation along x only keeps the depth WALL_M)."""
    source = torch.from_numpy(img_a.transpose(2, 0, 1).copy()).float()[None] / 255
    depth = torch.full((1, 1, CAMERA.height, CAMERA.width), WALL_M)
    warped, _ = inverse_warp(source, depth, torch.from_numpy(CAMERA.K).float()[None], torch.from_numpy(a_from_b).float()[None])
    return (warped[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)


def _fixed(a_from_b: np.ndarray, b_from_a: np.ndarray | None = None):
    """A fake estimator answering a_from_b in the forward order and b_from_a (default its inverse) backwards."""
    backward = se3_inverse(a_from_b) if b_from_a is None else b_from_a
    calls = []

    def estimate(img_a, img_b):
        calls.append((img_a, img_b))
        return a_from_b if len(calls) % 2 == 1 else backward

    return estimate


def test_consistent_plausible_pose_is_accepted_with_its_numbers():
    a_from_b = se3_from_vec6([1.0, 0.0, 3.0, 0.0, np.radians(5.0), 0.0])
    img = _texture(0)
    result = verify_candidate(img, img, _fixed(a_from_b))
    assert result.accepted and result.reason == "ok"
    np.testing.assert_allclose(result.a_from_b, a_from_b, atol=1e-9)
    assert result.fb_translation_m < 1e-9 and result.fb_rotation_deg < 1e-6
    assert result.translation_m == pytest.approx(np.hypot(1.0, 3.0))
    assert result.rotation_deg == pytest.approx(5.0)
    assert not result.photometric_checked and np.isnan(result.photometric_ratio)
    assert result.to_dict()["a_from_b"][0][3] == pytest.approx(1.0)


def test_mean_of_the_two_answers_sits_between_them():
    forward = se3_from_vec6([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    backward = se3_inverse(se3_from_vec6([1.2, 0.0, 0.0, 0.0, 0.0, 0.0]))
    result = verify_candidate(_texture(0), _texture(0), _fixed(forward, backward))
    assert result.fb_translation_m == pytest.approx(0.2)
    assert result.a_from_b[0, 3] == pytest.approx(1.1)


@pytest.mark.parametrize(
    ("forward", "backward", "reason"),
    [
        (se3_from_vec6([1.0, 0, 0, 0, 0, 0]), se3_from_vec6([1.0, 0, 0, 0, 0, 0]), "forward-backward"),  # both say +1 m
        (se3_from_vec6([0, 0, 0, 0, np.radians(10), 0]), se3_from_vec6([0, 0, 0, 0, np.radians(10), 0]), "forward-backward"),
        (se3_from_vec6([12.0, 0, 0, 0, 0, 0]), None, "translation"),
        (se3_from_vec6([0, 0, 0, 0, np.radians(40), 0]), None, "rotation"),
    ],
)
def test_failed_checks_name_themselves(forward, backward, reason):
    result = verify_candidate(_texture(0), _texture(0), _fixed(forward, backward))
    assert not result.accepted and result.reason == reason


def test_non_rigid_answer_is_refused():
    bad = np.eye(4)
    bad[0, 0] = 2.0
    result = verify_candidate(_texture(0), _texture(0), _fixed(bad, np.eye(4)))
    assert not result.accepted and result.reason == "invalid-pose"


def test_photometric_check_prefers_the_true_pose():
    a_from_b = se3_from_vec6([0.8, 0.0, 0.0, 0.0, 0.0, 0.0])  # camera b 0.8 m to the right of a
    img_a = _texture(3)
    img_b = _view_from(img_a, a_from_b)
    depth = lambda image: np.full(image.shape[:2], WALL_M, np.float32)  # noqa: E731
    good = verify_candidate(img_a, img_b, _fixed(a_from_b), depth=depth, camera=CAMERA)
    assert good.accepted and good.photometric_checked
    assert good.photometric_ratio < 0.3 and good.valid_fraction > 0.7
    wrong = se3_from_vec6([-0.8, 0.0, 0.0, 0.0, 0.0, 0.0])
    bad = verify_candidate(img_a, img_b, _fixed(wrong), depth=depth, camera=CAMERA)
    assert not bad.accepted and bad.reason == "photometric" and bad.photometric_ratio > 0.9
    other_place = verify_candidate(img_a, _texture(4), _fixed(a_from_b), depth=depth, camera=CAMERA)
    assert not other_place.accepted and other_place.photometric_ratio > 0.9
    # Turned off by the config: only the geometric checks decide.
    assert verify_candidate(img_a, img_b, _fixed(wrong), VerifyConfig(photometric=False), depth, CAMERA).accepted


def test_cameras_millimetres_apart_pass_on_the_warp_error_alone():
    """Two cameras 5 mm apart: no motion explains the images nearly as well as the true pose, so
    the ratio cannot be small; the small warp error itself accepts the loop. A wrong pose leaves a
    large error and is still rejected."""
    a_from_b = se3_from_vec6([0.005, 0.0, 0.0, 0.0, 0.0, 0.0])
    img_a = _texture(5)
    img_b = _view_from(img_a, a_from_b)
    depth = lambda image: np.full(image.shape[:2], WALL_M, np.float32)  # noqa: E731
    ratio_only = VerifyConfig(max_photometric_error_alone=1e-9, refine=False)
    near = verify_candidate(img_a, img_b, _fixed(a_from_b), ratio_only, depth, CAMERA)
    assert not near.accepted and near.reason == "photometric" and near.photometric_ratio > 0.6
    assert near.photometric_error <= VerifyConfig().max_photometric_error_alone
    assert verify_candidate(img_a, img_b, _fixed(a_from_b), VerifyConfig(refine=False), depth, CAMERA).accepted
    wrong = se3_from_vec6([0.0, 0.0, 0.0, 0.0, 0.0, 0.06])  # 3.4 degrees about the optical axis
    bad = verify_candidate(img_a, img_b, _fixed(wrong), VerifyConfig(refine=False), depth, CAMERA)
    assert not bad.accepted and bad.reason == "photometric"


def test_depth_refines_the_nets_answers_and_tightens_the_agreement():
    true = se3_from_vec6([0.8, 0.0, 0.0, 0.0, 0.0, 0.0])  # camera b 0.8 m to the right of a
    img_a = _texture(3)
    img_b = _view_from(img_a, true)
    depth = lambda image: np.full(image.shape[:2], WALL_M, np.float32)  # noqa: E731
    # the net: 0.25 m too far one way, 0.1 m too short the other (consistent to 0.35 m: passes 0.5 m)
    forward = se3_from_vec6([1.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    backward = se3_inverse(se3_from_vec6([0.7, 0.0, 0.0, 0.0, 0.0, 0.0]))
    plain = verify_candidate(img_a, img_b, _fixed(forward, backward))
    assert plain.accepted and not plain.refined and abs(plain.a_from_b[0, 3] - 0.8) > 0.05
    refined = verify_candidate(img_a, img_b, _fixed(forward, backward), depth=depth, camera=CAMERA)
    assert refined.accepted and refined.refined and refined.reason == "ok"
    assert abs(refined.a_from_b[0, 3] - 0.8) < 0.05 and refined.fb_translation_m < 0.1
    off = verify_candidate(img_a, img_b, _fixed(forward, backward), VerifyConfig(refine=False), depth, CAMERA)
    assert not off.refined and off.a_from_b[0, 3] == pytest.approx(plain.a_from_b[0, 3])


def test_photometric_errors_check_sizes():
    with pytest.raises(ValueError, match="same size"):
        photometric_errors(_texture(0), _texture(0)[:32], np.ones((64, 128)), CAMERA, np.eye(4))


def test_pose_net_adapter_runs_the_net_in_the_documented_order():
    from dslam.models import PoseNet, PoseNetConfig

    torch.manual_seed(0)
    config = PoseNetConfig(height=64, width=128, conv_channels=(4, 4, 8, 8, 8, 8), fc_width=16, output_init_scale=1.0)
    net = PoseNet(config)
    estimate = estimator_from_pose_net(net)
    img_a, img_b = _texture(0), _texture(1)
    a_from_b = estimate(img_a, img_b)
    with torch.no_grad():
        frames = [torch.from_numpy(i.transpose(2, 0, 1).copy()).float()[None] / 255 for i in (img_a, img_b)]
        expected = net.cam1_from_cam2(*frames)[0].double().numpy()
    np.testing.assert_allclose(a_from_b, expected, atol=1e-6)
    with pytest.raises(ValueError, match="128x64"):
        estimate(img_a[:32], img_b[:32])
