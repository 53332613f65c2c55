"""Image files: 8-bit RGB/gray PNGs and KITTI-encoded 16-bit depth PNGs (OpenCV underneath).

* Colour arrays are RGB, ``(H, W, 3) uint8`` (OpenCV's BGR order never leaves this module).
* Depth PNGs use the KITTI depth-benchmark encoding: ``uint16 value = round(depth_m * 256)``,
  ``0`` = no depth. Depths that cannot be stored (non-finite, ``<= 0``, beyond
  :data:`MAX_DEPTH_M`, or so small that they round to 0) are written as 0.

Readers raise :class:`ImageFileError` (a ``ValueError``) naming the file for an unreadable,
corrupt or truncated image, and ``FileNotFoundError`` naming it when it is absent.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "DEPTH_PNG_SCALE",
    "MAX_DEPTH_M",
    "ImageFileError",
    "encode_depth",
    "read_depth_png",
    "read_image",
    "write_depth_png",
    "write_image",
]

#: KITTI depth-benchmark encoding: one PNG unit is 1/256 m.
DEPTH_PNG_SCALE = 256.0
#: Largest depth a uint16 PNG can hold at 1/256 m per unit (65535 / 256 = 255.996 m).
MAX_DEPTH_M = np.iinfo(np.uint16).max / DEPTH_PNG_SCALE

#: zlib level for written PNGs: 1 is several times faster than the default 3 for ~10 % more bytes.
_PNG_COMPRESSION = 1


class ImageFileError(ValueError):
    """An image file that cannot be decoded (corrupt, truncated, wrong type); names the file."""


def _decode(path: Path, flags: int) -> np.ndarray:
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise FileNotFoundError(f"image not found: {path}") from None
    except IsADirectoryError:
        raise ImageFileError(f"{path}: is a directory, not an image") from None
    if data.size == 0:
        raise ImageFileError(f"{path}: empty file")
    # libpng reports a truncated stream as an error, so OpenCV returns None for it.
    image = cv2.imdecode(data, flags)
    if image is None:
        raise ImageFileError(f"{path}: cannot decode the image (corrupt, truncated or not an image)")
    return image


def read_image(path: str | Path, gray: bool = False) -> np.ndarray:
    """Read an 8-bit image as ``(H, W, 3) uint8`` RGB, or ``(H, W) uint8`` when ``gray=True``.

    Grayscale files are expanded to three equal channels; an alpha channel is dropped; a colour
    file read with ``gray=True`` is converted with OpenCV's luma weights. 16-bit files are refused
    (depth maps go through :func:`read_depth_png`).
    """
    path = Path(path)
    image = _decode(path, cv2.IMREAD_UNCHANGED)
    if image.dtype != np.uint8:
        raise ImageFileError(f"{path}: expected an 8-bit image, found {image.dtype}")
    channels = 1 if image.ndim == 2 else image.shape[2]
    if channels == 1:
        image = image.reshape(image.shape[:2])
        return image if gray else cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if channels not in (3, 4):
        raise ImageFileError(f"{path}: unsupported number of channels {channels}")
    code = {(3, True): cv2.COLOR_BGR2GRAY, (3, False): cv2.COLOR_BGR2RGB,
            (4, True): cv2.COLOR_BGRA2GRAY, (4, False): cv2.COLOR_BGRA2RGB}[(channels, gray)]
    return cv2.cvtColor(image, code)


def write_image(path: str | Path, image: np.ndarray) -> Path:
    """Write ``(H, W, 3) uint8`` RGB or ``(H, W) uint8`` gray as a PNG; returns the path.

    Parent folders are created.
    """
    path = Path(path)
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"{path}: image must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    elif image.ndim != 2:
        raise ValueError(f"{path}: image must be (H, W, 3) RGB or (H, W) gray, got shape {image.shape}")
    _encode_to(path, image)
    return path


def _encode_to(path: Path, image: np.ndarray) -> None:
    ok, buffer = cv2.imencode(path.suffix or ".png", image, [cv2.IMWRITE_PNG_COMPRESSION, _PNG_COMPRESSION])
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode the image")
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer.tofile(path)


def encode_depth(depth_m: np.ndarray) -> np.ndarray:
    """``(H, W)`` float depths in metres to KITTI uint16 units (0 where not storable)."""
    depth_m = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(depth_m) & (depth_m > 0.0) & (depth_m <= MAX_DEPTH_M)
    units = np.zeros(depth_m.shape, dtype=np.uint16)
    units[valid] = np.round(depth_m[valid] * DEPTH_PNG_SCALE).astype(np.uint16)
    return units


def write_depth_png(path: str | Path, depth_m: np.ndarray) -> Path:
    """Write an ``(H, W)`` depth map in metres as a KITTI uint16 PNG (value = depth * 256, 0 = none).

    Resolution is 1/256 m (3.9 mm); depths that are non-finite, ``<= 0`` or beyond
    :data:`MAX_DEPTH_M` (255.996 m) become 0, the "no depth" value.
    """
    path = Path(path)
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2:
        raise ValueError(f"{path}: depth must be (H, W), got shape {depth_m.shape}")
    _encode_to(path, encode_depth(depth_m))
    return path


def read_depth_png(path: str | Path) -> np.ndarray:
    """Read a KITTI uint16 depth PNG as ``(H, W) float32`` metres; 0 where there is no depth."""
    path = Path(path)
    units = _decode(path, cv2.IMREAD_UNCHANGED)
    if units.dtype != np.uint16 or units.ndim != 2:
        raise ImageFileError(
            f"{path}: a depth PNG must be single-channel uint16, found {units.dtype} with shape {units.shape}"
        )
    return units.astype(np.float32) / np.float32(DEPTH_PNG_SCALE)
