"""The EuRoC MAV / ASL layout: a stereo pair undistorted and rectified, ground truth at image times.

Files read (what the EuRoC dataset ships; ``ROOT`` is the folder holding ``mav0/``, or ``mav0``
itself)::

    mav0/cam0/sensor.yaml    T_BS (body_from_cam, 4x4), resolution, intrinsics [fu, fv, cu, cv],
                             distortion_model radial-tangential, distortion_coefficients [k1, k2, p1, p2]
    mav0/cam0/data.csv       "timestamp [ns],filename" a line; images in mav0/cam0/data/
    mav0/cam1/...            the right camera, the same files
    mav0/state_groundtruth_estimate0/data.csv
                             optional: "time(ns),px,py,pz,qw,qx,qy,qz,...", world_from_body

**Rectification** (OpenCV): ``cv2.stereoRectify`` on the two cameras' intrinsics and distortion
with ``cam1_from_cam0 = inv(T_BS1) @ T_BS0`` (``CALIB_ZERO_DISPARITY``, ``alpha = 0``: only valid
pixels, the native size kept), then ``cv2.initUndistortRectifyMap`` / ``cv2.remap`` (bilinear).
The sequence's camera is the rectified left one (``P1``), its baseline ``-P2[0, 3] / P2[0, 0]``
(about 0.110 m for EuRoC). Frames are the stereo pairs with equal timestamps in both
``data.csv`` files; an image of one camera without its partner is left out (said in ``notes``).

**Ground truth** (when ``state_groundtruth_estimate0`` exists): the pose of the *rectified*
left camera, ``world_from_body(t) @ T_BS0 @ R1.T`` (``R1``: rectified_from_cam0 of
``stereoRectify``), so that it compares with the VO of the rectified images. At each image time
it is interpolated between the two ground-truth samples around it (translation linearly,
rotation by slerp; an exact sample is taken as is). **Frames outside the ground truth's time
span, or in a gap between samples longer than** ``max_gap_s`` **(0.1 s), are dropped** from the
sequence (images too), so that every frame has a pose; ``notes`` says how many and which.
``poses`` then hold these camera poses relative to the first kept frame's (the first is the
identity, as KITTI's).

Readers raise :class:`EurocFormatError` (a ``ValueError``) naming the file and line of the first
bad entry, and ``FileNotFoundError`` naming a missing file.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation, Slerp

from dslam.data.images import ImageFileError, read_image
from dslam.data.kitti import KittiSequence
from dslam.data.view import network_view
from dslam.geometry import PinholeCamera, se3_inverse

__all__ = [
    "EurocCamera",
    "EurocFormatError",
    "EurocSequence",
    "StereoRectification",
    "find_mav0",
    "interpolate_poses",
    "read_euroc_camera",
    "read_euroc_groundtruth",
    "read_euroc_images",
    "stereo_rectification",
]

#: Longest gap between two ground-truth samples a frame may be interpolated across (EuRoC: 200 Hz).
MAX_GAP_S = 0.1


class EurocFormatError(ValueError):
    """An EuRoC / ASL file that cannot be parsed; the message names the file (and line)."""


@dataclass(frozen=True)
class EurocCamera:
    """One camera's ``sensor.yaml``: ``body_from_cam`` (4, 4) = T_BS, ``size`` (width, height),
    ``K`` (3, 3), ``distortion`` (4,) radial-tangential ``[k1, k2, p1, p2]`` (OpenCV's order)."""

    path: Path
    body_from_cam: np.ndarray
    size: tuple[int, int]
    K: np.ndarray  # noqa: N815 - the usual name of the matrix
    distortion: np.ndarray


@dataclass(frozen=True, eq=False)
class StereoRectification:
    """OpenCV's rectification of a stereo pair.

    ``left_map`` / ``right_map``: ``initUndistortRectifyMap`` maps (x, y) for ``cv2.remap``;
    ``camera``: the rectified left intrinsics (from ``P1``); ``baseline_m``: ``-P2[0,3] / P2[0,0]``;
    ``rect_from_left`` / ``rect_from_right`` (3, 3): ``R1`` / ``R2`` (rectified from unrectified);
    ``P1``, ``P2`` (3, 4).
    """

    left_map: tuple[np.ndarray, np.ndarray]
    right_map: tuple[np.ndarray, np.ndarray]
    camera: PinholeCamera
    baseline_m: float
    rect_from_left: np.ndarray
    rect_from_right: np.ndarray
    P1: np.ndarray  # noqa: N815
    P2: np.ndarray  # noqa: N815

    def rectify(self, image: np.ndarray, side: str) -> np.ndarray:
        """``image`` of the ``"left"`` or ``"right"`` camera, undistorted and rectified (bilinear)."""
        map_x, map_y = self.left_map if side == "left" else self.right_map
        return cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _yaml(path: Path) -> dict:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"camera calibration not found: {path}") from None
    except UnicodeDecodeError as err:
        raise EurocFormatError(f"{path}: not a text file ({err})") from None
    # OpenCV's YAML files start with "%YAML:1.0", which is no YAML directive: blank it, keep the lines.
    lines = text.splitlines()
    if lines and lines[0].startswith("%YAML:"):
        lines[0] = "#" + lines[0]
    try:
        data = yaml.safe_load("\n".join(lines))
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise EurocFormatError(f"{where}: not valid YAML ({getattr(err, 'problem', None) or err})") from None
    if not isinstance(data, dict):
        raise EurocFormatError(f"{path}: expected a YAML mapping of keys, found {type(data).__name__}")
    return data


def _numbers(path: Path, data: dict, key: str, count: int) -> np.ndarray:
    if key not in data:
        raise EurocFormatError(f"{path}: no '{key}' key")
    value = data[key]
    if isinstance(value, dict):
        if "data" not in value:
            raise EurocFormatError(f"{path}: '{key}' has no 'data' list")
        value = value["data"]
    try:
        numbers = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise EurocFormatError(f"{path}: '{key}' must be a list of numbers, found {value!r}") from None
    if numbers.size != count:
        raise EurocFormatError(f"{path}: '{key}' must hold {count} numbers, found {numbers.size}")
    if not np.all(np.isfinite(numbers)):
        raise EurocFormatError(f"{path}: '{key}' has a non-finite value")
    return numbers


def read_euroc_camera(path: str | Path) -> EurocCamera:
    """Read a camera's ``sensor.yaml`` (see :class:`EurocCamera`); only the pinhole
    radial-tangential model is read (EuRoC's), any other is refused naming the file."""
    path = Path(path)
    data = _yaml(path)
    model = data.get("camera_model", "pinhole")
    if model != "pinhole":
        raise EurocFormatError(f"{path}: camera_model {model!r} is not supported (pinhole only)")
    distortion_model = data.get("distortion_model", "radial-tangential")
    if distortion_model not in ("radial-tangential", "radtan", "plumb_bob"):
        raise EurocFormatError(f"{path}: distortion_model {distortion_model!r} is not supported (radial-tangential only)")
    body_from_cam = _numbers(path, data, "T_BS", 16).reshape(4, 4)
    rotation = body_from_cam[:3, :3]
    if not np.allclose(body_from_cam[3], [0, 0, 0, 1]) or np.abs(rotation @ rotation.T - np.eye(3)).max() > 1e-4:
        raise EurocFormatError(f"{path}: T_BS is not a rigid transform (orthonormal rotation, last row 0 0 0 1)")
    width, height = (int(v) for v in _numbers(path, data, "resolution", 2))
    fu, fv, cu, cv = _numbers(path, data, "intrinsics", 4)
    if width <= 0 or height <= 0 or fu <= 0 or fv <= 0:
        raise EurocFormatError(f"{path}: resolution and focal lengths must be positive ({width}x{height}, fu {fu}, fv {fv})")
    distortion = _numbers(path, data, "distortion_coefficients", 4)
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])  # noqa: N806
    return EurocCamera(path, body_from_cam, (width, height), K, distortion)


def read_euroc_images(path: str | Path) -> tuple[np.ndarray, list[Path]]:
    """A camera's ``data.csv``: ``(timestamps_ns (N,) int64, image files)``, times increasing;
    files are in ``data/`` beside it (not checked here: :meth:`EurocSequence.open` leaves out the
    frames whose file is absent, saying so)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"image list not found: {path}") from None
    times: list[int] = []
    files: list[Path] = []
    folder = path.parent / "data"
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [field.strip() for field in line.split(",")]
        if len(fields) != 2:
            raise EurocFormatError(f"{path}:{number}: expected 'timestamp_ns,filename', found {line!r}")
        try:
            stamp = int(fields[0])
        except ValueError:
            raise EurocFormatError(f"{path}:{number}: timestamp {fields[0]!r} is not an integer (nanoseconds)") from None
        if times and stamp <= times[-1]:
            raise EurocFormatError(f"{path}:{number}: timestamps must increase ({stamp} after {times[-1]})")
        times.append(stamp)
        files.append(folder / fields[1])
    if not times:
        raise EurocFormatError(f"{path}: no images listed")
    return np.array(times, dtype=np.int64), files


def read_euroc_groundtruth(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``state_groundtruth_estimate0/data.csv``: ``(timestamps_ns (M,) int64, world_from_body
    (M, 4, 4))`` from the columns ``time, px, py, pz, qw, qx, qy, qz`` (further columns ignored)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"ground truth not found: {path}") from None
    times: list[int] = []
    rows: list[np.ndarray] = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split(",")
        if len(fields) < 8:
            raise EurocFormatError(f"{path}:{number}: expected at least 8 columns (time, p xyz, q wxyz), found {len(fields)}")
        try:
            stamp = int(fields[0])
            values = np.array([float(field) for field in fields[1:8]])
        except ValueError:
            raise EurocFormatError(f"{path}:{number}: not a number in {line[:80]!r}") from None
        if not np.all(np.isfinite(values)):
            raise EurocFormatError(f"{path}:{number}: non-finite value")
        norm = np.linalg.norm(values[3:7])
        if abs(norm - 1.0) > 1e-2:
            raise EurocFormatError(f"{path}:{number}: quaternion norm {norm:.4f} is not 1")
        if times and stamp <= times[-1]:
            raise EurocFormatError(f"{path}:{number}: timestamps must increase ({stamp} after {times[-1]})")
        times.append(stamp)
        rows.append(values)
    if len(times) < 2:
        raise EurocFormatError(f"{path}: fewer than 2 ground-truth poses")
    table = np.stack(rows)
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    qw, qx, qy, qz = table[:, 3], table[:, 4], table[:, 5], table[:, 6]
    poses[:, :3, :3] = Rotation.from_quat(np.stack([qx, qy, qz, qw], axis=1)).as_matrix()  # scalar last
    poses[:, :3, 3] = table[:, :3]
    return np.array(times, dtype=np.int64), poses


def interpolate_poses(times_ns: np.ndarray, poses: np.ndarray, query_ns: np.ndarray,
                      max_gap_s: float = MAX_GAP_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses at ``query_ns``: translation linear, rotation slerp between the samples around each.

    Returns ``(poses (Q, 4, 4), valid (Q,) bool, exact (Q,) bool)``: ``valid`` is False outside
    ``[times_ns[0], times_ns[-1]]`` or where the bracketing samples are more than ``max_gap_s``
    apart (those poses are the identity); ``exact`` where a sample has the query's time.
    """
    times_ns = np.asarray(times_ns, dtype=np.int64)
    query_ns = np.asarray(query_ns, dtype=np.int64)
    # Offsets from the first sample keep nanoseconds exact in float64 (1e9 s would not).
    t = (times_ns - times_ns[0]).astype(np.float64) * 1e-9
    q = (query_ns - times_ns[0]).astype(np.float64) * 1e-9
    inside = (query_ns >= times_ns[0]) & (query_ns <= times_ns[-1])
    upper = np.clip(np.searchsorted(times_ns, query_ns, side="left"), 1, len(times_ns) - 1)
    exact = inside & (times_ns[np.clip(np.searchsorted(times_ns, query_ns), 0, len(times_ns) - 1)] == query_ns)
    gap_ok = (t[upper] - t[upper - 1]) <= max_gap_s
    valid = inside & (gap_ok | exact)
    out = np.tile(np.eye(4), (len(query_ns), 1, 1))
    if valid.any():
        slerp = Slerp(t, Rotation.from_matrix(poses[:, :3, :3]))
        out[valid, :3, :3] = slerp(q[valid]).as_matrix()
        for axis in range(3):
            out[valid, axis, 3] = np.interp(q[valid], t, poses[:, axis, 3])
    return out, valid, exact


def stereo_rectification(left: EurocCamera, right: EurocCamera) -> StereoRectification:
    """OpenCV's rectification of two cameras of one body (see the module docstring)."""
    if left.size != right.size:
        raise EurocFormatError(f"{right.path}: resolution {right.size} differs from {left.path}'s {left.size}")
    right_from_left = se3_inverse(right.body_from_cam) @ left.body_from_cam
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(  # noqa: N806
        left.K, left.distortion, right.K, right.distortion, left.size,
        np.ascontiguousarray(right_from_left[:3, :3]), np.ascontiguousarray(right_from_left[:3, 3:4]),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
    )
    baseline = -P2[0, 3] / P2[0, 0]
    if not baseline > 0:
        raise EurocFormatError(f"{right.path}: the right camera is not to the right of {left.path}'s "
                               f"(rectified baseline {baseline:.4f} m)")
    maps = [cv2.initUndistortRectifyMap(cam.K, cam.distortion, R, P, cam.size, cv2.CV_32FC1)
            for cam, R, P in ((left, R1, P1), (right, R2, P2))]
    camera = PinholeCamera.from_K(P1[:, :3], width=left.size[0], height=left.size[1])
    return StereoRectification(tuple(maps[0]), tuple(maps[1]), camera, float(baseline), R1, R2, P1, P2)


def find_mav0(path: str | Path) -> Path | None:
    """The ``mav0`` folder of an ASL dataset folder (``path/mav0``, or ``path`` itself), or None."""
    path = Path(path)
    for candidate in (path / "mav0", path):
        if (candidate / "cam0" / "data.csv").is_file():
            return candidate
    return None


@dataclass(frozen=True, eq=False)
class EurocSequence(KittiSequence):
    """An EuRoC / ASL stereo sequence through the interface of :class:`~dslam.data.kitti.KittiSequence`
    (frames, ``camera``, ``baseline_m``, ``poses`` of the rectified left camera, ``timestamps_s``).

    Extra attributes: ``rectification`` (:class:`StereoRectification`), ``timestamps_ns`` (N,)
    int64, ``raw_size`` (width, height) of the files, ``groundtruth`` (the file or None),
    ``interpolated`` (N,) bool: frames whose pose was interpolated (not an exact sample).
    """

    rectification: StereoRectification | None = None
    timestamps_ns: np.ndarray | None = None
    raw_size: tuple[int, int] = (0, 0)
    groundtruth: Path | None = None
    interpolated: np.ndarray | None = None

    @classmethod
    def open(cls, path: str | Path, camera: str = "auto", size: tuple[int, int] | None = None,
             load_right: bool = True, load_depth: bool = False,
             max_gap_s: float = MAX_GAP_S) -> "EurocSequence":
        """Open an ASL folder (``ROOT`` with ``mav0/``, or ``mav0``); arguments as
        :meth:`KittiSequence.open` (``camera``: ``"auto"`` or ``"gray"``; EuRoC has no depth)."""
        root = Path(path)
        mav0 = find_mav0(root)
        if mav0 is None:
            raise FileNotFoundError(f"{root}: no mav0/cam0/data.csv (not an EuRoC / ASL folder)")
        if camera not in ("auto", "gray"):
            raise ValueError(f"{root}: EuRoC cameras are grey, camera must be 'auto' or 'gray', got {camera!r}")
        if load_depth:
            raise FileNotFoundError(f"{root}: EuRoC has no depth maps (open with load_depth=False)")
        notes: list[str] = []
        left_cam = read_euroc_camera(mav0 / "cam0" / "sensor.yaml")
        right_cam = read_euroc_camera(mav0 / "cam1" / "sensor.yaml")
        rect = stereo_rectification(left_cam, right_cam)
        stamps, left_files = read_euroc_images(mav0 / "cam0" / "data.csv")
        right_files: list[Path] | None = None
        right_list = mav0 / "cam1" / "data.csv"
        if load_right or right_list.is_file():
            right_stamps, right_all = read_euroc_images(right_list)
            common, left_rows, right_rows = np.intersect1d(stamps, right_stamps, assume_unique=True, return_indices=True)
            if common.size == 0:
                raise EurocFormatError(f"{right_list}: no timestamp in common with {mav0 / 'cam0' / 'data.csv'}")
            unpaired = len(stamps) + len(right_stamps) - 2 * common.size
            if unpaired:
                notes.append(f"{unpaired} images without a partner of the same time in the other camera left out")
            stamps = common
            left_files = [left_files[i] for i in left_rows]
            right_files = [right_all[i] for i in right_rows]
        present = np.array([f.is_file() and (right_files is None or r.is_file())
                            for f, r in zip(left_files, right_files or left_files)])
        if not present.any():
            raise FileNotFoundError(f"{mav0}: none of the images listed in cam0/data.csv (and cam1/data.csv) exists, "
                                    f"e.g. {left_files[0]}")
        if not present.all():
            first = int(np.flatnonzero(~present)[0])
            missing = left_files[first] if not left_files[first].is_file() else right_files[first]
            notes.append(f"{int((~present).sum())} listed frames whose image file is absent left out (first: {missing})")
            stamps = stamps[present]
            left_files = [f for f, k in zip(left_files, present) if k]
            if right_files is not None:
                right_files = [f for f, k in zip(right_files, present) if k]

        groundtruth = mav0 / "state_groundtruth_estimate0" / "data.csv"
        poses = interpolated = None
        if groundtruth.is_file():
            gt_times, world_from_body = read_euroc_groundtruth(groundtruth)
            world_from_body_at, valid, exact = interpolate_poses(gt_times, world_from_body, stamps, max_gap_s)
            if not valid.any():
                raise EurocFormatError(f"{groundtruth}: no image time within its span "
                                       f"({gt_times[0]}..{gt_times[-1]} ns) and gaps of at most {max_gap_s} s")
            if not valid.all():
                dropped = np.flatnonzero(~valid)
                notes.append(f"{dropped.size} frames outside the ground truth's span or gaps dropped "
                             f"(of {len(stamps)}; first at {int(stamps[dropped[0]])} ns)")
                keep = valid
                stamps = stamps[keep]
                left_files = [f for f, k in zip(left_files, keep) if k]
                if right_files is not None:
                    right_files = [f for f, k in zip(right_files, keep) if k]
                world_from_body_at, exact = world_from_body_at[keep], exact[keep]
            cam_from_rect = np.eye(4)
            cam_from_rect[:3, :3] = rect.rect_from_left.T
            world_from_cam = world_from_body_at @ left_cam.body_from_cam @ cam_from_rect
            poses = se3_inverse(world_from_cam[0]) @ world_from_cam
            interpolated = ~exact
            notes.append(f"ground truth {groundtruth}: pose of the rectified left camera (body pose @ T_BS @ R1^T) "
                         f"at {len(stamps)} image times, {int(exact.sum())} exact samples, {int((~exact).sum())} "
                         "interpolated (translation linear, rotation slerp)")
        native = rect.camera
        if size is not None:
            size = (int(size[0]), int(size[1]))
        view = None if size is None else network_view(native, size)
        return cls(
            path=root,
            name=(root.resolve().name if root.name in ("", ".", "mav0") else root.name),
            camera_kind="gray",
            camera=native if view is None else view.camera,
            native_camera=native,
            baseline_m=rect.baseline_m,
            cam0_from_left=np.eye(4),
            timestamps_s=stamps.astype(np.float64) * 1e-9,
            poses=poses,
            world_from_origin=None,
            size=size,
            left_files=tuple(left_files),
            right_files=None if (right_files is None or not load_right) else tuple(right_files),
            depth_files=None,
            view=view,
            layout="euroc",
            notes=tuple(notes),
            rectification=rect,
            timestamps_ns=stamps,
            raw_size=left_cam.size,
            groundtruth=groundtruth if poses is not None else None,
            interpolated=interpolated,
        )

    def _image(self, path: Path, side: str = "left") -> np.ndarray:
        image = read_image(path, gray=True)
        if (image.shape[1], image.shape[0]) != self.raw_size:
            raise ImageFileError(f"{path}: image is {image.shape[1]}x{image.shape[0]}, sensor.yaml says "
                                 f"{self.raw_size[0]}x{self.raw_size[1]}")
        rectified = cv2.cvtColor(self.rectification.rectify(image, side), cv2.COLOR_GRAY2RGB)
        return rectified if self.view is None else self.view.apply(rectified)
