"""One robot as a process: the per-robot pipeline publishing over Zenoh, images served on request.

An :class:`Agent` runs :class:`dslam.runtime.pipeline.Pipeline` over its camera (a sequence in
KITTI layout, paced at the camera rate) and sends what the paper's robots send:

* its VO result of every frame (the relative pose ``cam_prev_from_cam``), several consecutive
  frames to one :class:`~dslam.comm.CompactOdometryBatch` (int16 motions, 0.5 mm / 1e-5 rad
  steps with the rounding fed forward, :class:`~dslam.comm.policy.OdometryEncoder`; at most 10
  frames or 0.5 s, 158 bytes for 10 frames against 329 as float32 :class:`~dslam.comm.OdometryBatch`
  with ``odometry_encoding="float32"`` and 560 as single :class:`~dslam.comm.Odometry`;
  :class:`~dslam.comm.policy.OdometryBatcher`) on ``dslam/robot/<id>/odom``;
* the place codes the pipeline makes (every N frames), but only when the robot has moved on
  since the last code it sent: 4 m or 10 degrees by its own odometry
  (:class:`~dslam.comm.policy.CodeGate`), as :class:`~dslam.comm.PlaceCode` (128-D int8 by
  default, 166 bytes; float16, 290 bytes, on request) on ``dslam/robot/<id>/code``;
* a :class:`~dslam.comm.Heartbeat` every ``heartbeat_s`` (the last sequence number sent);
* on request only: the left image of a frame at 608x160 (JPEG or WebP, as the request asks),
  answered by a queryable on ``dslam/robot/<id>/image``.

It listens to its acknowledgements (``dslam/robot/<id>/ack``) and map updates
(``dslam/map/<id>``): where the server has placed it in the common frame. It keeps its **map
view** (:class:`~dslam.comm.mapview.MapView`: ``world_from_origin`` and the corrected pose of
every keyframe the server sent) and applies each :class:`~dslam.comm.MapDelta` on top of the
version it holds; a delta built on another version (one was lost, or the robot restarted and
holds nothing) is not applied, and the robot asks for a full update with a
:class:`~dslam.comm.MapRequest` on its heartbeat key, at most once per ``heartbeat_s``, until
one arrives. The view it ends with is written to ``map_update.json``.

Every data message goes through an outbox until the server acknowledges it (the server
acknowledges only what it has committed to its store). Zenoh drops what is published while the
link or the server is down, so every ``resend_after_s`` the messages still unacknowledged are
sent again, until they are acknowledged (after a reconnect, or a server restart that restored
its store); the server drops the duplicates by sequence number.

After its resume query (below) the agent **joins**: it tells the server its camera with a
:class:`~dslam.comm.Join` (the intrinsics of the 608x160 images it sends on request, scaled from
its sequence's calibration, and the calibration's stereo baseline), a query on its heartbeat key
that the server answers with the join it stored, after committing it. Until that answer comes the
agent asks again at every heartbeat; it joins again whenever a Zenoh peer it had not seen at its
last join appears (a restarted server: a new session id). A server that cannot read joins (wire
version 3 or older) answers with an error reply naming the reason; the agent then stops asking,
and that server verifies this robot's loops with the pose net alone, as before.

Before its camera starts, the agent asks the server where it stands (:meth:`Agent.resume_point`):
a new robot starts at frame 0; a robot restarted after a crash (its outbox lost with it) gets
the highest sequence number the server has and the frame to replay from, numbers on from there
and plays its camera again from that frame (the server drops the odometry and codes of frames it
already has). Its ``odometry.txt`` then starts at that frame (``start_frame`` in ``agent.json``).
At the end of the sequence the agent sends a finished
heartbeat and keeps answering image requests until the server acknowledges it (see
:mod:`dslam.server.node`), or ``release_timeout_s`` passes.
"""
from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dslam.comm import (
    KEYS,
    Ack,
    CodeEncoding,
    Heartbeat,
    ImageReply,
    ImageRequest,
    Join,
    MapDelta,
    MapRequest,
    MapUpdate,
    Message,
    Odometry,
    OdometryBatch,
    PlaceCode,
)
from dslam.comm.mapview import MapView
from dslam.comm.messages import COMPACT_MAX_SPAN_S
from dslam.comm.policy import (CodeGate, CodeGateConfig, OdometryBatcher, OdometryBatcherConfig, OdometryEncoder,
                               Outbox, PendingBatch)
from dslam.comm.transport import Transport, TransportConfig
from dslam.vo import DEFAULT_REFINE_ABOVE_DEG

__all__ = ["Agent", "AgentConfig"]

log = logging.getLogger(__name__)

#: Serialises :func:`~dslam.runtime.stages.build_stages` between agents of one process (tests, benchmarks).
_BUILD_LOCK = threading.Lock()


@dataclass(frozen=True)
class AgentConfig:
    """Settings of one robot.

    ``robot``: its id (``[a-z0-9_-]{1,32}``). ``sequence``: its camera (KITTI layout).
    ``transport``: Zenoh endpoints (default: connect to ``tcp/127.0.0.1:7447``, scouting off).
    ``fps``: camera rate; ``realtime``: pace the camera (False: as fast as possible).
    ``frames``: frames to run (default: the whole sequence). ``encoder``: place encoder preset.
    ``backend`` / ``precision``: how the CNNs run (ONNX Runtime int8 by default).
    ``pose_model`` / ``place_model``: model files (default: the shipped ones).
    ``allow_random_weights``: run even when no trained weights ship (timing tests only).
    ``fixed_n``: NetVLAD period (default: chosen online by eqs. 2-4). ``n_max``: the largest period
    the online choice may take (when the VO barely keeps up with the camera, eqs. 2-3 ask for a
    huge N, and when it cannot keep up at all the scheduler goes to ``n_max``): 6 frames, because
    a KITTI-like drive moves about 1 m a frame and the place radius is 6 m (at 16, the session-6
    value, a loaded machine's robots sent a code every ~16 m and the KITTI 00 split found 3-4
    inter-robot loops instead of 9).
    ``code_encoding``: int8 (default, 166 bytes a 128-D code, reconstructed to cosine 0.99999 of
    the float code; recall measured unchanged, ``docs/comm.md``, "Data efficiency") or float16
    (290 bytes). ``code_gate``: when a code is
    sent (default: 4 m or 10 degrees since the last code sent, :class:`~dslam.comm.policy.CodeGateConfig`;
    ``CodeGateConfig(0, 0)`` sends every code the pipeline makes). ``odometry_batch``: how
    odometry is batched (default 10 frames or 0.5 s; ``max_frames=1`` sends one
    :class:`~dslam.comm.Odometry` per frame, the protocol before). ``server_wait_s``: how long to wait for the server
    before starting. ``resend_after_s``: resend unacknowledged messages older than this.
    ``release_timeout_s``: after the last frame, how long to wait for the server to let go.
    ``out_dir``: where the agent writes its trajectory, pipeline report and traffic.
    ``refine_above_deg``: motions turning more than this are estimated again on a de-rotated
    image (:func:`dslam.runtime.stages.refined_stages`, as ``dslam vo run`` does); ``None``: never.
    ``vo``: ``"keyframe"`` (default: every frame tracked against a keyframe by direct alignment
    with the depth net's depth, :mod:`dslam.vo.keyframe`, as ``dslam vo run`` does) or
    ``"posenet"`` (the pose net alone, for comparison); :func:`dslam.runtime.stages.vo_stages`.
    ``depth_model``: the depth-net file (default: the shipped one). ``camera_height``: the keyframe
    VO's road-plane metric scale (:func:`dslam.vo.robot.ground_config_for`: ``"auto"``, the height
    the sequence states, by default; ``None``: off; or metres).
    """

    robot: str
    sequence: Path
    transport: TransportConfig = field(default_factory=lambda: TransportConfig.connecting(7447))
    fps: float = 20.0
    realtime: bool = True
    frames: int | None = None
    encoder: str = "light_vgg"
    backend: str = "onnxruntime"
    precision: str = "int8"
    pose_model: Path | None = None
    place_model: Path | None = None
    allow_random_weights: bool = False
    fixed_n: int | None = None
    n_max: int = 6
    code_encoding: CodeEncoding = CodeEncoding.INT8
    code_gate: CodeGateConfig = CodeGateConfig()
    odometry_batch: OdometryBatcherConfig = OdometryBatcherConfig()
    odometry_encoding: str = "int16"
    heartbeat_s: float = 1.0
    server_wait_s: float = 30.0
    resend_after_s: float = 3.0
    release_timeout_s: float = 120.0
    out_dir: Path | None = None
    refine_above_deg: float | None = DEFAULT_REFINE_ABOVE_DEG
    vo: str = "keyframe"
    depth_model: Path | None = None
    camera_height: str | float | None = "auto"


def pipeline_figures(report) -> dict:
    """Table I of one run: median and p95 of T0..T3 (ms), T_f, the final N, late frames, VO latency,
    keyframes (their depth-CNN job times) and bridged frames (the first 20 with their reasons)."""
    figures: dict = {}
    for stage, stats in report.stage_stats().items():
        figures[f"{stage.value}_ms"] = None if stats is None else stats.median_ms
        figures[f"{stage.value}_p95_ms"] = None if stats is None else stats.p95_ms
    latency = report.vo_latency_ms[np.isfinite(report.vo_latency_ms)]
    figures.update({
        "Tf_ms": report.frame_period_ms,
        "N": report.final_n,
        "N_changes": len(report.changes),
        "late_frames": len(report.late_frames),
        "codes": int(len(report.code_frames)),
        "vo_latency_median_ms": float(np.median(latency)) if latency.size else None,
        "vo_latency_p95_ms": float(np.percentile(latency, 95)) if latency.size else None,
        "cpu_use": report.cpu_use,
        "wall_s": report.wall_s,
        "keyframes": len(report.keyframes),
        "keyframe_rate": len(report.keyframes) / report.frames if report.frames else 0.0,
        "bridged_frames": len(report.bridged),
        "bridged": [{"frame": frame, "reason": reason} for frame, reason in report.bridged[:20]],
    })
    depth_ms = report.job_times_ms("depth_cnn")
    figures["depth_cnn_ms"] = float(np.median(depth_ms)) if depth_ms else None
    figures["depth_cnn_p95_ms"] = float(np.percentile(depth_ms, 95)) if depth_ms else None
    return figures


def _ground_summary(host_vo) -> dict | None:
    """The keyframe VO's road-plane scale (:meth:`dslam.vo.ground.GroundScale.summary`), or None."""
    ground = getattr(getattr(host_vo, "tracker", None), "ground", None)
    return None if ground is None else ground.summary()


@dataclass(frozen=True, eq=False)
class _OffsetSource:
    """Frames ``start, start + 1, ...`` of ``source`` as frames ``0, 1, ...`` (a resumed run)."""

    source: object  # dslam.runtime.sources.SequenceSource
    start: int

    def __len__(self) -> int:
        return len(self.source) - self.start

    def read(self, index: int) -> np.ndarray:
        return self.source.read(self.start + index)


class Agent:
    """One robot: pipeline + transport. :meth:`run` blocks until the run is over."""

    def __init__(self, config: AgentConfig) -> None:
        from dslam.data.kitti import NETWORK_INPUT_SIZE
        from dslam.data.sequence import open_sequence

        self.config = config
        self.sequence = open_sequence(config.sequence, load_right=False, size=NETWORK_INPUT_SIZE)
        self._seq = 0
        self._seq_lock = threading.Lock()
        self.outbox = Outbox()
        self.acked_seq = 0
        self.map_view = MapView()
        self._map_lock = threading.Lock()
        self._map_wanted = False  # a delta did not apply: ask for a full update
        self._map_asked_s = -float("inf")
        self.map_counts = {"applied": 0, "full": 0, "gaps": 0, "requests": 0}
        self.images_served = 0
        self._acked = threading.Condition()
        self.transport: Transport | None = None
        self.start_frame = 0
        self.code_gate = CodeGate(config.code_gate)
        self.batcher = OdometryBatcher(config.odometry_batch)
        if config.odometry_encoding not in ("int16", "float32"):
            raise ValueError(f"AgentConfig.odometry_encoding: expected 'int16' or 'float32', got {config.odometry_encoding!r}")
        if config.odometry_encoding == "int16" and config.odometry_batch.max_span_s > COMPACT_MAX_SPAN_S:
            raise ValueError(f"AgentConfig.odometry_batch.max_span_s: {config.odometry_batch.max_span_s} s beyond the "
                             f"{COMPACT_MAX_SPAN_S} s of an int16 (compact) batch")
        self.odometry_encoder = OdometryEncoder()
        self._batch_lock = threading.Lock()  # the pipeline's thread adds, the heartbeat thread flushes late batches
        self.sent_counts = {"odometry_frames": 0, "odometry_messages": 0, "codes": 0, "codes_skipped": 0}
        self.code_frames_sent: list[int] = []
        #: the camera of the images it serves (608x160), told to the server by the join
        self.camera = self.sequence.camera
        self._join_lock = threading.Lock()
        self._join_wanted = True
        self._join_peers: set[str] = set()  # the Zenoh peers at the last answered join
        self.join_counts = {"asked": 0, "answered": 0, "refused": 0}
        self.join_refusal: str | None = None

    # -- messages ---------------------------------------------------------------------------

    def _next_seq(self) -> int:
        with self._seq_lock:
            self._seq += 1
            return self._seq

    def on_new_host(self, host: str, term: int) -> None:
        """A team's new map host (``dslam agent --team``: :class:`dslam.team.TeamMember`'s
        ``on_new_host``): send it every unacknowledged message at once, once its server's
        subscription has reached this robot's router (at most ``resend_after_s`` of waiting),
        instead of when they are ``resend_after_s`` old."""
        transport = self.transport
        if transport is None or transport.closed:
            return
        transport.wait_for_subscribers(KEYS.odom(self.config.robot), timeout_s=self.config.resend_after_s)
        due = self.outbox.due(time.monotonic(), 0.0)
        for message in due:
            transport.publish(message)
        log.info("agent %s: new host %s (term %d): %d unacknowledged messages sent again", self.config.robot, host,
                 term, len(due))

    def _send(self, message: Message, keep: bool = True) -> None:
        assert self.transport is not None
        self.transport.publish(message)
        if keep:
            self.outbox.add(message, time.monotonic())

    def _send_odometry(self, batch: PendingBatch | None) -> None:
        """One batch (or, with ``max_frames`` 1, one :class:`Odometry`) with its own sequence number;
        call with ``_batch_lock`` held, so that batches are numbered in frame order."""
        if batch is None or not len(batch):
            return
        robot = self.config.robot
        if self.config.odometry_batch.max_frames == 1 and len(batch) == 1:
            message: Message = Odometry(robot=robot, seq=self._next_seq(), time_s=batch.times_s[0], frame=batch.frames[0],
                                        cam_prev_from_cam=batch.cam_prev_from_cam[0])
        elif self.config.odometry_encoding == "int16":
            message = self.odometry_encoder.batch(robot, self._next_seq(), batch)
        else:
            message = OdometryBatch.of(robot, self._next_seq(), batch.frames, batch.times_s, np.stack(batch.cam_prev_from_cam),
                                       keyframes=batch.keyframes)
        self.sent_counts["odometry_frames"] += len(batch)
        self.sent_counts["odometry_messages"] += 1
        self._send(message)

    def _flush_odometry(self, now_s: float | None = None) -> None:
        """Send the batch being gathered: all of it (``now_s`` None), or only if it waited too long."""
        with self._batch_lock:
            self._send_odometry(self.batcher.flush() if now_s is None else self.batcher.due(now_s))

    def _send_codes(self, decided, period_s: float) -> None:
        for frame, code in decided:
            self.sent_counts["codes"] += 1
            self.code_frames_sent.append(frame)
            self._send(PlaceCode(robot=self.config.robot, seq=self._next_seq(), time_s=frame * period_s, frame=frame,
                                 code=code, encoding=self.config.code_encoding))
        self.sent_counts["codes_skipped"] = self.code_gate.skipped

    def _on_ack(self, message: Message, key: str) -> None:
        if isinstance(message, Ack):
            with self._acked:
                self.acked_seq = max(self.acked_seq, message.acked_seq)
                self._acked.notify_all()
            self.outbox.acknowledge(message.acked_seq)

    def _on_map(self, message: Message, key: str) -> None:
        if not isinstance(message, (MapDelta, MapUpdate)):
            return
        with self._map_lock:
            if self.map_view.apply(message):
                self.map_counts["applied"] += 1
                if isinstance(message, MapUpdate) or message.full:
                    self.map_counts["full"] += 1
                    self._map_wanted = False
            else:
                self.map_counts["gaps"] += 1
                self._map_wanted = True

    def _ask_for_map(self, now_s: float) -> None:
        """After a gap: a :class:`~dslam.comm.MapRequest`, at most once per ``heartbeat_s``."""
        with self._map_lock:
            if not self._map_wanted or now_s - self._map_asked_s < self.config.heartbeat_s:
                return
            self._map_asked_s = now_s
            self.map_counts["requests"] += 1
            held = self.map_view.version if self.map_view.held else 0
        assert self.transport is not None
        self.transport.publish(MapRequest(robot=self.config.robot, time_s=time.time() % 1e6, held_version=held))

    def join(self, transport: Transport, timeout_s: float) -> bool:
        """Tell the server this robot's camera (module docstring); True once the server has answered
        with it. A refusal for a reason only a newer server would not give (``unsupported_version``,
        ``unknown_type``) stops further joins; anything else (a timeout, a server not up) leaves the
        join wanted, asked again at the next heartbeat."""
        config = self.config
        with self._join_lock:
            if not self._join_wanted:
                return True
            self.join_counts["asked"] += 1
            join = Join.of(config.robot, self.camera, self.sequence.baseline_m, time_s=time.time() % 1e6)
            peers = set(transport.peers())
            errors: list[str] = []
            reply = transport.request(KEYS.heartbeat(config.robot), join, timeout_s=timeout_s, expect=Join,
                                      error_replies=errors)
            if reply is not None and reply.camera() == join.camera() and reply.baseline_m == join.baseline_m:
                self.join_counts["answered"] += 1
                self._join_wanted = False
                self._join_peers = peers
                return True
            refusal = next((text for text in errors if text.startswith(("unsupported_version", "unknown_type"))), None)
            if refusal is not None:
                self.join_counts["refused"] += 1
                self.join_refusal = refusal
                self._join_wanted = False
                log.warning("robot %s: the server does not read joins (%s): its loops are verified without depth",
                            config.robot, refusal)
            return False

    def _check_join(self, transport: Transport) -> None:
        """At each heartbeat: join when wanted, or again when a peer not seen at the last join appears
        (a restarted server)."""
        with self._join_lock:
            if not self._join_wanted and self.join_refusal is None and not set(transport.peers()) <= self._join_peers:
                self._join_wanted = True
            wanted = self._join_wanted
        if wanted:
            self.join(transport, timeout_s=max(1.0, self.config.heartbeat_s))

    def _serve_image(self, request: Message, key: str) -> ImageReply | None:
        if not isinstance(request, ImageRequest) or request.robot != self.config.robot:
            return None
        if not 0 <= request.frame < len(self.sequence):
            return None  # an error reply: the asker learns at once that the frame does not exist
        image = self.sequence.frame(request.frame).left
        self.images_served += 1
        return ImageReply(robot=self.config.robot, time_s=request.time_s, frame=request.frame, image=image,
                          image_format=request.image_format, quality=request.quality)

    # -- the run ----------------------------------------------------------------------------

    def run(self) -> dict:
        """Connect, ask the server where this robot stands (:meth:`resume_point`), run the pipeline
        over the sequence from there while publishing, wait for the server's release, write the
        outputs. Returns the report (also ``out_dir/agent.json``)."""
        from dslam.runtime.pipeline import CodeOutput, Pipeline, PipelineConfig, PoseOutput
        from dslam.runtime.sources import SequenceSource
        from dslam.runtime.stages import NETWORK_SIZE, build_stages, vo_stages
        from dslam.runtime.schedule import SchedulerConfig
        from dslam.vo.robot import keyframe_config_for

        config = self.config
        with _BUILD_LOCK:  # random-weight stages draw from torch's global generator: one agent at a time
            stages = build_stages(encoder=config.encoder, pose_model=config.pose_model, place_model=config.place_model,
                                  backend=config.backend, precision=config.precision)
        if stages.description.get("random_weights") and not config.allow_random_weights:
            raise ValueError(f"robot {config.robot}: no trained weights for {stages.description['random_weights']} "
                             "(ship them, pass --pose-model / --place-model, or --allow-random-weights for timing runs)")
        period_s = 1.0 / config.fps
        with Transport(config.transport) as transport:
            self.transport = transport
            transport.subscribe(KEYS.ack(config.robot), self._on_ack)
            transport.subscribe(KEYS.map(config.robot), self._on_map)
            transport.serve(KEYS.image(config.robot), self._serve_image)
            if not transport.wait_for_subscribers(KEYS.odom(config.robot), timeout_s=config.server_wait_s):
                raise ValueError(f"robot {config.robot}: no server subscribed to {KEYS.odom(config.robot)} within "
                                 f"{config.server_wait_s:.0f} s (is 'dslam server' running at {config.transport.connect}?)")
            resume = self.resume_point(transport)
            self.join(transport, timeout_s=min(5.0, max(1.0, config.server_wait_s)))
            width, height = stages.description.get("size", NETWORK_SIZE)
            # frames come cropped and resized to the networks' input (dslam.data.view), camera to match
            full = SequenceSource.open(config.sequence, frames=config.frames, size=(width, height))
            camera = full.sequence.camera
            with _BUILD_LOCK:  # the depth net's ONNX export (torch.onnx) is not thread-safe either
                stages = vo_stages(stages, camera, config.vo, config.refine_above_deg, config.depth_model,
                                   keyframe_config_for(config.sequence, config.camera_height))
            self._host_vo = stages.host_vo
            self.start_frame = min(resume.frame, len(full) - 1)
            with self._seq_lock:
                self._seq = resume.last_seq
            self._on_ack(Ack(robot=config.robot, acked_seq=resume.last_seq), KEYS.ack(config.robot))
            start = self.start_frame
            self._ground_log = self._resume_ground(start)
            frame_box = [start]

            def on_output(output) -> None:
                frame = start + output.frame
                with self._batch_lock:  # one sender at a time: numbers follow frames
                    if isinstance(output, PoseOutput):
                        decided = self.code_gate.on_pose(frame, output.world_from_cam)
                        if output.cam_prev_from_cam is not None or frame == 0:  # else: the first frame of a
                            frame_box[0] = frame                              # resumed run, already on the server
                            motion = np.eye(4) if output.cam_prev_from_cam is None else output.cam_prev_from_cam
                            for batch in self.batcher.add(frame, frame * period_s, motion, time.monotonic(),
                                                          keyframe=output.keyframe):
                                self._send_odometry(batch)
                    elif isinstance(output, CodeOutput):
                        decided = self.code_gate.on_code(frame, output.code)
                    else:
                        return
                    self._send_codes(decided, period_s)

            source = _OffsetSource(full, start)
            pipeline_config = PipelineConfig(
                schedule=SchedulerConfig(frame_period_ms=1e3 * period_s, fixed_n=config.fixed_n, n_max=config.n_max),
                realtime=config.realtime, buffer_outputs=False,
            )
            pipeline = Pipeline(source, stages, pipeline_config, on_output=on_output, cam0_from_left=full.cam0_from_left)
            stop_heartbeats = threading.Event()
            next_beat = [time.monotonic() + config.heartbeat_s]

            def heartbeats() -> None:
                while not stop_heartbeats.wait(min(config.heartbeat_s, config.odometry_batch.max_wait_s or 0.1)):
                    self._flush_odometry(time.monotonic())
                    self._ask_for_map(time.monotonic())
                    now = time.monotonic()
                    if now < next_beat[0]:
                        continue
                    next_beat[0] = now + config.heartbeat_s
                    for message in self.outbox.due(time.monotonic(), config.resend_after_s):
                        transport.publish(message)
                    transport.publish(Heartbeat(robot=config.robot, seq=0, time_s=time.time() % 1e6,
                                                frame=frame_box[0], last_seq=self._seq))
                    self._check_join(transport)

            beat = threading.Thread(target=heartbeats, name=f"agent-{config.robot}-heartbeat", daemon=True)
            beat.start()
            try:
                report = pipeline.run()
            finally:
                stop_heartbeats.set()
                beat.join()
            with self._batch_lock:  # the end of the camera: what still waits goes out before the finished heartbeat
                self._send_codes(self.code_gate.flush(), period_s)
                self._send_odometry(self.batcher.flush())
            released = self._finish(transport, start + report.frames - 1)
            self.transport = None
            traffic = transport.traffic
            summary = self._report(report, released, traffic)
        return summary

    def resume_point(self, transport: Transport) -> Heartbeat:
        """Ask the server where this robot stands (see :mod:`dslam.server.node`, "Resuming an
        agent"): a Heartbeat whose ``last_seq`` is the highest sequence number the server has of
        this robot and whose ``frame`` is where the camera must start again (0 for a new robot).
        Retries until ``server_wait_s``; ``ValueError`` when the server never answers."""
        config = self.config
        key = KEYS.heartbeat(config.robot)
        deadline = time.monotonic() + config.server_wait_s
        ask = Heartbeat(robot=config.robot, seq=0, time_s=time.time() % 1e6, frame=0, last_seq=0)
        while True:
            remaining = deadline - time.monotonic()
            if transport.wait_for_queryable(key, timeout_s=max(0.1, min(remaining, 5.0))):
                reply = transport.request(key, ask, timeout_s=max(1.0, min(remaining, 15.0)), expect=Heartbeat)
                if reply is not None:
                    if reply.frame or reply.last_seq:
                        log.info("robot %s: resuming at frame %d after seq %d", config.robot, reply.frame, reply.last_seq)
                    return reply
            if time.monotonic() >= deadline:
                raise ValueError(f"robot {config.robot}: the server did not answer the resume query on {key} within "
                                 f"{config.server_wait_s:.0f} s")
            time.sleep(0.2)

    def _resume_ground(self, start: int):
        """The keyframe VO's road-plane samples kept in ``out_dir/ground_samples.jsonl`` (one line a
        sample: the frame it was kept at, its factor), appended as they come: a robot restarted at
        ``start`` goes on with the samples kept before it (and at it, once its first keyframe is
        made) instead of starting its scale from 1. Returns the open log (``None`` without
        ``out_dir`` or without the road-plane scale)."""
        tracker = getattr(self._host_vo, "tracker", None)
        if tracker is None or tracker.ground is None or self.config.out_dir is None:
            return None
        path = Path(self.config.out_dir) / "ground_samples.jsonl"
        kept: dict[int, float] = {}
        if path.is_file() and start > 0:
            for number, line in enumerate(path.read_text().splitlines(), 1):
                try:
                    entry = json.loads(line)
                    frame, factor = int(entry["frame"]), float(entry["factor"])
                except (ValueError, KeyError, TypeError) as err:
                    log.warning("robot %s: %s line %d unreadable (%s): the samples from there on are not resumed",
                                self.config.robot, path, number, err)
                    break
                if frame <= start and np.isfinite(factor) and factor > 0:
                    kept[frame] = factor  # one sample a keyframe: a frame seen twice (the pipeline's calibration) counts once
        frames = sorted(kept)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(json.dumps({"frame": f, "factor": kept[f]}) + "\n" for f in frames))
        handle = open(path, "a", buffering=1)

        def on_sample(factor: float) -> None:
            handle.write(json.dumps({"frame": start + tracker.frames, "factor": factor}) + "\n")

        tracker.on_ground_sample = on_sample  # linked by the reset resume_ground makes
        tracker.resume_ground([kept[f] for f in frames if f < start], [kept[f] for f in frames if f == start])
        return handle

    def _finish(self, transport: Transport, last_frame: int) -> bool:
        """Send the finished heartbeat (again, with the unacknowledged messages, until the server
        acknowledges it); True when the server released the robot in time."""
        seq = self._next_seq()  # the finished heartbeat carries its own seq as last_seq: nothing follows it
        final = Heartbeat(robot=self.config.robot, seq=seq, time_s=time.time() % 1e6, frame=last_frame,
                          last_seq=seq, finished=True)
        deadline = time.monotonic() + self.config.release_timeout_s
        self._send(final)
        with self._acked:
            while self.acked_seq < final.seq:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    log.warning("robot %s: the server did not release it within %.0f s",
                                self.config.robot, self.config.release_timeout_s)
                    return False
                if not self._acked.wait(timeout=min(remaining, self.config.resend_after_s)):
                    for message in self.outbox.due(time.monotonic(), self.config.resend_after_s):
                        transport.publish(message)
                    self._ask_for_map(time.monotonic())
        return True

    def _report(self, report, released: bool, traffic) -> dict:
        config = self.config
        if getattr(self, "_ground_log", None) is not None:
            self._ground_log.close()
            self._ground_log = None
        summary = {
            "robot": config.robot,
            "sequence": str(config.sequence),
            "frames": report.frames,
            "start_frame": self.start_frame,
            "released": released,
            "last_seq": self._seq,
            "acked_seq": self.acked_seq,
            "resent": self.outbox.resent,
            "unacknowledged": len(self.outbox),
            "images_served": self.images_served,
            "join": {**self.join_counts, "joined": not self._join_wanted and self.join_refusal is None,
                     "refusal": self.join_refusal,
                     "camera": [self.camera.fx, self.camera.fy, self.camera.cx, self.camera.cy,
                                self.camera.width, self.camera.height],
                     "baseline_m": self.sequence.baseline_m},
            "sent": dict(self.sent_counts),
            "anchored": bool(self.map_view.held and self.map_view.anchored),
            "map_version": self.map_view.version if self.map_view.held else None,
            "map_view": {**self.map_counts, "keyframes": len(self.map_view)},
            "pipeline": pipeline_figures(report),
            "stages": report.stages,
            "traffic": traffic.totals(),
            "ground": _ground_summary(getattr(self, "_host_vo", None)),
        }
        if config.out_dir is not None:
            from dslam.data.trajectory import write_kitti_poses

            out = Path(config.out_dir)
            out.mkdir(parents=True, exist_ok=True)
            write_kitti_poses(out / "odometry.txt", report.world_from_cam)
            np.save(out / "codes.npy", report.codes)
            np.save(out / "codes.frames.npy", report.code_frames)
            traffic.save(out / "traffic.json")
            if self.map_view.held:
                with self._map_lock:
                    view = self.map_view.copy()
                (out / "map_update.json").write_text(json.dumps({
                    "version": view.version, "anchored": view.anchored,
                    "world_from_origin": view.world_from_origin.tolist(),
                    "what": "the robot's map view: world_from_cam of each keyframe the server sent, in the common "
                            "frame (rows of 12: the 3x4 matrix row-major, as KITTI poses)",
                    "frames": view.frames.tolist(),
                    "world_from_cam": view.poses()[:, :3, :].reshape(-1, 12).tolist()}, indent=1))
            (out / "agent.json").write_text(json.dumps(summary, indent=1, default=str))
        return summary
