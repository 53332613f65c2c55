"""Frame sources for the camera thread of :mod:`dslam.runtime.pipeline`.

A :class:`FrameSource` has ``len(source)`` frames and ``read(i)`` -> ``(H, W, 3) uint8`` RGB;
the camera thread reads frame ``i`` and hands it over at its due time (or at once, offline).
:class:`ArraySource` holds frames in memory (tests, benchmarks), :class:`SequenceSource` reads
the left images of a sequence folder from disk (any layout; at the networks' size when opened
with one, else at their native size and resizing is the host VO stage's job). A source may carry ``cam0_from_left`` (4, 4), which the
pipeline uses to report camera-0 poses.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

__all__ = ["ArraySource", "FrameSource", "SequenceSource"]


class FrameSource(Protocol):
    """Frames for the camera thread: ``len(source)`` frames, ``read(i)`` -> (H, W, 3) uint8 RGB."""

    def __len__(self) -> int: ...

    def read(self, index: int) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class ArraySource:
    """Frames held in memory: ``images`` (F, H, W, 3) uint8 or a sequence of such images."""

    images: Sequence[np.ndarray]
    cam0_from_left: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.images)

    def read(self, index: int) -> np.ndarray:
        return self.images[index]


@dataclass(frozen=True, eq=False)
class SequenceSource:
    """Left images of a sequence folder of any layout (:func:`dslam.data.sequence.open_sequence`).

    ``frames`` frames are delivered (default: the sequence's length); with more frames than the
    sequence has, it is played again from the start (``loops`` says how often it wraps). Opened
    with ``size`` (the networks' input), frames come cropped and resized to it
    (:func:`dslam.data.view.network_view`; ``sequence.camera`` is their camera); without, at
    their native size and resizing is the host VO stage's job.
    """

    sequence: Any  # dslam.data.kitti.KittiSequence or a subclass
    frames: int

    @classmethod
    def open(cls, path: str | Path, frames: int | None = None, camera: str = "auto",
             size: tuple[int, int] | None = None, layout: str = "auto") -> "SequenceSource":
        from dslam.data.sequence import open_sequence

        sequence = open_sequence(path, layout=layout, camera=camera, size=size, load_right=False)
        count = len(sequence) if frames is None else int(frames)
        if count < 1:
            raise ValueError(f"{path}: frames must be >= 1, got {frames}")
        return cls(sequence, count)

    @property
    def cam0_from_left(self) -> np.ndarray:
        return self.sequence.cam0_from_left

    @property
    def loops(self) -> int:
        """How many times the sequence restarts from frame 0 (0 when it is long enough)."""
        return (self.frames - 1) // len(self.sequence)

    def __len__(self) -> int:
        return self.frames

    def read(self, index: int) -> np.ndarray:
        return self.sequence.frame(index % len(self.sequence)).left
