"""Inverse warping of a source view into a target view through the target's depth (torch).

For every target pixel ``p_t = (u, v)`` with depth ``z`` the source pixel is::

    P_t = z * K^-1 [u, v, 1]^T               (back-projection, kornia ``depth_to_3d_v2``)
    P_s = source_from_target @ P_t           (rigid motion, points in target -> source coordinates)
    p_s = K P_s / P_s.z                      (projection)

and the source image is sampled there bilinearly. Pixel centres sit at integer coordinates (as in
:class:`dslam.geometry.PinholeCamera`), hence ``align_corners=True`` in ``grid_sample``. A target
pixel is *valid* when its point lies in front of the source camera and projects inside the source
image; invalid pixels must be left out of any loss.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import normalize_pixel_coordinates
from kornia.geometry.depth import depth_to_3d_v2

__all__ = ["inverse_warp", "resize_intrinsics", "stereo_right_from_left"]

# Points closer to the source camera than this (metres) count as behind it.
MIN_PROJECTION_DEPTH = 1e-3


def resize_intrinsics(K: torch.Tensor, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> torch.Tensor:  # noqa: N803
    """``(B, 3, 3)`` intrinsics of an image of size ``from_hw`` after resizing it to ``to_hw``.

    Pixel centres at integers: ``u -> (u + 0.5) * s - 0.5``, as :meth:`PinholeCamera.scaled`.
    """
    scale_y = to_hw[0] / from_hw[0]
    scale_x = to_hw[1] / from_hw[1]
    scale = K.new_tensor([[scale_x, 0.0, 0.5 * scale_x - 0.5], [0.0, scale_y, 0.5 * scale_y - 0.5], [0.0, 0.0, 1.0]])
    return scale @ K


def stereo_right_from_left(baseline: float, batch_size: int, like: torch.Tensor) -> torch.Tensor:
    """``(B, 4, 4)`` ``right_from_left`` of a rectified pair whose right camera sits ``baseline`` m along +x.

    A point at ``x`` in left-camera coordinates is at ``x - baseline`` in right-camera coordinates.
    """
    transform = torch.eye(4, dtype=like.dtype, device=like.device)
    transform[0, 3] = -baseline
    return transform.expand(batch_size, 4, 4)


def inverse_warp(
    source: torch.Tensor,
    target_depth: torch.Tensor,
    K: torch.Tensor,  # noqa: N803
    source_from_target: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reconstruct the target view from ``source``.

    Args:
        source: ``(B, C, H, W)`` source image or feature map.
        target_depth: ``(B, 1, H, W)`` z-depth of every target pixel, metres.
        K: ``(B, 3, 3)`` intrinsics at resolution ``H x W`` (same camera for both views).
        source_from_target: ``(B, 4, 4)`` maps target-camera points to source-camera points.

    Returns:
        ``(warped, valid)``: ``(B, C, H, W)`` the source sampled at the target pixels' projections,
        and a ``(B, 1, H, W)`` float mask, 1 where the projection is in front of the source camera
        and inside the image, else 0 (no gradient).
    """
    batch, _, height, width = source.shape
    if target_depth.shape != (batch, 1, height, width):
        raise ValueError(f"inverse_warp: depth must be {(batch, 1, height, width)}, got {tuple(target_depth.shape)}")
    if K.shape != (batch, 3, 3) or source_from_target.shape != (batch, 4, 4):
        raise ValueError(
            f"inverse_warp: need K (B, 3, 3) and source_from_target (B, 4, 4) with B = {batch}, got "
            f"{tuple(K.shape)} and {tuple(source_from_target.shape)}"
        )
    points_target = depth_to_3d_v2(target_depth[:, 0], K).reshape(batch, -1, 3)  # (B, HW, 3)
    rotation = source_from_target[:, :3, :3]
    translation = source_from_target[:, :3, 3]
    points_source = points_target @ rotation.transpose(1, 2) + translation[:, None, :]
    z = points_source[..., 2:3]
    in_front = z > MIN_PROJECTION_DEPTH
    pixels_h = (points_source / z.clamp(min=MIN_PROJECTION_DEPTH)) @ K.transpose(1, 2)
    pixels = pixels_h[..., :2]  # (B, HW, 2) as (u, v)
    inside = (
        (pixels[..., 0:1] >= 0.0)
        & (pixels[..., 0:1] <= width - 1)
        & (pixels[..., 1:2] >= 0.0)
        & (pixels[..., 1:2] <= height - 1)
    )
    grid = normalize_pixel_coordinates(pixels, height, width).reshape(batch, height, width, 2)
    warped = F.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=True)
    valid = (in_front & inside).to(source.dtype).reshape(batch, 1, height, width)
    return warped, valid
