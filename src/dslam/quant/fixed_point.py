"""Fixed-point numbers with a power-of-two scale, and the choice of each tensor's decimal point.

A *dynamic fixed-point* tensor (Qiu et al., "Going deeper with embedded FPGA platform for
convolutional neural network", FPGA 2016, section 5) stores integers ``q`` of ``bits`` bits and one
*fractional length* ``f`` (the decimal-point position) for the whole tensor; the value it stands
for is::

    x = q * 2**-f,      q in [q_min, q_max]

``f`` may be negative (a step larger than 1) or larger than ``bits`` (every value below 1). With
``bits = 8``: signed narrow range (weights) ``q in [-127, 127]``, signed full range ``[-128, 127]``,
unsigned ``[0, 255]`` (activations after a ReLU).

Quantizing rounds half to even (what ``torch.round``, brevitas and ONNX ``QuantizeLinear`` do)
and saturates at the ends of the range::

    Q_f(x) = clamp(round(x * 2**f), q_min, q_max) * 2**-f

Choosing the decimal point
--------------------------
Qiu et al. pick, for each layer, the ``f`` that minimises the truncation error of that layer's
tensor, separately for its weights and for its output feature map::

    f* = argmin_f  sum_i | x_i - Q_f(x_i) |

over the weights, and over the feature map of every calibration input. A large ``f`` rounds
finely but saturates the largest values; a small one covers them but rounds coarsely; the sum of
absolute errors weighs the two. :class:`TruncationErrorSearch` accumulates that sum for a window
of candidate ``f`` over any number of calibration batches, so the feature maps never need to be
held in memory at once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = [
    "FixedPointFormat",
    "TruncationErrorSearch",
    "best_fractional_bits",
    "quantize_fixed_point",
    "truncation_error",
]

#: Candidate fractional lengths searched below / above the first batch's covering one
#: (:meth:`FixedPointFormat.covering_fractional_bits`). 4 below tolerates later batches up to
#: 16x larger than the first; 8 above ends where all but 1/256 of the range would saturate.
SEARCH_BELOW = 4
SEARCH_ABOVE = 8


@dataclass(frozen=True)
class FixedPointFormat:
    """``bits``-bit integers, ``signed`` or not; ``narrow_range`` drops the most negative code
    (``[-127, 127]`` instead of ``[-128, 127]`` for 8 bits, symmetric as weights need)."""

    bits: int = 8
    signed: bool = True
    narrow_range: bool = False

    def __post_init__(self) -> None:
        if not 2 <= self.bits <= 32:
            raise ValueError(f"FixedPointFormat: bits must be in [2, 32], got {self.bits}")
        if self.narrow_range and not self.signed:
            raise ValueError("FixedPointFormat: narrow_range applies to signed formats only")

    @property
    def q_min(self) -> int:
        if not self.signed:
            return 0
        return -(2 ** (self.bits - 1)) + int(self.narrow_range)

    @property
    def q_max(self) -> int:
        return 2 ** (self.bits - 1) - 1 if self.signed else 2**self.bits - 1

    def covering_fractional_bits(self, max_abs: float) -> int:
        """The largest ``f`` whose range still holds ``max_abs`` unsaturated: ``q_max * 2**-f >= max_abs``.

        A tensor that is all zeros gets ``bits - 1`` (its range then ends just below 1).
        """
        if not math.isfinite(max_abs) or max_abs < 0:
            raise ValueError(f"covering_fractional_bits: max_abs must be finite and >= 0, got {max_abs}")
        if max_abs == 0:
            return self.bits - 1
        return math.floor(math.log2(self.q_max / max_abs))

    def step(self, fractional_bits: int) -> float:
        """The value of one integer step, ``2**-f``."""
        return 2.0 ** -fractional_bits


def quantize_fixed_point(x: torch.Tensor, fractional_bits: int, fmt: FixedPointFormat) -> torch.Tensor:
    """``Q_f(x)`` (module docstring): round half to even, saturate, back to the float value."""
    scale = 2.0**fractional_bits
    return torch.clamp(torch.round(x * scale), fmt.q_min, fmt.q_max) / scale


def truncation_error(x: torch.Tensor, fractional_bits: int, fmt: FixedPointFormat) -> float:
    """``sum_i |x_i - Q_f(x_i)|`` in float64."""
    return float((x - quantize_fixed_point(x, fractional_bits, fmt)).abs().sum(dtype=torch.float64))


class TruncationErrorSearch:
    """Streaming ``argmin_f sum |x - Q_f(x)|`` over batches of one tensor (module docstring).

    The candidates are ``f0 - SEARCH_BELOW .. f0 + SEARCH_ABOVE`` with ``f0`` the covering
    fractional length of the *first* batch's largest magnitude; every later batch adds its error
    for each of them. :meth:`best` refuses when the optimum is the lowest candidate (the later
    batches were far larger than the first, so the window may have missed the optimum).

    Example::

        search = TruncationErrorSearch(FixedPointFormat(8, signed=False))
        for batch in feature_maps:
            search.update(batch)
        f = search.best()
    """

    def __init__(self, fmt: FixedPointFormat, name: str = "tensor") -> None:
        self.format = fmt
        self.name = name
        self.candidates: tuple[int, ...] = ()
        self._errors: torch.Tensor | None = None
        self.count = 0
        self.max_abs = 0.0

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Add the truncation error of every value of ``x`` (any shape) for each candidate."""
        x = x.detach().float()
        if x.numel() == 0:
            return
        if not torch.isfinite(x).all():
            raise ValueError(f"{self.name}: calibration values are not all finite")
        batch_max = float(x.abs().max())
        if self._errors is None:
            f0 = self.format.covering_fractional_bits(batch_max)
            self.candidates = tuple(range(f0 - SEARCH_BELOW, f0 + SEARCH_ABOVE + 1))
            self._errors = torch.zeros(len(self.candidates), dtype=torch.float64)
        for index, fractional_bits in enumerate(self.candidates):
            self._errors[index] += truncation_error(x, fractional_bits, self.format)
        self.count += x.numel()
        self.max_abs = max(self.max_abs, batch_max)

    @property
    def errors(self) -> dict[int, float]:
        """Accumulated ``sum |x - Q_f(x)|`` of each candidate ``f``."""
        if self._errors is None:
            return {}
        return {f: float(e) for f, e in zip(self.candidates, self._errors)}

    def best(self) -> int:
        """The candidate with the least error (the smaller ``f``, the wider range, on a tie).

        A tensor that was zero throughout gets :meth:`FixedPointFormat.covering_fractional_bits` of 0.
        """
        if self._errors is None:
            raise ValueError(f"{self.name}: no calibration values were seen")
        if self.max_abs == 0:  # every f represents zeros exactly
            return self.format.covering_fractional_bits(0.0)
        index = int(torch.argmin(self._errors))  # first minimum: the smallest f of a tie
        if index == 0 and self.format.covering_fractional_bits(self.max_abs) < self.candidates[0]:
            raise ValueError(
                f"{self.name}: calibration values reach {self.max_abs:.4g}, beyond the range searched from the "
                f"first batch (fractional bits {self.candidates[0]}..{self.candidates[-1]}); put a typical "
                "frame first or calibrate on more uniform data"
            )
        return self.candidates[index]

    def mean_abs_error(self, fractional_bits: int) -> float:
        """``sum |x - Q_f(x)| / count`` for one candidate."""
        if self.count == 0:
            raise ValueError(f"{self.name}: no calibration values were seen")
        return self.errors[fractional_bits] / self.count


def best_fractional_bits(x: torch.Tensor, fmt: FixedPointFormat, name: str = "tensor") -> int:
    """``argmin_f sum |x - Q_f(x)|`` for one whole tensor (e.g. a layer's weights)."""
    search = TruncationErrorSearch(fmt, name)
    search.update(x)
    return search.best()
