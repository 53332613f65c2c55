"""The demo: the multi-robot system end to end on the embedded simulator, in one call.

Stages (:func:`run_demo`):

1. **Scene** (:func:`render_scene`): the robots' stereo sequences in KITTI layout, rendered by
   :mod:`dslam.sim`; by default procedural street-grid routes whose paths overlap, with
   ``route`` a KITTI poses file split between the robots (as the paper splits KITTI 00). A scene
   rendered with the same settings is reused.
2. **Processes** (:func:`run_processes`): the map server and one agent per robot, each a separate
   OS process (``python -m dslam server`` / ``agent``) on a free loopback port, with their logs in
   ``out_dir/logs/``. While they run, a read-only Zenoh client of the server counts each robot's
   odometry messages for the progress bars (the documented keys, as any logger would). When a
   process fails, times out, or the demo is interrupted (Ctrl-C, SIGTERM, SIGHUP), every process
   still running is stopped (SIGTERM to its process group, SIGKILL after a grace period) and the
   failure is reported with the tail of its log (:class:`DemoProcessError`).
3. **Evaluation** (:mod:`dslam.eval.report`) on the files the processes wrote: per-robot raw VO
   ATE, merged-map ATE under one alignment, loops against the ground truth, traffic, bytes per
   loop against Cieslewski et al., Table I.
4. **Figures and report**: fig. 9 (merged map), fig. 10 (traffic), each robot's raw VO, a stereo
   pair of the scene, ``metrics.json`` and ``report.html``.

Layout of ``out_dir``: ``scene/`` (robot_K sequences), ``models/`` (the random pose net when no
trained one ships), ``server/`` and ``agents/rK/`` (the processes' outputs), ``logs/``, then the
report, its figures and ``metrics.json``.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from dslam.comm.policy import CodeGateConfig

__all__ = [
    "DemoConfig",
    "DemoProcessError",
    "ManagedProcess",
    "ProcessGroup",
    "ProcessRun",
    "WeightsChoice",
    "choose_weights",
    "render_scene",
    "run_demo",
    "run_processes",
]

#: The line ``dslam server`` prints once its subscriptions are declared (see :mod:`dslam.cli.node`).
SERVER_READY_LINE = "dslam server: listening on"


@dataclass(frozen=True)
class DemoConfig:
    """Settings of one demo run.

    Scene: ``frames_per_robot`` of ``None`` takes the preset of ``quick`` (120 frames) or of the
    full demo (600 frames); ``overlap`` is the fraction of each grid path shared with another
    robot; ``route`` a KITTI poses file to split among the robots instead of the grid, ``frames``
    its ``(first, stop)`` range; ``size`` the rendered image size (the agents resize to 608x160);
    ``threads`` the renderer's thread count (``None``: all cores).

    Processes: ``fps`` the agents' camera rate, ``realtime`` pace the camera at it (False: as
    fast as possible); ``backend`` / ``precision`` how the agents run their CNNs;
    ``allow_random_weights`` run with random networks when no trained weights ship (the
    numbers then only test the plumbing); ``fixed_n`` a fixed NetVLAD period for every agent
    (``None``: each chooses N online, eqs. 2-4); ``code_gate`` the agents' code gate (``None``: their
    default, :class:`~dslam.comm.policy.CodeGateConfig`); ``camera_height`` the agents' ``--camera-height``
    (``None``: their default, the height the scene states: the VO's road-plane scale); ``image_format`` / ``image_quality`` what the server
    asks for (WebP 20: 3.3 kB an image at 608x160, the loop checks' decisions and accuracy unchanged against uncompressed images on validation, ``docs/comm.md``); ``timeout_s`` the most the processes may take (``None``: a limit from the scene size).

    Live view: ``rerun`` a ``.rrd`` file the server records the map to, ``rerun_serve`` a port on
    127.0.0.1 where it serves the map to Rerun viewers, ``rerun_interval`` how often (seconds;
    ``None``: the server's default) (``dslam server --rerun`` / ``--rerun-serve`` /
    ``--rerun-interval``, ``docs/live.md``); the robots log nothing.
    """

    out_dir: Path
    quick: bool = False
    robots: int = 2
    frames_per_robot: int | None = None
    overlap: float = 0.3
    route: Path | None = None
    frames: tuple[int | None, int | None] | None = None
    size: tuple[int, int] = (608, 160)
    seed: int = 7
    threads: int | None = None
    fps: float = 20.0
    realtime: bool = True
    backend: str = "onnxruntime"
    precision: str = "int8"
    allow_random_weights: bool = False
    fixed_n: int | None = None
    code_gate: CodeGateConfig | None = None
    camera_height: str | None = None
    image_format: str = "webp"
    image_quality: int = 20
    timeout_s: float | None = None
    progress: bool = True
    rerun: Path | None = None
    rerun_serve: int | None = None
    rerun_interval: float | None = None

    def __post_init__(self) -> None:
        if self.robots < 1:
            raise ValueError(f"DemoConfig.robots must be at least 1, got {self.robots}")
        if not self.fps > 0:
            raise ValueError(f"DemoConfig.fps must be positive, got {self.fps}")
        if self.backend not in ("onnxruntime", "torch"):
            raise ValueError(f"DemoConfig.backend must be 'onnxruntime' or 'torch', got {self.backend!r}")
        if self.precision not in ("int8", "fp32"):
            raise ValueError(f"DemoConfig.precision must be 'int8' or 'fp32', got {self.precision!r}")
        if self.backend == "torch" and self.precision != "fp32":
            raise ValueError("the torch backend runs fp32 only: use --precision fp32 (int8 runs on onnxruntime)")
        if self.fixed_n is not None and self.fixed_n < 1:
            raise ValueError(f"DemoConfig.fixed_n must be at least 1, got {self.fixed_n}")
        if self.rerun is not None and Path(self.rerun).suffix != ".rrd":
            raise ValueError(f"DemoConfig.rerun: a Rerun recording ends in .rrd, got {self.rerun}")
        if self.image_format not in ("jpeg", "webp") or not 1 <= self.image_quality <= 100:
            raise ValueError(f"DemoConfig: image format {self.image_format!r} quality {self.image_quality} "
                             "(expected jpeg or webp, quality 1..100)")

    @property
    def n_frames(self) -> int:
        if self.frames_per_robot is not None:
            return self.frames_per_robot
        return 120 if self.quick else 600

    @property
    def robot_ids(self) -> list[str]:
        """The robots' ids on the wire: ``r0``, ``r1``, ... (robot k drives ``scene/robot_k``)."""
        return [f"r{k}" for k in range(self.robots)]

    def process_timeout_s(self, frames_per_robot: int) -> float:
        """The limit on the processes: ``timeout_s``, else 5 minutes plus ten times the camera time."""
        if self.timeout_s is not None:
            return float(self.timeout_s)
        return 300.0 + 10.0 * frames_per_robot / self.fps

    def scene_key(self) -> dict:
        """The settings that decide the rendered scene (a scene with the same key is reused)."""
        return {
            "robots": self.robots,
            "frames_per_robot": None if self.route else self.n_frames,
            "overlap": self.overlap,
            "route": str(self.route) if self.route else "grid",
            "frames": list(self.frames) if self.frames else None,
            "size": list(self.size),
            "seed": self.seed,
        }


# ------------------------------------------------------------------------------------------
# Scene


def render_scene(config: DemoConfig) -> list[Path]:
    """Render (or reuse) the robots' sequences under ``out_dir/scene``; returns the robot folders."""
    from dslam.sim import build_world, grid_routes, kitti_camera, kitti_route, render_robots, split_route

    scene = Path(config.out_dir) / "scene"
    key_file = scene / "demo_scene.json"
    if key_file.is_file() and json.loads(key_file.read_text()) == config.scene_key():
        robots = json.loads((scene / "robots.json").read_text())["robots"]
        folders = [scene / entry["folder"] for entry in robots]
        if all((folder / "poses.txt").is_file() for folder in folders):
            return folders
    if config.route is not None:
        route = kitti_route(config.route)
        world = build_world(route, seed=config.seed)
        if config.frames is not None:
            first, stop = config.frames
            route = route.frames(first or 0, len(route) if stop is None else min(stop, len(route)))
        routes = split_route(route, config.robots, overlap=0.0)
    else:
        routes = grid_routes(config.robots, config.n_frames, overlap=config.overlap, seed=config.seed)
        world = build_world(routes, seed=config.seed)
    camera = kitti_camera(*config.size)
    folders = render_robots(
        world, routes, scene, camera, depth=True, threads=config.threads, progress=config.progress,
        meta={"demo": config.scene_key()},
    )
    key_file.write_text(json.dumps(config.scene_key(), indent=2) + "\n")
    return folders


# ------------------------------------------------------------------------------------------
# Weights


@dataclass(frozen=True)
class WeightsChoice:
    """Which networks the processes run: ``pose_model`` the pose-net file handed to the server
    and the agents (``None``: the shipped one), ``random`` the parts without trained weights."""

    pose_model: Path | None
    random: tuple[str, ...]

    def to_dict(self) -> dict:
        return {"pose_model": "shipped" if self.pose_model is None else str(self.pose_model),
                "random_weights": list(self.random)}


def choose_weights(out_dir: Path, allow_random_weights: bool, seed: int = 0) -> WeightsChoice:
    """The shipped weights, or (with ``allow_random_weights``) random ones for the missing parts.

    The server and the agents must run the same pose net, so a random one is written once to
    ``out_dir/models/random_pose.pt`` (seeded) and handed to all of them. Raises ``ValueError``
    naming the missing weights otherwise.
    """
    from dslam.place.describe import SHIPPED_PLACE_MODEL
    from dslam.vo.cnn import SHIPPED_WEIGHTS

    missing = tuple(name for name, path in (("pose_net", SHIPPED_WEIGHTS), ("place_recognizer", SHIPPED_PLACE_MODEL))
                    if not path.is_file())
    if not missing:
        return WeightsChoice(None, ())
    if not allow_random_weights:
        raise ValueError(
            f"no trained weights ship for {', '.join(missing)} (expected {SHIPPED_WEIGHTS.parent}/): pass "
            "--allow-random-weights to run the demo with random networks (it then tests the system's plumbing "
            "and timing; its poses and loops mean nothing)")
    pose_model = None
    if "pose_net" in missing:
        import torch

        from dslam.models import PoseNet, PoseNetConfig

        pose_model = Path(out_dir) / "models" / "random_pose.pt"
        pose_model.parent.mkdir(parents=True, exist_ok=True)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = PoseNet(PoseNetConfig())
        torch.save({"pose_net": net.state_dict(), "pose_config": asdict(PoseNetConfig())}, pose_model)
    return WeightsChoice(pose_model, missing)


# ------------------------------------------------------------------------------------------
# Processes


class DemoProcessError(RuntimeError):
    """A process of the demo failed or timed out; the message names it and quotes its log."""


@dataclass(eq=False)
class ManagedProcess:
    """One child process: its name (``server``, ``agent r0``), command, log file and handle."""

    name: str
    args: list[str]
    log_path: Path
    popen: subprocess.Popen

    @property
    def pid(self) -> int:
        return self.popen.pid

    def tail(self, lines: int = 25) -> str:
        """The last ``lines`` lines of its log (progress-bar carriage returns folded)."""
        try:
            text = self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return "(no log)"
        rows = [row.rsplit("\r", 1)[-1] for row in text.splitlines()]
        return "\n".join(rows[-lines:]) or "(empty log)"

    def describe_failure(self, what: str) -> str:
        return f"{self.name} {what}; last lines of {self.log_path}:\n{self.tail()}"


class ProcessGroup:
    """Child processes started together and stopped together (a context manager).

    Each child runs in its own session (so a Ctrl-C in the terminal reaches only this process,
    which then stops the children in order) and writes stdout and stderr to its log file.
    :meth:`stop_all` sends SIGTERM to each child's process group, waits ``grace_s`` seconds and
    sends SIGKILL to what is left. Leaving the ``with`` block calls it, whatever the reason;
    inside the block (in the main thread) SIGTERM and SIGHUP raise ``KeyboardInterrupt`` like
    Ctrl-C, so a terminated parent unwinds and stops its children too.
    """

    def __init__(self, env: dict[str, str] | None = None, grace_s: float = 5.0) -> None:
        self.env = dict(os.environ if env is None else env)
        self.grace_s = grace_s
        self.processes: list[ManagedProcess] = []
        self._previous_handlers: dict[int, object] = {}

    def start(self, name: str, args: Sequence[str], log_path: Path) -> ManagedProcess:
        log_path = Path(log_path)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with log_path.open("wb") as log:
            popen = subprocess.Popen(list(args), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=self.env, start_new_session=True)
        process = ManagedProcess(name, list(args), log_path, popen)
        self.processes.append(process)
        return process

    def running(self) -> list[ManagedProcess]:
        return [p for p in self.processes if p.popen.poll() is None]

    def stop(self, process: ManagedProcess) -> None:
        """Stop one child (SIGTERM, SIGKILL after ``grace_s``) and reap it."""
        self._signal(process, signal.SIGTERM)
        try:
            process.popen.wait(timeout=self.grace_s)
        except subprocess.TimeoutExpired:
            self._signal(process, signal.SIGKILL)
            process.popen.wait()

    def stop_all(self) -> None:
        """Stop every child still running (SIGTERM, then SIGKILL after ``grace_s``) and reap all."""
        alive = self.running()
        for process in alive:
            self._signal(process, signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s
        for process in alive:
            try:
                process.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._signal(process, signal.SIGKILL)
                process.popen.wait()
        for process in self.processes:
            process.popen.poll()

    @staticmethod
    def _signal(process: ManagedProcess, signum: int) -> None:
        try:
            os.killpg(process.pid, signum)  # the child leads its own session and process group
        except (ProcessLookupError, PermissionError):
            pass

    @staticmethod
    def _interrupt(signum, _frame) -> None:
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    def __enter__(self) -> "ProcessGroup":
        if threading.current_thread() is threading.main_thread():
            for name in ("SIGTERM", "SIGHUP"):
                signum = getattr(signal, name, None)
                if signum is not None:
                    self._previous_handlers[signum] = signal.signal(signum, self._interrupt)
        return self

    def __exit__(self, *_exc: object) -> None:
        try:
            self.stop_all()
        finally:
            for signum, handler in self._previous_handlers.items():
                signal.signal(signum, handler)
            self._previous_handlers.clear()


class _ProgressMonitor:
    """Frames per robot, counted from the odometry on the documented keys by a read-only Zenoh
    client of the server (it publishes nothing), and which robots have received a map update."""

    def __init__(self, endpoint: str, robots: Sequence[str]) -> None:
        from dslam.comm import KEYS, Channel
        from dslam.comm.transport import Transport, TransportConfig

        self.frames = {robot: 0 for robot in robots}
        self.in_map: set[str] = set()
        self._lock = threading.Lock()
        self.transport = Transport(TransportConfig(mode="client", connect=(endpoint,)))
        self.transport.subscribe(KEYS.all_robots(Channel.ODOM), self._on_odometry)
        self.transport.subscribe(KEYS.all_robots(Channel.MAP), self._on_map)

    def _on_odometry(self, message, key: str) -> None:
        with self._lock:
            frames = getattr(message, "frames", None)  # an OdometryBatch: its last frame
            last = int(frames[-1]) if frames is not None else int(message.frame)
            self.frames[message.robot] = max(self.frames.get(message.robot, 0), last + 1)

    def _on_map(self, message, key: str) -> None:
        with self._lock:
            self.in_map.add(message.robot)

    def snapshot(self) -> tuple[dict[str, int], set[str]]:
        with self._lock:
            return dict(self.frames), set(self.in_map)

    def close(self) -> None:
        self.transport.close()


class _ProgressBars:
    """One tqdm bar per robot (frames done), or one spinner with the elapsed time when no counts come."""

    def __init__(self, robots: Sequence[str], frames: int, counted: bool, enabled: bool) -> None:
        self.bars = {}
        self.spinner = None
        if not enabled:
            return
        from tqdm import tqdm

        if counted:
            self.bars = {robot: tqdm(total=frames, desc=f"robot {robot}", unit="frame", position=k, leave=True)
                         for k, robot in enumerate(robots)}
        else:
            self.spinner = tqdm(desc="server + agents running", bar_format="{desc}: {elapsed}")

    def update(self, frames: dict[str, int], in_map: set[str]) -> None:
        for robot, bar in self.bars.items():
            done = min(frames.get(robot, 0), bar.total)
            if done != bar.n:
                bar.update(done - bar.n)
            if robot in in_map and not bar.postfix:
                bar.set_postfix_str("in the common map")
        if self.spinner is not None:
            self.spinner.refresh()

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        if self.spinner is not None:
            self.spinner.close()


@dataclass
class ProcessRun:
    """What :func:`run_processes` did: the output folders, the port, each process's exit code and
    log and process id, the frames the progress monitor saw per robot; times in seconds from the
    start: the server ready, each robot's first odometry seen, every agent finished, all done
    (``wall_s``)."""

    server_dir: Path
    agent_dirs: dict[str, Path]
    endpoint: str
    exit_codes: dict[str, int] = field(default_factory=dict)
    pids: dict[str, int] = field(default_factory=dict)
    logs: dict[str, str] = field(default_factory=dict)
    frames_seen: dict[str, int] = field(default_factory=dict)
    server_ready_s: float | None = None
    first_frame_s: dict[str, float] = field(default_factory=dict)
    agents_done_s: float | None = None
    wall_s: float = 0.0

    def to_dict(self) -> dict:
        return {"endpoint": self.endpoint, "exit_codes": self.exit_codes, "pids": self.pids, "logs": self.logs,
                "frames_seen_by_monitor": self.frames_seen, "server_ready_s": self.server_ready_s,
                "first_frame_s": self.first_frame_s,
                "agents_done_s": self.agents_done_s, "wall_s": self.wall_s}


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("OMP_NUM_THREADS", "1")  # three or more processes share the cores
    return env


def _wait_ready(server: ManagedProcess, agents: Sequence[ManagedProcess], deadline: float) -> None:
    """Return once the server has printed :data:`SERVER_READY_LINE`; raise if it exits, an agent
    fails meanwhile, or the deadline passes."""
    while SERVER_READY_LINE not in server.log_path.read_text(errors="replace"):
        rc = server.popen.poll()
        if rc is not None:
            raise DemoProcessError(server.describe_failure(f"exited with code {rc} before it was ready"))
        for agent in agents:
            rc = agent.popen.poll()
            if rc is not None and rc != 0:
                raise DemoProcessError(agent.describe_failure(f"exited with code {rc}"))
        if time.monotonic() > deadline:
            raise DemoProcessError(server.describe_failure("was not ready in time"))
        time.sleep(0.1)


def _server_args(config: DemoConfig, weights: WeightsChoice, endpoint: str, out: Path, timeout_s: float,
                 anchor: str) -> list[str]:
    # The anchor is named, not "the first robot heard from": the common frame (and with it the merged
    # map's metric scale, which a Sim(3) graph takes from the anchor) must not depend on start-up timing.
    args = [sys.executable, "-m", "dslam", "server", "--listen", endpoint, "--out", str(out / "server"),
            "--expect-robots", str(config.robots), "--timeout", f"{timeout_s:.0f}", "--anchor", anchor,
            "--image-format", config.image_format, "--image-quality", str(config.image_quality)]
    if weights.pose_model is not None:
        args += ["--pose-model", str(weights.pose_model)]
    if config.rerun is not None:
        args += ["--rerun", str(config.rerun)]
    if config.rerun_serve is not None:
        args += ["--rerun-serve", str(config.rerun_serve)]
    if config.rerun_interval is not None and (config.rerun is not None or config.rerun_serve is not None):
        args += ["--rerun-interval", f"{config.rerun_interval:g}"]
    return args


def _agent_args(config: DemoConfig, weights: WeightsChoice, robot: str, folder: Path, endpoint: str,
                out: Path, timeout_s: float) -> list[str]:
    args = [sys.executable, "-m", "dslam", "agent", "--robot", robot, "--sequence", str(folder), "--connect", endpoint,
            "--out", str(out / "agents" / robot), "--fps", f"{config.fps:g}", "--backend", config.backend,
            "--precision", config.precision, "--server-wait", f"{timeout_s:.0f}",
            "--release-timeout", f"{timeout_s:.0f}"]
    if not config.realtime:
        args.append("--offline")
    if config.fixed_n is not None:
        args += ["--n", str(config.fixed_n)]
    if config.code_gate is not None:
        args += ["--code-distance", f"{config.code_gate.min_distance_m:g}",
                 "--code-rotation", f"{config.code_gate.min_rotation_deg:g}"]
    if weights.pose_model is not None:
        args += ["--pose-model", str(weights.pose_model)]
    if config.camera_height is not None:
        args += ["--camera-height", str(config.camera_height)]
    if weights.random:
        args.append("--allow-random-weights")
    return args


def _start_all(group: ProcessGroup, config: DemoConfig, weights: WeightsChoice, robots: Sequence[str],
               folders: Sequence[Path], out: Path, timeout_s: float, deadline: float,
               attempts: int = 3) -> tuple[ManagedProcess, list[ManagedProcess], str]:
    """Start the server on a free loopback port and the agents at once (they load their models
    while the server loads its own, and wait for it), then wait until the server listens.

    A port taken between choosing and binding it is retried with another one (everything
    restarted). Returns ``(server, agents, endpoint)``.
    """
    from dslam.comm.transport import free_tcp_port, loopback_endpoint

    for attempt in range(attempts):
        endpoint = loopback_endpoint(free_tcp_port())
        server = group.start("server", _server_args(config, weights, endpoint, out, timeout_s, robots[0]),
                             out / "logs" / "server.log")
        agents = [group.start(f"agent {robot}", _agent_args(config, weights, robot, Path(folder), endpoint, out, timeout_s),
                              out / "logs" / f"agent_{robot}.log") for robot, folder in zip(robots, folders)]
        try:
            _wait_ready(server, agents, deadline)
            return server, agents, endpoint
        except DemoProcessError:
            if (attempt == attempts - 1 or server.popen.poll() is None
                    or "address already in use" not in server.tail(200).lower()):
                raise
            for process in (server, *agents):
                group.stop(process)
    raise AssertionError("unreachable")


def _clear_outputs(out: Path) -> None:
    """Remove the previous run's process outputs (``server/``, ``agents/``, ``logs/``): the server
    resumes from a stored map in its folder, and stale trajectories would be evaluated."""
    import shutil

    for name in ("server", "agents", "logs"):
        folder = out / name
        if folder.is_dir():
            shutil.rmtree(folder)


def _watch(group: ProcessGroup, server: ManagedProcess, agents: list[ManagedProcess], monitor: _ProgressMonitor | None,
           bars: _ProgressBars, run: ProcessRun, start: float, deadline: float, timeout_s: float) -> None:
    """Poll the processes until all have exited with 0 (raise on a failure or at the deadline),
    updating the progress bars and the run's timings."""
    everyone = [server, *agents]
    while True:
        frames_now, in_map = monitor.snapshot() if monitor is not None else ({}, set())
        bars.update(frames_now, in_map)
        for robot, done in frames_now.items():
            if done and robot not in run.first_frame_s:
                run.first_frame_s[robot] = round(time.monotonic() - start, 3)
        for process in everyone:
            rc = process.popen.poll()
            if rc is not None and rc != 0:
                raise DemoProcessError(process.describe_failure(f"exited with code {rc}"))
        if run.agents_done_s is None and all(p.popen.poll() == 0 for p in agents):
            run.agents_done_s = round(time.monotonic() - start, 3)
        if all(p.popen.poll() == 0 for p in everyone):
            run.exit_codes = {p.name: int(p.popen.returncode) for p in everyone}
            return
        if time.monotonic() > deadline:
            still = group.running()
            raise DemoProcessError(
                f"the processes did not finish within {timeout_s:.0f} s (still running: "
                f"{', '.join(p.name for p in still)})\n\n"
                + "\n\n".join(p.describe_failure("is still running") for p in still))
        time.sleep(0.25)


def run_processes(config: DemoConfig, folders: Sequence[Path], weights: WeightsChoice) -> ProcessRun:
    """Run the server and one agent per scene folder as OS processes until all have finished.

    The previous run's ``server/``, ``agents/`` and ``logs/`` in ``out_dir`` are removed first.
    Raises :class:`DemoProcessError` (everything stopped first) when a process exits with an
    error, the server is not ready in time, or ``config.process_timeout_s`` passes; a Ctrl-C,
    SIGTERM or SIGHUP stops everything and propagates as ``KeyboardInterrupt``.
    """
    out = Path(config.out_dir)
    robots = config.robot_ids[: len(folders)]
    frames = max(len(list((Path(f) / "image_2").glob("*.png"))) for f in folders)
    timeout_s = config.process_timeout_s(frames)
    _clear_outputs(out)
    start = time.monotonic()
    deadline = start + timeout_s
    run = ProcessRun(out / "server", {robot: out / "agents" / robot for robot in robots}, endpoint="")
    monitor = None
    bars = None
    with ProcessGroup(env=_child_env()) as group:
        try:
            server, agents, run.endpoint = _start_all(group, config, weights, robots, folders, out, timeout_s, deadline)
            run.server_ready_s = round(time.monotonic() - start, 3)
            for process in (server, *agents):
                run.logs[process.name] = str(process.log_path)
                run.pids[process.name] = process.pid
            try:
                monitor = _ProgressMonitor(run.endpoint, robots)
            except Exception as err:  # progress is a convenience: a spinner replaces the counts
                print(f"dslam demo: no frame counts for the progress bars ({err})", file=sys.stderr)
            bars = _ProgressBars(robots, frames, counted=monitor is not None, enabled=config.progress)
            _watch(group, server, agents, monitor, bars, run, start, deadline, timeout_s)
        finally:
            if bars is not None:
                bars.close()
            if monitor is not None:
                run.frames_seen = monitor.snapshot()[0]
                monitor.close()
    run.wall_s = round(time.monotonic() - start, 3)
    return run


# ------------------------------------------------------------------------------------------
# The demo


def _intro_html(metrics: dict) -> str:
    import html

    scene = metrics["scene"]
    weights = metrics["weights"]
    warning = ""
    if weights["random_weights"]:
        warning = (f'<p class="warn"><b>Random weights</b> for {html.escape(", ".join(weights["random_weights"]))}: '
                   "no trained networks ship yet, so this run tests the system's plumbing, traffic and timing; "
                   "its poses, codes and loops mean nothing.</p>")
    route = "street-grid" if scene["route"] == "grid" else f"KITTI poses {scene['route']}"
    run = metrics["run"]
    times = metrics["time_s"]
    return (f"<p>{scene['robots']} robots on a simulated {html.escape(route)} route "
            f"({scene['size'][0]}x{scene['size'][1]} renders, seed {scene['seed']}), each an agent process at "
            f"{run['fps']:g} fps ({html.escape(run['backend'])} {html.escape(run['precision'])}) talking to one server "
            f"process over Zenoh on {html.escape(run['endpoint'])}. Times: scene {times['scene']:.0f} s, processes "
            f"{times['run']:.0f} s, evaluation {times['evaluation']:.0f} s, total {times['total']:.0f} s.</p>{warning}")


def run_demo(config: DemoConfig) -> dict:
    """Run the demo (see the module docstring); returns the metrics also written to ``metrics.json``."""
    from dslam.eval.loops import run_loop_metrics
    from dslam.eval.plots import save_json
    from dslam.eval.report import RobotFiles, RunFiles, evaluate_run, run_metrics, write_report_html

    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    start_total = time.perf_counter()

    start = time.perf_counter()
    folders = render_scene(config)
    times["scene"] = round(time.perf_counter() - start, 3)

    start = time.perf_counter()
    weights = choose_weights(out, config.allow_random_weights, seed=config.seed)
    run = run_processes(config, folders, weights)
    times["run"] = round(time.perf_counter() - start, 3)

    start = time.perf_counter()
    files = RunFiles(tuple(RobotFiles(robot, Path(folder), run.agent_dirs[robot])
                           for robot, folder in zip(config.robot_ids, folders)), run.server_dir)
    evaluation = evaluate_run(files, image_format=config.image_format, image_quality=config.image_quality)
    figures = _write_figures(out, folders, evaluation, files)
    metrics = run_metrics(evaluation)
    metrics.update(run_loop_metrics(files))  # revisit stretches closed, candidate precision / recall, pooled ATE
    times["evaluation"] = round(time.perf_counter() - start, 3)
    times["total"] = round(time.perf_counter() - start_total, 3)
    metrics.update({
        "scene": config.scene_key(),
        "weights": weights.to_dict(),
        "run": {**run.to_dict(), "fps": config.fps, "realtime": config.realtime, "backend": config.backend,
                "precision": config.precision, "image_format": config.image_format,
                "image_quality": config.image_quality},
        "figures": figures,
        "time_s": times,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
    })
    save_json(out / "metrics.json", metrics)
    write_report_html(out / "report.html", metrics, figures, intro=_intro_html(metrics))
    return metrics


def _write_figures(out: Path, folders: Sequence[Path], evaluation, files) -> dict[str, str]:
    """Write the report's figures; returns caption -> file name."""
    from dslam.data.kitti import KittiSequence
    from dslam.data.trajectory import read_kitti_poses
    from dslam.eval.plots import save_stereo_figure
    from dslam.eval.report import save_merged_map_figure, save_single_robot_figure, save_traffic_figure

    figures = {
        "Fig. 9: merged map of all robots with ground truth and inter-robot loops":
            save_merged_map_figure(out / "fig9_merged_map.png", evaluation).name,
        "Fig. 10: traffic over time by message type": save_traffic_figure(out / "fig10_traffic.png", evaluation.traffic).name,
    }
    odometry = {r.robot: read_kitti_poses(r.agent_dir / "odometry.txt").poses for r in files.robots}
    figures["Each robot's raw VO, aligned on its own"] = save_single_robot_figure(
        out / "single_robot_vo.png", evaluation, odometry).name
    sequence = KittiSequence.open(folders[0], load_right=True, load_depth=True)
    frame = sequence.frame(len(sequence) // 2)
    figures["A rendered stereo pair of robot 0 with its depth"] = save_stereo_figure(
        out / "stereo_pair.png", frame.left, frame.right, frame.depth_m).name
    return figures
