"""Protocol-level team robots: what a team's agents send, without cameras or CNNs (tests, benchmarks).

A :class:`ProtocolScene` is K robots driving one square route (robot k starts ``offset_frames``
further on, so they pass each other's places all the time), each with drifting odometry
(:func:`dslam.server.synthetic.drifting_odometry`) and place codes from one shared
:class:`~dslam.server.synthetic.PlaceCodeModel`. A :class:`ProtocolRobot` speaks the agent's
protocol on the camera clock: the resume query, int16 odometry batches
(:class:`~dslam.comm.policy.OdometryBatcher` + :class:`~dslam.comm.policy.OdometryEncoder`), a
float16 place code every ``code_period`` frames, a heartbeat every second, an outbox resent until
acknowledged (:class:`~dslam.comm.policy.Outbox`), images on request, the finished heartbeat and
the wait for the release. It records every acknowledgement it got (time and number).

Images and relative poses: a robot's image of a frame is a *tag* (:func:`tag_image`): its robot
index and frame number written as 16x16-pixel black and white blocks, which survive JPEG; the
host's estimator (:class:`TagEstimator`) reads both tags and returns the true relative pose of
the two frames from the scene. So the map server finds, fetches, verifies and merges loops as it
does with the pose CNN, at no CPU cost, and a map's error comes from the odometry's drift and the
loops found, which is what the fault tests compare.

``python -m dslam.team_robot --robot r1 --team r0 r1 r2 --listen tcp/127.0.0.1:P1 --connect
tcp/127.0.0.1:P0 ...`` runs one team robot as a process (its router, team member and protocol
robot); ``--partition-at F --partition-s S`` cuts its router off for S seconds at frame F.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from pathlib import Path

import numpy as np

from dslam.comm import KEYS, Ack, Heartbeat, ImageFormat, ImageReply, ImageRequest, PlaceCode
from dslam.comm.messages import CodeEncoding
from dslam.comm.policy import OdometryBatcher, OdometryBatcherConfig, OdometryEncoder, Outbox
from dslam.comm.transport import Transport, TransportConfig, TransportError
from dslam.geometry import relative_se3, se3_inverse
from dslam.server.synthetic import PlaceCodeModel, drifting_odometry, polyline_route

__all__ = ["LoopbackTeam", "ProtocolRobot", "ProtocolScene", "TagEstimator", "protocol_node_factory", "read_tag",
           "tag_image"]

log = logging.getLogger(__name__)

SQUARE = np.array([[0.0, 0.0], [60.0, 0.0], [60.0, 60.0], [0.0, 60.0], [0.0, 0.0]])
IMAGE_SIZE = (608, 160)
_BLOCK = 16
_TAG_BITS = 32  # 8 bits robot index, 24 bits frame


class ProtocolScene:
    """K robots on one square route (module docstring); everything drawn from ``seed``.

    ``spread_m``: robot k's route moved ``k * spread_m`` along x (10 km: no robot ever sees another's
    places, so the map server has no loop work: the message path alone). ``truth[k]`` (F, 4, 4):
    robot k's ``world_from_cam``; ``motions[k]`` (F, 4, 4): its odometry
    ``cam_prev_from_cam`` (frame 0: identity); ``codes[k]`` (ceil(F / code_period), 128) float32.
    """

    def __init__(self, robots: int = 3, frames: int = 200, seed: int = 0, code_period: int = 5, step_m: float = 0.5,
                 offset_frames: int = 37, spread_m: float = 0.0) -> None:
        if not 1 <= robots <= 255 or frames < 2 or code_period < 1:
            raise ValueError(f"ProtocolScene: robots 1..255, frames >= 2, code_period >= 1 (got {robots}, {frames}, "
                             f"{code_period})")
        self.robots, self.frames, self.seed, self.code_period = robots, frames, seed, code_period
        rng = np.random.default_rng(seed)
        base = polyline_route(SQUARE, step_m=step_m)[:-1]
        model = PlaceCodeModel.random(rng)
        self.truth, self.motions, self.codes = [], [], []
        for k in range(robots):
            route = np.roll(base, -offset_frames * k, axis=0)
            route = np.concatenate([route] * (frames // len(route) + 1))[:frames].copy()
            route[:, 0, 3] += spread_m * k  # spread_m > 0: each robot in its own place, no loops
            odometry = drifting_odometry(route, rng)
            motions = np.concatenate([np.eye(4)[None], relative_se3(odometry[:-1], odometry[1:])])
            self.truth.append(route)
            self.motions.append(motions)
            self.codes.append(model.codes(route[::code_period], rng))

    @property
    def robot_ids(self) -> list[str]:
        return [f"r{k}" for k in range(self.robots)]

    def index_of(self, robot: str) -> int:
        if robot not in self.robot_ids:
            raise ValueError(f"ProtocolScene: no robot {robot!r} (robots {self.robot_ids})")
        return int(robot[1:])

    def truth_in_common(self, k: int, anchor: int = 0) -> np.ndarray:
        """Robot k's true poses in the anchor robot's first camera frame (the merged map's frame)."""
        return se3_inverse(self.truth[anchor][0]) @ self.truth[k]


def tag_image(robot_index: int, frame: int, base: np.ndarray | None = None) -> np.ndarray:
    """(160, 608, 3) uint8: ``base`` (default mid grey) with the 32 bits of ``robot_index`` (8)
    and ``frame`` (24) written over it as 16x16 black / white blocks, twice (rows 1 and 5 of
    blocks), readable by :func:`read_tag` after lossy compression."""
    if not 0 <= robot_index < 256 or not 0 <= frame < 2**24:
        raise ValueError(f"tag_image: robot index 0..255 and frame 0..2^24-1, got {robot_index}, {frame}")
    width, height = IMAGE_SIZE
    if base is None:
        image = np.full((height, width, 3), 128, np.uint8)
    else:
        if base.shape != (height, width, 3) or base.dtype != np.uint8:
            raise ValueError(f"tag_image: base must be a ({height}, {width}, 3) uint8 image, got {base.shape} {base.dtype}")
        image = base.copy()
    value = (robot_index << 24) | frame
    for copy_row in (1, 5):
        for bit in range(_TAG_BITS):
            y, x = copy_row * _BLOCK, (1 + bit) * _BLOCK
            image[y:y + _BLOCK, x:x + _BLOCK] = 255 if (value >> bit) & 1 else 0
    return image


def read_tag(image: np.ndarray) -> tuple[int, int]:
    """``(robot_index, frame)`` of a :func:`tag_image` (after lossy compression); ``ValueError``
    when the two copies disagree (not a tag)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[:2] != (IMAGE_SIZE[1], IMAGE_SIZE[0]):
        raise ValueError(f"read_tag: expected a {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]} colour image, got shape {image.shape}")
    gray = image.astype(float).mean(axis=2)
    values = []
    for copy_row in (1, 5):
        value = 0
        for bit in range(_TAG_BITS):
            y, x = copy_row * _BLOCK, (1 + bit) * _BLOCK
            block = gray[y + 4:y + _BLOCK - 4, x + 4:x + _BLOCK - 4]  # the block's centre: no ringing
            value |= (1 if block.mean() > 128 else 0) << bit
        values.append(value)
    if values[0] != values[1]:
        raise ValueError("read_tag: the two copies of the tag disagree (not a tag image)")
    return values[0] >> 24, values[0] & 0xFFFFFF


class TagEstimator:
    """``estimate(image_a, image_b) -> a_from_b``: the true relative pose of the two tagged frames."""

    def __init__(self, scene: ProtocolScene) -> None:
        self.scene = scene
        self.calls = 0

    def __call__(self, image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
        (ka, fa), (kb, fb) = read_tag(image_a), read_tag(image_b)
        if ka >= self.scene.robots or kb >= self.scene.robots or fa >= self.scene.frames or fb >= self.scene.frames:
            raise ValueError(f"TagEstimator: tag ({ka}, {fa}) or ({kb}, {fb}) outside the scene")
        self.calls += 1
        return se3_inverse(self.scene.truth[ka][fa]) @ self.scene.truth[kb][fb]


def protocol_node_factory(scene: ProtocolScene, expect_robots: int, anchor: str = "r0"):
    """``make_node(out_dir, transport, replication)`` for :class:`dslam.team.TeamMember`: the ordinary
    server node with the tag estimator, no depth, loops on a worker thread, JPEG images, the heap
    left alone (it shares the robot's process)."""
    from dslam.server.heap import HeapConfig
    from dslam.server.loops import LoopWorkerConfig
    from dslam.server.merge import ServerConfig
    from dslam.server.node import ServerNode, ServerNodeConfig

    def make(out_dir: Path, transport: TransportConfig, replication) -> ServerNode:
        config = ServerNodeConfig(transport=transport, out_dir=out_dir, expect_robots=expect_robots,
                                  server=ServerConfig(anchor=anchor), image_format=ImageFormat.JPEG, image_quality=90,
                                  loops=LoopWorkerConfig(mode="thread"), heap=HeapConfig(enabled=False))
        return ServerNode(config, TagEstimator(scene), replication=replication)

    return make


class ProtocolRobot:
    """Robot ``robot`` of ``scene`` speaking the agent's protocol (module docstring) over a session
    made from ``transport``. :meth:`run` drives the whole route (from the frame the resume answer
    gives) and returns the report; ``at_frame(frame)`` is called before each frame is sent (a
    test's fault hook)."""

    def __init__(self, scene: ProtocolScene, robot: str, transport: TransportConfig, fps: float = 20.0,
                 resend_after_s: float = 1.0, heartbeat_s: float = 1.0, server_wait_s: float = 60.0,
                 release_timeout_s: float = 120.0, at_frame=None, resend_on_new_host: bool = True) -> None:
        self.scene, self.robot, self.index = scene, robot, scene.index_of(robot)
        self.transport_config = transport
        self.fps, self.resend_after_s, self.heartbeat_s = fps, resend_after_s, heartbeat_s
        self.server_wait_s, self.release_timeout_s = server_wait_s, release_timeout_s
        self.at_frame = at_frame
        self.outbox = Outbox()
        self.acked_seq = 0
        self.acks: list[tuple[float, int]] = []  # (UNIX time, acked seq) of every ack that moved it on
        self.sent: dict[int, tuple[str, list[int]]] = {}  # seq -> (kind, frames)
        self.latency_ms: list[float] = []
        self._sent_at: dict[int, float] = {}
        self._lock = threading.Condition()
        self._seq = 0
        self.images_served = 0
        self.transport: Transport | None = None
        self.resend_on_new_host = resend_on_new_host
        self.resent_on_new_host: list[tuple[float, str, int, int]] = []  # (UNIX time, host, term, messages)

    def _on_ack(self, message, key: str) -> None:
        if not isinstance(message, Ack):
            return
        now = time.perf_counter()
        with self._lock:
            if message.acked_seq > self.acked_seq:
                for seq in range(self.acked_seq + 1, message.acked_seq + 1):
                    sent = self._sent_at.pop(seq, None)
                    if sent is not None:
                        self.latency_ms.append(1e3 * (now - sent))
                self.acked_seq = message.acked_seq
                self.acks.append((time.time(), message.acked_seq))
                self._lock.notify_all()
        self.outbox.acknowledge(message.acked_seq)

    def _serve_image(self, request, key: str):
        if not isinstance(request, ImageRequest) or not 0 <= request.frame < self.scene.frames:
            return None
        self.images_served += 1
        return ImageReply(robot=self.robot, frame=request.frame, image=tag_image(self.index, request.frame),
                          image_format=request.image_format, quality=request.quality)

    def _send(self, message, kind: str, frames: list[int]) -> None:
        assert self.transport is not None
        with self._lock:
            self.sent[message.seq] = (kind, frames)
            self._sent_at[message.seq] = time.perf_counter()
        self.outbox.add(message, time.monotonic())
        self.transport.publish(message)

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _open(self) -> Transport:
        """The session; a client whose router is not reachable yet fails at open (Zenoh), so try
        again until ``server_wait_s``."""
        deadline = time.monotonic() + self.server_wait_s
        while True:
            try:
                return Transport(self.transport_config)
            except TransportError as err:
                if time.monotonic() >= deadline:
                    raise
                log.info("robot %s: %s; trying again", self.robot, err)
                time.sleep(0.5)

    def _resume(self) -> Heartbeat:
        assert self.transport is not None
        key = KEYS.heartbeat(self.robot)
        deadline = time.monotonic() + self.server_wait_s
        ask = Heartbeat(robot=self.robot, time_s=time.time() % 1e6, frame=0, last_seq=0)
        while time.monotonic() < deadline:
            if self.transport.wait_for_queryable(key, timeout_s=1.0):
                reply = self.transport.request(key, ask, timeout_s=5.0, expect=Heartbeat)
                if reply is not None:
                    return reply
            time.sleep(0.2)
        raise RuntimeError(f"robot {self.robot}: no host answered the resume query within {self.server_wait_s:.0f} s")

    def run(self) -> dict:
        scene, robot, k = self.scene, self.robot, self.index
        period_s = 1.0 / self.fps
        with self._open() as transport:
            self.transport = transport
            transport.subscribe(KEYS.ack(robot), self._on_ack)
            transport.serve(KEYS.image(robot), self._serve_image)
            started = time.time()
            resume = self._resume()
            self._seq = resume.last_seq
            self.acked_seq = resume.last_seq
            start = min(resume.frame, scene.frames - 1)
            batcher, encoder = OdometryBatcher(OdometryBatcherConfig()), OdometryEncoder()
            clock0 = time.perf_counter()
            next_beat = time.monotonic() + self.heartbeat_s

            def send_batch(batch) -> None:
                if batch is not None and len(batch):
                    self._send(encoder.batch(robot, self._next_seq(), batch), "odometry", list(batch.frames))

            for frame in range(start, scene.frames):
                wait = clock0 + (frame - start) * period_s - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                if self.at_frame is not None:
                    self.at_frame(frame)
                if frame > start or frame == 0:  # a resumed run's first frame is on the host already
                    for batch in batcher.add(frame, frame * period_s, scene.motions[k][frame], time.monotonic()):
                        send_batch(batch)
                send_batch(batcher.due(time.monotonic()))
                if frame % scene.code_period == 0:
                    self._send(PlaceCode(robot=robot, seq=self._next_seq(), time_s=frame * period_s, frame=frame,
                                         code=scene.codes[k][frame // scene.code_period], encoding=CodeEncoding.FLOAT16),
                               "code", [frame])
                if time.monotonic() >= next_beat:
                    next_beat += self.heartbeat_s
                    self._resend_if_stalled(transport)
                    transport.publish(Heartbeat(robot=robot, time_s=time.time() % 1e6, frame=frame, last_seq=self._seq))
            send_batch(batcher.flush())
            final = Heartbeat(robot=robot, seq=self._next_seq(), time_s=time.time() % 1e6, frame=scene.frames - 1,
                              last_seq=self._seq, finished=True)
            self.outbox.add(final, time.monotonic())
            transport.publish(final)
            released = self._wait_release(final.seq)
            self.transport = None
        return self.report(started, start, released)

    def on_new_host(self, host: str, term: int) -> None:
        """The team has a new map host (:class:`dslam.team.TeamMember`'s ``on_new_host``): send it
        every unacknowledged message at once, once its server node's subscription has reached this
        robot's router (at most ``resend_after_s`` of waiting), instead of at the next stalled
        heartbeat. With ``resend_on_new_host`` off, nothing (the stall-based resend alone)."""
        transport = self.transport
        if not self.resend_on_new_host or transport is None or transport.closed:
            return
        transport.wait_for_subscribers(KEYS.odom(self.robot), timeout_s=self.resend_after_s)
        due = self.outbox.due(time.monotonic(), 0.0)
        for message in due:
            transport.publish(message)
        self.resent_on_new_host.append((time.time(), host, term, len(due)))
        log.info("robot %s: new host %s (term %d): %d unacknowledged messages sent again", self.robot, host, term,
                 len(due))

    def _resend_if_stalled(self, transport: Transport) -> None:
        """Send again what is older than ``resend_after_s`` and unacknowledged, but only when no
        acknowledgement has moved on for ``resend_after_s``: a host that acknowledges, however late,
        is working through its backlog, and resending everything it has not reached yet would only
        lengthen its queue (measured: 28,000 resends a robot in 5 minutes against a loaded host)."""
        last_ack = self.acks[-1][0] if self.acks else 0.0
        if time.time() - last_ack < self.resend_after_s:
            return
        for message in self.outbox.due(time.monotonic(), self.resend_after_s):
            transport.publish(message)

    def _wait_release(self, final_seq: int) -> bool:
        deadline = time.monotonic() + self.release_timeout_s
        with self._lock:
            while self.acked_seq < final_seq:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                if not self._lock.wait(timeout=min(remaining, self.resend_after_s)):
                    self._resend_if_stalled(self.transport)
        return True

    def acked_frames(self, up_to_seq: int | None = None) -> dict[str, list[int]]:
        """Frames of the odometry and codes in messages acknowledged (up to ``up_to_seq``)."""
        limit = self.acked_seq if up_to_seq is None else up_to_seq
        out: dict[str, set[int]] = {"odometry": set(), "code": set()}
        for seq, (kind, frames) in self.sent.items():
            if seq <= limit:
                out[kind].update(frames)
        return {kind: sorted(frames) for kind, frames in out.items()}

    def report(self, started: float, start_frame: int, released: bool) -> dict:
        latency = np.asarray(self.latency_ms)
        gaps = np.diff([started] + [t for t, _ in self.acks]) if self.acks else np.zeros(0)
        return {
            "robot": self.robot, "start_frame": start_frame, "released": released, "last_seq": self._seq,
            "acked_seq": self.acked_seq, "unacknowledged": len(self.outbox), "resent": self.outbox.resent,
            "images_served": self.images_served, "acks": self.acks,
            "sent": {str(seq): [kind, frames] for seq, (kind, frames) in self.sent.items()},
            "latency_ms": {q: (float(np.percentile(latency, p)) if latency.size else None)
                           for q, p in (("p50", 50), ("p95", 95), ("p99", 99), ("max", 100))},
            "latency_samples_ms": [round(float(v), 2) for v in latency],
            "longest_ack_gap_s": float(gaps.max()) if gaps.size else None,
            "resent_on_new_host": self.resent_on_new_host,
        }


class LoopbackTeam:
    """Team robots as ``python -m dslam.team_robot`` processes on loopback ports, each with its
    router connected to the others' (the fault tests and ``benchmarks/bench_team_faults.py``).

    ``team``: the robot ids in election order; ``root``: their output folders and logs;
    ``credentials``: each robot's team credentials (then every link is mutual TLS); ``robot_args``:
    arguments every robot gets (``--frames``, ``--fps``, ``--team-timeout``, ...)."""

    def __init__(self, root: Path, team: tuple[str, ...], robot_args: tuple[str, ...] = (),
                 credentials: dict | None = None) -> None:
        import os

        from dslam.comm.transport import free_tcp_port

        self.root, self.team, self.robot_args, self.credentials = Path(root), tuple(team), tuple(robot_args), credentials
        self.scheme = "tcp" if credentials is None else "tls"
        self.ports = [free_tcp_port() for _ in self.team]
        self.processes: dict = {}
        self.env = {**os.environ, "OMP_NUM_THREADS": "1"}
        self.cwd = Path(__file__).resolve().parents[2]

    def args(self, robot: str, *extra: str) -> list[str]:
        i = self.team.index(robot)
        connect = [a for j, port in enumerate(self.ports) if j != i
                   for a in ("--connect", f"{self.scheme}/127.0.0.1:{port}")]
        login = ("--credentials", str(self.credentials[robot])) if self.credentials is not None else ()
        return [sys.executable, "-m", "dslam.team_robot", "--robot", robot, "--team", *self.team,
                "--listen", f"{self.scheme}/127.0.0.1:{self.ports[i]}", *connect, "--out", str(self.root / robot),
                *login, *self.robot_args, *extra]

    def start(self, robot: str, *extra: str, log_name: str | None = None) -> None:
        import subprocess

        log = open(self.root / (log_name or f"{robot}.log"), "w")
        self.processes[robot] = subprocess.Popen(self.args(robot, *extra), stdout=log, stderr=subprocess.STDOUT,
                                                 cwd=self.cwd, env=self.env)

    def kill(self, robot: str) -> float:
        """SIGKILL ``robot``'s process; returns the UNIX time of the kill."""
        import signal

        at = time.time()
        self.processes[robot].send_signal(signal.SIGKILL)
        self.processes[robot].wait()
        return at

    def wait(self, timeout_s: float) -> dict[str, int]:
        """Every process's exit code, killing those still running after ``timeout_s`` in all."""
        import subprocess

        deadline = time.monotonic() + timeout_s
        codes = {}
        for robot, process in self.processes.items():
            try:
                codes[robot] = process.wait(timeout=max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                process.kill()
                codes[robot] = process.wait()
        return codes

    def stop(self) -> None:
        for process in self.processes.values():
            if process.poll() is None:
                process.kill()
                process.wait()

    def log(self, name: str) -> str:
        """A log file's text ('' while it does not exist)."""
        path = self.root / name
        return path.read_text() if path.is_file() else ""


def main(argv: list[str] | None = None) -> int:
    from dslam.team import TeamConfig, TeamMember, TeamRouter

    parser = argparse.ArgumentParser(description="one protocol-level team robot (router, team member, robot)")
    parser.add_argument("--robot", required=True)
    parser.add_argument("--team", nargs="+", metavar="ID",
                        help="the team, in election order (without it: a plain robot, a client of --connect, for a "
                             "dedicated server such as 'dslam server' with --pose-model)")
    parser.add_argument("--robots", type=int, help="without --team: robots in the scene (default: the robot's index + 1)")
    parser.add_argument("--listen", help="with --team: this robot's router endpoint")
    parser.add_argument("--connect", action="append", default=[],
                        help="with --team: another router's endpoint; without: the router or server to connect to "
                             "(repeatable)")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--fps", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--team-timeout", type=float, default=2.0, help="T: a member unheard this long is lost")
    parser.add_argument("--spread-m", type=float, default=0.0,
                        help="move robot k's route k * M metres away (10000: no loops, the message path alone)")
    parser.add_argument("--partition-at", type=int, metavar="FRAME", help="cut this robot's router off at FRAME")
    parser.add_argument("--partition-s", type=float, default=5.0, help="... for this many seconds (default 5)")
    parser.add_argument("--no-resend-on-new-host", action="store_true",
                        help="with --team: resend only when acknowledgements stall, not at once when a new host is heard")
    parser.add_argument("--credentials", type=Path,
                        help="with --team: this robot's team credentials (dslam credentials --team): mutual TLS on "
                             "tls/ endpoints, the team's access control on its router")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.team is None:
        return _plain_robot(args)
    if args.listen is None:
        parser.error("--team needs --listen (this robot's router)")
    scene = ProtocolScene(robots=len(args.team), frames=args.frames, seed=args.seed, spread_m=args.spread_m)
    router_extra, local_extra = {}, {}
    if args.credentials is not None:
        from dslam.comm.team_auth import load_team_credentials, team_client_settings, team_router_settings

        credentials = load_team_credentials(args.credentials)
        if credentials.user != args.robot or set(credentials.team) != set(args.team):
            parser.error(f"--credentials {args.credentials}: {credentials.user!r} of {list(credentials.team)}, not "
                         f"{args.robot!r} of {args.team}")
        router_extra, local_extra = team_router_settings(credentials), team_client_settings(credentials)
    local = TransportConfig(mode="client", connect=(args.listen,), extra=local_extra)
    router = [TeamRouter((args.listen,), tuple(args.connect), extra=router_extra)]
    robot_ref: list[ProtocolRobot] = []
    member = TeamMember(TeamConfig(robot=args.robot, members=tuple(args.team), out_dir=args.out,
                                   timeout_s=args.team_timeout),
                        local,
                        protocol_node_factory(scene, expect_robots=len(args.team)),
                        on_new_host=lambda host, term: robot_ref[0].on_new_host(host, term) if robot_ref else None).start()
    partition = {}

    def at_frame(frame: int) -> None:
        if args.partition_at is not None and frame == args.partition_at and not partition:
            partition["start"] = time.time()
            router[0].close()

            def mend() -> None:
                time.sleep(args.partition_s)
                router[0] = TeamRouter((args.listen,), tuple(args.connect), extra=router_extra)
                partition["end"] = time.time()

            threading.Thread(target=mend, daemon=True).start()

    robot = ProtocolRobot(scene, args.robot, local, fps=args.fps, at_frame=at_frame,
                          resend_on_new_host=not args.no_resend_on_new_host)
    robot_ref.append(robot)
    try:
        report = robot.run()
    finally:
        member.stop()
        router[0].close()
    report["partition"] = partition or None
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "robot.json").write_text(json.dumps(report, default=float))
    print(json.dumps({k: report[k] for k in ("robot", "released", "acked_seq", "resent", "latency_ms")}), flush=True)
    return 0 if report["released"] else 1


def _plain_robot(args: argparse.Namespace) -> int:
    """A protocol robot alone, a client of ``--connect`` (a router, or a listening server)."""
    if not args.connect:
        raise SystemExit("team_robot: without --team, --connect names the router or server to reach")
    scene = ProtocolScene(robots=args.robots or int(args.robot[1:]) + 1, frames=args.frames, seed=args.seed,
                          spread_m=args.spread_m)
    robot = ProtocolRobot(scene, args.robot, TransportConfig(mode="client", connect=tuple(args.connect)), fps=args.fps)
    report = robot.run()
    report["partition"] = None
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "robot.json").write_text(json.dumps(report, default=float))
    print(json.dumps({k: report[k] for k in ("robot", "released", "acked_seq", "resent", "latency_ms")}), flush=True)
    return 0 if report["released"] else 1


if __name__ == "__main__":
    sys.exit(main())
