"""Network input from camera images, shared by inference (:mod:`dslam.vo`, :mod:`dslam.server`)
and training (:mod:`dslam.train`), so that neither side imports the other for it.

:func:`image_to_tensor` is the torch conversion the PyTorch models take: ``(H, W, 3) uint8`` RGB
-> ``(3, H, W) float32`` in [0, 1], no resizing and no normalisation (the nets normalise inside).
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["image_to_tensor"]


def image_to_tensor(image: np.ndarray) -> torch.Tensor:
    """``(H, W, 3) uint8`` RGB -> ``(3, H, W) float32`` in [0, 1]."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image_to_tensor: expected (H, W, 3) uint8, got {image.shape} {image.dtype}")
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float().div_(255.0)
