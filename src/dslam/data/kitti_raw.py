"""The KITTI raw layout: one drive of rectified stereo, its calibration, times, GPS/IMU and lidar depth.

Files read (as KITTI raw ships them; ``DATE`` is e.g. ``2011_09_26``)::

    DATE/calib_cam_to_cam.txt            "KEY: numbers": P_rect_00..03 (3x4), R_rect_00, S_rect_xx, ...
    DATE/calib_velo_to_cam.txt           R (3x3), T (3): cam0_from_velo       (for the oxts poses)
    DATE/calib_imu_to_velo.txt           R, T: velo_from_imu                  (for the oxts poses)
    DATE/DATE_drive_XXXX_sync/image_02/data/NNNNNNNNNN.png   left colour (image_00: left grey)
    DATE/DATE_drive_XXXX_sync/image_03/data/...              right colour (image_01: right grey)
    DATE/DATE_drive_XXXX_sync/image_02/timestamps.txt        "YYYY-MM-DD HH:MM:SS.fffffffff" a line
    DATE/DATE_drive_XXXX_sync/oxts/data/NNNNNNNNNN.txt       optional: lat lon alt roll pitch yaw ...
    DATE/DATE_drive_XXXX_sync/proj_depth/*/image_02/NNNNNNNNNN.{png,npz}
                                         optional: lidar depth projected into image_02 (KITTI
                                         depth-completion PNGs, uint16 / 256; or PackNet-SfM's
                                         .npz with 'velodyne_depth' in metres)

The images are already rectified: the camera is ``P_rect_02`` (``P_rect_00`` for grey), the
baseline the distance between the optical centres of ``P_rect_02`` and ``P_rect_03``
(:func:`dslam.data.kitti.baseline_from_projections`, 0.532 m for 2011_09_26), and
``cam0_from_left`` the left camera's offset from rectified camera 0, as in the odometry layout.
Times are ``image_02/timestamps.txt`` in seconds since the Unix epoch (UTC), the line of each
image's number (``0000000005.png``: the 6th line), so a drive cut to a few frames keeps its times.

**Ground truth** from the oxts when every frame has one: the IMU pose of each frame from its
latitude, longitude, altitude, roll, pitch and yaw (KITTI's devkit: Mercator projection scaled by
the first frame's latitude, ``R = Rz(yaw) Ry(pitch) Rx(roll)``), carried to rectified camera 0
through ``calib_imu_to_velo``, ``calib_velo_to_cam`` and ``R_rect_00``; the first frame is the
identity, as in KITTI odometry's ``poses/NN.txt``. GPS/IMU poses are good to a few centimetres.

Readers raise :class:`~dslam.data.kitti.KittiFormatError` naming the file and line.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from dslam.data.images import read_depth_png, read_image
from dslam.data.kitti import (
    KittiFormatError,
    KittiSequence,
    _parse_floats,
    _read_lines,
    baseline_from_projections,
    camera_centre_from_projection,
)
from dslam.data.view import network_view
from dslam.geometry import PinholeCamera, se3_inverse

__all__ = ["KittiRawSequence", "find_drive", "oxts_poses", "read_raw_calib", "read_raw_timestamps"]

#: Earth radius of KITTI's devkit (convertOxtsToPose.m), metres.
EARTH_RADIUS_M = 6378137.0

#: Image folders and projection keys of the (left, right) pair of each camera kind.
_PAIRS = {"color": (("image_02", "image_03"), ("P_rect_02", "P_rect_03")),
          "gray": (("image_00", "image_01"), ("P_rect_00", "P_rect_01"))}


def read_raw_calib(path: str | Path) -> dict[str, np.ndarray]:
    """A KITTI raw calibration file (``calib_cam_to_cam.txt``, ``calib_velo_to_cam.txt``, ...):
    ``{key: float64 array}`` for every numeric ``KEY: numbers`` line; ``P_rect_xx`` come as (3, 4),
    ``R_rect_xx`` and ``R`` as (3, 3). Non-numeric lines (``calib_time: 09-Jan-2012 ...``) are skipped."""
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    for number, line in _read_lines(path, "calibration file"):
        key, sep, rest = line.partition(":")
        if not sep:
            raise KittiFormatError(f"{path}:{number}: expected 'KEY: numbers', found {line[:60]!r}")
        key = key.strip()
        if key == "calib_time":
            continue
        values = _parse_floats(path, number, rest.split())
        shape = {12: (3, 4), 9: (3, 3)}.get(values.size) if key.startswith(("P_rect", "R_rect", "R")) else None
        if key.startswith("P_rect") and values.size != 12:
            raise KittiFormatError(f"{path}:{number}: {key} must hold 12 numbers, found {values.size}")
        if key.startswith("R") and values.size != 9:
            raise KittiFormatError(f"{path}:{number}: {key} must hold 9 numbers, found {values.size}")
        out[key] = values.reshape(shape) if shape else values
    return out


def read_raw_timestamps(path: str | Path) -> np.ndarray:
    """A raw ``timestamps.txt`` (``YYYY-MM-DD HH:MM:SS.fffffffff`` a line) as ``(N,)`` float64
    seconds since the Unix epoch, strictly increasing."""
    path = Path(path)
    stamps = []
    for number, line in _read_lines(path, "timestamps file"):
        try:
            stamp = np.datetime64(line.replace(" ", "T"), "ns")
        except ValueError:
            raise KittiFormatError(f"{path}:{number}: not a 'YYYY-MM-DD HH:MM:SS.fff' time: {line!r}") from None
        stamps.append(stamp.astype(np.int64))
        if len(stamps) > 1 and stamps[-1] <= stamps[-2]:
            raise KittiFormatError(f"{path}:{number}: timestamps must increase ({line} after the line before)")
    return np.array(stamps, dtype=np.int64).astype(np.float64) * 1e-9


def _rigid(path: Path, calib: dict[str, np.ndarray]) -> np.ndarray:
    if "R" not in calib or "T" not in calib or calib["T"].size != 3:
        raise KittiFormatError(f"{path}: needs 'R: 9 numbers' and 'T: 3 numbers'")
    out = np.eye(4)
    out[:3, :3] = calib["R"]
    out[:3, 3] = calib["T"]
    return out


def oxts_poses(oxts_files: list[Path], imu_from_cam0: np.ndarray) -> np.ndarray:
    """``(N, 4, 4)`` world_from_cam0 of rectified camera 0 from one oxts file per frame (see the
    module docstring); the first pose is the identity."""
    rows = []
    for path in oxts_files:
        lines = _read_lines(path, "oxts file")
        number, line = lines[0]
        fields = line.split()
        if len(fields) < 6:
            raise KittiFormatError(f"{path}:{number}: expected at least 6 numbers (lat lon alt roll pitch yaw), found {len(fields)}")
        rows.append(_parse_floats(path, number, fields[:6]))
    table = np.stack(rows)
    lat, lon, alt = table[:, 0], table[:, 1], table[:, 2]
    scale = np.cos(np.deg2rad(lat[0]))
    world_from_imu = np.tile(np.eye(4), (len(table), 1, 1))
    world_from_imu[:, 0, 3] = scale * EARTH_RADIUS_M * np.deg2rad(lon)
    world_from_imu[:, 1, 3] = scale * EARTH_RADIUS_M * np.log(np.tan(np.deg2rad(90.0 + lat) / 2.0))
    world_from_imu[:, 2, 3] = alt
    # Extrinsic x, y, z: R = Rz(yaw) @ Ry(pitch) @ Rx(roll).
    world_from_imu[:, :3, :3] = Rotation.from_euler("xyz", table[:, 3:6]).as_matrix()
    world_from_cam0 = world_from_imu @ imu_from_cam0
    return se3_inverse(world_from_cam0[0]) @ world_from_cam0


def find_drive(path: str | Path) -> Path | None:
    """The ``*_drive_*_sync`` folder of ``path`` (the drive itself, or a folder holding one drive
    at most two levels down), or None."""
    path = Path(path)
    if (path.parent / "calib_cam_to_cam.txt").is_file() and any((path / d).is_dir() for d in ("image_02", "image_00")):
        return path
    drives = sorted(p for p in list(path.glob("*_drive_*")) + list(path.glob("*/*_drive_*")) if p.is_dir()
                    and (p.parent / "calib_cam_to_cam.txt").is_file())
    return drives[0] if len(drives) == 1 else None


def _depth_files(drive: Path, image_dir: str, left_files: list[Path]) -> list[Path | None]:
    for folder in sorted((drive / "proj_depth").glob(f"*/{image_dir}")):
        by_stem = {p.stem: p for p in list(folder.glob("*.png")) + list(folder.glob("*.npz"))}
        if by_stem:
            return [by_stem.get(f.stem) for f in left_files]
    raise FileNotFoundError(f"{drive}: no lidar depth in proj_depth/*/{image_dir}/ (open with load_depth=False)")


@dataclass(frozen=True, eq=False)
class KittiRawSequence(KittiSequence):
    """One KITTI raw drive through the interface of :class:`~dslam.data.kitti.KittiSequence`.

    ``depth_files`` may hold ``None`` for frames without lidar depth (the depth-completion
    ground truth skips each drive's first and last 5 frames): their ``Frame.depth_m`` is None.
    Extra attribute: ``drive`` (the drive folder), ``oxts`` (whether poses came from the oxts).
    """

    drive: Path | None = None
    oxts: bool = False

    @classmethod
    def open(cls, path: str | Path, camera: str = "auto", size: tuple[int, int] | None = None,
             load_right: bool = True, load_depth: bool = False) -> "KittiRawSequence":
        """Open a drive (``DATE/DATE_drive_XXXX_sync``, or a folder holding exactly one); arguments
        as :meth:`KittiSequence.open`."""
        drive = find_drive(path)
        if drive is None:
            raise FileNotFoundError(f"{path}: no KITTI raw drive (DATE/DATE_drive_XXXX_sync with "
                                    "DATE/calib_cam_to_cam.txt beside it)")
        if camera not in ("auto", "color", "gray"):
            raise ValueError(f"camera must be 'auto', 'color' or 'gray', got {camera!r}")
        kind = camera if camera != "auto" else ("color" if (drive / "image_02").is_dir() else "gray")
        (left_dir, right_dir), (left_key, right_key) = _PAIRS[kind]
        calib_path = drive.parent / "calib_cam_to_cam.txt"
        calib = read_raw_calib(calib_path)
        for key in (left_key, right_key, "R_rect_00"):
            if key not in calib:
                raise KittiFormatError(f"{calib_path}: no {key}")
        left_files = sorted((drive / left_dir / "data").glob("*.png"))
        if not left_files:
            raise FileNotFoundError(f"{drive / left_dir / 'data'}: no PNG images")
        counts = {f"{left_dir}/data": len(left_files)}
        right_files = None
        if load_right:
            right_files = sorted((drive / right_dir / "data").glob("*.png"))
            counts[f"{right_dir}/data"] = len(right_files)
            for left, right in zip(left_files, right_files):
                if left.name != right.name:
                    raise KittiFormatError(f"{drive / right_dir / 'data'}: file {right.name} where {left.name} was expected")
        times_path = drive / left_dir / "timestamps.txt"
        if not times_path.is_file():
            raise FileNotFoundError(f"{drive}: {left_dir}/timestamps.txt not found (it is required)")
        all_times = read_raw_timestamps(times_path)
        # A frame's file is named by its line in timestamps.txt (0000000005.png: the 6th line).
        try:
            numbers = np.array([int(f.stem) for f in left_files])
        except ValueError:
            bad = next(f for f in left_files if not f.stem.isdigit())
            raise KittiFormatError(f"{bad}: KITTI raw images are named by frame number (0000000005.png)") from None
        if numbers.max() >= len(all_times):
            bad = left_files[int(np.argmax(numbers))]
            raise KittiFormatError(f"{times_path}: {len(all_times)} times, but there is an image {bad.name}")
        timestamps = all_times[numbers]
        if len(set(counts.values())) > 1:
            listed = ", ".join(f"{where}: {n}" for where, n in counts.items())
            raise KittiFormatError(f"{drive}: frame counts differ ({listed})")

        notes = []
        poses = None
        oxts_files = [drive / "oxts" / "data" / f"{f.stem}.txt" for f in left_files]
        velo_path, imu_path = drive.parent / "calib_velo_to_cam.txt", drive.parent / "calib_imu_to_velo.txt"
        has_oxts = all(f.is_file() for f in oxts_files) and velo_path.is_file() and imu_path.is_file()
        if has_oxts:
            cam0_from_velo = _rigid(velo_path, read_raw_calib(velo_path))
            velo_from_imu = _rigid(imu_path, read_raw_calib(imu_path))
            rect0_from_cam0 = np.eye(4)
            rect0_from_cam0[:3, :3] = calib["R_rect_00"]
            poses = oxts_poses(oxts_files, se3_inverse(rect0_from_cam0 @ cam0_from_velo @ velo_from_imu))
            notes.append(f"poses of rectified camera 0 from the oxts GPS/IMU ({drive / 'oxts'}), first the identity")
        elif (drive / "oxts").is_dir():
            notes.append(f"{drive / 'oxts'}: not every frame has an oxts file, or a calib_*_to_*.txt is missing: no poses")

        depth_files = _depth_files(drive, left_dir, left_files) if load_depth else None
        first = read_image(left_files[0])
        native = PinholeCamera.from_K(calib[left_key][:, :3], width=first.shape[1], height=first.shape[0])
        if size is not None:
            size = (int(size[0]), int(size[1]))
        view = None if size is None else network_view(native, size)
        cam0_from_left = np.eye(4)
        cam0_from_left[:3, 3] = camera_centre_from_projection(calib[left_key])
        return cls(
            path=drive, name=drive.name, camera_kind=kind,
            camera=native if view is None else view.camera, native_camera=native,
            baseline_m=baseline_from_projections(calib[left_key], calib[right_key]),
            cam0_from_left=cam0_from_left, timestamps_s=timestamps, poses=poses, world_from_origin=None,
            size=size, left_files=tuple(left_files),
            right_files=None if right_files is None else tuple(right_files),
            depth_files=None if depth_files is None else tuple(depth_files),
            view=view, layout="kitti-raw", notes=tuple(notes), drive=drive, oxts=has_oxts,
        )

    def _depth(self, path: Path) -> np.ndarray:
        if path.suffix == ".npz":
            try:
                with np.load(path) as archive:
                    if "velodyne_depth" not in archive:
                        raise KittiFormatError(f"{path}: no 'velodyne_depth' array (found {sorted(archive.files)})")
                    depth = np.asarray(archive["velodyne_depth"], dtype=np.float32)
            except (OSError, ValueError) as err:
                if isinstance(err, KittiFormatError):
                    raise
                raise KittiFormatError(f"{path}: not a readable .npz ({err})") from None
        else:
            depth = read_depth_png(path)
        native = self.native_camera
        if depth.shape != (native.height, native.width):
            raise KittiFormatError(f"{path}: depth is {depth.shape[1]}x{depth.shape[0]}, the images "
                                   f"{native.width}x{native.height}")
        return depth if self.view is None else self.view.apply_depth(depth)
