"""The self-supervised losses of Depth-VO-Feat (Zhan et al., CVPR 2018, eq. 1).

    L = lambda_ir * L_ir + lambda_fr * L_fr + lambda_ds * L_ds

* ``L_ir`` (image reconstruction): the left image at time t is reconstructed from the right image
  at t (stereo: known baseline, gives metric scale) and from its temporal neighbours (through the
  predicted pose), each through the predicted depth at t. The per-pixel error is the SSIM/L1 blend
  of Godard et al. 2017. Multi-scale, averaged over scales, in one of two ways (:class:`ScaleMode`):
  each scale at its own resolution (images area-resized, intrinsics scaled), or every scale's
  inverse depth upsampled to full resolution (monodepth2).
  ``L_ir = L_ir_stereo + L_ir_temporal`` (the temporal term averages its sources).
* ``L_fr`` (feature reconstruction): the same warps applied to deep feature maps of a frozen
  extractor, at the feature resolution (intrinsics scaled), with an L1 error (as in the paper; the
  SSIM constants assume intensities in [0, 1], which features are not). Uses the finest inverse
  depth, area-resized to the feature resolution.
* ``L_d`` (sparse depth supervision, not in the paper; weight ``depth_supervision``, 0 by
  default): ``|log d - log d*|`` averaged over pixels that carry a true depth ``d*`` (a sparse,
  lidar-like sample, as semi-supervised depth nets use KITTI's Velodyne: Kuznietsov, Stueckler,
  Leibe, CVPR 2017), each scale's inverse depth upsampled to full resolution; averaged over scales.
* ``L_ds`` (smoothness): edge-aware first-order smoothness of the inverse depth (in 1/m, as the
  paper writes it), weighted ``1 / 2**s`` at scale ``s`` and averaged over scales. Stereo fixes
  the scale, so the term needs no normalisation. Monodepth2 divides the inverse depth by its mean
  (against a shrinking scale in monocular training) with a weight of 1e-3; with the paper's
  weight of 10 that normalised term outweighs the photometric one by an order of magnitude and
  flattens the depth map (measured: a stage-1 run of 1,200 steps predicted 1.005 m everywhere).
  ``normalise=True`` keeps that variant for experiments.

Pixels that project outside the source image (or behind its camera) are masked out of the
reconstruction terms. All images are floats in [0, 1], ``(B, C, H, W)``.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum

import torch
import torch.nn.functional as F
from kornia.losses import ssim_loss

from dslam.train.warping import inverse_warp, resize_intrinsics

__all__ = [
    "LossWeights",
    "ReconstructionViews",
    "ScaleMode",
    "depth_vo_feat_loss",
    "edge_aware_smoothness",
    "feature_reconstruction_loss",
    "image_reconstruction_loss",
    "masked_mean",
    "photometric_error",
    "smoothness_loss",
    "sparse_depth_loss",
]

# Weight of the SSIM term against L1 in the photometric error: alpha * (1 - SSIM) / 2 +
# (1 - alpha) * |a - b|, alpha = 0.85 (Godard, Mac Aodha, Brostow, "Unsupervised Monocular Depth
# Estimation with Left-Right Consistency", CVPR 2017, eq. 2).
SSIM_L1_ALPHA = 0.85
# SSIM window, pixels (Godard et al. 2017 use 3x3 blocks).
SSIM_WINDOW = 3

FeatureExtractor = Callable[[torch.Tensor], torch.Tensor]


class ScaleMode(Enum):
    """Where the photometric error of each inverse-depth scale is taken.

    ``NATIVE``: at the scale's own resolution, images area-resized and intrinsics scaled (Godard et
    al. 2017, Zhan et al. 2018); four scales cost about 1.33 full-resolution warps.
    ``FULL_RESOLUTION``: the inverse depth is upsampled to the image size (Godard et al. 2019,
    monodepth2, against texture-copy artefacts in low-resolution scales); four full-size warps.
    """

    NATIVE = "native"
    FULL_RESOLUTION = "full_resolution"


@dataclass(frozen=True)
class LossWeights:
    """The lambdas of eq. 1: image reconstruction, feature reconstruction, smoothness; and the
    weight of the sparse depth term (0: the paper's self-supervised loss)."""

    image_reconstruction: float = 1.0
    feature_reconstruction: float = 0.1
    smoothness: float = 10.0
    depth_supervision: float = 0.0


@dataclass(frozen=True)
class ReconstructionViews:
    """The images of one training sample batch and their geometry.

    ``target``: ``(B, C, H, W)`` left image at time t (the view being reconstructed).
    ``K``: ``(B, 3, 3)`` intrinsics at ``H x W`` (all views share the camera model).
    ``stereo``: ``(B, C, H, W)`` right image at t, or None for monocular training.
    ``right_from_left``: ``(B, 4, 4)`` stereo extrinsics (see ``warping.stereo_right_from_left``);
    required with ``stereo``.
    ``temporal``: source images (each ``(B, C, H, W)``), e.g. left at t-1 and t+1.
    """

    target: torch.Tensor
    K: torch.Tensor  # noqa: N815
    stereo: torch.Tensor | None = None
    right_from_left: torch.Tensor | None = None
    temporal: tuple[torch.Tensor, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        shape = tuple(self.target.shape)
        if len(shape) != 4:
            raise ValueError(f"ReconstructionViews: target must be (B, C, H, W), got {shape}")
        batch = shape[0]
        if tuple(self.K.shape) != (batch, 3, 3):
            raise ValueError(f"ReconstructionViews: K must be ({batch}, 3, 3), got {tuple(self.K.shape)}")
        if (self.stereo is None) != (self.right_from_left is None):
            raise ValueError("ReconstructionViews: stereo and right_from_left go together")
        if self.stereo is not None:
            if tuple(self.stereo.shape) != shape:
                raise ValueError(f"ReconstructionViews: stereo must be {shape}, got {tuple(self.stereo.shape)}")
            if tuple(self.right_from_left.shape) != (batch, 4, 4):
                raise ValueError(
                    f"ReconstructionViews: right_from_left must be ({batch}, 4, 4), got "
                    f"{tuple(self.right_from_left.shape)}"
                )
        for index, source in enumerate(self.temporal):
            if tuple(source.shape) != shape:
                raise ValueError(f"ReconstructionViews: temporal[{index}] must be {shape}, got {tuple(source.shape)}")
        if self.stereo is None and not self.temporal:
            raise ValueError("ReconstructionViews: need a stereo or at least one temporal source")


def photometric_error(target: torch.Tensor, reconstructed: torch.Tensor) -> torch.Tensor:
    """``(B, C, H, W)`` pair -> ``(B, 1, H, W)`` per-pixel SSIM/L1 error (channel mean), ~0 when equal."""
    dssim = ssim_loss(target, reconstructed, SSIM_WINDOW, reduction="none")  # (1 - SSIM) / 2 per pixel
    l1 = (target - reconstructed).abs()
    return (SSIM_L1_ALPHA * dssim + (1.0 - SSIM_L1_ALPHA) * l1).mean(dim=1, keepdim=True)


def masked_mean(error: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``error`` over pixels where ``mask`` is 1 (0 when no pixel is valid); same shapes."""
    return (error * mask).sum() / mask.sum().clamp(min=1.0)


def _resize(maps: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``(B, C, h, w)`` -> ``(B, C, *size)``: bilinear up, area (box average) down."""
    if tuple(maps.shape[-2:]) == size:
        return maps
    if size[0] > maps.shape[-2]:
        return F.interpolate(maps, size=size, mode="bilinear", align_corners=False)
    return F.interpolate(maps, size=size, mode="area")


def _to_depth(inv_depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``(B, 1, h, w)`` inverse depth -> ``(B, 1, *size)`` depth, resizing the inverse depth."""
    return 1.0 / _resize(inv_depth, size)


def image_reconstruction_loss(
    target: torch.Tensor,
    source: torch.Tensor,
    inv_depths: Sequence[torch.Tensor],
    K: torch.Tensor,  # noqa: N803
    source_from_target: torch.Tensor,
    scale_mode: ScaleMode = ScaleMode.NATIVE,
) -> torch.Tensor:
    """Masked SSIM/L1 error of ``target`` reconstructed from ``source``, averaged over scales.

    ``target``, ``source``: ``(B, C, H, W)``; ``inv_depths[s]``: ``(B, 1, H / 2**s, W / 2**s)``
    inverse depth of the target (1/m); ``K``: ``(B, 3, 3)`` at ``H x W``; ``source_from_target``:
    ``(B, 4, 4)``; ``scale_mode``: see :class:`ScaleMode`. Returns a scalar.
    """
    full_size = tuple(target.shape[-2:])
    per_scale = []
    for inv_depth in inv_depths:
        size = full_size if scale_mode is ScaleMode.FULL_RESOLUTION else tuple(inv_depth.shape[-2:])
        K_scaled = K if size == full_size else resize_intrinsics(K, full_size, size)  # noqa: N806
        warped, valid = inverse_warp(_resize(source, size), _to_depth(inv_depth, size), K_scaled, source_from_target)
        per_scale.append(masked_mean(photometric_error(_resize(target, size), warped), valid))
    return torch.stack(per_scale).mean()


def feature_reconstruction_loss(
    target_features: torch.Tensor,
    source_features: torch.Tensor,
    inv_depth: torch.Tensor,
    K: torch.Tensor,  # noqa: N803
    image_size: tuple[int, int],
    source_from_target: torch.Tensor,
) -> torch.Tensor:
    """Masked L1 error of the target's feature map reconstructed from the source's.

    ``*_features``: ``(B, C, h, w)``; ``inv_depth``: ``(B, 1, H', W')`` target inverse depth at any
    resolution (resized to ``h x w``); ``K``: ``(B, 3, 3)`` at ``image_size = (H, W)``, rescaled to
    the feature resolution. Returns a scalar (mean over valid pixels and channels).
    """
    feature_size = tuple(target_features.shape[-2:])
    K_features = resize_intrinsics(K, image_size, feature_size)  # noqa: N806
    warped, valid = inverse_warp(source_features, _to_depth(inv_depth, feature_size), K_features, source_from_target)
    error = (target_features - warped).abs().mean(dim=1, keepdim=True)
    return masked_mean(error, valid)


def edge_aware_smoothness(inv_depth: torch.Tensor, image: torch.Tensor, normalise: bool = False) -> torch.Tensor:
    """Edge-aware smoothness of one scale: ``mean |d_x d| exp(-|d_x I|) + mean |d_y d| exp(-|d_y I|)``.

    ``inv_depth``: ``(B, 1, h, w)`` in 1/m; ``image``: ``(B, C, h, w)``. With ``normalise`` the
    inverse depth is first divided by its per-image mean (monodepth2's variant, scale-free).
    Scalar; 0 for constant inverse depth.
    """
    normalised = inv_depth / inv_depth.mean(dim=(2, 3), keepdim=True).clamp(min=1e-7) if normalise else inv_depth
    grad_x = (normalised[..., :, 1:] - normalised[..., :, :-1]).abs()
    grad_y = (normalised[..., 1:, :] - normalised[..., :-1, :]).abs()
    image_grad_x = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(dim=1, keepdim=True)
    image_grad_y = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(dim=1, keepdim=True)
    return (grad_x * torch.exp(-image_grad_x)).mean() + (grad_y * torch.exp(-image_grad_y)).mean()


def smoothness_loss(inv_depths: Sequence[torch.Tensor], image: torch.Tensor, normalise: bool = False) -> torch.Tensor:
    """Mean over scales ``s`` of ``edge_aware_smoothness(inv_depths[s], image at that scale) / 2**s``.

    ``inv_depths[s]``: ``(B, 1, H / 2**s, W / 2**s)``; ``image``: ``(B, C, H, W)``, area-resized.
    """
    terms = []
    for scale, inv_depth in enumerate(inv_depths):
        size = tuple(inv_depth.shape[-2:])
        scaled_image = image if size == tuple(image.shape[-2:]) else F.interpolate(image, size=size, mode="area")
        terms.append(edge_aware_smoothness(inv_depth, scaled_image, normalise) / 2**scale)
    return torch.stack(terms).mean()


def depth_vo_feat_loss(
    views: ReconstructionViews,
    inv_depths: Sequence[torch.Tensor],
    temporal_source_from_target: Sequence[torch.Tensor] = (),
    weights: LossWeights = LossWeights(),
    feature_extractor: FeatureExtractor | None = None,
    scale_mode: ScaleMode = ScaleMode.NATIVE,
    depth_truth: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """All terms of eq. 1 for one batch, each a scalar tensor, and their weighted sum.

    Args:
        views: target, stereo and temporal source images and their geometry.
        inv_depths: the target's inverse depth per scale, ``(B, 1, H / 2**s, W / 2**s)``, finest first.
        temporal_source_from_target: one ``(B, 4, 4)`` per ``views.temporal`` source, mapping
            target-camera points to that source's camera (e.g. ``cam_{t-1}_from_cam_t``).
        weights: the lambdas.
        feature_extractor: frozen ``(B, C, H, W) -> (B, C_f, h, w)`` map (e.g.
            :class:`dslam.models.DepthEncoderFeatures`); run without gradient, as its weights are
            constants. None leaves out ``L_fr`` (first training stage).
        scale_mode: how the photometric error is taken per scale (:class:`ScaleMode`).
        depth_truth: ``(B, 1, H, W)`` true depth in metres at the target's resolution, 0 where
            none (the sparse sample); needed when ``weights.depth_supervision`` > 0.

    Returns:
        Keys ``image_reconstruction_stereo`` / ``_temporal`` (present when those sources are),
        ``image_reconstruction``, the same three for ``feature_reconstruction`` (when
        ``feature_extractor`` is given), ``smoothness``, ``depth_supervision`` (with a positive
        weight) and ``total``.
    """
    if len(temporal_source_from_target) != len(views.temporal):
        raise ValueError(
            f"depth_vo_feat_loss: {len(views.temporal)} temporal sources but "
            f"{len(temporal_source_from_target)} poses"
        )
    if not inv_depths:
        raise ValueError("depth_vo_feat_loss: need at least one inverse-depth scale")
    sources: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] = {"stereo": [], "temporal": []}
    if views.stereo is not None:
        sources["stereo"].append((views.stereo, views.right_from_left))
    sources["temporal"] = list(zip(views.temporal, temporal_source_from_target))

    terms: dict[str, torch.Tensor] = {}
    image_parts = []
    for kind, pairs in sources.items():
        if pairs:
            value = torch.stack(
                [
                    image_reconstruction_loss(views.target, source, inv_depths, views.K, pose, scale_mode)
                    for source, pose in pairs
                ]
            ).mean()
            terms[f"image_reconstruction_{kind}"] = value
            image_parts.append(value)
    terms["image_reconstruction"] = torch.stack(image_parts).sum()
    total = weights.image_reconstruction * terms["image_reconstruction"]

    if feature_extractor is not None:
        with torch.no_grad():
            target_features = feature_extractor(views.target)
        image_size = tuple(views.target.shape[-2:])
        feature_parts = []
        for kind, pairs in sources.items():
            if pairs:
                values = []
                for source, pose in pairs:
                    with torch.no_grad():
                        source_features = feature_extractor(source)
                    values.append(
                        feature_reconstruction_loss(
                            target_features, source_features, inv_depths[0], views.K, image_size, pose
                        )
                    )
                value = torch.stack(values).mean()
                terms[f"feature_reconstruction_{kind}"] = value
                feature_parts.append(value)
        terms["feature_reconstruction"] = torch.stack(feature_parts).sum()
        total = total + weights.feature_reconstruction * terms["feature_reconstruction"]

    terms["smoothness"] = smoothness_loss(inv_depths, views.target)
    total = total + weights.smoothness * terms["smoothness"]
    if weights.depth_supervision > 0:
        if depth_truth is None:
            raise ValueError("depth_vo_feat_loss: depth_supervision > 0 needs depth_truth")
        terms["depth_supervision"] = sparse_depth_loss(inv_depths, depth_truth)
        total = total + weights.depth_supervision * terms["depth_supervision"]
    terms["total"] = total
    return terms


def sparse_depth_loss(inv_depths: Sequence[torch.Tensor], depth_truth: torch.Tensor) -> torch.Tensor:
    """``L_d``: mean ``|log(1 / inv_depth) - log(depth_truth)|`` over pixels with a true depth, averaged over scales.

    ``depth_truth``: ``(B, 1, H, W)`` metres, 0 where there is no sample; each scale's inverse depth
    is bilinearly upsampled to ``H x W``. A batch without a single sample is an error (the sample
    density or the depth range left nothing).
    """
    if depth_truth.dim() != 4 or depth_truth.shape[1] != 1:
        raise ValueError(f"sparse_depth_loss: depth_truth must be (B, 1, H, W), got {tuple(depth_truth.shape)}")
    valid = depth_truth > 0
    if not bool(valid.any()):
        raise ValueError("sparse_depth_loss: no pixel of the batch has a true depth")
    size = tuple(depth_truth.shape[-2:])
    log_truth = torch.log(depth_truth[valid])
    errors = []
    for inv_depth in inv_depths:
        upsampled = inv_depth if tuple(inv_depth.shape[-2:]) == size else F.interpolate(
            inv_depth, size=size, mode="bilinear", align_corners=False)
        errors.append((-torch.log(upsampled[valid]) - log_truth).abs().mean())
    return torch.stack(errors).mean()
