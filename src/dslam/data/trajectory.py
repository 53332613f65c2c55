"""Trajectory files: KITTI and TUM formats, read and written.

* KITTI: one pose a line, the 12 numbers of the 3x4 row-major ``world_from_cam`` matrix.
  Some tools write a leading frame index (13 numbers a line); :func:`read_kitti_poses` accepts
  both and returns the indices it found.
* TUM: ``timestamp tx ty tz qx qy qz qw`` a line (quaternion scalar last), ``#`` comments.

Readers raise :class:`TrajectoryFormatError` naming the file and line of the first bad entry.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "Trajectory",
    "TrajectoryFormatError",
    "read_kitti_poses",
    "read_trajectory",
    "read_tum",
    "write_kitti_poses",
    "write_tum",
]


class TrajectoryFormatError(ValueError):
    """A trajectory file that cannot be parsed; the message names the file and line."""


@dataclass(frozen=True)
class Trajectory:
    """Poses ``world_from_cam`` (N, 4, 4) with optional timestamps (N,) in seconds and frame indices (N,)."""

    poses: np.ndarray
    timestamps: np.ndarray | None = None
    frame_indices: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions_xyz(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame."""
        return self.poses[:, :3, 3]


def _rows(path: Path) -> list[tuple[int, list[str]]]:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"trajectory file not found: {path}") from None
    except UnicodeDecodeError as err:
        raise TrajectoryFormatError(f"{path}: not a text file ({err})") from None
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            rows.append((number, stripped.replace(",", " ").split()))
    if not rows:
        raise TrajectoryFormatError(f"{path}: no poses in the file")
    return rows


def _floats(path: Path, number: int, fields: list[str]) -> np.ndarray:
    try:
        values = np.array([float(f) for f in fields])
    except ValueError:
        raise TrajectoryFormatError(f"{path}:{number}: not a number in {' '.join(fields)!r}") from None
    if not np.all(np.isfinite(values)):
        raise TrajectoryFormatError(f"{path}:{number}: non-finite value (NaN or inf)")
    return values


def _check_rotations(path: Path, poses: np.ndarray, lines: list[int], atol: float = 1e-3) -> None:
    rot = poses[:, :3, :3]
    err = np.abs(rot @ np.swapaxes(rot, 1, 2) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero(err > atol)
    if bad.size:
        raise TrajectoryFormatError(
            f"{path}:{lines[bad[0]]}: rotation is not orthonormal (|R R^T - I| = {err[bad[0]]:.2g})"
        )


def read_kitti_poses(path: str | Path) -> Trajectory:
    """Read a KITTI poses file (12 numbers a line, or 13 with a leading frame index)."""
    path = Path(path)
    rows = _rows(path)
    width = len(rows[0][1])
    if width not in (12, 13):
        raise TrajectoryFormatError(
            f"{path}:{rows[0][0]}: expected 12 numbers (3x4 pose) or 13 (index + pose), found {width}"
        )
    values = []
    for number, fields in rows:
        if len(fields) != width:
            raise TrajectoryFormatError(f"{path}:{number}: expected {width} numbers, found {len(fields)}")
        values.append(_floats(path, number, fields))
    table = np.stack(values)
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :4] = table[:, -12:].reshape(-1, 3, 4)
    _check_rotations(path, poses, [n for n, _ in rows])
    indices = None
    if width == 13:
        indices = table[:, 0]
        if not np.allclose(indices, np.round(indices)):
            raise TrajectoryFormatError(f"{path}: 13 columns but the first is not an integer frame index")
        indices = indices.astype(np.int64)
    return Trajectory(poses=poses, frame_indices=indices)


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory (``t tx ty tz qx qy qz qw``)."""
    path = Path(path)
    rows = _rows(path)
    values = []
    for number, fields in rows:
        if len(fields) != 8:
            raise TrajectoryFormatError(f"{path}:{number}: TUM lines hold 8 numbers, found {len(fields)}")
        values.append(_floats(path, number, fields))
    table = np.stack(values)
    quat_xyzw = table[:, 4:8]
    norms = np.linalg.norm(quat_xyzw, axis=1)
    if np.any(norms < 1e-6):
        bad = int(np.flatnonzero(norms < 1e-6)[0])
        raise TrajectoryFormatError(f"{path}:{rows[bad][0]}: zero quaternion")
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(quat_xyzw / norms[:, None]).as_matrix()
    poses[:, :3, 3] = table[:, 1:4]
    return Trajectory(poses=poses, timestamps=table[:, 0])


def read_trajectory(path: str | Path, fmt: str = "auto") -> Trajectory:
    """Read a KITTI or TUM file; ``fmt='auto'`` decides by the number of columns (8: TUM)."""
    path = Path(path)
    if fmt == "auto":
        first = _rows(path)[0][1]
        fmt = "tum" if len(first) == 8 else "kitti"
    if fmt == "kitti":
        return read_kitti_poses(path)
    if fmt == "tum":
        return read_tum(path)
    raise ValueError(f"unknown trajectory format {fmt!r} (expected auto, kitti or tum)")


def write_kitti_poses(path: str | Path, poses: np.ndarray, frame_indices: np.ndarray | None = None) -> Path:
    """Write (N, 4, 4) poses in KITTI format, optionally with a leading frame index column."""
    path = Path(path)
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4), got {poses.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as out:
        for i, pose in enumerate(poses):
            prefix = f"{int(frame_indices[i])} " if frame_indices is not None else ""
            out.write(prefix + " ".join(f"{v:.9e}" for v in pose[:3, :4].reshape(-1)) + "\n")
    return path


def write_tum(path: str | Path, poses: np.ndarray, timestamps: np.ndarray) -> Path:
    """Write (N, 4, 4) poses with (N,) timestamps in TUM format."""
    path = Path(path)
    poses = np.asarray(poses, dtype=float)
    timestamps = np.asarray(timestamps, dtype=float)
    if len(timestamps) != len(poses):
        raise ValueError(f"{len(poses)} poses but {len(timestamps)} timestamps")
    quat_xyzw = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as out:
        out.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, pose, q in zip(timestamps, poses, quat_xyzw):
            out.write(" ".join(f"{v:.9f}" for v in (t, *pose[:3, 3], *q)) + "\n")
    return path
