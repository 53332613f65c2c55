"""Verification of a loop candidate's relative pose: forward-backward, plausibility, photometric.

The relative pose of a candidate (robot a frame i, robot b frame j) comes from the pose CNN run
on the image pair: ``estimate(img_a, img_b) -> a_from_b`` (4x4, maps points in camera b to camera
a, metres), the same net that does the odometry, fed the two images in the order
:class:`~dslam.models.PoseNet` takes them (frame 1 = ``img_a``, frame 2 = ``img_b``). The net
was trained on consecutive frames, so on a wrong match (or a pair too far apart) it still
answers something; the checks below decide whether the answer is worth a pose-graph factor:

0. **Refinement with depth** (needs ``depth(img) -> metres`` and the camera, ``refine``): each
   of the net's two answers is refined by direct image alignment (:func:`dslam.vo.direct.align`,
   the robots' own tracking) with the depth of its first image, started from that answer and from
   the inverse of the other order's; when both orders explain the images better than their start,
   they replace the net's answers and the forward-backward check below uses the tighter
   ``max_refined_fb_translation_m`` / ``max_refined_fb_rotation_deg`` (0.3 m, 1 deg): two
   alignments through two different depth maps agree only on a true loop. When either alignment
   fails, the net's answers and bounds are used as before (``Verification.refined`` says which).
1. **Forward-backward consistency.** ``b_from_a = estimate(img_b, img_a)`` is run too and
   ``a_from_b @ b_from_a`` must be close to the identity: translation <= ``max_fb_translation_m``
   (0.5 m) and rotation angle <= ``max_fb_rotation_deg`` (2 deg). A net that has not seen such a
   pair tends to answer inconsistently in the two orders; on consecutive KITTI-like frames a
   trained Depth-VO-Feat net is consistent to centimetres and tenths of a degree, so these bounds
   leave a wide margin for the wider baseline of a loop while still catching garbage.
   The pose returned is the mean of the two answers (``a_from_b`` moved halfway towards
   ``inv(b_from_a)`` in the ``[t, rotvec]`` parametrisation of :func:`dslam.geometry.vec6_from_se3`).
2. **Plausibility.** Two codes that match show the same place: the cameras are at most
   ``max_translation_m`` (10 m, the place radius; the place-recognition ground truth uses 6 m)
   apart and turned by at most ``max_rotation_deg`` (30 deg: beyond that the two images of a
   forward-looking camera with an 80 deg field of view hardly overlap).
3. **Photometric check** (optional, needs ``depth(img) -> (H, W) metres`` and the camera): warp
   ``img_b`` into ``img_a`` with the depth of ``img_a`` and ``b_from_a``
   (:func:`dslam.train.warping.inverse_warp`), take the mean absolute error over the pixels that
   land inside ``img_b``, and compare it with the error of the identity pose over the same pixels.
   The pose must explain the images much better than no motion: ``error_pose <=
   max_photometric_ratio * error_identity`` (0.6), on at least ``min_valid_fraction`` (0.3) of the
   pixels. Two images of different places get no better under any pose, so their ratio stays near
   1. Chosen on the validation splits (KITTI 00 in world 1300, 05 in world 1305, offline replays
   with 120 candidates, session 11): every accurate loop (error <= 0.23 m) had a ratio below 0.45,
   every verified loop more than 2 m off between 0.71 and 0.89 (the bound was 0.9 before; GNC had
   caught those four, but two such loops on a test run were kept at weight 1). A pose whose warp
   leaves a mean error of at most ``max_photometric_error_alone`` (0.03) passes whatever the
   ratio: when the two cameras stand centimetres apart no motion explains the images almost as
   well as the true pose (the quick demo's one loop, 0.1 m: error 0.017, identity 0.020, ratio
   0.83; a true loop of the 8-robot demo at 0.33 m: error 0.023, ratio 0.66). On validation the
   accurate loops' errors were 0.007-0.047 and the wrong ones' 0.058-0.116; 0.03 is half the
   smallest wrong one (first set at 0.02, raised after the 8-robot demo's rejection: both values
   separate the validation loops alike).

:func:`verify_candidate` runs the checks in that order and returns a :class:`Verification` with
the decision, the first failed check and every number computed.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from dslam.geometry import PinholeCamera, is_se3, rotation_angle, se3_from_vec6, se3_inverse, vec6_from_se3

if TYPE_CHECKING:
    from dslam.models import DepthNet, PoseNet

__all__ = [
    "DepthFn",
    "PoseEstimator",
    "VerifyConfig",
    "Verification",
    "depth_from_depth_net",
    "estimator_from_pose_net",
    "load_depth_net",
    "photometric_errors",
    "verify_candidate",
]

#: ``estimate(img_a, img_b) -> a_from_b`` (4, 4); images ``(H, W, 3) uint8`` RGB.
PoseEstimator = Callable[[np.ndarray, np.ndarray], np.ndarray]
#: ``depth(img) -> (H, W)`` z-depth in metres of an ``(H, W, 3) uint8`` RGB image.
DepthFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class VerifyConfig:
    """Thresholds of :func:`verify_candidate` (the module docstring says why these values)."""

    max_fb_translation_m: float = 0.5
    max_fb_rotation_deg: float = 2.0
    max_translation_m: float = 10.0
    max_rotation_deg: float = 30.0
    photometric: bool = True
    max_photometric_ratio: float = 0.6
    max_photometric_error_alone: float = 0.03
    min_valid_fraction: float = 0.3
    refine: bool = True
    max_refined_fb_translation_m: float = 0.3
    max_refined_fb_rotation_deg: float = 1.0

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if not isinstance(value, bool) and not value > 0:
                raise ValueError(f"VerifyConfig: {item.name} must be positive, got {value}")


@dataclass(frozen=True, eq=False)
class Verification:
    """What :func:`verify_candidate` decided, and every number behind it.

    ``accepted``: all checks passed. ``reason``: ``"ok"`` or the first failed check
    (``"forward-backward"``, ``"translation"``, ``"rotation"``, ``"photometric"``,
    ``"photometric-coverage"``, ``"invalid-pose"``). ``a_from_b`` (4, 4): the pose used (mean of
    both directions); ``a_from_b_forward`` / ``b_from_a_backward``: the net's two answers.
    ``fb_translation_m`` / ``fb_rotation_deg``: the residual of ``a_from_b_forward @ b_from_a_backward``.
    ``translation_m`` / ``rotation_deg``: the size of ``a_from_b``. Photometric fields are NaN
    when the check did not run (``photometric_checked`` False): mean absolute error (intensity
    in [0, 1]) with the pose and with the identity, their ratio, and the fraction of pixels used.
    """

    accepted: bool
    reason: str
    a_from_b: np.ndarray
    a_from_b_forward: np.ndarray
    b_from_a_backward: np.ndarray
    fb_translation_m: float
    fb_rotation_deg: float
    translation_m: float
    rotation_deg: float
    photometric_checked: bool = False
    photometric_error: float = float("nan")
    photometric_error_identity: float = float("nan")
    photometric_ratio: float = float("nan")
    valid_fraction: float = float("nan")
    refined: bool = False

    def to_dict(self) -> dict:
        """JSON-ready numbers (poses as nested lists)."""
        out = {}
        for item in fields(self):
            value = getattr(self, item.name)
            out[item.name] = value.tolist() if isinstance(value, np.ndarray) else value
        return out


def _mean_pose(a_from_b: np.ndarray, b_from_a: np.ndarray) -> np.ndarray:
    """``a_from_b`` moved halfway towards ``inv(b_from_a)`` (the two answers averaged)."""
    discrepancy = se3_inverse(a_from_b) @ se3_inverse(b_from_a)
    return a_from_b @ se3_from_vec6(0.5 * vec6_from_se3(discrepancy))


def photometric_errors(
    img_a: np.ndarray, img_b: np.ndarray, depth_a_m: np.ndarray, camera: PinholeCamera, a_from_b: np.ndarray
) -> tuple[float, float, float]:
    """``(error_pose, error_identity, valid_fraction)`` of warping ``img_b`` into ``img_a``.

    ``img_a``, ``img_b``: ``(H, W, 3) uint8``; ``depth_a_m``: ``(H, W)`` z-depth of ``img_a``
    (pixels with depth <= 0 are left out); ``camera``: intrinsics at ``W x H``. The errors are mean
    absolute differences of intensities in [0, 1] over the pixels that the pose warp lands inside
    ``img_b`` (the identity is scored on the same pixels); ``valid_fraction`` is their share of
    the image.
    """
    import torch

    from dslam.models.inputs import image_to_tensor
    from dslam.train.warping import inverse_warp

    height, width = img_a.shape[:2]
    if img_b.shape != img_a.shape or (camera.width, camera.height) != (width, height):
        raise ValueError(
            f"photometric check: images {img_a.shape} and {img_b.shape} and camera "
            f"{camera.width}x{camera.height} must have the same size"
        )
    depth_a_m = np.asarray(depth_a_m, dtype=np.float32)
    if depth_a_m.shape != (height, width):
        raise ValueError(f"photometric check: depth must be {(height, width)}, got {depth_a_m.shape}")
    target = image_to_tensor(img_a)[None]
    source = image_to_tensor(img_b)[None].expand(2, -1, -1, -1)
    depth = torch.from_numpy(np.ascontiguousarray(depth_a_m))[None, None]
    known = depth > 0
    depth = torch.where(known, depth, torch.ones_like(depth)).expand(2, -1, -1, -1)
    K = torch.from_numpy(camera.K).float()[None].expand(2, 3, 3)  # noqa: N806
    b_from_a = torch.from_numpy(se3_inverse(a_from_b)).float()
    poses = torch.stack([b_from_a, torch.eye(4)])
    with torch.no_grad():
        warped, valid = inverse_warp(source, depth, K, poses)
    mask = (valid[0:1] > 0) & known
    used = int(mask.sum())
    if used == 0:
        return float("nan"), float("nan"), 0.0
    error = (warped - target).abs().mean(dim=1, keepdim=True)  # (2, 1, H, W)
    error_pose = float(error[0:1][mask].mean())
    error_identity = float(error[1:2][mask].mean())
    return error_pose, error_identity, used / (height * width)


def _depth_at(depth: DepthFn, image: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """``depth(image)`` at the image's size (the depth net may run at its own, smaller size)."""
    import cv2

    out = np.asarray(depth(image), dtype=np.float32)
    if out.shape != (camera.height, camera.width):
        out = cv2.resize(out, (camera.width, camera.height), interpolation=cv2.INTER_NEAREST)
    return out


def _aligned(img_a, img_b, depth_a, camera, a_from_b, alternative) -> np.ndarray | None:
    """The direct alignment of ``img_b`` to ``img_a`` (:func:`dslam.vo.direct.align`, the robots'
    tracking) from the net's answer and from the other order's; None when it does not explain the
    images better than where it started."""
    from dslam.vo.direct import align

    result = align(img_a, img_b, depth_a, camera, a_from_b, alternative=alternative)
    return result.a_from_b if result.accepted else None


def verify_candidate(
    img_a: np.ndarray,
    img_b: np.ndarray,
    estimate: PoseEstimator,
    config: VerifyConfig = VerifyConfig(),
    depth: DepthFn | None = None,
    camera: PinholeCamera | None = None,
) -> Verification:
    """Estimate ``a_from_b`` for an image pair and verify it (see the module docstring).

    The photometric check runs when ``config.photometric`` is on and both ``depth`` and
    ``camera`` (intrinsics of the images as given) are provided; with both and ``config.refine``,
    each order is first refined by direct alignment with its first image's depth (module
    docstring, step 0).
    """
    forward = np.asarray(estimate(img_a, img_b), dtype=float)
    backward = np.asarray(estimate(img_b, img_a), dtype=float)
    nan = float("nan")
    if not (is_se3(forward, atol=1e-4) and is_se3(backward, atol=1e-4)):
        return Verification(False, "invalid-pose", np.full((4, 4), nan), forward, backward, nan, nan, nan, nan)
    depth_a = depth_b = None
    refined = False
    max_fb_m, max_fb_deg = config.max_fb_translation_m, config.max_fb_rotation_deg
    if config.refine and depth is not None and camera is not None:
        depth_a, depth_b = _depth_at(depth, img_a, camera), _depth_at(depth, img_b, camera)
        forward_refined = _aligned(img_a, img_b, depth_a, camera, forward, se3_inverse(backward))
        backward_refined = _aligned(img_b, img_a, depth_b, camera, backward, se3_inverse(forward))
        if forward_refined is not None and backward_refined is not None:
            # both orders explained the images better than the net: their agreement decides
            forward, backward, refined = forward_refined, backward_refined, True
            max_fb_m, max_fb_deg = config.max_refined_fb_translation_m, config.max_refined_fb_rotation_deg
    loop = forward @ backward
    fb_translation_m = float(np.linalg.norm(loop[:3, 3]))
    fb_rotation_deg = float(np.degrees(rotation_angle(loop)))
    a_from_b = _mean_pose(forward, backward)
    translation_m = float(np.linalg.norm(a_from_b[:3, 3]))
    rotation_deg = float(np.degrees(rotation_angle(a_from_b)))
    numbers = dict(
        a_from_b=a_from_b,
        a_from_b_forward=forward,
        b_from_a_backward=backward,
        fb_translation_m=fb_translation_m,
        fb_rotation_deg=fb_rotation_deg,
        translation_m=translation_m,
        rotation_deg=rotation_deg,
        refined=refined,
    )
    if fb_translation_m > max_fb_m or fb_rotation_deg > max_fb_deg:
        return Verification(False, "forward-backward-refined" if refined else "forward-backward", **numbers)
    if translation_m > config.max_translation_m:
        return Verification(False, "translation", **numbers)
    if rotation_deg > config.max_rotation_deg:
        return Verification(False, "rotation", **numbers)
    if not (config.photometric and depth is not None and camera is not None):
        return Verification(True, "ok", **numbers)
    if depth_a is None:
        depth_a = _depth_at(depth, img_a, camera)
    error_pose, error_identity, valid_fraction = photometric_errors(img_a, img_b, depth_a, camera, a_from_b)
    ratio = error_pose / error_identity if error_identity > 0 else (1.0 if error_pose > 0 else 0.0)
    photometric = dict(
        photometric_checked=True,
        photometric_error=error_pose,
        photometric_error_identity=error_identity,
        photometric_ratio=float(ratio),
        valid_fraction=valid_fraction,
    )
    if valid_fraction < config.min_valid_fraction:
        return Verification(False, "photometric-coverage", **numbers, **photometric)
    if not (ratio <= config.max_photometric_ratio or error_pose <= config.max_photometric_error_alone):
        return Verification(False, "photometric", **numbers, **photometric)
    return Verification(True, "ok", **numbers, **photometric)


# ------------------------------------------------------------------------------------------
# Adapters from the torch networks to the callables above


def estimator_from_pose_net(pose_net: "PoseNet") -> PoseEstimator:
    """``estimate(img_a, img_b) -> a_from_b`` running ``pose_net`` (eval mode, no gradients).

    Images must be ``(H, W, 3) uint8`` RGB at the net's input size (open the sequences with
    :func:`dslam.vo.cnn.open_sequence_for`). The net predicts the left camera's ``cam1_from_cam2``;
    both images come from the robots' left cameras, so that is ``a_from_b`` directly.
    """
    import torch

    from dslam.models import pose_vec_to_matrix
    from dslam.models.inputs import image_to_tensor

    config = pose_net.config

    def estimate(img_a: np.ndarray, img_b: np.ndarray) -> np.ndarray:
        for image in (img_a, img_b):
            if image.shape[:2] != (config.height, config.width):
                raise ValueError(
                    f"pose net takes {config.width}x{config.height} images, got {image.shape[1]}x{image.shape[0]}"
                )
        pair = torch.cat([image_to_tensor(img_a), image_to_tensor(img_b)], dim=0)[None]
        was_training = pose_net.training
        pose_net.eval()
        try:
            with torch.inference_mode():
                return pose_vec_to_matrix(pose_net(pair))[0].double().numpy()
        finally:
            pose_net.train(was_training)

    return estimate


def depth_from_depth_net(depth_net: "DepthNet") -> DepthFn:
    """``depth(img) -> (H, W)`` metres: the inverse of ``depth_net``'s full-resolution output."""
    from dslam.models.inputs import image_to_tensor
    from dslam.vo.direct import depth_inference

    infer = depth_inference(depth_net.eval(), "torch")

    def depth(image: np.ndarray) -> np.ndarray:
        return (1.0 / infer(image_to_tensor(image)[None].numpy())).astype(np.float32)

    return depth


def load_depth_net(path: str | Path) -> "DepthNet":
    """The depth net of a training checkpoint (``"depth_net"`` + ``"depth_config"`` entries), eval mode
    (:func:`dslam.vo.direct.load_depth_net`)."""
    from dslam.vo.direct import load_depth_net as load

    return load(path)
