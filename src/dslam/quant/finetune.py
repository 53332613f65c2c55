"""Fixed-point fine-tuning of the pose net: forward in 8-bit fixed point, backward in float.

The float pose net is quantized after calibration (:mod:`dslam.quant.calibrate`, the decimal
points of post-training quantization), and then trained on with the float trainer,
:func:`dslam.train.trainer.train`, and its Depth-VO-Feat loss (eq. 1 of the paper: image
reconstruction, feature reconstruction in stage 3, depth smoothness) with the depth net it was
trained with:

* forward: the :class:`~dslam.quant.models.QuantPoseNet` quantizes its float *shadow* weights to
  8 bits at every forward pass, so the weights are re-quantized after every optimiser step, and
  every activation is quantized at its fixed decimal point;
* backward: brevitas passes gradients straight through the rounding (the straight-through
  estimator) to the float shadow weights, which Adam updates;
* the decimal points stay as calibrated (the scale parameters are frozen): the network learns to
  live with them, as on the DPU. The depth net stays float; it only serves the loss.

The loss configuration (lambdas, scales, image sizes, strides, augmentation, stage 3's frozen
feature encoder) is read from the training checkpoint of the depth model, so the fine-tuning uses
the same loss as the float training that produced it; data, steps, learning rate and seed are
this run's.

Run folder (``out_dir``): the trainer's files (``config.json``, ``log.jsonl``, ``checkpoints/``,
``final.pt``, ``validation.jsonl``, ``posenet.pt`` holding the fixed-point net, loadable with
:func:`~dslam.quant.models.load_quant_pose_net`), plus ``fixed_point.json`` (the calibrated plan the
run started from, reused on resume), ``posenet.int8.onnx`` / ``.json`` (the fine-tuned fixed-point
net) and ``posenet.fp32.onnx`` / ``.json`` (the float net it started from). ``resume=True``
continues from the latest checkpoint exactly as the float trainer does.
"""
from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from dslam.quant.calibrate import calibrate_pose_net, calibration_batches
from dslam.quant.models import QuantPoseNet, load_quant_pose_net
from dslam.quant.plan import FixedPointPlan

__all__ = ["FinetuneConfig", "FinetuneResult", "PLAN_FILE", "finetune_pose_net"]

#: The calibrated plan a fine-tuning run starts from, in its run folder.
PLAN_FILE = "fixed_point.json"


@dataclass(frozen=True)
class FinetuneConfig:
    """One fixed-point fine-tuning run.

    Fields:
        pose_model: the float pose-net file to start from (``posenet.pt``, :func:`dslam.vo.cnn.load_pose_net`).
        depth_model: the training checkpoint (``final.pt`` of stage 2 or 3) whose depth net gives the
            loss and whose stored :class:`~dslam.train.trainer.TrainConfig` gives the loss settings.
        data: training sequence folders (KITTI layout with stereo pairs); also the calibration data.
        steps: optimiser steps. learning_rate: Adam's (default 1e-5: a fine-tuning, not a training).
        validation: held-out sequence folders with poses (VO of the fixed-point net, periodically).
        calibration_frames: consecutive pairs the decimal points are calibrated on.
        stage: the loss stage (2: image reconstruction + smoothness; 3: + feature reconstruction);
            default the depth checkpoint's (at least 2).
        features_from: stage 3's frozen feature encoder (a stage-1 checkpoint); default the depth
            checkpoint's.
        batch_size: default the depth checkpoint's.
        seed, num_threads, checkpoint_every, validate_every, validation_frames: as in
            :class:`~dslam.train.trainer.TrainConfig`.
    """

    pose_model: str
    depth_model: str
    data: tuple[str, ...]
    steps: int = 1000
    learning_rate: float = 1e-5
    validation: tuple[str, ...] = ()
    calibration_frames: int = 300
    stage: int | None = None
    features_from: str | None = None
    batch_size: int | None = None
    seed: int = 0
    num_threads: int = 1
    checkpoint_every: int = 500
    validate_every: int = 1000
    validation_frames: int = 200

    def __post_init__(self) -> None:
        if not self.data:
            raise ValueError("FinetuneConfig: no training data folders")
        if self.calibration_frames < 1:
            raise ValueError(f"FinetuneConfig: calibration_frames must be >= 1, got {self.calibration_frames}")
        if self.stage is not None and self.stage not in (2, 3):
            raise ValueError(f"FinetuneConfig: stage must be 2 or 3 (the pose net needs the temporal loss), got {self.stage}")


@dataclass(frozen=True)
class FinetuneResult:
    """What :func:`finetune_pose_net` wrote: the run folder, the plan the run used, the fine-tuned
    fixed-point net (``posenet.pt``), its int8 ONNX and card, the step reached and the last validation."""

    run_dir: Path
    plan: FixedPointPlan
    pose_net_file: Path
    int8_onnx: Path | None
    int8_card: Path | None
    step: int
    validation: tuple[dict, ...]


def _train_config(config: FinetuneConfig, pose_size: tuple[int, int]):
    """The :class:`TrainConfig` of the run: the depth checkpoint's loss settings, this run's data."""
    from dslam.train.trainer import CHECKPOINT_FORMAT, TrainConfig

    path = Path(config.depth_model)
    if not path.is_file():
        raise FileNotFoundError(f"depth model checkpoint not found: {path}")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for files that are not checkpoints
        raise ValueError(f"{path}: not a readable torch checkpoint ({type(err).__name__}: {err})") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a dslam training checkpoint (the depth model must be a run's final.pt or "
                         "checkpoints/step_*.pt)")
    stored = TrainConfig.from_dict(checkpoint["config"])
    stage = config.stage if config.stage is not None else max(stored.stage, 2)
    features_from = config.features_from if config.features_from is not None else stored.features_from
    if stage == 3 and not features_from:
        raise ValueError(f"{path}: stage 3 needs the frozen feature encoder of a stage-1 checkpoint: pass "
                         "features_from (--features-from), or fine-tune with the stage-2 loss (--stage 2)")
    return replace(
        stored,
        stage=stage,
        data=tuple(str(d) for d in config.data),
        validation=tuple(str(v) for v in config.validation),
        pose_size=pose_size,
        batch_size=config.batch_size if config.batch_size is not None else stored.batch_size,
        learning_rate=config.learning_rate,
        steps=config.steps,
        seed=config.seed,
        num_threads=config.num_threads,
        init_from=str(path),
        features_from=features_from if stage == 3 else None,
        checkpoint_every=config.checkpoint_every,
        validate_every=config.validate_every,
        validation_frames=config.validation_frames,
    )


def finetune_pose_net(
    config: FinetuneConfig,
    out_dir: str | Path,
    resume: bool = False,
    command: Sequence[str] | None = None,
    progress: bool = True,
    export: bool = True,
) -> FinetuneResult:
    """Fixed-point fine-tuning of ``config.pose_model`` in ``out_dir`` (module docstring).

    ``export=False`` skips the ONNX files at the end (``int8_onnx`` / ``int8_card`` are then
    ``None``), for a run that will be resumed before its net is used.
    """
    from dslam.quant.ptq import write_model_files
    from dslam.runtime.models import POSE_STEM
    from dslam.train.trainer import train
    from dslam.vo.cnn import load_pose_net

    out_dir = Path(out_dir)
    command = list(command if command is not None else sys.argv)
    float_net = load_pose_net(config.pose_model)
    pose_size = (float_net.config.width, float_net.config.height)
    train_config = _train_config(config, pose_size)
    plan_path = out_dir / PLAN_FILE
    if plan_path.is_file() and not resume:
        raise ValueError(f"{out_dir}: already holds a fine-tuning run (resume it, or choose a new folder)")
    if plan_path.is_file():
        plan = FixedPointPlan.from_dict(json.loads(plan_path.read_text()))
    else:
        threads = torch.get_num_threads()
        torch.set_num_threads(config.num_threads)
        try:
            batches = calibration_batches(config.data, config.calibration_frames, pose_size, pairs=True)
            plan = calibrate_pose_net(float_net, batches)
        finally:
            torch.set_num_threads(threads)
        out_dir.mkdir(parents=True, exist_ok=True)
        card = {"calibration": {"data": list(train_config.data), "frames": config.calibration_frames},
                "source": config.pose_model, **plan.to_dict()}
        plan_path.write_text(json.dumps(card, indent=2) + "\n")
    fixed = QuantPoseNet.from_float(float_net, plan)
    result = train(train_config, out_dir, resume=resume, command=command, progress=progress, pose_net=fixed)

    if not export:
        return FinetuneResult(out_dir, plan, result.pose_net_file, None, None, result.step, result.validation)
    tuned = load_quant_pose_net(result.pose_net_file)
    check_inputs = next(iter(calibration_batches(config.data, 4, pose_size, pairs=True, batch=4)))
    card = {
        "command": " ".join(command),
        "model": "Depth-VO-Feat pose net, fixed-point fine-tuned (8-bit, power-of-two scales)",
        "source": config.pose_model,
        "output_convention": "pose_vec [tx, ty, tz, rx, ry, rz] (m, rad) of cam1_from_cam2, frame 1 = channels 0-2",
        "fine_tuning": {"run_dir": str(out_dir), "step": result.step, "config": asdict(config),
                        "train_config": train_config.to_dict(), "validation": list(result.validation),
                        "calibrated_plan": str(plan_path)},
    }
    int8_path, _, int8_card, _ = write_model_files(float_net, tuned, tuned.plan(), POSE_STEM, out_dir, check_inputs, card)
    return FinetuneResult(out_dir, plan, result.pose_net_file, int8_path, int8_card, result.step, result.validation)
