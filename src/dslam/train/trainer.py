"""Depth-VO-Feat training in three stages, with run folders, checkpoints, resume and validation.

Stages (Zhan et al., CVPR 2018, section 3.3):

1. :attr:`Stage.DEPTH_STEREO`: the depth net alone, from stereo image reconstruction (the
   known baseline fixes the metric scale).
2. :attr:`Stage.DEPTH_ODOMETRY`: depth + pose nets, stereo and temporal reconstruction
   (the left images at ``t - k`` and ``t + k`` warped through the predicted poses).
3. :attr:`Stage.FEATURES`: as 2, plus feature reconstruction on the maps of a *frozen* copy of
   a stage-1 depth encoder (:class:`dslam.models.DepthEncoderFeatures`).

Image sizes
-----------
The pose net's first FC layer is sized from its input, so the pose net always runs at
``pose_size`` (608x160, the published input) in every stage: its weights move between stages
unchanged. The depth net is fully convolutional, so its weights fit any size that is a multiple of
32: ``depth_size`` (also the resolution of every reconstruction loss) may be smaller in early
stages to make them cheaper. The dataset reads images at ``pose_size`` when the pose net is in
use; the depth net's inputs are area-resized from them and the intrinsics scaled to match.

Run folder (one place for everything a run is)::

    RUN/config.json         the TrainConfig (JSON)
    RUN/command.txt         every command line that ran in this folder, with a UTC time
    RUN/git.txt             commit and working-tree state at each start
    RUN/log.jsonl           one line per step: every loss term, seconds per step
    RUN/validation.jsonl    one line per validation (KITTI t_err/r_err, ATE, RPE, depth errors)
    RUN/checkpoints/step_NNNNNNN.pt   model + optimiser + step + RNG states (the latest kept)
    RUN/final.pt            the checkpoint at the last step
    RUN/posenet.pt, posenet.json      the pose net alone and its card (stages 2 and 3)

Devices: ``device`` (``"cpu"``, ``"cuda"``, ``"cuda:N"``; :func:`resolve_device`) holds the
nets, the optimiser state and every batch (moved there as it is drawn); ``amp`` runs the forward
passes and losses under ``torch.autocast("cuda", float16)`` with a ``GradScaler`` (CUDA only;
asked for on the CPU it is an error, as is ``cuda`` where torch sees no GPU). Checkpoints load
on any device (their tensors are mapped to the CPU first); validation runs on CPU copies of the
nets. Both may change on resume; a run is bit-for-bit reproducible on one device only.

Determinism: the batch of step ``s`` and its augmentation are functions of ``(seed, s)`` only
(:func:`batch_indices`), the nets are initialised after :func:`make_deterministic`, and a
checkpoint stores the optimiser and every RNG state, so a resumed run computes what an
uninterrupted one would (bit for bit on one machine with the same thread count).
"""
from __future__ import annotations

import copy
import datetime
import json
import math
import random
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from enum import IntEnum
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import default_collate

from dslam.data.kitti import KittiSequence
from dslam.models import DepthEncoderFeatures, DepthNet, DepthNetConfig, PoseNet, PoseNetConfig, invert_se3
from dslam.models import pose_vec_to_matrix
from dslam.models.pose_net import rescale_pose_output
from dslam.train.dataset import ColourJitter, StereoTemporalDataset
from dslam.train.losses import LossWeights, ReconstructionViews, ScaleMode, depth_vo_feat_loss
from dslam.train.runs import append_jsonl, git_state, rng_state, set_rng_state
from dslam.train.warping import resize_intrinsics

__all__ = [
    "CHECKPOINT_FORMAT",
    "Stage",
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "batch_indices",
    "export_pose_net",
    "latest_checkpoint",
    "make_deterministic",
    "train",
    "validate_depth",
    "validate_odometry",
]

CHECKPOINT_FORMAT = "dslam-train-checkpoint-v1"
#: Depth beyond this is left out of the depth validation (KITTI's depth benchmark uses 80 m).
VALIDATION_MAX_DEPTH_M = 80.0


class Stage(IntEnum):
    """The three training stages (see the module docstring)."""

    DEPTH_STEREO = 1
    DEPTH_ODOMETRY = 2
    FEATURES = 3

    @property
    def uses_pose(self) -> bool:
        return self is not Stage.DEPTH_STEREO


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run depends on; stored as ``RUN/config.json``.

    Fields:
        stage: 1, 2 or 3 (:class:`Stage`).
        data: training sequence folders (KITTI layout with stereo pairs).
        validation: held-out sequence folders with ground-truth poses (and optionally depth).
        depth_size: ``(width, height)`` of the depth net's input and of every loss; multiples of 32.
        pose_size: ``(width, height)`` of the pose net's input (its FC layer is sized from it).
        batch_size, learning_rate, steps: Adam on all trainable weights for ``steps`` steps.
        learning_rate_final: ``None`` keeps ``learning_rate`` throughout; a value decays it on a
            half cosine from ``learning_rate`` at step 0 to this at ``steps`` (:meth:`learning_rate_at`).
        weights: the lambdas of eq. 1.
        num_scales: inverse-depth scales in the losses (1 to 4, finest first).
        scale_mode: ``"native"`` or ``"full_resolution"`` (:class:`ScaleMode`).
        strides: frame gaps ``k`` of the temporal neighbours (see the dataset).
        jitter: photometric augmentation, or ``None``.
        seed: seeds initialisation, batch order and augmentation.
        num_threads: torch intra-op threads.
        channels_last: run the convolutions in channels-last memory format.
        device: where the nets and batches live: ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
        amp: mixed precision (``torch.autocast`` float16 + ``GradScaler``), CUDA only.
        init_from: checkpoint whose weights start this run (the previous stage's ``final.pt``);
            nets it lacks (the pose net after stage 1) start from the seed.
        features_from: stage 3 only: checkpoint whose depth encoder, frozen, gives the features.
        feature_level: encoder level of those features (0 = 1/2 resolution, 1 = 1/4, ...).
        log_every: steps between progress-bar updates (every step is written to ``log.jsonl``).
        checkpoint_every, keep_checkpoints: checkpoint period and how many periodic ones to keep.
        validate_every: steps between validations (0: only at the end).
        validation_frames: frames of each validation sequence the pose net runs over.
        pose_rotation_scale: the pose net's ``rotation_scale`` (:class:`PoseNetConfig`); weights
            from ``init_from`` trained with another scale are converted so they predict the same.
        reverse_pairs: probability that a temporal pair is fed to the pose net in reverse time
            order (its prediction is then inverted), drawn per pair from ``(seed, step)``: the
            net learns backward motion too, which the server meets when it compares two robots'
            frames in either order. 0 feeds every pair in time order.
        depth_supervision_density, depth_supervision_max_m: with ``weights.depth_supervision`` > 0,
            the sparse depth term sees this fraction of the pixels whose true depth lies in
            ``(0, max]`` (a lidar-like sample, drawn afresh each step from ``(seed, step)``); the
            data folders need ``depth/``. The paper's training has no such term (weight 0).
    """

    stage: int
    data: tuple[str, ...]
    validation: tuple[str, ...] = ()
    depth_size: tuple[int, int] = (608, 160)
    pose_size: tuple[int, int] = (608, 160)
    batch_size: int = 4
    learning_rate: float = 1e-4
    learning_rate_final: float | None = None
    steps: int = 1000
    weights: LossWeights = LossWeights()
    num_scales: int = 4
    scale_mode: str = ScaleMode.NATIVE.value
    strides: tuple[int, ...] = (1,)
    jitter: ColourJitter | None = ColourJitter()
    seed: int = 0
    num_threads: int = 2
    channels_last: bool = False
    init_from: str | None = None
    features_from: str | None = None
    feature_level: int = 1
    log_every: int = 1
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    validate_every: int = 1000
    validation_frames: int = 200
    pose_rotation_scale: float = 1.0
    reverse_pairs: float = 0.0
    depth_supervision_density: float = 0.1
    depth_supervision_max_m: float = 80.0
    device: str = "cpu"
    amp: bool = False

    def __post_init__(self) -> None:
        if not (self.device == "cpu" or self.device == "cuda" or self.device.startswith("cuda:")):
            raise ValueError(f"TrainConfig: device must be 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")
        if self.amp and self.device == "cpu":
            raise ValueError("TrainConfig: amp (torch.autocast float16 with a GradScaler) runs on CUDA only; "
                             "train with device 'cuda', or without amp on the CPU")
        if not self.pose_rotation_scale > 0:
            raise ValueError(f"TrainConfig: pose_rotation_scale must be positive, got {self.pose_rotation_scale}")
        if not 0.0 <= self.reverse_pairs <= 1.0:
            raise ValueError(f"TrainConfig: reverse_pairs is a probability, got {self.reverse_pairs}")
        if not 0.0 < self.depth_supervision_density <= 1.0:
            raise ValueError(f"TrainConfig: depth_supervision_density is a fraction in (0, 1], got {self.depth_supervision_density}")
        if not self.depth_supervision_max_m > 0:
            raise ValueError(f"TrainConfig: depth_supervision_max_m must be positive, got {self.depth_supervision_max_m}")
        if self.weights.depth_supervision < 0:
            raise ValueError(f"TrainConfig: the depth supervision weight must be >= 0, got {self.weights.depth_supervision}")
        if self.stage not in tuple(Stage):
            raise ValueError(f"TrainConfig: stage must be 1, 2 or 3, got {self.stage}")
        if not self.data:
            raise ValueError("TrainConfig: no training data folders")
        for name in ("depth_size", "pose_size"):
            width, height = getattr(self, name)
            if width < 1 or height < 1:
                raise ValueError(f"TrainConfig: {name} must be positive, got {width}x{height}")
        for name in ("batch_size", "steps", "num_threads", "checkpoint_every", "keep_checkpoints", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig: {name} must be >= 1, got {getattr(self, name)}")
        if self.learning_rate <= 0:
            raise ValueError(f"TrainConfig: learning_rate must be positive, got {self.learning_rate}")
        if self.learning_rate_final is not None and not 0 < self.learning_rate_final <= self.learning_rate:
            raise ValueError(
                f"TrainConfig: learning_rate_final must be in (0, learning_rate={self.learning_rate}], "
                f"got {self.learning_rate_final}"
            )
        if not 1 <= self.num_scales <= 4:
            raise ValueError(f"TrainConfig: num_scales must be 1..4, got {self.num_scales}")
        ScaleMode(self.scale_mode)
        if self.stage == Stage.FEATURES and not self.features_from:
            raise ValueError("TrainConfig: stage 3 needs features_from (a stage-1 checkpoint, frozen encoder)")
        if self.validate_every < 0 or self.validation_frames < 2:
            raise ValueError("TrainConfig: validate_every must be >= 0 and validation_frames >= 2")

    def to_dict(self) -> dict:
        """JSON-ready fields (tuples become lists)."""
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, values: dict) -> "TrainConfig":
        """Inverse of :meth:`to_dict`; unknown keys are an error naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"TrainConfig: unknown fields {unknown}")
        values = dict(values)
        for key in ("data", "validation", "depth_size", "pose_size", "strides"):
            if key in values:
                values[key] = tuple(values[key])
        if "weights" in values:
            values["weights"] = LossWeights(**values["weights"])
        if values.get("jitter") is not None:
            values["jitter"] = ColourJitter(**values["jitter"])
        return cls(**values)

    def learning_rate_at(self, step: int) -> float:
        """Adam's learning rate for the update that makes step ``step + 1`` (0-based ``step``).

        Constant without ``learning_rate_final``; otherwise ``final + (lr - final) * (1 + cos(pi * s / steps)) / 2``
        with ``s = min(step, steps)``. A function of the step alone, so a resumed run follows the same
        schedule (raising ``steps`` on resume stretches what is left of it).
        """
        if self.learning_rate_final is None:
            return self.learning_rate
        progress = min(max(step, 0), self.steps) / self.steps
        span = self.learning_rate - self.learning_rate_final
        return self.learning_rate_final + span * 0.5 * (1.0 + math.cos(math.pi * progress))

    @property
    def stage_kind(self) -> Stage:
        return Stage(self.stage)

    @property
    def load_size(self) -> tuple[int, int]:
        """``(width, height)`` the dataset reads images at."""
        return self.pose_size if self.stage_kind.uses_pose else self.depth_size


def resolve_device(name: str) -> torch.device:
    """``torch.device`` of ``"cpu"``, ``"cuda"`` or ``"cuda:N"``; a clear ``ValueError`` when CUDA is
    asked for and torch sees no GPU (a CPU-only build, as ``constraints.txt`` installs, or no driver)."""
    if name == "cpu":
        return torch.device("cpu")
    if name != "cuda" and not name.startswith("cuda:"):
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {name!r}")
    if not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise ValueError(f"--device {name}: torch {torch.__version__} ({build}) sees no CUDA GPU; install a CUDA build "
                         "of torch on a machine with an NVIDIA driver (see the README, 'Training on real KITTI'), "
                         "or train with --device cpu")
    device = torch.device(name)
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) are visible")
    return device


def make_deterministic(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators (the one place seeds are set)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def batch_indices(step: int, num_samples: int, batch_size: int, seed: int) -> tuple[int, np.ndarray]:
    """``(epoch, (batch_size,) sample indices)`` of training step ``step`` (0-based).

    An epoch is ``num_samples // batch_size`` whole batches of one seeded permutation (the
    remainder is left out that epoch), so a batch never straddles two epochs and any step can be
    computed without replaying the ones before it.
    """
    per_epoch = num_samples // batch_size
    if per_epoch < 1:
        raise ValueError(f"{num_samples} training samples are fewer than one batch of {batch_size}")
    epoch, slot = divmod(step, per_epoch)
    order = np.random.default_rng([seed, epoch]).permutation(num_samples)
    return epoch, order[slot * batch_size : (slot + 1) * batch_size]


def _read_torch_file(path: str | Path) -> object:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle, zip and runtime errors for files that are not checkpoints
        raise ValueError(f"{path}: not a readable torch checkpoint ({type(err).__name__}: {err})") from None


def _load_checkpoint(path: str | Path) -> dict:
    content = _read_torch_file(path)
    if not isinstance(content, dict) or content.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a dslam training checkpoint (format {CHECKPOINT_FORMAT})")
    return content


def _load_initial_weights(path: str | Path) -> dict:
    """A training checkpoint, or a shipped net file (``depthnet.pt``: ``depth_net`` + ``depth_config``)
    as the weights a run starts from (``init_from``); a net file's float16 weights are cast to float32."""
    content = _read_torch_file(path)
    if isinstance(content, dict) and content.get("format") == CHECKPOINT_FORMAT:
        return content
    if isinstance(content, dict) and isinstance(content.get("depth_net"), dict) and "format" not in content:
        weights = {k: v.float() if v.is_floating_point() else v for k, v in content["depth_net"].items()}
        return {"depth_net": weights, "depth_config": content.get("depth_config")}
    raise ValueError(f"{path}: neither a dslam training checkpoint (format {CHECKPOINT_FORMAT}) nor a depth net file")


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The periodic checkpoint with the highest step in ``run_dir/checkpoints``, or ``None``."""
    found = sorted(Path(run_dir, "checkpoints").glob("step_*.pt"))
    return found[-1] if found else None


def _stack(batch: list[dict]) -> dict[str, torch.Tensor]:
    return default_collate(batch)


def _resize_images(images: torch.Tensor, size_hw: tuple[int, int]) -> torch.Tensor:
    if tuple(images.shape[-2:]) == size_hw:
        return images
    return F.interpolate(images, size=size_hw, mode="area")


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` wrote: the run folder, the final checkpoint, the exported pose net
    (``None`` for stage 1), the step reached and the last validation, one report per sequence."""

    run_dir: Path
    final_checkpoint: Path
    pose_net_file: Path | None
    step: int
    validation: tuple[dict, ...] = ()


class Trainer:
    """The nets, the optimiser and one training step of a :class:`TrainConfig`.

    Built from a config alone (:meth:`__init__` seeds and initialises, then, with ``initialise``,
    loads ``init_from`` / ``features_from``; a resumed run skips that, its checkpoint holds every
    weight); :meth:`load_state` / :meth:`state` move its full state through a checkpoint.
    :func:`train` drives it over a run folder.

    ``pose_net``: a pose net to train instead of a fresh :class:`PoseNet` (stages 2 and 3), with
    its ``config`` at ``pose_size`` and ``forward`` giving ``(B, 6)`` pose vectors; e.g. the
    fixed-point net of :mod:`dslam.quant.finetune`. It keeps the weights it has (``init_from``
    then sets the depth net only); a resumed run loads the checkpoint's into it.
    """

    def __init__(self, config: TrainConfig, initialise: bool = True, pose_net: torch.nn.Module | None = None) -> None:
        self.config = config
        stage = config.stage_kind
        make_deterministic(config.seed)
        depth_width, depth_height = config.depth_size
        self.depth_net = DepthNet(DepthNetConfig(height=depth_height, width=depth_width))
        self.pose_net: torch.nn.Module | None = None
        if pose_net is not None and not stage.uses_pose:
            raise ValueError("Trainer: a pose net was given to a stage-1 run, which trains depth only")
        if stage.uses_pose:
            pose_width, pose_height = config.pose_size
            if pose_net is not None and (pose_net.config.width, pose_net.config.height) != config.pose_size:
                raise ValueError(f"Trainer: the given pose net takes {pose_net.config.width}x{pose_net.config.height}, "
                                 f"the config's pose_size is {pose_width}x{pose_height}")
            self.pose_net = pose_net if pose_net is not None else PoseNet(
                PoseNetConfig(height=pose_height, width=pose_width, rotation_scale=config.pose_rotation_scale)
            )
        self.feature_net: DepthEncoderFeatures | None = None
        if config.init_from and initialise:
            self._load_weights(_load_initial_weights(config.init_from), config.init_from, load_pose=pose_net is None)
        if stage is Stage.FEATURES:
            frozen = DepthNet(self.depth_net.config)
            if initialise:
                frozen.load_state_dict(_load_checkpoint(config.features_from)["depth_net"])
            self.feature_net = DepthEncoderFeatures(frozen, level=config.feature_level)
        self.device = resolve_device(config.device)
        for net in self._nets():
            net.to(self.device)
            if config.channels_last:
                net.to(memory_format=torch.channels_last)
        parameters = [p for net in (self.depth_net, self.pose_net) if net is not None for p in net.parameters()]
        self.optimizer = torch.optim.Adam(parameters, lr=config.learning_rate)
        # float16 gradients are scaled up before backward and checked for overflow (CUDA only)
        self.scaler = torch.amp.GradScaler("cuda") if config.amp else None
        self.step = 0

    def _nets(self) -> list[torch.nn.Module]:
        return [net for net in (self.depth_net, self.pose_net, self.feature_net) if net is not None]

    def _load_weights(self, checkpoint: dict, source: str, load_pose: bool = True) -> None:
        try:
            self.depth_net.load_state_dict(checkpoint["depth_net"])
            if load_pose and self.pose_net is not None and checkpoint.get("pose_net") is not None:
                stored_scale = float((checkpoint.get("pose_config") or {}).get("rotation_scale", 1.0))
                wanted_scale = float(getattr(self.pose_net.config, "rotation_scale", 1.0))
                weights = checkpoint["pose_net"]
                if stored_scale != wanted_scale:
                    weights = rescale_pose_output(weights, stored_scale, wanted_scale)
                self.pose_net.load_state_dict(weights)
        except RuntimeError as err:
            raise ValueError(f"{source}: weights do not fit this run's nets ({err})") from None

    def state(self) -> dict:
        """Everything a checkpoint holds (format :data:`CHECKPOINT_FORMAT`)."""
        return {
            "format": CHECKPOINT_FORMAT,
            "step": self.step,
            "config": self.config.to_dict(),
            "depth_net": self.depth_net.state_dict(),
            "depth_config": json.loads(json.dumps(asdict(self.depth_net.config))),
            "pose_net": None if self.pose_net is None else self.pose_net.state_dict(),
            "pose_config": None if self.pose_net is None else json.loads(json.dumps(asdict(self.pose_net.config))),
            "feature_net": None if self.feature_net is None else self.feature_net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "grad_scaler": None if self.scaler is None else self.scaler.state_dict(),
            "rng": rng_state(),
        }

    def load_state(self, checkpoint: dict, source: str) -> None:
        """Restore a :meth:`state` (from ``source``, named in errors): weights, optimiser, step, RNGs."""
        self._load_weights(checkpoint, source)
        if self.feature_net is not None:
            if checkpoint.get("feature_net") is None:
                raise ValueError(f"{source}: a stage-3 checkpoint must hold the frozen feature encoder")
            self.feature_net.load_state_dict(checkpoint["feature_net"])
        self.optimizer.load_state_dict(checkpoint["optimizer"])
        if self.scaler is not None and checkpoint.get("grad_scaler"):
            self.scaler.load_state_dict(checkpoint["grad_scaler"])
        self.step = int(checkpoint["step"])
        set_rng_state(checkpoint["rng"])

    def _reversed_pairs(self, count: int) -> torch.Tensor | None:
        """``(count,)`` bool: which pose pairs of this step go in reverse order (``None``: none)."""
        if self.config.reverse_pairs <= 0.0:
            return None
        draws = np.random.default_rng([self.config.seed, self.step, 0x5EED]).random(count)
        return torch.from_numpy(draws < self.config.reverse_pairs).to(self.device)

    def _depth_sample(self, batch: dict[str, torch.Tensor], depth_hw: tuple[int, int]) -> torch.Tensor:
        """``(B, 1, H, W)`` the sparse true depth of this step at ``depth_hw``: a draw of
        ``depth_supervision_density`` of the pixels with depth in ``(0, depth_supervision_max_m]``, 0 elsewhere."""
        if "depth" not in batch:
            raise ValueError("Trainer: the depth supervision weight is positive but the batch has no depth "
                             "(the dataset must be built with with_depth=True)")
        depth = batch["depth"]
        if tuple(depth.shape[-2:]) != depth_hw:
            depth = F.interpolate(depth, size=depth_hw, mode="nearest")
        generator = torch.Generator().manual_seed(int(np.random.SeedSequence([self.config.seed, self.step, 0xDE]).generate_state(1)[0]))
        # drawn on the CPU whatever the device, so that every device sees the same sample
        drawn = (torch.rand(depth.shape, generator=generator) < self.config.depth_supervision_density).to(depth.device)
        keep = drawn & (depth > 0) & (depth <= self.config.depth_supervision_max_m)
        return torch.where(keep, depth, torch.zeros_like(depth))

    def train_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """One Adam step on a collated batch of :class:`StereoTemporalDataset` samples.

        Returns every loss term (floats), the ``learning_rate`` of the step, and
        ``pose_translation_m``: the mean length of the predicted ``cam_t_from_cam_{t+k}``
        translation (stages 2 and 3), a scale diagnostic.
        """
        config = self.config
        for net in (self.depth_net, self.pose_net):
            if net is not None:
                net.train()
        batch = {key: value.to(self.device, non_blocking=True) if isinstance(value, torch.Tensor) else value
                 for key, value in batch.items()}
        with torch.autocast("cuda", dtype=torch.float16, enabled=config.amp):
            terms, diagnostics = self._losses(batch)
        self.optimizer.zero_grad(set_to_none=True)
        learning_rate = config.learning_rate_at(self.step)
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate
        if self.scaler is None:
            terms["total"].backward()
            self.optimizer.step()
        else:
            self.scaler.scale(terms["total"]).backward()
            self.scaler.step(self.optimizer)  # skipped when a gradient overflowed
            self.scaler.update()
            diagnostics["amp_scale"] = float(self.scaler.get_scale())
        self.step += 1
        diagnostics["learning_rate"] = learning_rate
        return {key: float(value.detach()) for key, value in terms.items()} | diagnostics

    def _losses(self, batch: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
        """The loss terms of a batch already on the device, and the diagnostics."""
        config = self.config
        memory = torch.channels_last if config.channels_last else torch.contiguous_format
        load_hw = tuple(batch["target"].shape[-2:])
        depth_hw = (config.depth_size[1], config.depth_size[0])
        target = _resize_images(batch["target"], depth_hw).contiguous(memory_format=memory)
        stereo = _resize_images(batch["stereo"], depth_hw).contiguous(memory_format=memory)
        K = batch["K"] if load_hw == depth_hw else resize_intrinsics(batch["K"], load_hw, depth_hw)  # noqa: N806
        batch_size = target.shape[0]
        right_from_left = torch.eye(4, device=target.device).repeat(batch_size, 1, 1)
        right_from_left[:, 0, 3] = -batch["baseline_m"]

        temporal: tuple[torch.Tensor, ...] = ()
        poses: list[torch.Tensor] = []
        diagnostics: dict[str, float] = {}
        if self.pose_net is not None:
            # In time order, (t-k, t) gives cam_{t-k}_from_cam_t directly and (t, t+k) gives
            # cam_t_from_cam_{t+k}, inverted to cam_{t+k}_from_cam_t. One batched call. A pair drawn
            # for reversal is fed (later, earlier) and its prediction inverted: the same motion.
            earlier = torch.cat([batch["previous"], batch["target"]])
            later = torch.cat([batch["target"], batch["next"]])
            pairs = torch.cat([earlier, later], dim=1)
            flip = self._reversed_pairs(pairs.shape[0])
            if flip is not None:
                pairs = torch.where(flip[:, None, None, None], torch.cat([later, earlier], dim=1), pairs)
            motions = pose_vec_to_matrix(self.pose_net(pairs.contiguous(memory_format=memory)))
            if flip is not None:
                motions = torch.where(flip[:, None, None], invert_se3(motions), motions)
            previous_from_target, target_from_next = motions[:batch_size], motions[batch_size:]
            poses = [previous_from_target, invert_se3(target_from_next)]
            temporal = tuple(
                _resize_images(batch[key], depth_hw).contiguous(memory_format=memory) for key in ("previous", "next")
            )
            diagnostics["pose_translation_m"] = float(target_from_next[:, :3, 3].detach().norm(dim=1).mean())

        views = ReconstructionViews(
            target=target, K=K, stereo=stereo, right_from_left=right_from_left, temporal=temporal
        )
        inv_depths = self.depth_net(target).inv_depths[: config.num_scales]
        terms = depth_vo_feat_loss(
            views, inv_depths, poses, config.weights, self.feature_net, ScaleMode(config.scale_mode),
            depth_truth=self._depth_sample(batch, depth_hw) if config.weights.depth_supervision > 0 else None,
        )
        return terms, diagnostics


def validate_odometry(pose_net: PoseNet, folder: str | Path, max_frames: int) -> dict:
    """Run the pose net over the first ``max_frames`` frames of ``folder`` and score the trajectory.

    Returns ``frames``, ``path_length_m``, the KITTI ``t_err_pct`` / ``r_err_deg_per_100m``
    (``None`` when the path is shorter than 100 m), ``ate_m`` (both trajectories start at the
    identity and are compared as they are: the drift), ``ate_se3_m`` (after a rigid Umeyama fit;
    ``None`` when the path is a straight line), no scale correction in either (stereo training
    makes the scale metric), ``rpe_trans_m`` / ``rpe_rot_deg`` (RMSE over consecutive frames) and
    ``scale_ratio`` (estimated / true path length).
    """
    from dslam.eval.odometry import NoSegmentsError, kitti_odometry_error, trajectory_distances
    from dslam.eval.trajectory import Alignment, ate, rpe
    from dslam.vo.cnn import open_sequence_for, run_cnn_vo

    sequence = open_sequence_for(pose_net, folder)
    if sequence.poses is None:
        raise ValueError(f"{folder}: a validation sequence needs ground-truth poses (poses.txt)")
    result = run_cnn_vo(sequence, pose_net, max_frames=max_frames, batch_size=8)
    estimate = result.world_from_cam
    truth = sequence.poses[: len(estimate)]
    true_length = float(trajectory_distances(truth)[-1])
    report = {
        "sequence": str(folder),
        "frames": len(estimate),
        "path_length_m": true_length,
        "scale_ratio": float(trajectory_distances(estimate)[-1]) / true_length if true_length > 0 else None,
        "ate_m": ate(truth, estimate, Alignment.ORIGIN).rmse_m,
    }
    try:
        report["ate_se3_m"] = ate(truth, estimate, Alignment.SE3).rmse_m
    except ValueError:  # camera centres on a line: the SE(3) fit is undetermined
        report["ate_se3_m"] = None
    relative = rpe(truth, estimate, 1, "frames", Alignment.NONE)
    report["rpe_trans_m"] = relative.trans_m.rmse
    report["rpe_rot_deg"] = relative.rot_deg.rmse
    try:
        kitti = kitti_odometry_error(truth, estimate)
        report["t_err_pct"], report["r_err_deg_per_100m"] = kitti.t_err_pct, kitti.r_err_deg_per_100m
    except NoSegmentsError:
        report["t_err_pct"] = report["r_err_deg_per_100m"] = None
    return report


def validate_depth(depth_net: DepthNet, folder: str | Path, max_frames: int, samples: int = 8) -> dict | None:
    """Metric depth errors on ``samples`` frames spread over the first ``max_frames`` of ``folder``.

    Needs ``folder/depth`` (the simulator writes it); returns ``None`` without it. ``abs_rel`` is
    ``mean |d - d*| / d*`` and ``rmse_m`` the RMSE over pixels with true depth in
    ``(0, VALIDATION_MAX_DEPTH_M]``, with no scale correction.
    """
    if not Path(folder, "depth").is_dir():
        return None
    config = depth_net.config
    sequence = KittiSequence.open(folder, size=(config.width, config.height), load_right=False, load_depth=True)
    frames = np.unique(np.linspace(0, min(max_frames, len(sequence)) - 1, samples).round().astype(int))
    from dslam.models.inputs import image_to_tensor

    errors_rel, errors_sq = [], []
    was_training = depth_net.training
    depth_net.eval()
    try:
        with torch.inference_mode():
            for index in frames:
                frame = sequence.frame(int(index))
                predicted = 1.0 / depth_net(image_to_tensor(frame.left)[None]).inv_depths[0][0, 0].double().numpy()
                truth = frame.depth_m.astype(np.float64)
                valid = (truth > 0) & (truth <= VALIDATION_MAX_DEPTH_M)
                errors_rel.append(np.abs(predicted[valid] - truth[valid]) / truth[valid])
                errors_sq.append((predicted[valid] - truth[valid]) ** 2)
    finally:
        depth_net.train(was_training)
    rel, sq = np.concatenate(errors_rel), np.concatenate(errors_sq)
    return {"depth_frames": len(frames), "abs_rel": float(rel.mean()), "rmse_m": float(np.sqrt(sq.mean()))}


def _on_cpu(net: torch.nn.Module | None) -> torch.nn.Module | None:
    """``net`` itself on the CPU, else a CPU copy (validation reads images as CPU tensors)."""
    if net is None or next(net.parameters()).device.type == "cpu":
        return net
    return copy.deepcopy(net).to("cpu")


def _validate(trainer: Trainer, config: TrainConfig) -> list[dict]:
    reports = []
    pose_net, depth_net = _on_cpu(trainer.pose_net), _on_cpu(trainer.depth_net)
    for folder in config.validation:
        report: dict = {"sequence": str(folder)}
        if pose_net is not None:
            report |= validate_odometry(pose_net, folder, config.validation_frames)
        depth = validate_depth(depth_net, folder, config.validation_frames)
        if depth is not None:
            report |= depth
        reports.append(report)
    return reports


def export_pose_net(checkpoint_path: str | Path, out_path: str | Path, card: dict) -> Path:
    """Write the pose net of a checkpoint alone (``pose_net`` + ``pose_config``) and a JSON card.

    The card (``out_path`` with ``.json``) gets ``card`` plus the checkpoint's step and config.
    Returns ``out_path``.
    """
    checkpoint = _load_checkpoint(checkpoint_path)
    if checkpoint.get("pose_net") is None:
        raise ValueError(f"{checkpoint_path}: no pose net in this checkpoint (stage 1 trains depth only)")
    out_path = Path(out_path)
    torch.save({"pose_net": checkpoint["pose_net"], "pose_config": checkpoint["pose_config"]}, out_path)
    full_card = dict(card, step=checkpoint["step"], config=checkpoint["config"], source=str(checkpoint_path))
    out_path.with_suffix(".json").write_text(json.dumps(full_card, indent=2, sort_keys=True) + "\n")
    return out_path


def export_depth_net(checkpoint_path: str | Path, out_path: str | Path, card: dict, half: bool = True) -> Path:
    """Write the depth net of a checkpoint alone (``depth_net`` + ``depth_config``) and a JSON card.

    ``half``: store the weights as float16 (half the bytes; loaders cast them back to float32,
    a relative change of at most 2^-11 per weight). The card (``out_path`` with ``.json``) gets
    ``card`` plus the checkpoint's step and config. Returns ``out_path``.
    """
    checkpoint = _load_checkpoint(checkpoint_path)
    weights = {k: v.half() if half and v.is_floating_point() else v for k, v in checkpoint["depth_net"].items()}
    out_path = Path(out_path)
    torch.save({"depth_net": weights, "depth_config": checkpoint["depth_config"]}, out_path)
    full_card = dict(card, step=checkpoint["step"], config=checkpoint["config"], source=str(checkpoint_path),
                     storage="float16" if half else "float32")
    out_path.with_suffix(".json").write_text(json.dumps(full_card, indent=2, sort_keys=True) + "\n")
    return out_path


def _truncate_log(path: Path, last_step: int) -> None:
    """Drop log lines past ``last_step`` (written after the checkpoint a run resumes from)."""
    if not path.is_file():
        return
    kept = [line for line in path.read_text().splitlines() if line and json.loads(line).get("step", 0) <= last_step]
    path.write_text("".join(line + "\n" for line in kept))


def _check_resumable(run_dir: Path, config: TrainConfig) -> None:
    stored_path = run_dir / "config.json"
    if not stored_path.is_file():
        return
    stored = TrainConfig.from_dict(json.loads(stored_path.read_text()))
    if replace(stored, steps=config.steps, num_threads=config.num_threads, device=config.device, amp=config.amp) != config:
        free = ("steps", "num_threads", "device", "amp")
        changed = sorted(k for k, v in stored.to_dict().items() if k not in free and config.to_dict()[k] != v)
        raise ValueError(
            f"{stored_path}: this run folder was started with another configuration (differs in {changed}); "
            "only the steps, the thread count, the device and amp may change on resume: use a new run folder"
        )


def train(
    config: TrainConfig,
    run_dir: str | Path,
    resume: bool = False,
    command: Sequence[str] | None = None,
    progress: bool = True,
    pose_net: torch.nn.Module | None = None,
) -> TrainResult:
    """Train ``config`` in ``run_dir`` (see the module docstring for the files) and return what it wrote.

    ``resume=True`` continues from the latest checkpoint of ``run_dir`` (``steps`` may be raised
    and ``num_threads`` changed, which makes the results differ in the last bits; any other
    change of the config is refused); without a checkpoint it starts afresh. A run
    folder that already holds a run is refused unless resuming. ``command`` is recorded in
    ``command.txt`` (default ``sys.argv``). ``pose_net``: see :class:`Trainer`.
    """
    from tqdm import tqdm

    from dslam.train.recipes import check_training_folder

    for folder in config.data:
        check_training_folder(folder)
    run_dir = Path(run_dir)
    checkpoints = run_dir / "checkpoints"
    log_path, validation_path = run_dir / "log.jsonl", run_dir / "validation.jsonl"
    previous = latest_checkpoint(run_dir)
    if resume:
        _check_resumable(run_dir, config)
    elif previous is not None or (run_dir / "config.json").is_file():
        raise ValueError(f"{run_dir}: already holds a training run (resume it, or choose a new run folder)")
    checkpoints.mkdir(parents=True, exist_ok=True)

    threads = torch.get_num_threads()
    torch.set_num_threads(config.num_threads)
    try:
        dataset = StereoTemporalDataset(config.data, size=config.load_size, strides=config.strides,
                                        jitter=config.jitter, seed=config.seed,
                                        with_depth=config.weights.depth_supervision > 0)
        trainer = Trainer(config, initialise=not (resume and previous is not None), pose_net=pose_net)
        if resume and previous is not None:
            trainer.load_state(_load_checkpoint(previous), str(previous))
            _truncate_log(log_path, trainer.step)
            _truncate_log(validation_path, trainer.step)
        (run_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
        stamp = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        with (run_dir / "command.txt").open("a") as handle:
            handle.write(f"{stamp} {' '.join(command if command is not None else sys.argv)}\n")
        append_jsonl(run_dir / "git.txt", {"time": stamp, "start_step": trainer.step, **git_state()})

        validation: list[dict] = []
        bar = tqdm(total=config.steps, initial=trainer.step, disable=not progress, unit="step",
                   desc=f"stage {config.stage}", dynamic_ncols=True)
        with bar:
            while trainer.step < config.steps:
                epoch, indices = batch_indices(trainer.step, len(dataset), config.batch_size, config.seed)
                dataset.set_epoch(epoch)
                batch = _stack([dataset[int(i)] for i in indices])
                tick = time.perf_counter()
                terms = trainer.train_step(batch)
                seconds = time.perf_counter() - tick
                append_jsonl(log_path, {"step": trainer.step, "epoch": epoch, "s_per_step": seconds, **terms})
                bar.update(1)
                if trainer.step % config.log_every == 0 or trainer.step == config.steps:
                    bar.set_postfix({_short(k): f"{v:.4g}" for k, v in terms.items()}, refresh=False)
                if trainer.step % config.checkpoint_every == 0 or trainer.step == config.steps:
                    _save_checkpoint(trainer, checkpoints, config.keep_checkpoints)
                periodic = config.validate_every and trainer.step % config.validate_every == 0
                if config.validation and (periodic or trainer.step == config.steps):
                    validation = _validate(trainer, config)
                    for report in validation:
                        append_jsonl(validation_path, {"step": trainer.step, **report})
        final = run_dir / "final.pt"
        torch.save(trainer.state(), final)
        pose_file = None
        card = {"command": " ".join(command if command is not None else sys.argv), "data": list(config.data),
                **git_state(), "validation": validation}
        export_depth_net(final, run_dir / "depthnet.pt", card)
        if trainer.pose_net is not None:
            pose_file = export_pose_net(final, run_dir / "posenet.pt", card)
        return TrainResult(run_dir, final, pose_file, trainer.step, tuple(validation))
    finally:
        torch.set_num_threads(threads)


_SHORT_NAMES = {
    "image_reconstruction_stereo": "ir_s",
    "image_reconstruction_temporal": "ir_t",
    "image_reconstruction": "ir",
    "feature_reconstruction_stereo": "fr_s",
    "feature_reconstruction_temporal": "fr_t",
    "feature_reconstruction": "fr",
    "smoothness": "ds",
    "depth_supervision": "d",
    "total": "L",
    "pose_translation_m": "t_m",
    "learning_rate": "lr",
}


def _short(name: str) -> str:
    return _SHORT_NAMES.get(name, name)


def _save_checkpoint(trainer: Trainer, folder: Path, keep: int) -> Path:
    path = folder / f"step_{trainer.step:07d}.pt"
    partial = path.with_suffix(".pt.partial")
    torch.save(trainer.state(), partial)
    partial.replace(path)  # a crash mid-write never leaves a truncated "latest" checkpoint
    for old in sorted(folder.glob("step_*.pt"))[:-keep]:
        old.unlink()
    return path
