"""Communication figures: codec fuzzing, encoded sizes, image compression, loopback latency.

Sections (all on one machine, Zenoh over 127.0.0.1 with scouting off):

1. **fuzz**: :func:`dslam.comm.fuzz.run_fuzz` over ``--fuzz`` generated inputs (random,
   header-prefixed, mutated and re-framed valid messages): accepted, rejected by reason,
   crashes (anything but a ``MessageError``; must be 0, else the exit status is 1), time; and,
   per message type, the inputs whose header passed (they reached that type's payload
   decoder) with their outcomes.
2. **sizes**: encoded bytes of every message type as the system sends them (odometry with and
   without the absolute pose, odometry batches (float32 and compact int16) of 1, 5 and 10 frames, a 128-D code in float16 and int8 with its reconstruction
   error, image request, map update with 0 and 100 corrected poses, map deltas with 0, 1 and
   100 entries and a full one of 100, a map request, ack, heartbeat).
3. **images**: a 608x160 frame as JPEG and WebP at quality 30/50/75/90, bytes and PSNR
   against the original, encode and decode time: a frame rendered by ``dslam.sim`` (colour,
   and converted to gray) and, when ``../shared/data`` is there, real KITTI 06 frames (grayscale, resized
   to 608x160 with area interpolation as ``KittiSequence`` does). PNG (lossless) and raw sizes
   for reference.
4. **latency**: two sessions in one process, one listening and one connected over
   ``tcp/127.0.0.1``; one-way publish-to-callback latency (one message in flight at a time)
   for odometry, a float16 code and a 100-pose map update, and the get/queryable round trip
   of an image request answered with a prepared JPEG-75 reply. p50 / p90 / max in ms.

    OMP_NUM_THREADS=1 nice -n 15 .venv/bin/python benchmarks/bench_comm.py            # all, 100,000 fuzz inputs
    .venv/bin/python benchmarks/bench_comm.py --only sizes images --json                # some sections, JSON
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import threading
import time
import warnings
from collections.abc import Iterator

import cv2
import numpy as np

from collections import Counter, defaultdict

from dslam.comm.fuzz import run_fuzz
from dslam.comm.keys import KEYS
from dslam.comm.mapview import MapView, plan_delta
from dslam.comm.messages import (
    Ack,
    CodeEncoding,
    Heartbeat,
    ImageFormat,
    ImageReply,
    ImageRequest,
    Join,
    MapDelta,
    MapRequest,
    MapUpdate,
    MessageError,
    decode_header,
    Odometry,
    CompactOdometryBatch,
    OdometryBatch,
    PlaceCode,
    decode,
    encode,
)
from dslam.comm.transport import Transport, TransportConfig, free_tcp_port
from dslam.geometry import se3_from_vec6

SECTIONS = ("fuzz", "sizes", "images", "latency")
IMAGE_SETTINGS = [(image_format, q) for image_format in ImageFormat for q in (30, 50, 75, 90)]


@contextlib.contextmanager
def quiet_stderr() -> Iterator[None]:
    """Silence file descriptor 2 (libjpeg prints a warning for every corrupt stream it meets)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def bench_fuzz(n_inputs: int, seed: int) -> dict:
    """The fuzz run; a numpy RuntimeWarning (overflow, invalid cast) on bad input counts as a crash.
    ``reached_payload``: per type, the inputs whose header checks passed, by outcome."""
    reached: defaultdict[str, Counter] = defaultdict(Counter)

    def target(data: bytes) -> None:
        try:
            kind = decode_header(data).message_type.label
        except MessageError:
            kind = None
        try:
            decode(data)
        except MessageError as err:
            if kind is not None:
                reached[kind][err.reason] += 1
            raise
        if kind is not None:
            reached[kind]["accepted"] += 1

    with quiet_stderr(), warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        report = run_fuzz(n_inputs, seed=seed, target=target)
    return {**report.to_dict(), "reached_payload": {kind: {"total": sum(c.values()), **dict(c.most_common())}
                                                    for kind, c in sorted(reached.items())}}


def _pose(seed: int, translation_m: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return se3_from_vec6(np.r_[rng.normal(size=3) * translation_m, rng.normal(size=3) * 0.05])


def _codec_us(message, runs: int = 200) -> tuple[float, float]:
    """Median encode and decode time of ``message`` in microseconds."""
    data = encode(message)
    times = {"encode": [], "decode": []}
    for _ in range(runs):
        start = time.perf_counter()
        encode(message)
        middle = time.perf_counter()
        decode(data)
        times["encode"].append(middle - start)
        times["decode"].append(time.perf_counter() - middle)
    return float(np.median(times["encode"]) * 1e6), float(np.median(times["decode"]) * 1e6)


def bench_sizes() -> dict:
    """Encoded bytes and codec time of every message type as the system sends it."""
    common = {"robot": "r0", "seq": 1234, "time_s": 123.4}
    rng = np.random.default_rng(0)
    code = rng.normal(size=128).astype(np.float32)
    code /= np.linalg.norm(code)
    messages = {
        "odometry": Odometry(**common, frame=10, cam_prev_from_cam=_pose(1)),
        "odometry_with_pose": Odometry(**common, frame=10, cam_prev_from_cam=_pose(1), world_from_cam=_pose(2, 500.0)),
        "place_code_float16": PlaceCode(**common, frame=10, code=code, encoding=CodeEncoding.FLOAT16),
        "place_code_int8": PlaceCode(**common, frame=10, code=code, encoding=CodeEncoding.INT8),
        "image_request": ImageRequest(**common, frame=10),
        "ack": Ack(**common, acked_seq=1233),
        "heartbeat": Heartbeat(**common, frame=10, last_seq=1233),
    }
    for n_frames in (1, 5, 10):  # 10 frames: 0.5 s at 20 fps; 5 frames: 0.5 s at KITTI's 10 Hz
        messages[f"odometry_batch_{n_frames}_frames"] = OdometryBatch.of(
            "r0", 1234, np.arange(10, 10 + n_frames), 123.4 + 0.05 * np.arange(n_frames),
            np.array([_pose(10 + i) for i in range(n_frames)]), keyframes=np.arange(n_frames) % 3 == 0)
        messages[f"compact_odometry_batch_{n_frames}_frames"] = CompactOdometryBatch.of(
            "r0", 1234, np.arange(10, 10 + n_frames), 123.4 + 0.05 * np.arange(n_frames),
            np.array([_pose(10 + i) for i in range(n_frames)]), keyframes=np.arange(n_frames) % 3 == 0)
    for n_poses in (0, 100):
        messages[f"map_update_{n_poses}_poses"] = MapUpdate(
            **common, version=3, anchored=True, world_from_origin=_pose(3, 50.0), frames=np.arange(n_poses),
            world_from_cam=np.array([_pose(i, 50.0) for i in range(n_poses)]).reshape(n_poses, 4, 4))
    # map deltas as the server builds them (dslam.comm.mapview): a view of 100 keyframes 6 m apart on a
    # street-grid drive (one frame a metre, a keyframe every 6 frames)
    from dslam.server.synthetic import grid_route

    keyframes = np.arange(0, 600, 6)
    origin = _pose(3, 50.0)
    route = grid_route(np.random.default_rng(1), 600)
    world = origin @ np.linalg.inv(route[0]) @ route[keyframes]  # frame 0 at the robot's origin
    view = MapView()
    full = plan_delta(view, robot="r0", version=1, anchored=True, world_from_origin=origin, frames=keyframes,
                      world_from_cam=world)
    view.apply(decode(encode(full)))
    moved = world @ se3_from_vec6(np.array([0.3, 0.0, 0.2, 0.0, 0.01, 0.0]))  # a loop closure moves them all
    one = world.copy()
    one[50] = moved[50]
    messages["map_delta_full_100_poses"] = full
    messages["map_delta_0_poses"] = MapDelta(**common, version=2, base_version=1)
    messages["map_delta_1_pose"] = plan_delta(view, robot="r0", version=2, anchored=True, world_from_origin=origin,
                                              frames=keyframes, world_from_cam=one, time_s=123.4)
    messages["map_delta_100_poses"] = plan_delta(view, robot="r0", version=2, anchored=True, world_from_origin=origin,
                                                 frames=keyframes, world_from_cam=moved, time_s=123.4)
    messages["map_request"] = MapRequest(**common, held_version=2)
    from dslam.geometry import PinholeCamera

    kitti = PinholeCamera(718.856, 718.856, 607.1928, 185.2157, 1241, 376).scaled(608, 160)  # KITTI 00's left camera
    messages["join"] = Join.of("r0", kitti, 0.537, time_s=123.4)
    table = {}
    for name, message in messages.items():
        encode_us, decode_us = _codec_us(message)
        table[name] = {"bytes": len(encode(message)), "encode_us": round(encode_us, 1), "decode_us": round(decode_us, 1)}
    code_error = {}
    for encoding in CodeEncoding:
        back = decode(encode(messages[f"place_code_{encoding.name.lower()}"])).code
        code_error[encoding.name.lower()] = {
            "max_abs_error": float(np.max(np.abs(back - code))),
            "cosine_to_original": float(back @ code / (np.linalg.norm(back) * np.linalg.norm(code))),
        }
    return {"robot_id": "r0", "messages": table, "code_reconstruction": code_error}


def _timed_ms(function, runs: int = 10) -> tuple[object, float]:
    times, result = [], None
    for _ in range(runs):
        start = time.perf_counter()
        result = function()
        times.append((time.perf_counter() - start) * 1e3)
    return result, float(np.median(times))


def _psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


def image_table(image: np.ndarray) -> dict:
    """Bytes, PSNR and codec times of one image at every setting."""
    rows = {}
    for image_format, quality in IMAGE_SETTINGS:
        reply, encode_ms = _timed_ms(lambda: ImageReply(robot="r0", frame=0, image=image, image_format=image_format,
                                                        quality=quality))
        data = encode(reply)
        back, decode_ms = _timed_ms(lambda: decode(data))
        rows[f"{image_format.name.lower()}_{quality}"] = {
            "message_bytes": len(data), "psnr_db": round(_psnr_db(back.image, image), 2),
            "encode_ms": round(encode_ms, 2), "decode_ms": round(decode_ms, 2),
        }
    bgr = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    rows["png_lossless_bytes"] = len(cv2.imencode(".png", bgr)[1])
    rows["raw_bytes"] = int(image.size)
    return rows


def sim_frame(seed: int = 7) -> np.ndarray:
    """The left RGB image of frame 20 of a simulated grid drive at 608x160."""
    from dslam.sim import Renderer, build_world, grid_routes, kitti_camera

    routes = grid_routes(1, 40, overlap=0.0, seed=seed)
    world = build_world(routes, seed=seed)
    left, _, _ = Renderer(world, kitti_camera(608, 160), threads=1).render_stereo(routes[0].world_from_cam[20])
    return left


def kitti_frames(indices: tuple[int, ...] = (0, 25, 50)) -> list[np.ndarray] | None:
    """Real KITTI 06 left frames, grayscale, resized to 608x160 (``None`` without the data)."""
    from dslam.data.kitti import KittiSequence
    from dslam.data.reference import shared_data_dir

    root = shared_data_dir()
    if root is None or not (root / "kitti_real_stereo" / "seq06_000-050").is_dir():
        return None
    seq = KittiSequence.open(root / "kitti_real_stereo" / "seq06_000-050", size=(608, 160), load_right=False)
    return [np.ascontiguousarray(seq.frame(i).left[..., 0]) for i in indices]


def bench_images() -> dict:
    rgb = sim_frame()
    out: dict = {"sim_rgb_608x160": image_table(rgb), "sim_gray_608x160": image_table(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))}
    frames = kitti_frames()
    if frames is None:
        out["kitti06_gray_608x160"] = "skipped: ../shared/data not found"
    else:
        tables = [image_table(frame) for frame in frames]
        merged = {}
        for name in tables[0]:
            if isinstance(tables[0][name], dict):
                merged[name] = {field: round(float(np.mean([t[name][field] for t in tables])), 2)
                                for field in tables[0][name]}
            else:
                merged[name] = int(np.mean([t[name] for t in tables]))
        out["kitti06_gray_608x160"] = {"frames": [0, 25, 50], "mean": merged}
    return out


def _stats_ms(samples_s: list[float]) -> dict:
    values = np.array(samples_s) * 1e3
    return {"n": len(values), "p50_ms": round(float(np.percentile(values, 50)), 3),
            "p90_ms": round(float(np.percentile(values, 90)), 3), "max_ms": round(float(values.max()), 3)}


def bench_latency(runs: int) -> dict:
    port = free_tcp_port()
    out: dict = {}
    with Transport(TransportConfig.listening(port)) as server, Transport(TransportConfig.connecting(port)) as agent:
        if not agent.wait_for_peers(1, 10.0):
            raise RuntimeError("the sessions did not connect")
        arrived = threading.Event()
        stamp = [0.0]

        def on_message(message, key):
            stamp[0] = time.perf_counter()
            arrived.set()

        code = np.random.default_rng(0).normal(size=128).astype(np.float32)
        cases = {
            "odometry": lambda seq: Odometry(robot="r0", seq=seq, frame=seq, cam_prev_from_cam=_pose(seq)),
            "place_code_float16": lambda seq: PlaceCode(robot="r0", seq=seq, frame=seq, code=code),
            "map_update_100_poses": lambda seq: MapUpdate(
                robot="r0", seq=seq, version=seq, anchored=True, world_from_origin=_pose(1),
                frames=np.arange(100), world_from_cam=np.stack([_pose(i) for i in range(100)])),
        }
        for name, make in cases.items():
            sample = make(1)
            key = KEYS.for_message(sample)
            subscription = server.subscribe(key, on_message)
            if not agent.wait_for_subscribers(key, 10.0):
                raise RuntimeError(f"no subscriber on {key}")
            messages = [make(seq) for seq in range(1, runs + 11)]
            samples = []
            for i, message in enumerate(messages):
                arrived.clear()
                start = time.perf_counter()
                agent.publish(message)
                if not arrived.wait(5.0):
                    raise RuntimeError(f"{name}: message {i} lost")
                if i >= 10:  # warm-up
                    samples.append(stamp[0] - start)
            subscription.close()
            out[name] = {"message_bytes": len(encode(sample)), **_stats_ms(samples)}

        image = sim_frame()
        reply = ImageReply(robot="r0", frame=5, image=image, quality=75)  # compressed once, served as is
        agent.serve(KEYS.image("r0"), lambda request, key: reply)
        if not server.wait_for_queryable(KEYS.image("r0"), 10.0):
            raise RuntimeError("no image queryable")
        samples = []
        for i in range(runs + 10):
            start = time.perf_counter()
            answer = server.request(KEYS.image("r0"), ImageRequest(robot="r0", seq=i, frame=5), timeout_s=5.0)
            if answer is None:
                raise RuntimeError("image request unanswered")
            if i >= 10:
                samples.append(time.perf_counter() - start)
        out["image_request_round_trip_jpeg75"] = {"reply_bytes": len(encode(reply)),
                                                  "includes": "request encode, reply decode (JPEG decompression)",
                                                  **_stats_ms(samples)}
    return out


def print_report(result: dict) -> None:
    print(f"load average before / after: {result['load_before']} / {result['load_after']}")
    if "fuzz" in result:
        f = result["fuzz"]
        print(f"\nfuzz: {f['n_inputs']} inputs in {f['elapsed_s']:.1f} s ({f['us_per_input']:.0f} us each), "
              f"crashes {f['n_crashes']}, accepted {f['n_accepted']}")
        print("  rejected: " + ", ".join(f"{k} {v}" for k, v in f["rejected"].items()))
        for kind, outcomes in f.get("reached_payload", {}).items():
            print(f"  reached the {kind} payload decoder: " + ", ".join(f"{k} {v}" for k, v in outcomes.items()))
        for crash in f["crashes"][:5]:
            print(f"  CRASH ({crash['input_kind']}): {crash['error']}\n{crash['traceback']}")
    if "sizes" in result:
        print("\nencoded sizes (robot id 'r0'), median codec time:")
        print(f"  {'message':<26} {'bytes':>6} {'encode us':>10} {'decode us':>10}")
        for name, row in result["sizes"]["messages"].items():
            print(f"  {name:<26} {row['bytes']:>6} {row['encode_us']:>10.1f} {row['decode_us']:>10.1f}")
        for name, err in result["sizes"]["code_reconstruction"].items():
            print(f"  code {name}: max abs error {err['max_abs_error']:.2e}, cosine {err['cosine_to_original']:.6f}")
    if "images" in result:
        for source, table in result["images"].items():
            if isinstance(table, str):
                print(f"\n{source}: {table}")
                continue
            rows = table.get("mean", table)
            print(f"\n{source}" + (f" (mean of frames {table['frames']})" if "mean" in table else "") + ":")
            print(f"  {'setting':<10} {'bytes':>7} {'PSNR dB':>8} {'enc ms':>7} {'dec ms':>7}")
            for name, row in rows.items():
                if isinstance(row, dict):
                    print(f"  {name:<10} {row['message_bytes']:>7.0f} {row['psnr_db']:>8.2f} {row['encode_ms']:>7.2f} "
                          f"{row['decode_ms']:>7.2f}")
            print(f"  png lossless {rows['png_lossless_bytes']} bytes, raw {rows['raw_bytes']} bytes")
    if "latency" in result:
        print("\nloopback latency (ms):")
        for name, row in result["latency"].items():
            size = row.get("message_bytes", row.get("reply_bytes"))
            print(f"  {name:<34} {size:>6} B  p50 {row['p50_ms']:.3f}  p90 {row['p90_ms']:.3f}  max {row['max_ms']:.3f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=SECTIONS, default=list(SECTIONS), help="sections to run")
    parser.add_argument("--fuzz", type=int, default=100_000, help="number of fuzz inputs")
    parser.add_argument("--seed", type=int, default=0, help="fuzz seed")
    parser.add_argument("--runs", type=int, default=300, help="timed messages per latency case")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    args = parser.parse_args(argv)
    result: dict = {"load_before": [round(v, 2) for v in os.getloadavg()]}
    if "fuzz" in args.only:
        result["fuzz"] = bench_fuzz(args.fuzz, args.seed)
    if "sizes" in args.only:
        result["sizes"] = bench_sizes()
    if "images" in args.only:
        result["images"] = bench_images()
    if "latency" in args.only:
        result["latency"] = bench_latency(args.runs)
    result["load_after"] = [round(v, 2) for v in os.getloadavg()]
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print_report(result)
    return 1 if result.get("fuzz", {}).get("n_crashes", 0) else 0


if __name__ == "__main__":
    sys.exit(main())
