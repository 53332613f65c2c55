"""Keyframe-based direct visual odometry: the pose net's answer tracked against a keyframe.

The front end every robot runs (and ``dslam vo run``, and the pipeline's host VO stage):

* The **depth net** runs on keyframes only. A keyframe is a frame prepared once as a
  :class:`~dslam.vo.direct.Reference` (its strongest-gradient pixels back-projected with the depth
  net's metric depth, per pyramid level).
* Every frame ``b`` is **tracked against the current keyframe** ``k`` by direct image alignment
  (:func:`dslam.vo.direct.align_to`, Gauss-Newton on the photometric error), started from the
  pose net's answer for the previous frame and ``b`` composed on the previous frame's pose,
  ``k_from_prev @ prev_from_b``, and from the constant-velocity guess ``k_from_prev @
  prev_from_last``; the better-explaining refinement wins. The pose net stays what gives the
  initial guess (and, through the depth net trained with it, the metric scale); errors now
  accumulate per keyframe, not per frame.
* **A new keyframe** is made of the frame just tracked when it has moved away from the keyframe
  (:class:`KeyframeConfig`: travelled distance, rotation, the share of the keyframe's points
  still seen, the frames since the keyframe), or when its tracking failed (the alignment did not
  explain it better than its start: it keeps the pose net's answer and tracking restarts from it).
* **Frames that cannot be used** (an unreadable or truncated file, a black or saturated image, a
  non-finite pose-net answer) are *bridged*: their pose continues the last motion (constant
  velocity), they are counted and named with the reason, and the next good frame is tracked
  against the same keyframe from the pose net's answer across the gap (a new keyframe when that
  fails). A robot never stops for a bad frame.

The thresholds were chosen on the validation routes (``docs/training.md``). Hand-written (about
200 lines): keyframe selection around the project's own alignment has no library equivalent here
(OpenCV's ``cv2.Odometry`` takes no initial pose; DSO / ORB-SLAM are C++ systems of their own).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from dslam.geometry import PinholeCamera, se3_inverse
from dslam.vo.direct import DirectConfig, DirectResult, Pyramid, Reference, align_to, pyramid, reference
from dslam.vo.ground import GroundConfig, GroundScale

__all__ = [
    "FrameStatus",
    "KeyframeConfig",
    "KeyframeTracker",
    "KeyframeVOResult",
    "TrackResult",
    "image_problem",
    "run_keyframe_vo",
]


@dataclass(frozen=True)
class KeyframeConfig:
    """When a tracked frame becomes the next keyframe, and what makes a frame unusable.

    A frame becomes a keyframe when, against the current keyframe, it has moved more than
    ``max_distance_m`` or turned more than ``max_rotation_deg``, when fewer than ``min_overlap``
    of the keyframe's finest-level points are still inside it, when ``max_frames`` frames have
    passed since the keyframe, or when its alignment was not accepted. An alignment is not
    accepted when :func:`~dslam.vo.direct.align_to` rejects it, or when the motion it implies from
    the last tracked frame differs from the pose net's answer for that pair by more than
    ``max_net_change_m`` or ``max_net_change_deg`` (the net's answer bounds what the images may
    say, as in the per-pair refinement; without it a constant-velocity start could run away on
    ambiguous images) *and*, when the last two frames were tracked, from the constant-velocity
    guess by more than ``max_velocity_change_m`` / ``max_velocity_change_deg`` (in sharp turns the
    net's translation is metres off while the images and the last tracked motion agree: refusing
    those alignments put 2.5-2.9 m errors on four frames of a 3.8 deg/frame turn of KITTI 00).
    ``both_ways``: when a tracked frame becomes the next keyframe, also align the previous keyframe
    to it through the *new* keyframe's depth, and keep the mean of the two estimates of their
    relative pose (the two depth maps' errors partly cancel; one more alignment per keyframe).
    ``direct``: the alignment's settings. ``ground``: when set, the metric scale is taken from the
    road and the camera's known height (:mod:`dslam.vo.ground`): each new keyframe's road plane is
    fitted against the previous keyframe's under their VO relative pose, and the depth of the next
    keyframes is scaled by the factor that puts the camera at its known height (``None``: the depth
    net's scale as it is). ``min_contrast``: a grey image whose standard deviation
    (in [0, 1]) is below this is black, saturated or blank and is bridged instead of tracked.
    """

    max_distance_m: float = 3.0
    max_rotation_deg: float = 3.0
    min_overlap: float = 0.5
    max_frames: int = 10
    max_net_change_m: float = 2.0
    max_net_change_deg: float = 5.0
    max_velocity_change_m: float = 0.5
    max_velocity_change_deg: float = 2.0
    both_ways: bool = True
    min_contrast: float = 0.02
    direct: DirectConfig = field(default_factory=DirectConfig)
    ground: GroundConfig | None = None

    def __post_init__(self) -> None:
        if self.ground is not None and not isinstance(self.ground, GroundConfig):
            raise ValueError(f"KeyframeConfig: ground must be a GroundConfig or None, got {type(self.ground).__name__}")
        for name in ("max_distance_m", "max_rotation_deg", "max_net_change_m", "max_net_change_deg",
                     "max_velocity_change_m", "max_velocity_change_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"KeyframeConfig: {name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.min_overlap < 1:
            raise ValueError(f"KeyframeConfig: min_overlap must be in [0, 1), got {self.min_overlap}")
        if self.max_frames < 1:
            raise ValueError(f"KeyframeConfig: max_frames must be >= 1, got {self.max_frames}")
        if self.min_contrast < 0:
            raise ValueError(f"KeyframeConfig: min_contrast must be >= 0, got {self.min_contrast}")


class FrameStatus:
    """What happened to a frame (:attr:`TrackResult.status`)."""

    FIRST = "first"          #: the first frame: the origin and the first keyframe
    TRACKED = "tracked"      #: aligned to the keyframe
    POSE_NET = "pose net"    #: the alignment was not accepted: the pose net's answer, a new keyframe
    BRIDGED = "bridged"      #: unusable (``reason`` says why): constant velocity


@dataclass(frozen=True, eq=False)
class TrackResult:
    """One frame's outcome. ``world_from_cam`` (4, 4): its pose (the tracker's camera, the first
    frame the identity); ``keyframe``: it became the current keyframe; ``status``: a
    :class:`FrameStatus` value, ``reason`` the detail (why a frame was bridged or its alignment
    rejected); ``overlap``: share of the keyframe's finest-level points seen in it (NaN when not
    aligned); ``depth_ms`` / ``align_ms``: time of the depth net (keyframes only) and of the
    alignment for this frame."""

    frame: int
    world_from_cam: np.ndarray
    keyframe: bool
    status: str
    reason: str = ""
    overlap: float = float("nan")
    depth_ms: float = 0.0
    align_ms: float = 0.0


def image_problem(image: np.ndarray, min_contrast: float) -> str | None:
    """Why ``image`` (``(H, W, 3) uint8`` RGB or grey) cannot be tracked, or ``None``: a black,
    saturated or blank image (grey standard deviation below ``min_contrast``, in [0, 1])."""
    image = np.asarray(image)
    small = image[::4, ::4]
    if small.ndim == 3:
        small = cv2.cvtColor(np.ascontiguousarray(small), cv2.COLOR_RGB2GRAY)
    values = small.astype(np.float32) / 255.0
    spread = float(values.std())
    if spread < min_contrast:
        mean = float(values.mean())
        kind = "black" if mean < 0.1 else "saturated" if mean > 0.9 else "blank"
        return f"{kind} image (grey mean {mean:.2f}, standard deviation {spread:.3f} < {min_contrast})"
    return None


def _rigid(pose: np.ndarray) -> np.ndarray:
    """``pose`` with its rotation projected back onto SO(3) (nearest rotation, by SVD). Poses here
    are composed and inverted (by transposing the rotation) at every frame: without this, rounding
    errors of the rotation part grow with every keyframe until the trajectory explodes."""
    out = np.array(pose, dtype=float)
    u, _, vt = np.linalg.svd(out[:3, :3])
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:
        rotation = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    out[:3, :3] = rotation
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def _motion_size(motion: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation angle (deg) of a 4x4 motion."""
    from dslam.vo.cnn import rotation_angle_deg

    return float(np.linalg.norm(motion[:3, 3])), rotation_angle_deg(motion)


class KeyframeTracker:
    """Keyframe-based direct tracking (module docstring), one frame at a time.

    ``camera``: the images' intrinsics (their size); ``depth(image) -> (h, w) metres``: the depth
    net (any size: the alignment resizes it), called on keyframes only. Call :meth:`track` for
    every frame in order, with the pose net's ``prev_from_cam`` for the previous *used* frame and
    this one (``None`` for the first frame, or when there is none), or :meth:`bridge` for a frame
    that could not be read. Poses are of the tracker's camera (the left camera).
    """

    def __init__(self, camera: PinholeCamera, depth: Callable[[np.ndarray], np.ndarray],
                 config: KeyframeConfig = KeyframeConfig()) -> None:
        self.camera = camera
        self.depth = depth
        self.config = config
        #: a resumed robot's road-plane samples (:meth:`resume_ground`); ``on_ground_sample`` is
        #: called with each new one (how a robot logs them)
        self.ground_before: list[float] = []
        self.ground_at_first: list[float] = []
        self.on_ground_sample: Callable[[float], None] | None = None
        self.reset()

    def resume_ground(self, before: list[float], at_first: list[float] = ()) -> None:
        """Go on with an earlier run's road-plane samples (those kept before the frame this run
        starts at, oldest first, and those kept at that frame itself, added once its keyframe is
        made): a restarted robot keeps its scale. Takes effect now and at every :meth:`reset`."""
        self.ground_before, self.ground_at_first = list(before), list(at_first)
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next frame tracked is the origin."""
        self._frames = 0
        self._keyframe: Reference | None = None
        self._keyframe_image: Pyramid | None = None  # the keyframe prepared as an image to align
        self._world_from_keyframe = np.eye(4)
        self._keyframe_frame = -1
        self._world_from_last = np.eye(4)  # the last frame's pose, used or bridged
        self._world_from_used = np.eye(4)  # the last frame that was tracked (the pose net's "prev")
        self._velocity = np.eye(4)         # last_from_frame of the last step (constant velocity)
        self._velocity_tracked = False     # that step was tracked (both its ends aligned), not guessed
        self._last_tracked = False         # the last frame was aligned to a keyframe (or is the origin)
        self.keyframes: list[int] = []
        self.bridged: list[tuple[int, str]] = []
        #: the road-plane scale (``None`` without ``config.ground``); ``factor`` the one applied now
        self.ground = GroundScale(self.camera, self.config.ground) if self.config.ground is not None else None
        if self.ground is not None:
            self.ground.restore(self.ground_before)
            self.ground.on_sample = self.on_ground_sample
        self._ground_after_first = list(self.ground_at_first)
        self._keyframe_factor = 1.0
        self._ground_tried = False

    @property
    def scale_factor(self) -> float:
        """The factor the depth net's depth is multiplied by for new keyframes (1 without ``ground``)."""
        return self.ground.factor if self.ground is not None else 1.0

    @property
    def frames(self) -> int:
        """Frames seen so far (tracked or bridged)."""
        return self._frames

    def _make_keyframe(self, image: np.ndarray, world_from_cam: np.ndarray, prepared: Pyramid | None = None) -> float:
        """``image`` the keyframe; ``prepared``: its :func:`~dslam.vo.direct.pyramid` when already made."""
        tick = time.perf_counter()
        depth = self.depth(image)
        self._keyframe_factor = self.scale_factor
        self._ground_tried = False
        if self._keyframe_factor != 1.0:
            depth = np.asarray(depth, dtype=np.float32) * np.float32(self._keyframe_factor)
        prepared = pyramid(image, self.config.direct) if prepared is None else prepared
        self._keyframe = reference(prepared, depth, self.camera, self.config.direct)
        self._keyframe_image = prepared
        self._world_from_keyframe = world_from_cam.copy()
        self._keyframe_frame = self._frames
        self.keyframes.append(self._frames)
        return (time.perf_counter() - tick) * 1e3

    def _advance(self, world_from_cam: np.ndarray, used: bool, tracked: bool = False) -> None:
        self._velocity_tracked = tracked and self._last_tracked
        self._last_tracked = tracked
        self._velocity = se3_inverse(self._world_from_last) @ world_from_cam
        self._world_from_last = world_from_cam
        if used:
            self._world_from_used = world_from_cam
        self._frames += 1

    def _fused(self, previous_image: Pyramid, world_from_previous: np.ndarray,
               previous_from_new: np.ndarray) -> np.ndarray:
        """The new keyframe's pose from both alignments (:class:`KeyframeConfig` ``both_ways``)."""
        from dslam.geometry import se3_from_vec6, vec6_from_se3

        back = align_to(self._keyframe, previous_image, se3_inverse(previous_from_new), self.config.direct)
        if back.accepted:
            mean = 0.5 * (vec6_from_se3(previous_from_new) + vec6_from_se3(se3_inverse(back.a_from_b)))
            previous_from_new = se3_from_vec6(mean)
        world_from_cam = _rigid(world_from_previous @ previous_from_new)
        self._world_from_keyframe = world_from_cam.copy()
        return world_from_cam

    def bridge(self, reason: str) -> TrackResult:
        """A frame that cannot be used: its pose continues the last motion (constant velocity)."""
        index = self._frames
        world_from_cam = _rigid(self._world_from_last @ self._velocity)
        self.bridged.append((index, reason))
        self._advance(world_from_cam, used=False)
        return TrackResult(index, world_from_cam, False, FrameStatus.BRIDGED, reason)

    def track(self, image: np.ndarray, prev_from_cam: np.ndarray | None) -> TrackResult:
        """Track ``image`` (``(H, W, 3) uint8`` RGB at the camera's size). ``prev_from_cam``: the pose
        net's motion from the last tracked frame to this one (``None``: the first frame)."""
        image = np.asarray(image)
        if image.shape[:2] != (self.camera.height, self.camera.width):
            raise ValueError(f"KeyframeTracker.track: the image is {image.shape[1]}x{image.shape[0]}, "
                             f"the camera {self.camera.width}x{self.camera.height}")
        index = self._frames
        problem = image_problem(image, self.config.min_contrast)
        if problem is None and prev_from_cam is not None:
            prev_from_cam = np.asarray(prev_from_cam, dtype=float)
            if prev_from_cam.shape != (4, 4) or not np.all(np.isfinite(prev_from_cam)):
                problem = "the pose net's answer is not a finite 4x4 motion"
        if problem is not None:
            return self.bridge(problem)
        if self._keyframe is None or prev_from_cam is None:
            # the first frame (or the first usable one after a reset): the origin, or a bridge's end
            world_from_cam = self._world_from_last if self._frames else np.eye(4)
            depth_ms = self._make_keyframe(image, world_from_cam)
            if self.ground is not None and self._ground_after_first:
                # a resumed run: what the earlier run kept at this frame, after its keyframe's depth
                self.ground.restore(self._ground_after_first)
                self._ground_after_first = []
            status = FrameStatus.FIRST if index == 0 else FrameStatus.POSE_NET
            reason = "" if index == 0 else "no pose-net answer: a new keyframe"
            self._advance(world_from_cam, used=True, tracked=index == 0)
            return TrackResult(index, world_from_cam, True, status, reason, depth_ms=depth_ms)
        keyframe_from_used = se3_inverse(self._world_from_keyframe) @ self._world_from_used
        keyframe_from_last = se3_inverse(self._world_from_keyframe) @ self._world_from_last
        guess = keyframe_from_used @ prev_from_cam
        constant_velocity = keyframe_from_last @ self._velocity
        tick = time.perf_counter()
        prepared = pyramid(image, self.config.direct)  # for the alignment and, if it becomes one, the keyframe
        result: DirectResult = align_to(self._keyframe, prepared, guess, self.config.direct, alternative=constant_velocity)
        align_ms = (time.perf_counter() - tick) * 1e3
        config = self.config
        accepted, reason = result.accepted, result.reason
        if accepted:
            moved_m, turned_deg = _motion_size(se3_inverse(guess) @ result.a_from_b)
            near_net = moved_m <= config.max_net_change_m and turned_deg <= config.max_net_change_deg
            near_velocity = False
            if not near_net and self._velocity_tracked:
                # In sharp turns the net's translation can be metres off while the images and the
                # last tracked motion agree: a result near the constant velocity is accepted too.
                cv_m, cv_deg = _motion_size(se3_inverse(constant_velocity) @ result.a_from_b)
                near_velocity = cv_m <= config.max_velocity_change_m and cv_deg <= config.max_velocity_change_deg
            if not (near_net or near_velocity):
                accepted = False
                reason = (f"the alignment moved the pose net's answer by {moved_m:.2f} m / {turned_deg:.2f} deg, more than "
                          f"{config.max_net_change_m} m / {config.max_net_change_deg} deg, and is not near the constant velocity")
        keyframe_from_cam = result.a_from_b if accepted else guess
        world_from_cam = _rigid(self._world_from_keyframe @ keyframe_from_cam)
        overlap = result.points / max(self._keyframe.finest_points, 1) if result.points else 0.0
        moved_m, turned_deg = _motion_size(keyframe_from_cam)
        new_keyframe = (not accepted or moved_m > config.max_distance_m or turned_deg > config.max_rotation_deg
                        or overlap < config.min_overlap or index - self._keyframe_frame >= config.max_frames)
        depth_ms = 0.0
        ground = self.ground
        if (ground is not None and accepted and ground.config.pair == "near" and not self._ground_tried
                and moved_m >= ground.config.min_baseline_m):
            # the road plane of the keyframe against the first frame tracked far enough from it
            tick = time.perf_counter()
            ground.add(self._keyframe_image.planes, prepared.planes, se3_inverse(keyframe_from_cam), self._keyframe_factor)
            self._ground_tried = True
            align_ms += (time.perf_counter() - tick) * 1e3
        if new_keyframe:
            previous_image, world_from_previous = self._keyframe_image, self._world_from_keyframe
            previous_factor = self._keyframe_factor
            depth_ms = self._make_keyframe(image, world_from_cam, prepared)
            if accepted and config.both_ways:
                tick = time.perf_counter()
                world_from_cam = self._fused(previous_image, world_from_previous, keyframe_from_cam)
                align_ms += (time.perf_counter() - tick) * 1e3
            if accepted and ground is not None and ground.config.pair == "keyframes":
                tick = time.perf_counter()
                new_from_previous = se3_inverse(world_from_cam) @ world_from_previous
                # the pair's translation came from both keyframes' depth (both ways)
                used = 0.5 * (previous_factor + self._keyframe_factor) if config.both_ways else previous_factor
                self.ground.add(previous_image.planes, prepared.planes, new_from_previous, used)
                align_ms += (time.perf_counter() - tick) * 1e3
        self._advance(world_from_cam, used=True, tracked=accepted)
        status = FrameStatus.TRACKED if accepted else FrameStatus.POSE_NET
        return TrackResult(index, world_from_cam, new_keyframe, status, "" if accepted else reason,
                           overlap, depth_ms, align_ms)


@dataclass(frozen=True, eq=False)
class KeyframeVOResult:
    """Output of :func:`run_keyframe_vo`.

    ``world_from_cam`` (N, 4, 4): camera-0 poses (KITTI's convention), the first the identity.
    ``keyframe`` (N,) bool; ``status`` (N,) :class:`FrameStatus` values; ``bridged``: ``(frame,
    reason)`` of every bridged frame. ``pose_time_ms`` / ``depth_time_ms`` / ``align_time_ms``
    (N,): the pose net (its refinements included), the depth net (keyframes only) and the
    alignment per frame (0 where not run; reading excluded; the road-plane fits count as
    alignment). ``scale_factor`` (N,): the factor the keyframes' depth is scaled by after each
    frame (1 without the road-plane scale, :class:`KeyframeConfig` ``ground``); ``ground``: that
    scale's summary (:meth:`dslam.vo.ground.GroundScale.summary`; ``None`` without it).
    """

    world_from_cam: np.ndarray
    keyframe: np.ndarray
    status: list[str]
    bridged: list[tuple[int, str]]
    pose_time_ms: np.ndarray
    depth_time_ms: np.ndarray
    align_time_ms: np.ndarray
    scale_factor: np.ndarray | None = None
    ground: dict | None = None

    @property
    def time_ms(self) -> np.ndarray:
        """(N,) the whole VO time per frame: pose net, depth net, alignment."""
        return self.pose_time_ms + self.depth_time_ms + self.align_time_ms

    @property
    def amortised_time_ms(self) -> np.ndarray:
        """(N,) the VO time per frame with the depth net's time spread evenly over the frames (pose
        net and alignment of each frame, plus the depth net's total over N): the cost a robot pays
        per frame when the keyframes' depth runs beside the tracking (the accelerator thread)."""
        if not len(self.keyframe):
            return np.zeros(0)
        return self.pose_time_ms + self.align_time_ms + self.depth_time_ms.sum() / len(self.keyframe)

    @property
    def keyframe_rate(self) -> float:
        """Keyframes per frame."""
        return float(np.mean(self.keyframe)) if len(self.keyframe) else 0.0


def run_keyframe_vo(sequence, estimate: Callable[[np.ndarray, np.ndarray], np.ndarray],
                    tracker: KeyframeTracker, max_frames: int | None = None,
                    on_frame: Callable[[TrackResult], None] | None = None) -> KeyframeVOResult:
    """Keyframe VO over ``sequence`` (a :class:`~dslam.data.kitti.KittiSequence` opened at the
    tracker camera's size): ``estimate(image_a, image_b) -> a_from_b`` is the pose net (with its
    refinements, e.g. :func:`dslam.vo.cnn.refining`), run on the last used frame and each new one.
    A frame that cannot be read (``ValueError`` / ``OSError`` from the sequence: corrupt,
    truncated or missing file) is bridged and named in the result; so is a black or saturated one.
    ``on_frame``: called with each frame's :class:`TrackResult` (progress, logging).
    """
    count = len(sequence) if max_frames is None else min(int(max_frames), len(sequence))
    if count < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    camera = tracker.camera
    if tuple(sequence.size or (sequence.camera.width, sequence.camera.height)) != (camera.width, camera.height):
        raise ValueError(f"{sequence.path}: opened at {sequence.size}, the tracker's camera is {camera.width}x{camera.height}")
    tracker.reset()
    left_world_from_cam = np.tile(np.eye(4), (count, 1, 1))
    keyframe = np.zeros(count, dtype=bool)
    status: list[str] = []
    pose_ms, depth_ms, align_ms = np.zeros(count), np.zeros(count), np.zeros(count)
    factors = np.ones(count)
    previous: np.ndarray | None = None  # the last used image
    for index in range(count):
        try:
            image = sequence.frame(index).left
        except (ValueError, OSError) as err:
            outcome = tracker.bridge(f"unreadable: {err}")
        else:
            motion = None
            if previous is not None and image_problem(image, tracker.config.min_contrast) is None:
                tick = time.perf_counter()
                motion = estimate(previous, image)
                pose_ms[index] = (time.perf_counter() - tick) * 1e3
            outcome = tracker.track(image, motion)
            if outcome.status != FrameStatus.BRIDGED:
                previous = image
        left_world_from_cam[index] = outcome.world_from_cam
        keyframe[index] = outcome.keyframe
        status.append(outcome.status)
        depth_ms[index], align_ms[index] = outcome.depth_ms, outcome.align_ms
        factors[index] = tracker.scale_factor
        if on_frame is not None:
            on_frame(outcome)
    cam0_from_left = sequence.cam0_from_left
    world_from_cam = cam0_from_left @ left_world_from_cam @ se3_inverse(cam0_from_left)
    ground = tracker.ground.summary() if tracker.ground is not None else None
    return KeyframeVOResult(world_from_cam, keyframe, status, list(tracker.bridged), pose_ms, depth_ms, align_ms,
                            factors, ground)
