"""Declared tensor inputs and outputs of the models, checked at run time.

Each model lists its inputs and outputs as :class:`TensorSpec` values (the way hloc's base
model lists ``required_inputs``): a name, a shape in which integers are fixed sizes and strings
are free sizes (``"B"``), and a sentence saying what the tensor holds. ``check`` raises a
``ValueError`` that names the model, the input and both shapes.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["TensorSpec"]


def _shape_text(shape: tuple[int | str, ...]) -> str:
    return "(" + ", ".join(str(d) for d in shape) + ")"


@dataclass(frozen=True)
class TensorSpec:
    """Name, shape and meaning of one model input or output.

    ``shape`` mixes fixed sizes (``int``) and named free sizes (``str``, e.g. ``"B"``).
    """

    name: str
    shape: tuple[int | str, ...]
    description: str

    def __str__(self) -> str:
        return f"{self.name} {_shape_text(self.shape)}: {self.description}"

    def check(self, tensor: torch.Tensor, owner: str) -> None:
        """Raise ``ValueError`` unless ``tensor`` is a floating tensor of this shape.

        Skipped while tracing for ONNX export or TorchScript, where shapes are symbolic.
        """
        if torch.jit.is_tracing() or torch.onnx.is_in_onnx_export():
            return
        if not isinstance(tensor, torch.Tensor):
            raise ValueError(f"{owner}: input '{self.name}' must be a torch.Tensor, got {type(tensor).__name__}")
        if not tensor.is_floating_point():
            raise ValueError(f"{owner}: input '{self.name}' must be a floating tensor, got {tensor.dtype}")
        actual = tuple(tensor.shape)
        matches = len(actual) == len(self.shape) and all(
            isinstance(want, str) or want == got for want, got in zip(self.shape, actual)
        )
        if not matches:
            raise ValueError(
                f"{owner}: input '{self.name}' must have shape {_shape_text(self.shape)}, got {_shape_text(actual)}"
            )
