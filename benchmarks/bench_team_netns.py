"""Robots on separate hosts under load: K protocol-level robots, each in its own network namespace,
and a base station (``dslam server``) in another, linked through two Zenoh routers (``dslam
router``, Zenoh's router mode) over shaped links (:mod:`dslam.team_netns`). A benchmark, not a test.

Usage: ``python benchmarks/bench_team_netns.py [--robots 8] [--fps 20] [--seconds 300] [--probe-memory DIR] [--json]``
(root and iproute2 needed; says why and exits 2 otherwise).

Robots ``r0 .. r(K/2-1)`` reach the server through router A (the server's), the others through
router B, which is connected to A. Each robot (:mod:`dslam.team_robot`, a separate process)
drives its route at ``--fps``: int16 odometry batches, a float16 place code every 5 frames, a
heartbeat a second, images on request; with ``--places shared`` (default) the robots meet on one
square route, so the server finds and verifies loops throughout (its pose net has random weights:
the load is what counts); ``--places distinct`` puts them 10 km apart (the message path alone).

Measured: publish -> acknowledgement latency of every data message, pooled over the robots
(p50 / p95 / p99 / max); the server's resident memory every second (first and last 10 s, slope of
the second half in MiB a minute); what was lost (frames missing from the server's store: the
robots' odometry and codes are checked frame by frame); robots released.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PORT = 7447

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_load import rss_mib  # noqa: E402  (the load benchmark's memory probe)


def make_pose_model(path: Path) -> None:
    import torch
    from dataclasses import asdict

    from dslam.models import PoseNet, PoseNetConfig

    torch.manual_seed(0)
    torch.save({"pose_net": PoseNet(PoseNetConfig()).state_dict(), "pose_config": asdict(PoseNetConfig())}, path)


def run(robots: int, fps: float, seconds: float, shaped: bool = True, places: str = "shared",
        probe_memory: Path | None = None, probe_every_s: float = 30.0) -> dict:
    from dslam.server.store import ServerStore
    from dslam.team_netns import LinkShape, NetnsTopology

    names = [f"r{k}" for k in range(robots)]
    router_of = {"base": "a", **{name: "a" if k < robots // 2 else "b" for k, name in enumerate(names)}}
    frames = int(round(fps * seconds))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.environ.get("PYTHONPATH", str(REPO / "src"))}
    # rate: 8 robots' traffic (about 10 kB/s each, images on request) needs more than the 1 Mbit/s of
    # the reliability tests' single link; each robot link keeps the delay and loss
    topology = NetnsTopology(["base", *names], LinkShape(rate_kbit=2000, delay_ms=50, loss_percent=1) if shaped else None)
    with tempfile.TemporaryDirectory() as tmp, topology:
        tmp = Path(tmp)
        make_pose_model(tmp / "pose.pt")
        dslam = [sys.executable, "-m", "dslam"]
        processes: dict[str, subprocess.Popen] = {}

        def start(name: str, where: str | None, args: list[str]) -> None:
            processes[name] = subprocess.Popen([*topology.exec_prefix(where), *args], cwd=REPO, env=env,
                                               stdout=open(tmp / f"{name}.log", "w"), stderr=subprocess.STDOUT)

        listen_a = [f"tcp/{topology.core_ip(n)}:{PORT}" for n, r in router_of.items() if r == "a"] + [f"tcp/127.0.0.1:{PORT}"]
        listen_b = [f"tcp/{topology.core_ip(n)}:{PORT}" for n, r in router_of.items() if r == "b"]
        start("router_a", None, dslam + ["router", *[a for e in listen_a for a in ("--listen", e)],
                                         "--ready-file", str(tmp / "a.ready")])
        start("router_b", None, dslam + ["router", *[a for e in listen_b for a in ("--listen", e)], "--connect",
                                         f"tcp/127.0.0.1:{PORT}", "--ready-file", str(tmp / "b.ready")])
        deadline = time.monotonic() + 30
        while not ((tmp / "a.ready").is_file() and (tmp / "b.ready").is_file()):
            if time.monotonic() > deadline:
                raise RuntimeError("the routers did not come up")
            time.sleep(0.1)
        server_program = dslam if probe_memory is None else [
            sys.executable, str(REPO / "benchmarks" / "probe_memory.py"), "--out", str(probe_memory.resolve()),
            "--every", str(probe_every_s), "--"]
        start("server", "base", server_program + [
            "server", "--listen", f"tcp/{topology.far_ip('base')}:{PORT}", "--connect", f"tcp/{topology.core_ip('base')}:{PORT}",
            "--out", str(tmp / "server"), "--expect-robots", str(robots), "--pose-model", str(tmp / "pose.pt"), "--no-depth",
            "--anchor", "r0", "--timeout", str(seconds + 600), "--image-format", "jpeg", "--image-quality", "90"])
        time.sleep(3.0)  # the server's imports, before the robots' resume queries
        t0 = time.perf_counter()
        for name in names:
            start(name, name, [sys.executable, "-m", "dslam.team_robot", "--robot", name, "--robots", str(robots),
                               "--connect", f"tcp/{topology.core_ip(name)}:{PORT}", "--frames", str(frames),
                               "--fps", str(fps), "--out", str(tmp / name),
                               "--spread-m", "10000" if places == "distinct" else "0"])
        rss: list[tuple[float, float]] = []
        server_pid = processes["server"].pid  # ip netns exec execs the command: the same process
        while any(processes[n].poll() is None for n in names) and time.perf_counter() - t0 < seconds + 600:
            value = rss_mib(server_pid)
            if value is not None:
                rss.append((time.perf_counter() - t0, value))
            time.sleep(1.0)
        codes = {n: processes[n].wait(timeout=60) for n in names}
        try:  # a server under the memory probe is slow: it may still be working through its inbox
            codes["server"] = processes["server"].wait(timeout=120 if probe_memory is None else 900)
        except subprocess.TimeoutExpired:
            processes["server"].terminate()
            codes["server"] = processes["server"].wait(timeout=60)
        for name in ("router_a", "router_b"):
            processes[name].terminate()
            processes[name].wait(timeout=10)
        reports = {n: json.loads((tmp / n / "robot.json").read_text()) for n in names if (tmp / n / "robot.json").is_file()}
        missing = {}
        with ServerStore(tmp / "server" / "server.sqlite") as store:
            for name in names:
                odometry = set(store.odometry_frames(name).tolist())
                codes_stored = set(store.code_frames(name).tolist())
                lost = (len(set(range(frames)) - odometry), len(set(range(0, frames, 5)) - codes_stored))
                if any(lost):
                    missing[name] = {"odometry_frames": lost[0], "codes": lost[1]}
        summary = json.loads((tmp / "server" / "summary.json").read_text())
    latency = np.concatenate([np.asarray(r["latency_samples_ms"]) for r in reports.values()]) if reports else np.zeros(0)
    times = np.array([t for t, _ in rss])
    values = np.array([v for _, v in rss])
    half = times >= times[-1] / 2 if len(times) else np.zeros(0, bool)
    slope = float(np.polyfit(times[half], values[half], 1)[0] * 60) if half.sum() > 2 else None
    return {
        "robots": robots, "fps": fps, "seconds": seconds, "places": places, "frames_per_robot": frames, "links": topology.description(),
        "routers": {"a": [n for n, r in router_of.items() if r == "a"], "b": [n for n, r in router_of.items() if r == "b"]},
        "exit_codes": codes, "released": sum(r["released"] for r in reports.values()),
        "latency_ms": {"count": int(latency.size), **{q: (float(np.percentile(latency, p)) if latency.size else None)
                                                      for q, p in (("p50", 50), ("p95", 95), ("p99", 99), ("max", 100))}},
        "lost": missing,
        "server_rss_mib": {"first_10s": float(values[times <= 10].mean()) if (times <= 10).any() else None,
                           "last_10s": float(values[times >= times[-1] - 10].mean()) if len(times) else None,
                           "max": float(values.max()) if len(values) else None, "slope_mib_per_min_second_half": slope},
        "resent": {n: r["resent"] for n, r in reports.items()},
        "server": {k: summary.get(k) for k in ("codes", "candidates", "inter_robot_loops_verified", "optimisations",
                                               "max_inbox", "inbox_dropped", "internal_errors")},
        "wall_s": round(rss[-1][0], 1) if rss else None,
    }


def main() -> int:
    from dslam.team_netns import NetnsUnavailable

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=8)
    parser.add_argument("--fps", type=float, default=20.0)
    parser.add_argument("--seconds", type=float, default=300.0)
    parser.add_argument("--unshaped", action="store_true", help="no tc shaping on the robots' links")
    parser.add_argument("--places", choices=("shared", "distinct"), default="shared",
                        help="shared: one route, the robots meet all the time (loop work throughout); distinct: each "
                             "robot 10 km from the others (no loops: the message path alone)")
    parser.add_argument("--probe-memory", type=Path, metavar="DIR",
                        help="run the server under benchmarks/probe_memory.py (tracemalloc, mallinfo2, object counts "
                             "every --probe-every s, into DIR/probe.jsonl); slows the server")
    parser.add_argument("--probe-every", type=float, default=30.0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    try:
        result = run(args.robots, args.fps, args.seconds, shaped=not args.unshaped, places=args.places,
                     probe_memory=args.probe_memory, probe_every_s=args.probe_every)
    except NetnsUnavailable as err:
        print(f"bench_team_netns: {err}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=None if args.json else 1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
