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

With Rerun, a :class:`~dslam.server.rerun_log.RerunMapLog` writes a ``.rrd`` file: every image
when it arrives, and the map, traffic and counts every ``--interval`` seconds of camera time (its
``interval_s``, default 2 s, on the stream's clock: what it would log live), plus the final map.

Both runs are repeated ``--repeats`` times, interleaved; the medians are printed. Times are the
process's CPU time (Rerun's encoder and file writer threads included) and wall time, per place
code (everything the server did, divided by the codes), and their ratio; the target is an
overhead of at most 5 % of the server's time per code. Also printed: the time of ``on_code``
alone (the index and the candidate logic, the ingestion thread's share) and the logger's own
figures (snapshot, logging, images).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_rerun_overhead.py           # table
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_rerun_overhead.py --verify truth   # no networks
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_rerun_overhead.py --json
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


def run_once(stream: dict, estimate, folder: Path, rerun: bool, depth=None, camera=None, interval_s: float = 2.0) -> dict:
    """One pass over the stream (store and recording in ``folder``); returns times, counts and
    (with ``rerun``) the logger's figures."""
    from dslam.server.store import ServerStore

    rerun_path = folder / "live.rrd" if rerun else None
    for old in folder.glob("server.sqlite*"):
        old.unlink()
    store = ServerStore(folder / "server.sqlite")
    seq = {robot: 0 for robot in ROBOTS}
    live = None
    clock = [0.0]
    if rerun_path is not None:
        from dslam.server.rerun_log import RerunConfig, RerunMapLog

        live = RerunMapLog(RerunConfig(path=rerun_path, interval_s=interval_s), clock=lambda: clock[0])
    server = MapServer(estimate, depth=depth, camera=camera)
    traffic = TrafficLog()
    on_code_s = 0.0
    codes = 0
    due = False
    last_optimised = -np.inf
    cpu, wall = time.process_time(), time.perf_counter()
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
                        live.image(request.robot, request.frame, image, wall_s=now)
                for job in server.add_image(request.robot, request.frame, image):
                    due |= server.record_verification(job.number, server.verify(job))
        if due and now - last_optimised >= OPTIMISE_INTERVAL_S:
            server.optimise()
            due, last_optimised = False, now
        if live is not None and live.due():
            live.log(live.snapshot(server), traffic, wall_s=now)
    server.optimise(fresh=True)
    store.close()
    if live is not None:
        live.log(live.snapshot(server), traffic, wall_s=stream["frames"] / FPS)
        live.close()  # the file is complete: flushing is part of the cost
    out = {"cpu_s": time.process_time() - cpu, "wall_s": time.perf_counter() - wall, "codes": codes,
           "on_code_s": on_code_s, "loops_verified": server.summary()["loops_by_status"]["verified"],
           "candidates": len(server.loops), "rejection_reasons": server.summary()["rejection_reasons"],
           "optimisations": server.version}
    if live is not None:
        out["rerun"] = live.to_dict()
        out["rrd_bytes"] = rerun_path.stat().st_size
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=600, help="frames per robot (default 600: 60 s of camera time)")
    parser.add_argument("--code-every", type=int, default=4, help="a place code every N frames (default 4)")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each kind, interleaved (default 3)")
    parser.add_argument("--verify", choices=("depth", "posenet", "truth"), default="depth",
                        help="how candidates are verified: depth (default, as dslam server), posenet (--no-depth), "
                             "truth (no network)")
    parser.add_argument("--interval", type=float, default=2.0, metavar="S",
                        help="the live view's interval_s, seconds of camera time (default 2, RerunConfig's)")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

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
    with tempfile.TemporaryDirectory() as name:
        folder = Path(name)
        run_once(stream, estimate, folder, True, depth, camera)  # imports, faiss, GTSAM, torch warm
        for _ in range(args.repeats):
            runs["without"].append(run_once(stream, estimate, folder, False, depth, camera))
            runs["with"].append(run_once(stream, estimate, folder, True, depth, camera, args.interval))

    def median(kind: str, key: str) -> float:
        return statistics.median(run[key] for run in runs[kind])

    codes = runs["without"][0]["codes"]
    result = {
        "frames_per_robot": args.frames, "codes": codes, "verify": args.verify, "repeats": args.repeats,
        "loops_verified": runs["without"][0]["loops_verified"], "optimisations": runs["without"][0]["optimisations"],
        "candidates": runs["without"][0]["candidates"],
        "rerun_updates": runs["with"][0]["rerun"]["updates"], "rerun_images": runs["with"][0]["rerun"]["images"],
        "rrd_bytes": runs["with"][0]["rrd_bytes"],
    }
    for clock in ("cpu", "wall"):
        without, with_rerun = median("without", f"{clock}_s"), median("with", f"{clock}_s")
        result[f"{clock}_ms_per_code_without"] = 1e3 * without / codes
        result[f"{clock}_ms_per_code_with"] = 1e3 * with_rerun / codes
        result[f"{clock}_ratio"] = with_rerun / without
        result[f"{clock}_overhead_pct"] = 100 * (with_rerun / without - 1)
    result["on_code_ms_per_code"] = 1e3 * median("without", "on_code_s") / codes
    rerun = [run["rerun"] for run in runs["with"]]
    for key in ("snapshot_ms_total", "log_ms_total", "image_ms_total"):
        result[f"rerun_{key[:-9]}_ms_per_code"] = statistics.median(r[key] for r in rerun) / codes
    result["rerun_own_ms_per_update"] = statistics.median(
        (r["snapshot_ms_total"] + r["log_ms_total"]) / r["updates"] for r in rerun)
    if args.json:
        print(json.dumps(result, indent=1))
        return
    print(f"Rerun overhead on the server: 2 robots x {args.frames} frames, {codes} place codes, "
          f"{result['candidates']} candidates, {result['loops_verified']} loops verified, {result['optimisations']} "
          f"optimisations, verification: {args.verify}; medians of {args.repeats} runs each")
    print(f"{'':28s}{'without':>10s}{'with Rerun':>12s}{'ratio':>8s}")
    for clock in ("cpu", "wall"):
        print(f"{clock + ' ms per code':28s}{result[f'{clock}_ms_per_code_without']:10.3f}"
              f"{result[f'{clock}_ms_per_code_with']:12.3f}{result[f'{clock}_ratio']:8.3f}"
              f"   ({result[f'{clock}_overhead_pct']:+.1f} %)")
    print(f"on_code alone (index + candidates): {result['on_code_ms_per_code']:.3f} ms per code")
    print(f"logger's own time per code: snapshot {result['rerun_snapshot_ms_per_code']:.3f} ms, log "
          f"{result['rerun_log_ms_per_code']:.3f} ms, images {result['rerun_image_ms_per_code']:.3f} ms; "
          f"{result['rerun_updates']} map updates ({result['rerun_own_ms_per_update']:.2f} ms each), "
          f"{result['rerun_images']} images, {result['rrd_bytes'] / 1e6:.2f} MB .rrd")
    print(f"target: overhead <= 5 % of the server's time per code: "
          f"{'met' if result['cpu_overhead_pct'] <= 5 else 'MISSED'} (CPU)")


if __name__ == "__main__":
    main()
