"""Warping and the losses of eq. 1 on a synthetic scene with exactly known geometry.

The scene is a fronto-parallel plane at depth ``PLANE_DEPTH`` in front of the target (left, time t)
camera, textured by a seeded sum of sinusoids of the plane coordinates. Any camera translated
by ``c`` (axes aligned with the target's) is rendered exactly: the ray of pixel (u, v) from ``c``
meets the plane at ``c + (Z - c_z) * ((u - cx) / fx, (v - cy) / fy, 1)``.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dslam.geometry import PinholeCamera, se3
from dslam.models import DepthEncoderFeatures, DepthNet, DepthNetConfig, PoseNet, PoseNetConfig
from dslam.train import (
    LossWeights,
    ReconstructionViews,
    ScaleMode,
    depth_vo_feat_loss,
    edge_aware_smoothness,
    image_reconstruction_loss,
    inverse_warp,
    resize_intrinsics,
    smoothness_loss,
    stereo_right_from_left,
)

HEIGHT, WIDTH = 32, 96
CAMERA = PinholeCamera(fx=60.0, fy=60.0, cx=47.5, cy=15.5, width=WIDTH, height=HEIGHT)
PLANE_DEPTH = 4.0  # metres
BASELINE = 0.54  # metres; stereo disparity fx * b / Z = 8.1 px
# Target camera at the origin; the next frame's camera moved right and forward.
NEXT_CAMERA_POSITION = np.array([0.15, -0.05, 0.5])


@pytest.fixture(autouse=True)
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def render_plane(camera_position: np.ndarray, seed: int = 0) -> torch.Tensor:
    """(1, 3, H, W) float32 image in [0, 1] of the textured plane seen from ``camera_position``."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(WIDTH, dtype=float), np.arange(HEIGHT, dtype=float))
    reach = PLANE_DEPTH - camera_position[2]
    x = camera_position[0] + reach * (u - CAMERA.cx) / CAMERA.fx
    y = camera_position[1] + reach * (v - CAMERA.cy) / CAMERA.fy
    channels = []
    for _ in range(3):
        value = np.zeros_like(x)
        for _ in range(6):
            wavelength = rng.uniform(0.4, 1.2)  # metres: 6 to 18 px at the plane
            direction = rng.uniform(0.0, np.pi)
            phase = rng.uniform(0.0, 2.0 * np.pi)
            value += np.sin(2.0 * np.pi * (x * np.cos(direction) + y * np.sin(direction)) / wavelength + phase)
        channels.append(0.5 + 0.5 * value / 6.0)
    return torch.from_numpy(np.stack(channels)[None].astype(np.float32))


def intrinsics(batch: int = 1) -> torch.Tensor:
    return torch.from_numpy(CAMERA.K.astype(np.float32)).expand(batch, 3, 3).contiguous()


def constant_depth(depth: float) -> torch.Tensor:
    return torch.full((1, 1, HEIGHT, WIDTH), depth)


def transform(matrix: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(matrix.astype(np.float32))[None]


@pytest.fixture(scope="module")
def scene() -> dict[str, torch.Tensor]:
    next_from_target = se3(translation=-NEXT_CAMERA_POSITION)
    return {
        "left": render_plane(np.zeros(3)),
        "right": render_plane(np.array([BASELINE, 0.0, 0.0])),
        "next": render_plane(NEXT_CAMERA_POSITION),
        "previous": render_plane(-NEXT_CAMERA_POSITION),
        "right_from_left": stereo_right_from_left(BASELINE, 1, torch.zeros(1)),
        "next_from_target": transform(next_from_target),
        "previous_from_target": transform(se3(translation=NEXT_CAMERA_POSITION)),
    }


def test_resize_intrinsics_matches_pinhole_camera():
    scaled = CAMERA.scaled(24, 8)
    resized = resize_intrinsics(intrinsics(), (HEIGHT, WIDTH), (8, 24))[0].double()
    assert torch.allclose(resized, torch.from_numpy(scaled.K))


def test_stereo_warp_with_true_depth_reproduces_left(scene):
    K = intrinsics()  # noqa: N806
    warped, valid = inverse_warp(scene["right"], constant_depth(PLANE_DEPTH), K, scene["right_from_left"])
    # Left pixel u samples the right image at u - 8.1: columns 0..8 fall outside.
    assert valid[..., :, :9].sum() == 0 and valid[..., :, 9:].min() == 1
    mask = valid.bool().expand_as(warped)
    assert (warped - scene["left"])[mask].abs().mean() < 5e-3

    def loss_at(depth: float) -> torch.Tensor:
        inv_depths = [1.0 / constant_depth(depth)]
        return image_reconstruction_loss(scene["left"], scene["right"], inv_depths, K, scene["right_from_left"])

    true_loss, wrong_loss = loss_at(PLANE_DEPTH), loss_at(2.0 * PLANE_DEPTH)
    assert true_loss < 0.01
    assert wrong_loss > 10.0 * true_loss


@pytest.mark.parametrize("scale_mode", list(ScaleMode))
def test_multiscale_stereo_loss_prefers_the_true_depth(scene, scale_mode):
    def loss_at(depth: float) -> torch.Tensor:
        inv_depths = [torch.full((1, 1, HEIGHT >> s, WIDTH >> s), 1.0 / depth) for s in range(4)]
        return image_reconstruction_loss(
            scene["left"], scene["right"], inv_depths, intrinsics(), scene["right_from_left"], scale_mode
        )

    true_loss = loss_at(PLANE_DEPTH)
    assert true_loss < 0.01
    assert loss_at(2.0 * PLANE_DEPTH) > 10.0 * true_loss


def test_temporal_warp_with_true_pose_reproduces_target(scene):
    K = intrinsics()  # noqa: N806
    inv_depth = [1.0 / constant_depth(PLANE_DEPTH)]
    for source, pose in (("next", "next_from_target"), ("previous", "previous_from_target")):
        true_loss = image_reconstruction_loss(scene["left"], scene[source], inv_depth, K, scene[pose])
        no_motion = image_reconstruction_loss(scene["left"], scene[source], inv_depth, K, torch.eye(4)[None])
        inverted = image_reconstruction_loss(scene["left"], scene[source], inv_depth, K, scene[pose].inverse())
        assert true_loss < 0.01
        assert no_motion > 10.0 * true_loss
        assert inverted > 10.0 * true_loss


def test_points_behind_the_source_camera_are_masked():
    depth = constant_depth(1.0)
    behind = transform(se3(translation=[0.0, 0.0, -2.0]))
    _, valid = inverse_warp(torch.rand(1, 3, HEIGHT, WIDTH), depth, intrinsics(), behind)
    assert valid.sum() == 0
    images = torch.rand(2, 3, HEIGHT, WIDTH)
    loss = image_reconstruction_loss(images[:1], images[1:], [1.0 / depth], intrinsics(), behind)
    assert loss.item() == 0.0


def test_smoothness_zero_for_constant_positive_otherwise():
    torch.manual_seed(0)
    image = torch.rand(2, 3, HEIGHT, WIDTH)
    constant = [torch.full((2, 1, HEIGHT >> s, WIDTH >> s), 0.3) for s in range(4)]
    assert smoothness_loss(constant, image).item() == 0.0
    varying = [0.1 + torch.rand(2, 1, HEIGHT >> s, WIDTH >> s) for s in range(4)]
    value = smoothness_loss(varying, image)
    assert value > 0.0
    # The paper's term is on the metric inverse depth: it scales with it ...
    assert torch.allclose(smoothness_loss([5.0 * d for d in varying], image), 5.0 * value)
    # ... while monodepth2's mean-normalised variant does not.
    normalised = smoothness_loss(varying, image, normalise=True)
    assert torch.allclose(smoothness_loss([5.0 * d for d in varying], image, normalise=True), normalised)


def test_smoothness_is_cheaper_across_image_edges():
    inv_depth = torch.full((1, 1, HEIGHT, WIDTH), 0.2)
    inv_depth[..., WIDTH // 2:] = 0.5
    flat_image = torch.full((1, 3, HEIGHT, WIDTH), 0.5)
    edge_image = flat_image.clone()
    edge_image[..., WIDTH // 2:] = 1.0
    assert edge_aware_smoothness(inv_depth, edge_image) < 0.7 * edge_aware_smoothness(inv_depth, flat_image)


def _views(scene) -> ReconstructionViews:
    return ReconstructionViews(
        target=scene["left"],
        K=intrinsics(),
        stereo=scene["right"],
        right_from_left=scene["right_from_left"],
        temporal=(scene["previous"], scene["next"]),
    )


def test_full_loss_terms_and_total(scene):
    def features(images: torch.Tensor) -> torch.Tensor:
        # A feature map that warps like the image: the image at half resolution.
        return F.avg_pool2d(images, 2)

    poses = (scene["previous_from_target"], scene["next_from_target"])
    weights = LossWeights(image_reconstruction=1.0, feature_reconstruction=0.1, smoothness=10.0)

    def loss_at(depth: float, source_from_target) -> dict[str, torch.Tensor]:
        inv_depths = [torch.full((1, 1, HEIGHT >> s, WIDTH >> s), 1.0 / depth) for s in range(4)]
        return depth_vo_feat_loss(_views(scene), inv_depths, source_from_target, weights, features)

    true = loss_at(PLANE_DEPTH, poses)
    assert set(true) == {
        "image_reconstruction_stereo",
        "image_reconstruction_temporal",
        "image_reconstruction",
        "feature_reconstruction_stereo",
        "feature_reconstruction_temporal",
        "feature_reconstruction",
        "smoothness",
        "total",
    }
    assert all(value.ndim == 0 for value in true.values())
    expected_total = true["image_reconstruction"] + 0.1 * true["feature_reconstruction"] + 10.0 * true["smoothness"]
    assert torch.allclose(true["total"], expected_total)
    assert torch.allclose(
        true["image_reconstruction"], true["image_reconstruction_stereo"] + true["image_reconstruction_temporal"]
    )
    assert true["smoothness"].item() == 0.0

    wrong_depth = loss_at(2.0 * PLANE_DEPTH, poses)
    identity = torch.eye(4)[None]
    wrong_pose = loss_at(PLANE_DEPTH, (identity, identity))
    for key in ("image_reconstruction_stereo", "feature_reconstruction_stereo"):
        assert wrong_depth[key] > 3.0 * true[key]
    for key in ("image_reconstruction_temporal", "feature_reconstruction_temporal"):
        assert wrong_pose[key] > 3.0 * true[key]
        assert torch.allclose(wrong_pose[key.replace("temporal", "stereo")], true[key.replace("temporal", "stereo")])


def test_feature_reconstruction_with_the_depth_encoder(scene):
    torch.manual_seed(0)
    features = DepthEncoderFeatures(DepthNet(DepthNetConfig(height=HEIGHT, width=WIDTH)), level=0)
    poses = (scene["previous_from_target"], scene["next_from_target"])
    identity = torch.eye(4)[None]

    def loss_at(depth: float, source_from_target) -> dict[str, torch.Tensor]:
        inv_depths = [1.0 / constant_depth(depth)]
        return depth_vo_feat_loss(_views(scene), inv_depths, source_from_target, feature_extractor=features)

    true = loss_at(PLANE_DEPTH, poses)
    wrong_depth = loss_at(2.0 * PLANE_DEPTH, poses)
    wrong_pose = loss_at(PLANE_DEPTH, (identity, identity))
    assert wrong_depth["feature_reconstruction_stereo"] > 5.0 * true["feature_reconstruction_stereo"]
    # CNN features are not equivariant to the zoom of forward motion nor near the borders, so
    # the true temporal warp leaves more residual than the stereo one; it still wins clearly.
    assert wrong_pose["feature_reconstruction_temporal"] > 1.5 * true["feature_reconstruction_temporal"]


def test_loss_input_errors(scene):
    with pytest.raises(ValueError, match="right_from_left"):
        ReconstructionViews(target=scene["left"], K=intrinsics(), stereo=scene["right"])
    with pytest.raises(ValueError, match="K must be"):
        ReconstructionViews(target=scene["left"], K=torch.eye(3), temporal=(scene["next"],))
    with pytest.raises(ValueError, match="2 temporal sources but 1 poses"):
        depth_vo_feat_loss(_views(scene), [1.0 / constant_depth(PLANE_DEPTH)], (scene["next_from_target"],))


def test_gradients_reach_both_nets_and_a_few_steps_lower_the_loss(scene):
    torch.manual_seed(0)
    small = DepthNetConfig(
        height=HEIGHT, width=WIDTH, encoder_channels=(8, 16, 32, 32, 32), decoder_channels=(32, 32, 16, 8, 8)
    )
    depth_net = DepthNet(small)
    pose_net = PoseNet(PoseNetConfig(height=HEIGHT, width=WIDTH))
    views = _views(scene)
    optimiser = torch.optim.Adam([*depth_net.parameters(), *pose_net.parameters()], lr=1e-3)

    def step() -> float:
        optimiser.zero_grad()
        inv_depths = depth_net(views.target).inv_depths
        poses = (
            pose_net.source_from_target(views.target, scene["previous"], source_is_later=False),
            pose_net.source_from_target(views.target, scene["next"], source_is_later=True),
        )
        total = depth_vo_feat_loss(views, inv_depths, poses)["total"]
        total.backward()
        optimiser.step()
        return total.item()

    first = step()
    for net in (depth_net, pose_net):
        grads = [p.grad for p in net.parameters()]
        assert all(g is not None and torch.isfinite(g).all() for g in grads)
        assert sum(g.abs().sum() for g in grads) > 0.0
    for _ in range(15):
        last = step()
    print(f"total loss {first:.4f} -> {last:.4f}")
    assert last < 0.8 * first


def test_sparse_depth_term_is_the_mean_log_error_over_sampled_pixels(scene):
    from dslam.train import sparse_depth_loss

    truth = torch.zeros(1, 1, HEIGHT, WIDTH)
    truth[0, 0, ::4, ::3] = PLANE_DEPTH  # a sparse, lidar-like sample
    exact = [torch.full((1, 1, HEIGHT >> s, WIDTH >> s), 1.0 / PLANE_DEPTH) for s in range(4)]
    assert float(sparse_depth_loss(exact, truth)) == pytest.approx(0.0, abs=1e-6)
    # Twice the depth everywhere: log 2 at every sampled pixel, whatever the scale.
    doubled = [torch.full_like(inv, 0.5 / PLANE_DEPTH) for inv in exact]
    assert float(sparse_depth_loss(doubled, truth)) == pytest.approx(np.log(2.0), rel=1e-5)
    # Only the sampled pixels count: a wrong depth where there is no sample costs nothing.
    wrong_elsewhere = exact[0].clone()
    wrong_elsewhere[0, 0, 1::4, :] = 1.0 / 50.0
    assert float(sparse_depth_loss([wrong_elsewhere], truth)) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="no pixel"):
        sparse_depth_loss(exact, torch.zeros(1, 1, HEIGHT, WIDTH))
    with pytest.raises(ValueError, match=r"\(B, 1, H, W\)"):
        sparse_depth_loss(exact, truth[0])


def test_the_depth_term_enters_the_total_only_with_a_weight(scene):
    truth = torch.zeros(1, 1, HEIGHT, WIDTH)
    truth[0, 0, ::2, ::2] = PLANE_DEPTH
    inv_depths = [torch.full((1, 1, HEIGHT >> s, WIDTH >> s), 0.5 / PLANE_DEPTH) for s in range(4)]
    poses = (scene["previous_from_target"], scene["next_from_target"])
    plain = depth_vo_feat_loss(_views(scene), inv_depths, poses, LossWeights())
    assert "depth_supervision" not in plain
    weighted = depth_vo_feat_loss(_views(scene), inv_depths, poses, LossWeights(depth_supervision=2.0),
                                  depth_truth=truth)
    assert float(weighted["depth_supervision"]) == pytest.approx(np.log(2.0), rel=1e-5)
    assert float(weighted["total"]) == pytest.approx(float(plain["total"]) + 2.0 * np.log(2.0), rel=1e-5)
    with pytest.raises(ValueError, match="needs depth_truth"):
        depth_vo_feat_loss(_views(scene), inv_depths, poses, LossWeights(depth_supervision=1.0))
