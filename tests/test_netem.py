"""A constrained network: server and robots in two network namespaces this test creates, joined
by a veth pair shaped with ``tc netem`` (1 Mbit/s, 100 ms delay, 5 % loss, each way), and the
link cut for 30 s (100 % loss) while the robots are driving. The run must complete, the maps
merge, nothing be missing from the server's store, and the traffic stay within the link.

Where the kernel has no ``sch_netem`` (as on the machine this was written on) but has ``tbf``,
the link is shaped to 1 Mbit/s by a token bucket only (no delay, no loss: nothing else in the
image can add them) and the cut is the veth link set down for 30 s; the figures say which.
Skips (with the reason) when not root, when ``ip``/``tc`` (Debian package ``iproute2``) are
missing, or when namespaces or neither qdisc can be made (a container without the capability).
Only the namespaces created here are touched, and they are deleted at the end.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

from test_node_support import (  # noqa: F401 - node_assets is a fixture
    CODE_GATE_OFF,
    CODE_PERIOD,
    SCENE_FRAMES,
    REPO,
    node_assets,
    stop_all,
    store_contents,
    summary,
    wait_all,
)

pytestmark = pytest.mark.slow

RATE_BITS_S = 1_000_000
DELAY_MS = 100
LOSS_PERCENT = 5
CUT_S = 30.0
TAG = f"{os.getpid() % 100000}"
SERVER_NS, ROBOT_NS = f"dslam-srv-{TAG}", f"dslam-bot-{TAG}"
SERVER_IF, ROBOT_IF = f"dss{TAG}", f"dsb{TAG}"  # interface names: at most 15 characters
SERVER_IP, ROBOT_IP = "10.213.77.1", "10.213.77.2"
PORT = 17447


def sh(*args: str, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    command = (["ip", "netns", "exec", ns] if ns else []) + list(args)
    return subprocess.run(command, check=check, capture_output=True, text=True, timeout=30)


def netem(interface: str, ns: str, loss_percent: float, change: bool = False) -> None:
    sh("tc", "qdisc", "change" if change else "add", "dev", interface, "root", "netem", "delay", f"{DELAY_MS}ms",
       "loss", f"{loss_percent}%", "rate", f"{RATE_BITS_S // 1000}kbit", ns=ns)


def tbf(interface: str, ns: str) -> None:
    sh("tc", "qdisc", "add", "dev", interface, "root", "tbf", "rate", f"{RATE_BITS_S // 1000}kbit", "burst", "4kb",
       "latency", "400ms", ns=ns)


class Link:
    """The shaped veth pair: ``cut()`` and ``mend()`` the link; ``kind`` is ``"netem"`` or ``"tbf"``."""

    ends = ((SERVER_IF, SERVER_NS), (ROBOT_IF, ROBOT_NS))

    def __init__(self, kind: str) -> None:
        self.kind = kind

    def cut(self) -> None:
        for interface, ns in self.ends:
            if self.kind == "netem":
                netem(interface, ns, 100, change=True)
            else:
                sh("ip", "link", "set", interface, "down", ns=ns)

    def mend(self) -> None:
        for interface, ns in self.ends:
            if self.kind == "netem":
                netem(interface, ns, LOSS_PERCENT, change=True)
            else:
                sh("ip", "link", "set", interface, "up", ns=ns)

    def description(self) -> str:
        if self.kind == "netem":
            return f"netem {RATE_BITS_S // 1000} kbit/s, {DELAY_MS} ms, {LOSS_PERCENT} % loss each way"
        return f"tbf {RATE_BITS_S // 1000} kbit/s each way (no sch_netem in this kernel: no delay, no loss)"


def interface_bytes(interface: str, ns: str) -> tuple[int, int]:
    """(tx, rx) byte counters of ``interface`` in ``ns``."""
    stats = json.loads(sh("ip", "-s", "-j", "link", "show", "dev", interface, ns=ns).stdout)[0]["stats64"]
    return int(stats["tx"]["bytes"]), int(stats["rx"]["bytes"])


@pytest.fixture
def namespaces():
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            pytest.skip(f"'{tool}' not found (install the Debian package iproute2)")
    try:
        sh("ip", "netns", "add", SERVER_NS)
    except subprocess.CalledProcessError as err:
        pytest.skip(f"cannot create a network namespace: {err.stderr.strip()}")
    try:
        sh("ip", "netns", "add", ROBOT_NS)
        sh("ip", "link", "add", SERVER_IF, "netns", SERVER_NS, "type", "veth", "peer", "name", ROBOT_IF, "netns", ROBOT_NS)
        for ns, interface, address in ((SERVER_NS, SERVER_IF, SERVER_IP), (ROBOT_NS, ROBOT_IF, ROBOT_IP)):
            sh("ip", "addr", "add", f"{address}/24", "dev", interface, ns=ns)
            sh("ip", "link", "set", interface, "up", ns=ns)
            sh("ip", "link", "set", "lo", "up", ns=ns)
        try:
            netem(SERVER_IF, SERVER_NS, LOSS_PERCENT)
            netem(ROBOT_IF, ROBOT_NS, LOSS_PERCENT)
            kind = "netem"
        except subprocess.CalledProcessError as netem_error:
            try:
                tbf(SERVER_IF, SERVER_NS)
                tbf(ROBOT_IF, ROBOT_NS)
                kind = "tbf"
            except subprocess.CalledProcessError as err:
                pytest.skip(f"neither tc netem ({netem_error.stderr.strip()}) nor tbf ({err.stderr.strip()}) available")
        yield Link(kind)
    finally:
        for ns in (SERVER_NS, ROBOT_NS):
            sh("ip", "netns", "del", ns, check=False)


def stored_frames(out, robot: str) -> int:
    from dslam.server.store import ServerStore

    if not (out / "server.sqlite").is_file():
        return 0
    try:
        with ServerStore(out / "server.sqlite") as store:
            return len(store.odometry_frames(robot))
    except Exception:  # noqa: BLE001 - the file may be mid-creation
        return 0


def in_ns(ns: str, args: list[str], log, env: dict[str, str]) -> subprocess.Popen:
    handle = open(log, "w")
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "dslam", *args], stdout=handle,
                            stderr=subprocess.STDOUT, env=env, cwd=REPO)


def test_run_completes_through_a_shaped_link_with_a_cut(tmp_path, namespaces, node_assets):  # noqa: F811
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = tmp_path / "server"
    server = in_ns(SERVER_NS, ["server", "--listen", f"tcp/{SERVER_IP}:{PORT}", "--out", str(out), "--expect-robots", "2",
                               "--pose-model", str(node_assets["server_pose"]), "--anchor", "r0", "--timeout", "400",
                               "--image-quality", "50",
                               # random-weight server pose net: no depth refinement (test_node_support.server_args)
                               "--no-depth"], tmp_path / "server.log", env)
    agents = [
        in_ns(ROBOT_NS, ["agent", "--robot", robot, "--sequence", str(node_assets["scene"] / f"robot_{robot[1:]}"),
                         "--connect", f"tcp/{SERVER_IP}:{PORT}", "--out", str(tmp_path / robot), "--backend", "torch",
                         "--precision", "fp32", "--fps", "2", "--pose-model", str(node_assets["drive_pose"]),
                         "--allow-random-weights", "--n", str(CODE_PERIOD), "--release-timeout", "300",
                         "--server-wait", "60", *CODE_GATE_OFF,
                         # the link is under test, not the VO: keep the synthetic drive of the random
                         # pose net (node_support.make_pose_nets), which the server's loops agree with
                         "--vo", "posenet",
                         # random-weight place codes all lie within cosine 0.9999 of each other: int8
                         # rounding reorders their neighbours (trained codes keep theirs, docs/comm.md)
                         "--code", "float16"], tmp_path / f"{robot}.log", env)
        for robot in ("r0", "r1")
    ]
    samples: list[tuple[float, int, int]] = []  # (time, bytes the robots sent, bytes the server sent)
    start_s = time.monotonic()

    def sample() -> None:
        robot_tx, _ = interface_bytes(ROBOT_IF, ROBOT_NS)
        server_tx, _ = interface_bytes(SERVER_IF, SERVER_NS)
        samples.append((time.monotonic() - start_s, robot_tx, server_tx))

    try:
        deadline = time.monotonic() + 120
        while stored_frames(out, "r0") < 10:  # cut the link once the robots are driving
            if time.monotonic() > deadline:
                raise AssertionError("no odometry reached the server through the shaped link in 120 s")
            sample()
            time.sleep(0.5)
        cut_at_s = time.monotonic() - start_s
        namespaces.cut()
        cut_end = time.monotonic() + CUT_S
        while time.monotonic() < cut_end:
            sample()
            time.sleep(0.5)
        namespaces.mend()
        while any(process.poll() is None for process in [*agents, server]) and time.monotonic() - start_s < 400:
            sample()
            time.sleep(0.5)
        codes = wait_all([*agents, server], 30)
    finally:
        stop_all([*agents, server])
    logs = {name: (tmp_path / f"{name}.log").read_text()[-1500:] for name in ("server", "r0", "r1")}
    assert codes == [0, 0, 0], logs
    result = summary(out)
    frames = list(range(SCENE_FRAMES))
    assert store_contents(out) == {robot: {"odometry": frames, "codes": list(range(0, SCENE_FRAMES, CODE_PERIOD))}
                                   for robot in ("r0", "r1")}
    assert sorted(result["joined"]) == ["r0", "r1"], result["loops_by_status"]
    # the traffic stayed within the link: no one-second window above the shaped rate (+10 % for timing)
    peak = {"robots": 0.0, "server": 0.0}
    for i, (t, robot_tx, server_tx) in enumerate(samples):
        j = next((k for k in range(i, len(samples)) if samples[k][0] - t >= 1.0), None)
        if j is None:
            break
        span = samples[j][0] - t
        peak["robots"] = max(peak["robots"], 8 * (samples[j][1] - robot_tx) / span)
        peak["server"] = max(peak["server"], 8 * (samples[j][2] - server_tx) / span)
    assert max(peak.values()) <= 1.1 * RATE_BITS_S, peak
    agent_reports = {robot: json.loads((tmp_path / robot / "agent.json").read_text()) for robot in ("r0", "r1")}
    figures = {
        "link": namespaces.description(), "cut_s": CUT_S,
        "cut_at_s": round(cut_at_s, 1), "wall_s": round(samples[-1][0], 1),
        "robots_sent_bytes": samples[-1][1], "server_sent_bytes": samples[-1][2],
        "peak_bits_s": {k: round(v) for k, v in peak.items()},
        "resent": {robot: report["resent"] for robot, report in agent_reports.items()},
        "duplicates": result["duplicates"], "image_requests": result["image_requests"],
        "inter_robot_loops_verified": result["inter_robot_loops_verified"],
    }
    (tmp_path / "netem.json").write_text(json.dumps(figures, indent=1))
    print("netem figures:", json.dumps(figures))
