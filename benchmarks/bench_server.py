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

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_server.py          # table
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_server.py --json   # one JSON object
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np

from dslam.geometry import relative_se3, se3_from_vec6
from dslam.server.candidates import CandidateDetector
from dslam.server.graph import GraphConfig, LoopConstraint, optimise_pose_graph
from dslam.server.synthetic import PlaceCodeModel, drifting_odometry, grid_route, polyline_route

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=8, help="robots (default 8)")
    parser.add_argument("--codes", type=int, default=5000, help="codes per robot in the index before timing (default 5000)")
    parser.add_argument("--probe", type=int, default=125, help="timed codes per robot after filling (default 125)")
    parser.add_argument("--graph-frames", type=int, default=2000, help="frames per robot in the pose-graph benchmark (default 2000)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    if args.graph_frames < 400:
        parser.error("--graph-frames must be at least 400 (robot 1 starts 300 frames along robot 0's route)")
    if args.codes < 1 or args.probe < 1:
        parser.error("--codes and --probe must be at least 1")
    load_before = os.getloadavg()
    codes = bench_codes(args.robots, args.codes, args.probe, args.seed)
    graph = bench_graph(args.graph_frames, args.seed)
    report = {"codes": codes, "graph": graph, "loadavg_before": load_before, "loadavg_after": os.getloadavg()}
    if args.json:
        print(json.dumps(report))
        return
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
    print(f"load average before {load_before[0]:.2f}, after {report['loadavg_after'][0]:.2f} (2 cores)")


if __name__ == "__main__":
    main()
