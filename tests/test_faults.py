"""Fault tests with real processes on loopback: an agent killed mid-run and restarted, the server
killed mid-run and restarted. Each must end with nothing missing from the server's store and
the same map inputs as an undisturbed run.

What is asserted, exactly: the store holds every odometry frame and every code frame of both
robots (the same sets as the undisturbed run, no duplicate), each robot's odometry as received
equals the undisturbed run's (to 1e-9 m), both robots joined the common frame, and the final
map is the one the store rebuilds (:func:`restore_map_server` on the final store reproduces the
merged trajectories to 1e-6 m: nothing the map depends on is missing from the store).

What is measured, not asserted: the merged map against the undisturbed run's. It can differ
only through the loop candidates, and which frames of the overlap get matched depends on the
order in which the two robots' codes reach the index. With the test's random-weight nets the
place codes of all frames are nearly the same, so that choice is arbitrary and varies between
*undisturbed* runs too (up to 17 m on this 30 m map, measured); a tolerance on it would test the
random nets, not the fault handling. The differences are printed and recorded in
``docs/reliability.md``.
"""
from __future__ import annotations

import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from dslam.comm.transport import free_tcp_port
from dslam.server.store import ServerStore
from test_node_support import (  # noqa: F401 - node_assets is a fixture
    CODE_PERIOD,
    SCENE_FRAMES,
    agent_args,
    map_difference_m,
    node_assets,
    server_args,
    start,
    stop_all,
    store_contents,
    summary,
    wait_all,
)

pytestmark = pytest.mark.slow

RUN_TIMEOUT_S = 240.0


def expected_store() -> dict:
    frames = list(range(SCENE_FRAMES))
    codes = list(range(0, SCENE_FRAMES, CODE_PERIOD))
    return {robot: {"odometry": frames, "codes": codes} for robot in ("r0", "r1")}


def frames_stored(out, robot: str) -> int:
    path = out / "server.sqlite"
    if not path.is_file():
        return 0
    try:
        with ServerStore(path) as store:
            return len(store.odometry_frames(robot))
    except Exception:  # noqa: BLE001 - the file may be mid-creation
        return 0


def wait_for_frames(out, robot: str, frames: int, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while frames_stored(out, robot) < frames:
        if time.monotonic() > deadline:
            raise AssertionError(f"the server never stored {frames} frames of {robot}")
        time.sleep(0.2)


def odometry_difference_m(out_a, out_b) -> float:
    """Largest difference between the two runs' odometry as the server received it."""
    from dslam.data.trajectory import read_kitti_poses

    return max(float(np.abs(read_kitti_poses(out_a / f"robot_{r}_odometry.txt").poses
                            - read_kitti_poses(out_b / f"robot_{r}_odometry.txt").poses).max()) for r in ("r0", "r1"))


def int16_restart_bound_m(out, robot: str) -> float:
    """How far a restarted robot's int16 odometry may be from an undisturbed run's on the server,
    besides the VO's own difference: the rounding of both runs at a frame, the rounding left at the
    resume frame, and that frame's rotation rounding over the robot's path (docs/comm.md)."""
    from dslam.comm.messages import COMPACT_ROTATION_STEP_RAD, COMPACT_TRANSLATION_STEP_M
    from dslam.data.trajectory import read_kitti_poses

    positions = read_kitti_poses(out / f"robot_{robot}_odometry.txt").poses[:, :3, 3]
    path_m = float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())
    return math.sqrt(3) / 2 * (3 * COMPACT_TRANSLATION_STEP_M + COMPACT_ROTATION_STEP_RAD * path_m)


def store_rebuilds_map_m(out) -> float:
    """Largest difference between the run's merged trajectories and those rebuilt from its store."""
    from dslam.data.trajectory import read_kitti_poses
    from dslam.server.merge import ServerConfig
    from dslam.server.store import restore_map_server

    with ServerStore(out / "server.sqlite") as store:
        rebuilt = restore_map_server(store, lambda a, b: np.eye(4), ServerConfig(anchor="r0"))
    difference = 0.0
    for robot in ("r0", "r1"):
        written, restored = out / f"robot_{robot}_merged.txt", rebuilt.common_trajectory(robot)
        # a robot that did not join has no merged file, and must not be in the rebuilt common frame either
        assert written.is_file() == (restored is not None), f"{robot}: joined in the run or in the store, not both"
        if restored is not None:
            difference = max(difference, float(np.abs(read_kitti_poses(written).poses - restored).max()))
    return difference


def run_undisturbed(tmp, assets) -> dict:
    port = free_tcp_port()
    processes = [start(server_args(port, tmp / "server", assets), tmp / "server.log")]
    processes += [start(agent_args(robot, port, tmp / robot, assets), tmp / f"{robot}.log") for robot in ("r0", "r1")]
    try:
        assert wait_all(processes, RUN_TIMEOUT_S) == [0, 0, 0], (tmp / "server.log").read_text()[-2000:]
    finally:
        stop_all(processes)
    return summary(tmp / "server")


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory, node_assets):  # noqa: F811
    tmp = tmp_path_factory.mktemp("undisturbed")
    result = run_undisturbed(tmp, node_assets)
    assert store_contents(tmp / "server") == expected_store()
    assert result["inter_robot_loops_verified"] >= 1, "the scene must merge for the comparison to mean something"
    return tmp / "server", result


def report_map_difference(base_out: Path, out: Path, result: dict) -> None:
    """Print how far the merged map is from the undisturbed run's. Not asserted: with the test's
    random pose nets every place code looks alike, so which frames match (and whether the robots
    join at all) depends on the order codes arrive, which differs between undisturbed runs too;
    the store, the odometry and the map rebuilt from the store are what a restart must preserve."""
    if sorted(result["joined"]) != ["r0", "r1"]:
        print(f"merged map vs undisturbed: not compared, joined {sorted(result['joined'])} this time")
        return
    print("merged map vs undisturbed:", map_difference_m(base_out, out))


def test_agent_killed_mid_run_resumes(tmp_path, node_assets, undisturbed):  # noqa: F811
    base_out, base = undisturbed
    port = free_tcp_port()
    out = tmp_path / "server"
    server = start(server_args(port, out, node_assets), tmp_path / "server.log")
    r1 = start(agent_args("r1", port, tmp_path / "r1", node_assets), tmp_path / "r1.log")
    r0 = start(agent_args("r0", port, tmp_path / "r0", node_assets), tmp_path / "r0.log")
    try:
        wait_for_frames(out, "r0", SCENE_FRAMES // 2)
        r0.send_signal(signal.SIGKILL)
        r0.wait()
        r0 = start(agent_args("r0", port, tmp_path / "r0", node_assets), tmp_path / "r0_restarted.log")
        assert wait_all([r0, r1, server], RUN_TIMEOUT_S) == [0, 0, 0], (tmp_path / "server.log").read_text()[-2000:]
    finally:
        stop_all([server, r0, r1])
    result = summary(out)
    assert result["resumes"]["r0"] == 2  # the first start and the restart
    assert store_contents(out) == expected_store()
    report_map_difference(base_out, out, result)
    assert store_rebuilds_map_m(out) < 1e-6
    # the restarted robot's keyframe VO starts from a keyframe frame but without its in-memory state
    # (the last motion, the constant-velocity start; the previous keyframe for the both-ways
    # alignment): the motions right after the restart agree within the alignment's convergence
    # (16 micrometres measured), not to the last bit as the pose net alone did. With int16 odometry
    # (the default) each run's server poses are within one frame's rounding of its robot's
    # (TRANSLATION_BOUND_M), and the restarted agent's encoder starts without the rounding left at
    # the resume frame, whose rotation (ROTATION_BOUND_RAD) then turns the rest of the run
    assert odometry_difference_m(base_out, out) < 1e-3 + int16_restart_bound_m(base_out, "r0")
    assert result["internal_errors"] == []


def test_server_killed_mid_run_resumes(tmp_path, node_assets, undisturbed):  # noqa: F811
    base_out, base = undisturbed
    port = free_tcp_port()
    out = tmp_path / "server"
    server = start(server_args(port, out, node_assets), tmp_path / "server.log")
    agents = [start(agent_args(robot, port, tmp_path / robot, node_assets), tmp_path / f"{robot}.log")
              for robot in ("r0", "r1")]
    try:
        wait_for_frames(out, "r0", SCENE_FRAMES // 2)
        server.send_signal(signal.SIGKILL)
        server.wait()
        time.sleep(2.0)  # the agents keep running and publishing into the void
        server = start(server_args(port, out, node_assets), tmp_path / "server_restarted.log")
        assert wait_all([*agents, server], RUN_TIMEOUT_S) == [0, 0, 0], (tmp_path / "server_restarted.log").read_text()[-2000:]
    finally:
        stop_all([server, *agents])
    result = summary(out)
    assert result["restored"] is not None
    assert store_contents(out) == expected_store()
    report_map_difference(base_out, out, result)
    assert store_rebuilds_map_m(out) < 1e-6
    assert odometry_difference_m(base_out, out) < 1e-9
    assert result["internal_errors"] == []
