"""Routes for the simulator: a real KITTI poses file, procedural street-grid robots, splits.

A :class:`Route` is a camera-0 path ``world_from_cam`` (N, 4, 4) at 10 Hz in a world frame whose
y axis points *down* (KITTI's: x right, y down, z forward at the first frame of a KITTI route).
The city is built around the routes (:func:`dslam.sim.world.build_world`): roads along every
route (or along the streets a grid route carries), ground about :data:`CAMERA_HEIGHT_M` below
the camera.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from dslam.data.trajectory import read_kitti_poses

__all__ = [
    "CAMERA_HEIGHT_M",
    "FRAME_PERIOD_S",
    "Route",
    "grid_routes",
    "kitti_route",
    "loop_route",
    "path_overlap_fractions",
    "split_route",
]

#: Height of camera 0 above the road (KITTI's rig: about 1.65 m).
CAMERA_HEIGHT_M = 1.65
#: KITTI records at 10 Hz.
FRAME_PERIOD_S = 0.1


@dataclass(frozen=True)
class Route:
    """A camera-0 path in the world frame (y down), one pose every :data:`FRAME_PERIOD_S`.

    Attributes:
        name: label used in file names and ``robots.json``.
        world_from_cam: (N, 4, 4) poses of camera 0 (x right, y down, z forward).
        frame_indices: (N,) index of each pose in its source route (KITTI frame number).
        source: the poses file it came from, or ``"grid"``.
        streets: road centrelines the city must contain, each an (M, 2) array of (x, z) points.
            Empty: the roads are derived from the poses (a KITTI route).
        ground_y_fn: ``f(x, z) -> y`` of the ground (arrays), for a planned world (grid routes).
            ``None``: the ground is built :data:`CAMERA_HEIGHT_M` below the poses.
        road_half_width: asphalt half width (m) the route was planned for, or ``None`` to let
            the world's seed choose it.
        height_correction_m: (N,) what was added to the source poses' y (see :func:`kitti_route`),
            or ``None``.
    """

    name: str
    world_from_cam: np.ndarray
    frame_indices: np.ndarray
    source: str
    streets: tuple[np.ndarray, ...] = field(default=(), repr=False)
    ground_y_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = field(default=None, repr=False)
    road_half_width: float | None = None
    height_correction_m: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        poses = np.asarray(self.world_from_cam, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
            raise ValueError(f"route {self.name!r}: world_from_cam must be (N, 4, 4) with N >= 1, got {poses.shape}")
        if len(self.frame_indices) != len(poses):
            raise ValueError(f"route {self.name!r}: {len(poses)} poses but {len(self.frame_indices)} frame indices")

    def __len__(self) -> int:
        return len(self.world_from_cam)

    @property
    def positions_xyz(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame."""
        return self.world_from_cam[:, :3, 3]

    def frames(self, start: int, stop: int) -> "Route":
        """The poses ``start`` to ``stop - 1`` (positions in this route, not source frame numbers)."""
        n = len(self)
        if not (0 <= start < stop <= n):
            raise ValueError(f"route {self.name!r} has {n} frames; frame range {start}:{stop} is outside 0:{n}")
        correction = None if self.height_correction_m is None else self.height_correction_m[start:stop]
        return replace(
            self, world_from_cam=self.world_from_cam[start:stop], frame_indices=self.frame_indices[start:stop],
            height_correction_m=correction,
        )


def kitti_route(path: str | Path, name: str | None = None, level_revisits: bool = True) -> Route:
    """The route of a KITTI poses file (12 numbers a line, ``world_from_cam0``), all of its frames.

    KITTI's ground truth drifts in height: where a route comes back to a place its camera can be
    metres higher or lower than the first time (up to 5.8 m on sequence 08, 1.1 m on 00), which no
    single ground surface can carry. With ``level_revisits`` the poses' y is corrected by a smooth
    offset (least squares: equal heights wherever the path passes within 6 m of itself, small
    second differences of the offset along the route, zero at the first frame), so that the city
    has one ground and a revisited street looks the same. x, z and rotations stay as given; the
    offset is kept in ``height_correction_m`` and the rendered ``poses.txt`` is the corrected,
    exact ground truth of the images.
    """
    path = Path(path)
    trajectory = read_kitti_poses(path)
    if len(trajectory) < 2:
        raise ValueError(f"{path}: a route needs at least 2 poses, found {len(trajectory)}")
    poses = trajectory.poses.copy()
    correction = None
    if level_revisits:
        correction = _level_revisits(poses[:, :3, 3])
        poses[:, 1, 3] += correction
    return Route(
        name=name or path.stem,
        world_from_cam=poses,
        frame_indices=np.arange(len(trajectory), dtype=np.int64),
        source=str(path),
        height_correction_m=correction,
    )


def _level_revisits(positions: np.ndarray, radius_m: float = 6.0, min_separation_m: float = 20.0) -> np.ndarray:
    """(N,) smooth y offsets that make the heights agree where the path meets itself (see kitti_route)."""
    from scipy.sparse import coo_matrix, identity, vstack
    from scipy.sparse.linalg import spsolve
    from scipy.spatial import cKDTree

    n = len(positions)
    xz = positions[:, [0, 2]]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    pairs = []
    for i, near in enumerate(cKDTree(xz).query_ball_point(xz, radius_m)):
        far = [j for j in near if j < i and arc[i] - arc[j] > min_separation_m]
        if far:
            j = min(far, key=lambda k: np.sum((xz[k] - xz[i]) ** 2))
            pairs.append((i, j))
    if not pairs:
        return np.zeros(n)
    pairs_arr = np.array(pairs)
    m = len(pairs_arr)
    rows = np.repeat(np.arange(m), 2)
    meet = coo_matrix((np.tile([10.0, -10.0], m), (rows, pairs_arr.ravel())), shape=(m, n))
    meet_rhs = -10.0 * (positions[pairs_arr[:, 0], 1] - positions[pairs_arr[:, 1], 1])
    # second differences per frame (about a metre apart when driving)
    k = np.arange(1, n - 1)
    smooth_w = 30.0
    smooth = coo_matrix(
        (np.concatenate([np.full(n - 2, smooth_w), np.full(n - 2, -2 * smooth_w), np.full(n - 2, smooth_w)]),
         (np.tile(np.arange(n - 2), 3), np.concatenate([k - 1, k, k + 1]))),
        shape=(n - 2, n),
    )
    anchor = coo_matrix(([10.0], ([0], [0])), shape=(1, n))
    small = identity(n, format="coo") * 1e-3  # keeps the system regular; prefers small offsets
    system = vstack([meet, smooth, anchor, small]).tocsr()
    rhs = np.concatenate([meet_rhs, np.zeros(n - 2), [0.0], np.zeros(n)])
    # normal equations: banded (second differences) plus the meeting pairs; a direct solve
    return spsolve((system.T @ system).tocsc(), system.T @ rhs)


def split_route(route: Route, n_agents: int, overlap: float = 0.0) -> list[Route]:
    """Cut a route into ``n_agents`` consecutive sub-routes, neighbours sharing ``overlap`` of their frames.

    Each agent gets ``n`` frames with ``n * K - o * (K - 1) = N`` and ``o = round(overlap * n)``
    shared with the next agent (agent k+1 starts ``o`` frames before agent k ends). Build the
    world from the *whole* route so that every agent drives through the same city.
    """
    n = len(route)
    if n_agents < 1:
        raise ValueError(f"need at least one agent, got {n_agents}")
    if not 0.0 <= overlap < 1.0:
        raise ValueError(f"overlap must be in [0, 1), got {overlap}")
    length = int(round(n / (n_agents - overlap * (n_agents - 1))))
    shared = int(round(overlap * length))
    if length - shared < 1 or length < 2:
        raise ValueError(f"cannot split {n} frames among {n_agents} agents with overlap {overlap}")
    out = []
    for k in range(n_agents):
        start = k * (length - shared)
        stop = n if k == n_agents - 1 else min(n, start + length)
        sub = route.frames(start, stop)
        out.append(replace(sub, name=f"{route.name}_agent{k}"))
    return out


def path_overlap_fractions(routes: list[Route], radius_m: float = 4.0) -> np.ndarray:
    """(R,) fraction of each route's positions within ``radius_m`` (in x, z) of another route's path.

    The other paths are densified to 0.5 m so that the test does not depend on the frame spacing.
    """
    from scipy.spatial import cKDTree

    dense = []
    for route in routes:
        xz = route.positions_xyz[:, [0, 2]]
        dense.append(_densify(xz, 0.5))
    fractions = np.zeros(len(routes))
    for i, route in enumerate(routes):
        others = [d for j, d in enumerate(dense) if j != i]
        if not others:
            continue
        tree = cKDTree(np.concatenate(others))
        dist, _ = tree.query(route.positions_xyz[:, [0, 2]])
        fractions[i] = float(np.mean(dist <= radius_m))
    return fractions


def _densify(xz: np.ndarray, step: float) -> np.ndarray:
    """Points along a polyline (M, 2) at most ``step`` apart (the vertices included)."""
    if len(xz) < 2:
        return xz
    seg = np.linalg.norm(np.diff(xz, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    q = np.unique(np.concatenate([np.linspace(0.0, s[-1], n), s]))
    return np.stack([np.interp(q, s, xz[:, 0]), np.interp(q, s, xz[:, 1])], axis=1)


# ------------------------------------------------------------------------------------------
# Street-grid robots

_MIN_BLOCK_M = 30.0
_MAX_BLOCK_M = 90.0
_SPEED_RANGE_MPS = (7.5, 12.5)
_TURN_RADIUS_M = 9.0
_GROUP_MAX = 3  # robots driving one corridor: it has three entries and three exits


@dataclass(frozen=True)
class _Terrain:
    """Gentle hills: ``y_ground(x, z)`` (world y, down) as a sum of two products of sines."""

    amplitude_m: np.ndarray  # (2,)
    wavelength_m: np.ndarray  # (2, 2)
    phase: np.ndarray  # (2, 2)
    offset: float

    def y(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        out = np.full(np.broadcast(x, z).shape, self.offset, dtype=np.float64)
        for k in range(2):
            out += self.amplitude_m[k] * (
                np.sin(2 * np.pi * x / self.wavelength_m[k, 0] + self.phase[k, 0])
                * np.sin(2 * np.pi * z / self.wavelength_m[k, 1] + self.phase[k, 1])
            )
        return out

    def gradient(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gx = np.zeros(np.broadcast(x, z).shape)
        gz = np.zeros_like(gx)
        for k in range(2):
            ax = 2 * np.pi * x / self.wavelength_m[k, 0] + self.phase[k, 0]
            az = 2 * np.pi * z / self.wavelength_m[k, 1] + self.phase[k, 1]
            gx += self.amplitude_m[k] * 2 * np.pi / self.wavelength_m[k, 0] * np.cos(ax) * np.sin(az)
            gz += self.amplitude_m[k] * 2 * np.pi / self.wavelength_m[k, 1] * np.sin(ax) * np.cos(az)
        return gx, gz


def _team_sizes(n_robots: int) -> list[int]:
    """Robots driving each corridor of a chain of teams (a bridging robot is counted in two teams).

    One team for up to three robots. More robots: ``ceil((n - 1) / 2)`` corridors of three robots
    (the last one of two when ``n`` is even), consecutive teams sharing one bridging robot, so that
    ``sum(sizes) - (len(sizes) - 1) == n``. A corridor takes at most three robots (its first node
    has three entries, its last three exits) and at least two (a lone robot would share nothing).
    """
    if n_robots <= _GROUP_MAX:
        return [n_robots]
    teams = n_robots // 2  # = ceil((n - 1) / 2)
    sizes = [_GROUP_MAX] * teams
    if n_robots % 2 == 0:
        sizes[-1] = 2
    return sizes


_DIRS = ((1, 0), (0, 1), (-1, 0), (0, -1))


def _walk(
    rng: np.random.Generator, start: tuple[int, int], first_dirs: list[tuple[int, int]], n_edges: int,
    used: set[tuple[int, int]], size: int,
) -> list[tuple[int, int]] | None:
    """Self-avoiding walk of ``n_edges`` on the node grid from ``start`` (excluded from the result).

    The first step goes along one of ``first_dirs``; nodes in ``used`` or outside ``[1, size-2]^2``
    are never entered; no U-turns. Depth-first with random order, so dead ends are backtracked.
    """
    budget = [20000]

    def inside(node: tuple[int, int]) -> bool:
        return 1 <= node[0] <= size - 2 and 1 <= node[1] <= size - 2

    def rec(node: tuple[int, int], heading: tuple[int, int] | None, path: list[tuple[int, int]]) -> bool:
        if len(path) == n_edges:
            return True
        budget[0] -= 1
        if budget[0] < 0:
            return False
        if heading is None:
            options = list(first_dirs)
        else:
            # straight ahead is likelier than a turn, as on real drives
            options = [heading, (heading[1], -heading[0]), (-heading[1], heading[0])]
        order = rng.permutation(len(options))
        if heading is not None and rng.random() < 0.5:
            order = np.concatenate([[0], order[order != 0]])
        for k in order:
            step = options[int(k)]
            nxt = (node[0] + step[0], node[1] + step[1])
            if nxt in used or not inside(nxt) or nxt in path:
                continue
            path.append(nxt)
            if rec(nxt, step, path):
                return True
            path.pop()
        return False

    path: list[tuple[int, int]] = []
    return path if rec(start, None, path) else None


def _round_corners(points: np.ndarray, radius: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Dense points (M, 2) and unit tangents (M, 2) of a polyline with its corners replaced by arcs."""
    out_p = []
    out_t = []

    def line(a: np.ndarray, b: np.ndarray) -> None:
        length = float(np.linalg.norm(b - a))
        if length < 1e-9:
            return
        n = max(1, int(np.ceil(length / step)))
        s = np.arange(n) / n
        out_p.append(a + s[:, None] * (b - a))
        out_t.append(np.repeat(((b - a) / length)[None], n, axis=0))

    cursor = points[0].astype(float)
    for k in range(1, len(points) - 1):
        prev_dir = points[k] - points[k - 1]
        next_dir = points[k + 1] - points[k]
        prev_dir = prev_dir / np.linalg.norm(prev_dir)
        next_dir = next_dir / np.linalg.norm(next_dir)
        cross = prev_dir[0] * next_dir[1] - prev_dir[1] * next_dir[0]
        if abs(cross) < 1e-9:
            continue  # straight through the intersection
        t_in = points[k] - radius * prev_dir
        t_out = points[k] + radius * next_dir
        line(cursor, t_in)
        normal = np.array([-prev_dir[1], prev_dir[0]]) * np.sign(cross)
        centre = t_in + radius * normal
        a0 = np.arctan2(*(t_in - centre)[::-1])
        a1 = np.arctan2(*(t_out - centre)[::-1])
        sweep = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
        n = max(2, int(np.ceil(abs(sweep) * radius / step)))
        ang = a0 + sweep * np.arange(n) / n
        out_p.append(centre + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1))
        tang = np.stack([-np.sin(ang), np.cos(ang)], axis=1) * np.sign(sweep)
        out_t.append(tang)
        cursor = t_out
    line(cursor, points[-1].astype(float))
    last_dir = points[-1] - points[-2]
    out_p.append(points[-1][None].astype(float))
    out_t.append((last_dir / np.linalg.norm(last_dir))[None])
    return np.concatenate(out_p), np.concatenate(out_t)


def _poses_along(
    centre_xz: np.ndarray, tangent_xz: np.ndarray, lane_offset: float, s_samples: np.ndarray, terrain: _Terrain
) -> np.ndarray:
    """Camera poses (len(s_samples), 4, 4) driving ``lane_offset`` right of a centreline at arc lengths s."""
    # right of the direction of travel in (x, z) with y down: (t_z, -t_x)
    right = np.stack([tangent_xz[:, 1], -tangent_xz[:, 0]], axis=1)
    lane = centre_xz + lane_offset * right
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lane, axis=0), axis=1))])
    if s_samples[-1] > s[-1] + 1e-6:
        raise ValueError("internal: the planned path is shorter than the drive")
    x = np.interp(s_samples, s, lane[:, 0])
    z = np.interp(s_samples, s, lane[:, 1])
    # tangents interpolated as angles (continuous across the arcs)
    heading = np.unwrap(np.arctan2(tangent_xz[:, 1], tangent_xz[:, 0]))
    h = np.interp(s_samples, s, heading)
    tx, tz = np.cos(h), np.sin(h)
    gx, gz = terrain.gradient(x, z)
    slope = gx * tx + gz * tz  # dy/ds of the ground along the heading
    forward = np.stack([tx, slope, tz], axis=1)
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    down = np.array([0.0, 1.0, 0.0])
    x_axis = np.cross(down, forward)
    x_axis /= np.linalg.norm(x_axis, axis=1, keepdims=True)
    y_axis = np.cross(forward, x_axis)
    poses = np.tile(np.eye(4), (len(s_samples), 1, 1))
    poses[:, :3, 0] = x_axis
    poses[:, :3, 1] = y_axis
    poses[:, :3, 2] = forward
    poses[:, 0, 3] = x
    poses[:, 1, 3] = terrain.y(x, z) - CAMERA_HEIGHT_M
    poses[:, 2, 3] = z
    return poses


def grid_routes(
    n_robots: int, frames_per_robot: int = 300, overlap: float = 0.3, seed: int = 0, road_half_width: float = 4.5
) -> list[Route]:
    """Routes of ``n_robots`` robots on a procedural street grid; each shares ``overlap`` of its path.

    Robots are put in teams of two or three; the robots of a team all drive one common
    straight stretch of street (the team's *corridor*, in the same direction, at different points
    of their drives), and otherwise streets no other robot uses. With constant speed the shared
    fraction of each robot's frames is ``corridor length / drive length = overlap``; the
    measured fraction (:func:`path_overlap_fractions`) is within a few per cent, from the turns
    into and out of the corridor. Up to three robots are one team. More robots are a chain of
    ``n // 2`` teams in which consecutive teams share a *bridging* robot (robots 2, 4, 6, ...):
    it drives its team's corridor, one block of its own, then the next team's corridor (which
    starts there), so every robot is linked to robot 0 through shared streets; a bridging robot
    shares about ``2 * overlap`` of its drive, and needs ``(2 + 1 / blocks) * overlap < 1`` for the
    two corridors and the block between them to fit in its drive (overlap below 1/3 with one-block
    corridors, 0.4 with two; ValueError otherwise). Up to three robots the layout is the one it
    has always been (the training recipes render 3-robot grids). Speeds are 7.5-12.5 m/s (10 Hz),
    turns are arcs of 9 m radius, robots keep right (``road_half_width / 2`` right of the street's
    centre), the ground has gentle hills. The block size is chosen so that the corridor is a
    whole number of blocks. All routes share one world frame (y down), whose origin is robot 0's
    first camera centre; the returned routes carry the grid's streets and ground samples.
    """
    if n_robots < 1:
        raise ValueError(f"need at least one robot, got {n_robots}")
    if frames_per_robot < 2:
        raise ValueError(f"need at least 2 frames per robot, got {frames_per_robot}")
    if not 0.0 <= overlap <= 1.0:
        raise ValueError(f"overlap must be in [0, 1], got {overlap}")
    rng = np.random.default_rng([seed, 0x6752494])
    duration = (frames_per_robot - 1) * FRAME_PERIOD_S
    speed = float(rng.uniform(9.0, 11.0))
    sharing = n_robots > 1 and overlap > 0.0
    if sharing:
        corridor_target = overlap * speed * duration
        n_blocks = max(1, int(round(corridor_target / 60.0)))
        block = corridor_target / n_blocks
        if block > _MAX_BLOCK_M:
            n_blocks += 1
            block = corridor_target / n_blocks
        if block < _MIN_BLOCK_M:
            block = _MIN_BLOCK_M
            speed = block * n_blocks / (overlap * duration)
            if speed > _SPEED_RANGE_MPS[1]:
                raise ValueError(
                    f"overlap {overlap} of {frames_per_robot} frames is a shared stretch shorter than one "
                    f"{_MIN_BLOCK_M:.0f} m block at {_SPEED_RANGE_MPS[1]} m/s; use more frames or a larger overlap"
                )
        corridor_len = n_blocks * block
        length = corridor_len / overlap
    else:
        block = float(rng.uniform(45.0, 75.0))
        n_blocks = 0
        length = speed * duration
    groups = _team_sizes(n_robots) if sharing and overlap < 1.0 else [n_robots]
    if len(groups) > 1 and length - (2 * n_blocks + 1) * block <= 0.0:
        raise ValueError(
            f"{n_robots} robots drive in chained teams: a bridging robot drives two corridors of "
            f"{n_blocks * block:.1f} m and the {block:.1f} m block between them, which leaves nothing of its "
            f"{length:.1f} m drive to reach and leave them (overlap {overlap}); use a smaller overlap or at most "
            f"{_GROUP_MAX} robots"
        )
    edges_per_robot = int(np.ceil(length / (block - 4.0))) + 2
    size = int(np.ceil(np.sqrt(4.0 * n_robots * edges_per_robot + 16))) + 6
    radius = min(_TURN_RADIUS_M, block / 3.0)

    for attempt in range(50):
        plans = _plan_paths(rng, groups, size, n_blocks, block, length, overlap if sharing else 0.0, edges_per_robot)
        if plans is not None:
            break
    else:
        raise ValueError(f"could not lay out {n_robots} robot paths on a {size}x{size} street grid")

    amplitude = rng.uniform(1.0, 2.5, size=2)
    wavelength = rng.uniform(250.0, 600.0, size=(2, 2))
    phase = rng.uniform(0, 2 * np.pi, size=(2, 2))
    terrain = _Terrain(amplitude, wavelength, phase, 0.0)

    # turn the grid by a multiple of 90 degrees so that robot 0's first *planned* street runs along +z
    # (its drive may start on another street: docs/sim.md)
    nodes0, p0, _ = plans[0]
    step0 = np.subtract(nodes0[1], nodes0[0])
    quarter = {(0, 1): 0, (1, 0): 1, (0, -1): 2, (-1, 0): 3}[(int(step0[0]), int(step0[1]))]
    plans = [([_rot90(node, quarter) for node in nodes], p_index, pre) for nodes, p_index, pre in plans]
    corners = np.array([_rot90(c, quarter) for c in ((0, 0), (size - 1, size - 1))])
    node_lo, node_hi = corners.min(axis=0), corners.max(axis=0)

    # drives: arc lengths sampled at constant speed; the start offset along the planned path
    lane_offset = road_half_width / 2
    drives = []
    for nodes, p_index, pre in plans:
        pts = np.array(nodes, dtype=float) * block
        centre, tangent = _round_corners(pts, radius, 0.25)
        lane = centre + lane_offset * np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
        s_lane = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lane, axis=0), axis=1))])
        s_p = s_lane[int(np.argmin(np.linalg.norm(centre - pts[p_index], axis=1)))]
        s = s_p - pre + length * np.arange(frames_per_robot) / (frames_per_robot - 1)
        if s[0] < -1e-6 or s[-1] > s_lane[-1] + 1e-6:
            raise ValueError("internal: a planned grid path is shorter than its drive")
        drives.append((centre, tangent, np.clip(s, 0.0, s_lane[-1])))
    # world origin: robot 0's first camera centre, with its ground at y = CAMERA_HEIGHT_M
    probe = _poses_along(*drives[0][:2], lane_offset, drives[0][2][:1], terrain)[0]
    origin_xz = probe[[0, 2], 3]
    shifted = _Terrain(
        amplitude,
        wavelength,
        phase + np.stack([2 * np.pi * origin_xz[0] / wavelength[:, 0], 2 * np.pi * origin_xz[1] / wavelength[:, 1]], 1),
        0.0,
    )
    shifted = replace(shifted, offset=CAMERA_HEIGHT_M - float(shifted.y(np.array(0.0), np.array(0.0))))

    lo = (node_lo - 1) * block - origin_xz
    hi = (node_hi + 1) * block - origin_xz
    streets = []
    for i in range(int(node_lo[0]), int(node_hi[0]) + 1):
        streets.append(np.array([[i * block - origin_xz[0], lo[1]], [i * block - origin_xz[0], hi[1]]]))
    for j in range(int(node_lo[1]), int(node_hi[1]) + 1):
        streets.append(np.array([[lo[0], j * block - origin_xz[1]], [hi[0], j * block - origin_xz[1]]]))

    routes = []
    for k, (centre, tangent, s) in enumerate(drives):
        poses = _poses_along(centre - origin_xz, tangent, lane_offset, s, shifted)
        routes.append(
            Route(
                name=f"robot_{k}",
                world_from_cam=poses,
                frame_indices=np.arange(frames_per_robot, dtype=np.int64),
                source="grid",
                streets=tuple(streets),
                ground_y_fn=shifted.y,
                road_half_width=road_half_width,
            )
        )
    return routes


def loop_route(
    frames: int, block_m: tuple[float, float] = (40.0, 30.0), speed_mps: float = 8.0, road_half_width: float = 4.5,
    name: str = "loop",
) -> Route:
    """A drive round one city block, lap after lap: a route that comes back to itself.

    The block is a rectangle of streets ``block_m`` = (x width, z depth) metres between centrelines,
    its corners driven as arcs of 9 m radius (at most a third of the shorter side), keeping right
    (``road_half_width / 2`` right of the centreline, so turning right round the block). The drive
    starts half-way along the block's west side heading +z and goes on at ``speed_mps`` (10 Hz)
    for ``frames`` frames: after one lap (about ``2 (w + d) / speed`` seconds less the corners)
    it drives the same streets again, the same way. The four streets run on one block further
    each way (crossings, as in a city); the ground is flat, 1.65 m below the camera.
    """
    if frames < 2:
        raise ValueError(f"need at least 2 frames, got {frames}")
    width, depth = (float(v) for v in block_m)
    if min(width, depth) < 2 * road_half_width + 4.0:
        raise ValueError(f"a block of {width:g} x {depth:g} m is too small for roads {2 * road_half_width:g} m wide")
    if not 1.0 <= speed_mps <= 30.0:
        raise ValueError(f"speed must be 1..30 m/s, got {speed_mps}")
    length = speed_mps * FRAME_PERIOD_S * (frames - 1)
    lap = 2.0 * (width + depth)
    corners = np.array([[0.0, depth], [width, depth], [width, 0.0], [0.0, 0.0]])
    laps = int(np.ceil(length / (lap - 8.0 * road_half_width))) + 2
    points = np.concatenate([[[0.0, depth / 2]], np.tile(corners, (laps, 1)), [[0.0, depth]]])
    centre, tangent = _round_corners(points, min(_TURN_RADIUS_M, min(width, depth) / 3.0), 0.25)
    flat = _Terrain(np.zeros(2), np.ones((2, 2)), np.zeros((2, 2)), CAMERA_HEIGHT_M)
    s = np.linspace(0.0, length, frames)
    poses = _poses_along(centre, tangent, road_half_width / 2, s, flat)
    streets = tuple(
        [np.array([[x, -depth], [x, 2.0 * depth]]) for x in (0.0, width)]
        + [np.array([[-width, z], [2.0 * width, z]]) for z in (0.0, depth)]
    )
    return Route(name=name, world_from_cam=poses, frame_indices=np.arange(frames, dtype=np.int64), source="loop",
                 streets=streets, ground_y_fn=flat.y, road_half_width=road_half_width)


def _rot90(node: tuple[int, int], quarters: int) -> tuple[int, int]:
    """Grid node (i, j) turned by ``quarters`` quarter turns, each (i, j) -> (-j, i) (+x to +z)."""
    i, j = node
    for _ in range(quarters):
        i, j = -j, i
    return (i, j)


#: A bridging robot's tuple while its next team is planned: its robot number, its walk into its first
#: corridor, the metres it starts before that corridor, that corridor, the next corridor (reserved,
#: with its doors), and the robot's metres not on the two corridors or the block between them.
_Bridge = tuple[int, list[tuple[int, int]], float, list[tuple[int, int]], list[tuple[int, int]], float]
_TEAM_TRIES = 30  # tries of a later team's layout before the whole layout is started again


def _plan_paths(
    rng: np.random.Generator, groups: list[int], size: int, n_blocks: int, block: float, length: float,
    overlap: float, edges_per_robot: int,
) -> list[tuple[list[tuple[int, int]], int, float]] | None:
    """Per robot: grid nodes of its path, the index of its (first) corridor's first node in it, and how
    many metres before that node the drive starts (negative: after it). None when the layout failed.

    ``groups``: robots per corridor (:func:`_team_sizes`). With several corridors the last robot of
    each team but the last is a *bridging* robot: after its team's corridor it drives one block
    (a street of its own) and then the next team's corridor, which starts there; it counts as a
    member of both teams (an exit of the first corridor, an entry of the second). Robots are
    numbered team by team, a bridging robot in the team it comes from. A later team that does not
    fit is tried again (:data:`_TEAM_TRIES` times) on what the earlier teams left free.
    """
    used: set[tuple[int, int]] = set()
    plans: list = []
    if overlap <= 0.0:
        for group in groups:
            for _ in range(group):
                start = (int(rng.integers(2, size - 2)), int(rng.integers(2, size - 2)))
                if start in used:
                    return None
                walk = _walk(rng, start, list(_DIRS), edges_per_robot, used, size)
                if walk is None:
                    return None
                nodes = [start] + walk
                used.update(nodes)
                plans.append((nodes, 0, -0.5 * block))
        return plans
    bridge: _Bridge | None = None
    for k, group in enumerate(groups):
        leaves = k + 1 < len(groups)
        for _ in range(1 if bridge is None else _TEAM_TRIES):
            team_used, team_plans = set(used), list(plans)
            out = _plan_team(rng, group, bridge, leaves, team_used, team_plans, size, n_blocks, block, length, overlap,
                             reach=len(groups) * (n_blocks + 1))
            if out is not False:
                break
        else:
            return None
        used, plans, bridge = team_used, team_plans, out
    return plans


def _plan_team(
    rng: np.random.Generator, group: int, bridge: _Bridge | None, leaves: bool, used: set[tuple[int, int]],
    plans: list, size: int, n_blocks: int, block: float, length: float, overlap: float, reach: int = 0,
) -> _Bridge | None | Literal[False]:
    """Lay out one team's corridor and its robots' paths (see :func:`_plan_paths`), adding to ``used``
    and ``plans``. ``bridge``: the robot that arrives from the previous corridor; ``leaves``: the
    team's last new robot drives on into a next corridor. Returns that robot's :data:`_Bridge`
    (None when the team is the last), or False when the team does not fit. ``reach``: grid nodes of
    all the chain's corridors (a first team's room to keep ahead).

    In a chain of teams the nodes next to a corridor's ends (its *doors*: the first nodes of the
    walks in and out) are reserved with the corridor, so that no other walk takes a member's entry
    or exit; each walk frees its own door as it starts.
    """

    def inside(node: tuple[int, int]) -> bool:
        return 1 <= node[0] <= size - 2 and 1 <= node[1] <= size - 2

    def doors_of(line: list[tuple[int, int]], besides: tuple[tuple[int, int], ...] = ()) -> list[tuple[int, int]]:
        """Neighbours of a corridor's two ends, less the corridor and ``besides``."""
        near = [(end[0] + d[0], end[1] + d[1]) for end in (line[0], line[-1]) for d in _DIRS]
        return [node for node in near if node not in line and node not in besides]

    chained = leaves or bridge is not None
    if bridge is None:
        direction = _DIRS[int(rng.integers(4))]
        if chained:
            # the chain starts where all its corridors in one straight line ahead would be about
            # centred on the grid, away from its sides: with one-block corridors that line is the
            # only layout whose doors do not meet (see below)
            centred = (size - 1 - reach) // 2 + 1 if sum(direction) > 0 else (size - 1 + reach) // 2 - 1
            along = centred + int(rng.integers(-(size // 8), size // 8 + 1))
            across = int(rng.integers(size // 4, size - size // 4))
            p = (along, across) if direction[0] != 0 else (across, along)
        else:
            p = (int(rng.integers(2, size - 2)), int(rng.integers(2, size - 2)))
        corridor = [(p[0] + i * direction[0], p[1] + i * direction[1]) for i in range(n_blocks + 1)]
        if any(node in used or not inside(node) for node in corridor):
            return False
        used.update(corridor)
        if chained:
            doors = doors_of(corridor)
            if any(node in used or not inside(node) for node in doors):
                return False
            used.update(doors)
    else:
        corridor = bridge[4]  # reserved by the previous team, with its doors
        direction = (corridor[1][0] - corridor[0][0], corridor[1][1] - corridor[0][1])
    if overlap >= 1.0:
        for _ in range(group):
            plans.append((corridor, 0, 0.0))
        return None

    def walk(end: tuple[int, int], step: tuple[int, int], n_edges: int) -> list[tuple[int, int]] | None:
        if chained:
            used.discard((end[0] + step[0], end[1] + step[1]))  # the walk's own door
        return _walk(rng, end, [step], n_edges, used, size)

    back = (-direction[0], -direction[1])
    # directions from P to the robot's previous node (the bridging robot comes from the previous corridor)
    arrival = None if bridge is None else (bridge[3][-1][0] - corridor[0][0], bridge[3][-1][1] - corridor[0][1])
    entries = [d for d in _DIRS if d != direction and d != arrival]
    exits = [d for d in _DIRS if d != back]
    order_in = rng.permutation(len(entries))
    onward: list[tuple[int, int]] = []
    if not leaves:
        order_out = rng.permutation(len(exits))
        exit_order = [exits[int(i)] for i in order_out]  # the members' exits, in order
    else:
        # the last member's exit is one block to the next corridor's first node (a door of this
        # corridor), from where the next corridor goes on in any direction but back (no U-turn);
        # one of the layouts whose nodes and doors are free is drawn, and reserved before any walk
        layouts = []
        for step in exits:
            first = (corridor[-1][0] + step[0], corridor[-1][1] + step[1])
            for turn in (d for d in _DIRS if d != (-step[0], -step[1])):
                line = [(first[0] + i * turn[0], first[1] + i * turn[1]) for i in range(n_blocks + 1)]
                line_doors = doors_of(line, besides=(corridor[-1],))
                if not any(node in used or not inside(node) for node in line[1:] + line_doors):
                    layouts.append((step, line, line_doors))
        if not layouts:
            return False
        step, onward, onward_doors = layouts[int(rng.integers(len(layouts)))]
        used.update(onward + onward_doors)
        others = [d for d in exits if d != step]
        exit_order = [others[int(i)] for i in rng.permutation(len(others))]
        exit_order.insert(group - 1, step)
    slot = 0  # this corridor's exits, one per member in order
    if bridge is not None:
        robot, walk_in, pre, previous, _, own = bridge
        # the lane is up to 7.4 m a right turn shorter than the grid path: two turns between the corridors
        n_post = int(np.ceil((own - pre + 16.0) / (block - 4.0))) + 1
        walk_out = walk(corridor[-1], exit_order[slot], n_post)
        if walk_out is None:
            return False
        used.update(walk_out)
        slot += 1
        plans[robot] = (walk_in[::-1] + previous + corridor + walk_out, len(walk_in), pre)
    new_robots = group if bridge is None else group - 1
    for g in range(new_robots):
        onward_bound = leaves and g == new_robots - 1
        # metres of the drive off the corridors (and off the block between two corridors)
        own = length - (2 * n_blocks + 1) * block if onward_bound else length - n_blocks * block
        pre = own * float(rng.uniform(0.25, 0.75))
        post = own - pre
        # each rounded corner is (2 - pi / 2) * 9 m < 4 m shorter than its two straight legs
        n_pre = int(np.ceil(pre / (block - 4.0))) + 1
        n_post = int(np.ceil(post / (block - 4.0))) + 1
        walk_in = walk(corridor[0], entries[int(order_in[g])], n_pre)
        if walk_in is None:
            return False
        used.update(walk_in)
        if onward_bound:
            plans.append(None)  # completed by the next team
            return (len(plans) - 1, walk_in, pre, corridor, onward, own)
        walk_out = walk(corridor[-1], exit_order[slot], n_post)
        if walk_out is None:
            return False
        used.update(walk_out)
        slot += 1
        plans.append((walk_in[::-1] + corridor + walk_out, len(walk_in), pre))
    return None
