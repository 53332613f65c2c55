"""The decimal points of a fixed-point model: one fractional length per quantized tensor.

A :class:`FixedPointPlan` names every quantized tensor of a model (``"input"``,
``"conv1.weight"``, ``"conv1.output"``, ...; see :mod:`dslam.quant.models` for each model's
names) and its fractional bits ``f`` (scale ``2**-f``), with the calibration statistics that
chose it. It is what ``dslam quantize`` reports in a model card, as JSON::

    "fixed_point": {
      "bits": 8,
      "method": "...",
      "fractional_bits": {"input": 8, "conv1.weight": 7, "conv1.output": 3, ...},
      "tensors": [
        {"name": "conv1.weight", "kind": "weight", "bits": 8, "signed": true,
         "fractional_bits": 7, "scale": 0.0078125, "range_max": 0.9921875,
         "max_abs": 0.61, "mean_abs_error": 0.0011}, ...]
    }

``range_max`` is the largest representable value ``q_max * 2**-f``; ``max_abs`` the largest
magnitude seen in calibration (values above ``range_max`` saturate); ``mean_abs_error`` the mean
``|x - Q_f(x)|`` over the calibration values at the chosen ``f``.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from dslam.quant.fixed_point import FixedPointFormat

__all__ = ["METHOD", "FixedPointPlan", "TensorFixedPoint"]

#: How the fractional bits are chosen, as the cards say it.
METHOD = (
    "dynamic fixed point (Qiu et al., FPGA 2016): per tensor, the fractional length f minimising "
    "sum |x - Q_f(x)| over the weights / over the calibration feature maps of the float model"
)


@dataclass(frozen=True)
class TensorFixedPoint:
    """One quantized tensor: ``name``, ``kind`` (``"weight"`` or ``"activation"``), its integer
    format and ``fractional_bits``; ``max_abs`` / ``mean_abs_error`` from calibration (``None``
    when the plan was read back from a model rather than calibrated)."""

    name: str
    kind: str
    bits: int
    signed: bool
    fractional_bits: int
    narrow_range: bool = False
    max_abs: float | None = None
    mean_abs_error: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("weight", "activation"):
            raise ValueError(f"{self.name}: kind must be 'weight' or 'activation', got {self.kind!r}")

    @property
    def format(self) -> FixedPointFormat:
        return FixedPointFormat(self.bits, self.signed, self.narrow_range)

    @property
    def scale(self) -> float:
        return 2.0 ** -self.fractional_bits

    @property
    def range_max(self) -> float:
        return self.format.q_max * self.scale

    def to_dict(self) -> dict:
        return asdict(self) | {"scale": self.scale, "range_max": self.range_max}


@dataclass(frozen=True)
class FixedPointPlan:
    """The fractional bits of every quantized tensor of one model (``model`` names it)."""

    model: str
    tensors: tuple[TensorFixedPoint, ...]

    def __post_init__(self) -> None:
        names = [t.name for t in self.tensors]
        if len(set(names)) != len(names):
            raise ValueError(f"FixedPointPlan {self.model!r}: tensor names repeat: {names}")

    @property
    def fractional_bits(self) -> dict[str, int]:
        """``{tensor name: f}`` in model order."""
        return {t.name: t.fractional_bits for t in self.tensors}

    def __getitem__(self, name: str) -> TensorFixedPoint:
        for tensor in self.tensors:
            if tensor.name == name:
                return tensor
        raise KeyError(f"FixedPointPlan {self.model!r} has no tensor {name!r} (it has {list(self.fractional_bits)})")

    def to_dict(self) -> dict:
        """The card's ``fixed_point`` entry (module docstring)."""
        bits = sorted({t.bits for t in self.tensors})
        return {
            "model": self.model,
            "bits": bits[0] if len(bits) == 1 else bits,
            "method": METHOD,
            "fractional_bits": self.fractional_bits,
            "tensors": [t.to_dict() for t in self.tensors],
        }

    @classmethod
    def from_dict(cls, data: dict) -> "FixedPointPlan":
        """Inverse of :meth:`to_dict` (derived keys ``scale`` / ``range_max`` are recomputed)."""
        try:
            tensors = tuple(
                TensorFixedPoint(**{k: v for k, v in entry.items() if k not in ("scale", "range_max")})
                for entry in data["tensors"]
            )
            return cls(model=data["model"], tensors=tensors)
        except (KeyError, TypeError) as err:
            raise ValueError(f"not a fixed-point plan ({type(err).__name__}: {err})") from None
