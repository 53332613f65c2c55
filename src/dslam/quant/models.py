"""8-bit fixed-point versions of the pose net and of the place encoders, built on brevitas.

Each model mirrors its float original layer for layer (the same module indices, so the float
``state_dict`` loads into it key for key) with brevitas layers in place of the float ones:

* the network input, after the float model's own normalisation, is quantized to signed 8 bits
  (``input``, :class:`~dslam.quant.quantizers.FixedPointInt8Act`);
* every convolution / fully connected layer has 8-bit weights
  (:class:`~dslam.quant.quantizers.FixedPointWeight`, from ``Int8WeightPerTensorFixedPoint``) and a
  32-bit bias at the accumulator's scale (``Int32Bias``);
* every ReLU output is quantized to unsigned 8 bits (:class:`~dslam.quant.quantizers.FixedPointUint8Act`);
  max-pooling works on the integers as they are.

All scales are powers of two (``2**-f``, one per tensor), set from a
:class:`~dslam.quant.plan.FixedPointPlan`. What leaves the accelerator:

* :class:`QuantPoseNet`: the last FC layer has no output quantizer; its int32 accumulator is
  returned dequantized, the float ``(B, 6)`` pose vector ``[tx, ty, tz, rx, ry, rz]`` of
  ``cam1_from_cam2`` (the convention of :mod:`dslam.models.pose_net`), resolved to
  ``s_in * s_w`` of that layer. Pose composition stays float on the host.
* :class:`QuantEncoder`: the last convolution (pre-activation, as NetVLAD crops VGG) is
  quantized to signed 8 bits (``convS_K.output``) and returned dequantized, the ``(B, D, h, w)``
  local features the float VLAD + PCA stage of :class:`~dslam.models.PlaceRecognizer` takes.

Tensor names (the keys of a plan)
---------------------------------
Pose net: ``input``, ``conv1.weight``, ``conv1.output``, ..., ``conv6.output``, ``fc1.weight``,
``fc1.output``, ``fc2.weight``, ``fc2.output``, ``fc3.weight``.
Encoders: ``input``, then VGG's names per stage: ``conv1_1.weight``, ``conv1_1.output``, ...,
``conv5_3.weight``, ``conv5_3.output`` for VGG-16 (``conv4_3`` is the last of the light encoder).

Example::

    plan = calibrate_pose_net(float_net, pairs)          # dslam.quant.calibrate
    fixed = QuantPoseNet.from_float(float_net, plan)
    pose_vec = fixed(torch.cat([frame1, frame2], dim=1))  # (B, 6) floats
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import brevitas.nn as qnn
import torch
from brevitas.quant import Int32Bias
from torch import nn

from dslam.models.encoders import ConvEncoder, EncoderConfig
from dslam.models.pose_net import INPUT_MEAN, PoseNet, PoseNetConfig, output_scale, pose_vec_to_matrix
from dslam.models.spec import TensorSpec
from dslam.quant.plan import FixedPointPlan, TensorFixedPoint
from dslam.quant.quantizers import (
    FixedPointInt8Act,
    FixedPointUint8Act,
    FixedPointWeight,
    format_of,
    fractional_bits_of,
    set_fractional_bits,
)

__all__ = [
    "QUANT_POSE_FORMAT",
    "QuantEncoder",
    "QuantPoint",
    "QuantPoseNet",
    "apply_plan",
    "load_quant_pose_net",
    "plan_of",
    "save_quant_pose_net",
]

#: ``format`` of a file written by :func:`save_quant_pose_net`.
QUANT_POSE_FORMAT = "dslam-fixed-point-posenet-v1"


@dataclass(frozen=True)
class QuantPoint:
    """Where one quantized tensor lives, in the fixed-point model and in its float original.

    ``name``: its name in a plan. ``module`` / ``proxy``: the brevitas layer (a dotted path in the
    fixed-point model) and its quant proxy attribute (``weight_quant``, ``act_quant``,
    ``output_quant``). ``quantizer``: the quantizer class (gives the integer format).
    ``float_module`` / ``float_tap``: the module of the float model whose ``"weight"``,
    ``"output"`` or ``"input"`` is the same tensor in floating point (what calibration measures).
    ``shared``: further activation quantizers (module paths, ``act_quant``) that re-quantize the
    same tensor and so hold the same scale.
    """

    name: str
    module: str
    proxy: str
    quantizer: type
    float_module: str
    float_tap: str
    shared: tuple[str, ...] = ()

    @property
    def kind(self) -> str:
        return "weight" if self.float_tap == "weight" else "activation"


def _conv(conv: nn.Conv2d, last: bool = False, output_quant: type | None = None) -> qnn.QuantConv2d:
    """A fixed-point convolution shaped as ``conv``; the last layer of a model returns floats."""
    return qnn.QuantConv2d(
        conv.in_channels, conv.out_channels, conv.kernel_size, stride=conv.stride, padding=conv.padding,
        bias=conv.bias is not None, weight_quant=FixedPointWeight, bias_quant=Int32Bias,
        output_quant=output_quant, return_quant_tensor=not last,
    )


def _linear(linear: nn.Linear, last: bool) -> qnn.QuantLinear:
    return qnn.QuantLinear(
        linear.in_features, linear.out_features, bias=linear.bias is not None, weight_quant=FixedPointWeight,
        bias_quant=Int32Bias, return_quant_tensor=not last,
    )


def _relu(last: bool) -> qnn.QuantReLU:
    return qnn.QuantReLU(act_quant=FixedPointUint8Act, return_quant_tensor=not last)


class _FlattenRequant(nn.Module):
    """Flatten, then quantize again at the scale the map already has (``quant``, an exact copy of
    the integers). In ONNX this puts a QuantizeLinear between the Flatten and the first FC layer,
    which ONNX Runtime needs to run that layer as an integer ``QGemm`` (with the Flatten directly
    before the Gemm it stays a float Gemm on dequantized weights, slower than fp32)."""

    def __init__(self, quantizer: type) -> None:
        super().__init__()
        self.flatten = nn.Flatten()
        self.quant = qnn.QuantIdentity(act_quant=quantizer, return_quant_tensor=True)

    def forward(self, x):
        return self.quant(self.flatten(x))


class _FixedPointModel(nn.Module):
    """What both fixed-point models share: their quant points and float-weight loading."""

    quant_points: tuple[QuantPoint, ...]

    def _load_float_weights(self, float_model: nn.Module) -> None:
        """Copy the float model's weights and biases (same keys); the scales are left as they are."""
        missing, unexpected = self.load_state_dict(float_model.state_dict(), strict=False)
        not_scales = [key for key in missing if not key.endswith("scaling_impl.value")]
        if unexpected or not_scales:
            raise ValueError(
                f"{type(self).__name__}: the float model's weights do not map onto the fixed-point layers "
                f"(unexpected {unexpected}, missing {not_scales})"
            )


def _check_plan_model(model: _FixedPointModel, plan: FixedPointPlan) -> None:
    names = [point.name for point in model.quant_points]
    missing = [name for name in names if name not in plan.fractional_bits]
    extra = [name for name in plan.fractional_bits if name not in names]
    if missing or extra:
        raise ValueError(
            f"plan {plan.model!r} does not fit {type(model).__name__}: missing {missing}, unknown {extra}"
        )


def apply_plan(model: _FixedPointModel, plan: FixedPointPlan) -> None:
    """Set every scale of ``model`` to ``2**-f`` of ``plan`` (which must name exactly its tensors)."""
    _check_plan_model(model, plan)
    for point in model.quant_points:
        tensor = plan[point.name]
        expected = format_of(point.quantizer)
        if tensor.format != expected:
            raise ValueError(f"plan {plan.model!r}: {point.name} is {tensor.format}, the model quantizes it as {expected}")
        proxy = getattr(model.get_submodule(point.module), point.proxy)
        set_fractional_bits(proxy, tensor.fractional_bits, point.name)
        for module in point.shared:
            set_fractional_bits(model.get_submodule(module).act_quant, tensor.fractional_bits, point.name)


def plan_of(model: _FixedPointModel, name: str) -> FixedPointPlan:
    """The fractional bits ``model`` holds now, as a plan called ``name`` (no calibration statistics)."""
    tensors = []
    for point in model.quant_points:
        fmt = format_of(point.quantizer)
        proxy = getattr(model.get_submodule(point.module), point.proxy)
        fractional_bits = fractional_bits_of(proxy, point.name)
        for module in point.shared:
            other = fractional_bits_of(model.get_submodule(module).act_quant, module)
            if other != fractional_bits:
                raise ValueError(f"{point.name}: its re-quantizer {module} holds {other} fractional bits, "
                                 f"not {fractional_bits}")
        tensors.append(TensorFixedPoint(point.name, point.kind, fmt.bits, fmt.signed, fractional_bits,
                                        fmt.narrow_range))
    return FixedPointPlan(name, tuple(tensors))


class QuantPoseNet(_FixedPointModel):
    """Fixed-point :class:`~dslam.models.PoseNet` (module docstring): ``(B, 2C, H, W)`` image pair
    in [0, 1] -> ``(B, 6)`` float pose vector of ``cam1_from_cam2``.

    Build it with :meth:`from_float`; ``QuantPoseNet(config)`` alone has unset scales (all 1),
    a shell to load a saved ``state_dict`` into.
    """

    output_specs = PoseNet.output_specs

    def __init__(self, config: PoseNetConfig = PoseNetConfig()) -> None:
        super().__init__()
        self.config = config
        self.input_specs = (
            TensorSpec("image_pair", ("B", config.input_channels, config.height, config.width),
                       "frame 1 then frame 2 stacked on channels, floats in [0, 1]"),
        )
        with torch.random.fork_rng(devices=[]):  # the layers' throwaway initialisation leaves the caller's RNG
            self._build(config)

    def _build(self, config: PoseNetConfig) -> None:
        shape = PoseNet(config)  # float layers give the shapes; its weights are not used
        self.input_quant = qnn.QuantIdentity(act_quant=FixedPointInt8Act, return_quant_tensor=True)
        points = [QuantPoint("input", "input_quant", "act_quant", FixedPointInt8Act, "encoder.0", "input")]
        layers: list[nn.Module] = []
        for index, module in enumerate(shape.encoder):
            if isinstance(module, nn.Conv2d):
                name = f"conv{index // 2 + 1}"
                layers.append(_conv(module))
                points.append(QuantPoint(f"{name}.weight", f"encoder.{index}", "weight_quant", FixedPointWeight,
                                         f"encoder.{index}", "weight"))
            else:
                layers.append(_relu(last=False))
                points.append(QuantPoint(f"{name}.output", f"encoder.{index}", "act_quant", FixedPointUint8Act,
                                         f"encoder.{index}", "output"))
        self.encoder = nn.Sequential(*layers)
        head: list[nn.Module] = []
        linear_count = sum(isinstance(m, nn.Linear) for m in shape.head)
        fc = 0
        for index, module in enumerate(shape.head):
            if isinstance(module, nn.Flatten):
                head.append(_FlattenRequant(FixedPointUint8Act))
                points[-1] = replace(points[-1], shared=(f"head.{index}.quant",))  # conv6.output, re-quantized
            elif isinstance(module, nn.Linear):
                fc += 1
                head.append(_linear(module, last=fc == linear_count))
                points.append(QuantPoint(f"fc{fc}.weight", f"head.{index}", "weight_quant", FixedPointWeight,
                                         f"head.{index}", "weight"))
            else:
                head.append(_relu(last=False))
                points.append(QuantPoint(f"fc{fc}.output", f"head.{index}", "act_quant", FixedPointUint8Act,
                                         f"head.{index}", "output"))
        self.head = nn.Sequential(*head)
        self.quant_points = tuple(points)
        # float factors on the dequantized output, as in PoseNet (its rotation_scale)
        self.register_buffer("output_scale", output_scale(config), persistent=False)

    @classmethod
    def from_float(cls, net: PoseNet, plan: FixedPointPlan) -> "QuantPoseNet":
        """The fixed-point copy of ``net`` (its weights, copied) with the decimal points of ``plan``."""
        fixed = cls(net.config)
        fixed._load_float_weights(net)
        apply_plan(fixed, plan)
        return fixed.train(net.training)

    def forward(self, image_pair: torch.Tensor) -> torch.Tensor:
        """``(B, 2C, H, W)`` image pair in [0, 1] -> ``(B, 6)`` pose vector (floats, dequantized)."""
        self.input_specs[0].check(image_pair, type(self).__name__)
        return self.head(self.encoder(self.input_quant(image_pair - INPUT_MEAN))) * self.output_scale

    def cam1_from_cam2(self, frame1: torch.Tensor, frame2: torch.Tensor) -> torch.Tensor:
        """``(B, C, H, W)`` frames 1 and 2 -> ``(B, 4, 4)`` transform ``cam1_from_cam2``."""
        return pose_vec_to_matrix(self(torch.cat([frame1, frame2], dim=1)))

    def plan(self) -> FixedPointPlan:
        """The decimal points this net holds."""
        return plan_of(self, "posenet")


class QuantEncoder(_FixedPointModel):
    """Fixed-point :class:`~dslam.models.encoders.ConvEncoder` (module docstring): ``(B, 3, H, W)``
    images in [0, 1] -> ``(B, D, h, w)`` local features (floats, dequantized 8-bit values).

    Build it with :meth:`from_float`; ``QuantEncoder(config)`` alone has unset scales.
    """

    output_specs = ConvEncoder.output_specs

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        self.input_specs = (TensorSpec("images", ("B", config.in_channels, "H", "W"), "RGB images, floats in [0, 1]"),)
        with torch.random.fork_rng(devices=[]):  # the layers' throwaway initialisation leaves the caller's RNG
            self._build(config)

    def _build(self, config: EncoderConfig) -> None:
        shape = ConvEncoder(config)
        self.register_buffer("mean", shape.mean.clone(), persistent=False)
        self.register_buffer("std", shape.std.clone(), persistent=False)
        self.input_quant = qnn.QuantIdentity(act_quant=FixedPointInt8Act, return_quant_tensor=True)
        points = [QuantPoint("input", "input_quant", "act_quant", FixedPointInt8Act, "features.0", "input")]
        conv_names = [f"conv{s + 1}_{k + 1}" for s, stage in enumerate(config.stages) for k in range(len(stage))]
        modules = list(shape.features)
        layers: list[nn.Module] = []
        conv = -1
        for index, module in enumerate(modules):
            last = index == len(modules) - 1
            if isinstance(module, nn.Conv2d):
                conv += 1
                name = conv_names[conv]
                layers.append(_conv(module, last=last, output_quant=FixedPointInt8Act if last else None))
                points.append(QuantPoint(f"{name}.weight", f"features.{index}", "weight_quant", FixedPointWeight,
                                         f"features.{index}", "weight"))
                if last:  # the pre-activation output of the last convolution
                    points.append(QuantPoint(f"{name}.output", f"features.{index}", "output_quant",
                                             FixedPointInt8Act, f"features.{index}", "output"))
            elif isinstance(module, nn.ReLU):
                layers.append(_relu(last=last))
                points.append(QuantPoint(f"{name}.output", f"features.{index}", "act_quant", FixedPointUint8Act,
                                         f"features.{index}", "output"))
            elif isinstance(module, nn.MaxPool2d):
                layers.append(nn.MaxPool2d(kernel_size=module.kernel_size, stride=module.stride))
            else:
                raise TypeError(f"QuantEncoder: no fixed-point version of {type(module).__name__}")
        self.features = nn.Sequential(*layers)
        self.quant_points = tuple(points)

    @classmethod
    def from_float(cls, encoder: ConvEncoder, plan: FixedPointPlan) -> "QuantEncoder":
        """The fixed-point copy of ``encoder`` (its weights, copied) with the decimal points of ``plan``."""
        fixed = cls(encoder.config)
        fixed._load_float_weights(encoder)
        apply_plan(fixed, plan)
        return fixed.train(encoder.training)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` in [0, 1] -> ``(B, D, h, w)``."""
        self.input_specs[0].check(images, f"{type(self).__name__}({self.config.name})")
        return self.features(self.input_quant((images - self.mean) / self.std))

    def plan(self) -> FixedPointPlan:
        """The decimal points this encoder holds."""
        return plan_of(self, self.config.name)


def save_quant_pose_net(
    net: QuantPoseNet, path: str | Path, card: dict | None = None, plan: FixedPointPlan | None = None
) -> Path:
    """Write a fixed-point pose net (weights and scales) to ``path`` (``.pt``), its card beside it
    (``.json``: ``card`` plus the configuration and the ``fixed_point`` plan: ``plan`` with its
    calibration statistics when given, which must hold the net's fractional bits). Returns ``path``."""
    held = net.plan()
    if plan is not None and plan.fractional_bits != held.fractional_bits:
        raise ValueError("save_quant_pose_net: the plan given for the card differs from the net's fractional bits")
    path = Path(path)
    if path.suffix != ".pt":
        raise ValueError(f"{path}: a fixed-point pose net is saved as a .pt file")
    path.parent.mkdir(parents=True, exist_ok=True)
    pose_config = json.loads(json.dumps(asdict(net.config)))
    torch.save({"format": QUANT_POSE_FORMAT, "pose_net": net.state_dict(), "pose_config": pose_config}, path)
    full_card = dict(card or {}, model="fixed-point pose net (8-bit, power-of-two scales)", config=pose_config,
                     fixed_point=(plan or held).to_dict())
    path.with_suffix(".json").write_text(json.dumps(full_card, indent=2) + "\n")
    return path


def load_quant_pose_net(path: str | Path) -> QuantPoseNet:
    """A fixed-point pose net from ``path`` (eval mode): a file of :func:`save_quant_pose_net`, or
    the ``posenet.pt`` / checkpoint of a fixed-point fine-tuning run (:mod:`dslam.quant.finetune`).

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file when it is
    not a fixed-point pose net (a float one says how to quantize it).
    """
    from dslam.vo.cnn import pose_config_from_dict

    from dslam.models.files import read_model_file

    path = Path(path)
    content = read_model_file(path, "fixed-point pose net", ("pose_net", "pose_config"))
    if content["pose_net"] is None:
        raise ValueError(f"{path}: this checkpoint has no pose net (a stage-1, depth-only training run)")
    state = content["pose_net"]
    if not any(key.endswith("scaling_impl.value") for key in state):
        raise ValueError(
            f"{path}: a float pose net; make a fixed-point one with `dslam quantize vo --model {path} ...`"
        )
    try:
        net = QuantPoseNet(pose_config_from_dict(content["pose_config"]))
        net.load_state_dict(state)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{path}: fixed-point pose-net weights do not fit their configuration ({err})") from None
    try:
        apply_plan(net, net.plan())  # freezes the loaded scales, as set_fractional_bits leaves them
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return net.eval()
