"""A robot's view of the map, and the deltas that keep it within a stated tolerance of the server's.

The server places each robot in the common frame (``world_from_origin``) and corrects the poses
of its keyframes (the pose graph's nodes) at every optimisation. Resending every pose each time
(:class:`~dslam.comm.MapUpdate`, 52 bytes a pose) made the map updates half of a run's traffic;
most poses barely move from one optimisation to the next. So the robot keeps a **map view**
(:class:`MapView`: a version, ``world_from_origin``, one pose per keyframe it was sent) and the
server sends :class:`~dslam.comm.MapDelta` messages that carry only

* the keyframes the view does not hold yet (new graph nodes), and
* the held keyframes whose server pose is more than ``tolerance_m`` away from the view's, or
  turned more than ``tolerance_deg`` from it (:class:`MapDeltaConfig`: 5 cm, 0.1 degree),

each quantized to int16 steps of ``translation_step_m`` / ``rotation_step_rad`` (2 mm, 5e-5 rad)
relative to a pose the view already holds (:meth:`MapView.reference`). The server keeps a
mirror of every robot's view (it applies its own messages to it, decoded from their bytes), so
the tolerance is checked against what the robot *holds*, quantization error included, and never
accumulates:

    every held pose is within the tolerance of the server's pose of that frame after each
    delta: an entry not sent was within it; an entry sent is within the quantization bound
    ``sqrt(3) / 2`` step (1.7 mm, 4.3e-5 rad = 0.0025 degree), far inside it.

Why 5 cm and 0.1 degree: the graph's own odometry noise model is 5 cm and 0.2 degree per frame
(:class:`dslam.server.graph.GraphConfig`), and the merged map is metres off the truth (its ATE on
the KITTI 00 split is 5-10 m), so corrections below that are noise to whatever uses the map;
over a 50 m view radius 0.1 degree moves a point by 9 cm, the same order as the position
tolerance. Tightening both by 10 costs only more entries, never a different message.

Why relative to a held pose and not to the robot's odometry: the server's copy of a robot's
odometry is not the robot's own bit for bit (float32 motions on the wire; after a restart at a
non-keyframe, frames replayed with other motions), while the view is the same on both sides by
construction. A new keyframe is encoded relative to the nearest earlier keyframe the view holds
(a few metres away, so its delta fits int16); one whose delta does not fit (more than 65 m or
1.6 rad from its reference) travels as an absolute float64 pose (*wide*).

Versions and gaps: a delta applies only on top of the version it was built on
(``base_version``); a view holding another version (a delta was lost, the robot restarted, or
the server did) does not apply it (:meth:`MapView.apply` returns False) and the robot asks for a
full update (:class:`~dslam.comm.MapRequest`); a ``full`` delta replaces the view whatever it
holds. The version-1 :class:`~dslam.comm.MapUpdate` still applies as a full replacement (a
server run with ``--map-updates full``, for robots that predate version 3).
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from dslam.comm.messages import MAP_DELTA_QUANT_MAX, MapDelta, MapUpdate
from dslam.geometry import se3_from_vec6, se3_inverse, vec6_from_se3

__all__ = ["MapDeltaConfig", "MapView", "pose_deviation", "plan_delta"]


@dataclass(frozen=True)
class MapDeltaConfig:
    """What a map delta may leave out, and how finely it quantizes (see the module docstring).

    ``tolerance_m`` / ``tolerance_deg``: a held keyframe is sent again when its position moved
    more than this, or its orientation turned more than this (default 5 cm, 0.1 degree).
    ``translation_step_m`` / ``rotation_step_rad``: the int16 quantization steps (2 mm, 5e-5 rad:
    entries of up to 65 m and 1.6 rad from their reference fit). The quantization error bound
    (``sqrt(3) / 2`` step, :attr:`quantization_error_m` / :attr:`quantization_error_deg`) must be
    below the tolerance, else a sent pose could still be outside it.
    """

    tolerance_m: float = 0.05
    tolerance_deg: float = 0.1
    translation_step_m: float = 0.002
    rotation_step_rad: float = 5e-5

    def __post_init__(self) -> None:
        for name in ("tolerance_m", "tolerance_deg", "translation_step_m", "rotation_step_rad"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"MapDeltaConfig.{name}: expected a finite number > 0, got {value!r}")
        if self.quantization_error_m >= self.tolerance_m:
            raise ValueError(f"MapDeltaConfig: translation step {self.translation_step_m} m quantizes to "
                             f"{self.quantization_error_m:.3g} m, not below the tolerance {self.tolerance_m} m")
        if self.quantization_error_deg >= self.tolerance_deg:
            raise ValueError(f"MapDeltaConfig: rotation step {self.rotation_step_rad} rad quantizes to "
                             f"{self.quantization_error_deg:.3g} deg, not below the tolerance {self.tolerance_deg} deg")

    @property
    def quantization_error_m(self) -> float:
        """Largest position error of a quantized entry (m): half a step on each of 3 axes."""
        return math.sqrt(3.0) / 2.0 * float(np.float32(self.translation_step_m))

    @property
    def quantization_error_deg(self) -> float:
        """Largest rotation error of a quantized entry (degrees)."""
        return math.degrees(math.sqrt(3.0) / 2.0 * float(np.float32(self.rotation_step_rad)))


def pose_deviation(a_world_from_cam: np.ndarray, b_world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(distance_m, angle_deg)``, each (N,): how far apart the camera centres of two stacks of
    (N, 4, 4) poses are, and the rotation angle between their orientations."""
    a = np.asarray(a_world_from_cam, dtype=float).reshape(-1, 4, 4)
    b = np.asarray(b_world_from_cam, dtype=float).reshape(-1, 4, 4)
    distance = np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)
    rel = np.einsum("nji,njk->nik", a[:, :3, :3], b[:, :3, :3])  # R_a^T R_b
    # atan2(sin, cos) of the angle: exact near 0, where arccos of the trace loses half the digits
    sine = 0.5 * np.linalg.norm(np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0],
                                          rel[:, 1, 0] - rel[:, 0, 1]], axis=1), axis=1)
    cosine = 0.5 * (np.trace(rel, axis1=1, axis2=2) - 1.0)
    return distance, np.degrees(np.arctan2(sine, cosine))


def _relative_pose(reference: np.ndarray, relative_vec6: np.ndarray) -> np.ndarray:
    """``reference @ [R(rotvec) | t]``: an entry's pose from its reference (both sides use this)."""
    return reference @ se3_from_vec6(relative_vec6)


class MapView:
    """The map as one robot holds it: ``version``, ``anchored``, ``world_from_origin`` (4, 4) and
    one ``world_from_cam`` per keyframe frame it was sent (:meth:`poses`).

    ``held`` is False until the first full update (a fresh or restarted robot holds nothing).
    Not thread-safe: the owner serialises :meth:`apply` and the readers.
    """

    def __init__(self) -> None:
        self.version = 0
        self.anchored = False
        self.held = False
        self.world_from_origin = np.eye(4)
        self._poses: dict[int, np.ndarray] = {}
        self._frames: list[int] = []  # sorted keys of _poses

    def copy(self) -> "MapView":
        out = MapView()
        out.version, out.anchored, out.held = self.version, self.anchored, self.held
        out.world_from_origin = self.world_from_origin
        out._poses = dict(self._poses)
        out._frames = list(self._frames)
        return out

    def __len__(self) -> int:
        return len(self._frames)

    def __contains__(self, frame: int) -> bool:
        return int(frame) in self._poses

    @property
    def frames(self) -> np.ndarray:
        """(K,) the frames held, increasing."""
        return np.array(self._frames, dtype=np.int64)

    def poses(self) -> np.ndarray:
        """(K, 4, 4) ``world_from_cam`` of :attr:`frames`."""
        if not self._frames:
            return np.zeros((0, 4, 4))
        return np.stack([self._poses[frame] for frame in self._frames])

    def pose(self, frame: int) -> np.ndarray:
        return self._poses[int(frame)]

    def reference(self, frame: int) -> np.ndarray:
        """The pose a :class:`~dslam.comm.MapDelta` entry of ``frame`` is relative to: the view's
        pose of ``frame`` when held, else that of the nearest earlier frame held, else
        ``world_from_origin``."""
        frame = int(frame)
        if frame in self._poses:
            return self._poses[frame]
        index = bisect.bisect_left(self._frames, frame)
        return self._poses[self._frames[index - 1]] if index else self.world_from_origin

    def _set(self, frame: int, world_from_cam: np.ndarray) -> None:
        if frame not in self._poses:
            bisect.insort(self._frames, frame)
        self._poses[frame] = world_from_cam

    def _clear(self) -> None:
        self._poses.clear()
        self._frames.clear()

    def apply(self, message: MapDelta | MapUpdate) -> bool:
        """Bring the view to ``message``; False (nothing changed) when it is a delta built on
        another version than the one held: a gap, answered with a :class:`~dslam.comm.MapRequest`.

        A full delta replaces the view; a :class:`~dslam.comm.MapUpdate` replaces it too when its
        version is not older than the one held (the version-1 rule), else it is ignored (True).
        """
        if isinstance(message, MapUpdate):
            if self.held and message.version < self.version:
                return True
            self._clear()
            for frame, pose in zip(message.frames, message.world_from_cam):
                self._set(int(frame), np.array(pose))
            self.version, self.anchored, self.held = message.version, message.anchored, True
            self.world_from_origin = np.array(message.world_from_origin)
            return True
        if not isinstance(message, MapDelta):
            raise TypeError(f"MapView.apply: expected a MapDelta or MapUpdate, got {type(message).__name__}")
        if message.full:
            self._clear()
        elif not self.held or message.base_version != self.version:
            return False
        if message.world_from_origin is not None:
            self.world_from_origin = np.array(message.world_from_origin)
        relative = message.relative_vec6s()
        wide_poses = iter(message.wide_world_from_cam)
        for frame, wide, row in zip(message.frames, message.wide, relative):
            frame = int(frame)
            pose = np.array(next(wide_poses)) if wide else _relative_pose(self.reference(frame), row)
            self._set(frame, pose)
        self.version, self.anchored, self.held = message.version, message.anchored, True
        return True

    def deviation(self, frames: np.ndarray, world_from_cam: np.ndarray) -> tuple[float, float]:
        """``(max distance m, max angle deg)`` between the view's poses and ``world_from_cam``
        (K, 4, 4) of ``frames`` (K,), over the frames the view holds (0, 0 when none)."""
        frames = np.asarray(frames, dtype=np.int64)
        held = np.array([int(f) in self._poses for f in frames], dtype=bool)
        if not held.any():
            return 0.0, 0.0
        mine = np.stack([self._poses[int(f)] for f in frames[held]])
        distance, angle = pose_deviation(mine, np.asarray(world_from_cam)[held])
        return float(distance.max()), float(angle.max())


def plan_delta(
    view: MapView,
    *,
    robot: str,
    version: int,
    anchored: bool,
    world_from_origin: np.ndarray,
    frames: np.ndarray,
    world_from_cam: np.ndarray,
    config: MapDeltaConfig = MapDeltaConfig(),
    full: bool = False,
    time_s: float = 0.0,
) -> MapDelta | None:
    """The :class:`~dslam.comm.MapDelta` that brings ``view`` within ``config``'s tolerance of the
    server's map, or None when it already is (nothing new, nothing moved beyond the tolerance).

    ``frames`` (K,) and ``world_from_cam`` (K, 4, 4): the server's current poses of the frames the
    view must hold (the map's keyframes) and of any other frame it holds; held frames missing
    from ``frames`` are left as they are. ``full`` (or a view that holds nothing): a full delta
    of every frame in ``frames``, built on nothing (``base_version`` 0). ``version``: the server's
    map version (above the view's unless full).
    """
    frames = np.asarray(frames, dtype=np.int64)
    targets = np.asarray(world_from_cam, dtype=float).reshape(-1, 4, 4)
    if len(frames) != len(targets):
        raise ValueError(f"plan_delta: {len(frames)} frames but {len(targets)} poses")
    order = np.argsort(frames, kind="stable")
    frames, targets = frames[order], targets[order]
    full = full or not view.held
    tolerance = (config.tolerance_m, config.tolerance_deg)
    if full:
        scratch = MapView()
        send_origin = True
        chosen = np.ones(len(frames), dtype=bool)
    else:
        scratch = view.copy()
        distance, angle = pose_deviation(view.world_from_origin, world_from_origin)
        send_origin = bool(distance[0] > tolerance[0] or angle[0] > tolerance[1])
        held = np.array([int(f) in view for f in frames], dtype=bool)
        chosen = ~held
        if held.any():
            distance, angle = pose_deviation(np.stack([view.pose(f) for f in frames[held]]), targets[held])
            chosen[held] = (distance > tolerance[0]) | (angle > tolerance[1])
        if not chosen.any() and not send_origin and bool(anchored) == view.anchored:
            return None
    if send_origin:
        scratch.world_from_origin = np.asarray(world_from_origin, dtype=float)
    steps = np.array([float(np.float32(config.translation_step_m))] * 3 + [float(np.float32(config.rotation_step_rad))] * 3)
    entry_frames = frames[chosen]
    quantized = np.zeros((len(entry_frames), 6), dtype=np.int64)
    wide = np.zeros(len(entry_frames), dtype=bool)
    wide_poses = []
    for index, (frame, target) in enumerate(zip(entry_frames, targets[chosen])):
        reference = scratch.reference(int(frame))
        q = np.rint(vec6_from_se3(se3_inverse(reference) @ target) / steps)
        if np.abs(q).max() <= MAP_DELTA_QUANT_MAX and np.linalg.norm(q[3:] * steps[3:]) <= math.pi:
            quantized[index] = q
            pose = _relative_pose(reference, q * steps)
        else:
            wide[index] = True
            wide_poses.append(target)
            pose = target
        scratch._set(int(frame), pose)
    return MapDelta(
        robot=robot, time_s=time_s, version=version, base_version=0 if full else view.version, full=full,
        anchored=anchored, world_from_origin=scratch.world_from_origin if send_origin else None, frames=entry_frames,
        translation_step_m=config.translation_step_m, rotation_step_rad=config.rotation_step_rad,
        quantized=quantized, wide=wide, wide_world_from_cam=np.array(wide_poses).reshape(-1, 4, 4),
    )
