"""The KITTI odometry layout: calibration, timestamps, images, depth, and whole sequences.

Files of a sequence folder ``SEQ`` (what KITTI ships, and what ``dslam sim`` writes)::

    SEQ/calib.txt           P0..P3 (and optionally Tr, ...) as "KEY: 12 numbers", 3x4 row-major
    SEQ/times.txt           one timestamp (s) per frame
    SEQ/image_0, image_1    left / right grayscale PNGs 000000.png, 000001.png, ...
    SEQ/image_2, image_3    left / right colour PNGs
    SEQ/poses.txt           optional: world_from_cam0 per frame (KITTI poses format)
    SEQ/depth/NNNNNN.png    optional: z-depth of the left camera, KITTI uint16 encoding
    SEQ/world_from_origin.txt  optional: one 3x4 pose, where this sequence's world sits in a
                            common frame (the simulator's several robots share one world)

In the official layout ``ROOT/sequences/NN`` the poses live at ``ROOT/poses/NN.txt`` instead.

Readers raise :class:`KittiFormatError` (a ``ValueError``) naming the file and line of the first
bad entry, and ``FileNotFoundError`` naming the missing file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dslam.data.images import (
    ImageFileError,
    read_depth_png,
    read_image,
    write_depth_png,
    write_image,
)

__all__ = [
    "ImageFileError",
    "KittiFormatError",
    "read_calib",
    "read_depth_png",
    "read_image",
    "read_times",
    "write_calib",
    "write_depth_png",
    "write_image",
    "write_times",
]


class KittiFormatError(ValueError):
    """A KITTI text file that cannot be parsed; the message names the file and line."""


def _read_lines(path: Path, what: str) -> list[tuple[int, str]]:
    """Non-empty lines of a text file with their 1-based numbers."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} not found: {path}") from None
    except IsADirectoryError:
        raise KittiFormatError(f"{path}: is a directory, expected a {what}") from None
    except UnicodeDecodeError as err:
        raise KittiFormatError(f"{path}: not a text file ({err})") from None
    lines = [(number, line.strip()) for number, line in enumerate(text.splitlines(), start=1) if line.strip()]
    if not lines:
        raise KittiFormatError(f"{path}: empty {what}")
    return lines


def _parse_floats(path: Path, number: int, fields: list[str], expected: int | None = None) -> np.ndarray:
    if expected is not None and len(fields) != expected:
        raise KittiFormatError(f"{path}:{number}: expected {expected} numbers, found {len(fields)}")
    try:
        values = np.array([float(field) for field in fields], dtype=np.float64)
    except ValueError:
        raise KittiFormatError(f"{path}:{number}: not a number in {' '.join(fields)!r}") from None
    if not np.all(np.isfinite(values)):
        raise KittiFormatError(f"{path}:{number}: non-finite value (NaN or inf)")
    return values


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """Read a KITTI odometry ``calib.txt``: ``{"P0": (3, 4), "P1": ..., "Tr": ...}``.

    Two layouts are accepted: keyed lines ``KEY: 12 numbers`` (KITTI's), or bare lines of 12
    numbers (e.g. ``calib_P0_P1.txt``), named ``P0``, ``P1``, ... in order. Every value is a 3x4
    row-major matrix (float64).
    """
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    keyed: bool | None = None
    for number, line in _read_lines(path, "calibration file"):
        head, sep, rest = line.partition(":")
        is_keyed = bool(sep)
        if keyed is None:
            keyed = is_keyed
        elif keyed != is_keyed:
            raise KittiFormatError(f"{path}:{number}: mixes 'KEY: numbers' lines with bare lines of numbers")
        if is_keyed:
            key = head.strip()
            if not key or " " in key:
                raise KittiFormatError(f"{path}:{number}: bad key {head!r}")
            if key in out:
                raise KittiFormatError(f"{path}:{number}: key {key} given twice")
            fields = rest.split()
        else:
            key = f"P{len(out)}"
            fields = line.split()
        out[key] = _parse_floats(path, number, fields, expected=12).reshape(3, 4)
    return out


def write_calib(path: str | Path, projections: dict[str, np.ndarray]) -> Path:
    """Write ``{"P0": (3, 4), ...}`` as a KITTI ``calib.txt`` (``KEY: 12 x %.12e``); returns the path."""
    path = Path(path)
    if not projections:
        raise ValueError(f"{path}: no matrices to write")
    lines = []
    for key, matrix in projections.items():
        matrix = np.asarray(matrix, dtype=np.float64)
        if not key or any(c.isspace() for c in key) or ":" in key:
            raise ValueError(f"{path}: bad calibration key {key!r}")
        if matrix.shape != (3, 4):
            raise ValueError(f"{path}: {key} must be a (3, 4) matrix, got {matrix.shape}")
        if not np.all(np.isfinite(matrix)):
            raise ValueError(f"{path}: {key} has non-finite entries")
        lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in matrix.reshape(-1)))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def read_times(path: str | Path) -> np.ndarray:
    """Read a KITTI ``times.txt``: ``(N,) float64`` seconds, one per line, strictly increasing."""
    path = Path(path)
    lines = _read_lines(path, "timestamps file")
    times = np.array([_parse_floats(path, number, line.split(), expected=1)[0] for number, line in lines])
    steps = np.diff(times)
    if np.any(steps <= 0):
        bad = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise KittiFormatError(
            f"{path}:{lines[bad][0]}: timestamps must increase ({times[bad]:.6g} s after {times[bad - 1]:.6g} s)"
        )
    return times


def write_times(path: str | Path, times: np.ndarray) -> Path:
    """Write ``(N,)`` timestamps in seconds as a KITTI ``times.txt`` (``%.9e`` a line); returns the path."""
    path = Path(path)
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1 or times.size == 0:
        raise ValueError(f"{path}: times must be a non-empty 1-D array, got shape {times.shape}")
    if not np.all(np.isfinite(times)):
        raise ValueError(f"{path}: non-finite timestamps")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{t:.9e}\n" for t in times))
    return path
