"""One door to every sequence layout: :func:`open_sequence` detects the folder's layout and opens it.

Layouts (``layout=`` or detected from the files):

* ``kitti``: the KITTI odometry layout and what ``dslam sim`` and ``dslam data import`` write
  (``calib.txt`` in the folder): :class:`dslam.data.kitti.KittiSequence`.
* ``euroc``: the EuRoC MAV / ASL layout (``mav0/cam0/data.csv``, or the ``mav0`` folder itself):
  :class:`dslam.data.euroc.EurocSequence`, undistorted and rectified.
* ``kitti-raw``: a KITTI raw drive (``DATE/DATE_drive_XXXX_sync`` with
  ``DATE/calib_cam_to_cam.txt``, or a folder holding exactly one such drive):
  :class:`dslam.data.kitti_raw.KittiRawSequence`.

All three return the same interface (:class:`~dslam.data.kitti.KittiSequence` and its
subclasses): ``len(seq)``, ``seq.frame(i)`` -> :class:`~dslam.data.kitti.Frame`, ``camera``,
``native_camera``, ``view``, ``baseline_m``, ``cam0_from_left``, ``timestamps_s``, ``poses``
(or None), ``layout`` and ``notes``. ``size=(width, height)`` gives every frame as the networks
take it (:func:`dslam.data.view.network_view`: cropped to their view, resized, intrinsics
to match). A folder of none of these layouts raises :class:`UnknownLayoutError`.
"""
from __future__ import annotations

from pathlib import Path

from dslam.data.kitti import CameraKind, KittiSequence

__all__ = ["LAYOUTS", "UnknownLayoutError", "camera_height_of", "detect_layout", "open_sequence"]

LAYOUTS = ("kitti", "euroc", "kitti-raw")


class UnknownLayoutError(ValueError):
    """A folder that is none of the sequence layouts; the message says what was looked for."""


def detect_layout(path: str | Path) -> str:
    """``"kitti"``, ``"euroc"`` or ``"kitti-raw"`` for a sequence folder (see the module docstring)."""
    from dslam.data.euroc import find_mav0
    from dslam.data.kitti_raw import find_drive

    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"sequence folder not found: {path}")
    if (path / "calib.txt").is_file():
        return "kitti"
    if find_mav0(path) is not None:
        return "euroc"
    if find_drive(path) is not None:
        return "kitti-raw"
    raise UnknownLayoutError(
        f"{path}: not a sequence folder of a known layout: no calib.txt (KITTI odometry layout), no "
        "mav0/cam0/data.csv (EuRoC / ASL), no DATE_drive_XXXX_sync folder with calib_cam_to_cam.txt beside it "
        "(KITTI raw); a ROS bag is imported first with 'dslam data import'"
    )


def open_sequence(path: str | Path, layout: str = "auto", camera: CameraKind = "auto",
                  size: tuple[int, int] | None = None, load_right: bool = True,
                  load_depth: bool = False) -> KittiSequence:
    """Open a sequence folder of any layout (``layout="auto"`` detects it); the other arguments
    are those of :meth:`dslam.data.kitti.KittiSequence.open`."""
    if layout == "auto":
        layout = detect_layout(path)
    if layout == "kitti":
        return KittiSequence.open(path, camera=camera, size=size, load_right=load_right, load_depth=load_depth)
    if layout == "euroc":
        from dslam.data.euroc import EurocSequence

        return EurocSequence.open(path, camera=camera, size=size, load_right=load_right, load_depth=load_depth)
    if layout == "kitti-raw":
        from dslam.data.kitti_raw import KittiRawSequence

        return KittiRawSequence.open(path, camera=camera, size=size, load_right=load_right, load_depth=load_depth)
    raise ValueError(f"unknown layout {layout!r} (expected auto, {', '.join(LAYOUTS)})")


def camera_height_of(path: str | Path) -> float | None:
    """The left camera's height above the road (metres) that a sequence folder states, or ``None``.

    ``dslam sim`` writes it into ``sim.json`` (``camera_height_m``); a render of this simulator
    from before that field rides at :data:`dslam.sim.routes.CAMERA_HEIGHT_M` (every route and grid
    of the simulator does). Other layouts state none: the user gives it (``--camera-height``; on
    KITTI's car 1.65 m). A malformed ``sim.json`` or height raises ``ValueError`` naming the file."""
    import json
    import math

    info_path = Path(path) / "sim.json"
    if not info_path.is_file():
        return None
    try:
        info = json.loads(info_path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{info_path}: not readable JSON ({err})") from err
    if not isinstance(info, dict):
        raise ValueError(f"{info_path}: expected a JSON object, got {type(info).__name__}")
    if "camera_height_m" not in info:
        from dslam.sim.routes import CAMERA_HEIGHT_M

        return CAMERA_HEIGHT_M
    height = info["camera_height_m"]
    if isinstance(height, bool) or not isinstance(height, (int, float)) or not math.isfinite(height) or height <= 0:
        raise ValueError(f"{info_path}: camera_height_m must be a positive number of metres, got {height!r}")
    return float(height)
