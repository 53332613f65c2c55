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

import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from dslam.data.images import (
    ImageFileError,
    read_depth_png,
    read_image,
    write_depth_png,
    write_image,
)
from dslam.data.trajectory import read_kitti_poses
from dslam.data.view import ImageView, network_view
from dslam.geometry import PinholeCamera

__all__ = [
    "DEFAULT_FPS",
    "NETWORK_INPUT_SIZE",
    "CameraKind",
    "Frame",
    "ImageFileError",
    "KittiFormatError",
    "KittiSequence",
    "baseline_from_projections",
    "camera_centre_from_projection",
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
        first = line.split()[0] if line.split() else ""
        if not is_keyed and first and not _is_number(first):
            raise KittiFormatError(f"{path}:{number}: line starts with {first!r} but has no ':' after the key")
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
        matrix = _parse_floats(path, number, fields, expected=12).reshape(3, 4)
        if key.startswith("P") and not (matrix[0, 0] > 0 and matrix[1, 1] > 0 and abs(np.linalg.det(matrix[:, :3])) > 1e-12):
            raise KittiFormatError(
                f"{path}:{number}: {key} is not a camera projection matrix (fx = {matrix[0, 0]:g}, fy = {matrix[1, 1]:g}, "
                "its left 3x3 part must be invertible with positive focal lengths)"
            )
        out[key] = matrix
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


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


# --------------------------------------------------------------------------------------------
# Sequences

#: Frame rate assumed when a sequence has no ``times.txt`` (KITTI records at 10 Hz).
DEFAULT_FPS = 10.0
#: ``(width, height)`` at which images enter the networks.
NETWORK_INPUT_SIZE = (608, 160)

CameraKind = Literal["auto", "color", "gray"]

#: Image folders and calibration keys of the (left, right) pair of each camera kind.
_STEREO_PAIRS: dict[str, tuple[tuple[str, str], tuple[str, str]]] = {
    "color": (("image_2", "image_3"), ("P2", "P3")),
    "gray": (("image_0", "image_1"), ("P0", "P1")),
}


def camera_centre_from_projection(projection: np.ndarray) -> np.ndarray:
    """(3,) optical centre, in camera-0 coordinates, of a rectified KITTI camera with ``P = K [I | t]``.

    KITTI's rectified projections share camera 0's orientation, so ``t = K^-1 P[:, 3]`` is the
    translation ``cam_from_cam0`` and the centre is ``-t`` (e.g. P1: ``-P[0,3]/fx`` = 0.537 m right).
    """
    projection = np.asarray(projection, dtype=np.float64)
    return -np.linalg.solve(projection[:, :3], projection[:, 3])


def baseline_from_projections(left: np.ndarray, right: np.ndarray) -> float:
    """Stereo baseline (m): x distance from the left to the right optical centre, from the 3x4 P's.

    Each P carries its own offset from camera 0 (P2 sits 6 cm left of camera 0, P3 0.47 m right),
    so the baseline is the difference of the two centres, not ``-P_right[0,3]/fx`` alone.
    """
    return float(camera_centre_from_projection(right)[0] - camera_centre_from_projection(left)[0])


@dataclass(frozen=True, eq=False)
class Frame:
    """One stereo frame of a sequence, as :meth:`KittiSequence.frame` returns it.

    Fields
    ------
    index : int
        Frame number in the sequence, 0-based (the PNG file is ``{index:06d}.png``).
    timestamp_s : float
        Time of capture in seconds (from ``times.txt``, or ``index / 10`` without it).
    left : (H, W, 3) uint8
        Left image, RGB; a grayscale camera is expanded to three equal channels.
    right : (H, W, 3) uint8 or None
        Right image of the rectified pair (``None`` when the sequence was opened without it).
    depth_m : (H, W) float32 or None
        Z-depth of the left image in metres, 0 where unknown (only with ``load_depth=True``).
    camera : PinholeCamera
        Intrinsics of ``left`` (and ``right``) at their returned size.
    world_from_cam : (4, 4) float64 or None
        Ground-truth pose of camera 0 (KITTI's convention, see :attr:`KittiSequence.poses`), or
        ``None`` for a sequence without poses.
    """

    index: int
    timestamp_s: float
    left: np.ndarray
    right: np.ndarray | None
    depth_m: np.ndarray | None
    camera: PinholeCamera
    world_from_cam: np.ndarray | None


def _png_files(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.png"))


def _poses_file(seq: Path) -> Path | None:
    """``SEQ/poses.txt``, else the official layout's ``ROOT/poses/NN.txt`` for ``ROOT/sequences/NN``."""
    own = seq / "poses.txt"
    if own.is_file():
        return own
    if seq.parent.name == "sequences":
        official = seq.parent.parent / "poses" / f"{seq.name}.txt"
        if official.is_file():
            return official
    return None


def _choose_camera(seq: Path, camera: str, calib_path: Path, calib: dict[str, np.ndarray]) -> str:
    if camera not in ("auto", "color", "gray"):
        raise ValueError(f"camera must be 'auto', 'color' or 'gray', got {camera!r}")
    kinds = ("color", "gray") if camera == "auto" else (camera,)
    for kind in kinds:
        (left_dir, _), (left_key, right_key) = _STEREO_PAIRS[kind]
        if (seq / left_dir).is_dir():
            missing = [key for key in (left_key, right_key) if key not in calib]
            if missing:
                raise KittiFormatError(f"{calib_path}: no {' or '.join(missing)} for the {kind} camera ({left_dir})")
            return kind
    wanted = " or ".join(_STEREO_PAIRS[kind][0][0] for kind in kinds)
    raise FileNotFoundError(f"{seq}: no {wanted} folder of left images")


@dataclass(frozen=True, eq=False)
class KittiSequence:
    """A stereo sequence in the KITTI odometry layout, read frame by frame.

    Open it with :meth:`open`; ``len(seq)`` frames, ``seq.frame(i)`` or ``for frame in seq``
    give :class:`Frame` objects (images are read from disk on each call, nothing is cached).

    Attributes
    ----------
    path : Path
        The sequence folder.
    name : str
        Its folder name (``"06"`` for ``ROOT/sequences/06``).
    camera_kind : {"color", "gray"}
        Which stereo pair is read: ``image_2/3`` with P2/P3, or ``image_0/1`` with P0/P1.
    camera : PinholeCamera
        Left intrinsics at the returned image size (scaled from P when ``size`` is given).
    baseline_m : float
        Distance from the left to the right optical centre, from the calibration.
    cam0_from_left : (4, 4)
        Pose of the left camera in camera 0's frame (identity for gray; for KITTI's colour
        camera P2 a 6 cm shift); poses are those of camera 0, as KITTI publishes them.
    timestamps_s : (N,) float64
        Capture times in seconds.
    poses : (N, 4, 4) float64 or None
        Ground-truth ``world_from_cam`` of camera 0, or ``None`` when the sequence has none.
    world_from_origin : (4, 4) float64 or None
        Where this sequence's world frame sits in a frame shared by several sequences
        (``world_from_origin.txt``, written by the simulator), or ``None``.
    size : (width, height) or None
        The size frames are resized to, or ``None`` for the native size.
    native_camera : PinholeCamera
        Left intrinsics at the size of the files (``camera`` when ``size`` is None).
    left_files, right_files, depth_files : tuple of Path
        The PNG of each frame (``right_files`` / ``depth_files`` are None when not loaded).
    view : ImageView or None
        The crop and resize from ``native_camera`` to ``camera`` (:func:`dslam.data.view.network_view`),
        ``None`` at the native size.
    layout : str
        The folder's layout (``"kitti"`` here; see :mod:`dslam.data.sequence` for the others).
    notes : tuple of str
        What the reader did that a user should know (frames dropped, ground truth interpolated).
    """

    path: Path
    name: str
    camera_kind: str
    camera: PinholeCamera
    native_camera: PinholeCamera
    baseline_m: float
    cam0_from_left: np.ndarray
    timestamps_s: np.ndarray
    poses: np.ndarray | None
    world_from_origin: np.ndarray | None
    size: tuple[int, int] | None
    left_files: tuple[Path, ...]
    right_files: tuple[Path, ...] | None
    depth_files: tuple[Path, ...] | None
    view: ImageView | None = None
    layout: str = "kitti"
    notes: tuple[str, ...] = ()

    @classmethod
    def open(
        cls,
        path: str | Path,
        camera: CameraKind = "auto",
        size: tuple[int, int] | None = None,
        load_right: bool = True,
        load_depth: bool = False,
    ) -> "KittiSequence":
        """Open a sequence folder (checks the files; reads calibration, times and poses).

        ``path`` is ``ROOT/sequences/NN`` of the official layout (poses at ``ROOT/poses/NN.txt``)
        or a folder with its own ``poses.txt``; poses are optional. ``camera="auto"`` takes the
        colour pair when ``image_2`` exists, else the gray pair. ``size=(width, height)`` resizes
        every image (area interpolation when shrinking) and depth map (nearest) and scales the
        intrinsics to match, through :func:`dslam.data.view.network_view` (a camera of another
        shape than KITTI's is first cropped to it); :data:`NETWORK_INPUT_SIZE` is the networks' size. Without
        ``times.txt`` the frames are taken to be 10 Hz, with a warning.

        Raises ``FileNotFoundError`` for a missing folder, calibration or image folder, and
        :class:`KittiFormatError` for malformed files or counts of images, poses and times
        that disagree.
        """
        seq = Path(path)
        if not seq.is_dir():
            raise FileNotFoundError(f"sequence folder not found: {seq}")
        if size is not None:
            size = (int(size[0]), int(size[1]))
            if size[0] <= 0 or size[1] <= 0:
                raise ValueError(f"size must be positive (width, height), got {size}")
        calib_path = seq / "calib.txt"
        if not calib_path.is_file():
            raise FileNotFoundError(f"{seq}: calibration file calib.txt not found (it is required)")
        calib = read_calib(calib_path)
        kind = _choose_camera(seq, camera, calib_path, calib)
        (left_dir, right_dir), (left_key, right_key) = _STEREO_PAIRS[kind]

        counts: dict[str, int] = {}
        left_files = _png_files(seq / left_dir)
        if not left_files:
            raise FileNotFoundError(f"{seq / left_dir}: no PNG images")
        counts[f"{left_dir}/"] = len(left_files)
        right_files = None
        if load_right:
            if not (seq / right_dir).is_dir():
                raise FileNotFoundError(f"{seq}: no {right_dir} folder of right images (open with load_right=False)")
            right_files = _png_files(seq / right_dir)
            counts[f"{right_dir}/"] = len(right_files)
        depth_files = None
        if load_depth:
            if not (seq / "depth").is_dir():
                raise FileNotFoundError(f"{seq}: no depth folder (open with load_depth=False)")
            depth_files = _png_files(seq / "depth")
            counts["depth/"] = len(depth_files)

        poses_path = _poses_file(seq)
        poses = read_kitti_poses(poses_path).poses if poses_path is not None else None
        if poses is not None:
            counts[str(poses_path)] = len(poses)
        times_path = seq / "times.txt"
        if times_path.is_file():
            timestamps = read_times(times_path)
            counts[str(times_path)] = len(timestamps)
        else:
            warnings.warn(f"{seq}: no times.txt, assuming {DEFAULT_FPS:g} Hz", stacklevel=2)
            timestamps = np.arange(len(left_files)) / DEFAULT_FPS
        if len(set(counts.values())) > 1:
            listed = ", ".join(f"{where}: {n}" for where, n in counts.items())
            raise KittiFormatError(f"{seq}: frame counts differ ({listed})")
        for files in (right_files, depth_files):
            if files is not None:
                _check_same_names(left_files, files)

        world_from_origin = None
        origin_path = seq / "world_from_origin.txt"
        if origin_path.is_file():
            origin = read_kitti_poses(origin_path).poses
            if len(origin) != 1:
                raise KittiFormatError(f"{origin_path}: expected one pose, found {len(origin)}")
            world_from_origin = origin[0]

        first = read_image(left_files[0])
        native = PinholeCamera.from_K(calib[left_key][:, :3], width=first.shape[1], height=first.shape[0])
        cam0_from_left = np.eye(4)
        cam0_from_left[:3, 3] = camera_centre_from_projection(calib[left_key])
        view = None if size is None else network_view(native, size)
        return cls(
            path=seq,
            name=seq.resolve().name if seq.name in ("", ".") else seq.name,
            camera_kind=kind,
            camera=native if view is None else view.camera,
            native_camera=native,
            baseline_m=baseline_from_projections(calib[left_key], calib[right_key]),
            cam0_from_left=cam0_from_left,
            timestamps_s=timestamps,
            poses=poses,
            world_from_origin=world_from_origin,
            size=size,
            left_files=tuple(left_files),
            right_files=None if right_files is None else tuple(right_files),
            depth_files=None if depth_files is None else tuple(depth_files),
            view=view,
        )

    def __len__(self) -> int:
        return len(self.left_files)

    def __iter__(self) -> Iterator[Frame]:
        for index in range(len(self)):
            yield self.frame(index)

    def _image(self, path: Path, side: str = "left") -> np.ndarray:
        """The ``side`` (``"left"`` / ``"right"``) image file as the sequence delivers it."""
        image = read_image(path)
        native = self.native_camera
        if image.shape[:2] != (native.height, native.width):
            raise ImageFileError(
                f"{path}: image is {image.shape[1]}x{image.shape[0]}, the sequence's first is "
                f"{native.width}x{native.height}"
            )
        return image if self.view is None else self.view.apply(image)

    def _depth(self, path: Path) -> np.ndarray:
        depth = read_depth_png(path)
        return depth if self.view is None else self.view.apply_depth(depth)

    def frame(self, index: int) -> Frame:
        """Frame ``index`` (negative counts from the end), read from disk; see :class:`Frame`."""
        count = len(self)
        if not -count <= index < count:
            raise IndexError(f"frame {index} out of range for {self.name} ({count} frames)")
        index = int(index) % count
        depth = None
        if self.depth_files is not None and self.depth_files[index] is not None:
            depth = self._depth(self.depth_files[index])
        return Frame(
            index=index,
            timestamp_s=float(self.timestamps_s[index]),
            left=self._image(self.left_files[index]),
            right=None if self.right_files is None else self._image(self.right_files[index], "right"),
            depth_m=depth,
            camera=self.camera,
            world_from_cam=None if self.poses is None else self.poses[index],
        )


def _check_same_names(left_files: list[Path], other_files: list[Path]) -> None:
    for left, other in zip(left_files, other_files):
        if left.name != other.name:
            raise KittiFormatError(
                f"{other.parent}: file {other.name} where {left.name} was expected (as in {left.parent})"
            )
