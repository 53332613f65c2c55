"""Fuzz the message codec and the map server's handlers; check that the map is not corrupted.

Usage: ``python benchmarks/bench_fuzz_server.py [--inputs 100000] [--seed 0] [--json]``

Two fuzz runs over the seeded mutation fuzzer of :mod:`dslam.comm.fuzz`:

1. **codec**: every input through :func:`dslam.comm.decode`;
2. **server**: every input through what the server's subscription does with a payload
   (``Transport._accept``: decode, key check against a key drawn from the server's own
   subscriptions, error counting) and then, when it is accepted, ``ServerNode._handle`` (the map
   server's handlers, the duplicate filters, the SQLite store), committed every 64 inputs (and
   the map feed asked for what is due). Half of these inputs are the mutation fuzzer's, half
   are *valid* messages with adversarial contents (:func:`semantic_input`: repeated and
   out-of-order sequence numbers and frames, wrong code dimensions, huge or zero codes, frames
   far ahead, finished heartbeats, map requests naming versions never sent, odometry batches
   with keyframe bits), because mutated bytes rarely get past the checksum to the handlers.

A *crash* is any exception other than a :class:`~dslam.comm.MessageError`, and, for the server,
any entry in its ``internal_errors`` (the handler's own catch-all).

**State corruption.** Two legitimate robots (``alpha``, ``bravo``: a synthetic square drive with
drifting odometry, place codes, images answered by a second Zenoh session) are fed to a fresh
server twice: once alone (the reference) and once with the fuzz inputs injected half-way
through. The fuzz inputs speak about other robots (``r0``..``r99``) or are not valid at all, so
the legitimate robots' trajectories, their loops and the merged map must come out identical
(poses to 1e-9); so must a server restored from the fuzzed run's store, against the reference
after the optimisation that ends a run (poses to 1e-6: the restored server optimises once from
the stored poses over every frame; the stored map is the last one sent, and a run's last frames
come after its last loop, so the reference as it stood before that final optimisation differs
from any restored map by the drift of those frames: 0.18 m in this scene).
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
import tempfile
import time
from pathlib import Path

import numpy as np

from dslam.comm import (
    KEYS,
    Channel,
    CodeEncoding,
    Heartbeat,
    ImageReply,
    ImageRequest,
    MapRequest,
    MessageError,
    Odometry,
    CompactOdometryBatch,
    OdometryBatch,
    PlaceCode,
    encode,
)
from dslam.comm.fuzz import generate_inputs, run_fuzz
from dslam.server.loops import LoopWorkerConfig
from dslam.comm.keys import CHANNEL_OF_TYPE
from dslam.comm.messages import decode_header
from dslam.comm.transport import Transport, TransportConfig, free_tcp_port
from dslam.geometry import relative_se3, se3_from_vec6
from dslam.server.merge import ServerConfig
from dslam.server.node import ServerNode, ServerNodeConfig
from dslam.server.store import ServerStore, restore_map_server
from dslam.server.synthetic import PlaceCodeModel, drifting_odometry, polyline_route

ROBOTS = ("alpha", "bravo")
CODE_EVERY = 5
SQUARE = np.array([[0.0, 0.0], [75.0, 0.0], [75.0, 75.0], [0.0, 75.0], [0.0, 0.0]])
TOKEN_SIZE = 16  # token images: 16x16 of one colour, exact through JPEG at quality 100


def token(robot: str, frame: int) -> np.ndarray:
    """A constant-colour image that names (robot, frame): R = robot index, G, B = frame."""
    colour = np.array([ROBOTS.index(robot) * 100 + 20, frame // 256, frame % 256], dtype=np.uint8)
    return np.broadcast_to(colour, (TOKEN_SIZE, TOKEN_SIZE, 3)).copy()


def untoken(image: np.ndarray) -> tuple[str, int]:
    red, green, blue = (int(round(float(v))) for v in np.asarray(image, dtype=float).reshape(-1, 3).mean(axis=0))
    return ROBOTS[(red - 20) // 100], green * 256 + blue


def scene(seed: int = 3) -> tuple[dict[str, np.ndarray], list]:
    """Ground truth and the legitimate messages in arrival order (frame by frame, both robots)."""
    rng = np.random.default_rng(seed)
    route = polyline_route(SQUARE)[:-1]
    truth = {"alpha": route, "bravo": np.roll(route, -150, axis=0)}
    model = PlaceCodeModel.random(rng)
    odometry = {robot: drifting_odometry(poses, rng) for robot, poses in truth.items()}
    codes = {robot: model.codes(poses[::CODE_EVERY], rng) for robot, poses in truth.items()}
    seq = dict.fromkeys(ROBOTS, 0)
    messages = []

    def next_seq(robot: str) -> int:
        seq[robot] += 1
        return seq[robot]

    for frame in range(len(route)):
        for robot in ROBOTS:
            motion = np.eye(4) if frame == 0 else relative_se3(odometry[robot][frame - 1], odometry[robot][frame])
            messages.append(Odometry(robot=robot, seq=next_seq(robot), time_s=frame / 10, frame=frame,
                                     cam_prev_from_cam=motion))
            if frame % CODE_EVERY == 0:
                messages.append(PlaceCode(robot=robot, seq=next_seq(robot), time_s=frame / 10, frame=frame,
                                          code=codes[robot][frame // CODE_EVERY]))
    for robot in ROBOTS:
        last = next_seq(robot)
        messages.append(Heartbeat(robot=robot, seq=last, time_s=100.0, frame=len(route) - 1, last_seq=last, finished=True))
    return truth, messages


def true_estimator(truth):
    def estimate(image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
        (robot_a, frame_a), (robot_b, frame_b) = untoken(image_a), untoken(image_b)
        return relative_se3(truth[robot_a][frame_a], truth[robot_b][frame_b])
    return estimate


def make_node(out: Path, port: int, truth) -> ServerNode:
    config = ServerNodeConfig(transport=TransportConfig.listening(port), out_dir=out, expect_robots=None,
                              server=ServerConfig(anchor="alpha"), request_timeout_s=2.0,
                              loops=LoopWorkerConfig(mode="inline"))  # exact map comparison: loops in line
    return ServerNode(config, true_estimator(truth))


def serve_images(port: int) -> Transport:
    """A session that answers image requests of the legitimate robots with their tokens."""
    images = Transport(TransportConfig.connecting(port))

    def answer(request, key):
        if not isinstance(request, ImageRequest) or request.robot not in ROBOTS:
            return None
        return ImageReply(robot=request.robot, frame=request.frame, image=token(request.robot, request.frame),
                          quality=100)

    images.serve(KEYS.all_robots(Channel.IMAGE), answer)
    assert images.wait_for_peers(1, 10.0)
    return images


def feed(node: ServerNode, messages) -> None:
    for index, message in enumerate(messages):
        node._handle(message, KEYS.for_message(message))
        if index % 64 == 63:
            node._commit()
    node._commit()


def legit_state(server) -> dict:
    """What must not change: the legitimate robots' trajectories, loops and merged poses."""
    loops = [(r.candidate.key, r.status.value, r.reason) for r in server.loops
             if r.candidate.robot_a in ROBOTS and r.candidate.robot_b in ROBOTS]
    merged = {robot: server.common_trajectory(robot) for robot in ROBOTS}
    return {"trajectories": {robot: server.trajectory(robot) for robot in ROBOTS}, "loops": loops, "merged": merged}


def state_difference(a: dict, b: dict) -> dict:
    out = {"loops_equal": a["loops"] == b["loops"]}
    for part in ("trajectories", "merged"):
        diffs = []
        for robot in ROBOTS:
            x, y = a[part][robot], b[part][robot]
            diffs.append(float("inf") if x is None or y is None or x.shape != y.shape else float(np.abs(x - y).max()))
        out[f"{part}_max_abs"] = max(diffs)
    return out


def server_keys() -> list[str]:
    """Keys a fuzz input is delivered on: what the server subscribes to, for fuzz and legit robots."""
    robots = [f"r{i}" for i in range(100)] + list(ROBOTS)
    return [KEYS.robot(robot, channel) for robot in robots for channel in (Channel.ODOM, Channel.CODE, Channel.HEARTBEAT)]


def semantic_input(rng: np.random.Generator) -> bytes:
    """One valid message about a fuzz robot (``r0``..``r9``) with adversarial contents."""
    robot = f"r{int(rng.integers(0, 10))}"
    seq = int(rng.integers(0, 40))  # small: duplicates and gaps are frequent
    frame = int(rng.choice([rng.integers(0, 30), rng.integers(0, 2**32)], p=[0.9, 0.1]))
    kind = int(rng.integers(0, 5))
    if kind == 0:
        vec6 = np.r_[rng.normal(0, rng.choice([0.1, 10.0, 1e5]), 3), rng.normal(0, 1.0, 3)]
        vec6[3:] *= min(1.0, (np.pi - 1e-3) / max(np.linalg.norm(vec6[3:]), 1e-12))
        message = Odometry(robot=robot, seq=seq, time_s=float(rng.uniform(0, 1e6)), frame=frame,
                           cam_prev_from_cam=se3_from_vec6(vec6))
    elif kind == 1:
        dim = int(rng.choice([128, 128, 128, 8, 1, 4096]))
        scale = float(rng.choice([1.0, 1e-30, 1e4, 0.0]))
        code = np.clip(rng.normal(size=dim) * scale, -6e4, 6e4).astype(np.float32)  # float16 range
        message = PlaceCode(robot=robot, seq=seq, time_s=0.0, frame=frame, code=code,
                            encoding=CodeEncoding(int(rng.integers(1, 3))))
    elif kind == 2:
        message = Heartbeat(robot=robot, seq=seq, time_s=0.0, frame=frame, last_seq=int(rng.integers(0, 50)),
                            finished=bool(rng.integers(0, 2)))
    elif kind == 3:  # a map request: held versions the server never sent, or 0
        message = MapRequest(robot=robot, time_s=0.0, held_version=int(rng.choice([0, rng.integers(0, 2**32)])))
    else:  # a batch with keyframe bits (stored with the odometry), frames near the start or far ahead
        count = int(rng.integers(1, 12))
        first = min(frame, 2**32 - 1 - 3 * count)
        frames = first + np.cumsum(rng.integers(1, 4, count)) - 1
        batch_type = CompactOdometryBatch if rng.random() < 0.5 else OdometryBatch  # int16 (the default) or float32
        message = batch_type.of(robot, seq, frames, np.sort(rng.uniform(0, 60.0, count)),
                                   np.stack([se3_from_vec6(np.r_[rng.normal(0, 1.0, 3), rng.normal(0, 0.1, 3)])
                                             for _ in range(count)]), keyframes=rng.random(count) < 0.4)
    return encode(message)


def fuzz_server(node: ServerNode, inputs: int, seed: int) -> dict:
    """``inputs`` inputs (half mutation fuzzer, half :func:`semantic_input`) into the server."""
    keys = server_keys()
    rng = np.random.default_rng(seed + 1)
    mutated = generate_inputs(inputs, seed)
    rejected: Counter[str] = Counter()
    crashes: list[str] = []
    handled = 0
    tick = time.perf_counter()
    for index in range(inputs):
        data = next(mutated)[1] if index % 2 == 0 else semantic_input(rng)
        key = delivery_key(data, keys, rng)
        try:
            message = node.transport._accept(key, data)
            if isinstance(message, MessageError):
                rejected[message.reason] += 1
                continue
            node._handle(message, key)
            handled += 1
            if handled % 64 == 0:
                node._commit()
                node._send_map_updates()  # the map feed, as the server's main loop runs it
        except Exception as err:  # noqa: BLE001 - a crash is what the fuzzer looks for
            crashes.append(f"{type(err).__name__}: {err} (input {data.hex()[:120]})")
    node._commit()
    return {"handled": handled, "rejected": dict(sorted(rejected.items())), "crashes": crashes,
            "us_per_input": round(1e6 * (time.perf_counter() - tick) / inputs, 1)}


def delivery_key(data: bytes, keys: list[str], rng: np.random.Generator) -> str:
    """The key an input arrives on: nine times in ten the one its header names (so that valid
    inputs reach the handlers), else any of the server's keys (so the key check is fuzzed too)."""
    if rng.random() < 0.9:
        try:
            header = decode_header(data)
            channel = CHANNEL_OF_TYPE[header.message_type]
            if channel in (Channel.ODOM, Channel.CODE, Channel.HEARTBEAT):
                return KEYS.robot(header.robot, channel)
        except MessageError:
            pass
    return keys[int(rng.integers(0, len(keys)))]


def fuzz_run(node: ServerNode, port: int, messages: list, half: int, inputs: int, seed: int):
    """The legitimate first half, the fuzz inputs, the legitimate second half, into ``node``."""
    with serve_images(port):
        feed(node, messages[:half])
        fuzz = fuzz_server(node, inputs, seed)
        feed(node, messages[half:])
    state = legit_state(node.map)
    summary = {**node.summary(), "refused": len(node.handler_errors)}
    return state, fuzz, list(node.internal_errors), summary


def run(inputs: int, seed: int) -> dict:
    truth, messages = scene()
    half = len(messages) // 2
    codec = run_fuzz(inputs, seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        port = free_tcp_port()
        reference_node = make_node(tmp / "reference", port, truth)
        with serve_images(port):
            feed(reference_node, messages)
        reference = legit_state(reference_node.map)
        reference_node.map.optimise()  # what the server does when the run ends
        reference_final = legit_state(reference_node.map)
        reference_node.transport.close()
        reference_node.store.close()

        port = free_tcp_port()
        node = make_node(tmp / "fuzzed", port, truth)
        try:
            fuzzed, fuzz, internal_errors, summary = fuzz_run(node, port, messages, half, inputs, seed)
        finally:
            node.transport.close()
            node.store.close()
        with ServerStore(tmp / "fuzzed" / "server.sqlite") as store:
            restored = legit_state(restore_map_server(store, true_estimator(truth), ServerConfig(anchor="alpha")))
    return {
        "inputs": inputs,
        "seed": seed,
        "codec": {"crashes": codec.n_crashes, "accepted": codec.n_accepted, "rejected": codec.rejected,
                  "us_per_input": round(codec.us_per_input, 1), "crash_examples": [vars(c) for c in codec.crashes[:3]]},
        "server": {"crashes": len(fuzz["crashes"]) + len(internal_errors), "handled": fuzz["handled"],
                   "rejected": fuzz["rejected"], "internal_errors": internal_errors[:5], "crash_examples": fuzz["crashes"][:3],
                   "refused_by_the_map": summary["refused"], "us_per_input": fuzz["us_per_input"],
                   "robots_created": len(summary["robots"]), "duplicates": sum(summary["duplicates"].values()),
                   "frame_duplicates": sum(summary["frame_duplicates"].values())},
        "legit_messages": len(messages),
        "legit_loops_verified": sum(status == "verified" for _, status, _ in reference["loops"]),
        "corruption": {"fuzzed_vs_reference": state_difference(reference, fuzzed),
                       "restored_vs_final_reference": state_difference(reference_final, restored)},
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--inputs", type=int, default=100_000, help="fuzz inputs per run (default 100000)")
    parser.add_argument("--seed", type=int, default=0, help="fuzzer seed (default 0)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON only")
    args = parser.parse_args()
    result = run(args.inputs, args.seed)
    ok = (result["codec"]["crashes"] == 0 and result["server"]["crashes"] == 0
          and all(d["loops_equal"] and d["trajectories_max_abs"] <= 1e-9 for d in result["corruption"].values())
          and result["corruption"]["fuzzed_vs_reference"]["merged_max_abs"] <= 1e-9
          and result["corruption"]["restored_vs_final_reference"]["merged_max_abs"] <= 1e-6)
    result["ok"] = ok
    print(json.dumps(result, indent=None if args.json else 1, default=str))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
