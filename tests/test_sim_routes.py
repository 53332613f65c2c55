"""Street-grid routes: up to three robots unchanged, more robots in teams chained by bridging robots."""
from __future__ import annotations

import hashlib

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dslam.sim import grid_routes, path_overlap_fractions
from dslam.sim.routes import _team_sizes


def _digest(routes) -> str:
    """Poses, streets and ground heights under the poses of all routes (rounded to 1e-9, -0.0 as 0.0)."""
    m = hashlib.sha256()
    for route in routes:
        m.update(route.name.encode())
        m.update((np.round(route.world_from_cam, 9) + 0.0).tobytes())
        for street in route.streets:
            m.update((np.round(street, 9) + 0.0).tobytes())
        ground = route.ground_y_fn(route.positions_xyz[:, 0], route.positions_xyz[:, 2])
        m.update((np.round(ground, 9) + 0.0).tobytes())
    return m.hexdigest()[:16]


# Computed with the grid_routes of main before teams were chained (commit 1ec994a); the training
# recipes render the 3-robot grids 1101 and 1102 and the 1-robot grid 1201, the demos 2 robots, seed 7.
PINNED = {
    (3, 600, 0.3, 1101): "5be524633a0e839e",
    (3, 600, 0.3, 1102): "81761ea37f503114",
    (1, 300, 0.3, 1201): "4df503e195b8afff",
    (2, 120, 0.3, 7): "afbd05d9f3115dd2",
    (2, 600, 0.3, 7): "a60930809bf0126b",
    (3, 200, 0.0, 2): "54db9311edb6cc6d",
    (3, 120, 1.0, 5): "27fc35dce37a0103",
}


@pytest.mark.parametrize("args", list(PINNED))
def test_up_to_three_robots_drive_the_routes_they_always_drove(args):
    robots, frames, overlap, seed = args
    assert _digest(grid_routes(robots, frames, overlap=overlap, seed=seed)) == PINNED[args]


def test_team_sizes_chain_every_robot_in_teams_of_two_or_three():
    assert [_team_sizes(n) for n in (1, 2, 3)] == [[1], [2], [3]]
    for n in range(4, 13):
        sizes = _team_sizes(n)
        assert sum(sizes) - (len(sizes) - 1) == n  # one bridging robot between consecutive teams
        assert set(sizes) <= {2, 3} and len(sizes) == n // 2
    assert _team_sizes(8) == [3, 3, 3, 2]


def _headings(route) -> np.ndarray:
    return np.arctan2(route.world_from_cam[:, 2, 2], route.world_from_cam[:, 0, 2])


def _shared(a, b, radius_m: float = 4.0, max_deg: float = 30.0) -> tuple[float, float]:
    """Fractions of ``a``'s frames within ``radius_m`` of one of ``b``'s, heading the same way / the other way."""
    dist, nearest = cKDTree(b.positions_xyz[:, [0, 2]]).query(a.positions_xyz[:, [0, 2]])
    turn = np.degrees(np.abs((_headings(a) - _headings(b)[nearest] + np.pi) % (2 * np.pi) - np.pi))
    near = dist <= radius_m
    return float(np.mean(near & (turn < max_deg))), float(np.mean(near & (turn > 180.0 - max_deg)))


def _reached_from_robot_0(adjacent: np.ndarray) -> set[int]:
    reached, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for j in np.flatnonzero(adjacent[i] | adjacent[:, i]):
            if int(j) not in reached:
                reached.add(int(j))
                todo.append(int(j))
    return reached


CHAINS = [(n, 120, seed) for n in range(4, 9) for seed in (0, 3, 7, 11)] + [(8, 600, 7), (6, 300, 2), (5, 600, 1)]


@pytest.mark.parametrize("robots,frames,seed", CHAINS)
def test_more_than_three_robots_are_teams_chained_through_shared_streets(robots, frames, seed):
    overlap = 0.3
    routes = grid_routes(robots, frames, overlap=overlap, seed=seed)
    assert [len(route) for route in routes] == [frames] * robots
    same = np.zeros((robots, robots))
    for i in range(robots):
        for j in range(robots):
            if i != j:
                same[i, j], opposite = _shared(routes[i], routes[j])
                assert opposite == 0.0  # no robot drives another's street the other way
    # who shares a corridor with whom: teams {0, 1, 2}, {2, 3, 4}, {4, 5, 6}, ... (robots 2, 4, ... bridge)
    teams = [set(range(2 * t, min(2 * t + 3, robots))) for t in range(robots // 2)]
    for i in range(robots):
        for j in range(robots):
            if i != j:
                together = any(i in team and j in team for team in teams)
                if together:
                    # the corridor less the turns in and out where two robots' lanes part
                    # (one-block corridors of 36 m: 0.21 of a 120-frame drive)
                    assert same[i, j] >= 0.5 * overlap, (i, j, same[i, j])
                else:
                    assert same[i, j] == 0.0, (i, j, same[i, j])  # streets of its own otherwise
    assert _reached_from_robot_0(same > 0.1) == set(range(robots))
    fractions = path_overlap_fractions(routes)
    print(f"{robots} robots, {frames} frames, seed {seed}: shared fractions {np.round(fractions, 3).tolist()}")
    bridges = set(range(2, robots - 1, 2))
    for k, fraction in enumerate(fractions):
        assert abs(fraction - (2 * overlap if k in bridges else overlap)) < 0.06, (k, fraction)
    for route in routes:
        speed = np.linalg.norm(np.diff(route.positions_xyz, axis=0), axis=1) / 0.1
        assert 7.5 <= speed.mean() <= 12.5 and speed.max() < 14.0
        yaw_rate = np.abs(np.diff(np.unwrap(_headings(route))))
        assert np.degrees(yaw_rate.max()) < 12.0  # smooth turns: no U-turn, no jump of heading
    np.testing.assert_allclose(routes[0].world_from_cam[0, :3, 3], 0.0, atol=1e-9)  # robot 0 is the world's origin


def test_a_bridging_robot_needs_room_for_two_corridors():
    # 300 frames at 0.4: two-block corridors, so 2 corridors + the block between = the whole drive
    with pytest.raises(ValueError, match="bridging robot"):
        grid_routes(4, 300, overlap=0.4, seed=0)
    assert len(grid_routes(3, 300, overlap=0.4, seed=0)) == 3  # one team needs no bridge
    assert len(grid_routes(4, 300, overlap=0.35, seed=0)) == 4
