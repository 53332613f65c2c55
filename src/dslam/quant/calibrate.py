"""Post-training calibration: each tensor's decimal point from the float model and a few hundred frames.

For every quantized tensor of a fixed-point model (:class:`~dslam.quant.models.QuantPoint`) the
fractional length ``f`` is the one that minimises its truncation error
``sum |x - Q_f(x)|`` (:mod:`dslam.quant.fixed_point`, after Qiu et al., FPGA 2016):

* weights: over the float layer's weights, once;
* activations (the network input after normalisation, every ReLU output, the encoder's last
  pre-activation map): over that feature map of the *float* model for every calibration input,
  accumulated batch by batch through forward hooks, so one pass of the float model over the
  calibration frames gives every layer's choice. (Qiu et al. compare the fixed-point model's
  intermediate data with the float model's, layer after layer; measuring each map on the float
  model is the one-pass form of it: each layer's choice sees float inputs instead of the
  already-quantized ones, which costs one float pass instead of one pass per layer.)

Calibration frames are spread evenly over the given sequences (:func:`spread_frames`); the pose
net calibrates on consecutive pairs ``(t, t+1)``, as it runs in VO.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dslam.models.encoders import ConvEncoder
from dslam.models.pose_net import PoseNet
from dslam.quant.fixed_point import TruncationErrorSearch, truncation_error, best_fractional_bits
from dslam.quant.models import QuantEncoder, QuantPoint, QuantPoseNet
from dslam.quant.plan import FixedPointPlan, TensorFixedPoint
from dslam.quant.quantizers import format_of

__all__ = [
    "calibrate",
    "calibrate_encoder",
    "calibrate_pose_net",
    "calibration_batches",
    "spread_frames",
]


def spread_frames(lengths: Sequence[int], count: int, pairs: bool = False) -> list[tuple[int, int]]:
    """``count`` frames spread evenly over sequences of ``lengths`` frames, as ``(sequence, frame)``.

    Each sequence gets a share proportional to its usable frames (``length - 1`` with ``pairs``,
    whose frame ``t`` stands for the pair ``(t, t+1)``), at evenly spaced indices from its first to
    its last usable frame. Fewer frames come back when the sequences hold fewer.
    """
    if count < 1:
        raise ValueError(f"spread_frames: count must be >= 1, got {count}")
    usable = np.array([max(length - int(pairs), 0) for length in lengths], dtype=float)
    if usable.sum() == 0:
        raise ValueError(f"spread_frames: the sequences hold no {'frame pairs' if pairs else 'frames'}")
    shares = np.floor(usable / usable.sum() * count).astype(int)
    for index in np.argsort(-(usable / usable.sum() * count - shares))[: count - shares.sum()]:
        shares[index] += 1  # largest remainders first, so the shares add up to count
    chosen = []
    for sequence, (share, frames) in enumerate(zip(shares, usable.astype(int))):
        share = min(share, frames)
        if share:
            indices = np.unique(np.linspace(0, frames - 1, share).round().astype(int))
            chosen += [(sequence, int(i)) for i in indices]
    return chosen


def calibration_batches(
    sequence_dirs: Sequence[str | Path],
    count: int,
    size: tuple[int, int],
    pairs: bool = False,
    batch: int = 8,
    camera: str = "auto",
) -> Iterator[torch.Tensor]:
    """Calibration inputs from KITTI-layout sequences: left images resized to ``size`` (W, H).

    Yields ``(b, 3, H, W)`` floats in [0, 1], or with ``pairs`` ``(b, 6, H, W)`` consecutive
    pairs ``(t, t+1)`` stacked on channels (the pose net's input); ``count`` frames (pairs) in all,
    spread by :func:`spread_frames`, ``batch`` at a time.
    """
    from dslam.data.kitti import KittiSequence
    from dslam.models.inputs import image_to_tensor

    if batch < 1:
        raise ValueError(f"calibration_batches: batch must be >= 1, got {batch}")
    if not sequence_dirs:
        raise ValueError("calibration_batches: no calibration sequences given")
    sequences = [KittiSequence.open(path, camera=camera, size=size, load_right=False) for path in sequence_dirs]
    chosen = spread_frames([len(s) for s in sequences], count, pairs)
    for start in range(0, len(chosen), batch):
        inputs = []
        for sequence, frame in chosen[start : start + batch]:
            image = image_to_tensor(sequences[sequence].frame(frame).left)
            if pairs:
                image = torch.cat([image, image_to_tensor(sequences[sequence].frame(frame + 1).left)])
            inputs.append(image)
        yield torch.stack(inputs)


@torch.no_grad()
def calibrate(
    float_model: nn.Module, points: Sequence[QuantPoint], batches: Iterable[torch.Tensor], name: str
) -> FixedPointPlan:
    """The plan of ``points`` for ``float_model``, activations measured over ``batches`` (module docstring).

    ``batches`` are inputs of ``float_model`` (any iterable, read once). The model is run in eval
    mode and left in the mode it had.
    """
    searches: dict[str, TruncationErrorSearch] = {}
    handles = []

    def tap(search: TruncationErrorSearch, which: str):
        if which == "input":
            return lambda module, args: search.update(args[0])
        return lambda module, args, output: search.update(output)

    try:
        for point in points:
            if point.kind != "activation":
                continue
            search = searches[point.name] = TruncationErrorSearch(format_of(point.quantizer), point.name)
            module = float_model.get_submodule(point.float_module)
            if point.float_tap == "input":
                handles.append(module.register_forward_pre_hook(tap(search, "input")))
            else:
                handles.append(module.register_forward_hook(tap(search, "output")))
        was_training = float_model.training
        float_model.eval()
        seen = 0
        try:
            for inputs in batches:
                float_model(inputs)
                seen += len(inputs)
        finally:
            float_model.train(was_training)
    finally:
        for handle in handles:
            handle.remove()
    if seen == 0 and searches:
        raise ValueError(f"calibrate {name}: no calibration inputs")

    tensors = []
    for point in points:
        fmt = format_of(point.quantizer)
        if point.kind == "weight":
            weight = float_model.get_submodule(point.float_module).weight.detach()
            fractional_bits = best_fractional_bits(weight, fmt, point.name)
            max_abs = float(weight.abs().max())
            error = truncation_error(weight, fractional_bits, fmt) / weight.numel()
        else:
            search = searches[point.name]
            fractional_bits = search.best()
            max_abs, error = search.max_abs, search.mean_abs_error(fractional_bits)
        tensors.append(TensorFixedPoint(point.name, point.kind, fmt.bits, fmt.signed, fractional_bits,
                                        fmt.narrow_range, max_abs, error))
    return FixedPointPlan(name, tuple(tensors))


def calibrate_pose_net(net: PoseNet, batches: Iterable[torch.Tensor]) -> FixedPointPlan:
    """The plan of :class:`~dslam.quant.models.QuantPoseNet` for ``net``; ``batches`` of
    ``(b, 6, H, W)`` image pairs in [0, 1] (e.g. :func:`calibration_batches` with ``pairs``)."""
    return calibrate(net, QuantPoseNet(net.config).quant_points, batches, "posenet")


def calibrate_encoder(encoder: ConvEncoder, batches: Iterable[torch.Tensor]) -> FixedPointPlan:
    """The plan of :class:`~dslam.quant.models.QuantEncoder` for ``encoder``; ``batches`` of
    ``(b, 3, H, W)`` images in [0, 1]."""
    return calibrate(encoder, QuantEncoder(encoder.config).quant_points, batches, encoder.config.name)
