"""Depth CNN: a small encoder-decoder predicting inverse depth at four scales.

Outputs
-------
"Disparity" in this code base means *inverse depth* in 1/m (monodepth2's usage), not a pixel
offset; for a rectified stereo pair the pixel disparity is ``fx * baseline * inv_depth``. Each
scale ``s`` (0 = full resolution, then 1/2, 1/4, 1/8) ends in a sigmoid ``sigma`` mapped to the
depth range ``[min_depth, max_depth]``::

    inv_depth = 1 / max_depth + (1 / min_depth - 1 / max_depth) * sigma

so ``depth = 1 / inv_depth`` lies in ``[min_depth, max_depth]`` (default 0.5 m to 100 m: metric,
as stereo training with a known baseline makes it).

Architecture
------------
Encoder: five levels, each a stride-2 3x3 convolution (7x7 at the first level) and a 3x3
convolution, both with ReLU; level ``l`` has resolution ``1 / 2**(l+1)``. Decoder: from the
coarsest level up, 3x3 conv + ELU, nearest upsampling x2, concatenation with the encoder map of
that resolution (skip connection), 3x3 conv + ELU; inverse-depth heads (3x3 conv + sigmoid) on the
four finest decoder levels. No batch norm, so train and eval modes compute the same function.
The heads' biases start at the sigmoid value of ``init_depth`` (10 m): a net that starts at the
mid-range sigmoid would predict about 1 m everywhere, a stereo disparity of a third of the
image width, where the photometric loss has no useful gradient.
The input size must be a multiple of 32.

Default widths (encoder 16-32-64-128-256, decoder 128-64-32-16-8; 1.97 M parameters) are sized
for CPU training: forward + backward at 608x160, batch 4, took 0.5-0.6 s on one thread of the
2-core development machine (the pose net adds about 0.15 s per image pair).

The encoder's maps are returned too: frozen after a first training stage, they are the deep
features of the paper's feature-reconstruction loss (see :class:`DepthEncoderFeatures`).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from dslam.models.spec import TensorSpec

__all__ = [
    "DepthEncoderFeatures",
    "DepthNet",
    "DepthNetConfig",
    "DepthNetOutput",
]

INPUT_MEAN = 0.5


@dataclass(frozen=True)
class DepthNetConfig:
    """Shape and output range of the depth network.

    ``height`` x ``width``: input size in pixels, multiples of ``2 ** len(encoder_channels)``.
    ``encoder_channels``: channels of the five encoder levels (finest first).
    ``decoder_channels``: channels of the five decoder levels (coarsest first).
    ``min_depth`` / ``max_depth``: range of the predicted depth in metres.
    ``num_scales``: number of inverse-depth outputs (finest first), at most the decoder levels.
    ``init_depth``: the depth (m) every pixel has before training (the heads' initial bias).
    """

    height: int = 160
    width: int = 608
    in_channels: int = 3
    encoder_channels: tuple[int, ...] = (16, 32, 64, 128, 256)
    decoder_channels: tuple[int, ...] = (128, 64, 32, 16, 8)
    min_depth: float = 0.5
    max_depth: float = 100.0
    num_scales: int = 4
    init_depth: float = 10.0

    def __post_init__(self) -> None:
        if len(self.encoder_channels) != len(self.decoder_channels):
            raise ValueError(
                "DepthNetConfig: encoder_channels and decoder_channels must have the same length, got "
                f"{self.encoder_channels} and {self.decoder_channels}"
            )
        multiple = self.downsampling
        if self.height % multiple or self.width % multiple or self.height < 1 or self.width < 1:
            raise ValueError(
                f"DepthNetConfig: image size {self.width}x{self.height} must be a positive multiple of {multiple}"
            )
        if not 0.0 < self.min_depth < self.max_depth:
            raise ValueError(f"DepthNetConfig: need 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        if not self.min_depth < self.init_depth < self.max_depth:
            raise ValueError(f"DepthNetConfig: init_depth must lie in ({self.min_depth}, {self.max_depth}), "
                             f"got {self.init_depth}")
        if not 1 <= self.num_scales <= len(self.decoder_channels):
            raise ValueError(
                f"DepthNetConfig: num_scales must be in 1..{len(self.decoder_channels)}, got {self.num_scales}"
            )

    @property
    def downsampling(self) -> int:
        """Resolution ratio between the input and the coarsest encoder map."""
        return 2 ** len(self.encoder_channels)

    @property
    def inv_depth_range(self) -> tuple[float, float]:
        """``(min, max)`` of the predicted inverse depth, 1/m."""
        return 1.0 / self.max_depth, 1.0 / self.min_depth


class DepthNetOutput(NamedTuple):
    """What :class:`DepthNet` returns.

    ``inv_depths[s]``: ``(B, 1, H / 2**s, W / 2**s)`` inverse depth (1/m), ``s = 0`` full resolution.
    ``features[l]``: ``(B, encoder_channels[l], H / 2**(l+1), W / 2**(l+1))`` encoder maps.
    """

    inv_depths: tuple[torch.Tensor, ...]
    features: tuple[torch.Tensor, ...]


def _conv(in_channels: int, out_channels: int, kernel: int = 3, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_channels, out_channels, kernel, stride=stride, padding=kernel // 2)


class _Encoder(nn.Module):
    """``(B, C, H, W)`` in [0, 1] -> tuple of per-level maps, finest first."""

    def __init__(self, in_channels: int, channels: tuple[int, ...]) -> None:
        super().__init__()
        levels = []
        previous = in_channels
        for level, width in enumerate(channels):
            first_kernel = 7 if level == 0 else 3
            levels.append(
                nn.Sequential(
                    _conv(previous, width, first_kernel, stride=2),
                    nn.ReLU(inplace=True),
                    _conv(width, width),
                    nn.ReLU(inplace=True),
                )
            )
            previous = width
        self.levels = nn.ModuleList(levels)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        maps = []
        x = images - INPUT_MEAN
        for level in self.levels:
            x = level(x)
            maps.append(x)
        return tuple(maps)


class DepthNet(nn.Module):
    """Inverse depth at ``num_scales`` scales, plus the encoder maps, from one image.

    Example::

        net = DepthNet(DepthNetConfig(height=160, width=608))
        out = net(images)                     # images: (B, 3, 160, 608) in [0, 1]
        depth = 1.0 / out.inv_depths[0]       # (B, 1, 160, 608), metres in [0.5, 100]
    """

    def __init__(self, config: DepthNetConfig = DepthNetConfig()) -> None:
        super().__init__()
        self.config = config
        height, width = config.height, config.width
        self.input_specs = (
            TensorSpec("images", ("B", config.in_channels, height, width), "one image per sample, floats in [0, 1]"),
        )
        self.output_specs = tuple(
            TensorSpec(f"inv_depth_{s}", ("B", 1, height >> s, width >> s), "inverse depth, 1/m")
            for s in range(config.num_scales)
        ) + tuple(
            TensorSpec(f"feature_{level}", ("B", c, height >> (level + 1), width >> (level + 1)), "encoder map")
            for level, c in enumerate(config.encoder_channels)
        )
        self.encoder = _Encoder(config.in_channels, config.encoder_channels)

        # Decoder level i works at resolution 1 / 2**(n - 1 - i) after its upsampling, where n is
        # the number of levels; its skip is encoder level n - 2 - i (none at full resolution).
        num_levels = len(config.encoder_channels)
        self.reduce = nn.ModuleList()
        self.fuse = nn.ModuleList()
        previous = config.encoder_channels[-1]
        for i, width_out in enumerate(config.decoder_channels):
            skip_level = num_levels - 2 - i
            skip_channels = config.encoder_channels[skip_level] if skip_level >= 0 else 0
            self.reduce.append(nn.Sequential(_conv(previous, width_out), nn.ELU(inplace=True)))
            self.fuse.append(nn.Sequential(_conv(width_out + skip_channels, width_out), nn.ELU(inplace=True)))
            previous = width_out
        # Heads on the num_scales finest decoder levels, stored finest first (scale 0 first).
        self.heads = nn.ModuleList(
            nn.Sequential(_conv(config.decoder_channels[num_levels - 1 - s], 1), nn.Sigmoid())
            for s in range(config.num_scales)
        )
        low, high = config.inv_depth_range
        sigma = (1.0 / config.init_depth - low) / (high - low)
        with torch.no_grad():
            for head in self.heads:
                head[0].bias.fill_(math.log(sigma / (1.0 - sigma)))

    def forward(self, images: torch.Tensor) -> DepthNetOutput:
        """``(B, C, H, W)`` in [0, 1] -> :class:`DepthNetOutput` (see there for shapes)."""
        self.input_specs[0].check(images, type(self).__name__)
        features = self.encoder(images)
        num_levels = len(features)
        low, high = self.config.inv_depth_range
        inv_depths: list[torch.Tensor | None] = [None] * self.config.num_scales
        x = features[-1]
        for i, (reduce, fuse) in enumerate(zip(self.reduce, self.fuse)):
            x = F.interpolate(reduce(x), scale_factor=2.0, mode="nearest")
            skip_level = num_levels - 2 - i
            if skip_level >= 0:
                x = torch.cat([x, features[skip_level]], dim=1)
            x = fuse(x)
            scale = num_levels - 1 - i
            if scale < self.config.num_scales:
                inv_depths[scale] = low + (high - low) * self.heads[scale](x)
        return DepthNetOutput(tuple(inv_depths), features)


class DepthEncoderFeatures(nn.Module):
    """Frozen deep features from a (trained) depth encoder: ``(B, C, H, W)`` -> ``(B, C_l, h, w)``.

    A copy of ``depth_net``'s encoder up to ``level`` (0-based; level ``l`` is at resolution
    ``1 / 2**(l+1)``) with gradients off: later training of ``depth_net`` does not change it. The
    default level 1 (1/4 resolution) is our choice; the feature level is a hyper-parameter.
    """

    def __init__(self, depth_net: DepthNet, level: int = 1) -> None:
        super().__init__()
        num_levels = len(depth_net.encoder.levels)
        if not 0 <= level < num_levels:
            raise ValueError(f"DepthEncoderFeatures: level must be in 0..{num_levels - 1}, got {level}")
        self.level = level
        self.input_spec = depth_net.input_specs[0]
        self.levels = nn.Sequential(*copy.deepcopy(list(depth_net.encoder.levels[: level + 1])))
        self.requires_grad_(False)
        self.eval()

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        self.input_spec.check(images, type(self).__name__)
        return self.levels(images - INPUT_MEAN)
