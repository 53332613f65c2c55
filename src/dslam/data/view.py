"""How a camera's images are fed to the networks: crop to the networks' view, then resize.

The networks were trained on the simulator's camera: KITTI 00's full 1241x376 image squashed to
608x160 (``fx/fy = (608/1241) / (160/376) = 1.151``: non-square pixels, as Depth-VO-Feat fed
KITTI). A pose or depth net has no intrinsics input, so it works best on images whose pixels have
that same shape. :func:`network_view` therefore

1. **crops** the image to the width:height ratio that, once resized, gives pixels of the
   networks' shape ``fx'/fy' = NETWORK_PIXEL_ASPECT`` (for a square-pixel camera: a crop to
   ``(608 / 160) / 1.151 = 3.30``, KITTI's own shape), as large as the image allows, centred on
   the principal point and clipped to the image;
2. **resizes** the crop to the networks' size (area interpolation when shrinking, bilinear
   otherwise; nearest for depth maps);

and gives the intrinsics after both: the crop shifts the principal point by the crop's corner,
the resize scales it as :meth:`~dslam.geometry.PinholeCamera.scaled` says (pixel centres at
integers). A camera whose shape differs by less than :data:`MAX_SQUASH` from the networks' is
resized without a crop (every KITTI size, 1226-1242 x 370-376, is such a camera: KITTI frames
enter exactly as they always did). EuRoC's 752x480 (rectified, fx ~ fy) becomes the crop
752x228 around the principal point, resized to 608x160 (fx' / fy' = 1.151 as in training).

This is the only place frames are cropped and resized for the networks:
:meth:`dslam.data.kitti.KittiSequence.open` (``size=``) and every reader of
:mod:`dslam.data.sequence` go through it, so the agents, ``dslam vo run``, training and the
evaluations all see the same pixels.

Example::

    view = network_view(sequence.native_camera, (608, 160))
    small = view.apply(image)              # (160, 608, 3)
    view.camera.project(points)            # where the points land in ``small``
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dslam.geometry import PinholeCamera

__all__ = ["KITTI_FULL_SIZE", "MAX_SQUASH", "NETWORK_PIXEL_ASPECT", "ImageView", "network_view", "resize_image"]

#: ``(width, height)`` of KITTI 00's rectified images, the full view the simulator renders.
KITTI_FULL_SIZE = (1241, 376)
#: ``fx / fy`` of the networks' input: KITTI's square pixels after 1241x376 -> 608x160.
NETWORK_PIXEL_ASPECT = (608 / KITTI_FULL_SIZE[0]) / (160 / KITTI_FULL_SIZE[1])
#: A crop is skipped when the image's shape is within this relative difference of the wanted one.
MAX_SQUASH = 0.01


def resize_image(image: np.ndarray, size: tuple[int, int], interpolation: int | None = None) -> np.ndarray:
    """``image`` at ``size`` ``(width, height)``: area interpolation when shrinking, else bilinear
    (unless ``interpolation`` says); returned as is when it already has that size."""
    width, height = size
    if image.shape[1] == width and image.shape[0] == height:
        return image
    if interpolation is None:
        shrinking = width <= image.shape[1] and height <= image.shape[0]
        interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interpolation)


@dataclass(frozen=True)
class ImageView:
    """A crop box of the native image, then a resize.

    ``native``: the camera of the images given to :meth:`apply`; ``crop``: ``(x0, y0, width,
    height)`` in native pixels; ``size``: ``(width, height)`` after the resize; ``camera``: the
    intrinsics of the result (``native`` cropped and scaled).
    """

    native: PinholeCamera
    crop: tuple[int, int, int, int]
    size: tuple[int, int]
    camera: PinholeCamera

    @property
    def is_identity(self) -> bool:
        return self.crop == (0, 0, self.native.width, self.native.height) and self.size == (self.native.width, self.native.height)

    def cut(self, image: np.ndarray) -> np.ndarray:
        """The crop box of a native ``(H, W, ...)`` array, not resized."""
        if image.shape[:2] != (self.native.height, self.native.width):
            raise ValueError(f"ImageView: image is {image.shape[1]}x{image.shape[0]}, the view's camera "
                             f"{self.native.width}x{self.native.height}")
        x0, y0, width, height = self.crop
        return image[y0:y0 + height, x0:x0 + width]

    def apply(self, image: np.ndarray, interpolation: int | None = None) -> np.ndarray:
        """``(H, W[, C])`` native image -> ``(size[1], size[0][, C])``: cropped, then resized."""
        return resize_image(self.cut(image), self.size, interpolation)

    def apply_depth(self, depth: np.ndarray) -> np.ndarray:
        """A native depth map cropped and resized with nearest interpolation (no mixed depths)."""
        return self.apply(depth, cv2.INTER_NEAREST)


def network_view(native: PinholeCamera, size: tuple[int, int], pixel_aspect: float = NETWORK_PIXEL_ASPECT,
                 max_squash: float = MAX_SQUASH) -> ImageView:
    """The crop and resize that feed ``native``'s images to a network taking ``size`` (see the
    module docstring). ``pixel_aspect``: the ``fx/fy`` wanted after the resize (the networks'
    1.151 by default; 1 crops to the plain ``size`` ratio); ``max_squash``: shapes closer than
    this to the wanted one are resized without a crop."""
    width, height = int(size[0]), int(size[1])
    if width <= 0 or height <= 0:
        raise ValueError(f"size must be positive (width, height), got {size}")
    if pixel_aspect <= 0:
        raise ValueError(f"pixel_aspect must be positive, got {pixel_aspect}")
    # After cropping w x h and resizing to W x H: fx' / fy' = (fx / fy) (W / H) (h / w).
    wanted = (native.fx / native.fy) * (width / height) / pixel_aspect
    have = native.width / native.height
    crop_w, crop_h = native.width, native.height
    if abs(have / wanted - 1.0) > max_squash:
        if have > wanted:
            crop_w = max(1, min(native.width, int(round(native.height * wanted))))
        else:
            crop_h = max(1, min(native.height, int(round(native.width / wanted))))
    # Centre the box on the principal point (pixel centres at integers), inside the image.
    x0 = int(np.clip(round(native.cx - (crop_w - 1) / 2), 0, native.width - crop_w))
    y0 = int(np.clip(round(native.cy - (crop_h - 1) / 2), 0, native.height - crop_h))
    cropped = PinholeCamera(native.fx, native.fy, native.cx - x0, native.cy - y0, crop_w, crop_h)
    camera = cropped if (crop_w, crop_h) == (width, height) else cropped.scaled(width, height)
    return ImageView(native=native, crop=(x0, y0, crop_w, crop_h), size=(width, height), camera=camera)
