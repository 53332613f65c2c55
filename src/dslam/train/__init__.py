"""Training: the self-supervised losses of eq. 1 and the warping they rest on."""
from dslam.train.losses import (
    SSIM_L1_ALPHA,
    LossWeights,
    ReconstructionViews,
    ScaleMode,
    depth_vo_feat_loss,
    edge_aware_smoothness,
    feature_reconstruction_loss,
    image_reconstruction_loss,
    photometric_error,
    smoothness_loss,
    sparse_depth_loss,
)
from dslam.train.warping import inverse_warp, resize_intrinsics, stereo_right_from_left

__all__ = [
    "SSIM_L1_ALPHA",
    "LossWeights",
    "ReconstructionViews",
    "ScaleMode",
    "depth_vo_feat_loss",
    "edge_aware_smoothness",
    "feature_reconstruction_loss",
    "image_reconstruction_loss",
    "inverse_warp",
    "photometric_error",
    "resize_intrinsics",
    "smoothness_loss",
    "sparse_depth_loss",
    "stereo_right_from_left",
]
