"""Robots and a base station on separate hosts: each in its own network namespace, linked through
two Zenoh routers (``dslam router``, Zenoh's own router mode) in a core namespace, over shaped
veth links; one robot's link cut for a few seconds mid-run.

Topology (10.77.<i>.0/24 per link, the core end .1, the other end .2)::

    base (dslam server, peer) ──link 0── router A ──loopback── router B ──link 2── r1 (client)
                          r0 (client) ──link 1──┘                   └──link 3── r2 (client)

Robot r0 reaches the server through router A only; r1 and r2 through B, then A (the routers'
own routing). Each robot link is shaped like the reliability tests' constrained link
(``tc netem`` 1 Mbit/s, 100 ms, 5 % loss, or a 1 Mbit/s token bucket where the kernel has no
``sch_netem``, as in tests/test_netem.py). The robots are protocol-level
(:mod:`dslam.team_robot`, no CNNs); the server is the real ``dslam server`` with a random-weight
pose net. Asserted: every robot released, every odometry frame and code in the server's store,
nothing acknowledged to the cut robot while it was cut off. Skips (with the reason) without root, ``ip``/``tc`` or the
right to make namespaces; deletes the namespaces it made.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dslam.server.store import ServerStore
from dslam.team_netns import LinkShape, NetnsTopology, NetnsUnavailable
from test_node_support import make_pose_nets

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
ROBOTS = ("r0", "r1", "r2")
HOSTS = ["base", *ROBOTS]
ROUTER_OF = {"base": "a", "r0": "a", "r1": "b", "r2": "b"}
PORT = 7447
FRAMES = 200
CUT_S = 4.0


@pytest.fixture
def network():
    topology = NetnsTopology(HOSTS, LinkShape(rate_kbit=1000, delay_ms=100, loss_percent=5))
    try:
        topology.create()
    except NetnsUnavailable as err:
        pytest.skip(str(err))
    try:
        yield topology
    finally:
        topology.delete()


def in_ns(topology: NetnsTopology, name: str | None, args: list[str], log: Path) -> subprocess.Popen:
    handle = open(log, "w")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.environ.get("PYTHONPATH", str(REPO / "src"))}
    return subprocess.Popen([*topology.exec_prefix(name), *args], stdout=handle, stderr=subprocess.STDOUT, cwd=REPO,
                            env=env)


def wait_for_file(path: Path, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.is_file():
        if time.monotonic() > deadline:
            raise AssertionError(f"{path} never appeared")
        time.sleep(0.1)


def test_robots_and_base_station_in_namespaces_through_two_routers(tmp_path, network):
    net = network
    pose, _ = make_pose_nets(tmp_path / "models")
    dslam = [sys.executable, "-m", "dslam"]
    router_a = [f"tcp/{net.core_ip(n)}:{PORT}" for n, r in ROUTER_OF.items() if r == "a"] + [f"tcp/127.0.0.1:{PORT}"]
    router_b = [f"tcp/{net.core_ip(n)}:{PORT}" for n, r in ROUTER_OF.items() if r == "b"]
    processes = {
        "router_a": in_ns(net, None, dslam + ["router", *[a for e in router_a for a in ("--listen", e)],
                                         "--ready-file", str(tmp_path / "a.ready")], tmp_path / "router_a.log"),
        "router_b": in_ns(net, None, dslam + ["router", *[a for e in router_b for a in ("--listen", e)],
                                         "--connect", f"tcp/127.0.0.1:{PORT}", "--ready-file", str(tmp_path / "b.ready")],
                          tmp_path / "router_b.log"),
    }
    try:
        wait_for_file(tmp_path / "a.ready")
        wait_for_file(tmp_path / "b.ready")
        processes["base"] = in_ns(net, "base", dslam + [
            "server", "--listen", f"tcp/{net.far_ip('base')}:{PORT}", "--connect", f"tcp/{net.core_ip('base')}:{PORT}",
            "--out", str(tmp_path / "server"), "--expect-robots", str(len(ROBOTS)), "--pose-model", str(pose),
            "--no-depth", "--anchor", "r0", "--timeout", "240", "--image-format", "jpeg", "--image-quality", "90"],
            tmp_path / "server.log")
        for robot in ROBOTS:
            processes[robot] = in_ns(net, robot, [
                sys.executable, "-m", "dslam.team_robot", "--robot", robot, "--robots", str(len(ROBOTS)),
                "--connect", f"tcp/{net.core_ip(robot)}:{PORT}", "--frames", str(FRAMES), "--out", str(tmp_path / robot)],
                tmp_path / f"{robot}.log")
        time.sleep(8.0)  # the robots are driving: cut r2's link
        cut_at = time.time()
        net.cut("r2")
        time.sleep(CUT_S)
        net.mend("r2")
        codes = {}
        for name in ("base", *ROBOTS):
            try:
                codes[name] = processes[name].wait(timeout=180)
            except subprocess.TimeoutExpired:
                processes[name].kill()
                codes[name] = processes[name].wait()
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.terminate()
                try:
                    process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
    logs = {name: (tmp_path / f"{name}.log").read_text()[-2000:] for name in ("server", *ROBOTS)}
    assert codes == {name: 0 for name in ("base", *ROBOTS)}, logs
    with ServerStore(tmp_path / "server" / "server.sqlite") as store:
        for robot in ROBOTS:
            assert store.odometry_frames(robot).tolist() == list(range(FRAMES)), robot
            assert store.code_frames(robot).tolist() == list(range(0, FRAMES, 5)), robot
    reports = {robot: json.loads((tmp_path / robot / "robot.json").read_text()) for robot in ROBOTS}
    assert all(report["released"] for report in reports.values())
    # a short cut leaves the TCP link up (Zenoh's lease is 10 s): the kernel delivers what it held
    # when the link comes back, and the outbox resends only what was published after the session broke
    assert reports["r2"]["longest_ack_gap_s"] >= CUT_S - 0.5
    acks_during_cut = [t for t, _ in reports["r2"]["acks"] if cut_at + 0.5 < t < cut_at + CUT_S - 0.5]
    assert acks_during_cut == []  # the cut was real
    print(f"namespaces, two routers, {net.description()}: publish -> ack p50/p95 ms",
          {robot: (round(r["latency_ms"]["p50"]), round(r["latency_ms"]["p95"])) for robot, r in reports.items()},
          f"r2 cut {CUT_S:.0f} s: longest ack gap {reports['r2']['longest_ack_gap_s']:.1f} s, resent {reports['r2']['resent']}")
