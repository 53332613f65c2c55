"""Training samples for Depth-VO-Feat from KITTI-layout stereo sequences (torch ``Dataset``).

One sample is the left image at time ``t`` (the *target*), the right image at ``t`` (stereo
source, known baseline: metric scale) and the left images at ``t - k`` and ``t + k`` (temporal
sources), for a frame gap ``k`` taken from ``strides``. Every valid ``(sequence, t, k)`` is one
index, so a dataset with ``strides=(1, 4, 8)`` holds the wide-baseline pairs the server needs at
place matches (at KITTI speeds, 8 frames are 6-8 m) as well as the consecutive pairs of VO.

The folders are what :meth:`dslam.data.kitti.KittiSequence.open` reads (the simulator's output,
KITTI's own layout); all images of a dataset are resized to one ``size`` and the intrinsics are
scaled with them. Augmentation is photometric only (:class:`ColourJitter`): geometric changes
(flips, crops) would break the calibration the warping losses rest on.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch.utils.data import Dataset

from dslam.data.kitti import CameraKind, KittiSequence
from dslam.geometry import se3_inverse
from dslam.models.inputs import image_to_tensor  # re-exported: it lived here before dslam.models.inputs

__all__ = [
    "ColourJitter",
    "JitterDraw",
    "SampleIndex",
    "StereoTemporalDataset",
    "apply_jitter",
    "image_to_tensor",
]


@dataclass(frozen=True)
class ColourJitter:
    """Ranges of the photometric augmentation; one draw is applied to all images of a sample.

    ``brightness``, ``contrast``, ``saturation``: factors drawn uniformly in ``[1 - x, 1 + x]``.
    ``colour_gain``: per-channel gains drawn in ``[1 - x, 1 + x]`` (white-balance changes).
    Zero everywhere is the identity. Contrast pivots on the *target's* mean intensity, the same
    number for every image of the sample, so the images stay photometrically consistent.
    """

    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    colour_gain: float = 0.05

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "saturation", "colour_gain"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"ColourJitter: {name} must be in [0, 1), got {value}")

    def draw(self, rng: np.random.Generator) -> "JitterDraw":
        """One set of factors from ``rng``."""
        return JitterDraw(
            brightness=float(rng.uniform(1.0 - self.brightness, 1.0 + self.brightness)),
            contrast=float(rng.uniform(1.0 - self.contrast, 1.0 + self.contrast)),
            saturation=float(rng.uniform(1.0 - self.saturation, 1.0 + self.saturation)),
            colour_gain=tuple(float(g) for g in rng.uniform(1.0 - self.colour_gain, 1.0 + self.colour_gain, 3)),
        )


class JitterDraw(NamedTuple):
    """Factors of one augmentation (see :class:`ColourJitter`); all 1 is the identity."""

    brightness: float
    contrast: float
    saturation: float
    colour_gain: tuple[float, float, float]


# ITU-R BT.601 luma weights (R, G, B), for the grey the saturation jitter blends with.
_LUMA_WEIGHTS = (0.299, 0.587, 0.114)


def apply_jitter(images: torch.Tensor, draw: JitterDraw, pivot: float) -> torch.Tensor:
    """``(N, 3, H, W)`` RGB in [0, 1] -> the same images jittered by ``draw``, clipped to [0, 1].

    In order: brightness ``x * b``; contrast ``(x - pivot) * c + pivot`` (``pivot``: one mean
    intensity for all N images); saturation ``grey + (x - grey) * s`` with the BT.601 grey of
    each pixel; per-channel gains. Every operation is the same function of a pixel's colour for
    all N images.
    """
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"apply_jitter: expected (N, 3, H, W) RGB images, got {tuple(images.shape)}")
    out = images * draw.brightness
    out = (out - pivot) * draw.contrast + pivot
    luma = images.new_tensor(_LUMA_WEIGHTS).view(1, 3, 1, 1)
    grey = (out * luma).sum(dim=1, keepdim=True)
    out = grey + (out - grey) * draw.saturation
    out = out * images.new_tensor(draw.colour_gain).view(1, 3, 1, 1)
    return out.clamp(0.0, 1.0)


class SampleIndex(NamedTuple):
    """Where a sample comes from: sequence number in the dataset, target frame ``t``, gap ``k``."""

    sequence: int
    frame: int
    stride: int


class StereoTemporalDataset(Dataset):
    """Stereo + temporal training samples over one or more KITTI-layout sequence folders.

    Args:
        folders: sequence folders (each opened with :meth:`KittiSequence.open`).
        size: ``(width, height)`` every image is resized to; intrinsics are scaled to it.
        strides: frame gaps ``k`` of the temporal neighbours ``t - k`` and ``t + k``.
        jitter: photometric augmentation, or ``None`` for the images as stored.
        seed: seeds the augmentation; with :meth:`set_epoch`, sample ``i`` of epoch ``e`` is the
            same on every run.
        with_gt_poses: add the ground-truth relative poses (validation and diagnostics only:
            the self-supervised losses must never see them). Needs poses in every folder.
        camera: ``"auto"``, ``"color"`` or ``"gray"`` (see :meth:`KittiSequence.open`).
        with_depth: add the left image's true depth (``depth/``, which the simulator writes), for
            the sparse depth term. Needs ``depth/`` in every folder.

    Images are read from disk on every access (nothing is cached), so the dataset is cheap to
    build and to pickle into DataLoader workers.
    """

    def __init__(
        self,
        folders: Sequence[str | Path],
        size: tuple[int, int],
        strides: Sequence[int] = (1,),
        jitter: ColourJitter | None = None,
        seed: int = 0,
        with_gt_poses: bool = False,
        camera: CameraKind = "auto",
        with_depth: bool = False,
    ) -> None:
        if not folders:
            raise ValueError("StereoTemporalDataset: no sequence folders given")
        strides = tuple(int(k) for k in strides)
        if not strides or any(k < 1 for k in strides):
            raise ValueError(f"StereoTemporalDataset: strides must be positive integers, got {strides}")
        self.size = (int(size[0]), int(size[1]))
        self.strides = strides
        self.jitter = jitter
        self.seed = int(seed)
        self.with_gt_poses = with_gt_poses
        self.with_depth = bool(with_depth)
        self.epoch = 0
        if with_depth:
            missing = [str(folder) for folder in folders if not Path(folder, "depth").is_dir()]
            if missing:
                raise ValueError(f"StereoTemporalDataset: with_depth needs a depth/ folder, missing in {', '.join(missing)}")
        self.sequences = tuple(
            KittiSequence.open(folder, camera=camera, size=self.size, load_right=True, load_depth=self.with_depth)
            for folder in folders
        )
        if with_gt_poses:
            missing = [str(seq.path) for seq in self.sequences if seq.poses is None]
            if missing:
                raise ValueError(f"StereoTemporalDataset: with_gt_poses needs poses.txt, missing in {', '.join(missing)}")
        index = []
        for number, seq in enumerate(self.sequences):
            for stride in strides:
                index.extend(SampleIndex(number, t, stride) for t in range(stride, len(seq) - stride))
        if not index:
            shortest = min(len(seq) for seq in self.sequences)
            raise ValueError(
                f"StereoTemporalDataset: no samples: the sequences have {shortest}+ frames, a stride of "
                f"{min(strides)} needs at least {2 * min(strides) + 1}"
            )
        self.index = tuple(index)

    def __len__(self) -> int:
        return len(self.index)

    def set_epoch(self, epoch: int) -> None:
        """Choose the augmentation draws of epoch ``epoch`` (as ``DistributedSampler.set_epoch``)."""
        self.epoch = int(epoch)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        """Sample ``index`` as a dict of tensors (``H x W`` is ``size``, images in [0, 1]).

        Keys:
            ``"target"``: ``(3, H, W)`` left image at ``t``, the view every loss reconstructs.
            ``"stereo"``: ``(3, H, W)`` right image at ``t`` (rectified, same intrinsics).
            ``"previous"``: ``(3, H, W)`` left image at ``t - k``.
            ``"next"``: ``(3, H, W)`` left image at ``t + k``.
            ``"K"``: ``(3, 3)`` float32 intrinsics of the left (and right) camera at ``H x W``.
            ``"baseline_m"``: ``()`` float32, the right optical centre's offset along the left
            camera's +x, metres (``right_from_left`` is a translation of ``-baseline_m`` in x).
            ``"stride"``: ``()`` int64, the frame gap ``k``.
            ``"sequence"``: ``()`` int64, position of the sequence in ``folders``.
            ``"frame"``: ``()`` int64, the target frame ``t``.
            ``"previous_from_target_gt"``, ``"next_from_target_gt"``: ``(4, 4)`` float32,
            ground-truth ``cam_{t-k}_from_cam_t`` and ``cam_{t+k}_from_cam_t`` of the *left*
            camera (only with ``with_gt_poses``; never for a loss).
            ``"depth"``: ``(1, H, W)`` float32 true z-depth of the target in metres, 0 where unknown
            (only with ``with_depth``; resized by nearest neighbour).

        The same jitter draw (seeded by ``seed``, the epoch and ``index``) is applied to all four
        images.
        """
        if not 0 <= index < len(self.index):
            raise IndexError(f"sample {index} out of range ({len(self.index)} samples)")
        where = self.index[index]
        seq = self.sequences[where.sequence]
        t, k = where.frame, where.stride
        frame = seq.frame(t)
        previous = seq.frame(t - k).left
        following = seq.frame(t + k).left
        images = torch.stack([image_to_tensor(im) for im in (frame.left, frame.right, previous, following)])
        if self.jitter is not None:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            images = apply_jitter(images, self.jitter.draw(rng), pivot=float(images[0].mean()))
        sample = {
            "target": images[0],
            "stereo": images[1],
            "previous": images[2],
            "next": images[3],
            "K": torch.from_numpy(seq.camera.K.astype(np.float32)),
            "baseline_m": torch.tensor(seq.baseline_m, dtype=torch.float32),
            "stride": torch.tensor(k, dtype=torch.int64),
            "sequence": torch.tensor(where.sequence, dtype=torch.int64),
            "frame": torch.tensor(t, dtype=torch.int64),
        }
        if self.with_depth:
            sample["depth"] = torch.from_numpy(np.ascontiguousarray(frame.depth_m, dtype=np.float32))[None]
        if self.with_gt_poses:
            for key, source in (("previous_from_target_gt", t - k), ("next_from_target_gt", t + k)):
                sample[key] = torch.from_numpy(_left_source_from_target(seq, source, t).astype(np.float32))
        return sample


def _left_source_from_target(seq: KittiSequence, source: int, target: int) -> np.ndarray:
    """``(4, 4)`` ``left_source_from_left_target`` from the camera-0 ground truth of ``seq``.

    ``cam0_s_from_cam0_t = inv(P_s) @ P_t``, conjugated by the fixed ``cam0_from_left`` offset.
    """
    cam0_source_from_target = se3_inverse(seq.poses[source]) @ seq.poses[target]
    return se3_inverse(seq.cam0_from_left) @ cam0_source_from_target @ seq.cam0_from_left
