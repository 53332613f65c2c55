"""Convolutional encoders for place recognition: VGG-16 to conv5_3, and a lighter VGG-like stack.

Both are plain stacks of 3x3 convolutions (padding 1, each followed by ReLU) in *stages*, with a
2x2 max-pool (stride 2) between stages, as in VGG (Simonyan and Zisserman, 2015). As in NetVLAD
(Arandjelovic et al., CVPR 2016) the ReLU after the very last convolution is removed: the encoder
returns the pre-activation conv5_3 responses, whose negative values carry information the VLAD
layer can use.

Input
-----
``(B, 3, H, W)`` RGB floats in ``[0, 1]``. The normalisation the weights expect is part of
:meth:`ConvEncoder.forward`, chosen by :attr:`EncoderConfig.normalization`:

* ``"imagenet"`` (default): ``(x - mean) / std`` with the ImageNet RGB mean and standard deviation
  (torchvision's convention);
* ``"caffe"``: ``255 x - mean_rgb`` with the Caffe VGG means (:data:`CAFFE_MEAN_BGR`, here in RGB
  order) and no scaling: 0-255 pixel values minus the mean, the convention of Caffe-trained VGG
  weights such as HED's (:mod:`dslam.models.pretrained`). Caffe feeds BGR; the converter reverses
  the first convolution's input channels instead, which is exact, so the encoder still takes RGB.

Output
------
``(B, D, h, w)`` local features, ``D = stages[-1][-1]``, ``h = H // s``, ``w = W // s`` with the
output stride ``s = first_stride * 2 ** (len(stages) - 1)`` (each pool floors odd sizes).

Presets
-------
:data:`VGG16_CONV5`: VGG-16's 13 convolutions, 64-64 / 128-128 / 256x3 / 512x3 / 512x3, stride 16,
D = 512; 29.7 G multiply-accumulates at 608x160, 14.7 M parameters. Its ``features`` Sequential
has the module indices of torchvision's ``vgg16().features[:29]``, so an ImageNet state dict saved
from torchvision loads into it key for key (torchvision itself is not a dependency).

:data:`LIGHT_VGG` (the default for this CPU): 9 convolutions, the first with stride 2, widths
32-32 / 64-64 / 128-128 / 256x3, stride 16, D = 256; 1.49 G multiply-accumulates at 608x160,
1.76 M parameters (20x fewer MACs than VGG-16). Its widths were chosen by measurement: ONNX Runtime
fp32 on one core of the shared 2-core development machine, 608x160, batch 1, ran it in 30-55 ms
(median; fastest runs 27-42 ms) while other work kept the load average at 1.7-3.5. In the same
runs VGG-16 took 16-20x as long (820-900 ms, against 346 ms in the field notes' quieter
measurement), which puts this encoder near 20 ms on an idle core. Torch eager is 1.3-3x slower
than ONNX Runtime on one thread (channels-last memory helps it). ``benchmarks/bench_place.py``
prints the current figures.

Multiply-accumulates are counted analytically by :func:`conv_macs`: a 3x3 convolution from C_in to
C_out channels on an output map of h x w costs ``9 * C_in * C_out * h * w`` MACs (bias, ReLU and
pooling are not counted).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dslam.models.spec import TensorSpec

__all__ = [
    "CAFFE_MEAN_BGR",
    "IMAGENET_MEAN",
    "NORMALIZATIONS",
    "IMAGENET_STD",
    "LIGHT_VGG",
    "VGG16_CONV5",
    "ConvEncoder",
    "EncoderConfig",
    "conv_macs",
    "encoder_preset",
]

# Per-channel RGB statistics of ImageNet, the normalisation ImageNet-trained VGG weights expect.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# Per-channel BGR means (0-255) that Caffe's VGG-16 subtracts, without scaling (HED's preprocessing).
CAFFE_MEAN_BGR = (104.00699, 116.66877, 122.67892)
#: The input normalisations :class:`ConvEncoder` can apply (module docstring).
NORMALIZATIONS = ("imagenet", "caffe")


@dataclass(frozen=True)
class EncoderConfig:
    """A VGG-like encoder: stages of 3x3 convolutions separated by 2x2 max-pools.

    ``name``: a label for cards and tables.
    ``stages``: output channels of each convolution, stage by stage (finest first).
    ``first_stride``: stride of the very first convolution (1 in VGG; 2 halves all the work after it).
    ``in_channels``: 3 (RGB).
    ``final_relu``: whether the last convolution keeps its ReLU (False, as NetVLAD crops VGG).
    ``normalization``: how [0, 1] RGB input is normalised for the weights (:data:`NORMALIZATIONS`,
    module docstring): ``"imagenet"`` or ``"caffe"``.
    """

    name: str
    stages: tuple[tuple[int, ...], ...]
    first_stride: int = 1
    in_channels: int = 3
    final_relu: bool = False
    normalization: str = "imagenet"

    def __post_init__(self) -> None:
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"EncoderConfig {self.name!r}: normalization must be one of {NORMALIZATIONS}, "
                             f"got {self.normalization!r}")
        if self.normalization == "caffe" and self.in_channels != 3:
            raise ValueError(f"EncoderConfig {self.name!r}: the caffe normalization is for 3-channel RGB input")
        if not self.stages or any(not stage for stage in self.stages):
            raise ValueError(f"EncoderConfig {self.name!r}: stages must be non-empty tuples of widths, got {self.stages}")
        if any(width < 1 for stage in self.stages for width in stage):
            raise ValueError(f"EncoderConfig {self.name!r}: channel widths must be positive, got {self.stages}")
        if self.first_stride not in (1, 2):
            raise ValueError(f"EncoderConfig {self.name!r}: first_stride must be 1 or 2, got {self.first_stride}")
        if self.in_channels < 1:
            raise ValueError(f"EncoderConfig {self.name!r}: in_channels must be >= 1, got {self.in_channels}")

    @property
    def out_channels(self) -> int:
        """``D``, the depth of each local feature."""
        return self.stages[-1][-1]

    @property
    def output_stride(self) -> int:
        return self.first_stride * 2 ** (len(self.stages) - 1)

    @property
    def num_convs(self) -> int:
        return sum(len(stage) for stage in self.stages)

    def feature_shape(self, height: int, width: int) -> tuple[int, int, int]:
        """``(D, h, w)`` of the output for an ``height`` x ``width`` input (pools floor odd sizes)."""
        h, w = _after_stride(height, self.first_stride), _after_stride(width, self.first_stride)
        for _ in self.stages[1:]:
            h, w = h // 2, w // 2
        if h < 1 or w < 1:
            raise ValueError(f"EncoderConfig {self.name!r}: input {width}x{height} is too small for stride {self.output_stride}")
        return self.out_channels, h, w


def _after_stride(size: int, stride: int) -> int:
    """Output length of a 3x3 convolution with padding 1 and ``stride``."""
    return (size + 2 - 3) // stride + 1


VGG16_CONV5 = EncoderConfig(
    name="vgg16_conv5",
    stages=((64, 64), (128, 128), (256, 256, 256), (512, 512, 512), (512, 512, 512)),
)
LIGHT_VGG = EncoderConfig(
    name="light_vgg",
    stages=((32, 32), (64, 64), (128, 128), (256, 256, 256)),
    first_stride=2,
)
_PRESETS = {config.name: config for config in (VGG16_CONV5, LIGHT_VGG)}


def encoder_preset(name: str) -> EncoderConfig:
    """The preset called ``name`` (``'vgg16_conv5'`` or ``'light_vgg'``)."""
    try:
        return _PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown encoder {name!r} (expected one of {sorted(_PRESETS)})") from None


def conv_macs(config: EncoderConfig, height: int, width: int) -> int:
    """Multiply-accumulates of all convolutions for one ``height`` x ``width`` image.

    Each 3x3 convolution costs ``9 * C_in * C_out * h_out * w_out`` (see the module docstring).
    """
    total = 0
    in_channels = config.in_channels
    h, w = height, width
    for stage_index, stage in enumerate(config.stages):
        if stage_index > 0:
            h, w = h // 2, w // 2
        for conv_index, out_channels in enumerate(stage):
            if stage_index == 0 and conv_index == 0:
                h, w = _after_stride(h, config.first_stride), _after_stride(w, config.first_stride)
            total += 9 * in_channels * out_channels * h * w
            in_channels = out_channels
    return total


class ConvEncoder(nn.Module):
    """``(B, 3, H, W)`` images in [0, 1] -> ``(B, D, H/s, W/s)`` local features (module docstring).

    Example::

        encoder = ConvEncoder(LIGHT_VGG)
        features = encoder(torch.rand(2, 3, 160, 608))   # (2, 256, 10, 38)
    """

    output_specs = (TensorSpec("features", ("B", "D", "h", "w"), "local features, conv pre-activations of the last layer"),)

    def __init__(self, config: EncoderConfig = LIGHT_VGG) -> None:
        super().__init__()
        self.config = config
        self.input_specs = (
            TensorSpec("images", ("B", config.in_channels, "H", "W"), "RGB images, floats in [0, 1]"),
        )
        layers: list[nn.Module] = []
        in_channels = config.in_channels
        for stage_index, stage in enumerate(config.stages):
            if stage_index > 0:
                layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
            for conv_index, out_channels in enumerate(stage):
                stride = config.first_stride if stage_index == 0 and conv_index == 0 else 1
                layers += [nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1), nn.ReLU(inplace=True)]
                in_channels = out_channels
        if not config.final_relu:
            layers.pop()
        self.features = nn.Sequential(*layers)
        channels = config.in_channels
        if config.normalization == "caffe":  # 255 x - mean, the mean in RGB order
            mean = torch.tensor(CAFFE_MEAN_BGR[::-1]).div(255.0).view(1, 3, 1, 1)
            std = torch.full((1, 3, 1, 1), 1.0 / 255.0)
        else:
            mean = torch.tensor(IMAGENET_MEAN if channels == 3 else (0.5,) * channels).view(1, channels, 1, 1)
            std = torch.tensor(IMAGENET_STD if channels == 3 else (0.25,) * channels).view(1, channels, 1, 1)
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)
        for module in self.features:
            if isinstance(module, nn.Conv2d):
                # He initialisation for ReLU stacks (the way VGG-style nets are usually started).
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(module.bias)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` in [0, 1] -> ``(B, D, h, w)``."""
        self.input_specs[0].check(images, f"{type(self).__name__}({self.config.name})")
        return self.features((images - self.mean) / self.std)
