"""ONNX export of the fixed-point models (QCDQ) and of their float originals, and the files' names.

Fixed-point models are exported by brevitas as QCDQ ONNX (``export_onnx_qcdq``, TorchScript
exporter): every quantized tensor becomes ``QuantizeLinear -> Clip -> DequantizeLinear`` with its
power-of-two scale and zero point 0, the weights int8 initialisers, the biases int32. ONNX Runtime
fuses the ``DQ -> Conv -> ReLU -> Q`` patterns into integer ``QLinearConv`` kernels and computes
what brevitas computes. Float models go through ``torch.onnx.export`` (TorchScript exporter).

Both have one input and one output with a free batch axis:

=========  ==================================  =====================================
model      input                               output
=========  ==================================  =====================================
pose net   ``image_pair`` (B, 6, H, W) [0, 1]  ``pose_vec`` (B, 6) of cam1_from_cam2
encoder    ``images`` (B, 3, H, W) [0, 1]      ``features`` (B, D, h, w)
=========  ==================================  =====================================

File names are :mod:`dslam.runtime.models`' (:func:`~dslam.runtime.models.onnx_file_name`):
``posenet.{int8,fp32}.onnx``, ``netvlad_light.{int8,fp32}.onnx`` (light VGG encoder),
``netvlad_vgg16.{int8,fp32}.onnx``, each with a JSON card of the same stem (``.json``).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import nn

__all__ = [
    "FP32_OPSET",
    "INT8_OPSET",
    "export_fp32_onnx",
    "export_int8_onnx",
    "io_names",
]

#: The opsets written: QuantizeLinear/DequantizeLinear per tensor need 13; float graphs use 17.
INT8_OPSET = 13
FP32_OPSET = 17


def io_names(model: nn.Module) -> tuple[str, str]:
    """``(input name, output name)`` of a model's ONNX graph, from its declared specs."""
    return model.input_specs[0].name, model.output_specs[0].name


def _dynamic_axes(model: nn.Module) -> dict[str, dict[int, str]]:
    input_name, output_name = io_names(model)
    return {input_name: {0: "B"}, output_name: {0: "B"}}


def export_int8_onnx(model: nn.Module, example: torch.Tensor, path: str | Path) -> Path:
    """Write the fixed-point ``model`` (:mod:`dslam.quant.models`) as QCDQ ONNX; returns ``path``.

    ``example``: one input of the right shape (its batch size is free in the file).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    input_name, output_name = io_names(model)
    was_training = model.training
    model.eval()
    try:
        with warnings.catch_warnings():
            # brevitas warns on import about an optional kernel package and about the opset it picks
            warnings.filterwarnings("ignore", category=UserWarning, module=r"brevitas\..*")
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            from brevitas.export import export_onnx_qcdq

            export_onnx_qcdq(
                model, args=example, export_path=str(path), dynamo=False, opset_version=INT8_OPSET,
                input_names=[input_name], output_names=[output_name], dynamic_axes=_dynamic_axes(model),
            )
    finally:
        model.train(was_training)
    return path


def export_fp32_onnx(model: nn.Module, example: torch.Tensor, path: str | Path) -> Path:
    """Write a float model (:class:`~dslam.models.PoseNet`, :class:`~dslam.models.encoders.ConvEncoder`)
    as ONNX; returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    input_name, output_name = io_names(model)
    was_training = model.training
    model.eval()
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            torch.onnx.export(
                model, (example,), str(path), dynamo=False, opset_version=FP32_OPSET,
                input_names=[input_name], output_names=[output_name], dynamic_axes=_dynamic_axes(model),
            )
    finally:
        model.train(was_training)
    return path
