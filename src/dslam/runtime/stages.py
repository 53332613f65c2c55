"""The work :class:`dslam.runtime.pipeline.Pipeline` schedules: :class:`PipelineStages`, and the real stages.

:class:`PipelineStages` is the contract between the pipeline's threads and the work they run; it
lives here, with the builders of real stages, so that this module does not import the thread
machinery (:mod:`dslam.runtime.pipeline` imports this one, not the other way round).

What is injected (:class:`PipelineStages`), so that the pipeline runs with fake stages in tests
and with real models here (:func:`torch_stages`, :func:`onnx_stages`, :func:`build_stages`):

* ``preprocess(image (H, W, 3) uint8 RGB) -> network input``            (host VO thread)
* ``pose_cnn(input_prev, input) -> (6,) cam_prev_from_cam``              (accelerator)
  ``[tx, ty, tz, rx, ry, rz]`` in metres and radians, as :mod:`dslam.models.pose_net` defines it
* ``place_cnn(input) -> feature map``                                     (accelerator)
* ``place_host(feature map) -> (D,) code``                               (host NetVLAD thread)
* ``pose_host(input_prev, input, pose_cnn's answer) -> (6,)`` (optional)  (host VO thread)
  when set, the pose CNN's answer goes through it before composition, and ``pose_cnn`` may
  answer anything ``pose_host`` takes (:func:`direct_stages`: the motion and the depth net's
  depth of the previous frame, refined on the host by direct alignment); its time is part of T2 (the timing conventions
  of :mod:`dslam.runtime.pipeline`)

Real stages resize each frame to the networks' size (:data:`NETWORK_SIZE` by default) and run
the project's models in torch (:func:`torch_stages`) or the CNNs in ONNX Runtime
(:func:`onnx_stages`); :func:`refined_stages` and :func:`direct_stages` wrap stages with the
refinements of ``dslam vo run``; :func:`build_stages` makes stages from the shipped (or random)
weights.
"""
from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dslam.geometry import se3_from_vec6

__all__ = [
    "NETWORK_SIZE",
    "Backend",
    "PipelineStages",
    "build_stages",
    "direct_stages",
    "onnx_stages",
    "preprocess_image",
    "refined_stages",
    "torch_stages",
]

#: Network input size (width, height) of both CNNs.
NETWORK_SIZE = (608, 160)


@dataclass(frozen=True, eq=False)
class PipelineStages:
    """The work the pipeline schedules (see the module docstring for each call's contract).

    ``description``: what the stages are (backend, precision, models, whether weights are
    random), copied into reports.
    """

    preprocess: Callable[[np.ndarray], Any]
    pose_cnn: Callable[[Any, Any], Any]
    place_cnn: Callable[[Any], Any]
    place_host: Callable[[Any], Any]
    description: dict = field(default_factory=dict)
    pose_host: Callable[[Any, Any, Any], Any] | None = None


# ------------------------------------------------------------------------------------------------
# Real stages


def preprocess_image(image: np.ndarray, size: tuple[int, int] = NETWORK_SIZE) -> np.ndarray:
    """``(H, W, 3) uint8`` RGB -> ``(1, 3, height, width) float32`` in [0, 1] at ``size`` (width, height).

    Resizing uses OpenCV's area interpolation when shrinking, bilinear otherwise (as
    :class:`dslam.data.kitti.KittiSequence` does). The networks' own normalisation (the pose net
    subtracts 0.5, the place encoder applies the ImageNet statistics) is inside the models.
    """
    import cv2

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"preprocess_image: expected an (H, W, 3) uint8 RGB image, got {image.shape} {image.dtype}")
    width, height = size
    if image.shape[:2] != (height, width):
        shrinking = width <= image.shape[1] and height <= image.shape[0]
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
    chw = np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32)
    chw *= np.float32(1.0 / 255.0)
    return chw[None]


def torch_stages(pose_net, recognizer, description: dict | None = None) -> PipelineStages:
    """Stages running the float PyTorch models (``inference_mode``, eval mode).

    ``pose_net``: a :class:`dslam.models.PoseNet`; ``recognizer``: a
    :class:`dslam.models.PlaceRecognizer` (``.cnn`` on the accelerator, ``.host`` on the host).
    Both must take the same image size. Torch's thread count is the caller's
    (``torch.set_num_threads``).
    """
    import torch

    config = pose_net.config
    size = (config.width, config.height)
    if tuple(recognizer.input_size) != size:
        raise ValueError(f"torch_stages: the pose net takes {size[0]}x{size[1]}, the place recognizer "
                         f"{recognizer.input_size[0]}x{recognizer.input_size[1]}")
    pose_net.eval()
    recognizer.eval()

    def pose_cnn(prev: np.ndarray, current: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            pair = torch.cat([torch.from_numpy(prev), torch.from_numpy(current)], dim=1)
            return pose_net(pair)[0].double().numpy()

    def place_cnn(current: np.ndarray) -> torch.Tensor:
        with torch.inference_mode():
            return recognizer.cnn(torch.from_numpy(current))

    def place_host(features: torch.Tensor) -> np.ndarray:
        with torch.inference_mode():
            return recognizer.host(features)[0].numpy()

    info = {"backend": "torch", "precision": "fp32", "size": list(size), "encoder": recognizer.config.encoder.name}
    info.update(description or {})
    return PipelineStages(lambda image: preprocess_image(image, size), pose_cnn, place_cnn, place_host, info)


def onnx_stages(pose_runner, place_runner, recognizer, size: tuple[int, int] = NETWORK_SIZE,
                description: dict | None = None) -> PipelineStages:
    """Stages whose CNNs run in ONNX Runtime sessions (the accelerator), the host part in torch.

    ``pose_runner(pair (1, 6, H, W) float32) -> (1, 6)`` and ``place_runner(images (1, 3, H, W)
    float32) -> (1, D, h, w)`` are callables on numpy arrays (the runners of
    :mod:`dslam.runtime.models`); ``recognizer.host`` does VLAD + PCA.
    """
    import torch

    def pose_cnn(prev: np.ndarray, current: np.ndarray) -> np.ndarray:
        return np.asarray(pose_runner(np.concatenate([prev, current], axis=1)), dtype=float)[0]

    def place_host(features: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return recognizer.host(torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32)))[0].numpy()

    info = {"backend": "onnxruntime", "size": list(size), "encoder": recognizer.config.encoder.name}
    info.update(description or {})
    return PipelineStages(lambda image: preprocess_image(image, size), pose_cnn, place_runner, place_host, info)


def refined_stages(stages: PipelineStages, camera, above_deg: float) -> PipelineStages:
    """``stages`` whose pose CNN re-estimates, on a de-rotated second image, the motions that turn
    more than ``above_deg`` degrees (:func:`dslam.vo.cnn.refine_by_derotation`, what
    ``dslam vo run`` does). ``camera``: the left camera at the networks' input size. The second
    run belongs to the same accelerator job, so T1 includes it for the frames it touches."""
    from dslam.geometry import vec6_from_se3
    from dslam.vo.cnn import check_refine_threshold, refine_by_derotation, rotation_angle_deg

    check_refine_threshold(above_deg)
    first_cnn = stages.pose_cnn

    def estimate(prev: np.ndarray, current_hwc: np.ndarray) -> np.ndarray:
        current = np.ascontiguousarray(current_hwc.transpose(2, 0, 1))[None]
        return se3_from_vec6(np.asarray(first_cnn(prev, current), dtype=float))

    def pose_cnn(prev: np.ndarray, current: np.ndarray) -> np.ndarray:
        vec = np.asarray(first_cnn(prev, current), dtype=float)
        motion = se3_from_vec6(vec)
        if rotation_angle_deg(motion) <= above_deg:
            return vec
        hwc = np.ascontiguousarray(np.asarray(current)[0].transpose(1, 2, 0))
        return vec6_from_se3(refine_by_derotation(estimate, prev, hwc, motion, camera))

    description = dict(stages.description, refine_above_deg=float(above_deg))
    return PipelineStages(stages.preprocess, pose_cnn, stages.place_cnn, stages.place_host, description,
                          stages.pose_host)


def direct_stages(stages: PipelineStages, refiner) -> PipelineStages:
    """``stages`` whose pose answers are refined by direct alignment (:mod:`dslam.vo.direct`), as
    ``dslam vo run`` does: the accelerator job runs the pose CNN and the depth net on the previous
    frame (so T1 includes the depth net), the host VO stage aligns (T2 includes it). ``refiner``: a
    :class:`~dslam.vo.direct.DirectRefiner` whose camera is the left camera at the networks' size.
    The previous pair's refined motion is the second start, as in a VO run."""
    if stages.pose_host is not None:
        raise ValueError("direct_stages: the stages already have a host pose stage")
    first_cnn = stages.pose_cnn
    previous: list[np.ndarray] = []  # the last refined motion (the host VO thread only)

    def to_image(network_input: np.ndarray) -> np.ndarray:
        chw = np.asarray(network_input)[0]
        return np.clip(np.rint(chw.transpose(1, 2, 0) * 255.0), 0, 255).astype(np.uint8)

    def pose_cnn(prev: np.ndarray, current: np.ndarray):
        return first_cnn(prev, current), refiner.depth(to_image(prev))

    def pose_host(prev: np.ndarray, current: np.ndarray, answer) -> np.ndarray:
        from dslam.geometry import vec6_from_se3

        vec, depth = answer
        result = refiner(to_image(prev), to_image(current), se3_from_vec6(np.asarray(vec, dtype=float)),
                         depth_a=depth, alternative=previous[-1] if previous else None)
        previous[:] = [result.a_from_b]
        return vec6_from_se3(result.a_from_b)

    description = dict(stages.description, direct_refinement=True,
                       depth_size=list(refiner.depth_size))
    return PipelineStages(stages.preprocess, pose_cnn, stages.place_cnn, stages.place_host, description, pose_host)


Backend = Literal["torch", "onnxruntime"]


def build_stages(
    encoder: str = "light_vgg",
    pose_model: str | Path | None = None,
    place_model: str | Path | None = None,
    backend: Backend = "torch",
    precision: Literal["fp32", "int8"] = "fp32",
    seed: int = 0,
    runners_factory: Callable[..., tuple[Callable, Callable]] | None = None,
) -> PipelineStages:
    """The pipeline's stages from the project's models.

    Pose net: ``pose_model`` (a pose-net file, see :mod:`dslam.vo.cnn`), else the shipped weights,
    else a randomly initialised :class:`~dslam.models.PoseNet` at 608x160. Place recognizer:
    ``place_model`` (a NetVLAD ``.pt``, see :func:`dslam.place.describe.load_describer`), else the
    shipped one when its encoder is ``encoder``, else a random one with the ``encoder`` preset
    (``'light_vgg'`` or ``'vgg16_conv5'``), K = 64, PCA to 128-D. Random weights time like trained
    ones but their poses and codes mean nothing: ``description['random_weights']`` lists them and
    a warning is issued.

    ``backend='torch'`` runs the float models in torch. ``backend='onnxruntime'`` runs the CNNs
    through ``runners_factory(pose_net, recognizer, precision=...) -> (pose_runner, place_runner)``
    (default: :func:`dslam.runtime.models.pipeline_runners`, when that module provides it).
    """
    import torch

    from dslam.models import PlaceConfig, PlaceRecognizer, PoseNet, PoseNetConfig
    from dslam.models.encoders import encoder_preset
    from dslam.vo.cnn import NoShippedWeightsError, load_pose_net

    random_parts: list[str] = []
    pose_source = str(pose_model) if pose_model is not None else "shipped"
    try:
        pose_net = load_pose_net(pose_model)
    except NoShippedWeightsError:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            pose_net = PoseNet(PoseNetConfig(height=NETWORK_SIZE[1], width=NETWORK_SIZE[0])).eval()
        random_parts.append("pose_net")
        pose_source = "random"
    size = (pose_net.config.width, pose_net.config.height)

    recognizer = None
    place_source = "random"
    if place_model is not None:
        from dslam.place.describe import load_describer

        recognizer = load_describer(place_model)
        if not isinstance(recognizer, PlaceRecognizer):
            raise ValueError(f"{place_model}: the pipeline needs a NetVLAD recognizer (.pt), not {type(recognizer).__name__}")
        place_source = str(place_model)
    else:
        from dslam.place.describe import SHIPPED_PLACE_MODEL

        if SHIPPED_PLACE_MODEL.is_file():
            shipped = PlaceRecognizer.load(SHIPPED_PLACE_MODEL)
            if shipped.config.encoder.name == encoder and tuple(shipped.input_size) == size:
                recognizer, place_source = shipped, "shipped"
    if recognizer is None:
        config = PlaceConfig(encoder=encoder_preset(encoder), height=size[1], width=size[0])
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            recognizer = PlaceRecognizer(config).eval()
        random_parts.append("place_recognizer")
    if random_parts:
        warnings.warn(
            f"pipeline stages use RANDOM weights for {', '.join(random_parts)} (no shipped weights): "
            "timings are valid, poses and codes are not",
            stacklevel=2,
        )
    description = {
        "pose_net": pose_source,
        "place_recognizer": place_source,
        "random_weights": random_parts,
        "precision": precision if backend == "onnxruntime" else "fp32",
    }
    if backend == "torch":
        if precision != "fp32":
            raise ValueError(f"build_stages: the torch backend runs fp32 models only, got precision={precision!r} "
                             "(int8 runs through backend='onnxruntime')")
        return torch_stages(pose_net, recognizer, description)
    if backend != "onnxruntime":
        raise ValueError(f"build_stages: backend must be 'torch' or 'onnxruntime', got {backend!r}")
    if runners_factory is None:
        runners_factory = _default_runners_factory()
    pose_runner, place_runner = runners_factory(pose_net, recognizer, precision=precision)
    return onnx_stages(pose_runner, place_runner, recognizer, size, description)


def _default_runners_factory() -> Callable[..., tuple[Callable, Callable]]:
    try:
        from dslam.runtime import models
    except ImportError as err:
        raise ValueError(f"backend 'onnxruntime' needs dslam.runtime.models ({err})") from None
    factory = getattr(models, "pipeline_runners", None)
    if factory is None:
        raise ValueError("backend 'onnxruntime': dslam.runtime.models has no pipeline_runners(pose_net, recognizer, precision=)")
    return factory
