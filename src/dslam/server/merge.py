"""The map server's logic without a transport (:class:`MapServer`), and the offline merge.

The live server (``dslam server``, an adapter that only moves messages) and ``dslam merge``
run this same code: messages go in as method calls, requests and map updates come out as
return values.

Message flow
------------
* :meth:`MapServer.on_odometry` ``(robot, frame, prev_from_cur, time_s)``: robot's motion
  ``cam_{frame-1}_from_cam_frame`` (ignored for frame 0, the robot's origin). Frames may arrive
  out of order; the trajectory grows over the contiguous prefix ``0..n-1``.
* :meth:`MapServer.on_code` ``(robot, frame, code)`` -> ``[ImageRequest, ...]``: the code goes
  into the index (:class:`~dslam.server.candidates.CandidateDetector`); each new loop candidate
  asks for the two images it needs (those not already held or asked for).
* :meth:`MapServer.on_image` ``(robot, frame, image)`` -> ``[MapUpdate, ...]``: when both images
  of a pending candidate are in, the pair is verified (:func:`~dslam.server.verify.verify_candidate`);
  a verified loop enters the pose graph, which is re-optimised
  (:func:`~dslam.server.graph.optimise_pose_graph`); every joined robot then gets a map update.

The two slow steps, verification (the pose CNN, twice) and the optimisation (GTSAM), are also
offered in parts, so that another thread or process can run them while messages keep coming
in (:mod:`dslam.server.loops`): :meth:`MapServer.add_odometry` (no optimisation, says whether
one is due), :meth:`MapServer.add_image` -> ``[VerifyJob, ...]``, :meth:`MapServer.verify`
(pure: reads no state of the map) and :meth:`MapServer.record_verification`,
:meth:`MapServer.graph_problem` -> :class:`GraphProblem` (a snapshot; ``solve()`` anywhere)
and :meth:`MapServer.apply_graph`. ``on_odometry`` and ``on_image`` are exactly these parts run
in a row. The map server holds no lock: whoever calls it from two threads serialises the calls
(the parts that take long, ``verify`` and ``GraphProblem.solve``, need no lock).

**Images**: an image that no pending candidate asked for is dropped on arrival; an image is
*held* while a pending candidate needs it (:meth:`MapServer.held_images`), and besides, the last
``ServerConfig.image_cache_per_robot`` images received of each robot (8) stay in a small cache
(least recently used out first), so that a neighbouring candidate that needs the same keyframe
image again gets it from memory instead of asking the robot (:meth:`MapServer.image_in_memory`,
which the loop runner asks before any request; hits counted in ``summary()["image_cache"]``).
Memory: at most 8 images per robot in the cache (292 kB each at 608x160 RGB: 2.3 MB per robot)
plus the held ones (two per pending candidate, at most ``max_pending`` = 16 candidates).

**Cameras**: each robot's camera (:meth:`MapServer.set_camera`, from its
:class:`~dslam.comm.Join` in the live server; the sequences' calibration offline). A candidate is
verified with depth (refinement by direct alignment and the photometric check,
:mod:`dslam.server.verify`) only when the map server has a depth function and both robots'
cameras are known and equal at the size of the images received (each brought to that size with
:meth:`~dslam.geometry.PinholeCamera.scaled`; equal: fx, fy, cx, cy within
``ServerConfig.camera_tolerance_px``). Otherwise the pose net's answers are verified alone, and
the reason is counted in ``summary()["verification_without_depth"]`` (``"depth off"``,
``"camera unknown"``, ``"cameras differ"``, ``"image sizes differ"``).

State for tests and reports: :attr:`MapServer.loops` (one :class:`LoopRecord` per candidate, with
its status and reason), :meth:`MapServer.summary`, :attr:`MapServer.map` (the last
:class:`~dslam.server.graph.PoseGraphResult`).
"""
from __future__ import annotations

from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path

import numpy as np

from dslam.geometry import PinholeCamera, is_se3, se3_inverse
from dslam.server.candidates import CandidateConfig, CandidateDetector, LoopCandidate
from dslam.server.graph import GraphConfig, LoopConstraint, PoseGraphResult, optimise_pose_graph
from dslam.server.index import RobotId
from dslam.server.verify import DepthFn, PoseEstimator, Verification, VerifyConfig, verify_candidate

__all__ = [
    "GraphProblem",
    "ImageRequest",
    "LoopRecord",
    "LoopStatus",
    "MapServer",
    "MapUpdate",
    "RobotInput",
    "ServerConfig",
    "VerifyJob",
    "load_codes",
    "merge_offline",
    "run_merge",
    "write_merge_outputs",
]


@dataclass(frozen=True)
class ServerConfig:
    """Everything :class:`MapServer` decides with.

    ``code_dim``: length of the place codes. ``max_pending``: candidates waiting for images at
    most; more are dropped (a robot that never answers cannot make the server hoard images).
    ``anchor``: the robot whose origin is the common frame (default: the first robot heard from).
    ``image_cache_per_robot``: images of each robot kept after their candidates are decided, for
    a neighbouring candidate to reuse (module docstring; 0: none). ``camera_tolerance_px``: two
    robots' cameras are the same when fx, fy, cx and cy agree within this (pixels, at the size of
    the images), the condition for verifying their loops with depth (module docstring).
    """

    code_dim: int = 128
    candidates: CandidateConfig = CandidateConfig()
    verify: VerifyConfig = VerifyConfig()
    graph: GraphConfig = GraphConfig()
    max_pending: int = 16
    anchor: RobotId | None = None
    image_cache_per_robot: int = 8
    camera_tolerance_px: float = 0.5

    def __post_init__(self) -> None:
        if not (isinstance(self.camera_tolerance_px, (int, float)) and self.camera_tolerance_px >= 0):
            raise ValueError(f"ServerConfig.camera_tolerance_px: expected a number >= 0, got {self.camera_tolerance_px!r}")
        if isinstance(self.image_cache_per_robot, bool) or not isinstance(self.image_cache_per_robot, int) \
                or self.image_cache_per_robot < 0:
            raise ValueError(f"ServerConfig.image_cache_per_robot: expected an integer >= 0, got "
                             f"{self.image_cache_per_robot!r}")


@dataclass(frozen=True)
class ImageRequest:
    """The server needs robot ``robot``'s left image of frame ``frame``."""

    robot: RobotId
    frame: int


class LoopStatus(str, Enum):
    """Where a candidate stands: waiting for images, verified (in the graph as an inlier),
    rejected by verification, verified but switched off by GNC (outlier), or dropped unverified."""

    PENDING = "pending"
    VERIFIED = "verified"
    REJECTED = "rejected"
    OUTLIER = "outlier"
    DROPPED = "dropped"


@dataclass
class LoopRecord:
    """One loop candidate and what became of it.

    ``reason``: why it has its status (a verification check, ``"gnc weight 0.00"``, ...);
    ``verification``: the numbers of the check (None until verified); ``weight``: its GNC weight
    in the last optimisation (NaN when not in the graph).
    """

    number: int
    candidate: LoopCandidate
    status: LoopStatus = LoopStatus.PENDING
    reason: str = "waiting for images"
    verification: Verification | None = None
    weight: float = float("nan")

    @property
    def needs(self) -> tuple[tuple[RobotId, int], tuple[RobotId, int]]:
        c = self.candidate
        return (c.robot_a, c.frame_a), (c.robot_b, c.frame_b)

    def to_dict(self) -> dict:
        c = self.candidate
        out = {
            "number": self.number,
            "robot_a": c.robot_a,
            "frame_a": c.frame_a,
            "robot_b": c.robot_b,
            "frame_b": c.frame_b,
            "inter_robot": c.inter_robot,
            "code_distance": c.distance,
            "support": c.support,
            "direction": c.direction,
            "status": self.status.value,
            "reason": self.reason,
            "weight": None if self.weight != self.weight else self.weight,
        }
        if self.verification is not None:
            out["verification"] = self.verification.to_dict()
        return out


@dataclass(frozen=True, eq=False)
class MapUpdate:
    """What the server tells a robot after a re-optimisation.

    ``common_from_robot_origin`` (4, 4): where the robot's odometry frame sits in the common
    frame. ``keyframes`` (K,) and ``common_from_cam`` (K, 4, 4): the corrected poses of the
    graph's nodes of this robot. ``version``: counts the optimisations (increasing).
    ``trajectory_common_from_cam`` (N, 4, 4): every frame of the optimised trajectory (frames
    between nodes move with the node before them), so that a frame that was a node before
    (the last frame of an earlier optimisation) can still be compared; None when not given.
    """

    robot: RobotId
    version: int
    common_from_robot_origin: np.ndarray
    keyframes: np.ndarray
    common_from_cam: np.ndarray
    trajectory_common_from_cam: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class VerifyJob:
    """A pending candidate whose two images are in: loop ``number``'s left images of
    ``(robot_a, frame_a)`` and ``(robot_b, frame_b)``, ``(H, W, 3) uint8``, as received.
    ``camera``: the two robots' camera at the images' size when depth is used for this pair,
    else None, and ``without_depth`` says why not (module docstring, "Cameras")."""

    number: int
    image_a: np.ndarray
    image_b: np.ndarray
    camera: PinholeCamera | None = None
    without_depth: str | None = None


@dataclass(frozen=True, eq=False)
class GraphProblem:
    """What one optimisation needs, copied out of a :class:`MapServer` (:meth:`MapServer.graph_problem`).

    It holds arrays and dataclasses only, so :meth:`solve` can run on another thread or be
    pickled to another process while the map server takes new messages. ``trajectories``:
    robot -> ``origin_from_cam`` (N, 4, 4), the anchor first; ``loops`` the verified loops,
    ``numbers`` their loop-record numbers; ``initial_common_from_cam``: the previous solution
    (the warm start) or None. ``serial`` counts the problems taken from one map server:
    :meth:`MapServer.apply_graph` ignores a result older than the one it holds.
    """

    serial: int
    anchor: RobotId
    trajectories: dict[RobotId, np.ndarray]
    loops: tuple[LoopConstraint, ...]
    numbers: tuple[int, ...]
    keyframes: dict[RobotId, np.ndarray]
    initial_common_from_cam: dict[RobotId, np.ndarray] | None
    config: GraphConfig

    def solve(self) -> PoseGraphResult:
        """:func:`~dslam.server.graph.optimise_pose_graph` on this problem."""
        return optimise_pose_graph(self.trajectories, list(self.loops), self.config, keyframes=self.keyframes,
                                   anchor=self.anchor, initial_common_from_cam=self.initial_common_from_cam)


@dataclass
class _RobotState:
    origin_from_cam: list[np.ndarray] = field(default_factory=list)
    times_s: list[float] = field(default_factory=list)
    waiting: dict[int, tuple[np.ndarray, float]] = field(default_factory=dict)
    code_frames: list[int] = field(default_factory=list)


class MapServer:
    """The server's algorithms behind three message handlers (see the module docstring).

    ``estimate``: the relative-pose estimator ``estimate(img_a, img_b) -> a_from_b`` (the pose
    CNN); ``depth``: ``depth(image) -> metres`` for the refinement and the photometric check
    (optional); ``camera``: the camera of every robot not given its own with :meth:`set_camera`
    (optional; the module docstring, "Cameras", says when depth is used).
    """

    def __init__(
        self,
        estimate: PoseEstimator,
        config: ServerConfig = ServerConfig(),
        depth: DepthFn | None = None,
        camera: PinholeCamera | None = None,
    ) -> None:
        self.config = config
        self.estimate = estimate
        self.depth = depth
        self.camera = camera
        self.cameras: dict[RobotId, PinholeCamera] = {}
        self.verification_without_depth: Counter[str] = Counter()
        self._without_depth: dict[int, str | None] = {}  # loop number -> reason, until its verification is recorded
        self.detector = CandidateDetector(config.code_dim, config.candidates)
        self.loops: list[LoopRecord] = []
        self.map: PoseGraphResult | None = None
        self.version = 0
        self.unrequested_images = 0
        self._anchor: RobotId | None = config.anchor
        self._robots: dict[RobotId, _RobotState] = {}
        self._images: dict[tuple[RobotId, int], np.ndarray] = {}
        self._recent: dict[RobotId, OrderedDict[int, np.ndarray]] = {}  # the image cache, per robot, LRU
        self.image_cache_hits = 0
        self._requested: set[tuple[RobotId, int]] = set()
        self._constraints: list[tuple[int, LoopConstraint]] = []  # (record number, loop)
        self._in_last_graph: set[int] = set()
        self._warm_start: dict[RobotId, np.ndarray] | None = None  # poses of a restored map (restore_loops)
        self._verifying: set[int] = set()  # loop numbers handed out as VerifyJobs, not decided yet
        self._problems_taken = 0
        self._problem_applied = 0  # serial of the GraphProblem whose result is self.map

    # -- messages -------------------------------------------------------------------------

    def _robot(self, robot: RobotId) -> _RobotState:
        if robot not in self._robots:
            self._robots[robot] = _RobotState()
            if self._anchor is None:
                self._anchor = robot
        return self._robots[robot]

    def set_camera(self, robot: RobotId, camera: PinholeCamera) -> bool:
        """``robot``'s camera (intrinsics of the images it sends); True when it changed."""
        if not isinstance(camera, PinholeCamera):
            raise ValueError(f"camera of robot {robot!r}: expected a PinholeCamera, got {type(camera).__name__}")
        changed = self.cameras.get(robot) != camera
        self.cameras[robot] = camera
        return changed

    def camera_of(self, robot: RobotId) -> PinholeCamera | None:
        """``robot``'s camera (:meth:`set_camera`, else the constructor's ``camera``), None when unknown."""
        return self.cameras.get(robot, self.camera)

    def _verification_camera(self, robot_a: RobotId, robot_b: RobotId, image_a: np.ndarray,
                             image_b: np.ndarray) -> tuple[PinholeCamera | None, str | None]:
        """``(camera, None)`` when the pair is verified with depth, else ``(None, reason)``."""
        if self.depth is None:
            return None, "depth off"
        camera_a, camera_b = self.camera_of(robot_a), self.camera_of(robot_b)
        if camera_a is None or camera_b is None:
            return None, "camera unknown"
        if np.shape(image_a)[:2] != np.shape(image_b)[:2]:
            return None, "image sizes differ"
        height, width = np.shape(image_a)[:2]
        at_size = [c if (c.width, c.height) == (width, height) else c.scaled(width, height) for c in (camera_a, camera_b)]
        difference = max(abs(getattr(at_size[0], name) - getattr(at_size[1], name)) for name in ("fx", "fy", "cx", "cy"))
        if difference > self.config.camera_tolerance_px:
            return None, "cameras differ"
        return at_size[0], None

    def on_odometry(self, robot: RobotId, frame: int, prev_from_cur: np.ndarray, time_s: float) -> list[MapUpdate]:
        """Record ``cam_{frame-1}_from_cam_frame`` of ``robot``; returns map updates when a verified
        loop that was waiting for this odometry can now enter the graph (usually none)."""
        return self._optimise() if self.add_odometry(robot, frame, prev_from_cur, time_s) else []

    def add_odometry(self, robot: RobotId, frame: int, prev_from_cur: np.ndarray, time_s: float) -> bool:
        """:meth:`on_odometry` without the optimisation: True when one is due (a verified loop that
        waited for this odometry can now enter the graph)."""
        state = self._robot(robot)
        frame = int(frame)
        prev_from_cur = np.asarray(prev_from_cur, dtype=float)
        if frame < 0:
            raise ValueError(f"odometry of robot {robot!r}: frame must be >= 0, got {frame}")
        if frame > 0 and not is_se3(prev_from_cur, atol=1e-4):
            raise ValueError(f"odometry of robot {robot!r} frame {frame}: not a rigid transform")
        if frame < len(state.origin_from_cam) or frame in state.waiting:
            raise ValueError(f"odometry of robot {robot!r} frame {frame} received twice")
        state.waiting[frame] = (prev_from_cur, float(time_s))
        before = len(state.origin_from_cam)
        while len(state.origin_from_cam) in state.waiting:
            step, stamp = state.waiting.pop(len(state.origin_from_cam))
            pose = np.eye(4) if not state.origin_from_cam else state.origin_from_cam[-1] @ step
            state.origin_from_cam.append(pose)
            state.times_s.append(stamp)
        grown = range(before, len(state.origin_from_cam))
        unlocked = any(
            number not in self._in_last_graph
            and any(r == robot and f in grown for r, f in ((loop.robot_a, loop.frame_a), (loop.robot_b, loop.frame_b)))
            for number, loop in self._constraints
        )
        return unlocked

    def on_code(self, robot: RobotId, frame: int, code: np.ndarray) -> list[ImageRequest]:
        """Add a place code; returns the images the new loop candidates need."""
        state = self._robot(robot)
        frame = int(frame)
        candidates = self.detector.add_code(robot, frame, code)
        state.code_frames.append(frame)
        requests: list[ImageRequest] = []
        for candidate in candidates:
            record = LoopRecord(len(self.loops), candidate)
            self.loops.append(record)
            if self.pending_count() > self.config.max_pending:
                record.status, record.reason = LoopStatus.DROPPED, f"more than {self.config.max_pending} candidates pending"
                continue
            missing = [key for key in record.needs if key not in self._images]
            for key in missing:
                if key not in self._requested:
                    self._requested.add(key)
                    requests.append(ImageRequest(*key))
            if not missing:  # both images held already (for other candidates): no arrival would complete it,
                self._requested.add(record.needs[0])  # so "fetch" one of them (from memory, image_in_memory)
                requests.append(ImageRequest(*record.needs[0]))
        return requests

    def on_image(self, robot: RobotId, frame: int, image: np.ndarray) -> list[MapUpdate]:
        """Take a requested image; verify the candidates it completes; re-optimise on a new loop."""
        accepted = False
        for job in self.add_image(robot, frame, image):
            accepted |= self.record_verification(job.number, self.verify(job))
        return self._optimise() if accepted else []

    def add_image(self, robot: RobotId, frame: int, image: np.ndarray) -> list[VerifyJob]:
        """:meth:`on_image`'s first part: take the image, return the candidates it completes.

        An image no pending candidate asked for is dropped (counted in ``unrequested_images``).
        Each job's candidate stays pending until :meth:`record_verification`; the images travel
        with the jobs, and the map server keeps only those that other candidates still wait for.
        """
        key = (robot, int(frame))
        waiting = [record for record in self.loops
                   if record.status is LoopStatus.PENDING and record.number not in self._verifying]
        if not any(key in record.needs for record in waiting):
            self.unrequested_images += 1
            return []
        self._requested.discard(key)
        self._images[key] = np.asarray(image)
        self._remember(key, self._images[key])
        jobs = []
        for record in waiting:
            if key in record.needs and all(need in self._images for need in record.needs):
                (key_a, key_b) = record.needs
                image_a, image_b = self._images[key_a], self._images[key_b]
                camera, reason = self._verification_camera(key_a[0], key_b[0], image_a, image_b)
                jobs.append(VerifyJob(record.number, image_a, image_b, camera, reason))
                self._without_depth[record.number] = reason
                self._verifying.add(record.number)
        self._release_images()
        return jobs

    def verify(self, job: VerifyJob) -> Verification:
        """The pose CNN on the job's pair, verified (:func:`~dslam.server.verify.verify_candidate`),
        with depth when the job has a camera. Reads nothing that messages change: safe to run
        beside the other handlers."""
        depth = self.depth if job.camera is not None else None
        return verify_candidate(job.image_a, job.image_b, self.estimate, self.config.verify, depth, job.camera)

    def record_verification(self, number: int, result: Verification) -> bool:
        """Put a :class:`VerifyJob`'s outcome into loop ``number``; True when it was accepted
        (a new graph constraint: an optimisation is due)."""
        record = self.loops[number]
        if number not in self._verifying or record.status is not LoopStatus.PENDING:
            raise ValueError(f"record_verification: loop {number} is not waiting for its verification "
                             f"(status {record.status.value})")
        self._verifying.discard(number)
        reason = self._without_depth.pop(number, None)
        if reason is not None:
            self.verification_without_depth[reason] += 1
        record.verification = result
        if not result.accepted:
            record.status, record.reason = LoopStatus.REJECTED, f"verification: {result.reason}"
            return False
        record.status, record.reason = LoopStatus.VERIFIED, "verified, waiting for odometry"
        c = record.candidate
        self._constraints.append((record.number, LoopConstraint(c.robot_a, c.frame_a, c.robot_b, c.frame_b, result.a_from_b,
                                                                refined=bool(result.refined))))
        return True

    def abandon_verification(self, number: int, reason: str) -> None:
        """Loop ``number``'s :class:`VerifyJob` could not be run (e.g. the estimator failed): the
        candidate is dropped with ``reason`` instead of waiting for ever."""
        if number in self._verifying:
            self._verifying.discard(number)
            self._without_depth.pop(number, None)
            record = self.loops[number]
            if record.status is LoopStatus.PENDING:
                record.status, record.reason = LoopStatus.DROPPED, reason

    def _remember(self, key: tuple[RobotId, int], image: np.ndarray) -> None:
        """Put an image into the cache (the newest of its robot), dropping that robot's oldest beyond the bound."""
        if self.config.image_cache_per_robot == 0:
            return
        recent = self._recent.setdefault(key[0], OrderedDict())
        recent[key[1]] = image
        recent.move_to_end(key[1])
        while len(recent) > self.config.image_cache_per_robot:
            recent.popitem(last=False)

    def image_in_memory(self, robot: RobotId, frame: int) -> np.ndarray | None:
        """The image of ``(robot, frame)`` if the server holds it or has it in its cache (a hit,
        counted, and the image becomes the robot's most recent), else None: ask the robot."""
        key = (robot, int(frame))
        image = self._images.get(key)
        if image is None:
            image = self._recent.get(robot, {}).get(key[1])
        if image is not None:
            self.image_cache_hits += 1
            self._remember(key, image)
        return image

    def cached_images(self) -> set[tuple[RobotId, int]]:
        """The (robot, frame) images in the cache now (held ones may be in it too)."""
        return {(robot, frame) for robot, recent in self._recent.items() for frame in recent}

    def _release_images(self) -> None:
        still_needed = {need for record in self.loops if record.status is LoopStatus.PENDING
                        and record.number not in self._verifying for need in record.needs}
        self._images = {key: image for key, image in self._images.items() if key in still_needed}
        self._requested &= still_needed

    def cancel_pending(self, robot: RobotId | None = None, reason: str = "cancelled", frame: int | None = None) -> int:
        """Drop the pending candidates (all, those that need an image of ``robot``, or with
        ``frame`` too those that need that one image), e.g. when a robot stops answering image
        requests; their images are released. Candidates being verified (their :class:`VerifyJob`
        handed out) are not dropped: they hold their images. Returns how many were dropped."""
        dropped = 0
        for record in self.loops:
            if (record.status is LoopStatus.PENDING and record.number not in self._verifying
                    and (robot is None or any(r == robot and (frame is None or f == frame) for r, f in record.needs))):
                record.status, record.reason = LoopStatus.DROPPED, reason
                dropped += 1
        self._release_images()
        return dropped

    def wanted_images(self) -> set[tuple[RobotId, int]]:
        """The (robot, frame) images pending candidates still need and the server does not hold
        (after :meth:`restore_loops`, what must be asked for again)."""
        return {need for record in self.loops if record.status is LoopStatus.PENDING and record.number not in self._verifying
                for need in record.needs if need not in self._images}

    def restore_loops(self, records: list[LoopRecord], version: int = 0,
                      warm_start: Mapping[RobotId, np.ndarray] | None = None) -> list[MapUpdate]:
        """Put back the decisions of a stored run after its codes and odometry were replayed.

        ``records``: the stored loop records, by number; the replay must have produced the same
        candidates (same robots and frames), else ``ValueError`` (the store does not belong to this
        replay). Each record gets its stored status, reason, verification and weight; verified
        loops (``verification.accepted``) become graph constraints again, without images and
        without running the pose CNN. ``version``: the stored map version (updates continue above
        it); ``warm_start``: the stored ``common_from_cam`` poses, the optimiser's starting point.
        Returns the map updates of one optimisation over everything restored.
        """
        if len(records) > len(self.loops):
            raise ValueError(f"restore_loops: the store has {len(records)} loop candidates, the replay produced "
                             f"only {len(self.loops)} (the store does not match its codes)")
        for stored in records:
            record = self.loops[stored.number]
            if record.candidate.key != stored.candidate.key:
                raise ValueError(f"restore_loops: candidate {stored.number} is {stored.candidate.key} in the store "
                                 f"but {record.candidate.key} in the replay")
            record.status, record.reason = stored.status, stored.reason
            record.verification, record.weight = stored.verification, stored.weight
        self._verifying.clear()
        self._without_depth.clear()
        self._constraints = [
            (record.number, LoopConstraint(record.candidate.robot_a, record.candidate.frame_a,
                                           record.candidate.robot_b, record.candidate.frame_b,
                                           record.verification.a_from_b, refined=bool(record.verification.refined)))
            for record in self.loops
            if record.verification is not None and record.verification.accepted
        ]
        self._release_images()
        self.version = int(version)
        self._warm_start = None if warm_start is None else {robot: np.asarray(p) for robot, p in warm_start.items()}
        return self._optimise()

    def optimise(self, fresh: bool = False) -> list[MapUpdate]:
        """Re-optimise the pose graph over every odometry frame received so far (e.g. once at the
        end of a run, so that the final map does not depend on when the last loop arrived).
        ``fresh``: start from the odometry and the joining loops, not from the last map (the final
        map then depends only on the odometry and the verified loops, not on the order in which
        the loops came and were optimised). Returns the map updates, none when there is no verified loop."""
        return self._optimise(fresh)

    # -- the map ----------------------------------------------------------------------------

    def _optimise(self, fresh: bool = False) -> list[MapUpdate]:
        problem = self.graph_problem(fresh)
        return [] if problem is None else self.apply_graph(problem, problem.solve())

    def graph_problem(self, fresh: bool = False) -> GraphProblem | None:
        """A copy of what an optimisation needs now (every odometry frame received, every verified
        loop, the last solution as the warm start unless ``fresh``); None when there is nothing to
        optimise (no verified loop, or no odometry of the anchor)."""
        trajectories = {robot: np.stack(state.origin_from_cam) for robot, state in self._robots.items() if state.origin_from_cam}
        if self._anchor not in trajectories or not self._constraints:
            return None
        self._problems_taken += 1
        return GraphProblem(
            serial=self._problems_taken,
            anchor=self._anchor,
            trajectories={self._anchor: trajectories.pop(self._anchor), **trajectories},
            loops=tuple(loop for _, loop in self._constraints),
            numbers=tuple(number for number, _ in self._constraints),
            keyframes={robot: np.asarray(state.code_frames, dtype=np.int64) for robot, state in self._robots.items()},
            initial_common_from_cam=None if fresh else self.map.common_from_cam if self.map is not None else self._warm_start,
            config=self.config.graph,
        )

    def apply_graph(self, problem: GraphProblem, result: PoseGraphResult) -> list[MapUpdate]:
        """Make ``result`` (``problem.solve()``) the map: the loops of the problem get their GNC
        weights and statuses; loops verified since the problem was taken wait for the next one.
        Returns the map updates of the joined robots; none (and nothing changes) when a newer
        problem's result is already applied."""
        if problem.serial <= self._problem_applied:
            return []
        self._problem_applied = problem.serial
        self.map = result
        self.version += 1
        numbers = problem.numbers
        self._in_last_graph = {number for number, used in zip(numbers, result.loop_in_graph) if used}
        for number, weight, used, inlier in zip(numbers, result.loop_weights, result.loop_in_graph, result.loop_inlier):
            record = self.loops[number]
            record.weight = float(weight)
            if not used:
                record.status, record.reason = LoopStatus.VERIFIED, "verified, not in the graph yet (robot not joined or odometry missing)"
            elif inlier:
                record.status, record.reason = LoopStatus.VERIFIED, f"verified, gnc weight {weight:.2f}"
            else:
                record.status, record.reason = LoopStatus.OUTLIER, f"gnc weight {weight:.2f}"
        return [
            MapUpdate(
                robot,
                self.version,
                result.common_from_robot_origin[robot],
                result.keyframes[robot],
                result.common_from_cam[robot][result.keyframes[robot]],
                result.common_from_cam[robot],
            )
            for robot in result.joined
        ]

    def trajectory(self, robot: RobotId, start: int = 0) -> np.ndarray:
        """(N, 4, 4) ``origin_from_cam`` of ``robot``: its odometry as received (contiguous frames);
        ``start``: from that frame on only (N - start rows; the frames received never change, so a
        caller that keeps the earlier rows copies only the new ones)."""
        poses = self._robots[robot].origin_from_cam[start:]
        return np.stack(poses) if poses else np.zeros((0, 4, 4))

    def timestamps(self, robot: RobotId, start: int = 0) -> np.ndarray:
        """(N,) the ``time_s`` of every frame of :meth:`trajectory` (seconds, as the robot sent
        them); ``start``: from that frame on."""
        return np.asarray(self._robots[robot].times_s[start:], dtype=float)

    def common_trajectory(self, robot: RobotId) -> np.ndarray | None:
        """(N, 4, 4) ``common_from_cam`` of every frame received from ``robot``, or None when it
        is not in the common frame. Frames after the last optimisation are chained onto its last
        corrected pose with the robot's odometry."""
        if self.map is None or robot not in self.map.joined:
            return None
        count = self.frames_received(robot)
        corrected = self.map.common_from_cam[robot]
        done = len(corrected)
        if done >= count:
            return corrected[:count]
        tail = self.trajectory(robot, start=done - 1)  # only the frames after the optimisation are stacked
        correction = corrected[-1] @ se3_inverse(tail[0])
        return np.concatenate([corrected, correction @ tail[1:]])

    @property
    def robots(self) -> tuple[RobotId, ...]:
        return tuple(self._robots)

    def has_odometry(self, robot: RobotId, frame: int) -> bool:
        """Whether odometry of ``robot``'s ``frame`` was received (in the trajectory or waiting for
        earlier frames)."""
        state = self._robots.get(robot)
        return state is not None and (int(frame) < len(state.origin_from_cam) or int(frame) in state.waiting)

    def has_code(self, robot: RobotId, frame: int) -> bool:
        """Whether a place code of ``robot``'s ``frame`` was received."""
        state = self._robots.get(robot)
        return state is not None and int(frame) in state.code_frames

    def frames_received(self, robot: RobotId) -> int:
        """How many contiguous odometry frames (``0..n-1``) of ``robot`` the trajectory holds."""
        state = self._robots.get(robot)
        return 0 if state is None else len(state.origin_from_cam)

    def code_frames(self, robot: RobotId, start: int = 0) -> list[int]:
        """The frames of ``robot`` with a place code, in arrival order; ``start``: from the
        ``start``-th code on (codes are only ever appended)."""
        state = self._robots.get(robot)
        return [] if state is None else state.code_frames[start:]

    @property
    def anchor(self) -> RobotId | None:
        return self._anchor

    def pending_count(self) -> int:
        return sum(record.status is LoopStatus.PENDING for record in self.loops)

    def held_images(self) -> set[tuple[RobotId, int]]:
        """The (robot, frame) images held now (only those pending candidates need)."""
        return set(self._images)

    def summary(self) -> dict:
        """Counts for reports: codes, candidates, verified / rejected (by reason) / outlier loops."""
        statuses = Counter(record.status.value for record in self.loops)
        inter = [record for record in self.loops if record.candidate.inter_robot]
        reasons = Counter(record.reason for record in self.loops if record.status in (LoopStatus.REJECTED, LoopStatus.DROPPED))
        return {
            "robots": list(self._robots),
            "anchor": self._anchor,
            "codes": self.detector.stats.codes,
            "code_matches": self.detector.stats.matches,
            "matches_without_support": self.detector.stats.unsupported,
            "candidates": len(self.loops),
            "inter_robot_candidates": len(inter),
            "loops_by_status": {status.value: statuses.get(status.value, 0) for status in LoopStatus},
            "inter_robot_loops_verified": sum(record.status is LoopStatus.VERIFIED for record in inter),
            "inter_robot_loops_rejected": sum(record.status in (LoopStatus.REJECTED, LoopStatus.OUTLIER) for record in inter),
            "rejection_reasons": dict(reasons),
            "images_held": len(self._images),
            "image_cache": {"hits": self.image_cache_hits, "images": sum(len(r) for r in self._recent.values()),
                            "per_robot": self.config.image_cache_per_robot},
            "unrequested_images": self.unrequested_images,
            "cameras": sorted(self.cameras),
            "verification_without_depth": dict(self.verification_without_depth),
            "verifications_refined": sum(record.verification is not None and record.verification.refined
                                         for record in self.loops),
            "optimisations": self.version,
            "last_optimise_ms": None if self.map is None else self.map.optimise_time_ms,
            "joined": [] if self.map is None else list(self.map.joined),
        }


# ------------------------------------------------------------------------------------------
# Offline merge


@dataclass(frozen=True, eq=False)
class RobotInput:
    """One robot's recorded run: odometry ``origin_from_cam`` (N, 4, 4) (row f = frame f), place
    codes (M, D) with their frames (M,), optional timestamps (N,) seconds (default ``f / 10``)."""

    origin_from_cam: np.ndarray
    codes: np.ndarray
    code_frames: np.ndarray
    timestamps_s: np.ndarray | None = None


def merge_offline(
    robots: Mapping[RobotId, RobotInput],
    images: Callable[[RobotId, int], np.ndarray],
    estimate: PoseEstimator,
    config: ServerConfig = ServerConfig(),
    depth: DepthFn | None = None,
    camera: PinholeCamera | None = None,
    cameras: Mapping[RobotId, PinholeCamera] | None = None,
) -> MapServer:
    """Replay recorded runs through a :class:`MapServer` as if the robots drove at the same time.

    Frame ``t`` of every robot (in the order of ``robots``) is sent at step ``t``: odometry
    first, then the code if the frame has one; each image request is answered at once with
    ``images(robot, frame)``. The first robot is the anchor unless ``config.anchor`` says
    otherwise. Ends, as the live server does, with one optimisation from the odometry and the
    joining loops (``MapServer.optimise(fresh=True)``). ``depth``, ``camera`` (every robot's) and
    ``cameras`` (per robot, overriding ``camera``) are the map server's (module docstring,
    "Cameras"). Returns the server, holding the merged map (``server.map``) and the loop records.
    """
    if not robots:
        raise ValueError("merge_offline: no robots")
    for robot, run in robots.items():
        poses = np.asarray(run.origin_from_cam)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
            raise ValueError(f"robot {robot!r}: odometry must be (N, 4, 4), got {poses.shape}")
        frames = np.asarray(run.code_frames)
        if len(frames) != len(run.codes) or (frames.size and (frames.min() < 0 or frames.max() >= len(poses))):
            raise ValueError(
                f"robot {robot!r}: {len(run.codes)} codes need as many frames in 0..{len(poses) - 1}, got {frames.size} "
                f"frames{'' if not frames.size else f' in {frames.min()}..{frames.max()}'}"
            )
        if run.codes.ndim != 2 or run.codes.shape[1] != config.code_dim:
            raise ValueError(f"robot {robot!r}: codes must be (M, {config.code_dim}), got {run.codes.shape}")
    anchor = config.anchor if config.anchor is not None else next(iter(robots))
    if anchor not in robots:
        raise ValueError(f"merge_offline: anchor {anchor!r} is not one of the robots {list(robots)}")
    server = MapServer(estimate, replace(config, anchor=anchor), depth=depth, camera=camera)
    for robot, robot_camera in (cameras or {}).items():  # each robot's own camera, where given
        server.set_camera(robot, robot_camera)
    code_rows = {robot: {int(f): row for row, f in enumerate(run.code_frames)} for robot, run in robots.items()}
    steps = {robot: se3_inverse(run.origin_from_cam[:-1]) @ run.origin_from_cam[1:] for robot, run in robots.items()}
    for t in range(max(len(run.origin_from_cam) for run in robots.values())):
        for robot, run in robots.items():
            if t >= len(run.origin_from_cam):
                continue
            stamp = float(run.timestamps_s[t]) if run.timestamps_s is not None else t / 10.0
            server.on_odometry(robot, t, np.eye(4) if t == 0 else steps[robot][t - 1], stamp)
            if t in code_rows[robot]:
                for request in server.on_code(robot, t, run.codes[code_rows[robot][t]]):
                    server.on_image(request.robot, request.frame, images(request.robot, request.frame))
    server.optimise(fresh=True)  # the final map, as the live server makes it
    return server


def load_codes(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(codes (M, D) float32, frames (M,) int64)`` from ``D.npy`` and ``D.frames.npy``
    (what ``dslam place describe`` writes); without ``D.frames.npy`` row k is frame k."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"codes file not found: {path}")
    codes = np.load(path, allow_pickle=False)
    if codes.ndim != 2 or not np.issubdtype(codes.dtype, np.floating):
        raise ValueError(f"{path}: codes must be an (M, D) float array, got {codes.shape} {codes.dtype}")
    frames_path = path.with_suffix(".frames.npy")
    frames = np.load(frames_path, allow_pickle=False) if frames_path.is_file() else np.arange(len(codes))
    if frames.shape != (len(codes),) or not np.issubdtype(frames.dtype, np.integer):
        raise ValueError(f"{frames_path}: need ({len(codes)},) integer frame indices, got {frames.shape} {frames.dtype}")
    return codes.astype(np.float32, copy=False), frames.astype(np.int64, copy=False)


def write_merge_outputs(
    server: MapServer,
    out_dir: str | Path,
    ground_truth: Mapping[RobotId, np.ndarray] | None = None,
) -> dict:
    """Write the merged map of ``server`` to ``out_dir`` and return the summary written.

    Files: ``<robot>.txt`` (KITTI poses of every frame in the common frame, joined robots only),
    ``loops.json`` (every candidate with its status, reason, verification numbers and GNC
    weight), ``merge.json`` (the summary, each joined robot's ``common_from_robot_origin`` and,
    with ground truth, the ATE figures), ``merged.png`` (top-down view, with ``merged.json``).
    ``ground_truth``: robot -> ``world_from_cam`` (N, 4, 4) in one world shared by all robots;
    then ``ate_merged_m`` is the ATE of all joined robots' poses under one SE(3) alignment and
    ``ate_single_m[r]`` that of robot r's raw odometry aligned on its own (SE(3) too).
    """
    from dslam.data.trajectory import write_kitti_poses
    from dslam.eval.plots import save_json, save_trajectory_figure
    from dslam.eval.trajectory import Alignment, ate

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = server.summary()
    merged: dict[RobotId, np.ndarray] = {}
    for robot in server.robots:
        poses = server.common_trajectory(robot)
        if poses is not None:
            merged[robot] = poses
            write_kitti_poses(out_dir / f"{robot}.txt", poses)
    summary["trajectories"] = {str(robot): f"{robot}.txt" for robot in merged}
    summary["common_from_robot_origin"] = {} if server.map is None else server.map.common_from_robot_origin
    figure_truth = None
    if ground_truth is not None:
        single = {str(robot): ate(ground_truth[robot][: len(server.trajectory(robot))], server.trajectory(robot), Alignment.SE3).rmse_m for robot in server.robots if robot in ground_truth}
        summary["ate_single_m"] = single
        with_truth = [robot for robot in merged if robot in ground_truth]
        if with_truth:
            reference = np.concatenate([ground_truth[robot][: len(merged[robot])] for robot in with_truth])
            estimate = np.concatenate([merged[robot] for robot in with_truth])
            result = ate(reference, estimate, Alignment.SE3)
            summary["ate_merged_m"] = result.rmse_m
            summary["ate_merged_robots"] = with_truth
            common_from_world = se3_inverse(result.alignment.ref_from_est)
            figure_truth = {f"{robot} truth": common_from_world @ ground_truth[robot] for robot in with_truth}
    save_json(out_dir / "loops.json", {"loops": [record.to_dict() for record in server.loops]})
    save_json(out_dir / "merge.json", summary)
    if merged:
        save_trajectory_figure(
            out_dir / "merged.png",
            {str(robot): poses for robot, poses in merged.items()},
            figure_truth,
            title=f"merged map ({summary['inter_robot_loops_verified']} inter-robot loops verified)",
        )
    return summary


def run_merge(
    trajectory_paths: Mapping[str, str | Path],
    code_paths: Mapping[str, str | Path],
    sequence_dirs: Mapping[str, str | Path],
    out_dir: str | Path,
    pose_net_path: str | Path | None = None,
    depth_net_path: str | Path | None = None,
    config: ServerConfig = ServerConfig(),
    camera_kind: str = "auto",
    estimate: PoseEstimator | None = None,
    use_depth: bool = True,
) -> dict:
    """``dslam merge``: read the robots' files, merge them offline, write the outputs.

    Robots are named by the keys (the same set in all three mappings; the first is the anchor).
    Trajectories are KITTI poses files (``dslam vo run`` output), codes ``D.npy`` with
    ``D.frames.npy`` (``dslam place describe``), sequences KITTI-layout folders whose left images
    are sent on request. ``estimate=None`` loads the pose net (``pose_net_path``, default the
    shipped weights; :class:`~dslam.vo.cnn.NoShippedWeightsError` when there are none) and reads
    images at its input size; a given ``estimate`` gets the images at their native size.
    ``use_depth``: refine and check each loop with the depth net (``depth_net_path``, default the
    shipped one, as the robots run it: :mod:`dslam.server.verify` steps 0 and 3).
    Ground truth for the ATE figures comes from the sequences' poses when all have them (moved
    into one world by their ``world_from_origin.txt`` when all have that file). Returns the summary.
    """
    from dslam.data.kitti import KittiSequence
    from dslam.data.trajectory import read_kitti_poses

    names = list(trajectory_paths)
    for label, mapping in (("codes", code_paths), ("sequences", sequence_dirs)):
        if set(mapping) != set(names):
            raise ValueError(f"robots differ: trajectories name {sorted(names)}, {label} name {sorted(mapping)}")
    image_size = None
    depth = None
    if estimate is None:
        from dslam.server.verify import estimator_from_pose_net
        from dslam.vo.cnn import load_pose_net

        net = load_pose_net(pose_net_path)
        estimate = estimator_from_pose_net(net)
        image_size = (net.config.width, net.config.height)
    sequences = {name: KittiSequence.open(sequence_dirs[name], camera=camera_kind, size=image_size, load_right=False) for name in names}
    if use_depth:
        from dslam.vo.direct import DirectRefiner

        # the robots' depth net (at its own size) refines and checks each loop (dslam.server.verify)
        depth = DirectRefiner.load(sequences[names[0]].camera, depth_net_path).depth
    robots: dict[str, RobotInput] = {}
    for name in names:
        poses = read_kitti_poses(trajectory_paths[name]).poses
        if len(poses) > len(sequences[name]):
            raise ValueError(
                f"robot {name}: {trajectory_paths[name]} has {len(poses)} poses, the sequence {sequence_dirs[name]} only {len(sequences[name])} frames"
            )
        codes, frames = load_codes(code_paths[name])
        keep = frames < len(poses)
        robots[name] = RobotInput(poses, codes[keep], frames[keep], sequences[name].timestamps_s[: len(poses)])
    dims = {name: run.codes.shape[1] for name, run in robots.items()}
    if len(set(dims.values())) != 1:
        raise ValueError(f"codes of different lengths: {dims}")
    config = replace(config, code_dim=next(iter(dims.values())))

    def image(robot: str, frame: int) -> np.ndarray:
        return sequences[robot].frame(frame).left

    cameras = {name: sequences[name].camera for name in names}  # at the size of the images sent
    server = merge_offline(robots, image, estimate, config, depth=depth, cameras=cameras)
    ground_truth = None
    if all(sequences[name].poses is not None for name in names):
        shared = all(sequences[name].world_from_origin is not None for name in names)
        ground_truth = {
            name: (sequences[name].world_from_origin if shared else np.eye(4)) @ sequences[name].poses for name in names
        }
    summary = write_merge_outputs(server, out_dir, ground_truth)
    summary["ground_truth"] = (
        None if ground_truth is None else ("world_from_origin.txt @ poses.txt" if shared else "poses.txt, assumed to share one world")
    )
    from dslam.eval.plots import save_json

    save_json(Path(out_dir) / "merge.json", summary)
    return summary
