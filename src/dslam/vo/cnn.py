"""Monocular CNN visual odometry: the Depth-VO-Feat pose net run frame to frame over a sequence.

For every consecutive pair of left images ``(t, t+1)`` the pose net predicts
``cam_t_from_cam_{t+1}`` (metric, as stereo training made it) and the trajectory grows as
``world_from_cam[t+1] = world_from_cam[t] @ cam_t_from_cam_{t+1}``, the first pose the identity.
Only left images are read. The net tracks the left camera; the result is converted to camera 0
with ``sequence.cam0_from_left`` so that it compares with the sequence's ground truth (for the
simulator and KITTI's gray camera the two coincide).

Large rotations: de-rotation refinement
---------------------------------------
The net underestimates sharp turns (on the simulated KITTI 10 route, pairs turning more than 3
degrees came out at 0.67 of their true yaw). With ``refine_above_deg`` set, a pair whose first
estimate ``a_from_b = [R | t]`` turns more than that is estimated again on a de-rotated second
image: ``b`` is warped by the infinite homography ``H = K R K^-1`` into a virtual camera ``b'`` at
``b``'s centre with ``a``'s orientation (exact for any depth, since a rotation moves every pixel
independently of its depth; borders replicated), the net estimates the small remainder
``a_from_b'``, and ``a_from_b = a_from_b' @ [R | 0]``. ``K`` is the sequence's left camera at
the net's input size. Chosen on the validation sequences (``docs/training.md``): 0.5 degree, one
refinement; it costs a second net run on the pairs it touches (44 % of the pairs of the
simulated KITTI 09 route, 27 % of KITTI 10's).

Direct refinement with the depth net
------------------------------------
With ``direct`` (a :class:`~dslam.vo.direct.DirectRefiner`), every pair's answer, after the
de-rotation above, is refined by direct image alignment through the depth net's depth of the
pair's first frame, the previous pair's motion a second start (:mod:`dslam.vo.direct`). It is what
``dslam vo run`` does by default: on the simulated KITTI 09 / 10 routes it takes t_err from 7.5 /
9.5 % to 2.9 / 3.7 % (int8; ``docs/training.md``).

Pose-net files
--------------
A pose-net file is a ``torch.save`` dict holding at least ``"pose_net"`` (a state dict) and
``"pose_config"`` (the :class:`~dslam.models.PoseNetConfig` fields); training checkpoints
(:mod:`dslam.train.trainer`) and exported weights (``posenet.pt``) both qualify. The shipped
weights live at :data:`SHIPPED_WEIGHTS` with a JSON card beside them (:data:`SHIPPED_CARD`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from dslam.data.kitti import KittiSequence
from dslam.geometry import se3_from_vec6, se3_inverse, vec6_from_se3
from dslam.models import PoseNet, PoseNetConfig, pose_vec_to_matrix
from dslam.models.files import read_model_file
from dslam.models.inputs import image_to_tensor
from dslam.vo import DEFAULT_REFINE_ABOVE_DEG  # re-exported: the threshold of the module docstring

__all__ = [
    "SHIPPED_CARD",
    "SHIPPED_WEIGHTS",
    "DEFAULT_REFINE_ABOVE_DEG",
    "CnnVOResult",
    "NoShippedWeightsError",
    "fuse_both_orders",
    "load_pose_net",
    "open_sequence_for",
    "pose_between",
    "pose_config_from_dict",
    "check_refine_threshold",
    "derotated",
    "refine_by_derotation",
    "refining",
    "rotation_angle_deg",
    "run_cnn_vo",
    "run_runner_vo",
]

#: Where the shipped pose-net weights are looked for, and their JSON card.
SHIPPED_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "posenet.pt"
SHIPPED_CARD = SHIPPED_WEIGHTS.with_suffix(".json")


class NoShippedWeightsError(FileNotFoundError):
    """No pose-net weights are shipped with this copy of dslam (the message says how to train some)."""


def pose_config_from_dict(values: dict) -> PoseNetConfig:
    """A :class:`PoseNetConfig` from its fields as stored in a file (lists become tuples)."""
    known = {f.name for f in fields(PoseNetConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown PoseNetConfig fields {unknown}")
    return PoseNetConfig(**{key: tuple(v) if isinstance(v, list) else v for key, v in values.items()})


def load_pose_net(path: str | Path | None = None) -> PoseNet:
    """Load a pose net from a pose-net file (see the module docstring), in eval mode.

    ``path=None`` loads the shipped weights, raising :class:`NoShippedWeightsError` when there
    are none. Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file
    for one that is not a pose-net file.
    """
    if path is None:
        if not SHIPPED_WEIGHTS.is_file():
            raise NoShippedWeightsError(
                f"no shipped pose-net weights at {SHIPPED_WEIGHTS}: train them with "
                "'dslam train vo --recipe sim-v1 --run-dir RUN' (see docs/training.md) and pass "
                "--model RUN/stage3/posenet.pt, or copy that file and its .json card there"
            )
        path = SHIPPED_WEIGHTS
    path = Path(path)
    content = read_model_file(path, "pose-net file", ("pose_net", "pose_config"))
    if content["pose_net"] is None:
        raise ValueError(f"{path}: this checkpoint has no pose net (a stage-1, depth-only training run)")
    try:
        net = PoseNet(pose_config_from_dict(content["pose_config"]))
        net.load_state_dict(content["pose_net"])
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{path}: pose-net weights do not fit their configuration ({err})") from None
    return net.eval()


def open_sequence_for(pose_net: PoseNet, path: str | Path, camera: str = "auto", layout: str = "auto") -> KittiSequence:
    """Open a sequence folder of any layout (:func:`dslam.data.sequence.open_sequence`) with its
    left images at ``pose_net``'s input size."""
    from dslam.data.sequence import open_sequence

    config = pose_net.config
    return open_sequence(path, layout=layout, camera=camera, size=(config.width, config.height), load_right=False)


def pose_between(pose_net: PoseNet, image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
    """``cam_a_from_cam_b`` (4x4, metric) predicted by ``pose_net`` for two RGB images at its input size.

    The same call as one step of :func:`run_cnn_vo` (``a`` the earlier frame there); the server
    uses it on two robots' frames at a place match.
    """
    config = pose_net.config
    for name, image in (("image_a", image_a), ("image_b", image_b)):
        if image.shape[:2] != (config.height, config.width):
            raise ValueError(f"pose_between: {name} is {image.shape[1]}x{image.shape[0]}, "
                             f"the pose net takes {config.width}x{config.height}")
    was_training = pose_net.training
    pose_net.eval()
    try:
        with torch.inference_mode():
            stacked = torch.cat([image_to_tensor(image_a), image_to_tensor(image_b)], dim=0)[None]
            return pose_vec_to_matrix(pose_net(stacked))[0].double().numpy()
    finally:
        pose_net.train(was_training)


def derotated(image: np.ndarray, rotation: np.ndarray, camera) -> np.ndarray:
    """``image`` (camera ``b``) as seen by a camera at the same centre turned by ``rotation``.

    ``rotation``: the 3x3 rotation of ``a_from_b``; the result is the view of ``b'``, the camera
    at ``b``'s centre with ``a``'s orientation (``b'_from_b = [rotation | 0]``), through the infinite
    homography ``K rotation K^-1`` (``camera``: a :class:`~dslam.geometry.PinholeCamera` of the
    image's size). Pixels that come from outside ``image`` repeat its border.
    """
    import cv2

    height, width = image.shape[:2]
    if (camera.width, camera.height) != (width, height):
        raise ValueError(f"derotated: the image is {width}x{height}, the camera {camera.width}x{camera.height}")
    rotation = np.asarray(rotation, dtype=float)
    if rotation.shape != (3, 3):
        raise ValueError(f"derotated: expected a 3x3 rotation, got shape {rotation.shape}")
    homography = camera.K @ rotation @ np.linalg.inv(camera.K)
    return cv2.warpPerspective(image, homography, (width, height), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)


def rotation_angle_deg(motion: np.ndarray) -> float:
    """Angle of the rotation part of a 4x4 motion, in degrees (``atan2`` of sine and cosine, exact
    for small angles too, where ``arccos`` of the trace loses them)."""
    rotation = np.asarray(motion, dtype=float)[:3, :3]
    cosine = (np.trace(rotation) - 1.0) / 2.0
    axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    return float(np.degrees(np.arctan2(np.linalg.norm(axis) / 2.0, cosine)))


def refine_by_derotation(estimate, image_a: np.ndarray, image_b: np.ndarray, a_from_b: np.ndarray, camera,
                         iterations: int = 1) -> np.ndarray:
    """``a_from_b`` re-estimated on de-rotated images (module docstring), ``iterations`` times.

    ``estimate(image_a, image_b) -> 4x4 a_from_b`` is the pose net (or its runner); ``a_from_b``
    its first answer for the pair.
    """
    if iterations < 1:
        raise ValueError(f"refine_by_derotation: iterations must be >= 1, got {iterations}")
    motion = np.asarray(a_from_b, dtype=float)
    for _ in range(iterations):
        rotation = motion[:3, :3].copy()
        remainder = estimate(image_a, derotated(image_b, rotation, camera))
        turned = np.eye(4)
        turned[:3, :3] = rotation
        motion = remainder @ turned
    return motion


def refining(estimate, camera, above_deg: float):
    """``estimate(image_a, image_b) -> a_from_b`` that refines by de-rotation the answers turning
    more than ``above_deg`` degrees (``camera``: the images' intrinsics)."""
    check_refine_threshold(above_deg)

    def refined(image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
        motion = estimate(image_a, image_b)
        if rotation_angle_deg(motion) > above_deg:
            motion = refine_by_derotation(estimate, image_a, image_b, motion, camera)
        return motion

    return refined


@dataclass(frozen=True, eq=False)
class CnnVOResult:
    """Output of :func:`run_cnn_vo`.

    ``world_from_cam`` (N, 4, 4): camera-0 poses (KITTI's convention), the first the identity.
    ``cam_t_from_cam_t1`` (N-1, 4, 4): the net's left-camera motions between consecutive frames.
    ``pair_time_ms`` (N-1,): wall time of the net on each pair (preprocessing and reading
    excluded; a batched run divides each batch's time among its pairs; refinements included).
    ``refined`` (N-1,) bool: the pairs refined by de-rotation (all False without ``refine_above_deg``).
    ``direct`` (N-1,) bool: the pairs whose direct refinement (:mod:`dslam.vo.direct`) was kept,
    ``None`` without one; ``depth_time_ms`` / ``align_time_ms`` (N-1,): its two parts per pair (the
    depth net on the pair's first frame, the alignment), not in ``pair_time_ms``.
    """

    world_from_cam: np.ndarray
    cam_t_from_cam_t1: np.ndarray
    pair_time_ms: np.ndarray
    refined: np.ndarray | None = None
    direct: np.ndarray | None = None
    depth_time_ms: np.ndarray | None = None
    align_time_ms: np.ndarray | None = None

    @property
    def time_ms(self) -> np.ndarray:
        """(N-1,) the whole time per pair: the pose net, its refinements, the depth net and alignment."""
        total = self.pair_time_ms.copy()
        for part in (self.depth_time_ms, self.align_time_ms):
            if part is not None:
                total = total + part
        return total


class _DirectPass:
    """Runs a :class:`~dslam.vo.direct.DirectRefiner` over the pairs of a run, recording what it did."""

    def __init__(self, refiner, pairs: int) -> None:
        self.refiner = refiner
        self.kept = np.zeros(pairs, dtype=bool)
        self.depth_ms = np.zeros(pairs)
        self.align_ms = np.zeros(pairs)
        self.previous: np.ndarray | None = None

    def __call__(self, pair: int, image_a: np.ndarray, image_b: np.ndarray, motion: np.ndarray) -> np.ndarray:
        # the previous pair's motion is the second start (constant velocity)
        result = self.refiner(image_a, image_b, motion, alternative=self.previous)
        self.previous = result.a_from_b
        self.kept[pair] = result.accepted
        self.depth_ms[pair] = self.refiner.depth_ms
        self.align_ms[pair] = self.refiner.align_ms
        return result.a_from_b

    @staticmethod
    def fields(direct: "_DirectPass | None") -> dict:
        if direct is None:
            return {}
        return {"direct": direct.kept, "depth_time_ms": direct.depth_ms, "align_time_ms": direct.align_ms}


def _check_direct(direct, camera) -> None:
    if direct is not None and (direct.camera.width, direct.camera.height) != (camera.width, camera.height):
        raise ValueError(f"direct refinement: its camera is {direct.camera.width}x{direct.camera.height}, "
                         f"the sequence's {camera.width}x{camera.height}")


def fuse_both_orders(forward_vec: np.ndarray, backward_vec: np.ndarray) -> np.ndarray:
    """One ``cam_a_from_cam_b`` 4x4 from the net's answers for ``(a, b)`` and for ``(b, a)``.

    ``forward_vec``: ``(6,)`` prediction for ``(a, b)``, i.e. ``a_from_b``; ``backward_vec``: for
    ``(b, a)``, i.e. ``b_from_a``, inverted here. The two estimates of ``a_from_b`` are averaged
    as 6-vectors (translation, axis-angle), exact enough for the small motions between frames. A
    bias the net adds in both orders (the same drift whichever frame comes first) cancels.
    """
    inverted = vec6_from_se3(se3_inverse(se3_from_vec6(np.asarray(backward_vec, dtype=float))))
    return se3_from_vec6(0.5 * (np.asarray(forward_vec, dtype=float) + inverted))


def run_cnn_vo(
    sequence: KittiSequence,
    pose_net: PoseNet,
    max_frames: int | None = None,
    batch_size: int = 1,
    both_orders: bool = False,
    refine_above_deg: float | None = None,
    direct=None,
) -> CnnVOResult:
    """Run ``pose_net`` over consecutive left images of ``sequence`` and compose the trajectory.

    ``sequence`` must deliver images at the net's input size (open it with
    :func:`open_sequence_for`). ``max_frames`` keeps the first frames only. ``batch_size`` > 1
    runs several pairs per call (faster, for validation); 1 measures per-frame latency as a robot
    would see it. ``both_orders``: also run every pair reversed and fuse the two answers
    (:func:`fuse_both_orders`; twice the network time, for a net trained on reversed pairs).
    ``refine_above_deg``: refine pairs turning more than this by de-rotation (module docstring;
    ``None``, the default, never). ``direct``: a :class:`~dslam.vo.direct.DirectRefiner` at the
    sequence's size: every pair's answer (after de-rotation) is then refined by direct alignment
    with the depth net's depth of its first frame (``None``, the default: the nets' answers). The
    net's train/eval mode is restored afterwards.
    """
    config = pose_net.config
    if sequence.size != (config.width, config.height):
        raise ValueError(
            f"{sequence.path}: opened at size {sequence.size}, the pose net takes {config.width}x{config.height} "
            "(open it with open_sequence_for)"
        )
    if config.channels_per_image != 3:
        raise ValueError(f"run_cnn_vo: the pose net takes {config.channels_per_image}-channel images, frames are RGB")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    count = len(sequence) if max_frames is None else min(int(max_frames), len(sequence))
    if count < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    check_refine_threshold(refine_above_deg)
    _check_direct(direct, sequence.camera)
    motions = np.zeros((max(count - 1, 0), 4, 4))
    pair_time_ms = np.zeros(max(count - 1, 0))
    refined = np.zeros(max(count - 1, 0), dtype=bool)
    direct_pass = None if direct is None else _DirectPass(direct, max(count - 1, 0))

    def estimate(image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
        if not both_orders:
            return pose_between(pose_net, image_a, image_b)
        stacked = torch.stack([torch.cat([image_to_tensor(image_a), image_to_tensor(image_b)]),
                               torch.cat([image_to_tensor(image_b), image_to_tensor(image_a)])])
        forward, backward = pose_net(stacked).double().numpy()
        return fuse_both_orders(forward, backward)

    was_training = pose_net.training
    pose_net.eval()
    try:
        with torch.inference_mode():
            previous_image = sequence.frame(0).left
            previous = image_to_tensor(previous_image)
            for start in range(0, count - 1, batch_size):
                stop = min(start + batch_size, count - 1)
                pairs, images = [], [previous_image]  # images: the batch's frames start..stop, for refinement
                for index in range(start + 1, stop + 1):
                    previous_image = sequence.frame(index).left
                    current = image_to_tensor(previous_image)
                    images.append(previous_image)
                    pairs.append(torch.cat([previous, current], dim=0))
                    previous = current
                stacked = torch.stack(pairs)
                if both_orders:
                    stacked = torch.cat([stacked, torch.cat([stacked[:, 3:], stacked[:, :3]], dim=1)])
                tick = time.perf_counter()
                pose_vec = pose_net(stacked)
                elapsed_ms = (time.perf_counter() - tick) * 1e3
                if both_orders:
                    forward, backward = pose_vec.double().numpy().reshape(2, stop - start, 6)
                    motions[start:stop] = [fuse_both_orders(f, b) for f, b in zip(forward, backward)]
                else:
                    motions[start:stop] = pose_vec_to_matrix(pose_vec).double().numpy()
                pair_time_ms[start:stop] = elapsed_ms / (stop - start)
                if refine_above_deg is not None:
                    for pair in range(start, stop):
                        if rotation_angle_deg(motions[pair]) > refine_above_deg:
                            tick = time.perf_counter()
                            motions[pair] = refine_by_derotation(estimate, images[pair - start],
                                                                 images[pair - start + 1], motions[pair],
                                                                 sequence.camera)
                            pair_time_ms[pair] += (time.perf_counter() - tick) * 1e3
                            refined[pair] = True
                if direct_pass is not None:
                    for pair in range(start, stop):
                        motions[pair] = direct_pass(pair, images[pair - start], images[pair - start + 1], motions[pair])
    finally:
        pose_net.train(was_training)
    return CnnVOResult(_trajectory(sequence, motions), motions, pair_time_ms, refined, **_DirectPass.fields(direct_pass))


def _trajectory(sequence: KittiSequence, motions: np.ndarray) -> np.ndarray:
    """Camera-0 ``world_from_cam`` of the left camera's composed motions (module docstring)."""
    left_world_from_cam = np.tile(np.eye(4), (len(motions) + 1, 1, 1))
    for index, motion in enumerate(motions):
        left_world_from_cam[index + 1] = left_world_from_cam[index] @ motion
    cam0_from_left = sequence.cam0_from_left
    return cam0_from_left @ left_world_from_cam @ se3_inverse(cam0_from_left)


def check_refine_threshold(refine_above_deg: float | None) -> None:
    """Raise ``ValueError`` unless the refinement threshold is ``None`` or a finite angle >= 0."""
    if refine_above_deg is not None and not (np.isfinite(refine_above_deg) and refine_above_deg >= 0):
        raise ValueError(f"refine_above_deg must be a finite angle >= 0 or None, got {refine_above_deg}")


def run_runner_vo(
    sequence: KittiSequence,
    runner,
    max_frames: int | None = None,
    both_orders: bool = False,
    refine_above_deg: float | None = None,
    direct=None,
) -> CnnVOResult:
    """:func:`run_cnn_vo` with the pose net in ONNX Runtime: ``runner(img_t, img_t1) -> (6,)``
    ``cam_t_from_cam_{t+1}`` (a :class:`dslam.runtime.models.PoseRunner`, int8 or fp32), one pair
    at a time as on the robot. ``sequence`` must deliver images at the runner's input size.
    ``both_orders``, ``refine_above_deg``, ``direct``: as in :func:`run_cnn_vo` (each runner call timed)."""
    width, height = runner.input_size
    if sequence.size != (width, height):
        raise ValueError(f"{sequence.path}: opened at size {sequence.size}, {runner.source} takes {width}x{height}")
    count = len(sequence) if max_frames is None else min(int(max_frames), len(sequence))
    if count < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    check_refine_threshold(refine_above_deg)
    _check_direct(direct, sequence.camera)
    motions = np.zeros((max(count - 1, 0), 4, 4))
    pair_time_ms = np.zeros(max(count - 1, 0))
    refined = np.zeros(max(count - 1, 0), dtype=bool)
    direct_pass = None if direct is None else _DirectPass(direct, max(count - 1, 0))

    def estimate(image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
        pose_vec = runner(image_a, image_b)
        if not both_orders:
            return se3_from_vec6(np.asarray(pose_vec, dtype=float))
        return fuse_both_orders(pose_vec, runner(image_b, image_a))

    previous = sequence.frame(0).left
    for index in range(1, count):
        current = sequence.frame(index).left
        tick = time.perf_counter()
        motion = estimate(previous, current)
        if refine_above_deg is not None and rotation_angle_deg(motion) > refine_above_deg:
            motion = refine_by_derotation(estimate, previous, current, motion, sequence.camera)
            refined[index - 1] = True
        pair_time_ms[index - 1] = (time.perf_counter() - tick) * 1e3
        if direct_pass is not None:
            motion = direct_pass(index - 1, previous, current, motion)
        motions[index - 1] = motion
        previous = current
    return CnnVOResult(_trajectory(sequence, motions), motions, pair_time_ms, refined, **_DirectPass.fields(direct_pass))
