"""8-bit fixed point of the depth net (finest inverse depth only): model, calibration, files, checks.

``dslam quantize depth`` (:func:`quantize_depth_model`) quantizes the depth net the direct
refinement uses (:mod:`dslam.vo.direct`) after training, with the scheme of the other nets
(:mod:`dslam.quant.models`): every tensor 8-bit with one power-of-two scale ``2**-f``, each ``f``
chosen on calibration frames by the truncation-error search (:mod:`dslam.quant.calibrate`).

The fixed-point net (:class:`QuantDepthNet`) computes only what the refinement reads, the finest
inverse depth ``(B, 1, H, W)`` (1/m), and mirrors :class:`~dslam.models.DepthNet` layer for layer:

* ``input``: the image minus 0.5, signed 8 bits;
* encoder (``enc{l}_{k}``, level ``l`` = 1..5, conv ``k`` = 1, 2): 8-bit weights, int32 bias,
  ReLU output unsigned 8 bits (``enc{l}_{k}.output``);
* decoder level ``i`` (``dec{i}``, coarsest first): the ``reduce`` and ``fuse`` convolutions, each
  with its pre-activation output signed 8 bits (``dec{i}_reduce.preact``, what ONNX Runtime needs
  to run the conv as an integer ``QLinearConv``), then ELU in float and its output re-quantized to
  signed 8 bits (``dec{i}_reduce.output``); nearest upsampling copies the integers (re-quantized at
  the same scale); the concatenation with the encoder map is re-quantized to one signed 8-bit scale
  (``dec{i}_fuse.input``, levels with a skip);
* the head (``head``, 3x3 conv to one channel, then sigmoid and the map to ``[1/max, 1/min]``):
  ``head="float"`` (default) reads the conv's int32 accumulator back dequantized (no output
  quantizer, as the pose net's last layer), so the sigmoid sees the exact sum of the 8-bit
  products; ``head="int8"`` quantizes the pre-sigmoid output to signed 8 bits (``head.output``).
  The sigmoid output itself is never 8-bit: at 2**-8 steps of the sigmoid the far depths
  (inverse depth near 1/max) would be off by tens of percent.

``weight_bits=7`` (``--reduce-range``) keeps every weight in ``[-63, 63]``: the pairs of uint8 x
int8 products that ONNX Runtime sums in int16 on x86 CPUs without VNNI (``VPMADDUBSW``) then
cannot saturate (``2 * 255 * 63 = 32130 < 32767``). :func:`int16_pair_bound` measures, for the
8-bit file, whether any pair could saturate on given inputs.

``float_layers`` keeps chosen convolutions in float (:data:`DEFAULT_FLOAT_LAYERS` for
``dslam quantize depth``: the two at full resolution, which ONNX Runtime's int8 kernels ran
slower than its float ones); their ReLU / ELU outputs stay 8-bit.

Files (``out_dir``): ``depthnet.int8.onnx`` + ``depthnet.int8.json`` (card) and
``depthnet.fp32.onnx`` + ``.json`` (the float net it came from, for timing and comparison); both
take ``images`` (B, 3, H, W) in [0, 1] and give ``inv_depth`` (B, 1, H, W). With validation
sequences the card holds the int8 against fp32 depth differences (:func:`depth_accuracy`) and
both nets' ``abs_rel`` against the simulator's true depth; the card always holds the one-thread
timing of both files side by side (:func:`time_depth_files`) and the machine.
"""
from __future__ import annotations

import os
import platform
import statistics
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import brevitas.nn as qnn
import numpy as np
import torch
import torch.nn.functional as F
from brevitas.quant import Int32Bias
from torch import nn

from dslam.models.depth_net import INPUT_MEAN, DepthNet, DepthNetConfig
from dslam.models.spec import TensorSpec
from dslam.quant.calibrate import calibrate, calibration_batches
from dslam.quant.models import QuantPoint, apply_plan
from dslam.quant.plan import FixedPointPlan
from dslam.quant.quantizers import FixedPointInt8Act, FixedPointUint8Act, FixedPointWeight

__all__ = [
    "conv_names",
    "DEFAULT_FLOAT_LAYERS",
    "DEPTH_HEADS",
    "DEPTH_STEM",
    "DepthFinest",
    "DepthQuantizeResult",
    "FixedPointWeight7",
    "QuantDepthNet",
    "calibrate_depth_net",
    "depth_accuracy",
    "export_depth_int8",
    "int16_pair_bound",
    "machine_info",
    "quantize_depth_model",
    "time_depth_files",
]

#: File stem: ``depthnet.int8.onnx``, ``depthnet.fp32.onnx``.
DEPTH_STEM = "depthnet"
#: Precision of the head's pre-sigmoid output (module docstring).
DEPTH_HEADS = ("float", "int8")
#: Convolutions ``dslam quantize depth`` keeps in float by default: the two at full resolution
#: (3 -> 16 channels 7x7, 8 -> 8 channels), which ONNX Runtime's int8 kernels ran slower than its
#: float ones (1.6 / 3.4 ms against 0.8 / 1.8 ms at 416x128, one thread).
DEFAULT_FLOAT_LAYERS = ("enc1_1", "dec5_fuse")
INPUT_NAME, OUTPUT_NAME = "images", "inv_depth"


class FixedPointWeight7(FixedPointWeight):
    """7-bit narrow-range signed weights ``[-63, 63]`` (``reduce_range``), scale ``2**-f``."""

    bit_width = 7


def _specs(config: DepthNetConfig) -> tuple[tuple[TensorSpec, ...], tuple[TensorSpec, ...]]:
    inputs = (TensorSpec(INPUT_NAME, ("B", config.in_channels, config.height, config.width),
                         "one image per sample, floats in [0, 1]"),)
    outputs = (TensorSpec(OUTPUT_NAME, ("B", 1, config.height, config.width), "finest inverse depth, 1/m"),)
    return inputs, outputs


class DepthFinest(nn.Module):
    """A float :class:`~dslam.models.DepthNet` giving only its finest inverse depth ``(B, 1, H, W)``
    (what ``dslam.vo.direct.depth_inference`` exports): the float side of the quantization."""

    def __init__(self, net: DepthNet) -> None:
        super().__init__()
        self.net = net
        self.config = net.config
        self.input_specs, self.output_specs = _specs(net.config)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images).inv_depths[0]


def _value(x) -> torch.Tensor:
    """The float value of a brevitas QuantTensor (dequantized), or ``x`` itself."""
    return x.value if hasattr(x, "value") else x


class _EluRequant(nn.Module):
    """ELU on the dequantized map, its output quantized to signed 8 bits."""

    def __init__(self) -> None:
        super().__init__()
        self.quant = qnn.QuantIdentity(act_quant=FixedPointInt8Act, return_quant_tensor=True)

    def forward(self, x):
        return self.quant(F.elu(_value(x)))


class _FloatConv(nn.Conv2d):
    """A convolution kept in floating point (``float_layers``): float weights on the dequantized input."""

    def forward(self, x):
        return super().forward(_value(x))


def conv_names(config: DepthNetConfig) -> tuple[str, ...]:
    """The depth net's convolutions as :class:`QuantDepthNet` names them (``float_layers`` takes these)."""
    encoder = tuple(f"enc{l + 1}_{k}" for l in range(len(config.encoder_channels)) for k in (1, 2))
    decoder = tuple(f"dec{i + 1}_{part}" for i in range(len(config.decoder_channels)) for part in ("reduce", "fuse"))
    return encoder + decoder + ("head",)


class QuantDepthNet(nn.Module):
    """Fixed-point depth net (module docstring): ``(B, 3, H, W)`` images in [0, 1] -> ``(B, 1, H, W)``
    finest inverse depth (floats). Build it with :meth:`from_float`; ``QuantDepthNet(config)``
    alone has unset scales.

    ``head``: :data:`DEPTH_HEADS`; ``weight_bits``: 8, or 7 for reduce-range weights;
    ``float_layers``: convolutions (:func:`conv_names`) kept in floating point (float weights, float
    pre-activation output; their ReLU / ELU outputs are still quantized for the next layer).
    """

    def __init__(self, config: DepthNetConfig = DepthNetConfig(), head: str = "float", weight_bits: int = 8,
                 float_layers: Sequence[str] = ()) -> None:
        super().__init__()
        if head not in DEPTH_HEADS:
            raise ValueError(f"QuantDepthNet: head must be one of {DEPTH_HEADS}, got {head!r}")
        if weight_bits not in (7, 8):
            raise ValueError(f"QuantDepthNet: weight_bits must be 7 or 8, got {weight_bits}")
        unknown = [name for name in float_layers if name not in conv_names(config)]
        if unknown:
            raise ValueError(f"QuantDepthNet: unknown float layers {unknown} "
                             f"(the convolutions are {list(conv_names(config))})")
        self.config, self.head, self.weight_bits = config, head, weight_bits
        self.float_layers = tuple(name for name in conv_names(config) if name in float_layers)
        self.input_specs, self.output_specs = _specs(config)
        with torch.random.fork_rng(devices=[]):  # the layers' throwaway initialisation leaves the caller's RNG
            self._build(config)

    def _build(self, config: DepthNetConfig) -> None:
        weight = FixedPointWeight if self.weight_bits == 8 else FixedPointWeight7
        shape = DepthNet(config)  # float layers give the shapes; its weights are not used
        points: list[QuantPoint] = []

        def conv(name: str, path: str, module: nn.Conv2d, output_quant=None, last: bool = False) -> nn.Module:
            """The fixed-point (or float) copy of ``module`` and its quant points."""
            if name in self.float_layers:
                return _FloatConv(module.in_channels, module.out_channels, module.kernel_size, stride=module.stride,
                                  padding=module.padding)
            points.append(QuantPoint(f"{name}.weight", path, "weight_quant", weight, f"net.{path}", "weight"))
            if output_quant is not None:
                points.append(QuantPoint(f"{name}.{'output' if last else 'preact'}", path, "output_quant",
                                         output_quant, f"net.{path}", "output"))
            return qnn.QuantConv2d(
                module.in_channels, module.out_channels, module.kernel_size, stride=module.stride,
                padding=module.padding, bias=True, weight_quant=weight, bias_quant=Int32Bias,
                output_quant=output_quant, return_quant_tensor=not last,
            )

        if "enc1_1" in self.float_layers:
            self.input_quant = nn.Identity()
        else:
            self.input_quant = qnn.QuantIdentity(act_quant=FixedPointInt8Act, return_quant_tensor=True)
            points.append(QuantPoint("input", "input_quant", "act_quant", FixedPointInt8Act,
                                     "net.encoder.levels.0.0", "input"))
        levels = []
        for l, float_level in enumerate(shape.encoder.levels):
            layers = []
            for k, index in enumerate((0, 2)):
                name, path = f"enc{l + 1}_{k + 1}", f"encoder.levels.{l}.{index}"
                layers.append(conv(name, path, float_level[index]))
                layers.append(qnn.QuantReLU(act_quant=FixedPointUint8Act, return_quant_tensor=True))
                points.append(QuantPoint(f"{name}.output", f"encoder.levels.{l}.{index + 1}", "act_quant",
                                         FixedPointUint8Act, f"net.encoder.levels.{l}.{index + 1}", "output"))
            levels.append(nn.Sequential(*layers))
        self.encoder = nn.Module()
        self.encoder.levels = nn.ModuleList(levels)

        num_levels = len(config.encoder_channels)
        self.reduce, self.fuse = nn.ModuleList(), nn.ModuleList()
        self.fuse_input, self.up = nn.ModuleDict(), nn.ModuleDict()
        for i in range(len(config.decoder_channels)):
            skip = num_levels - 2 - i >= 0
            for part, float_part, modules in (("reduce", shape.reduce[i], self.reduce),
                                              ("fuse", shape.fuse[i], self.fuse)):
                name, path = f"dec{i + 1}_{part}", f"{part}.{i}"
                if part == "fuse" and skip:  # the concatenation with the encoder map, re-quantized
                    self.fuse_input[str(i)] = qnn.QuantIdentity(act_quant=FixedPointInt8Act, return_quant_tensor=True)
                    points.append(QuantPoint(f"{name}.input", f"fuse_input.{i}", "act_quant", FixedPointInt8Act,
                                             f"net.{path}.0", "input"))
                modules.append(nn.Sequential(conv(name, f"{path}.0", float_part[0], output_quant=FixedPointInt8Act),
                                             _EluRequant()))
                # the upsampled map re-quantized at the same scale (the same integers): ONNX Runtime then
                # upsamples and concatenates in int8 (QLinearConcat) and feeds an int8 conv
                requant_up = part == "reduce" and (skip or f"dec{i + 1}_fuse" not in self.float_layers)
                if requant_up:
                    self.up[str(i)] = qnn.QuantIdentity(act_quant=FixedPointInt8Act, return_quant_tensor=True)
                points.append(QuantPoint(f"{name}.output", f"{path}.1.quant", "act_quant", FixedPointInt8Act,
                                         f"net.{path}.1", "output", (f"up.{i}",) if requant_up else ()))
        head_quant = FixedPointInt8Act if self.head == "int8" else None
        self.heads = nn.ModuleList([nn.Sequential(conv("head", "heads.0.0", shape.heads[0][0], head_quant, last=True))])
        self.quant_points = tuple(points)

    @classmethod
    def from_float(cls, net: DepthNet, plan: FixedPointPlan, head: str = "float", weight_bits: int = 8,
                   float_layers: Sequence[str] = ()) -> "QuantDepthNet":
        """The fixed-point copy of ``net`` (its weights, copied; the coarser heads dropped) with the
        decimal points of ``plan``."""
        fixed = cls(net.config, head, weight_bits, float_layers)
        state = {key: value for key, value in net.state_dict().items()
                 if not key.startswith("heads.") or key.startswith("heads.0.")}
        missing, unexpected = fixed.load_state_dict(state, strict=False)
        not_scales = [key for key in missing if not key.endswith("scaling_impl.value")]
        if unexpected or not_scales:
            raise ValueError(f"QuantDepthNet: the float weights do not map onto the fixed-point layers "
                             f"(unexpected {unexpected}, missing {not_scales})")
        apply_plan(fixed, plan)
        return fixed.train(net.training)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` in [0, 1] -> ``(B, 1, H, W)`` inverse depth (1/m)."""
        self.input_specs[0].check(images, type(self).__name__)
        x = self.input_quant(images - INPUT_MEAN)
        features = []
        for level in self.encoder.levels:
            x = level(x)
            features.append(x)
        num_levels = len(features)
        for i, (reduce, fuse) in enumerate(zip(self.reduce, self.fuse)):
            x = F.interpolate(_value(reduce(x)), scale_factor=2.0, mode="nearest")
            if str(i) in self.up:  # the same integers again: ONNX Runtime keeps the map in int8
                x = self.up[str(i)](x)
            skip = num_levels - 2 - i
            if skip >= 0:
                x = self.fuse_input[str(i)](torch.cat([_value(x), _value(features[skip])], dim=1))
            x = fuse(x)
        low, high = self.config.inv_depth_range
        return low + (high - low) * torch.sigmoid(_value(self.heads[0](x)))


def calibrate_depth_net(net: DepthNet, batches: Iterable[torch.Tensor], head: str = "float",
                        weight_bits: int = 8, float_layers: Sequence[str] = ()) -> FixedPointPlan:
    """The plan of :class:`QuantDepthNet` for ``net``; ``batches`` of ``(b, 3, H, W)`` images in [0, 1]."""
    points = QuantDepthNet(net.config, head, weight_bits, float_layers).quant_points
    return calibrate(DepthFinest(net), points, batches, DEPTH_STEM)


# ---------------------------------------------------------------------------------------------
# AVX2 (no VNNI) safety: int16 sums of pairs of uint8 x int8 products


@torch.no_grad()
def int16_pair_bound(fixed: QuantDepthNet, inputs: torch.Tensor, chunk: int = 4096) -> list[dict]:
    """Whether x86 kernels without VNNI could saturate: for every int8 convolution of ``fixed`` on ``inputs``.

    Those kernels (``VPMADDUBSW``) multiply uint8 activations by int8 weights and add the products
    in pairs into int16, saturating at 32767. Per convolution (``layer``, its :func:`conv_names` name):

    * ``bound``: the largest sum of two same-signed integer products ``a_i * w_i + a_j * w_j`` of one
      output; whatever the kernel's pairing, no pair exceeds it (``bound <= 32767``: no saturation
      on these inputs on any x86 CPU);
    * ``adjacent_pairs_over_int16``: the fraction of outputs with at least one saturating pair when
      the pairs are neighbours along the reduction in ``(kh, kw, channel)`` order (an NHWC im2col, as
      ONNX Runtime's layout transformation gives: an assumption about the kernel, not measured).

    Activations are taken as the uint8 ONNX Runtime runs: ReLU outputs as they are, signed maps
    shifted by 128 (it converts int8 activations to uint8 with zero point 128; the ``bound`` takes
    the unshifted values too). The head with a float output is left out (a float convolution there).
    """
    names = {point.module: point.name.removesuffix(".weight") for point in fixed.quant_points if point.kind == "weight"}
    # the head with a float output runs as a float convolution in ONNX Runtime: not an integer kernel
    convs = [(name, module) for name, module in fixed.named_modules() if isinstance(module, qnn.QuantConv2d)
             and not (name == "heads.0.0" and fixed.head == "float")]
    seen: dict[str, torch.Tensor] = {}
    handles = [module.register_forward_pre_hook(
        lambda m, args, name=name: seen.__setitem__(name, args[0])) for name, module in convs]
    was_training = fixed.training
    fixed.eval()
    reports = {name: {"layer": names.get(name, name), "signed_input": False, "bound": 0.0, "outputs": 0,
                      "saturating_outputs": 0} for name, _ in convs}
    try:
        for index in range(len(inputs)):
            seen.clear()
            fixed(inputs[index : index + 1])
            for name, module in convs:
                report, quant = reports[name], seen[name]
                q_in = torch.round(quant.value / quant.scale)
                signed = bool(getattr(quant, "signed", False)) or bool(q_in.min() < 0)
                w = module.quant_weight()
                kh, kw = module.kernel_size
                # weights and columns in (kh, kw, channel) order along the reduction
                q_w = torch.round(w.value / w.scale).permute(0, 2, 3, 1).reshape(module.out_channels, -1)
                columns = F.unfold(q_in, module.kernel_size, padding=module.padding, stride=module.stride)[0]
                columns = columns.reshape(module.in_channels, kh * kw, -1).transpose(0, 1).reshape(q_w.shape[1], -1)
                shifted = columns + 128.0 if signed else columns  # padding holds the zero point, 128, too
                if q_w.shape[1] % 2:
                    q_w = F.pad(q_w, (0, 1))
                    columns, shifted = F.pad(columns, (0, 0, 0, 1)), F.pad(shifted, (0, 0, 0, 1))
                step = max(1, min(chunk, 2**23 // q_w.numel()))
                for a in ([columns, shifted] if signed else [columns]):
                    for start in range(0, a.shape[1], step):
                        products = q_w[:, :, None] * a[None, :, start : start + step]  # (Cout, K, L)
                        for sign in (1.0, -1.0):
                            top = torch.topk((sign * products).clamp(min=0), 2, dim=1).values.sum(dim=1)
                            report["bound"] = max(report["bound"], float(top.max()))
                        if a is shifted:
                            pairs = products.reshape(products.shape[0], -1, 2, products.shape[2]).sum(dim=2)
                            over = ((pairs > 32767) | (pairs < -32768)).any(dim=1)
                            report["outputs"] += over.numel()
                            report["saturating_outputs"] += int(over.sum())
                report["signed_input"] |= signed
    finally:
        for handle in handles:
            handle.remove()
        fixed.train(was_training)
    out = []
    for report in reports.values():
        out.append({"layer": report["layer"], "signed_input": report["signed_input"], "bound": int(report["bound"]),
                    "saturates": report["bound"] > 32767,
                    "adjacent_pairs_over_int16": report["saturating_outputs"] / max(report["outputs"], 1)})
    return out


# ---------------------------------------------------------------------------------------------
# Accuracy and timing of the files


def _session(path: Path, threads: int = 1):
    from dslam.onnx_session import make_session

    return make_session(path, threads=threads)


def depth_accuracy(int8_path: str | Path, fp32_path: str | Path, sequences: Sequence[str | Path], frames: int,
                   camera: str = "auto") -> dict:
    """int8 against fp32 depth on ``frames`` frames spread over ``sequences`` (at the files' size).

    ``relative_difference``: median, p90 and mean of ``|d_int8 - d_fp32| / d_fp32`` over every
    pixel; with true depth (the simulator's ``depth/``) also ``abs_rel`` of both against it
    (``mean |d - d*| / d*`` over pixels with ``0 < d* <= 80 m``, as the training's validation).
    """
    from dslam.data.kitti import KittiSequence
    from dslam.quant.calibrate import spread_frames
    from dslam.train.trainer import VALIDATION_MAX_DEPTH_M

    int8, fp32 = _session(Path(int8_path)), _session(Path(fp32_path))
    _, _, height, width = int8.get_inputs()[0].shape
    opened = []
    for folder in sequences:
        with_depth = Path(folder, "depth").is_dir()
        opened.append((KittiSequence.open(folder, camera=camera, size=(width, height), load_right=False,
                                          load_depth=with_depth), with_depth))
    chosen = spread_frames([len(s) for s, _ in opened], frames)
    relative, rel_fp32, rel_int8 = [], [], []
    for sequence, index in chosen:
        frame = opened[sequence][0].frame(index)
        batch = np.ascontiguousarray(frame.left.transpose(2, 0, 1)[None], dtype=np.float32) / np.float32(255.0)
        depth_fp32 = 1.0 / fp32.run(None, {INPUT_NAME: batch})[0][0, 0].astype(np.float64)
        depth_int8 = 1.0 / int8.run(None, {INPUT_NAME: batch})[0][0, 0].astype(np.float64)
        relative.append((np.abs(depth_int8 - depth_fp32) / depth_fp32).ravel())
        if opened[sequence][1]:
            truth = frame.depth_m.astype(np.float64)
            valid = (truth > 0) & (truth <= VALIDATION_MAX_DEPTH_M)
            rel_fp32.append(np.abs(depth_fp32[valid] - truth[valid]) / truth[valid])
            rel_int8.append(np.abs(depth_int8[valid] - truth[valid]) / truth[valid])
    relative = np.concatenate(relative)
    report = {
        "data": [str(s) for s in sequences], "frames": len(chosen),
        "relative_difference": {"definition": "|d_int8 - d_fp32| / d_fp32 over all pixels",
                                "median": float(np.median(relative)), "p90": float(np.percentile(relative, 90)),
                                "mean": float(relative.mean()), "max": float(relative.max())},
    }
    if rel_fp32:
        report["abs_rel_vs_truth"] = {
            "definition": f"mean |d - d*| / d* over pixels with 0 < d* <= {VALIDATION_MAX_DEPTH_M:g} m",
            "frames": len(rel_fp32), "fp32": float(np.concatenate(rel_fp32).mean()),
            "int8": float(np.concatenate(rel_int8).mean()),
        }
    return report


class _Runner:
    def __init__(self, session) -> None:
        self.session = session

    def run(self, batch: np.ndarray):
        return self.session.run(None, {INPUT_NAME: batch})


def time_depth_files(int8_path: str | Path, fp32_path: str | Path, runs: int = 30, warmup: int = 5,
                     threads: int = 1, seed: int = 0) -> dict:
    """One-thread ONNX Runtime latency of both files on the same random image, side by side
    (fp32 and int8 alternating, the order swapped every round; :func:`dslam.quant.bench.time_side_by_side`):
    medians and fastest of ``runs`` after ``warmup``, wall and (one thread) calling-thread CPU time, ms."""
    from dslam.quant.bench import time_side_by_side

    runners = {"fp32": _Runner(_session(Path(fp32_path), threads)), "int8": _Runner(_session(Path(int8_path), threads))}
    _, channels, height, width = runners["int8"].session.get_inputs()[0].shape
    batch = (np.random.default_rng(seed).integers(0, 256, size=(1, channels, height, width)) / 255.0).astype(np.float32)
    load_before = os.getloadavg()[0]
    wall, cpu = time_side_by_side(runners, batch, runs, warmup)
    report = {"threads": threads, "runs": runs, "warmup": warmup, "input_size": [width, height], "batch": 1,
              "statistic": "median of runs, fp32 and int8 interleaved in one process",
              "load_average_1m_before": load_before, "load_average_1m_after": os.getloadavg()[0]}
    for name in ("fp32", "int8"):
        report[f"{name}_ms"] = statistics.median(wall[name])
        report[f"{name}_min_ms"] = min(wall[name])
        if threads == 1:
            report[f"{name}_cpu_ms"] = statistics.median(cpu[name])
    report["ratio_fp32_over_int8"] = report["fp32_ms"] / report["int8_ms"]
    return report


def machine_info() -> dict:
    """CPU model name, VNNI / AVX2 flags, cores, platform and ONNX Runtime version."""
    import onnxruntime as ort

    model, flags = None, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model is None:
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    return {"cpu_model": model or platform.processor() or None, "avx2": "avx2" in flags,
            "avx512_vnni": "avx512_vnni" in flags, "avx_vnni": "avx_vnni" in flags, "cpu_count": os.cpu_count(),
            "platform": platform.platform(), "onnxruntime": ort.__version__}


# ---------------------------------------------------------------------------------------------
# dslam quantize depth


@dataclass(frozen=True)
class DepthQuantizeResult:
    """What :func:`quantize_depth_model` wrote and measured (``accuracy`` ``None`` without validation data)."""

    plan: FixedPointPlan
    int8_onnx: Path
    fp32_onnx: Path
    int8_card: Path
    onnx_check: dict
    accuracy: dict | None
    timing: dict | None
    avx2: dict


def export_depth_int8(fixed: QuantDepthNet, example: torch.Tensor, path: str | Path) -> Path:
    """:func:`~dslam.quant.export.export_int8_onnx`, then the float layers' weights (``float_layers``)
    taken out of the graph's inputs, where the exporter lists them: as inputs ONNX Runtime cannot
    treat them as constants and does not pre-pack them for its fast float convolutions."""
    import onnx

    from dslam.quant.export import export_int8_onnx

    path = export_int8_onnx(fixed, example, path)
    model = onnx.load(str(path))
    constants = {tensor.name for tensor in model.graph.initializer}
    inputs = [value for value in model.graph.input if value.name not in constants]
    if len(inputs) != len(model.graph.input):
        del model.graph.input[:]
        model.graph.input.extend(inputs)
        onnx.save(model, str(path))
    return path


@torch.no_grad()
def _onnx_check(path: Path, model: nn.Module, inputs: torch.Tensor) -> dict:
    """ONNX Runtime against torch on ``inputs``: absolute and relative inverse-depth differences."""
    session = _session(path)
    ort_out = session.run(None, {INPUT_NAME: inputs.numpy().astype(np.float32)})[0].astype(np.float64)
    torch_out = model.eval()(inputs).numpy().astype(np.float64)
    diff = np.abs(ort_out - torch_out)
    relative = diff / np.abs(torch_out)
    return {"inputs": len(inputs), "max_abs_diff": float(diff.max()), "mean_abs_diff": float(diff.mean()),
            "max_rel_diff": float(relative.max()), "median_rel_diff": float(np.median(relative))}


def quantize_depth_model(
    model_path: str | Path | None,
    data: Sequence[str | Path],
    out_dir: str | Path,
    frames: int = 200,
    size: tuple[int, int] = (416, 128),
    head: str = "float",
    weight_bits: int = 8,
    float_layers: Sequence[str] = DEFAULT_FLOAT_LAYERS,
    validation: Sequence[str | Path] = (),
    validation_frames: int = 50,
    timing_runs: int = 30,
    batch: int = 8,
    camera: str = "auto",
    check_frames: int = 4,
    avx2_frames: int = 2,
    command: Sequence[str] | None = None,
) -> DepthQuantizeResult:
    """Post-training fixed point of a depth net (``dslam quantize depth``; module docstring).

    ``model_path``: a depth-net file (:func:`dslam.vo.direct.load_depth_net`; ``None``: the shipped
    one), run at ``size`` ``(width, height)``. ``frames`` calibration frames are spread over
    ``data``; ``validation`` sequences (another world and route) give the card's ``accuracy``,
    ``timing_runs`` (0: none) its ``timing``.
    """
    from dslam.quant.export import export_fp32_onnx
    from dslam.quant.ptq import _sha256, _write_card
    from dslam.runtime.models import card_path, onnx_file_name, weights_fingerprint
    from dslam.train.runs import git_state
    from dslam.vo.direct import SHIPPED_DEPTH_WEIGHTS, load_depth_net

    if frames < 1 or validation_frames < 1 or timing_runs < 0:
        raise ValueError(f"frames and validation frames must be >= 1 and timing runs >= 0, got {frames}, "
                         f"{validation_frames}, {timing_runs}")
    source = SHIPPED_DEPTH_WEIGHTS if model_path is None else Path(model_path)
    net = load_depth_net(source, size=size)
    finest = DepthFinest(net).eval()
    kept: list[torch.Tensor] = []
    used = 0

    def stream():
        nonlocal used
        for images in calibration_batches(data, frames, size, batch=batch, camera=camera):
            if sum(len(k) for k in kept) < check_frames:
                kept.append(images[: check_frames - sum(len(k) for k in kept)])
            used += len(images)
            yield images

    QuantDepthNet(net.config, head, weight_bits, float_layers)  # checks the options before calibrating
    plan = calibrate_depth_net(net, stream(), head, weight_bits, float_layers)
    fixed = QuantDepthNet.from_float(net, plan, head, weight_bits, float_layers).eval()
    check_inputs = torch.cat(kept)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    int8_path = export_depth_int8(fixed, check_inputs[:1], out_dir / onnx_file_name(DEPTH_STEM, "int8"))
    fp32_path = export_fp32_onnx(finest, check_inputs[:1], out_dir / onnx_file_name(DEPTH_STEM, "fp32"))
    int8_check, fp32_check = _onnx_check(int8_path, fixed, check_inputs), _onnx_check(fp32_path, finest, check_inputs)
    avx2_inputs = check_inputs[:avx2_frames]
    bounds = int16_pair_bound(fixed, avx2_inputs)
    worst = max(bounds, key=lambda b: b["bound"])
    adjacent = {b["layer"]: round(b["adjacent_pairs_over_int16"], 6) for b in bounds if b["adjacent_pairs_over_int16"]}
    avx2 = {
        "weight_bits": weight_bits,
        "method": ("computed from the integers, not run on such a CPU (dslam.quant.depth.int16_pair_bound): per int8 "
                   "conv, the largest sum of two same-signed products a_i*w_i + a_j*w_j of one output (no pairing "
                   "of VPMADDUBSW exceeds it), and the fraction of outputs with a pair over int16 when pairs are "
                   "neighbours in (kh, kw, channel) order; activations as ONNX Runtime's uint8 (signed maps + 128)"),
        "inputs": f"{len(avx2_inputs)} calibration frames",
        "max_bound": worst["bound"], "worst_layer": worst["layer"],
        "layers_over_32767": [b["layer"] for b in bounds if b["saturates"]],
        "adjacent_pairs_over_int16": adjacent,
        "safe_by_construction": weight_bits == 7,
        "measured_on_avx2_cpu": False,
    }
    avx2["verdict"] = (
        "safe on AVX2-only CPUs by construction (7-bit weights: 2*255*63 < 32767)" if weight_bits == 7 else
        "no pair can saturate on the inputs measured" if not avx2["layers_over_32767"] else
        "not safe on AVX2-only CPUs without VNNI: int16 pair sums would saturate (computed, not measured on such "
        "a CPU); quantize with --reduce-range for them" if adjacent else
        "pair sums could exceed int16 for some pairings, not for neighbours in (kh, kw, channel) order (computed, "
        "not measured on such a CPU); --reduce-range is safe by construction")
    accuracy = depth_accuracy(int8_path, fp32_path, validation, validation_frames, camera) if validation else None
    timing = time_depth_files(int8_path, fp32_path, runs=timing_runs) if timing_runs else None
    card = {
        "command": " ".join(command if command is not None else sys.argv),
        "model": ("depth net, finest inverse depth only, post-training fixed point (8-bit, power-of-two scales); "
                  f"head pre-sigmoid output: {'int32 accumulator, dequantized' if head == 'float' else 'int8'}"),
        "source": str(source),
        "size": [int(size[0]), int(size[1])],
        "options": {"head": head, "weight_bits": weight_bits, "float_layers": list(fixed.float_layers)},
        "calibration": {"data": [str(d) for d in data], "frames_asked": frames, "frames_used": used,
                        "inputs": "left images"},
        "float_weights_sha256": weights_fingerprint(net),
        "input": {"name": INPUT_NAME, "shape": ["B", 3, int(size[1]), int(size[0])]},
        "output": OUTPUT_NAME,
        **git_state(),
        "machine": machine_info(),
    }
    _write_card(card_path(fp32_path), dict(card, precision="fp32", onnx_check=fp32_check,
                                           onnx_sha256=_sha256(fp32_path)))
    int8_card = _write_card(card_path(int8_path), dict(
        card, precision="int8", accuracy=accuracy, timing=timing, avx2_without_vnni=avx2,
        fixed_point=plan.to_dict(), onnx_check=int8_check, onnx_sha256=_sha256(int8_path)))
    return DepthQuantizeResult(plan, int8_path, fp32_path, int8_card, int8_check, accuracy, timing, avx2)
