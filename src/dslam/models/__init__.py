"""Perception CNNs: the Depth-VO-Feat pose net and depth net (``nn.Module``s with declared inputs).

No training code here; losses and trainers live in :mod:`dslam.train`.
"""
from dslam.models.depth_net import DepthEncoderFeatures, DepthNet, DepthNetConfig, DepthNetOutput
from dslam.models.pose_net import PoseNet, PoseNetConfig, invert_se3, pose_vec_to_matrix, pose_vec_to_matrix_numpy
from dslam.models.spec import TensorSpec

__all__ = [
    "DepthEncoderFeatures",
    "DepthNet",
    "DepthNetConfig",
    "DepthNetOutput",
    "PoseNet",
    "PoseNetConfig",
    "TensorSpec",
    "invert_se3",
    "pose_vec_to_matrix",
    "pose_vec_to_matrix_numpy",
]
