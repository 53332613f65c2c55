"""What logging the map to Rerun costs the server: the same input stream with and without it.

The stream: two robots on a 200 x 100 m loop (1 m per frame, 10 frames/s of camera time, the
second robot starting 300 m further on, so their paths meet), drifting odometry, a 128-D
synthetic place code every ``--code-every`` frames (4: the robots' 4 m code gate), and a
608x160 image for every image request (the rendered frame of ``docs/images/sim_pair_608x160.png``
with the robot and frame written into its first pixel). How candidates are verified
(``--verify``): ``depth`` (default, what ``dslam server`` runs: the shipped float pose CNN on the
pair both ways, then the refinement by direct alignment with the shipped depth net's depth and
the photometric check), ``posenet`` (the pose CNN alone: ``--no-depth``), ``truth`` (no network:
the cheapest server, so the largest ratio). The pose CNN's answer is replaced by the true relative
pose (read from the first pixels), so that loops are found and verified as with a trained net on
real images; its cost is paid. With ``depth`` the photometric check rejects every loop (one
image stands for every frame, so no pose but the identity explains a pair): no robot joins, and
the server optimises nothing, which leaves its time per code smaller than in a real run. Torch runs on one thread. The server is a :class:`MapServer` driven the
way the live server's threads drive it: odometry and codes as they come, each stored in the
server's SQLite store (:class:`~dslam.server.store.ServerStore`, its default durability) and
committed per message as the live server does when messages come one at a time (an odometry
batch of 5 frames = 0.5 s, a code), the images of new candidates fetched, verified and recorded,
an optimisation when a verified loop made one due and at most once per second of camera time
(the loop worker's ``optimise_interval_s``), one fresh optimisation at the end. Not included:
Zenoh, decoding, acknowledgements and the map feed (more server time per code, so a smaller
ratio).

With Rerun, a :class:`~dslam.server.rerun_log.RerunMapLog` writes a ``.rrd`` file: the map,
traffic, counts and the latest images every ``--interval`` seconds of camera time (its
``interval_s``, default RerunConfig's, on the stream's clock: what it would log live), plus the
final map. ``--baseline FILE`` runs another version of the logger module as a third kind (e.g.
the one of an earlier commit, at ``--baseline-interval``), so that before and after are measured
side by side on the same machine in the same minutes.

Every kind runs ``--repeats`` times (default 7), one run of each per repeat, in a rotating order.
Times are the process's CPU time (Rerun's encoder and file writer threads included) and wall
time, per place code (everything the server did, divided by the codes): medians, and the
overhead as the median of each repeat's ratio to the run without Rerun of the same repeat (the
machine's load drifts between repeats more than within one) and as the ratio of the fastest
runs. Because the difference of two totals is noisy on a shared machine, the logger's cost is
also counted directly: the main thread's CPU time in its calls plus the CPU time of the other
threads beyond the runs without Rerun (Rerun's batcher and file writer), as a share of the
server's CPU time without Rerun. The target is an overhead of at most 5 % of the server's time
per code. Also printed: the time of ``on_code`` alone (the index and the candidate logic, the
ingestion thread's share) and the logger's own figures (snapshot, logging, images).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_rerun_overhead.py           # table
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_rerun_overhead.py --verify truth   # no networks
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_rerun_overhead.py --json
    git show REV:src/dslam/server/rerun_log.py > /tmp/old.py   # before / after, side by side
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_rerun_overhead.py --baseline /tmp/old.py --baseline-interval 2
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from dslam.comm.traffic import TrafficLog
from dslam.geometry import relative_se3, se3_inverse
from dslam.server.merge import MapServer
from dslam.server.synthetic import PlaceCodeModel, drifting_odometry, polyline_route

ROBOTS = ("r0", "r1")
SQUARE = np.array([[0, 0], [0, 200], [100, 200], [100, 0], [0, 0]], float)
FPS = 10.0
ODOMETRY_BATCH = 5  # frames per odometry message: the agents' 0.5 s at 10 fps
OPTIMISE_INTERVAL_S = 1.0


BASE_IMAGE = Path(__file__).resolve().parents[1] / "docs" / "images" / "sim_pair_608x160.png"
#: KITTI 00's left camera at 1241x376, brought to the images' 608x160.
KITTI_CAMERA = (718.856, 718.856, 607.1928, 185.2157, 1241, 376)


def make_stream(frames: int, code_every: int, seed: int) -> dict:
    """Truth, odometry steps, codes and a base image for two robots (see the module docstring)."""
    rng = np.random.default_rng(seed)
    loop = polyline_route(SQUARE)[:-1]
    laps = int(np.ceil((frames + 300) / len(loop)))
    route = np.concatenate([loop] * laps)
    truth = {"r0": route[:frames], "r1": route[300: 300 + frames]}
    model = PlaceCodeModel.random(rng)
    odometry = {robot: drifting_odometry(poses, rng) for robot, poses in truth.items()}
    steps = {robot: se3_inverse(poses[:-1]) @ poses[1:] for robot, poses in odometry.items()}
    codes = {robot: model.codes(poses[::code_every], rng) for robot, poses in truth.items()}
    from PIL import Image

    base = np.asarray(Image.open(BASE_IMAGE).convert("RGB"))[:160].copy()  # the left image of the pair
    return {"truth": truth, "steps": steps, "codes": codes, "base": base, "frames": frames, "code_every": code_every}


class Estimator:
    """The true ``a_from_b`` of the two frames the images name; with ``net``, the pose CNN runs first."""

    def __init__(self, truth: dict, net=None) -> None:
        self.truth, self.net = truth, net

    def __call__(self, image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
        if self.net is not None:
            from dslam.vo.cnn import pose_between

            pose_between(self.net, image_a, image_b)
        (ra, fa), (rb, fb) = _untoken(image_a), _untoken(image_b)
        return relative_se3(self.truth[ra][fa], self.truth[rb][fb])


def _image(base: np.ndarray, robot: str, frame: int) -> np.ndarray:
    image = base.copy()
    image[0, 0] = (ROBOTS.index(robot), frame // 256, frame % 256)
    return image


def _untoken(image: np.ndarray) -> tuple[str, int]:
    return ROBOTS[int(image[0, 0, 0])], int(image[0, 0, 1]) * 256 + int(image[0, 0, 2])


def load_logger(path: Path | None):
    """The ``RerunMapLog`` and ``RerunConfig`` of the module at ``path`` (another version of
    ``dslam/server/rerun_log.py``), or of the installed package when ``path`` is None."""
    if path is None:
        from dslam.server import rerun_log as module
    else:
        import importlib.util
        import sys

        name = f"rerun_log_{abs(hash(str(path)))}"
        if name not in sys.modules:
            spec = importlib.util.spec_from_file_location(name, path)
            sys.modules[name] = importlib.util.module_from_spec(spec)  # dataclasses look their module up
            spec.loader.exec_module(sys.modules[name])
        module = sys.modules[name]
    return module.RerunMapLog, module.RerunConfig


def run_once(stream: dict, estimate, folder: Path, rerun: bool, depth=None, camera=None, interval_s: float = 5.0,
             logger: Path | None = None) -> dict:
    """One pass over the stream (store and recording in ``folder``); returns times, counts and
    (with ``rerun``) the logger's figures (``logger``: the module file of another version of it)."""
    from dslam.server.store import ServerStore

    rerun_path = folder / "live.rrd" if rerun else None
    for old in folder.glob("server.sqlite*"):
        old.unlink()
    store = ServerStore(folder / "server.sqlite")
    seq = {robot: 0 for robot in ROBOTS}
    live = None
    clock = [0.0]
    if rerun_path is not None:
        RerunMapLog, RerunConfig = load_logger(logger)
        live = RerunMapLog(RerunConfig(path=rerun_path, interval_s=interval_s), clock=lambda: clock[0])
    server = MapServer(estimate, depth=depth, camera=camera)
    traffic = TrafficLog()
    on_code_s = 0.0
    codes = 0
    due = False
    last_optimised = -np.inf
    logger_s = 0.0  # the main thread's CPU time in the logger's calls (measured the same way for any version)
    cpu, wall, main = time.process_time(), time.perf_counter(), time.thread_time()
    for frame in range(stream["frames"]):
        now = frame / FPS
        clock[0] = now
        for robot in ROBOTS:
            step = np.eye(4) if frame == 0 else stream["steps"][robot][frame - 1]
            due |= server.add_odometry(robot, frame, step, now)
            seq[robot] += frame % ODOMETRY_BATCH == 0
            store.add_odometry(robot, frame, seq[robot], now, step)
            if frame % ODOMETRY_BATCH == ODOMETRY_BATCH - 1:
                store.commit()
                traffic.record("received", "compact_odometry_batch", robot, 100, time_s=now)
            if frame % stream["code_every"]:
                continue
            code = stream["codes"][robot][frame // stream["code_every"]]
            tick = time.perf_counter()
            requests = server.on_code(robot, frame, code)
            on_code_s += time.perf_counter() - tick
            seq[robot] += 1
            store.add_code(robot, frame, seq[robot], code)
            store.commit()
            codes += 1
            traffic.record("received", "place_code", robot, 166, time_s=now)
            for request in requests:
                image = server.image_in_memory(request.robot, request.frame)
                if image is None:
                    image = _image(stream["base"], request.robot, request.frame)
                    traffic.record("received", "image_reply", request.robot, 3300, time_s=now)
                    if live is not None:
                        tick = time.thread_time()
                        live.image(request.robot, request.frame, image, wall_s=now)
                        logger_s += time.thread_time() - tick
                for job in server.add_image(request.robot, request.frame, image):
                    due |= server.record_verification(job.number, server.verify(job))
        if due and now - last_optimised >= OPTIMISE_INTERVAL_S:
            server.optimise()
            due, last_optimised = False, now
        if live is not None:
            tick = time.thread_time()
            if live.due():
                live.log(live.snapshot(server), traffic, wall_s=now)
            logger_s += time.thread_time() - tick
    server.optimise(fresh=True)
    store.close()
    if live is not None:
        tick = time.thread_time()
        live.log(live.snapshot(server), traffic, wall_s=stream["frames"] / FPS)
        live.close()  # the file is complete: flushing is part of the cost
        logger_s += time.thread_time() - tick
    main = time.thread_time() - main
    out = {"cpu_s": time.process_time() - cpu, "wall_s": time.perf_counter() - wall, "codes": codes,
           "other_threads_cpu_s": time.process_time() - cpu - main,
           "on_code_s": on_code_s, "loops_verified": server.summary()["loops_by_status"]["verified"],
           "candidates": len(server.loops), "rejection_reasons": server.summary()["rejection_reasons"],
           "optimisations": server.version}
    if live is not None:
        out["rerun"] = live.to_dict()
        out["logger_cpu_s"] = logger_s
        out["rrd_bytes"] = rerun_path.stat().st_size
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=600, help="frames per robot (default 600: 60 s of camera time)")
    parser.add_argument("--code-every", type=int, default=4, help="a place code every N frames (default 4)")
    parser.add_argument("--repeats", type=int, default=7, help="runs of each kind, interleaved (default 7)")
    parser.add_argument("--verify", choices=("depth", "posenet", "truth"), default="depth",
                        help="how candidates are verified: depth (default, as dslam server), posenet (--no-depth), "
                             "truth (no network)")
    parser.add_argument("--interval", type=float, default=None, metavar="S",
                        help="the live view's interval_s, seconds of camera time (default: RerunConfig's)")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--baseline", type=Path, metavar="FILE",
                        help="also run another version of the logger, interleaved with the two others, e.g. "
                             "git show REV:src/dslam/server/rerun_log.py > old.py; --baseline old.py")
    parser.add_argument("--baseline-interval", type=float, metavar="S",
                        help="the baseline's interval_s (default: --interval), e.g. its own default")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    if args.interval is None:
        from dslam.server.rerun_log import RerunConfig

        args.interval = RerunConfig.__dataclass_fields__["interval_s"].default

    stream = make_stream(args.frames, args.code_every, args.seed)
    net = depth = camera = None
    if args.verify != "truth":
        import torch

        from dslam.vo.cnn import load_pose_net

        torch.set_num_threads(1)
        net = load_pose_net(None)  # the shipped float pose net, as pose_cnn_estimator loads it
    if args.verify == "depth":
        from dslam.geometry import PinholeCamera
        from dslam.vo.direct import DirectRefiner

        fx, fy, cx, cy, width, height = KITTI_CAMERA
        camera = PinholeCamera(fx, fy, cx, cy, width, height).scaled(608, 160)
        depth = DirectRefiner.load(camera).depth
    estimate = Estimator(stream["truth"], net)
    runs: dict[str, list[dict]] = {"without": [], "with": []}
    baseline_interval = args.interval if args.baseline_interval is None else args.baseline_interval
    if args.baseline is not None:
        runs["baseline"] = []
    with tempfile.TemporaryDirectory() as name:
        folder = Path(name)
        run_once(stream, estimate, folder, True, depth, camera)  # imports, faiss, GTSAM, torch warm
        if args.baseline is not None:
            run_once(stream, estimate, folder, True, depth, camera, logger=args.baseline)
        kinds = list(runs)
        for repeat in range(args.repeats):
            # one run of each kind per repeat, in an order that rotates (no kind always runs first)
            for kind in kinds[repeat % len(kinds):] + kinds[: repeat % len(kinds)]:
                interval = baseline_interval if kind == "baseline" else args.interval
                runs[kind].append(run_once(stream, estimate, folder, kind != "without", depth, camera, interval,
                                           logger=args.baseline if kind == "baseline" else None))

    def median(kind: str, key: str) -> float:
        return statistics.median(run[key] for run in runs[kind])

    codes = runs["without"][0]["codes"]
    result = {
        "frames_per_robot": args.frames, "codes": codes, "verify": args.verify, "repeats": args.repeats,
        "interval_s": args.interval, "baseline": None if args.baseline is None else str(args.baseline),
        "baseline_interval_s": None if args.baseline is None else baseline_interval,
        "loops_verified": runs["without"][0]["loops_verified"], "optimisations": runs["without"][0]["optimisations"],
        "candidates": runs["without"][0]["candidates"],
    }
    loggers = [kind for kind in ("baseline", "with") if kind in runs]
    for clock in ("cpu", "wall"):
        without = median("without", f"{clock}_s")
        result[f"{clock}_ms_per_code_without"] = 1e3 * without / codes
        for kind in loggers:
            prefix = "" if kind == "with" else "baseline_"
            timed = median(kind, f"{clock}_s")
            result[f"{prefix}{clock}_ms_per_code_with"] = 1e3 * timed / codes
            # the ratio of each repeat's run to the run without Rerun of the same repeat, then the
            # median: the machine's load drifts between repeats far more than within one
            paired = [a[f"{clock}_s"] / b[f"{clock}_s"] for a, b in zip(runs[kind], runs["without"])]
            result[f"{prefix}{clock}_ratio"] = statistics.median(paired)
            result[f"{prefix}{clock}_overhead_pct"] = 100 * (statistics.median(paired) - 1)
            result[f"{prefix}{clock}_overhead_pct_of_minima"] = 100 * (
                min(run[f"{clock}_s"] for run in runs[kind]) / min(run[f"{clock}_s"] for run in runs["without"]) - 1)
    result["on_code_ms_per_code"] = 1e3 * median("without", "on_code_s") / codes
    for kind in loggers:
        prefix = "" if kind == "with" else "baseline_"
        rerun = [run["rerun"] for run in runs[kind]]
        result[f"{prefix}rerun_updates"], result[f"{prefix}rerun_images"] = rerun[0]["updates"], rerun[0]["images"]
        result[f"{prefix}rrd_bytes"] = runs[kind][0]["rrd_bytes"]
        for key in ("snapshot_ms_total", "log_ms_total", "image_ms_total"):
            result[f"{prefix}rerun_{key[:-9]}_ms_per_code"] = statistics.median(r[key] for r in rerun) / codes
        # what the logger's calls cost the calling thread, plus the CPU of Rerun's own threads (the
        # other threads' CPU beyond the runs without): less noisy than the difference of totals
        own = median(kind, "logger_cpu_s")
        result[f"{prefix}rerun_calls_ms_per_code"] = 1e3 * own / codes
        threads = median(kind, "other_threads_cpu_s") - median("without", "other_threads_cpu_s")
        result[f"{prefix}rerun_accounted_ms_per_code"] = 1e3 * (own + threads) / codes
        result[f"{prefix}rerun_threads_ms_per_code"] = 1e3 * threads / codes
        result[f"{prefix}rerun_accounted_pct"] = 100 * (own + threads) / median("without", "cpu_s")
        result[f"{prefix}rerun_own_ms_per_update"] = statistics.median(
            (r["snapshot_ms_total"] + r["log_ms_total"]) / r["updates"] for r in rerun)
    if args.json:
        print(json.dumps(result, indent=1))
        return
    print(f"Rerun overhead on the server: 2 robots x {args.frames} frames, {codes} place codes, "
          f"{result['candidates']} candidates, {result['loops_verified']} loops verified, {result['optimisations']} "
          f"optimisations, verification: {args.verify}, a map update every {args.interval:g} s; "
          f"medians of {args.repeats} runs each, interleaved")
    heads = {"baseline": f"baseline ({args.baseline.name}, {baseline_interval:g} s)" if args.baseline else "",
             "with": f"with Rerun ({args.interval:g} s)"}
    print(f"{'':22s}{'without':>10s}" + "".join(f"{heads[kind]:>36s}" for kind in loggers))
    for clock in ("cpu", "wall"):
        cells = []
        for kind in loggers:
            prefix = "" if kind == "with" else "baseline_"
            cells.append(f"{result[f'{prefix}{clock}_ms_per_code_with']:8.3f} ({result[f'{prefix}{clock}_overhead_pct']:+5.1f} %, "
                         f"min {result[f'{prefix}{clock}_overhead_pct_of_minima']:+5.1f} %)")
        print(f"{clock + ' ms per code':22s}{result[f'{clock}_ms_per_code_without']:10.3f}" + "".join(f"{c:>36s}" for c in cells))
    print("(ms: medians; overhead: median of the repeats' paired ratios; min: ratio of the fastest runs)")
    print(f"on_code alone (index + candidates): {result['on_code_ms_per_code']:.3f} ms per code")
    for kind in loggers:
        prefix = "" if kind == "with" else "baseline_"
        print(f"{heads[kind]}: {result[f'{prefix}rerun_updates']} map updates, {result[f'{prefix}rerun_images']} images, "
              f"{result[f'{prefix}rrd_bytes'] / 1e6:.2f} MB .rrd\n"
              f"    CPU per code: the logger's calls {result[f'{prefix}rerun_calls_ms_per_code']:.3f} ms + Rerun's threads "
              f"{result[f'{prefix}rerun_threads_ms_per_code']:.3f} ms = {result[f'{prefix}rerun_accounted_ms_per_code']:.3f} ms "
              f"= {result[f'{prefix}rerun_accounted_pct']:.1f} % of the server's without Rerun\n"
              f"    (its own count per code: snapshot {result[f'{prefix}rerun_snapshot_ms_per_code']:.3f} ms, log "
              f"{result[f'{prefix}rerun_log_ms_per_code']:.3f} ms, images {result[f'{prefix}rerun_image_ms_per_code']:.3f} ms; "
              f"{result[f'{prefix}rerun_own_ms_per_update']:.2f} ms per update)")
    print(f"target: overhead <= 5 % of the server's time per code: "
          f"{'met' if result['cpu_overhead_pct'] <= 5 else 'MISSED'} (CPU, paired ratios), "
          f"{'met' if result['rerun_accounted_pct'] <= 5 else 'MISSED'} (the logger's and Rerun's CPU counted)")


if __name__ == "__main__":
    main()
