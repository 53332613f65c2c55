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
* ``place_segments`` (optional): ``place_cnn`` as a chain of callables, ``f_k(...(f_1(input)))``
  equal to ``place_cnn(input)`` (:mod:`dslam.runtime.segments`); when set, the accelerator runs
  each as its own job with pose jobs first between them, and eq. 3 plans with the longest one
* ``place_host(feature map) -> (D,) code``                               (host NetVLAD thread)
* ``pose_host(input_prev, input, pose_cnn's answer) -> (6,)`` (optional)  (host VO thread)
  when set, the pose CNN's answer goes through it before composition, and ``pose_cnn`` may
  answer anything ``pose_host`` takes; its time is part of T2 (the timing conventions of
  :mod:`dslam.runtime.pipeline`)
* ``host_vo`` (optional, instead of ``pose_host``): a stateful host VO stage (:class:`HostVO`;
  :func:`keyframe_stages`: keyframe-based direct tracking) that sees every frame in order: the
  first usable one, each pose-CNN answer, and the frames to bridge; it may ask for
  ``depth_cnn(image)`` (accelerator, first in line) through the ``depth`` callable it is given:
  the host VO thread waits for it, the wait is not counted in T2, and the depth jobs' time is
  added to the T1 samples amortised over the frames they span (the scheduler plans throughput)

Real stages resize each frame to the networks' size (:data:`NETWORK_SIZE` by default) and run
the project's models in torch (:func:`torch_stages`) or the CNNs in ONNX Runtime
(:func:`onnx_stages`); :func:`refined_stages` and :func:`keyframe_stages` wrap stages with the
refinement and the keyframe tracking of ``dslam vo run``; :func:`build_stages` makes stages from the shipped (or random)
weights.
"""
from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

from dslam.geometry import se3_from_vec6, se3_inverse, vec6_from_se3

__all__ = [
    "NETWORK_SIZE",
    "Backend",
    "PipelineStages",
    "VO_METHODS",
    "HostVO",
    "KeyframeHost",
    "build_stages",
    "keyframe_stages",
    "onnx_stages",
    "preprocess_image",
    "refined_stages",
    "torch_stages",
    "vo_stages",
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
    host_vo: "HostVO | None" = None
    depth_cnn: Callable[[Any], Any] | None = None
    place_segments: tuple[Callable[[Any], Any], ...] | None = None

    def __post_init__(self) -> None:
        if self.place_segments is not None and len(self.place_segments) == 0:
            raise ValueError("PipelineStages: place_segments must hold at least one callable (or be None)")
        if self.host_vo is not None and self.pose_host is not None:
            raise ValueError("PipelineStages: give a pose_host or a host_vo stage, not both")
        if self.host_vo is not None and self.depth_cnn is None:
            raise ValueError("PipelineStages: a host_vo stage needs a depth_cnn to ask for keyframe depth")


class HostVO(Protocol):
    """A stateful host VO stage: sees every frame in order (the pipeline's host VO thread).

    Every call returns ``(6,)`` ``[tx, ty, tz, rx, ry, rz]``: the left camera's motion from the
    previous frame's pose (bridged frames included) to this frame's. ``depth(image)`` runs the
    stages' ``depth_cnn`` on the accelerator and returns its answer.
    """

    keyframes: list[int]

    def first(self, network_input: Any, depth: Callable[[Any], Any]) -> np.ndarray:
        """The first usable frame (the origin, or the end of a bridge at the start)."""

    def step(self, prev_input: Any, network_input: Any, answer: Any, depth: Callable[[Any], Any]) -> np.ndarray:
        """A frame with the pose CNN's answer for the last usable frame and it."""

    def bridge(self, reason: str) -> np.ndarray:
        """A frame that cannot be used (``reason``)."""

    def check(self, image: np.ndarray) -> str | None:
        """Why the camera's ``image`` cannot be used, or None."""

    def reset(self) -> None:
        """Forget every frame seen (after the pipeline's calibration)."""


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
    :mod:`dslam.runtime.models`); ``recognizer.host`` does VLAD + PCA. A place runner with
    ``segments`` (:class:`dslam.runtime.segments.SegmentedPlaceRunner`) gives the stages its
    ``place_segments``.
    """
    import torch

    def pose_cnn(prev: np.ndarray, current: np.ndarray) -> np.ndarray:
        return np.asarray(pose_runner(np.concatenate([prev, current], axis=1)), dtype=float)[0]

    def place_host(features: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return recognizer.host(torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32)))[0].numpy()

    info = {"backend": "onnxruntime", "size": list(size), "encoder": recognizer.config.encoder.name}
    segments = getattr(place_runner, "segments", None)
    if segments is not None:
        info["place_segments"] = len(segments)
    info.update(description or {})
    return PipelineStages(lambda image: preprocess_image(image, size), pose_cnn, place_runner, place_host, info,
                          place_segments=None if segments is None else tuple(segments))


def refined_stages(stages: PipelineStages, camera, above_deg: float) -> PipelineStages:
    """``stages`` whose pose CNN re-estimates, on a de-rotated second image, the motions that turn
    more than ``above_deg`` degrees (:func:`dslam.vo.cnn.refine_by_derotation`, what
    ``dslam vo run`` does). ``camera``: the left camera at the networks' input size. The second
    run belongs to the same accelerator job, so T1 includes it for the frames it touches."""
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
    return replace(stages, pose_cnn=pose_cnn, description=description)


def _to_image(network_input: np.ndarray) -> np.ndarray:
    """The ``(H, W, 3) uint8`` RGB image of a ``(1, 3, H, W)`` network input in [0, 1] (exact for
    inputs made by :func:`preprocess_image`)."""
    chw = np.asarray(network_input)[0]
    return np.clip(np.rint(chw.transpose(1, 2, 0) * 255.0), 0, 255).astype(np.uint8)


class KeyframeHost:
    """:class:`HostVO` of the keyframe tracker (:class:`dslam.vo.keyframe.KeyframeTracker`): the
    same tracking as ``dslam vo run``, frame by frame in the host VO thread, with the keyframes'
    depth from the accelerator. ``tracker``: at the networks' input size."""

    def __init__(self, tracker) -> None:
        self.tracker = tracker
        self.reset()

    @property
    def keyframes(self) -> list[int]:
        return self.tracker.keyframes

    def reset(self) -> None:
        self.tracker.reset()
        self._left_world_from_last = np.eye(4)

    def _motion(self, outcome) -> np.ndarray:
        motion = vec6_from_se3(se3_inverse(self._left_world_from_last) @ outcome.world_from_cam)
        self._left_world_from_last = outcome.world_from_cam
        return motion

    def first(self, network_input: np.ndarray, depth) -> np.ndarray:
        self.tracker.depth = depth
        return self._motion(self.tracker.track(_to_image(network_input), None))

    def step(self, prev_input: np.ndarray, network_input: np.ndarray, answer, depth) -> np.ndarray:
        self.tracker.depth = depth
        prev_from_cam = se3_from_vec6(np.asarray(answer, dtype=float))
        return self._motion(self.tracker.track(_to_image(network_input), prev_from_cam))

    def bridge(self, reason: str) -> np.ndarray:
        return self._motion(self.tracker.bridge(reason))

    def check(self, image: np.ndarray) -> str | None:
        from dslam.vo.keyframe import image_problem

        return image_problem(image, self.tracker.config.min_contrast)


def keyframe_stages(stages: PipelineStages, camera, depth, config=None) -> PipelineStages:
    """``stages`` whose host VO tracks every frame against a keyframe (:mod:`dslam.vo.keyframe`),
    as ``dslam vo run`` does: the pose CNN's answer (after ``stages``' own refinements) is the
    initial guess, the depth CNN runs on keyframes only, on the accelerator (``depth(image (H, W,
    3) uint8) -> (h, w) metres``, e.g. :meth:`dslam.vo.direct.DirectRefiner.depth`), and the
    alignment runs in the host VO thread (T2). ``camera``: the left camera at the networks'
    input size; ``config``: a :class:`~dslam.vo.keyframe.KeyframeConfig` (default: its defaults).
    Unreadable, black or saturated frames are bridged (the report lists them)."""
    from dslam.vo.keyframe import KeyframeConfig, KeyframeTracker

    if stages.pose_host is not None or stages.host_vo is not None:
        raise ValueError("keyframe_stages: the stages already have a host pose stage")
    config = KeyframeConfig() if config is None else config
    host = KeyframeHost(KeyframeTracker(camera, depth, config))
    description = dict(stages.description, vo="keyframe", keyframe_config={
        "max_distance_m": config.max_distance_m, "max_rotation_deg": config.max_rotation_deg,
        "min_overlap": config.min_overlap, "max_frames": config.max_frames,
        "camera_height_m": config.ground.camera_height_m if config.ground is not None else None})
    return replace(stages, description=description, host_vo=host, depth_cnn=depth)


Backend = Literal["torch", "onnxruntime"]

#: ``place_segments="auto"`` cuts the place encoder at its pools when one image costs more than this
#: many multiply-accumulates: VGG-16 (29.7 G at 608x160, about 170 ms int8 on one AVX2 core, more
#: than three frame periods at 20 fps) is cut, the light encoder (1.48 G, 10-20 ms) runs whole.
SEGMENT_ABOVE_MACS = 5e9


def build_stages(
    encoder: str = "light_vgg",
    pose_model: str | Path | None = None,
    place_model: str | Path | None = None,
    backend: Backend = "torch",
    precision: Literal["fp32", "int8"] = "fp32",
    seed: int = 0,
    runners_factory: Callable[..., tuple[Callable, Callable]] | None = None,
    place_segments: Literal["auto", "pool", "conv"] | None = "auto",
    place_threads: int | None = None,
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

    ``place_segments`` (ONNX Runtime only): run the place encoder as a chain of jobs cut at its
    pools (``"pool"``) or convolutions (``"conv"``) so that pose jobs run between them
    (:mod:`dslam.runtime.segments`); ``"auto"``: at the pools when the encoder costs more than
    :data:`SEGMENT_ABOVE_MACS` per image, else whole; ``None``: whole. The factory is then called
    with ``place_segments=`` too. ``place_threads``: intra-op threads of the place CNN's sessions
    (ONNX Runtime; None: the factory's default, one), passed on as ``place_threads=`` when given.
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
        if place_segments not in (None, "auto") or place_threads is not None:
            raise ValueError("build_stages: place_segments and place_threads are for backend='onnxruntime' only")
        if precision != "fp32":
            raise ValueError(f"build_stages: the torch backend runs fp32 models only, got precision={precision!r} "
                             "(int8 runs through backend='onnxruntime')")
        return torch_stages(pose_net, recognizer, description)
    if backend != "onnxruntime":
        raise ValueError(f"build_stages: backend must be 'torch' or 'onnxruntime', got {backend!r}")
    if runners_factory is None:
        runners_factory = _default_runners_factory()
    cut = _resolve_segments(place_segments, recognizer)
    options = {} if cut is None else {"place_segments": cut}
    if place_threads is not None:
        if place_threads < 1:
            raise ValueError(f"build_stages: place_threads must be >= 1, got {place_threads}")
        options["place_threads"] = place_threads
        description["place_threads"] = place_threads
    pose_runner, place_runner = runners_factory(pose_net, recognizer, precision=precision, **options)
    return onnx_stages(pose_runner, place_runner, recognizer, size, description)


def _resolve_segments(place_segments: str | None, recognizer) -> str | None:
    """Where to cut the recognizer's encoder (``build_stages``' ``place_segments``), or None."""
    from dslam.models.encoders import conv_macs
    from dslam.runtime.segments import CUTS

    if place_segments is None:
        return None
    if place_segments == "auto":
        config = recognizer.config
        macs = conv_macs(config.encoder, config.height, config.width)
        return "pool" if macs > SEGMENT_ABOVE_MACS else None
    if place_segments not in CUTS:
        raise ValueError(f"build_stages: place_segments must be 'auto', {', '.join(map(repr, CUTS))} or None, "
                         f"got {place_segments!r}")
    return place_segments


def _default_runners_factory() -> Callable[..., tuple[Callable, Callable]]:
    try:
        from dslam.runtime import models
    except ImportError as err:
        raise ValueError(f"backend 'onnxruntime' needs dslam.runtime.models ({err})") from None
    factory = getattr(models, "pipeline_runners", None)
    if factory is None:
        raise ValueError("backend 'onnxruntime': dslam.runtime.models has no pipeline_runners(pose_net, recognizer, precision=)")
    return factory


#: The robots' VO (``dslam agent --vo``, ``dslam bench pipeline --vo``, ``dslam vo run --vo``):
#: ``keyframe`` (:mod:`dslam.vo.keyframe`, the default) or ``posenet`` (the pose net alone, with
#: its de-rotation refinement; for comparison).
VO_METHODS = ("keyframe", "posenet")


def vo_stages(stages: PipelineStages, camera, vo: str = "keyframe", refine_above_deg: float | None = None,
              depth_model: str | Path | None = None, keyframe_config=None) -> PipelineStages:
    """``stages`` with the VO a robot runs: the de-rotation refinement of turning pairs above
    ``refine_above_deg`` (:func:`refined_stages`; ``None``: none), then, for ``vo="keyframe"``,
    keyframe tracking with the depth net of ``depth_model`` (default: the shipped one) on the
    accelerator (:func:`keyframe_stages`). ``camera``: the left camera at the networks' size. The
    one place the agents and the pipeline benchmark make their VO."""
    if vo not in VO_METHODS:
        raise ValueError(f"vo must be one of {VO_METHODS}, got {vo!r}")
    if refine_above_deg is not None:
        stages = refined_stages(stages, camera, refine_above_deg)
    if vo == "keyframe":
        from dslam.vo.direct import DirectRefiner

        refiner = DirectRefiner.load(camera, depth_model)
        stages = keyframe_stages(stages, camera, refiner.depth, keyframe_config)
        stages = replace(stages, description=dict(stages.description, depth_size=list(refiner.depth_size),
                                                  depth_backend=refiner.backend))
    return stages
