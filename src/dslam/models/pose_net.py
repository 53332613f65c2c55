"""The Depth-VO-Feat pose CNN (Zhan et al., CVPR 2018): two frames in, one relative pose out.

Frame order and parametrisation
-------------------------------
The input is two images stacked on channels, ``(B, 2C, H, W)``: channels ``[:C]`` are *frame 1*,
channels ``[C:]`` are *frame 2*. The output 6-vector is ``[tx, ty, tz, rx, ry, rz]``: a
translation in metres, then an axis-angle rotation in radians (the same layout as
:func:`dslam.geometry.se3_from_vec6`). It is the transform ``cam1_from_cam2``: it maps points in
camera-2 coordinates to camera-1 coordinates, ``p_cam1 = R @ p_cam2 + t``. For consecutive frames
fed in time order ``(t, t+1)`` the trajectory grows as
``world_from_cam[t+1] = world_from_cam[t] @ pose_vec_to_matrix(net(stack(t, t+1)))``.

Camera axes are KITTI's (x right, y down, z forward), so driving forward gives ``tz > 0``.

Input normalisation is part of the model: callers pass images as floats in ``[0, 1]`` (uint8
divided by 255) and :meth:`PoseNet.forward` subtracts 0.5.

Architecture, as published
--------------------------
Six stride-2 convolutions, each followed by ReLU, with padding ``k // 2``:
16 k7, 32 k5, 64 k3, 128 k3, 256 k3, 256 k3; then fully connected 512 -> 512 -> 6 with ReLU
between the FC layers and none on the output. At 608x160 the last feature map is 256 x 3 x 10.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from torch import nn

from dslam.geometry import se3_from_vec6
from dslam.models.spec import TensorSpec

__all__ = [
    "PoseNet",
    "PoseNetConfig",
    "invert_se3",
    "pose_vec_to_matrix",
    "output_scale",
    "pose_vec_to_matrix_numpy",
    "rescale_pose_output",
]

# Images arrive in [0, 1]; the network sees them centred on zero.
INPUT_MEAN = 0.5


def _conv_output_size(size: int, kernel: int, stride: int = 2) -> int:
    """Output length of a convolution with padding ``kernel // 2``."""
    padding = kernel // 2
    return (size + 2 * padding - kernel) // stride + 1


@dataclass(frozen=True)
class PoseNetConfig:
    """Shape of the pose network.

    ``height`` x ``width``: the input image size in pixels (KITTI-like 608x160 by default).
    ``channels_per_image``: 3 for RGB, 1 for grayscale; the input has twice as many channels.
    ``conv_channels`` / ``conv_kernels``: the six stride-2 convolutions of the paper.
    ``fc_width``: width of the two hidden fully connected layers.
    ``output_init_scale``: factor on the default initialisation of the last layer (bias 0), so
    that training starts near the identity motion.
    ``rotation_scale``: the rotation outputs are the last layer's values times this factor
    (translations are not scaled). Per-frame rotations are around 0.01 rad against translations
    around 1 m; with 0.01 the layer's raw outputs have one magnitude, so an optimiser step moves
    both by comparable relative amounts and an 8-bit last layer (one power-of-two scale for all
    six rows) resolves both. 1.0 (no scaling) is the value of files written before it existed.
    """

    height: int = 160
    width: int = 608
    channels_per_image: int = 3
    conv_channels: tuple[int, ...] = (16, 32, 64, 128, 256, 256)
    conv_kernels: tuple[int, ...] = (7, 5, 3, 3, 3, 3)
    fc_width: int = 512
    output_init_scale: float = 0.01
    rotation_scale: float = 1.0

    def __post_init__(self) -> None:
        if not self.rotation_scale > 0:
            raise ValueError(f"PoseNetConfig: rotation_scale must be positive, got {self.rotation_scale}")
        if self.height < 1 or self.width < 1:
            raise ValueError(f"PoseNetConfig: image size must be positive, got {self.width}x{self.height}")
        if self.channels_per_image < 1:
            raise ValueError(f"PoseNetConfig: channels_per_image must be >= 1, got {self.channels_per_image}")
        if len(self.conv_channels) != len(self.conv_kernels) or not self.conv_channels:
            raise ValueError(
                "PoseNetConfig: conv_channels and conv_kernels must be non-empty and of equal length, got "
                f"{self.conv_channels} and {self.conv_kernels}"
            )
        if any(k % 2 == 0 for k in self.conv_kernels):
            raise ValueError(f"PoseNetConfig: kernels must be odd, got {self.conv_kernels}")

    @property
    def input_channels(self) -> int:
        return 2 * self.channels_per_image

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """``(C, h, w)`` of the last convolution's output, computed from the input size."""
        height, width = self.height, self.width
        for kernel in self.conv_kernels:
            height, width = _conv_output_size(height, kernel), _conv_output_size(width, kernel)
        return self.conv_channels[-1], height, width


class PoseNet(nn.Module):
    """Relative pose ``cam1_from_cam2`` from a stacked image pair (see the module docstring).

    Example::

        net = PoseNet(PoseNetConfig(height=160, width=608))
        pair = torch.cat([frame_t, frame_t1], dim=1)        # (B, 6, 160, 608) in [0, 1]
        cam_t_from_cam_t1 = pose_vec_to_matrix(net(pair))  # (B, 4, 4)
    """

    output_specs = (TensorSpec("pose_vec", ("B", 6), "[tx, ty, tz, rx, ry, rz] of cam1_from_cam2 (m, rad)"),)

    def __init__(self, config: PoseNetConfig = PoseNetConfig()) -> None:
        super().__init__()
        self.config = config
        self.input_specs = (
            TensorSpec(
                "image_pair",
                ("B", config.input_channels, config.height, config.width),
                "frame 1 then frame 2 stacked on channels, floats in [0, 1]",
            ),
        )
        layers: list[nn.Module] = []
        in_channels = config.input_channels
        for out_channels, kernel in zip(config.conv_channels, config.conv_kernels):
            conv = nn.Conv2d(in_channels, out_channels, kernel, stride=2, padding=kernel // 2)
            layers += [conv, nn.ReLU(inplace=True)]
            in_channels = out_channels
        self.encoder = nn.Sequential(*layers)
        channels, height, width = config.feature_shape
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(channels * height * width, config.fc_width),
            nn.ReLU(inplace=True),
            nn.Linear(config.fc_width, config.fc_width),
            nn.ReLU(inplace=True),
            nn.Linear(config.fc_width, 6),
        )
        last = self.head[-1]
        with torch.no_grad():
            last.weight.mul_(config.output_init_scale)
            last.bias.zero_()
        self.register_buffer("output_scale", output_scale(config), persistent=False)

    def forward(self, image_pair: torch.Tensor) -> torch.Tensor:
        """``(B, 2C, H, W)`` image pair in [0, 1] -> ``(B, 6)`` pose vector of ``cam1_from_cam2``."""
        self.input_specs[0].check(image_pair, type(self).__name__)
        return self.head(self.encoder(image_pair - INPUT_MEAN)) * self.output_scale

    def cam1_from_cam2(self, frame1: torch.Tensor, frame2: torch.Tensor) -> torch.Tensor:
        """``(B, C, H, W)`` frames 1 and 2 -> ``(B, 4, 4)`` transform ``cam1_from_cam2``."""
        return pose_vec_to_matrix(self(torch.cat([frame1, frame2], dim=1)))

    def source_from_target(self, target: torch.Tensor, source: torch.Tensor, source_is_later: bool) -> torch.Tensor:
        """``(B, 4, 4)`` ``cam_source_from_cam_target`` for a warping loss, pairs fed in time order.

        The network always sees (earlier, later), as it does in VO: for a later source it predicts
        ``target_from_source`` and the result is its inverse; for an earlier one it predicts
        ``source_from_target`` directly. ``target``, ``source``: ``(B, C, H, W)`` in [0, 1].
        """
        if source_is_later:
            return invert_se3(self.cam1_from_cam2(target, source))
        return self.cam1_from_cam2(source, target)


def output_scale(config: PoseNetConfig) -> torch.Tensor:
    """``(6,)`` factors from the last layer's values to ``[t (m), r (rad)]`` (see ``rotation_scale``)."""
    return torch.tensor([1.0, 1.0, 1.0] + [config.rotation_scale] * 3)


def rescale_pose_output(state_dict: dict, from_rotation_scale: float, to_rotation_scale: float) -> dict:
    """A pose-net ``state_dict`` with the rotation rows of its last layer rescaled so that a net of
    ``rotation_scale = to_rotation_scale`` predicts what the ``from_rotation_scale`` one did.

    Used to start a run with another output scale from trained weights. The last linear layer is
    the ``head.N`` with the largest ``N`` (the key layout of :class:`PoseNet`).
    """
    factor = float(from_rotation_scale) / float(to_rotation_scale)
    heads = [int(key.split(".")[1]) for key in state_dict if key.startswith("head.") and key.endswith(".weight")]
    if not heads:
        raise ValueError("rescale_pose_output: no head.N.weight in the state dict (not a PoseNet?)")
    out = dict(state_dict)
    for key in (f"head.{max(heads)}.weight", f"head.{max(heads)}.bias"):
        if key not in out or out[key].shape[0] != 6:
            raise ValueError(f"rescale_pose_output: {key} is not a 6-row output layer")
        value = out[key].clone()
        value[3:] *= factor
        out[key] = value
    return out


def pose_vec_to_matrix(pose_vec: torch.Tensor) -> torch.Tensor:
    """``(B, 6)`` ``[tx, ty, tz, rx, ry, rz]`` -> ``(B, 4, 4)`` rigid transforms (differentiable).

    Torch mirror of :func:`pose_vec_to_matrix_numpy` / :func:`dslam.geometry.se3_from_vec6`.
    """
    if pose_vec.ndim != 2 or pose_vec.shape[1] != 6:
        raise ValueError(f"pose_vec_to_matrix: expected shape (B, 6), got {tuple(pose_vec.shape)}")
    rotation = axis_angle_to_rotation_matrix(pose_vec[:, 3:])
    top = torch.cat([rotation, pose_vec[:, :3, None]], dim=2)
    bottom = pose_vec.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(pose_vec.shape[0], 1, 4)
    return torch.cat([top, bottom], dim=1)


def pose_vec_to_matrix_numpy(pose_vec: np.ndarray) -> np.ndarray:
    """``(N, 6)`` or ``(6,)`` pose vectors -> ``(N, 4, 4)`` or ``(4, 4)`` transforms, on the host."""
    pose_vec = np.asarray(pose_vec, dtype=float)
    if pose_vec.shape == (6,):
        return se3_from_vec6(pose_vec)
    if pose_vec.ndim != 2 or pose_vec.shape[1] != 6:
        raise ValueError(f"pose_vec_to_matrix_numpy: expected shape (N, 6) or (6,), got {pose_vec.shape}")
    return np.stack([se3_from_vec6(row) for row in pose_vec]) if len(pose_vec) else np.zeros((0, 4, 4))


def invert_se3(a_from_b: torch.Tensor) -> torch.Tensor:
    """``(B, 4, 4)`` rigid transforms ``a_from_b`` -> ``b_from_a`` (differentiable)."""
    rotation_t = a_from_b[:, :3, :3].transpose(1, 2)
    translation = -rotation_t @ a_from_b[:, :3, 3:]
    bottom = a_from_b[:, 3:, :]
    return torch.cat([torch.cat([rotation_t, translation], dim=2), bottom], dim=1)
