"""Post-training fixed-point quantization: calibrate, build the 8-bit model, export it, check it, card it.

``dslam quantize place`` and ``dslam quantize vo --ptq-only`` call :func:`quantize_place_model`
and :func:`quantize_pose_model`. Each writes into ``out_dir``::

    <stem>.int8.onnx, <stem>.int8.json   the fixed-point model (QCDQ) and its card
    <stem>.fp32.onnx, <stem>.fp32.json   the float model it came from, and its card
    posenet.ptq.pt, posenet.ptq.json     pose net only: the fixed-point torch model (for VO in torch,
                                         and the start of fixed-point fine-tuning)

with ``<stem>`` ``posenet``, ``netvlad_light`` or ``netvlad_vgg16``
(:func:`dslam.runtime.models.encoder_file_stem`). The int8 card holds the chosen fractional bits
of every tensor (``fixed_point``, see :mod:`dslam.quant.plan`), the calibration data, the
SHA-256 of the float weights (``float_weights_sha256``, which the runtime uses to match files and
weights) and ``onnx_check``: ONNX Runtime against the PyTorch fixed-point model on calibration
inputs, in units of the output's quantization step.
"""
from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dslam.quant.calibrate import calibrate_encoder, calibrate_pose_net, calibration_batches
from dslam.quant.export import export_fp32_onnx, export_int8_onnx, io_names
from dslam.quant.models import QuantEncoder, QuantPoseNet, save_quant_pose_net
from dslam.quant.plan import FixedPointPlan

__all__ = [
    "QuantizeResult",
    "compare_onnx",
    "output_step",
    "quantize_place_model",
    "quantize_pose_model",
    "write_model_files",
]


@dataclass(frozen=True)
class QuantizeResult:
    """What a quantization wrote: the ``plan``, the ONNX files and their cards, the fixed-point
    torch model (pose net only) and the ONNX Runtime check of the int8 file."""

    plan: FixedPointPlan
    int8_onnx: Path
    fp32_onnx: Path
    int8_card: Path
    torch_model: Path | None
    onnx_check: dict


def output_step(model: nn.Module, plan: FixedPointPlan) -> float:
    """The quantization step of a fixed-point model's output.

    Encoder: ``2**-f`` of its last output. Pose net: its output is the last FC layer's int32
    accumulator, whose step is ``s_in * s_w = 2**-(f_fc2.output + f_fc3.weight)``.
    """
    if isinstance(model, QuantPoseNet):
        last = [p.name for p in model.quant_points if p.kind == "weight"][-1]
        previous = [p.name for p in model.quant_points if p.kind == "activation"][-1]
        return 2.0 ** -(plan[previous].fractional_bits + plan[last].fractional_bits)
    return plan[model.quant_points[-1].name].scale


@torch.no_grad()
def compare_onnx(path: Path, model: nn.Module, inputs: torch.Tensor, step: float | None = None) -> dict:
    """Run ``inputs`` through the ONNX file in ONNX Runtime (one thread) and through ``model`` in torch.

    Returns ``inputs`` (count), ``max_abs_diff``, ``mean_abs_diff``, ``max_abs_output`` and, with
    ``step``, ``output_step`` and ``max_diff_steps`` (``max_abs_diff / step``).
    """
    from dslam.onnx_session import make_session

    session = make_session(path, threads=1)
    input_name, _ = io_names(model)
    ort_out = session.run(None, {input_name: inputs.numpy().astype(np.float32)})[0]
    was_training = model.training
    model.eval()
    try:
        torch_out = model(inputs).numpy()
    finally:
        model.train(was_training)
    diff = np.abs(ort_out.astype(np.float64) - torch_out.astype(np.float64))
    report = {"inputs": len(inputs), "max_abs_diff": float(diff.max()), "mean_abs_diff": float(diff.mean()),
              "max_abs_output": float(np.abs(torch_out).max())}
    if step is not None:
        report |= {"output_step": step, "max_diff_steps": float(diff.max() / step)}
    return report


def _sha256(path: Path) -> str:
    import hashlib

    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _write_card(path: Path, card: dict) -> Path:
    path.write_text(json.dumps(card, indent=2) + "\n")
    return path


def write_model_files(
    float_model: nn.Module,
    fixed_model: nn.Module,
    plan: FixedPointPlan,
    stem: str,
    out_dir: str | Path,
    check_inputs: torch.Tensor,
    card: dict,
) -> tuple[Path, Path, Path, dict]:
    """Export ``fixed_model`` to ``<stem>.int8.onnx`` and ``float_model`` to ``<stem>.fp32.onnx``,
    check both against torch on ``check_inputs`` and write their cards (``card`` plus what this
    adds). Returns ``(int8 path, fp32 path, int8 card path, int8 check)``."""
    from dslam.runtime.models import card_path, onnx_file_name, weights_fingerprint
    from dslam.train.runs import git_state

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    example = check_inputs[:1]
    int8_path = export_int8_onnx(fixed_model, example, out_dir / onnx_file_name(stem, "int8"))
    fp32_path = export_fp32_onnx(float_model, example, out_dir / onnx_file_name(stem, "fp32"))
    int8_check = compare_onnx(int8_path, fixed_model, check_inputs, output_step(fixed_model, plan))
    fp32_check = compare_onnx(fp32_path, float_model, check_inputs)
    input_name, output_name = io_names(float_model)
    shared = dict(
        card,
        float_weights_sha256=weights_fingerprint(float_model),
        input={"name": input_name, "shape": ["B", *check_inputs.shape[1:]]},
        output=output_name,
        **git_state(),
    )
    _write_card(card_path(fp32_path), dict(shared, precision="fp32", onnx_check=fp32_check,
                                           onnx_sha256=_sha256(fp32_path)))
    int8_card = _write_card(card_path(int8_path), dict(shared, precision="int8", fixed_point=plan.to_dict(),
                                                      onnx_check=int8_check, onnx_sha256=_sha256(int8_path)))
    return int8_path, fp32_path, int8_card, int8_check


class _Keep:
    """Pass batches through and keep the first frames of the stream (for the ONNX check)."""

    def __init__(self, batches: Iterable[torch.Tensor], keep: int) -> None:
        self.batches, self.keep_count = batches, keep
        self.kept: list[torch.Tensor] = []
        self.frames = 0

    def __iter__(self) -> Iterator[torch.Tensor]:
        for batch in self.batches:
            held = sum(len(b) for b in self.kept)
            if held < self.keep_count:
                self.kept.append(batch[: self.keep_count - held])
            self.frames += len(batch)
            yield batch

    def check_inputs(self) -> torch.Tensor:
        if not self.kept:
            raise ValueError("no calibration frames were read")
        return torch.cat(self.kept)


def _calibration_card(data: Sequence[str | Path], frames: int, used: int, pairs: bool, command) -> dict:
    return {
        "command": " ".join(command if command is not None else sys.argv),
        "calibration": {"data": [str(d) for d in data], "frames_asked": frames, "frames_used": used,
                        "inputs": "consecutive left-image pairs (t, t+1)" if pairs else "left images"},
    }


def quantize_place_model(
    model_path: str | Path,
    data: Sequence[str | Path],
    out_dir: str | Path,
    frames: int = 300,
    batch: int = 8,
    camera: str = "auto",
    check_frames: int = 4,
    command: Sequence[str] | None = None,
) -> QuantizeResult:
    """Post-training fixed point of a NetVLAD recognizer's encoder (``dslam quantize place``).

    ``model_path``: a :class:`~dslam.models.PlaceRecognizer` ``.pt``; its VLAD and PCA stay float on
    the host and are not written here. ``frames`` calibration frames are spread over ``data``
    (sequence folders) at the recognizer's input size. Files: see the module docstring.
    """
    from dslam.models.netvlad import PlaceRecognizer
    from dslam.runtime.models import encoder_file_stem

    recognizer = PlaceRecognizer.load(model_path)
    encoder = recognizer.encoder.eval()
    stream = _Keep(calibration_batches(data, frames, recognizer.input_size, batch=batch, camera=camera), check_frames)
    plan = calibrate_encoder(encoder, stream)
    fixed = QuantEncoder.from_float(encoder, plan).eval()
    card = dict(
        _calibration_card(data, frames, stream.frames, False, command),
        model=f"NetVLAD place encoder {encoder.config.name} (the accelerator stage; VLAD + PCA stay on the host)",
        source=str(model_path),
        encoder=encoder.config.name,
        local_feature_shape=list(recognizer.config.feature_shape),
    )
    stem = encoder_file_stem(encoder.config.name)
    int8_path, fp32_path, int8_card, check = write_model_files(
        encoder, fixed, plan, stem, out_dir, stream.check_inputs(), card
    )
    return QuantizeResult(plan, int8_path, fp32_path, int8_card, None, check)


def quantize_pose_model(
    model_path: str | Path,
    data: Sequence[str | Path],
    out_dir: str | Path,
    frames: int = 300,
    batch: int = 8,
    camera: str = "auto",
    check_frames: int = 4,
    command: Sequence[str] | None = None,
) -> QuantizeResult:
    """Post-training fixed point of a pose net (``dslam quantize vo --ptq-only``).

    ``model_path``: a pose-net file (:func:`dslam.vo.cnn.load_pose_net`). ``frames`` consecutive
    pairs are spread over ``data``. Writes the files of the module docstring, with
    ``posenet.ptq.pt`` the fixed-point torch model (:func:`~dslam.quant.models.load_quant_pose_net`).
    """
    from dslam.runtime.models import POSE_STEM
    from dslam.vo.cnn import load_pose_net

    net = load_pose_net(model_path)
    size = (net.config.width, net.config.height)
    stream = _Keep(calibration_batches(data, frames, size, pairs=True, batch=batch, camera=camera), check_frames)
    plan = calibrate_pose_net(net, stream)
    fixed = QuantPoseNet.from_float(net, plan).eval()
    card = dict(
        _calibration_card(data, frames, stream.frames, True, command),
        model="Depth-VO-Feat pose net, post-training fixed point (8-bit, power-of-two scales)",
        source=str(model_path),
        output_convention="pose_vec [tx, ty, tz, rx, ry, rz] (m, rad) of cam1_from_cam2, frame 1 = channels 0-2",
    )
    int8_path, fp32_path, int8_card, check = write_model_files(
        net, fixed, plan, POSE_STEM, out_dir, stream.check_inputs(), card
    )
    torch_path = save_quant_pose_net(fixed, Path(out_dir) / "posenet.ptq.pt",
                                     {k: card[k] for k in ("command", "calibration", "source")}, plan)
    return QuantizeResult(plan, int8_path, fp32_path, int8_card, torch_path, check)
