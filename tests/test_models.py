"""Pose and depth networks: published layer list, shapes, conventions, runtime input checks."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from dslam.geometry import se3_from_vec6
from dslam.models import (
    DepthEncoderFeatures,
    DepthNet,
    DepthNetConfig,
    PoseNet,
    PoseNetConfig,
    invert_se3,
    pose_vec_to_matrix,
    pose_vec_to_matrix_numpy,
)

SMALL_POSE = PoseNetConfig(height=32, width=96)
SMALL_DEPTH = DepthNetConfig(height=32, width=96)


@pytest.fixture(autouse=True)
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def test_pose_net_layers_as_published_at_608x160():
    net = PoseNet(PoseNetConfig(height=160, width=608))
    convs = [m for m in net.modules() if isinstance(m, nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride, c.padding) for c in convs] == [
        (6, 16, (7, 7), (2, 2), (3, 3)),
        (16, 32, (5, 5), (2, 2), (2, 2)),
        (32, 64, (3, 3), (2, 2), (1, 1)),
        (64, 128, (3, 3), (2, 2), (1, 1)),
        (128, 256, (3, 3), (2, 2), (1, 1)),
        (256, 256, (3, 3), (2, 2), (1, 1)),
    ]
    # Every convolution is followed by a ReLU.
    encoder = list(net.encoder)
    assert [type(m) for m in encoder] == [nn.Conv2d, nn.ReLU] * 6
    assert net.config.feature_shape == (256, 3, 10)
    head = list(net.head)
    linears = [m for m in head if isinstance(m, nn.Linear)]
    assert [(fc.in_features, fc.out_features) for fc in linears] == [(256 * 3 * 10, 512), (512, 512), (512, 6)]
    assert [type(m) for m in head] == [nn.Flatten, nn.Linear, nn.ReLU, nn.Linear, nn.ReLU, nn.Linear]

    conv_params = sum(c.in_channels * c.out_channels * c.kernel_size[0] ** 2 + c.out_channels for c in convs)
    fc_params = sum(fc.in_features * fc.out_features + fc.out_features for fc in linears)
    count = sum(p.numel() for p in net.parameters())
    print(f"pose net parameters at 608x160: {count} ({conv_params} conv, {fc_params} FC)")
    assert count == conv_params + fc_params == 5_193_558


def test_pose_net_flatten_size_follows_the_config():
    # 32 -> 16 -> 8 -> 4 -> 2 -> 1 -> 1 and 96 -> 48 -> 24 -> 12 -> 6 -> 3 -> 2.
    assert SMALL_POSE.feature_shape == (256, 1, 2)
    assert PoseNetConfig(height=128, width=416).feature_shape == (256, 2, 7)


def test_pose_net_output_shape_and_near_identity_start():
    torch.manual_seed(0)
    net = PoseNet(SMALL_POSE)
    pose_vec = net(torch.rand(3, 6, 32, 96))
    assert pose_vec.shape == (3, 6)
    assert pose_vec.abs().max() < 1e-2
    transform = net.cam1_from_cam2(torch.rand(2, 3, 32, 96), torch.rand(2, 3, 32, 96))
    assert transform.shape == (2, 4, 4)
    assert torch.allclose(transform, torch.eye(4).expand(2, 4, 4), atol=2e-2)


def test_pose_net_rejects_wrong_input_with_a_clear_error():
    net = PoseNet(SMALL_POSE)
    with pytest.raises(ValueError, match=r"image_pair.*\(B, 6, 32, 96\).*\(1, 3, 32, 96\)"):
        net(torch.rand(1, 3, 32, 96))
    with pytest.raises(ValueError, match="floating"):
        net(torch.zeros(1, 6, 32, 96, dtype=torch.uint8))
    with pytest.raises(ValueError, match="kernels must be odd"):
        PoseNetConfig(conv_kernels=(7, 5, 3, 3, 3, 4))


def test_pose_net_gray_input():
    net = PoseNet(PoseNetConfig(height=32, width=96, channels_per_image=1))
    assert net(torch.rand(2, 2, 32, 96)).shape == (2, 6)


def test_pose_vec_to_matrix_matches_numpy_geometry():
    rng = np.random.default_rng(7)
    vecs = np.concatenate(
        [
            rng.normal(0.0, 1.0, (20, 6)),
            np.zeros((1, 6)),
            np.array([[0.1, -0.2, 1.0, 1e-5, -2e-5, 3e-6], [0.0, 0.0, 0.0, 0.0, np.pi - 1e-3, 0.0]]),
        ]
    )
    torch_result = pose_vec_to_matrix(torch.from_numpy(vecs)).numpy()
    expected = np.stack([se3_from_vec6(v) for v in vecs])
    np.testing.assert_allclose(torch_result, expected, atol=1e-12)
    np.testing.assert_allclose(pose_vec_to_matrix_numpy(vecs), expected, atol=1e-15)
    np.testing.assert_allclose(pose_vec_to_matrix_numpy(vecs[0]), expected[0], atol=1e-15)


def test_pose_vec_to_matrix_gradient_at_identity_is_the_generator():
    # d R / d r_z at r = 0 is the generator [[0, -1, 0], [1, 0, 0], [0, 0, 0]].
    vec = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    pose_vec_to_matrix(vec)[0, 1, 0].backward()
    assert torch.allclose(vec.grad, torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]], dtype=torch.float64))


def test_invert_se3_is_the_inverse():
    rng = np.random.default_rng(3)
    transforms = pose_vec_to_matrix(torch.from_numpy(rng.normal(0.0, 1.0, (5, 6))))
    identity = torch.eye(4, dtype=torch.float64).expand(5, 4, 4)
    assert torch.allclose(transforms @ invert_se3(transforms), identity, atol=1e-12)
    assert torch.allclose(invert_se3(transforms) @ transforms, identity, atol=1e-12)


class _FixedPoseNet(PoseNet):
    """A pose net whose output is a fixed vector, to test the frame-order logic around it."""

    def __init__(self, vec6: torch.Tensor) -> None:
        super().__init__(SMALL_POSE)
        self.vec6 = vec6

    def forward(self, image_pair: torch.Tensor) -> torch.Tensor:
        return self.vec6.expand(image_pair.shape[0], 6)


def test_source_from_target_feeds_time_order():
    vec = torch.tensor([0.1, 0.0, 0.9, 0.0, 0.02, 0.0])
    net = _FixedPoseNet(vec)
    frame = torch.rand(2, 3, 32, 96)
    predicted = pose_vec_to_matrix(vec[None]).expand(2, 4, 4)
    # Earlier source: the net's (source, target) output is source_from_target itself.
    assert torch.allclose(net.source_from_target(frame, frame, source_is_later=False), predicted)
    # Later source: the net gives target_from_source, so the result is its inverse.
    assert torch.allclose(net.source_from_target(frame, frame, source_is_later=True), invert_se3(predicted), atol=1e-6)


def test_depth_net_scales_range_and_features():
    torch.manual_seed(0)
    net = DepthNet(SMALL_DEPTH)
    out = net(torch.rand(2, 3, 32, 96))
    assert [tuple(d.shape) for d in out.inv_depths] == [(2, 1, 32, 96), (2, 1, 16, 48), (2, 1, 8, 24), (2, 1, 4, 12)]
    assert [tuple(f.shape) for f in out.features] == [
        (2, 16, 16, 48),
        (2, 32, 8, 24),
        (2, 64, 4, 12),
        (2, 128, 2, 6),
        (2, 256, 1, 3),
    ]
    low, high = SMALL_DEPTH.inv_depth_range
    assert (low, high) == (1.0 / 100.0, 1.0 / 0.5)
    for inv_depth in out.inv_depths:
        assert inv_depth.min() >= low and inv_depth.max() <= high
    assert [spec.name for spec in net.output_specs][:4] == ["inv_depth_0", "inv_depth_1", "inv_depth_2", "inv_depth_3"]


def test_depth_net_config_and_input_errors():
    with pytest.raises(ValueError, match="multiple of 32"):
        DepthNetConfig(height=30, width=96)
    with pytest.raises(ValueError, match="min_depth"):
        DepthNetConfig(height=32, width=96, min_depth=5.0, max_depth=1.0)
    with pytest.raises(ValueError, match=r"images.*\(B, 3, 32, 96\).*\(1, 3, 64, 96\)"):
        DepthNet(SMALL_DEPTH)(torch.rand(1, 3, 64, 96))


def test_encoder_features_are_a_frozen_copy():
    torch.manual_seed(1)
    net = DepthNet(SMALL_DEPTH)
    images = torch.rand(2, 3, 32, 96)
    extractor = DepthEncoderFeatures(net, level=1)
    assert not any(p.requires_grad for p in extractor.parameters())
    expected = net(images).features[1]
    assert torch.allclose(extractor(images), expected)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1)
    assert torch.allclose(extractor(images), expected)
    with pytest.raises(ValueError, match="level"):
        DepthEncoderFeatures(net, level=5)


# The TorchScript exporter (dynamo=False) is the one brevitas' QCDQ export needs; it warns that it is legacy.
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_pose_net_exports_to_onnx_and_runs_the_same(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(2)
    net = PoseNet(SMALL_POSE).eval()
    pair = torch.rand(2, 6, 32, 96)
    path = tmp_path / "pose_net.onnx"
    torch.onnx.export(net, (pair,), str(path), dynamo=False, input_names=["image_pair"], output_names=["pose_vec"])
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (onnx_out,) = session.run(None, {"image_pair": pair.numpy()})
    with torch.no_grad():
        np.testing.assert_allclose(onnx_out, net(pair).numpy(), atol=1e-6)


def test_rotation_scale_scales_only_the_rotation_outputs_and_rescaled_weights_predict_the_same():
    from dslam.models.pose_net import rescale_pose_output

    torch.manual_seed(3)
    plain = PoseNet(PoseNetConfig(height=64, width=128)).eval()
    scaled = PoseNet(PoseNetConfig(height=64, width=128, rotation_scale=0.01)).eval()
    pair = torch.rand(2, 6, 64, 128)
    scaled.load_state_dict(plain.state_dict())
    with torch.no_grad():
        raw, shrunk = plain(pair), scaled(pair)
    assert torch.allclose(shrunk[:, :3], raw[:, :3]) and torch.allclose(shrunk[:, 3:], raw[:, 3:] * 0.01)
    scaled.load_state_dict(rescale_pose_output(plain.state_dict(), 1.0, 0.01))
    with torch.no_grad():
        assert torch.allclose(scaled(pair), raw, atol=1e-6)
    assert "output_scale" not in scaled.state_dict()  # not persistent: old files load unchanged
    with pytest.raises(ValueError, match="rotation_scale"):
        PoseNetConfig(rotation_scale=0.0)
    with pytest.raises(ValueError, match="head"):
        rescale_pose_output({"encoder.0.weight": torch.zeros(1)}, 1.0, 0.01)
