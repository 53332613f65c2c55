"""Server timings: per incoming place code (index add + query + candidate logic), and the pose graph.

Place codes: 8 robots drive random routes on a 6 x 6 street grid of 50 m blocks (1 m per frame,
a code every 5 frames, 128-D synthetic codes from :mod:`dslam.server.synthetic`, so the
routes overlap and the candidate logic sees real matches). The index is filled with
``--codes`` codes per robot through the full path (:meth:`CandidateDetector.add_code`), then
``--probe`` more codes per robot are timed one by one; the target is a median <= 10 ms with
8 x 5,000 codes in the index. faiss runs on one thread. Beside the wall times, the process's
CPU time over the timed phase divided by the codes is printed (read once before and once after,
since a niced process on a loaded machine can lose its core at any system call); graph timings
likewise, per optimisation. On a shared machine the wall time includes waiting for a core.

Pose graph: two robots on a 200 x 100 m loop with drifting odometry, ``--graph-frames`` frames
each, keyframes every 5 frames, 20 true and 3 false inter-robot loops: one batch optimisation
(what the server runs after each verified loop) with the false loops (GNC/TLS runs), with the
true loops only (LM alone suffices, GNC skipped; and GNC forced), and plain LM for comparison.

Ingestion with frequent loops (``--ingest``): the real server (:class:`~dslam.server.node.ServerNode`,
SQLite store, the float pose CNN with random weights on one thread) runs in its own process;
``--ingest-robots`` protocol-level robots (``benchmarks/bench_load.py``'s ``LoadRobot``, each
with its own Zenoh session, in this process) drive one shared square route at ``--ingest-fps``
for ``--ingest-seconds`` with a place code every ``--ingest-n`` frames, so candidates come all
the time. Every image carries its robot and frame in rows of 16-pixel black/white blocks (dslam.team_robot.tag_image)
(robust to JPEG); the server's estimator runs the pose CNN on the pair, for its cost, and then
answers the true relative pose from the route, so that loops are verified and the graph is
optimised as it would be with a trained net (random weights would reject nearly every pair).
The same run is made once per loop mode (``inline``: the server before this change, everything
on the ingestion thread; ``thread``; ``process``: the default), side by side:

* ingestion latency at the server: a message's arrival to its batch's acknowledgement (handled,
  committed, acked), p50 / p95 / p99 / max in ms, over every message;
* publish-to-ack latency at the robots (what an agent waits for; it also counts the time a
  message waited in the robot's process, which the server cannot see);
* the inbox depth (sampled at every batch) and the loop worker's queue depth;
* candidates, verified loops, optimisations and their mean time, and how long the run took
  after the robots stopped (the server finishing its backlog).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_server.py          # table
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_server.py --json   # one JSON object
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_server.py --ingest-only   # the ingestion runs only
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_server.py --gil-only      # does GTSAM / torch hold the GIL?

The GIL probe (``--gil-only``) runs a Python thread that ticks every millisecond beside one GNC
optimisation (the ``--graph-frames`` graph with its false loops) and beside four forward passes
of the pose CNN at 608x160, and counts the ticks: a call that releases the GIL leaves the ticker
running, one that holds it stops it (the longest gap between ticks is the stall another thread
of the server would see).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from dslam.geometry import relative_se3, se3_from_vec6
from dslam.server.candidates import CandidateDetector
from dslam.server.graph import GraphConfig, LoopConstraint, optimise_pose_graph
from dslam.server.synthetic import PlaceCodeModel, drifting_odometry, grid_route, polyline_route
from dslam.team_robot import read_tag, tag_image

CODE_EVERY = 5


def bench_codes(robots: int, codes: int, probe: int, seed: int) -> dict:
    import faiss

    faiss.omp_set_num_threads(1)
    rng = np.random.default_rng(seed)
    model = PlaceCodeModel.random(rng, dim=128)
    frames = (codes + probe) * CODE_EVERY
    streams = []
    for _ in range(robots):
        route = grid_route(rng, frames)[::CODE_EVERY]
        streams.append(model.codes(route, rng))
    detector = CandidateDetector(dim=128)
    fill_ms: list[float] = []
    probe_ms: list[float] = []
    cpu_start = 0.0
    for row in range(codes + probe):
        if row == codes:
            cpu_start = time.process_time()
        for robot, stream in enumerate(streams):
            # perf_counter only: it needs no system call (a CPU-time clock does, and on a loaded
            # machine a niced process can lose the core at any system call).
            tick = time.perf_counter()
            detector.add_code(f"R{robot}", row * CODE_EVERY, stream[row])
            elapsed = (time.perf_counter() - tick) * 1e3
            (fill_ms if row < codes else probe_ms).append(elapsed)
    probe_cpu_s = time.process_time() - cpu_start
    stats = detector.stats
    return {
        "robots": robots,
        "codes_per_robot_in_index": codes,
        "index_size_at_start_of_probe": robots * codes,
        "probe_codes": len(probe_ms),
        "per_code_ms_median": statistics.median(probe_ms),
        "per_code_ms_p90": float(np.percentile(probe_ms, 90)),
        "per_code_ms_max": max(probe_ms),
        "per_code_cpu_ms_mean": probe_cpu_s * 1e3 / len(probe_ms),
        "fill_per_code_ms_median": statistics.median(fill_ms),
        "matches": stats.matches,
        "matches_without_support": stats.unsupported,
        "candidates": stats.candidates,
        "suppressed_duplicates": stats.suppressed,
    }


def bench_graph(frames: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    loop = polyline_route(np.array([[0, 0], [0, 200], [100, 200], [100, 0], [0, 0]], float))
    laps = int(np.ceil(frames / (len(loop) - 1))) + 1
    route = np.concatenate([loop[:-1]] * laps)
    truth = {"R0": route[:frames], "R1": route[300 : 300 + frames]}
    trajectories = {name: drifting_odometry(poses, rng) for name, poses in truth.items()}
    loops = []
    for frame_b in np.linspace(0, frames - 301, 20).astype(int) // CODE_EVERY * CODE_EVERY:
        frame_a = frame_b + 300
        noise = se3_from_vec6(np.r_[rng.normal(0, 0.1, 3), rng.normal(0, 0.005, 3)])
        loops.append(LoopConstraint("R0", int(frame_a), "R1", int(frame_b), relative_se3(truth["R0"][frame_a], truth["R1"][frame_b]) @ noise))
    for _ in range(3):
        frame_a, frame_b = (int(f) // CODE_EVERY * CODE_EVERY for f in rng.integers(0, frames, 2))
        loops.append(LoopConstraint("R0", frame_a, "R1", frame_b, se3_from_vec6(np.r_[rng.uniform(-5, 5, 3), 0, rng.uniform(-0.5, 0.5), 0])))
    keyframes = {name: np.arange(0, frames, CODE_EVERY) for name in truth}
    out = {"frames_per_robot": frames, "nodes": 2 * len(keyframes["R0"]), "loops_true": 20, "loops_false": 3}
    cases = {
        "gnc_with_false_loops": (loops, GraphConfig()),
        "true_loops_gnc_skipped": (loops[:20], GraphConfig()),
        "true_loops_gnc_forced": (loops[:20], GraphConfig(gnc_when_needed=False)),
        "lm_with_false_loops": (loops, GraphConfig(robust="none")),
    }
    for name, (case_loops, config) in cases.items():
        times, cpu_times = [], []
        for _ in range(3):
            tick_cpu = time.process_time()  # all threads (GTSAM may use TBB)
            result = optimise_pose_graph(trajectories, case_loops, config, keyframes=keyframes)
            cpu_times.append((time.process_time() - tick_cpu) * 1e3)
            times.append(result.optimise_time_ms)
        out[f"{name}_ms_median"] = statistics.median(times)
        out[f"{name}_cpu_ms_median"] = statistics.median(cpu_times)
        out[f"{name}_ran_gnc"] = result.ran_gnc
    result = optimise_pose_graph(trajectories, loops, GraphConfig(), keyframes=keyframes)
    out["false_loop_weights"] = result.loop_weights[20:].tolist()
    return out


def _ticker(stop: threading.Event, out: dict) -> None:
    gaps = []
    last = time.perf_counter()
    while not stop.is_set():
        time.sleep(0.001)
        now = time.perf_counter()
        gaps.append(now - last)
        last = now
    out["ticks"] = len(gaps)
    out["max_gap_ms"] = 1e3 * max(gaps, default=0.0)


def gil_probe(call) -> dict:
    """Run ``call()`` once to warm up, once alone and once beside a 1 ms ticker thread."""
    call()
    tick = time.perf_counter()
    call()
    alone_ms = 1e3 * (time.perf_counter() - tick)
    stop, out = threading.Event(), {}
    thread = threading.Thread(target=_ticker, args=(stop, out))
    thread.start()
    tick = time.perf_counter()
    call()
    beside_ms = 1e3 * (time.perf_counter() - tick)
    stop.set()
    thread.join()
    return {"call_ms_alone": alone_ms, "call_ms_beside": beside_ms, "ticks": out["ticks"],
            "ticks_possible_about": int(beside_ms / 1.1), "max_gap_ms": out["max_gap_ms"]}


def bench_gil(frames: int, seed: int) -> dict:
    import torch

    from dslam.models import PoseNet, PoseNetConfig

    rng = np.random.default_rng(seed)
    loop = polyline_route(np.array([[0, 0], [0, 200], [100, 200], [100, 0], [0, 0]], float))
    route = np.concatenate([loop[:-1]] * (int(np.ceil(frames / (len(loop) - 1))) + 1))
    truth = {"R0": route[:frames], "R1": route[300 : 300 + frames]}
    trajectories = {name: drifting_odometry(poses, rng) for name, poses in truth.items()}
    loops = [LoopConstraint("R0", int(b) + 300, "R1", int(b), relative_se3(truth["R0"][b + 300], truth["R1"][b]))
             for b in np.linspace(0, frames - 301, 20).astype(int) // CODE_EVERY * CODE_EVERY]
    loops += [LoopConstraint("R0", int(a), "R1", int(b), se3_from_vec6(np.r_[rng.uniform(-5, 5, 3), 0, 0.3, 0]))
              for a, b in (rng.integers(0, frames, 2) // CODE_EVERY * CODE_EVERY for _ in range(3))]
    keyframes = {name: np.arange(0, frames, CODE_EVERY) for name in truth}
    torch.set_num_threads(1)
    net = PoseNet(PoseNetConfig()).eval()
    pair = torch.rand(1, 6, 160, 608)

    def cnn() -> None:
        with torch.no_grad():
            for _ in range(4):
                net(pair)

    return {"gtsam_gnc": gil_probe(lambda: optimise_pose_graph(trajectories, loops, GraphConfig(), keyframes=keyframes)),
            "pose_cnn_4_passes": gil_probe(cnn)}


# ------------------------------------------------------------------------------------------
# Ingestion with frequent loops

#: The shared route: a 60 m square at 0.5 m per frame (as in bench_load); robot k starts
#: ROBOT_OFFSET * k frames further along it.
SQUARE = np.array([[0.0, 0.0], [60.0, 0.0], [60.0, 60.0], [0.0, 60.0], [0.0, 0.0]])
ROBOT_OFFSET = 37
def shared_routes(robots: int) -> list[np.ndarray]:
    """Robot k's ``world_from_cam`` along the shared square, one lap (frame f is row f % len)."""
    from dslam.server.synthetic import polyline_route

    base = polyline_route(SQUARE, step_m=0.5)[:-1]
    return [np.roll(base, -ROBOT_OFFSET * k, axis=0) for k in range(robots)]


class TaggedTruthEstimator:
    """The server's estimator in this benchmark: the pose CNN runs on the pair (its cost), the
    answer is the true ``cam_a_from_cam_b`` of the tagged frames on the shared route."""

    def __init__(self, pose_model: Path, laps: list[np.ndarray]) -> None:
        from dslam.server.node import pose_cnn_estimator

        self.cnn = pose_cnn_estimator(pose_model, threads=1)
        self.laps = laps

    def __call__(self, image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
        from dslam.geometry import relative_se3

        self.cnn(image_a, image_b)
        (robot_a, frame_a), (robot_b, frame_b) = read_tag(image_a), read_tag(image_b)
        lap_a, lap_b = self.laps[robot_a], self.laps[robot_b]
        return relative_se3(lap_a[frame_a % len(lap_a)], lap_b[frame_b % len(lap_b)])


def _serve(port: int, out_dir: str, mode: str, robots: int, pose_model: str, timeout_s: float) -> None:
    """The server process of :func:`bench_ingest` (spawned)."""
    from dslam.comm.transport import TransportConfig
    from dslam.server.loops import LoopWorkerConfig
    from dslam.server.merge import ServerConfig
    from dslam.server.node import ServerNode, ServerNodeConfig

    config = ServerNodeConfig(transport=TransportConfig.listening(port), out_dir=Path(out_dir), expect_robots=robots,
                              server=ServerConfig(anchor="r0"), loops=LoopWorkerConfig(mode=mode))
    ServerNode(config, TaggedTruthEstimator(Path(pose_model), shared_routes(robots))).run(timeout_s=timeout_s)


def bench_ingest(mode: str, robots: int, fps: float, seconds: float, n: int, seed: int, drain_cap_s: float) -> dict:
    """One ingestion run with the server's loops in ``mode`` (module docstring)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_load import LoadRobot, make_pose_model, percentile, smooth_image

    from dslam.comm import KEYS
    from dslam.comm.transport import free_tcp_port
    from dslam.server.synthetic import PlaceCodeModel

    rng = np.random.default_rng(seed)
    frames = int(round(fps * seconds))
    laps = shared_routes(robots)
    model = PlaceCodeModel.random(rng)
    base_image = smooth_image(rng)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        make_pose_model(tmp / "pose.pt")
        port = free_tcp_port()
        context = multiprocessing.get_context("spawn")
        server = context.Process(target=_serve, name=f"server-{mode}",
                                 args=(port, str(tmp / "server"), mode, robots, str(tmp / "pose.pt"), seconds + drain_cap_s))
        server.start()
        fleet = []
        for k, lap in enumerate(laps):
            world = lap[np.arange(frames) % len(lap)]
            origin_from_cam = np.linalg.inv(world[0]) @ world
            codes = model.codes(lap[np.arange(0, frames, n) % len(lap)], rng)
            fleet.append(LoadRobot(f"r{k}", port, origin_from_cam, codes, fps, n, frames, base_image,
                                   image_for=lambda frame, k=k: tag_image(k, frame, base_image)))
        try:
            for robot in fleet:
                if not robot.transport.wait_for_subscribers(KEYS.odom(robot.robot), 120.0):
                    raise RuntimeError(f"the {mode} server did not come up")
            start_s = time.perf_counter() + 1.0
            threads = [threading.Thread(target=robot.run, args=(start_s,), daemon=True) for robot in fleet]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
            driven_s = time.perf_counter() - start_s
            deadline = time.perf_counter() + drain_cap_s
            while not all(robot.released.is_set() for robot in fleet) and server.is_alive() and time.perf_counter() < deadline:
                time.sleep(0.2)
            finish_s = time.perf_counter() - start_s - driven_s
            server.join(timeout=120)
        finally:
            for robot in fleet:
                robot.transport.close()
            if server.is_alive():
                server.terminate()
                server.join(30)
        summary_path = tmp / "server" / "summary.json"
        if not summary_path.is_file():
            raise RuntimeError(f"the {mode} server wrote no summary (exit code {server.exitcode})")
        summary = json.loads(summary_path.read_text())
    robot_latency = [v for robot in fleet for v in robot.latency_ms]
    worker = summary["loop_worker"]
    return {
        "mode": mode, "robots": robots, "fps": fps, "seconds": seconds, "n": n,
        "messages": sum(robot.frames + len(robot.codes) for robot in fleet),
        "released": sum(robot.released.is_set() for robot in fleet),
        "drive_s": round(driven_s, 1), "finish_after_drive_s": round(finish_s, 1),
        "ingest_latency_ms": summary["ingest"]["latency_ms"],
        "robot_publish_to_ack_ms": {"count": len(robot_latency), "p50": percentile(robot_latency, 50),
                                    "p95": percentile(robot_latency, 95), "p99": percentile(robot_latency, 99),
                                    "max": max(robot_latency) if robot_latency else None},
        "inbox_depth": summary["ingest"]["inbox_depth"],
        "loop_queue_depth": summary["ingest"]["loop_queue_depth"],
        "candidates": summary["candidates"], "loops_by_status": summary["loops_by_status"],
        "rejection_reasons": summary["rejection_reasons"], "joined": summary["joined"],
        "verifications": worker["verifications"], "verify_ms_mean": worker["verify_ms_mean"],
        "optimisations": worker["optimisations"], "optimise_ms_mean": worker["optimise_ms_mean"],
        "optimise_ms_max": worker["optimise_ms_max"], "image_requests": summary["image_requests"],
        "internal_errors": summary["internal_errors"], "worker_errors": worker["errors"],
    }


def _fmt(value, digits: int = 0) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def print_ingest_table(runs: list[dict]) -> None:
    first = runs[0]
    print(f"ingestion with frequent loops: {first['robots']} robots x {first['fps']:g} fps x {first['seconds']:g} s on one "
          f"shared route, a code every {first['n']} frames ({first['messages']} messages per run)")
    rows = [
        ("ingest latency p50 / p95 / p99 / max ms", lambda r: " / ".join(_fmt(r["ingest_latency_ms"][q], 1) for q in ("p50", "p95", "p99", "max"))),
        ("robot publish->ack p50 / p95 / max ms", lambda r: " / ".join(_fmt(r["robot_publish_to_ack_ms"][q], 1) for q in ("p50", "p95", "max"))),
        ("inbox depth p50 / p95 / max", lambda r: " / ".join(_fmt(r["inbox_depth"][q]) for q in ("p50", "p95", "max"))),
        ("loop queue depth p95 / max", lambda r: " / ".join(_fmt(r["loop_queue_depth"][q]) for q in ("p95", "max"))),
        ("candidates / verified / dropped", lambda r: f"{r['candidates']} / {r['loops_by_status']['verified']} / {r['loops_by_status']['dropped']}"),
        ("optimisations (mean / max ms)", lambda r: f"{r['optimisations']} ({_fmt(r['optimise_ms_mean'])} / {_fmt(r['optimise_ms_max'])})"),
        ("verify ms mean", lambda r: _fmt(r["verify_ms_mean"], 1)),
        ("finish after the robots stopped s", lambda r: _fmt(r["finish_after_drive_s"], 1)),
        ("robots released / joined", lambda r: f"{r['released']} / {len(r['joined'])}"),
    ]
    width = max(len(name) for name, _ in rows)
    print(" " * width + "".join(f" | {run['mode']:>28}" for run in runs))
    for name, cell in rows:
        print(f"{name:<{width}}" + "".join(f" | {cell(run):>28}" for run in runs))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=8, help="robots (default 8)")
    parser.add_argument("--codes", type=int, default=5000, help="codes per robot in the index before timing (default 5000)")
    parser.add_argument("--probe", type=int, default=125, help="timed codes per robot after filling (default 125)")
    parser.add_argument("--graph-frames", type=int, default=2000, help="frames per robot in the pose-graph benchmark (default 2000)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--ingest-modes", nargs="+", choices=("inline", "thread", "process"),
                        default=["inline", "thread", "process"], help="loop modes of the ingestion runs (default all three)")
    parser.add_argument("--ingest-robots", type=int, default=4, help="robots in each ingestion run (default 4)")
    parser.add_argument("--ingest-fps", type=float, default=20.0, help="camera rate of each robot (default 20)")
    parser.add_argument("--ingest-seconds", type=float, default=30.0, help="how long the robots drive, seconds (default 30)")
    parser.add_argument("--ingest-n", type=int, default=5, help="a place code every N frames (default 5)")
    parser.add_argument("--ingest-drain-cap", type=float, default=300.0,
                        help="seconds the server may take after the robots stop (default 300)")
    parser.add_argument("--ingest-only", action="store_true", help="only the ingestion runs (no code or graph timings)")
    parser.add_argument("--gil-only", action="store_true", help="only the GIL probe (GTSAM and the pose CNN beside a Python thread)")
    parser.add_argument("--no-ingest", action="store_true", help="skip the ingestion runs")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    if args.graph_frames < 400:
        parser.error("--graph-frames must be at least 400 (robot 1 starts 300 frames along robot 0's route)")
    if args.codes < 1 or args.probe < 1:
        parser.error("--codes and --probe must be at least 1")
    if args.ingest_only and args.no_ingest:
        parser.error("--ingest-only and --no-ingest exclude each other")
    load_before = os.getloadavg()
    report: dict = {"loadavg_before": load_before}
    if args.gil_only:
        report["gil"] = bench_gil(args.graph_frames, args.seed)
        report["loadavg_after"] = os.getloadavg()
        print(json.dumps(report, indent=None if args.json else 1))
        return
    if not args.ingest_only:
        report["codes"] = bench_codes(args.robots, args.codes, args.probe, args.seed)
        report["graph"] = bench_graph(args.graph_frames, args.seed)
    if not args.no_ingest:
        report["ingest"] = [bench_ingest(mode, args.ingest_robots, args.ingest_fps, args.ingest_seconds, args.ingest_n,
                                         args.seed, args.ingest_drain_cap) for mode in args.ingest_modes]
    report["loadavg_after"] = os.getloadavg()
    if args.json:
        print(json.dumps(report, default=str))
        return
    if "ingest" in report:
        print_ingest_table(report["ingest"])
    if "codes" in report:
        print_code_and_graph(report["codes"], report["graph"])
    print(f"load average before {load_before[0]:.2f}, after {report['loadavg_after'][0]:.2f} (2 cores)")


def print_code_and_graph(codes: dict, graph: dict) -> None:
    print(f"per incoming code, {codes['robots']} robots x {codes['codes_per_robot_in_index']} codes in the index "
          f"({codes['probe_codes']} codes timed): median {codes['per_code_ms_median']:.2f} ms, "
          f"p90 {codes['per_code_ms_p90']:.2f} ms, max {codes['per_code_ms_max']:.2f} ms (target <= 10 ms median)")
    print(f"  CPU time per timed code (process CPU over the timed phase / codes): mean {codes['per_code_cpu_ms_mean']:.2f} ms "
          "(the wall figures include waiting for a core on a loaded machine)")
    print(f"  while filling: median {codes['fill_per_code_ms_median']:.2f} ms; matches {codes['matches']}, "
          f"unsupported {codes['matches_without_support']}, candidates {codes['candidates']}, duplicates suppressed {codes['suppressed_duplicates']}")
    print(f"pose graph, {graph['nodes']} nodes, {graph['loops_true']} true + {graph['loops_false']} false loops: "
          f"GNC/TLS {graph['gnc_with_false_loops_ms_median']:.0f} ms (false-loop weights {graph['false_loop_weights']}); "
          f"plain LM {graph['lm_with_false_loops_ms_median']:.0f} ms")
    print(f"  true loops only: {graph['true_loops_gnc_skipped_ms_median']:.0f} ms (LM, GNC not needed), "
          f"{graph['true_loops_gnc_forced_ms_median']:.0f} ms with GNC forced")
    print("  CPU ms: " + ", ".join(f"{k[:-len('_cpu_ms_median')]} {v:.0f}" for k, v in graph.items() if k.endswith("_cpu_ms_median")))


if __name__ == "__main__":
    main()
