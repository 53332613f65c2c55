"""The multi-robot pose graph (GTSAM 4.3): odometry chains, loop factors, GNC outlier rejection.

Nodes are Sim(3) (``gtsam.Similarity3``, :class:`GraphConfig` ``similarity``, the default) or
SE(3) (``Pose3``). A monocular robot's metric scale comes from its networks and drifts along the
way (on the validation route KITTI 06 the VO's scale wanders as a random walk of about 0.2 % per
frame, ``odometry_sigma_log_scale``; on real KITTI frames it was 11 % off): a Sim(3) node carries
a scale that stretches the odometry after it, so a robot whose odometry is 10-15 % off still
fits its true loops, which an SE(3) graph can only meet by bending and which TLS then switches
off as outliers (``tests/test_server_graph.py``). Loops are metric (the pose CNN): their
relative scale is 1 (``loop_sigma_log_scale``). On the KITTI 00 split with today's VO (about 3 %
scale error) the two give about the same map (``docs/server.md``).

Frames and names
----------------
Each robot ``r`` reports odometry in its own frame: ``origin_r_from_cam[f]`` (N, 4, 4), the first
pose the identity. The *common frame* is the anchor robot's origin (the first robot, unless told
otherwise). The result gives every joined robot's ``common_from_robot_origin`` and its poses
``common_from_cam[f]``. A loop ``a_from_b`` maps points of robot b's camera at ``frame_b`` to
robot a's camera at ``frame_a``.

The graph
---------
* **Nodes**: one ``Pose3`` ``common_from_cam`` per keyframe of each joined robot (frames with a
  place code, the loop endpoints, the first and the last frame); poses between keyframes move
  with the keyframe before them (``common_from_cam[f] = common_from_cam[k] @ inv(origin_from_cam[k]) @
  origin_from_cam[f]``), which keeps the graph N times smaller when a code is sent every N frames.
* **Odometry**: a ``BetweenFactorPose3`` between consecutive keyframes ``k < k'`` with the
  measured ``inv(origin_from_cam[k]) @ origin_from_cam[k']`` and a diagonal Gaussian noise model of
  ``sigma * sqrt(k' - k)`` (a random walk of ``odometry_sigma_translation_m`` = 5 cm and
  ``odometry_sigma_rotation_deg`` = 0.2 deg per frame: a pessimistic bound on a monocular CNN VO
  at 10 Hz, 5 % of a 1 m step; too tight a model would make true loops look like outliers).
* **Loops**: a ``BetweenFactorPose3`` ``a_from_b`` with ``refined_loop_sigma_translation_m`` =
  0.25 m and ``refined_loop_sigma_rotation_deg`` = 1 deg when the server refined the loop by direct
  alignment with the depth net (``LoopConstraint.refined``; measured on the validation splits, KITTI
  00 in world 1300 and 05 in world 1305: median error 5 cm / 0.05 deg, the largest 0.17 m / 0.15 deg;
  chosen over 0.5 m / 2 deg and 0.15 m / 0.5 deg by the merged ATE there, docs/server.md), else
  ``loop_sigma_translation_m`` = 0.5 m and ``loop_sigma_rotation_deg`` = 2 deg (the pose CNN's
  answers alone: the net across two passes is far less accurate than
  frame to frame).
* **Gauge**: a tight prior (1e-6) on the anchor's first pose at the identity. In Sim(3) that
  fixes the map's metric scale to the anchor's at its first keyframe, so *which* robot anchors
  changes the merged map by a global scale when the robots' VO scales differ (measured on the
  KITTI 00 split, world 7, the same loops: SE(3)-aligned ATE 7.65 m with r0 as anchor, 5.77 m
  with r1; Sim(3)-aligned 4.37 m both). Servers and the demo therefore name the anchor rather
  than take the first robot heard from. ``metric_scale_sigma_log`` (off by default) instead
  frees the anchor's scale and pulls every robot's *mean* log scale to 0 (the VO is metric), as
  one prior of ``sigma * sqrt(n)`` on each of its n nodes: the map no longer depends on the
  anchor (7.65 / 5.77 m -> 6.90 m both at 0.1), but a robot with a good scale is pulled towards
  a bad one's, and on the validation route (KITTI 06, world 1306, one robot) the SLAM ATE went
  3.40 -> 3.63 m, so it stays an option.
* **Joining**: a robot enters the common frame with its first verified loop to a robot already
  in it (breadth-first over the loops, in the order given); its initial estimate comes from that
  loop. Before that it is *not in the graph*: its odometry alone says nothing about where it is in
  the common frame, and a loose prior there would only add unobservable variables to every
  optimisation (its own map stays its raw odometry). A joined robot gets a very loose prior
  (``join_prior_sigma_m`` = 1e4 m, 1e2 rad: information 1e-8, no pull on the solution) on its first
  keyframe at its initial estimate, only to keep the system well posed if GNC turns its loops off.
* **Robustness**: graduated non-convexity with the truncated-least-squares loss
  (``GncLMOptimizer``, ``GncLMParams(LevenbergMarquardtParams())``, ``setLossType(TLS)``) with the
  priors and odometry factors as known inliers, so only loop factors can be switched off. The TLS
  threshold is the chi-square quantile of ``gnc_inlier_probability`` = 0.99 for 6 degrees of
  freedom (``setInlierCostThresholdsAtProbability``). A loop whose final weight is below 0.5 is an
  outlier: TLS weights end at 0 or 1, and a factor at weight 0 has no effect, so a wrong loop
  cannot bend the map. A robot all of whose loops into the common frame end as outliers is
  reported as not joined.
  GNC runs only when needed: Levenberg-Marquardt first; if every loop factor's cost there is
  under its TLS threshold, all weights are 1 and that is GNC's answer too, so the graduated
  scheme (several times slower) runs only when some loop does not fit.
* **Updates**: :func:`optimise_pose_graph` rebuilds and re-optimises the whole graph (batch),
  warm-started from the previous solution; the server calls it after each new verified loop
  (rare next to frames) and chains new odometry onto the last solution in between.
  ``docs/server.md`` has the measured cost.
"""
from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from dslam.geometry import se3_inverse
from dslam.server.index import RobotId

__all__ = ["GraphConfig", "LoopConstraint", "PoseGraphResult", "optimise_pose_graph"]


@dataclass(frozen=True)
class GraphConfig:
    """Noise models and robust-estimation settings of :func:`optimise_pose_graph` (module docstring).

    ``metric_scale_sigma_log``: Sim(3) only; ``None`` (default) fixes the scale at the anchor's
    first keyframe, a value pulls each robot's mean log scale to 0 with that sigma instead (see
    the module docstring's gauge).
    ``gnc_when_needed``: solve by Levenberg-Marquardt first and run GNC only when some loop's
    cost there exceeds the TLS threshold (else all weights are 1 and GNC would return the same
    solution); False always runs GNC.
    """

    odometry_sigma_translation_m: float = 0.05
    odometry_sigma_rotation_deg: float = 0.2
    loop_sigma_translation_m: float = 0.5
    loop_sigma_rotation_deg: float = 2.0
    refined_loop_sigma_translation_m: float = 0.25
    refined_loop_sigma_rotation_deg: float = 1.0
    robust: str = "gnc"
    gnc_inlier_probability: float = 0.99
    inlier_weight: float = 0.5
    gnc_when_needed: bool = True
    join_prior_sigma_m: float = 1e4
    join_prior_sigma_rad: float = 1e2
    similarity: bool = True
    odometry_sigma_log_scale: float = 0.002
    loop_sigma_log_scale: float = 0.05
    metric_scale_sigma_log: float | None = None

    def __post_init__(self) -> None:
        if self.robust not in ("gnc", "none"):
            raise ValueError(f"GraphConfig: robust must be 'gnc' or 'none', got {self.robust!r}")
        if not 0.0 < self.gnc_inlier_probability < 1.0:
            raise ValueError(f"GraphConfig: gnc_inlier_probability must be in (0, 1), got {self.gnc_inlier_probability}")
        sigmas = (
            self.odometry_sigma_translation_m,
            self.odometry_sigma_rotation_deg,
            self.loop_sigma_translation_m,
            self.loop_sigma_rotation_deg,
            self.refined_loop_sigma_translation_m,
            self.refined_loop_sigma_rotation_deg,
            self.join_prior_sigma_m,
            self.join_prior_sigma_rad,
            self.odometry_sigma_log_scale,
            self.loop_sigma_log_scale,
            1.0 if self.metric_scale_sigma_log is None else self.metric_scale_sigma_log,
        )
        if min(sigmas) <= 0:
            raise ValueError(f"GraphConfig: every sigma must be positive, got {sigmas}")


@dataclass(frozen=True, eq=False)
class LoopConstraint:
    """A verified loop: ``a_from_b`` (4, 4) between robot a's ``frame_a`` and robot b's ``frame_b``;
    ``refined``: the pose was refined by direct alignment with depth (the tighter noise model)."""

    robot_a: RobotId
    frame_a: int
    robot_b: RobotId
    frame_b: int
    a_from_b: np.ndarray
    refined: bool = False

    @property
    def inter_robot(self) -> bool:
        return self.robot_a != self.robot_b


@dataclass(frozen=True, eq=False)
class PoseGraphResult:
    """The merged map.

    ``anchor``: the robot whose origin is the common frame. ``joined``: robots in the common frame
    (anchor first). ``common_from_robot_origin[r]`` (4, 4) and ``common_from_cam[r]`` (N_r, 4, 4)
    for each joined robot; ``keyframes[r]`` the frames that were graph nodes.
    ``loop_weights`` (L,): the GNC weight of each input loop (1 without robust estimation), NaN
    for loops left out of the graph (``loop_in_graph`` False: a robot not joined, or a frame
    beyond the odometry received). ``loop_inlier`` (L,) bool: in the graph with weight >=
    ``inlier_weight``. ``optimise_time_ms``: graph building and optimisation.
    ``error_initial`` / ``error_final``: the graph's weighted error before and after.
    ``ran_gnc``: whether the graduated scheme ran (see ``GraphConfig.gnc_when_needed``).
    """

    anchor: RobotId
    joined: tuple[RobotId, ...]
    common_from_robot_origin: dict[RobotId, np.ndarray]
    common_from_cam: dict[RobotId, np.ndarray]
    keyframes: dict[RobotId, np.ndarray]
    loop_weights: np.ndarray
    loop_in_graph: np.ndarray
    loop_inlier: np.ndarray
    optimise_time_ms: float
    error_initial: float = float("nan")
    error_final: float = float("nan")
    ran_gnc: bool = False
    not_joined: tuple[RobotId, ...] = field(default=())


def _noise(sigma_rotation_rad: float, sigma_translation_m: float, sigma_log_scale: float | None = None):
    import gtsam

    # GTSAM's Pose3 tangent order: rotation (rx, ry, rz) first, then translation; Similarity3 adds
    # the log of the scale last.
    sigmas = np.r_[np.full(3, sigma_rotation_rad), np.full(3, sigma_translation_m)]
    if sigma_log_scale is not None:
        sigmas = np.r_[sigmas, sigma_log_scale]
    return gtsam.noiseModel.Diagonal.Sigmas(sigmas)


class _Group:
    """The node type of the graph: ``Pose3`` (SE(3)) or ``Similarity3`` (Sim(3): a scale per node).

    A Sim(3) node ``(R, t, s)`` maps a point ``p`` of its camera to ``s (R p + t)`` in the common
    frame: the camera sits at ``s t``, turned by ``R``, and the odometry after it (metric, from the
    robot) is stretched by ``s``. Poses handed in and out are always SE(3) 4x4 matrices."""

    def __init__(self, similarity: bool) -> None:
        import gtsam

        self.similarity = similarity
        self.gtsam = gtsam

    def value(self, pose: np.ndarray, scale: float = 1.0):
        gtsam = self.gtsam
        if not self.similarity:
            return gtsam.Pose3(pose)
        return gtsam.Similarity3(gtsam.Rot3(pose[:3, :3]), np.asarray(pose[:3, 3], dtype=float) / scale, float(scale))

    def prior(self, key: int, pose: np.ndarray, noise):
        gtsam = self.gtsam
        factor = gtsam.PriorFactorSimilarity3 if self.similarity else gtsam.PriorFactorPose3
        return factor(key, self.value(pose), noise)

    def between(self, first: int, second: int, measured: np.ndarray, noise):
        gtsam = self.gtsam
        factor = gtsam.BetweenFactorSimilarity3 if self.similarity else gtsam.BetweenFactorPose3
        return factor(first, second, self.value(measured), noise)

    def noise(self, sigma_rotation_rad: float, sigma_translation_m: float, sigma_log_scale: float):
        return _noise(sigma_rotation_rad, sigma_translation_m, sigma_log_scale if self.similarity else None)

    def read(self, values, key: int) -> tuple[np.ndarray, float]:
        """``(common_from_cam 4x4 SE(3), scale)`` of a node."""
        if not self.similarity:
            return values.atPose3(key).matrix(), 1.0
        node = values.atSimilarity3(key)
        scale = float(node.scale())
        pose = np.eye(4)
        pose[:3, :3] = node.rotation().matrix()
        pose[:3, 3] = scale * np.asarray(node.translation(), dtype=float)
        return pose, scale


def _join_order(
    anchor: RobotId, robots: Sequence[RobotId], loops: Sequence[LoopConstraint], usable: np.ndarray
) -> dict[RobotId, int | None]:
    """Robots reachable from the anchor through usable inter-robot loops -> the loop that joined them
    (None for the anchor), in the order they joined."""
    joined: dict[RobotId, int | None] = {anchor: None}
    changed = True
    while changed:  # breadth-first in loop order; a handful of robots, a few hundred loops
        changed = False
        for number, loop in enumerate(loops):
            if not usable[number] or not loop.inter_robot:
                continue
            a_in, b_in = loop.robot_a in joined, loop.robot_b in joined
            if a_in != b_in:
                joined[loop.robot_b if a_in else loop.robot_a] = number
                changed = True
    return joined  # in joining order: each robot after the one it joined through


def _keyframes(count: int, given: np.ndarray | None, loop_frames: list[int]) -> np.ndarray:
    frames = np.arange(count) if given is None else np.asarray(given, dtype=np.int64)
    frames = frames[(frames >= 0) & (frames < count)]
    return np.unique(np.r_[frames, loop_frames, 0, count - 1]).astype(np.int64)


def optimise_pose_graph(
    trajectories: Mapping[RobotId, np.ndarray],
    loops: Sequence[LoopConstraint],
    config: GraphConfig = GraphConfig(),
    keyframes: Mapping[RobotId, np.ndarray] | None = None,
    anchor: RobotId | None = None,
    initial_common_from_cam: Mapping[RobotId, np.ndarray] | None = None,
) -> PoseGraphResult:
    """Merge robots' odometry with loops into one map (see the module docstring).

    ``trajectories``: robot -> ``origin_from_cam`` (N, 4, 4), row f = frame f. ``loops``: verified
    loops (any order; a loop naming a robot or frame not in ``trajectories`` waits outside the
    graph). ``keyframes``: robot -> frames to make graph nodes (default: every frame).
    ``anchor``: the robot that defines the common frame (default: the first of ``trajectories``).
    ``initial_common_from_cam``: a previous solution to start from, robot -> (M, 4, 4) poses of
    frames 0..M-1 (later frames are chained on with the odometry; robots not in it are placed
    through their joining loop).
    """
    import gtsam

    tick = time.perf_counter()
    robots = list(trajectories)
    if not robots:
        raise ValueError("optimise_pose_graph: no trajectories")
    anchor = robots[0] if anchor is None else anchor
    if anchor not in trajectories:
        raise ValueError(f"optimise_pose_graph: anchor {anchor!r} has no trajectory")
    poses = {robot: np.asarray(trajectories[robot], dtype=float) for robot in robots}
    for robot, stack in poses.items():
        if stack.ndim != 3 or stack.shape[1:] != (4, 4) or len(stack) == 0:
            raise ValueError(f"optimise_pose_graph: trajectory of {robot!r} must be (N, 4, 4), got {stack.shape}")
    usable = np.array(
        [
            loop.robot_a in poses
            and loop.robot_b in poses
            and 0 <= loop.frame_a < len(poses[loop.robot_a])
            and 0 <= loop.frame_b < len(poses[loop.robot_b])
            for loop in loops
        ],
        dtype=bool,
    )
    joined_by = _join_order(anchor, robots, loops, usable)
    in_graph = np.array([usable[n] and loop.robot_a in joined_by and loop.robot_b in joined_by for n, loop in enumerate(loops)], dtype=bool)

    slot = {robot: number for number, robot in enumerate(joined_by)}
    nodes: dict[RobotId, np.ndarray] = {}
    for robot in joined_by:
        loop_frames = [loop.frame_a for loop, used in zip(loops, in_graph) if used and loop.robot_a == robot]
        loop_frames += [loop.frame_b for loop, used in zip(loops, in_graph) if used and loop.robot_b == robot]
        given = None if keyframes is None or robot not in keyframes else keyframes[robot]
        nodes[robot] = _keyframes(len(poses[robot]), given, loop_frames)

    def key(robot: RobotId, frame: int) -> int:
        return (slot[robot] << 32) | int(frame)

    # Initial placement: the previous solution, else through the joining loop (joined_by is in BFS order).
    previous = {robot: np.asarray(stack, dtype=float) for robot, stack in (initial_common_from_cam or {}).items()}
    common_from_origin: dict[RobotId, np.ndarray] = {anchor: np.eye(4)}
    for robot, loop_number in joined_by.items():
        if robot in previous and len(previous[robot]):
            common_from_origin[robot] = previous[robot][0] @ se3_inverse(poses[robot][0])
        elif robot != anchor:
            loop = loops[loop_number]
            if loop.robot_b == robot:
                other, other_frame, own_frame, other_from_own = loop.robot_a, loop.frame_a, loop.frame_b, loop.a_from_b
            else:
                other, other_frame, own_frame, other_from_own = loop.robot_b, loop.frame_b, loop.frame_a, se3_inverse(loop.a_from_b)
            common_from_other_cam = common_from_origin[other] @ poses[other][other_frame]
            common_from_origin[robot] = common_from_other_cam @ other_from_own @ se3_inverse(poses[robot][own_frame])

    def initial_pose(robot: RobotId, frame: int) -> np.ndarray:
        if robot in previous and len(previous[robot]):
            known = previous[robot]
            if frame < len(known):
                return known[frame]
            return known[-1] @ se3_inverse(poses[robot][len(known) - 1]) @ poses[robot][frame]
        return common_from_origin[robot] @ poses[robot][frame]

    group = _Group(config.similarity)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    known_inliers: list[int] = []
    loop_factor_of: dict[int, int] = {}
    odometry_sigma_rot = np.radians(config.odometry_sigma_rotation_deg)
    for robot in joined_by:
        frames = nodes[robot]
        for frame in frames:
            values.insert(key(robot, frame), group.value(initial_pose(robot, frame)))
        first = frames[0]
        if robot == anchor:  # the common frame is the anchor's origin (at the robot's own scale, or the mean metric one)
            scale_gauge = 1e-6 if config.metric_scale_sigma_log is None else config.join_prior_sigma_rad
            prior_noise, prior_pose = group.noise(1e-6, 1e-6, scale_gauge), poses[robot][first]
        else:
            prior_noise = group.noise(config.join_prior_sigma_rad, config.join_prior_sigma_m, config.join_prior_sigma_rad)
            prior_pose = initial_pose(robot, first)
        known_inliers.append(graph.size())
        graph.add(group.prior(key(robot, first), prior_pose, prior_noise))
        if config.similarity and config.metric_scale_sigma_log is not None:
            # The robots' VO is metric: the robot's mean log scale is 0 up to metric_scale_sigma_log, as
            # one prior of sigma * sqrt(n) on each of its n nodes (no pull on their poses).
            node_scale = group.noise(config.join_prior_sigma_rad, config.join_prior_sigma_m,
                                     config.metric_scale_sigma_log * np.sqrt(len(frames)))
            for frame in frames:
                known_inliers.append(graph.size())
                graph.add(group.prior(key(robot, frame), initial_pose(robot, frame), node_scale))
        for start, stop in zip(frames[:-1], frames[1:]):
            steps = np.sqrt(stop - start)
            measured = se3_inverse(poses[robot][start]) @ poses[robot][stop]
            known_inliers.append(graph.size())
            graph.add(group.between(
                key(robot, start), key(robot, stop), measured,
                group.noise(odometry_sigma_rot * steps, config.odometry_sigma_translation_m * steps,
                            config.odometry_sigma_log_scale * steps),
            ))
    loop_noise = {
        False: group.noise(np.radians(config.loop_sigma_rotation_deg), config.loop_sigma_translation_m,
                           config.loop_sigma_log_scale),
        True: group.noise(np.radians(config.refined_loop_sigma_rotation_deg), config.refined_loop_sigma_translation_m,
                          config.loop_sigma_log_scale),
    }
    for number, loop in enumerate(loops):
        if in_graph[number]:
            loop_factor_of[number] = graph.size()
            graph.add(group.between(key(loop.robot_a, loop.frame_a), key(loop.robot_b, loop.frame_b), loop.a_from_b,
                                    loop_noise[bool(loop.refined)]))

    error_initial = float(graph.error(values))
    weights = np.full(len(loops), np.nan)
    lm_params = gtsam.LevenbergMarquardtParams()
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params).optimize()
    ran_gnc = False
    if config.robust == "gnc" and loop_factor_of:
        params = gtsam.GncLMParams(lm_params)
        params.setLossType(gtsam.GncLossType.TLS)
        params.setKnownInliers(known_inliers)
        optimizer = gtsam.GncLMOptimizer(graph, values, params)
        optimizer.setInlierCostThresholdsAtProbability(config.gnc_inlier_probability)
        thresholds = np.asarray(optimizer.getInlierCostThresholds())
        # When every loop already fits under the TLS threshold at the least-squares optimum, that
        # optimum is GNC's answer too (all weights 1); only otherwise run the graduated scheme.
        if not config.gnc_when_needed or any(graph.at(f).error(result) > thresholds[f] for f in loop_factor_of.values()):
            result = optimizer.optimize()
            ran_gnc = True
            factor_weights = np.asarray(optimizer.getWeights())
        else:
            factor_weights = np.ones(graph.size())
        for number, factor in loop_factor_of.items():
            weights[number] = factor_weights[factor]
        # The weighted error: a factor switched off by GNC contributes nothing.
        error_final = float(sum(factor_weights[i] * graph.at(i).error(result) for i in range(graph.size())))
    else:
        for number in loop_factor_of:
            weights[number] = 1.0
        error_final = float(graph.error(result))
    inlier = np.nan_to_num(weights, nan=0.0) >= config.inlier_weight

    # A robot joined only through loops that ended as outliers is not in the common frame.
    connected = {anchor}
    changed = True
    while changed:
        changed = False
        for number, loop in enumerate(loops):
            if inlier[number] and loop.inter_robot and (loop.robot_a in connected) != (loop.robot_b in connected):
                connected |= {loop.robot_a, loop.robot_b}
                changed = True
    joined = tuple(robot for robot in joined_by if robot in connected)

    out_origin: dict[RobotId, np.ndarray] = {}
    out_poses: dict[RobotId, np.ndarray] = {}
    for robot in joined:
        frames = nodes[robot]
        raw = poses[robot]
        read = [group.read(result, key(robot, frame)) for frame in frames]
        corrected_keys = np.stack([pose for pose, _ in read])
        scales = np.array([scale for _, scale in read])
        owner = np.searchsorted(frames, np.arange(len(raw)), side="right") - 1
        # each frame moves with the keyframe before it; under Sim(3) its odometry since that
        # keyframe is stretched by the keyframe's scale
        key_from_frame = se3_inverse(raw[frames])[owner] @ raw
        key_from_frame[:, :3, 3] *= scales[owner][:, None]
        out_poses[robot] = corrected_keys[owner] @ key_from_frame
        out_origin[robot] = corrected_keys[0] @ se3_inverse(raw[frames[0]])
    return PoseGraphResult(
        anchor=anchor,
        joined=joined,
        common_from_robot_origin=out_origin,
        common_from_cam=out_poses,
        keyframes={robot: nodes[robot] for robot in joined},
        loop_weights=weights,
        loop_in_graph=in_graph & np.isin(np.arange(len(loops)), list(loop_factor_of)),
        loop_inlier=inlier,
        optimise_time_ms=(time.perf_counter() - tick) * 1e3,
        error_initial=error_initial,
        error_final=error_final,
        ran_gnc=ran_gnc,
        not_joined=tuple(robot for robot in robots if robot not in joined),
    )
