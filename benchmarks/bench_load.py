"""Load on the map server: K robots at F frames per second for a while (a benchmark, not a test).

Usage: ``python benchmarks/bench_load.py [--robots 8] [--fps 20] [--seconds 300] [--loops process]
[--no-heap-tuning] [--json]``
(``--duration-s`` is another name for ``--seconds``).

The server is the real ``dslam server`` process (random-weight pose net, SQLite store, the
default settings). The robots are protocol-level load generators in this process, one thread
and one Zenoh session each, that send exactly what an agent sends, on the camera clock:
odometry every frame, a 128-D float16 place code every ``--n`` frames, a heartbeat every second,
a finished heartbeat at the end, and images (608x160 JPEG) when the server asks. They run no
CNN, so that 8 robots fit on a laptop's cores: the load is the server's. Their place codes come
from :class:`dslam.server.synthetic.PlaceCodeModel` along one shared square route (robot k starts
k * 37 frames further on), so the robots meet all the time and the server finds, verifies and
optimises loops throughout (``--places shared``), or from eight places 10 km apart
(``--places distinct``: every code a new place, no loop, the message path alone).

Measured:

* per-message latency: from the robot's publish to the acknowledgement that covers it (what an
  agent waits for before dropping a message from its outbox: transport, queue, handler, the
  SQLite commit, the ack's way back), p50 / p95 / p99 / max, in ms;
* the server's resident memory (``VmRSS`` of the process, sampled every second): the first and
  last ten seconds and the slope of a line fitted to the second half (MiB per minute); the same
  for the server with its child processes (the optimiser process), and the server's own malloc
  figures at the end (``server_heap``: allocator settings, trims, glibc's in-use and free bytes);
  ``--no-heap-tuning`` runs the server with glibc's allocator as it is, for the comparison;
* the server's inbox: its largest size and what was dropped (``summary.json``), the robots'
  unacknowledged messages over time; the server's own ingestion figures (``summary["ingest"]``:
  arrival to acknowledgement per message, inbox and loop-queue depths) and its loop worker's;
* what the server did: codes, candidates, verified loops, optimisations.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np

from dslam.comm import KEYS, Ack, Heartbeat, ImageReply, ImageRequest, Odometry, PlaceCode
from dslam.comm.transport import Transport, TransportConfig, free_tcp_port
from dslam.geometry import relative_se3
from dslam.server.synthetic import PlaceCodeModel, polyline_route

SQUARE = np.array([[0.0, 0.0], [60.0, 0.0], [60.0, 60.0], [0.0, 60.0], [0.0, 0.0]])


def smooth_image(rng: np.random.Generator, width: int = 608, height: int = 160) -> np.ndarray:
    yy, xx = np.mgrid[0:height, 0:width]
    image = 128 + 60 * np.sin(xx / rng.uniform(5, 30)) + 40 * np.cos(yy / rng.uniform(5, 30))
    return np.clip(image[..., None] + rng.normal(0, 8, (height, width, 3)), 0, 255).astype(np.uint8)


class LoadRobot:
    """One robot's traffic, paced at ``fps``; records the publish-to-ack latency of every message."""

    def __init__(self, robot: str, port: int, route: np.ndarray, codes: np.ndarray, fps: float, n: int,
                 frames: int, image: np.ndarray, image_for: Callable[[int], np.ndarray] | None = None) -> None:
        """``image``: what every image request gets, unless ``image_for(frame)`` is given."""
        self.robot, self.route, self.codes, self.fps, self.n, self.frames = robot, route, codes, fps, n, frames
        self.image = image
        self.image_for = image_for
        self.transport = Transport(TransportConfig.connecting(port))
        self.sent_s: dict[int, float] = {}
        self.latency_ms: list[float] = []
        self.acked = 0
        self.unacked_samples: list[int] = []
        self.images_served = 0
        self.released = threading.Event()
        self._lock = threading.Lock()
        self._final_seq: int | None = None
        self.transport.subscribe(KEYS.ack(robot), self._on_ack)
        self.transport.serve(KEYS.image(robot), self._on_image)

    def _on_ack(self, message, key) -> None:
        if not isinstance(message, Ack):
            return
        now = time.perf_counter()
        with self._lock:
            for seq in range(self.acked + 1, message.acked_seq + 1):
                sent = self.sent_s.pop(seq, None)
                if sent is not None:
                    self.latency_ms.append(1e3 * (now - sent))
            self.acked = max(self.acked, message.acked_seq)
            if self._final_seq is not None and self.acked >= self._final_seq:
                self.released.set()

    def _on_image(self, request, key):
        if not isinstance(request, ImageRequest):
            return None
        self.images_served += 1
        image = self.image if self.image_for is None else self.image_for(request.frame)
        return ImageReply(robot=self.robot, frame=request.frame, image=image, image_format=request.image_format,
                          quality=request.quality)

    def _send(self, message, timed: bool = True) -> None:
        if timed:
            with self._lock:
                self.sent_s[message.seq] = time.perf_counter()
        self.transport.publish(message)

    def run(self, start_s: float) -> None:
        seq = 0
        period_s = 1.0 / self.fps
        next_beat = start_s + 1.0
        for frame in range(self.frames):
            due = start_s + frame * period_s
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            motion = np.eye(4) if frame == 0 else relative_se3(self.route[frame - 1], self.route[frame])
            seq += 1
            self._send(Odometry(robot=self.robot, seq=seq, time_s=frame * period_s, frame=frame, cam_prev_from_cam=motion))
            if frame % self.n == 0:
                seq += 1
                self._send(PlaceCode(robot=self.robot, seq=seq, time_s=frame * period_s, frame=frame,
                                     code=self.codes[frame // self.n]))
            if time.perf_counter() >= next_beat:
                next_beat += 1.0
                self.transport.publish(Heartbeat(robot=self.robot, time_s=time.time() % 1e6, frame=frame, last_seq=seq))
                with self._lock:
                    self.unacked_samples.append(seq - self.acked)
        seq += 1
        with self._lock:
            self._final_seq = seq
        self._send(Heartbeat(robot=self.robot, seq=seq, time_s=time.time() % 1e6, frame=self.frames - 1, last_seq=seq,
                             finished=True), timed=False)  # acknowledged only at the release: not a latency


def rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except FileNotFoundError:
        return None
    return None


def descendants(pid: int) -> list[int]:
    """``pid``'s child processes and theirs (``/proc/PID/task/*/children``), e.g. the optimiser process."""
    found, todo = [], [pid]
    while todo:
        parent = todo.pop()
        for task in Path(f"/proc/{parent}/task").glob("*"):
            try:
                children = [int(c) for c in (task / "children").read_text().split()]
            except (FileNotFoundError, ProcessLookupError, ValueError):
                continue
            found.extend(children)
            todo.extend(children)
    return found


def make_pose_model(path: Path) -> None:
    import torch

    from dslam.models import PoseNet, PoseNetConfig

    torch.manual_seed(0)
    torch.save({"pose_net": PoseNet(PoseNetConfig()).state_dict(), "pose_config": asdict(PoseNetConfig())}, path)


def percentile(values: list[float], q: float) -> float | None:
    return None if not values else float(np.percentile(values, q))


def run(robots: int, fps: float, seconds: float, n: int, seed: int, places: str = "shared", loops: str = "process",
        heap_tuning: bool = True, mmap_threshold: int | None = None) -> dict:
    rng = np.random.default_rng(seed)
    frames = int(round(fps * seconds))
    base = polyline_route(SQUARE, step_m=0.5)[:-1]
    model = PlaceCodeModel.random(rng)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        make_pose_model(tmp / "pose.pt")
        port = free_tcp_port()
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        server = subprocess.Popen(
            [sys.executable, "-m", "dslam", "server", "--listen", f"tcp/127.0.0.1:{port}", "--out", str(tmp / "server"),
             "--expect-robots", str(robots), "--pose-model", str(tmp / "pose.pt"), "--timeout", str(seconds + 600),
             "--loops", loops, *([] if heap_tuning else ["--no-heap-tuning"]),
             *([] if mmap_threshold is None else ["--heap-mmap-threshold", str(mmap_threshold)])],
            stdout=open(tmp / "server.log", "w"), stderr=subprocess.STDOUT, env=env)
        image = smooth_image(rng)
        fleet = []
        for k in range(robots):
            route = np.roll(base, -37 * k, axis=0)
            route = np.concatenate([route] * (frames // len(route) + 1))[:frames]
            route = np.linalg.inv(route[0]) @ route  # origin_from_cam: the robot starts at its origin
            where = np.roll(base, -37 * k, axis=0)[np.arange(0, frames, n) % len(base)]
            if places == "distinct":  # every code a new place (robots apart, no lap revisited): no loop at all
                where = where.copy()
                where[:, 0, 3] += 10_000.0 * (k + 1) + 100.0 * np.arange(len(where))
            codes = model.codes(where, rng)
            fleet.append(LoadRobot(f"r{k}", port, route, codes, fps, n, frames, image))
        for robot in fleet:
            if not robot.transport.wait_for_subscribers(KEYS.odom(robot.robot), 60.0):
                raise RuntimeError(f"the server did not come up (see {tmp / 'server.log'})")
        rss: list[tuple[float, float]] = []
        tree: list[tuple[float, float]] = []  # the server and its children (the optimiser process)
        start_s = time.perf_counter() + 1.0
        threads = [threading.Thread(target=robot.run, args=(start_s,), daemon=True) for robot in fleet]
        for thread in threads:
            thread.start()
        while any(thread.is_alive() for thread in threads) or not all(r.released.is_set() for r in fleet):
            value = rss_mib(server.pid)
            if value is not None:
                now = time.perf_counter() - start_s
                rss.append((now, value))
                tree.append((now, value + sum(rss_mib(child) or 0.0 for child in descendants(server.pid))))
            if server.poll() is not None or time.perf_counter() - start_s > seconds + 600:
                break
            time.sleep(1.0)
        server.wait(timeout=120)
        for robot in fleet:
            robot.transport.close()
        summary = json.loads((tmp / "server" / "summary.json").read_text())
    latency = [v for robot in fleet for v in robot.latency_ms]
    times = np.array([t for t, _ in rss])
    values = np.array([v for _, v in rss])
    tree_values = np.array([v for _, v in tree])
    second_half = times >= times[-1] / 2 if len(times) else np.zeros(0, bool)
    slope = float(np.polyfit(times[second_half], values[second_half], 1)[0] * 60) if second_half.sum() > 2 else None
    messages = sum(robot.frames + len(robot.codes) for robot in fleet)
    return {
        "robots": robots, "fps": fps, "seconds": seconds, "n": n, "places": places, "loops": loops, "frames_per_robot": frames,
        "wall_s": round(rss[-1][0], 1) if rss else None,
        "messages": messages, "messages_per_s": round(messages / seconds, 1),
        "latency_ms": {"count": len(latency), "p50": percentile(latency, 50), "p95": percentile(latency, 95),
                       "p99": percentile(latency, 99), "max": max(latency) if latency else None},
        "server_rss_mib": {"first_10s": float(values[times <= 10].mean()) if (times <= 10).any() else None,
                           "last_10s": float(values[times >= times[-1] - 10].mean()) if len(times) else None,
                           "max": float(values.max()) if len(values) else None, "slope_mib_per_min_second_half": slope,
                           "samples": [(round(t, 1), round(v, 1)) for t, v in rss[:: max(1, len(rss) // 30)]]},
        "server_tree_rss_mib": {"first_10s": float(tree_values[times <= 10].mean()) if (times <= 10).any() else None,
                                "last_10s": float(tree_values[times >= times[-1] - 10].mean()) if len(times) else None,
                                "max": float(tree_values.max()) if len(tree_values) else None},
        "server_heap": summary.get("heap"),
        "heap_tuning": heap_tuning, "heap_mmap_threshold": mmap_threshold,
        "server_inbox": {"max": summary["max_inbox"], "dropped": summary["inbox_dropped"]},
        "server_ingest": summary["ingest"],
        "server_loop_worker": summary["loop_worker"],
        "robots_unacked_max": max(max(robot.unacked_samples, default=0) for robot in fleet),
        "released": sum(robot.released.is_set() for robot in fleet),
        "images_served": sum(robot.images_served for robot in fleet),
        "server": {key: summary[key] for key in ("codes", "candidates", "inter_robot_loops_verified", "optimisations",
                                                 "last_optimise_ms", "image_requests", "internal_errors", "store")},
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=8, help="robots (default 8)")
    parser.add_argument("--fps", type=float, default=20.0, help="camera rate of each robot (default 20)")
    parser.add_argument("--seconds", "--duration-s", dest="seconds", type=float, default=300.0,
                        help="how long the robots drive, seconds (default 300)")
    parser.add_argument("--n", type=int, default=5, help="a place code every N frames (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the routes and codes (default 0)")
    parser.add_argument("--places", choices=("shared", "distinct"), default="shared",
                        help="shared: the robots drive one route and meet all the time (loops verified throughout); "
                             "distinct: each in its own place, no loop (the message path alone)")
    parser.add_argument("--loops", choices=("process", "thread", "inline"), default="process",
                        help="the server's --loops: where verification and optimisation run (default process)")
    parser.add_argument("--no-heap-tuning", action="store_true",
                        help="start the server with --no-heap-tuning (glibc's allocator as it is), for the comparison")
    parser.add_argument("--heap-mmap-threshold", type=int, metavar="BYTES",
                        help="the server's --heap-mmap-threshold (default: the server's default)")
    parser.add_argument("--json", action="store_true", help="print compact JSON")
    args = parser.parse_args()
    result = run(args.robots, args.fps, args.seconds, args.n, args.seed, args.places, args.loops,
                 heap_tuning=not args.no_heap_tuning, mmap_threshold=args.heap_mmap_threshold)
    print(json.dumps(result, indent=None if args.json else 1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
