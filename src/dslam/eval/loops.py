"""Loop metrics against the ground truth: pooled raw-VO ATE, revisit stretches closed, candidate precision / recall.

What the map server's loops are worth depends on where the route comes back to itself. These
metrics put its loop records (``loops.json``, checked by :func:`dslam.eval.report.check_loops`)
against the route's **revisit stretches**:

Revisit pairs
    Frame pairs ``(query, ref)`` that show the same place, in robot terms ``(robot_q, frame_q,
    robot_r, frame_r)``. From ground-truth positions (:func:`revisit_pairs_from_positions`): every
    two frames whose camera centres lie within ``radius_m`` (6 m, the place-recognition radius of
    :mod:`dslam.eval.place`) and whose frames are more than ``min_gap_frames`` (100, the server's
    same-robot exclusion window) apart; or from a published pair list such as Zhang et al.'s
    ``loop_pairs_NN.txt`` when the route is that KITTI route (:func:`revisit_pairs_from_truth`).
    A route split between robots (``dslam demo --route``) keeps the frame numbers of its source
    route (``route_frames``), so "more than 100 frames apart" is measured along the one route,
    and pairs are only split between the robots that drove their two frames. Robots on separate
    routes (the demo's street grids) have no common frame numbers: the gap applies to pairs of
    one robot, and two robots' frames within the radius always form a pair.

Revisit stretch (:func:`revisit_stretches`)
    Consecutive query frames whose matched reference frames also run consecutively: two pairs
    ``(q1, r1)`` and ``(q2, r2)`` of the same two robots are linked when ``|q2 - q1| <=
    max_query_gap_frames`` (20) **and** ``|r2 - r1| <= max_ref_jump_frames`` (50), and a stretch
    is a connected set of linked pairs. So a stretch ends where the route leaves the old path
    for more than 20 frames, or where the reference jumps by more than 50 frames (the query is
    then close to another pass of the old path: a place driven three times gives the third pass
    two stretches, one per earlier pass). Both travel directions are covered (the reference may
    run backwards). Pairs whose frames a run did not reach (a shorter run) are left out.

Closed stretch (:func:`loop_closure_report`)
    A stretch is *closed* when at least one **verified** loop (status ``"verified"``: an inlier
    of the pose graph) lies on it: its two frames are within ``tolerance_frames`` (5) of the two
    frames of one of the stretch's pairs (either order of the loop's ends), and it is not false
    (true distance at most ``false_distance_m``, 10 m, as :func:`~dslam.eval.report.check_loops`
    decides). ``loop_segments_closed`` is the fraction of the stretches that are closed.

Candidates
    ``candidate_precision``: the fraction of all loop candidates (any status) that are true
    places (at most 10 m apart in truth). ``candidate_recall``: the fraction of the stretches
    with at least one true candidate on them (same rule as a closure, any status).

Pooled raw-VO ATE (:func:`pooled_single_ate`)
    Each robot's raw VO aligned on its own (SE(3), :func:`dslam.eval.trajectory.ate`), the RMS
    of the camera-centre errors pooled over all frames of all robots (m).
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dslam.eval.place import LoopGroundTruth
from dslam.eval.report import FALSE_LOOP_DISTANCE_M, LoopCheck, RunFiles
from dslam.eval.trajectory import ate

__all__ = [
    "LoopClosureReport",
    "PooledAte",
    "RevisitPairs",
    "RevisitStretch",
    "demo_run_files",
    "kitti_loop_pairs_for",
    "loop_closure_report",
    "loop_metrics",
    "pooled_single_ate",
    "revisit_pairs_from_positions",
    "revisit_pairs_from_truth",
    "revisit_stretches",
    "run_loop_metrics",
    "scene_revisit_pairs",
]

#: Two frames within this distance show the same place (the place-recognition radius).
REVISIT_RADIUS_M = 6.0
#: Frames of one route closer than this are not a revisit (the server's same-robot exclusion window).
MIN_GAP_FRAMES = 100
#: A stretch breaks where the queries pause for more than this many frames ...
MAX_QUERY_GAP_FRAMES = 20
#: ... or the reference frames jump by more than this.
MAX_REF_JUMP_FRAMES = 50
#: Folders a KITTI poses file ``NN.txt`` is kept in (KITTI's ``poses/``, the reference data's).
KITTI_POSES_FOLDERS = ("poses", "kitti_odometry_poses")
#: A loop lies on a stretch when both its frames are this close to one of the stretch's pairs.
TOLERANCE_FRAMES = 5


# ------------------------------------------------------------------------------------------
# Pooled ATE


@dataclass(frozen=True)
class PooledAte:
    """Each robot's raw VO aligned on its own (SE(3)): ``rmse_m`` pooled over all ``frames`` of all
    robots, ``per_robot_rmse_m`` each robot's own ATE."""

    rmse_m: float
    per_robot_rmse_m: dict[str, float]
    frames: int

    def to_dict(self) -> dict:
        return {"rmse_m": self.rmse_m, "per_robot_rmse_m": dict(self.per_robot_rmse_m), "frames": self.frames,
                "alignment": "SE(3), each robot on its own; RMS over all frames of all robots"}


def pooled_single_ate(ground_truth: Mapping[str, np.ndarray], odometry: Mapping[str, np.ndarray]) -> PooledAte:
    """:class:`PooledAte` of ``odometry`` (robot -> (M, 4, 4) ``origin_from_cam``) against
    ``ground_truth`` (robot -> (N, 4, 4), N >= M, any world frame: the alignment absorbs it)."""
    if not odometry:
        raise ValueError("pooled ATE: no robots")
    squares, per_robot, frames = 0.0, {}, 0
    for robot, est in odometry.items():
        if robot not in ground_truth:
            raise ValueError(f"pooled ATE: no ground truth for robot {robot!r}")
        est = np.asarray(est, dtype=float)
        gt = np.asarray(ground_truth[robot], dtype=float)
        if len(est) > len(gt):
            raise ValueError(f"pooled ATE: robot {robot!r} has {len(est)} poses but only {len(gt)} ground-truth poses")
        errors = ate(gt[: len(est)], est, "se3").errors_m
        per_robot[str(robot)] = float(np.sqrt(np.mean(errors**2)))
        squares += float(np.sum(errors**2))
        frames += len(errors)
    return PooledAte(float(np.sqrt(squares / frames)), per_robot, frames)


# ------------------------------------------------------------------------------------------
# Revisit pairs


@dataclass(frozen=True, eq=False)
class RevisitPairs:
    """Same-place frame pairs in robot terms: row k is ``robots[robot_q[k]]``'s frame ``frame_q[k]``
    against ``robots[robot_r[k]]``'s frame ``frame_r[k]`` (all (P,) int64; the query is the later
    frame of the route, or of the later robot in ``robots``). ``source``: where they came from."""

    robots: tuple[str, ...]
    robot_q: np.ndarray
    frame_q: np.ndarray
    robot_r: np.ndarray
    frame_r: np.ndarray
    source: str

    def __len__(self) -> int:
        return len(self.frame_q)


def revisit_pairs_from_positions(
    positions_xyz: Mapping[str, np.ndarray],
    route_frames: Mapping[str, np.ndarray] | None = None,
    radius_m: float = REVISIT_RADIUS_M,
    min_gap_frames: int = MIN_GAP_FRAMES,
) -> RevisitPairs:
    """Revisit pairs from ground-truth camera centres (robot -> (N, 3), one world frame).

    ``route_frames`` (robot -> (N,) frame numbers in one source route): the robots split one
    route, the gap is measured in those numbers. ``None``: separate routes (see the module
    docstring). Uses a k-d tree; distances are 3-D.
    """
    from scipy.spatial import cKDTree

    robots = tuple(str(robot) for robot in positions_xyz)
    if not robots:
        raise ValueError("revisit pairs: no robots")
    if radius_m <= 0 or min_gap_frames < 0:
        raise ValueError(f"revisit pairs: radius must be > 0 and the gap >= 0, got {radius_m} m, {min_gap_frames} frames")
    points = [np.asarray(positions_xyz[robot], dtype=float).reshape(-1, 3) for robot in positions_xyz]
    owner = np.concatenate([np.full(len(p), k, dtype=np.int64) for k, p in enumerate(points)])
    local = np.concatenate([np.arange(len(p), dtype=np.int64) for p in points])
    if route_frames is not None:
        for robot, p in zip(positions_xyz, points):
            if robot not in route_frames or len(route_frames[robot]) < len(p):
                raise ValueError(f"revisit pairs: robot {robot!r} has {len(p)} positions but "
                                 f"{len(route_frames.get(robot, ()))} route frame numbers")
        order = np.concatenate([np.asarray(route_frames[robot], dtype=np.int64)[: len(p)]
                                for robot, p in zip(positions_xyz, points)])
    else:
        order = None
    every = np.concatenate(points)
    if not np.all(np.isfinite(every)):
        raise ValueError("revisit pairs: positions contain NaN or inf")
    found = cKDTree(every).query_pairs(r=radius_m, output_type="ndarray").reshape(-1, 2)
    i, j = found[:, 0].astype(np.int64), found[:, 1].astype(np.int64)
    if order is not None:
        keep = np.abs(order[i] - order[j]) > min_gap_frames
        later_first = order[i] > order[j]
    else:
        same = owner[i] == owner[j]
        keep = ~same | (np.abs(local[i] - local[j]) > min_gap_frames)
        later_first = np.where(same, local[i] > local[j], owner[i] > owner[j])
    i, j, later_first = i[keep], j[keep], later_first[keep]
    q = np.where(later_first, i, j)
    r = np.where(later_first, j, i)
    where = "route frame numbers" if order is not None else "frames of one robot"
    return RevisitPairs(robots, owner[q], local[q], owner[r], local[r],
                        f"positions within {radius_m:g} m, more than {min_gap_frames} {where} apart")


def revisit_pairs_from_truth(
    truth: LoopGroundTruth,
    route_frames: Mapping[str, np.ndarray],
    min_gap_frames: int = MIN_GAP_FRAMES,
) -> RevisitPairs:
    """Revisit pairs from a pair list in the source route's frame numbers (``loop_pairs_NN.txt``,
    :func:`dslam.eval.place.read_loop_pairs`): each number is mapped to the robot that drove it
    (``route_frames``: robot -> (N,) the route frame numbers of its frames 0..N-1); pairs with a
    frame no robot drove, or not more than ``min_gap_frames`` apart, are left out."""
    robots = tuple(str(robot) for robot in route_frames)
    if not robots:
        raise ValueError("revisit pairs: no robots")
    numbers = [np.asarray(route_frames[robot], dtype=np.int64) for robot in route_frames]
    source = np.concatenate(numbers)
    if np.unique(source).size != source.size:
        raise ValueError("revisit pairs: two robots claim the same route frame")
    owner = np.concatenate([np.full(len(n), k, dtype=np.int64) for k, n in enumerate(numbers)])
    local = np.concatenate([np.arange(len(n), dtype=np.int64) for n in numbers])
    sort = np.argsort(source)
    source, owner, local = source[sort], owner[sort], local[sort]
    pairs = truth.pairs[truth.pairs[:, 0] - truth.pairs[:, 1] > min_gap_frames]

    def lookup(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        where = np.clip(np.searchsorted(source, frames), 0, max(len(source) - 1, 0))
        return where, (source[where] == frames) if len(source) else np.zeros(len(frames), bool)

    wq, found_q = lookup(pairs[:, 0])
    wr, found_r = lookup(pairs[:, 1])
    keep = found_q & found_r
    wq, wr = wq[keep], wr[keep]
    return RevisitPairs(robots, owner[wq], local[wq], owner[wr], local[wr],
                        f"{truth.source} (more than {min_gap_frames} frames apart)")


# ------------------------------------------------------------------------------------------
# Stretches


@dataclass(frozen=True, eq=False)
class RevisitStretch:
    """One revisit stretch (see the module docstring): ``robot_query``'s frames ``query_first``..
    ``query_last`` pass again where ``robot_ref`` drove frames ``ref_first``..``ref_last``.

    ``pairs``: (K, 2) ``(frame_q, frame_r)`` its revisit pairs; ``direction``: +1 the same way as
    before, -1 the opposite way, 0 undecided (one query frame).
    """

    number: int
    robot_query: str
    robot_ref: str
    query_first: int
    query_last: int
    ref_first: int
    ref_last: int
    direction: int
    pairs: np.ndarray = field(repr=False)

    @property
    def query_frames(self) -> int:
        return int(np.unique(self.pairs[:, 0]).size)

    def to_dict(self) -> dict:
        return {"number": self.number, "robot_query": self.robot_query, "query_frames": [self.query_first, self.query_last],
                "robot_ref": self.robot_ref, "ref_frames": [self.ref_first, self.ref_last], "direction": self.direction,
                "pairs": int(len(self.pairs)), "distinct_query_frames": self.query_frames}


def revisit_stretches(
    pairs: RevisitPairs,
    max_query_gap_frames: int = MAX_QUERY_GAP_FRAMES,
    max_ref_jump_frames: int = MAX_REF_JUMP_FRAMES,
) -> tuple[RevisitStretch, ...]:
    """The revisit stretches of ``pairs`` (the linking rule in the module docstring), ordered by
    robot pair, then first query frame."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if max_query_gap_frames < 0 or max_ref_jump_frames < 0:
        raise ValueError("revisit stretches: the gaps must be >= 0")
    n = len(pairs)
    if n == 0:
        return ()
    n_robots = len(pairs.robots)
    group = pairs.robot_q * n_robots + pairs.robot_r
    # Chebyshev distance <= 1 on these coordinates is exactly the linking rule; groups sit 4 apart.
    coords = np.stack([pairs.frame_q / max(max_query_gap_frames, 1e-9), pairs.frame_r / max(max_ref_jump_frames, 1e-9),
                       4.0 * group], axis=1)
    links = cKDTree(coords).query_pairs(r=1.0 + 1e-9, p=np.inf, output_type="ndarray")
    graph = coo_matrix((np.ones(len(links)), (links[:, 0], links[:, 1])), shape=(n, n)) if len(links) else coo_matrix((n, n))
    _, label = connected_components(graph, directed=False)
    stretches = []
    for component in np.unique(label):
        rows = np.flatnonzero(label == component)
        q, r = pairs.frame_q[rows], pairs.frame_r[rows]
        direction = 0
        if np.unique(q).size > 1 and np.unique(r).size > 1:
            direction = 1 if np.corrcoef(q, r)[0, 1] >= 0 else -1
        order = np.lexsort((r, q))
        stretches.append(((int(group[rows[0]]), int(q.min())), RevisitStretch(
            number=0, robot_query=pairs.robots[int(pairs.robot_q[rows[0]])], robot_ref=pairs.robots[int(pairs.robot_r[rows[0]])],
            query_first=int(q.min()), query_last=int(q.max()), ref_first=int(r.min()), ref_last=int(r.max()),
            direction=direction, pairs=np.stack([q[order], r[order]], axis=1))))
    stretches.sort(key=lambda item: item[0])
    return tuple(RevisitStretch(k, s.robot_query, s.robot_ref, s.query_first, s.query_last, s.ref_first, s.ref_last,
                                s.direction, s.pairs) for k, (_, s) in enumerate(stretches))


# ------------------------------------------------------------------------------------------
# Closure


@dataclass(frozen=True, eq=False)
class LoopClosureReport:
    """Loops against the revisit stretches (definitions in the module docstring).

    ``closed_by[k]`` / ``candidates_on[k]``: the numbers of the verified loops / of all true
    candidates that lie on stretch k. ``verified_off_stretch``: verified true loops on no stretch
    (true places the route's revisit pairs do not list, e.g. 6-10 m apart or under the gap).
    """

    stretches: tuple[RevisitStretch, ...]
    closed_by: tuple[tuple[int, ...], ...]
    candidates_on: tuple[tuple[int, ...], ...]
    candidates: int
    true_candidates: int
    verified_off_stretch: tuple[int, ...]
    source: str
    tolerance_frames: int
    false_distance_m: float

    @property
    def total(self) -> int:
        return len(self.stretches)

    @property
    def closed(self) -> int:
        return sum(bool(numbers) for numbers in self.closed_by)

    @property
    def closed_fraction(self) -> float | None:
        """``loop_segments_closed``: closed stretches / stretches (None without stretches)."""
        return self.closed / self.total if self.total else None

    @property
    def candidate_precision(self) -> float | None:
        """True candidates / candidates (None without candidates)."""
        return self.true_candidates / self.candidates if self.candidates else None

    @property
    def candidate_recall(self) -> float | None:
        """Stretches with a true candidate on them / stretches (None without stretches)."""
        return sum(bool(numbers) for numbers in self.candidates_on) / self.total if self.total else None

    def to_dict(self) -> dict:
        return {
            "loop_segments_total": self.total,
            "loop_segments_closed_count": self.closed,
            "loop_segments_closed": self.closed_fraction,
            "candidates": self.candidates,
            "true_candidates": self.true_candidates,
            "candidate_precision": self.candidate_precision,
            "candidate_recall": self.candidate_recall,
            "verified_loops_off_stretch": list(self.verified_off_stretch),
            "revisits_from": self.source,
            "definition": (f"stretch: revisit pairs linked when query frames <= {MAX_QUERY_GAP_FRAMES} and reference "
                           f"frames <= {MAX_REF_JUMP_FRAMES} apart; closed: a verified loop within {self.tolerance_frames} "
                           f"frames of one of its pairs and at most {self.false_distance_m:g} m apart in truth"),
            "stretches": [dict(s.to_dict(), closed=bool(by), verified_loops=list(by), candidates=list(on))
                          for s, by, on in zip(self.stretches, self.closed_by, self.candidates_on)],
        }


def loop_closure_report(
    stretches: Sequence[RevisitStretch],
    checks: Sequence[LoopCheck],
    tolerance_frames: int = TOLERANCE_FRAMES,
    source: str = "",
    false_distance_m: float = FALSE_LOOP_DISTANCE_M,
) -> LoopClosureReport:
    """Which stretches the loop candidates ``checks`` (:func:`dslam.eval.report.check_loops`) reach."""
    from scipy.spatial import cKDTree

    if tolerance_frames < 0:
        raise ValueError(f"tolerance must be >= 0 frames, got {tolerance_frames}")
    stretches = tuple(stretches)
    keys = sorted({(s.robot_query, s.robot_ref) for s in stretches})
    group = {key: k for k, key in enumerate(keys)}
    rows, owner = [], []
    for index, stretch in enumerate(stretches):
        g = group[(stretch.robot_query, stretch.robot_ref)]
        rows.append(np.c_[stretch.pairs.astype(float), np.full(len(stretch.pairs), 10.0 * (tolerance_frames + 1) * g)])
        owner.append(np.full(len(stretch.pairs), index))
    tree = cKDTree(np.concatenate(rows)) if rows else None
    owner_of = np.concatenate(owner) if owner else np.zeros(0, int)

    def on(check: LoopCheck) -> set[int]:
        found: set[int] = set()
        if tree is None:
            return found
        for (robot_q, frame_q), (robot_r, frame_r) in (((check.robot_a, check.frame_a), (check.robot_b, check.frame_b)),
                                                       ((check.robot_b, check.frame_b), (check.robot_a, check.frame_a))):
            g = group.get((robot_q, robot_r))
            if g is None:
                continue
            point = [frame_q, frame_r, 10.0 * (tolerance_frames + 1) * g]
            found.update(int(owner_of[i]) for i in tree.query_ball_point(point, r=tolerance_frames + 1e-9, p=np.inf))
        return found

    closed_by: list[list[int]] = [[] for _ in stretches]
    candidates_on: list[list[int]] = [[] for _ in stretches]
    off: list[int] = []
    true_candidates = 0
    for check in checks:
        if check.false:
            continue
        true_candidates += 1
        hits = on(check)
        for index in sorted(hits):
            candidates_on[index].append(check.number)
            if check.status == "verified":
                closed_by[index].append(check.number)
        if check.status == "verified" and not hits:
            off.append(check.number)
    return LoopClosureReport(stretches, tuple(map(tuple, closed_by)), tuple(map(tuple, candidates_on)), len(checks),
                             true_candidates, tuple(off), source, int(tolerance_frames), float(false_distance_m))


# ------------------------------------------------------------------------------------------
# Scenes on disk


def _sim_meta(folder: Path) -> dict:
    path = folder / "sim.json"
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err})") from None


def kitti_loop_pairs_for(source: str | None) -> Path | None:
    """``loop_pairs_NN.txt`` of the reference data (:func:`dslam.data.reference.shared_data_dir`)
    for a route whose source is KITTI's poses file ``.../NN.txt``, or None."""
    from dslam.data.reference import shared_data_dir

    if not source:
        return None
    path = Path(source)
    if not (len(path.stem) == 2 and path.stem.isdigit() and path.parent.name in KITTI_POSES_FOLDERS):
        return None
    stem = path.stem
    root = shared_data_dir()
    candidate = None if root is None else root / "kitti_loop_closure_6m" / f"loop_pairs_{stem}.txt"
    return candidate if candidate is not None and candidate.is_file() else None


def scene_revisit_pairs(
    sequences: Mapping[str, str | Path],
    world_from_cam_gt: Mapping[str, np.ndarray],
    frames: Mapping[str, int] | None = None,
    loop_pairs: str | Path | None = None,
) -> RevisitPairs:
    """The revisit pairs of rendered robots' sequences (robot -> KITTI-layout folder with its
    ``sim.json``), in the order given.

    ``world_from_cam_gt``: robot -> (N, 4, 4) ground truth in one world; ``frames``: robot -> how
    many frames its run reached (default all). When every ``sim.json`` names one source route
    other than a grid, the robots split it: ``route_frames`` come from their ``source_frames``
    ranges (parts that share frames are taken as separate routes that meet there). ``loop_pairs``: a pair list in that route's numbers; by default the
    reference data's ``loop_pairs_NN.txt`` of a KITTI route when there is one, else the positions.
    """
    from dslam.eval.place import read_loop_pairs

    robots = [str(robot) for robot in sequences]
    used = {robot: len(world_from_cam_gt[robot]) if frames is None else int(frames[robot]) for robot in robots}
    metas = {robot: _sim_meta(Path(sequences[robot])) for robot in robots}
    sources = {meta.get("source") for meta in metas.values()}
    route_frames = None
    if len(sources) == 1 and None not in sources and "grid" not in sources:
        route_frames = {}
        for robot, meta in metas.items():
            span = meta.get("source_frames")
            if not span or len(span) != 2:
                route_frames = None
                break
            route_frames[robot] = np.arange(int(span[0]), int(span[1]), dtype=np.int64)[: used[robot]]
    if route_frames is not None:
        numbers = np.concatenate(list(route_frames.values()))
        if np.unique(numbers).size != numbers.size:
            route_frames = None  # parts that overlap: the robots meet on the shared frames, as on separate routes
    if loop_pairs is None and route_frames is not None:
        loop_pairs = kitti_loop_pairs_for(next(iter(sources)))
    if loop_pairs is not None:
        if route_frames is None:
            route_frames = {robot: np.arange(used[robot], dtype=np.int64) for robot in robots}
        return revisit_pairs_from_truth(read_loop_pairs(loop_pairs), route_frames)
    positions = {robot: np.asarray(world_from_cam_gt[robot])[: used[robot], :3, 3] for robot in robots}
    return revisit_pairs_from_positions(positions, route_frames)


def loop_metrics(
    pairs: RevisitPairs,
    checks: Sequence[LoopCheck],
    ground_truth: Mapping[str, np.ndarray] | None = None,
    odometry: Mapping[str, np.ndarray] | None = None,
) -> dict:
    """The fields ``metrics.json`` / ``slam.json`` carry: ``ate_pooled_single_m`` (with
    ``ground_truth`` and ``odometry``), ``loop_segments_closed``, ``loop_segments_total``,
    ``loop_segments_closed_count``, ``candidate_precision``, ``candidate_recall`` and the whole
    report under ``loop_segments``."""
    report = loop_closure_report(revisit_stretches(pairs), checks, source=pairs.source)
    out: dict = {}
    if ground_truth is not None and odometry is not None:
        pooled = pooled_single_ate(ground_truth, odometry)
        out["ate_pooled_single_m"] = pooled.rmse_m
    summary = report.to_dict()
    out.update({key: summary[key] for key in ("loop_segments_closed", "loop_segments_total", "loop_segments_closed_count",
                                              "candidate_precision", "candidate_recall")})
    out["loop_segments"] = summary
    return out


def demo_run_files(out_dir: str | Path) -> RunFiles:
    """The :class:`~dslam.eval.report.RunFiles` of a ``dslam demo`` output folder: robot k is
    ``rK``, drove ``scene/robot_K`` (``scene/robots.json``), wrote ``agents/rK``; ``server/``."""
    from dslam.eval.report import RobotFiles

    out = Path(out_dir)
    listing = out / "scene" / "robots.json"
    if not listing.is_file():
        raise FileNotFoundError(f"not a demo output folder: no {listing}")
    try:
        robots = json.loads(listing.read_text())["robots"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{listing}: not a robots.json of dslam sim ({err})") from None
    return RunFiles(tuple(RobotFiles(f"r{entry['id']}", out / "scene" / entry["folder"], out / "agents" / f"r{entry['id']}")
                          for entry in robots), out / "server")


def run_loop_metrics(files: RunFiles, loop_pairs: str | Path | None = None) -> dict:
    """:func:`loop_metrics` of a multi-robot run from its files (the demo's, see
    :mod:`dslam.eval.report`): each robot's ground truth (``poses.txt`` moved into the world by
    ``world_from_origin.txt``) and raw VO (``odometry.txt``), the server's ``loops.json``; the
    revisit pairs of :func:`scene_revisit_pairs` (``loop_pairs``: a pair list to use instead)."""
    from dslam.eval.report import _ground_truth, _read_json, _read_poses, check_loops

    truth, odometry, sequences = {}, {}, {}
    for robot in files.robots:
        origin_from_cam, world_from_origin = _ground_truth(Path(robot.sequence))
        truth[robot.robot] = world_from_origin @ origin_from_cam
        odometry[robot.robot] = _read_poses(Path(robot.agent_dir) / "odometry.txt", f"odometry of robot {robot.robot}")
        sequences[robot.robot] = Path(robot.sequence)
    records = _read_json(Path(files.server_dir) / "loops.json", "server loops")
    records = records["loops"] if isinstance(records, dict) else records
    checks = check_loops(records, truth).checks
    pairs = scene_revisit_pairs(sequences, truth, {robot: len(poses) for robot, poses in odometry.items()}, loop_pairs)
    return loop_metrics(pairs, checks, truth, odometry)
