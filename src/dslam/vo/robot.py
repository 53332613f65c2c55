"""The robots' odometry over a sequence folder: one function for ``dslam vo run`` and ``dslam slam``.

What a robot runs by default (``dslam agent``, :func:`dslam.runtime.stages.vo_stages`) and what
``dslam vo run --vo keyframe`` runs offline: the pose net (the shipped int8 ONNX model by
default, the fp32 one, or a ``.pt`` file in torch), its de-rotation refinement of turning pairs
(:func:`dslam.vo.cnn.refining`), and keyframe tracking with the depth net's depth
(:mod:`dslam.vo.keyframe`). Frames that cannot be read or tracked are bridged, never fatal.

Example::

    pose = load_pose_estimator()                      # shipped int8 pose net
    run = run_robot_vo("data/06", pose, max_frames=200)
    run.result.world_from_cam                         # (N, 4, 4) camera-0 poses, first the identity
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dslam.vo import DEFAULT_REFINE_ABOVE_DEG

__all__ = ["PoseEstimator", "RobotVORun", "ground_config_for", "keyframe_config_for", "load_pose_estimator",
           "open_for_pose", "parse_camera_height", "run_robot_vo"]


@dataclass(frozen=True, eq=False)
class PoseEstimator:
    """A pose net ready to run: ``estimate(image_a, image_b) -> a_from_b`` (4, 4), metric, on two
    ``(H, W, 3)`` uint8 RGB images at ``input_size`` ``(width, height)``.

    ``source``: the model file; ``runtime``: how it runs (``"torch, fp32"``, ``"ONNX Runtime,
    int8"``). ``net`` (a torch :class:`~dslam.models.PoseNet`) or ``runner`` (a
    :class:`~dslam.runtime.models.PoseRunner`): the model itself, for callers that need more
    than ``estimate`` (``dslam vo run --vo posenet``).
    """

    estimate: Callable[[np.ndarray, np.ndarray], np.ndarray]
    input_size: tuple[int, int]
    source: str
    runtime: str
    net: object | None = None
    runner: object | None = None


def load_pose_estimator(model: str | Path | None = None, precision: str | None = None,
                        threads: int = 1) -> PoseEstimator:
    """The pose net the robots run: ``model`` a ``.pt`` file (torch, fp32 only) or an ``.onnx``
    file (ONNX Runtime, as exported); ``None``: the shipped ONNX model of ``precision``
    (``"int8"`` by default, or ``"fp32"``). ``ValueError`` for a ``.pt`` asked to run in int8."""
    if model is not None and Path(model).suffix == ".pt":
        if precision == "int8":
            raise ValueError(f"{model}: a .pt pose net runs in float (torch); for int8 pass an .onnx file made by "
                             "'dslam quantize vo', or leave --model out to use the shipped int8 model")
        from dslam.vo.cnn import load_pose_net, pose_between

        net = load_pose_net(model)

        def estimate(image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
            return pose_between(net, image_a, image_b)

        return PoseEstimator(estimate, (net.config.width, net.config.height), str(model), "torch, fp32", net=net)
    from dslam.geometry import se3_from_vec6
    from dslam.runtime.models import load_pose_runner

    runner = load_pose_runner(precision or "int8", model, threads=threads)

    def estimate_onnx(image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
        return se3_from_vec6(np.asarray(runner(image_a, image_b), dtype=float))

    return PoseEstimator(estimate_onnx, tuple(runner.input_size), runner.source, f"ONNX Runtime, {runner.precision}",
                         runner=runner)


def open_for_pose(sequence_dir: str | Path, pose: PoseEstimator, camera: str = "auto", layout: str = "auto"):
    """The sequence's left images at the pose net's input size, from a folder of any layout
    (:func:`dslam.data.sequence.open_sequence`; its errors name the missing or malformed file)."""
    from dslam.data.sequence import open_sequence

    return open_sequence(sequence_dir, layout=layout, camera=camera, size=pose.input_size, load_right=False)


def parse_camera_height(text: str | float | None) -> str | float | None:
    """``--camera-height`` as given: ``"auto"`` (what the sequence states, :func:`dslam.data.sequence.camera_height_of`),
    ``"none"`` / ``None`` (no road-plane scale), or a height in metres (> 0)."""
    if text is None:
        return None
    if isinstance(text, str):
        word = text.strip().lower()
        if word == "auto":
            return "auto"
        if word in ("none", "off"):
            return None
        try:
            text = float(word)
        except ValueError:
            raise ValueError(f"camera height must be 'auto', 'none' or metres, got {text!r}") from None
    height = float(text)
    if not np.isfinite(height) or height <= 0:
        raise ValueError(f"camera height must be a positive number of metres, got {text!r}")
    return height


def ground_config_for(sequence_dir: str | Path, camera_height: str | float | None = "auto"):
    """The road-plane scale settings (:class:`~dslam.vo.ground.GroundConfig`) for a sequence, or
    ``None`` when off: ``camera_height`` as :func:`parse_camera_height` takes it (``"auto"``: the
    height the sequence folder states; a folder stating none runs without it)."""
    from dslam.data.sequence import camera_height_of
    from dslam.vo.ground import GroundConfig

    height = parse_camera_height(camera_height)
    if height == "auto":
        height = camera_height_of(sequence_dir)
    return None if height is None else GroundConfig(camera_height_m=height)


def keyframe_config_for(sequence_dir: str | Path, camera_height: str | float | None = "auto"):
    """The robots' :class:`~dslam.vo.keyframe.KeyframeConfig` for a sequence (its defaults, with the
    road-plane scale of :func:`ground_config_for`)."""
    from dslam.vo.keyframe import KeyframeConfig

    return KeyframeConfig(ground=ground_config_for(sequence_dir, camera_height))


@dataclass(frozen=True, eq=False)
class RobotVORun:
    """What :func:`run_robot_vo` ran and got: ``sequence`` (opened at the net's size), ``result``
    (:class:`~dslam.vo.keyframe.KeyframeVOResult`: poses, keyframes, bridged frames, timings),
    ``depth`` (the :class:`~dslam.vo.direct.DirectRefiner` whose depth net made the keyframes'
    depth) and ``refine_above_deg`` (None: no de-rotation refinement)."""

    sequence: object
    result: object
    depth: object
    refine_above_deg: float | None


def run_robot_vo(
    sequence_dir: str | Path,
    pose: PoseEstimator,
    camera: str = "auto",
    refine_above_deg: float | None = DEFAULT_REFINE_ABOVE_DEG,
    depth_model: str | Path | None = None,
    max_frames: int | None = None,
    on_frame: Callable | None = None,
    layout: str = "auto",
    camera_height: str | float | None = "auto",
) -> RobotVORun:
    """The robots' keyframe VO over a sequence folder of any layout (see the module docstring;
    ``layout``: :func:`dslam.data.sequence.open_sequence`'s, detected by default).

    ``pose``: :func:`load_pose_estimator`'s answer; ``refine_above_deg``: de-rotate pairs turning
    more than this (None: never); ``depth_model``: the keyframes' depth net (default: the shipped
    one); ``max_frames``: the first N frames only; ``on_frame``: called with each frame's
    :class:`~dslam.vo.keyframe.TrackResult`; ``camera_height``: the road-plane metric scale
    (:func:`ground_config_for`; default: on when the sequence states its camera's height).
    """
    from dslam.vo.cnn import refining
    from dslam.vo.direct import DirectRefiner
    from dslam.vo.keyframe import KeyframeTracker, run_keyframe_vo

    sequence = open_for_pose(sequence_dir, pose, camera, layout)
    depth = DirectRefiner.load(sequence.camera, depth_model)
    tracker = KeyframeTracker(sequence.camera, depth.depth, keyframe_config_for(sequence_dir, camera_height))
    estimate = pose.estimate if refine_above_deg is None else refining(pose.estimate, sequence.camera, refine_above_deg)
    result = run_keyframe_vo(sequence, estimate, tracker, max_frames=max_frames, on_frame=on_frame)
    return RobotVORun(sequence, result, depth, refine_above_deg)
