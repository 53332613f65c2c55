"""brevitas quantizers with power-of-two scales that can be *set*: the decimal point of each tensor.

brevitas' fixed-point quantizers find their power-of-two scale by themselves:
``Int8WeightPerTensorFixedPoint`` from the largest weight (rounded up to a power of two, so that
nothing saturates), ``Int8ActPerTensorFixedPoint`` / ``Uint8ActPerTensorFixedPoint`` from a
percentile of the first 300 training batches. The subclasses here keep everything of those
quantizers (8 bits, zero point 0, per-tensor power-of-two scale, ``CeilSte`` on the exponent) but
hold the scale as a parameter (``ScalingImplType.PARAMETER``, the log2 of the range, frozen with
``requires_grad=False``). :func:`set_fractional_bits` writes it so that the scale is exactly ``2**-f``, the decimal point chosen by calibration (:mod:`dslam.quant.calibrate`).
Being a parameter, it travels in the model's ``state_dict``: a saved fixed-point model carries
its decimal points.

The integer ranges match :class:`dslam.quant.fixed_point.FixedPointFormat`:
:class:`FixedPointWeight` ``[-127, 127]``, :class:`FixedPointInt8Act` ``[-128, 127]``,
:class:`FixedPointUint8Act` ``[0, 255]``; :func:`format_of` reads them from the quantizer.
Biases use brevitas' ``Int32Bias`` (scale ``s_input * s_weight``, the accumulator's).
"""
from __future__ import annotations

import math

import torch
from brevitas.core.quant import RescalingIntQuant
from brevitas.core.scaling import ParameterScaling
from brevitas.inject.enum import ScalingImplType
from brevitas.quant import Int8ActPerTensorFixedPoint, Int8WeightPerTensorFixedPoint, Uint8ActPerTensorFixedPoint
from torch import nn

from dslam.quant.fixed_point import FixedPointFormat

__all__ = [
    "FixedPointInt8Act",
    "FixedPointUint8Act",
    "FixedPointWeight",
    "format_of",
    "fractional_bits_of",
    "scaling_parameter",
    "set_fractional_bits",
]


class FixedPointWeight(Int8WeightPerTensorFixedPoint):
    """8-bit narrow-range signed weights, per-tensor scale ``2**-f`` set by calibration."""

    scaling_impl_type = ScalingImplType.PARAMETER
    scaling_init = 1.0


class FixedPointInt8Act(Int8ActPerTensorFixedPoint):
    """8-bit signed activations (the network input, pre-activation outputs), scale ``2**-f``."""

    scaling_impl_type = ScalingImplType.PARAMETER
    scaling_init = 1.0


class FixedPointUint8Act(Uint8ActPerTensorFixedPoint):
    """8-bit unsigned activations after a ReLU, scale ``2**-f``."""

    scaling_impl_type = ScalingImplType.PARAMETER
    scaling_init = 1.0


def format_of(quantizer: type) -> FixedPointFormat:
    """The integer format of one of the quantizer classes above (read from brevitas' attributes)."""
    return FixedPointFormat(bits=int(quantizer.bit_width), signed=bool(quantizer.signed),
                            narrow_range=bool(quantizer.narrow_range))


def _scaling(proxy: nn.Module, owner: str) -> tuple[nn.Parameter, int]:
    """The ``log2`` parameter inside a brevitas quant proxy and ``log2`` of its integer threshold.

    brevitas' scale is ``2**ceil(value) / threshold`` with ``threshold = 2**(bits - 1)`` (signed)
    or ``2**bits`` (unsigned): the parameter holds the log2 of the *range*, so a scale of ``2**-f``
    is ``value = log2(threshold) - f``.
    """
    found = [module for module in proxy.modules() if isinstance(module, RescalingIntQuant)]
    if len(found) != 1 or not isinstance(found[0].scaling_impl, ParameterScaling):
        raise ValueError(f"{owner}: expected one parameter-scaled integer quantizer, found {len(found)}")
    rescaling = found[0]
    with torch.no_grad():
        threshold = float(rescaling.int_scaling_impl(rescaling.msb_clamp_bit_width_impl()))
    log2_threshold = math.log2(threshold)
    if log2_threshold != round(log2_threshold):
        raise ValueError(f"{owner}: integer threshold {threshold} is not a power of two")
    return rescaling.scaling_impl.value, int(log2_threshold)


def scaling_parameter(proxy: nn.Module, owner: str = "quantizer") -> nn.Parameter:
    """The ``log2`` range parameter inside a brevitas quant proxy (``layer.weight_quant``,
    ``relu.act_quant``, ``conv.output_quant``); ``owner`` names it in errors."""
    return _scaling(proxy, owner)[0]


@torch.no_grad()
def set_fractional_bits(proxy: nn.Module, fractional_bits: int, owner: str = "quantizer") -> None:
    """Make the proxy's scale exactly ``2**-fractional_bits`` and freeze it."""
    value, log2_threshold = _scaling(proxy, owner)
    value.fill_(float(log2_threshold - fractional_bits))
    value.requires_grad_(False)


def fractional_bits_of(proxy: nn.Module, owner: str = "quantizer") -> int:
    """The fractional bits ``f`` of the proxy's scale ``2**-f`` (the exponent is rounded up, as
    brevitas' ``CeilSte`` does in the forward pass)."""
    value, log2_threshold = _scaling(proxy, owner)
    return log2_threshold - int(math.ceil(float(value.detach())))
