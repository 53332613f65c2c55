"""Shared pieces of the node, fault and netem tests (no tests here): a small two-robot scene,
deterministic pose-net files, running ``dslam server`` / ``dslam agent`` as processes, and
comparing two server output folders."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SCENE_FRAMES = 60
CODE_PERIOD = 5  # fixed NetVLAD period N: the code frames do not depend on timings
#: The process tests send every scheduled code (no distance gate): with the random-weight nets the
#: robots' odometry is arbitrary, and what these tests check is that nothing sent is lost across
#: kills, restarts and cuts (odometry batches, paced acks, outbox), against a fixed set of frames.
#: The gate itself is tested in tests/test_comm_policy.py and, end to end, in tests/test_node.py.
CODE_GATE_OFF = ("--code-distance", "0", "--code-rotation", "0")


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("NUMBA_NUM_THREADS", "1")
    return env


def dslam_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "dslam", *args]


def make_pose_nets(folder: Path) -> tuple[Path, Path]:
    """Two pose-net files with random weights (seeded): ``server_pose.pt`` answers near the identity
    (so the server's forward-backward check passes and loops are verified), ``drive_pose.pt``
    adds a steady forward motion and turn (0.6 m and 0.02 rad per frame) so the robots'
    odometry spans tens of metres and a map difference means something."""
    import torch

    from dslam.models import PoseNet, PoseNetConfig

    folder.mkdir(parents=True, exist_ok=True)
    server, drive = folder / "server_pose.pt", folder / "drive_pose.pt"
    if server.is_file() and drive.is_file():
        return server, drive
    config = PoseNetConfig()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = PoseNet(config)
    torch.save({"pose_net": net.state_dict(), "pose_config": asdict(config)}, server)
    with torch.no_grad():
        net.head[-1].bias.copy_(torch.tensor([0.0, 0.0, 0.6, 0.0, 0.02, 0.0]))
    torch.save({"pose_net": net.state_dict(), "pose_config": asdict(config)}, drive)
    return server, drive


def make_scene(folder: Path) -> Path:
    """A two-robot street-grid scene (``robot_0``, ``robot_1``, 60 frames each at 608x160, paths
    that meet), rendered once and kept in ``folder`` (a complete scene has ``robots.json``)."""
    if (folder / "robots.json").is_file():
        return folder
    subprocess.run(dslam_command("sim", "--route", "grid", "--robots", "2", "--frames-per-robot", str(SCENE_FRAMES),
                                 "--overlap", "0.5", "--out", str(folder), "--seed", "3", "--size", "608x160",
                                 "--no-progress", "--threads", "1"),
                   check=True, env=_env(), cwd=REPO, capture_output=True, timeout=300)
    return folder


@pytest.fixture(scope="session")
def node_assets(tmp_path_factory) -> dict[str, Path]:
    """Scene and pose nets, made once per test session (a cache across sessions could go stale)."""
    cache = tmp_path_factory.mktemp("dslam-node-assets")
    scene = make_scene(cache / "scene")
    server_pose, drive_pose = make_pose_nets(cache / "models")
    return {"scene": scene, "server_pose": server_pose, "drive_pose": drive_pose}


def server_args(port: int, out: Path, assets: dict[str, Path], *extra: str) -> list[str]:
    # --no-depth: the server's pose net here has random weights (its answers come from the scene's
    # synthetic drive, make_pose_nets), so refining them by direct alignment on the rendered
    # images is meaningless (it lands in local minima: a 1.6 m forward-backward gap); these tests
    # are about faults and the link, the refinement is tested in test_server_cameras.py
    return dslam_command("server", "--listen", f"tcp/127.0.0.1:{port}", "--out", str(out), "--expect-robots", "2",
                         "--pose-model", str(assets["server_pose"]), "--anchor", "r0", "--timeout", "240",
                         "--no-depth", *extra)


def agent_args(robot: str, port: int, out: Path, assets: dict[str, Path], *extra: str) -> list[str]:
    index = robot[1:]
    return dslam_command("agent", "--robot", robot, "--sequence", str(assets["scene"] / f"robot_{index}"),
                         "--connect", f"tcp/127.0.0.1:{port}", "--out", str(out), "--backend", "torch",
                         "--precision", "fp32", "--offline", "--pose-model", str(assets["drive_pose"]),
                         "--allow-random-weights", "--n", str(CODE_PERIOD), "--resend-after", "1.0",
                         "--release-timeout", "180", *CODE_GATE_OFF,
                         # random-weight place codes all lie within cosine 0.9999 of each other: int8
                         # rounding reorders their neighbours (trained codes keep theirs, docs/comm.md)
                         "--code", "float16", *extra)


def start(args: list[str], log: Path) -> subprocess.Popen:
    log.parent.mkdir(parents=True, exist_ok=True)
    handle = open(log, "w")
    return subprocess.Popen(args, stdout=handle, stderr=subprocess.STDOUT, env=_env(), cwd=REPO)


def wait_all(processes: list[subprocess.Popen], timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    codes = []
    for process in processes:
        try:
            codes.append(process.wait(timeout=max(1.0, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            process.kill()
            codes.append(process.wait())
    return codes


def stop_all(processes: list[subprocess.Popen]) -> None:
    for process in processes:
        if process.poll() is None:
            process.kill()
            process.wait()


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def merged_trajectories(out: Path) -> dict[str, np.ndarray]:
    from dslam.data.trajectory import read_kitti_poses

    return {robot: read_kitti_poses(out / f"robot_{robot}_merged.txt").poses for robot in ("r0", "r1")
            if (out / f"robot_{robot}_merged.txt").is_file()}


def map_difference_m(out_a: Path, out_b: Path) -> dict[str, float]:
    """Largest position difference (m) per robot between two runs' merged trajectories (both in
    robot r0's frame), and the extent of the map (m) for scale."""
    a, b = merged_trajectories(out_a), merged_trajectories(out_b)
    if set(a) != set(b):
        raise AssertionError(f"joined robots differ: {sorted(a)} vs {sorted(b)}")
    out = {robot: float(np.abs(a[robot][:, :3, 3] - b[robot][:, :3, 3]).max()) for robot in a}
    positions = np.concatenate([a[robot][:, :3, 3] for robot in a])
    out["extent_m"] = float(np.ptp(positions, axis=0).max())
    return out


def store_contents(out: Path) -> dict:
    """Frames with odometry and with codes per robot, as the server's store holds them."""
    from dslam.server.store import ServerStore

    with ServerStore(out / "server.sqlite") as store:
        return {robot: {"odometry": store.odometry_frames(robot).tolist(), "codes": store.code_frames(robot).tolist()}
                for robot in ("r0", "r1")}
