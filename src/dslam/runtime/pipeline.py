"""The per-robot pipeline of the paper's fig. 5: camera, one accelerator worker, two host stages.

Threads
-------
``camera``        reads frame ``i`` from a :class:`FrameSource` and hands it over at its due time
                  ``i * T_f`` (real-time pacing) or as soon as it is read (offline runs).
``host_vo``       pre-processes each frame (resize to the networks' size, floats in [0, 1]),
                  submits the pose-CNN job (and, every N-th frame, the place-CNN job) to the
                  accelerator, and composes each returned relative pose into the trajectory.
``accelerator``   one worker executing CNN jobs in order, pose CNN first when both kinds wait.
                  A place CNN given as segments (``PipelineStages.place_segments``) runs as one
                  job per segment, and waiting pose (and depth) jobs go first between segments.
``host_netvlad``  VLAD pooling + PCA of each place-CNN feature map into a code.

The frames come from a :class:`FrameSource` (:mod:`dslam.runtime.sources`); the work is injected
as :class:`PipelineStages` (:mod:`dslam.runtime.stages`, with the contract of each call and the
real stages: :func:`torch_stages`, :func:`onnx_stages`, :func:`build_stages`, ...). Both modules'
names are re-exported here.

Timing conventions
------------------
Times are seconds on ``time.perf_counter`` since the pipeline started (after calibration); job
durations are in milliseconds. ``T0`` = place-CNN job, ``T1`` = pose-CNN job, ``T2`` = the host VO
work of one frame (pre-processing + pose composition), ``T3`` = the host NetVLAD job; see
:mod:`dslam.runtime.schedule` for how they set N. A segmented place job's ``T0`` is the sum of its
segments (jobs ``place_seg``), and its longest segment is ``T0s`` (eq. 3).

Late frames
-----------
A real camera cannot wait: when the robot falls behind, frames are lost. Here the camera thread
waits instead and **counts** the frame as late. At most ``max_in_flight`` frames may be inside the
pipeline (handed over, pose not yet out); a frame is *late* when the camera hands it over more
than ``late_tolerance_ms`` after its due time, because the pipeline was full or because reading
it took too long. Late frames are processed like any other (nothing is dropped) and listed in the
report. Offline runs have no due times and no late frames.

Shutdown and errors
-------------------
At the end of the source (or after :meth:`Pipeline.stop`) the camera sends an end marker; every
stage finishes the work queued before it, so every frame handed over gets its pose and every place
job its code. An exception in any stage (or in an output callback) stops all threads and is raised
to the caller as :class:`PipelineError`, naming the stage and frame, with the original exception
as its ``__cause__``.

Example::

    stages = build_stages(encoder="light_vgg")            # random weights unless some ship
    source = SequenceSource.open("out/sim/robot_0")
    config = PipelineConfig(schedule=SchedulerConfig(frame_period_ms=50.0))
    with Pipeline(source, stages, config) as pipeline:
        for output in pipeline.outputs():                 # PoseOutput / CodeOutput, as produced
            publish(output)
    report = pipeline.report()
"""
from __future__ import annotations

import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dslam.geometry import se3_from_vec6, se3_inverse, vec6_from_se3
from dslam.runtime.schedule import (
    AdaptiveScheduler,
    ScheduleChange,
    ScheduleSolution,
    SchedulerConfig,
    Stage,
    StageTimes,
    TimingStats,
)
from dslam.runtime.sources import ArraySource, FrameSource, SequenceSource
from dslam.runtime.stages import (  # noqa: F401 - NETWORK_SIZE and Backend: re-exported too
    NETWORK_SIZE,
    Backend,
    PipelineStages,
    build_stages,
    keyframe_stages,
    onnx_stages,
    preprocess_image,
    refined_stages,
    torch_stages,
)

__all__ = [
    "THREADS",
    "CodeOutput",
    "FrameSource",
    "ArraySource",
    "Pipeline",
    "PipelineConfig",
    "PipelineError",
    "PipelineReport",
    "PipelineStages",
    "PoseOutput",
    "SequenceSource",
    "StageEvent",
    "place_frame_due",
    "build_stages",
    "onnx_stages",
    "preprocess_image",
    "refined_stages",
    "keyframe_stages",
    "torch_stages",
]

#: The four threads, in the order the timeline draws them.
THREADS = ("camera", "accelerator", "host_vo", "host_netvlad")


def place_frame_due(index: int, n: int, since_place: int) -> bool:
    """Whether frame ``index`` gets a place code at the current ``N``, ``since_place`` frames after
    the last one: the frames that are multiples of N, phase-locked to the frame index rather than
    to the last code, so two runs whose N settles to the same value at different moments describe
    the same frames from then on (the server then sees the same places: the map stops depending
    on when N changed). A change of N never leaves a gap of 2N frames or more."""
    return index % n == 0 or since_place + 1 >= 2 * n


# ------------------------------------------------------------------------------------------------
# Outputs and records


@dataclass(frozen=True, eq=False)
class PoseOutput:
    """The VO result of one frame.

    ``world_from_cam`` (4, 4): camera-0 pose, the first frame the identity. ``cam_prev_from_cam``
    (4, 4): the motion from the previous frame (camera 0), ``None`` for frame 0. ``arrival_s``:
    when the frame entered the pipeline (its due time when paced); ``out_s``: when this pose was
    composed; ``late``: the frame was handed over late (module docstring). ``keyframe``: the host
    VO stage made this frame a keyframe; ``bridged``: why the frame could not be used (its pose
    is bridged), else None.
    """

    frame: int
    world_from_cam: np.ndarray
    cam_prev_from_cam: np.ndarray | None
    arrival_s: float
    out_s: float
    late: bool
    keyframe: bool = False
    bridged: str | None = None

    @property
    def latency_ms(self) -> float:
        return (self.out_s - self.arrival_s) * 1e3


@dataclass(frozen=True, eq=False)
class CodeOutput:
    """The place code of one frame: ``code`` (D,) float32; ``n``: the period N it was scheduled under."""

    frame: int
    code: np.ndarray
    n: int
    arrival_s: float
    out_s: float


@dataclass(frozen=True)
class StageEvent:
    """One job of one thread, for the timeline and the CPU accounting.

    ``thread``: one of :data:`THREADS`; ``job``: ``read`` (camera), ``pose_cnn`` / ``place_cnn``
    / ``place_seg`` (one segment of a segmented place CNN) / ``depth_cnn`` (accelerator), ``pre`` / ``post`` (host VO), ``vlad_pca`` (host NetVLAD). ``ready_s``: when
    the job could have started (its input was queued; for a read, when the camera began it, as
    it reads each frame ahead of its due time); ``start_s`` /
    ``end_s``: when it ran (s since the pipeline started); ``cpu_ms``: this thread's CPU time
    during the job (``time.thread_time``).
    """

    thread: str
    job: str
    frame: int
    ready_s: float
    start_s: float
    end_s: float
    cpu_ms: float

    @property
    def duration_ms(self) -> float:
        return (self.end_s - self.start_s) * 1e3


class PipelineError(RuntimeError):
    """A stage of the pipeline failed; ``stage`` names its thread, ``frame`` the frame it was on."""

    def __init__(self, stage: str, frame: int | None, job: str | None, error: BaseException) -> None:
        where = f"stage '{stage}'" + (f" ({job})" if job else "")
        on = f" on frame {frame}" if frame is not None else ""
        super().__init__(f"pipeline {where} failed{on}: {type(error).__name__}: {error}")
        self.stage = stage
        self.frame = frame
        self.job = job


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of one :class:`Pipeline`.

    ``schedule``: how N is chosen (its ``frame_period_ms`` is T_f, also the camera's period).
    ``realtime``: pace the camera at T_f (True) or run as fast as possible (False).
    ``max_in_flight``: frames the pipeline may hold before the camera has to wait (module docstring).
    ``late_tolerance_ms``: how much after its due time a hand-over still counts as on time
    (None: half a frame period). ``place_queue``: place-CNN jobs and feature maps that may wait
    for the accelerator and for the host NetVLAD stage. ``calibration_runs``: timed runs of each
    stage on the first frames before the camera starts (after one untimed warm-up run), which
    seed the timing windows and so the first N (0: no calibration, N starts at the schedule's
    ``initial_n``). ``max_events``: stage events kept per thread (the oldest are forgotten).
    ``buffer_outputs``: keep outputs for :meth:`Pipeline.outputs` (False: callbacks only).
    """

    schedule: SchedulerConfig
    realtime: bool = True
    max_in_flight: int = 4
    late_tolerance_ms: float | None = None
    place_queue: int = 1
    calibration_runs: int = 3
    max_events: int = 100_000
    buffer_outputs: bool = True

    def __post_init__(self) -> None:
        if self.max_in_flight < 1:
            raise ValueError(f"PipelineConfig: max_in_flight must be >= 1, got {self.max_in_flight}")
        if self.place_queue < 1:
            raise ValueError(f"PipelineConfig: place_queue must be >= 1, got {self.place_queue}")
        if self.calibration_runs < 0:
            raise ValueError(f"PipelineConfig: calibration_runs must be >= 0, got {self.calibration_runs}")
        if self.max_events < 1:
            raise ValueError(f"PipelineConfig: max_events must be >= 1, got {self.max_events}")
        if self.late_tolerance_ms is not None and not self.late_tolerance_ms >= 0:
            raise ValueError(f"PipelineConfig: late_tolerance_ms must be >= 0, got {self.late_tolerance_ms}")

    @property
    def frame_period_ms(self) -> float:
        return self.schedule.frame_period_ms

    @property
    def tolerance_ms(self) -> float:
        return self.frame_period_ms / 2 if self.late_tolerance_ms is None else self.late_tolerance_ms


def _stats(values_ms: Sequence[float]) -> TimingStats | None:
    if len(values_ms) == 0:
        return None
    values = np.asarray(values_ms, dtype=float)
    median, p95 = np.percentile(values, [50.0, 95.0])
    return TimingStats(float(median), float(p95), len(values), float(values[-1]))


@dataclass(frozen=True, eq=False)
class PipelineReport:
    """What one run did (see :meth:`Pipeline.report`).

    ``world_from_cam`` (F, 4, 4): the trajectory, camera 0. ``code_frames`` (M,) and ``codes``
    (M, D): the place codes. ``arrival_s`` / ``pose_out_s`` (F,): per frame. ``late_frames``:
    indices of the frames handed over late. ``events``: every stage job, sorted by start.
    ``thread_cpu_s``: CPU seconds each thread used, over ``wall_s`` of the run.
    ``calibration``: median stage times of the calibration runs. ``changes``: each change of N.
    ``solution``: the last solution of eqs. 2-4. ``final_n``: N at the end. ``bridged``:
    ``(frame, reason)`` of every frame that could not be used (unreadable, or refused by the
    host VO stage's check) and got a bridged pose; ``keyframes``: frames the host VO stage made
    keyframes (empty without one).
    """

    frames: int
    realtime: bool
    frame_period_ms: float
    wall_s: float
    world_from_cam: np.ndarray
    arrival_s: np.ndarray
    pose_out_s: np.ndarray
    late_frames: tuple[int, ...]
    code_frames: np.ndarray
    codes: np.ndarray
    events: tuple[StageEvent, ...]
    thread_cpu_s: dict[str, float]
    calibration: StageTimes | None
    changes: tuple[ScheduleChange, ...]
    solution: ScheduleSolution | None
    final_n: int
    stages: dict = field(default_factory=dict)
    bridged: tuple[tuple[int, str], ...] = ()
    keyframes: tuple[int, ...] = ()

    @property
    def vo_latency_ms(self) -> np.ndarray:
        """(F,) frame in -> pose out, ms."""
        return (self.pose_out_s - self.arrival_s) * 1e3

    @property
    def cpu_use(self) -> dict[str, float]:
        """CPU use of each thread as a fraction of one core over the run."""
        return {name: (cpu / self.wall_s if self.wall_s > 0 else 0.0) for name, cpu in self.thread_cpu_s.items()}

    def job_times_ms(self, job: str) -> list[float]:
        return [event.duration_ms for event in self.events if event.job == job]

    def _segment_sums_ms(self) -> dict[int, float]:
        """Per frame, the summed ``place_seg`` jobs of its segmented place CNN (its T0)."""
        sums: dict[int, float] = {}
        for event in self.events:
            if event.job == "place_seg":
                sums[event.frame] = sums.get(event.frame, 0.0) + event.duration_ms
        return sums

    def segment_stats(self) -> TimingStats | None:
        """Median / p95 over the segmented place jobs of their longest segment (T0s of eq. 3);
        None when the place CNN ran whole."""
        longest: dict[int, float] = {}
        for event in self.events:
            if event.job == "place_seg":
                longest[event.frame] = max(longest.get(event.frame, 0.0), event.duration_ms)
        return _stats(list(longest.values()))

    def stage_stats(self) -> dict[Stage, TimingStats | None]:
        """Median / p95 of T0..T3 over the whole run (T2: pre + post of each frame, less its waits
        for a depth job, ``wait_depth``; T1: the pose-CNN jobs alone, the depth jobs are
        ``job_times_ms("depth_cnn")``)."""
        host_vo: dict[int, float] = {}
        for event in self.events:
            if event.thread == "host_vo":
                sign = -1.0 if event.job == "wait_depth" else 1.0
                host_vo[event.frame] = host_vo.get(event.frame, 0.0) + sign * event.duration_ms
        return {
            Stage.T0: _stats(self.job_times_ms("place_cnn") + list(self._segment_sums_ms().values())),
            Stage.T1: _stats(self.job_times_ms("pose_cnn")),
            Stage.T2: _stats(list(host_vo.values())),
            Stage.T3: _stats(self.job_times_ms("vlad_pca")),
        }


# ------------------------------------------------------------------------------------------------
# Internals: mailboxes that can be aborted


class _Aborted(Exception):
    """Raised inside a thread blocked on a mailbox when the pipeline aborts."""


_END = object()  # end of stream, passed down the stages
_WAITING = object()  # a frame whose pose job has not answered yet


class _Mailbox:
    """Named FIFO lanes with capacities (None: unbounded), taken in a fixed priority order.

    Each item is stamped with ``clock()`` when it is put, under the same lock as the take, so
    the stamp is exactly when the item became available to the taker.
    """

    def __init__(self, capacities: dict[str, int | None], clock: Callable[[], float]) -> None:
        self._clock = clock
        self._lanes: dict[str, deque[tuple[float, Any]]] = {name: deque() for name in capacities}
        self._capacities = dict(capacities)
        self._condition = threading.Condition()
        self._aborted = False

    def put(self, lane: str, item: Any) -> None:
        with self._condition:
            capacity = self._capacities[lane]
            while capacity is not None and len(self._lanes[lane]) >= capacity and not self._aborted:
                self._condition.wait()
            if self._aborted:
                raise _Aborted
            self._lanes[lane].append((self._clock(), item))
            self._condition.notify_all()

    def take(self, lanes: Sequence[str], block: bool = True) -> tuple[str, Any, float] | None:
        """``(lane, item, put_s)``: the oldest item of the first non-empty lane of ``lanes``
        (priority order) and when it was put; None when not blocking and all are empty."""
        with self._condition:
            while True:
                if self._aborted:
                    raise _Aborted
                for lane in lanes:
                    if self._lanes[lane]:
                        put_s, item = self._lanes[lane].popleft()
                        self._condition.notify_all()
                        return lane, item, put_s
                if not block:
                    return None
                self._condition.wait()

    def depth(self, lane: str) -> int:
        with self._condition:
            return len(self._lanes[lane])

    def abort(self) -> None:
        with self._condition:
            self._aborted = True
            self._condition.notify_all()


class _Slots:
    """A counting semaphore whose waiters wake on abort: the frames allowed in flight."""

    def __init__(self, count: int) -> None:
        self._free = count
        self._condition = threading.Condition()
        self._aborted = False

    def acquire(self) -> None:
        with self._condition:
            while self._free == 0 and not self._aborted:
                self._condition.wait()
            if self._aborted:
                raise _Aborted
            self._free -= 1

    def release(self) -> None:
        with self._condition:
            self._free += 1
            self._condition.notify_all()

    def abort(self) -> None:
        with self._condition:
            self._aborted = True
            self._condition.notify_all()


@dataclass(frozen=True, eq=False)
class _Frame:
    index: int
    image: np.ndarray | None  # None: it could not be read (``problem`` says why)
    arrival_s: float
    late: bool
    problem: str | None = None


@dataclass(frozen=True, eq=False)
class _Job:
    """A CNN job (accelerator) or a feature map (host NetVLAD); ``n``: N when it was scheduled."""

    frame: int
    inputs: tuple
    arrival_s: float
    n: int = 0


@dataclass(frozen=True, eq=False)
class _Segment:
    """The rest of a segmented place job: segment ``index`` runs next on ``value``; ``total_ms`` /
    ``longest_ms``: the segments that ran so far (their sum, the longest)."""

    job: _Job
    index: int
    value: Any
    total_ms: float
    longest_ms: float


@dataclass(frozen=True, eq=False)
class _Result:
    frame: int
    value: Any


class _ThreadLog:
    """Events and CPU time of one thread, written only by that thread."""

    def __init__(self, name: str, clock: Callable[[], float], max_events: int) -> None:
        self.name = name
        self._clock = clock
        self.events: deque[StageEvent] = deque(maxlen=max_events)
        self.frame: int | None = None
        self.job: str | None = None
        self.cpu_s = 0.0
        self.end_s = 0.0

    def run(self, job: str, frame: int, ready_s: float, work: Callable[[], Any]) -> tuple[Any, StageEvent]:
        """Run ``work()`` as one job and record it."""
        self.frame, self.job = frame, job
        cpu = time.thread_time()
        start = self._clock()
        value = work()
        end = self._clock()
        event = StageEvent(self.name, job, frame, ready_s, start, end, (time.thread_time() - cpu) * 1e3)
        self.events.append(event)
        self.job = None
        return value, event


# ------------------------------------------------------------------------------------------------
# The pipeline


class Pipeline:
    """The four-thread pipeline over one frame source (module docstring).

    ``on_output`` is called with every :class:`PoseOutput` and :class:`CodeOutput` from the thread
    that produced it (keep it short: it runs inside a host stage); ``cam0_from_left`` converts
    the left camera the nets track to camera 0 (default: the source's, else the identity).
    Use it once: :meth:`start` (or ``with``), then :meth:`outputs` or :meth:`join`, or just
    :meth:`run`.
    """

    def __init__(
        self,
        source: FrameSource,
        stages: PipelineStages,
        config: PipelineConfig,
        on_output: Callable[[PoseOutput | CodeOutput], None] | None = None,
        cam0_from_left: np.ndarray | None = None,
    ) -> None:
        if len(source) < 1:
            raise ValueError("Pipeline: the frame source has no frames")
        self.source = source
        self.stages = stages
        self.config = config
        self.on_output = on_output
        if cam0_from_left is None:
            cam0_from_left = getattr(source, "cam0_from_left", None)
        self._cam0_from_left = np.eye(4) if cam0_from_left is None else np.asarray(cam0_from_left, dtype=float)
        self._left_from_cam0 = se3_inverse(self._cam0_from_left)
        self.scheduler = AdaptiveScheduler(config.schedule)

        frames = len(source)
        self._slots = _Slots(config.max_in_flight)
        self._vo_inbox = _Mailbox({"depth": None, "result": None, "frame": config.max_in_flight + 1}, self._now)
        # "segment": the rest of a place job that runs in segments (written by the accelerator only)
        self._board = _Mailbox({"depth": None, "pose": config.max_in_flight + 1, "segment": None,
                                "place": config.place_queue}, self._now)
        self._depth_jobs: deque[tuple[int, float]] = deque(maxlen=8)  # (frame, ms) of the latest depth jobs (accelerator only)
        self._host_wait_ms = 0.0  # host VO time spent waiting for a depth job (the host VO thread only)
        self._bridged: list[tuple[int, str]] = []
        self._keyframes: list[int] = []
        self._place_inbox = _Mailbox({"features": config.place_queue}, self._now)
        self._outputs: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._error: PipelineError | None = None
        self._threads: list[threading.Thread] = []
        self._logs: dict[str, _ThreadLog] = {}
        self._origin = 0.0
        self._started = False
        self._calibration: StageTimes | None = None

        self._handed_over = 0
        self._arrival_s = np.full(frames, np.nan)
        self._pose_out_s = np.full(frames, np.nan)
        self._world_from_cam = np.full((frames, 4, 4), np.nan)
        self._late: list[int] = []
        self._code_frames: list[int] = []
        self._codes: list[np.ndarray] = []

    # -- public API --------------------------------------------------------------------------

    def start(self) -> "Pipeline":
        """Calibrate the stages (``config.calibration_runs``), then start the four threads."""
        if self._started:
            raise RuntimeError("Pipeline.start: a pipeline runs once; build a new one")
        self._started = True
        if self.config.calibration_runs:
            self._calibrate()
        self._origin = time.perf_counter()
        bodies = {
            "camera": self._camera,
            "accelerator": self._accelerator,
            "host_vo": self._host_vo,
            "host_netvlad": self._host_netvlad,
        }
        for name in THREADS:
            self._logs[name] = _ThreadLog(name, self._now, self.config.max_events)
        for name in THREADS:
            thread = threading.Thread(target=self._thread_main, args=(name, bodies[name]), name=f"dslam-{name}", daemon=True)
            self._threads.append(thread)
            thread.start()
        return self

    def stop(self) -> None:
        """Ask the camera to stop reading; what was handed over is still processed (flushed)."""
        self._stop.set()

    def outputs(self) -> Iterator[PoseOutput | CodeOutput]:
        """Every output in the order it was produced, until the pipeline has flushed; raises
        :class:`PipelineError` when a stage failed."""
        if not self.config.buffer_outputs:
            raise RuntimeError("Pipeline.outputs: built with buffer_outputs=False (use on_output)")
        if not self._started:
            self.start()
        producers_done = 0
        while producers_done < 2:
            item = self._outputs.get()
            if item is _END:
                producers_done += 1
            elif isinstance(item, PipelineError):
                self.join()  # waits for the other threads to stop, then raises this error
                raise item  # not reached
            else:
                yield item
        self.join()

    def join(self, timeout_s: float | None = None) -> None:
        """Wait for every thread to finish; raise :class:`PipelineError` when a stage failed."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        for thread in self._threads:
            thread.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        if any(thread.is_alive() for thread in self._threads):
            raise TimeoutError(f"Pipeline.join: threads still running after {timeout_s} s")
        if self._error is not None:
            raise self._error from self._error.__cause__

    def run(self) -> PipelineReport:
        """Start, wait until everything is flushed, return the report (raises PipelineError)."""
        if not self._started:
            self.start()
        self.join()
        return self.report()

    def __enter__(self) -> "Pipeline":
        return self.start()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.stop()
            try:
                self.join()
            except PipelineError:
                pass  # the caller's exception is the one to see
            return
        self.join()

    def report(self) -> PipelineReport:
        """The run's figures; call after :meth:`join` (or :meth:`run`)."""
        if not self._started or any(thread.is_alive() for thread in self._threads):
            raise RuntimeError("Pipeline.report: the pipeline has not finished (call join first)")
        count = self._handed_over
        events = sorted((event for log in self._logs.values() for event in log.events), key=lambda e: e.start_s)
        codes = np.stack(self._codes) if self._codes else np.zeros((0, 0), dtype=np.float32)
        return PipelineReport(
            frames=count,
            realtime=self.config.realtime,
            frame_period_ms=self.config.frame_period_ms,
            wall_s=max(log.end_s for log in self._logs.values()),
            world_from_cam=self._world_from_cam[:count].copy(),
            arrival_s=self._arrival_s[:count].copy(),
            pose_out_s=self._pose_out_s[:count].copy(),
            late_frames=tuple(self._late),
            code_frames=np.asarray(self._code_frames, dtype=np.int64),
            codes=codes,
            events=tuple(events),
            thread_cpu_s={name: log.cpu_s for name, log in self._logs.items()},
            calibration=self._calibration,
            changes=tuple(self.scheduler.changes),
            solution=self.scheduler.solution,
            final_n=self.scheduler.n,
            stages=dict(self.stages.description),
            bridged=tuple(self._bridged),
            keyframes=tuple(self._keyframes),
        )

    # -- internals -----------------------------------------------------------------------------

    def _now(self) -> float:
        return time.perf_counter() - self._origin

    def _thread_main(self, name: str, body: Callable[[_ThreadLog], None]) -> None:
        log = self._logs[name]
        cpu = time.thread_time()
        try:
            body(log)
        except _Aborted:
            pass
        except BaseException as err:  # noqa: BLE001 - every failure must reach the caller
            self._fail(name, log, err)
        finally:
            log.cpu_s = time.thread_time() - cpu
            log.end_s = self._now()

    def _fail(self, name: str, log: _ThreadLog, err: BaseException) -> None:
        with self._lock:
            if self._error is not None:
                return
            error = PipelineError(name, log.frame, log.job, err)
            error.__cause__ = err
            self._error = error
        self._stop.set()
        for box in (self._slots, self._vo_inbox, self._board, self._place_inbox):
            box.abort()
        self._outputs.put(error)

    def _emit(self, log: _ThreadLog, output: PoseOutput | CodeOutput) -> None:
        if self.on_output is not None:
            log.frame, log.job = output.frame, "output callback"
            self.on_output(output)
            log.job = None
        if self.config.buffer_outputs:
            self._outputs.put(output)

    def _calibrate(self) -> None:
        """Time every stage on the first two frames and seed the scheduler's windows.

        Runs in the caller's thread before the threads start; a failure is raised as
        :class:`PipelineError` naming the thread the stage belongs to, with frame ``None``.
        """
        stages = self.stages

        def timed(thread: str, job: str, work: Callable[[], Any]) -> tuple[Any, float]:
            tick = time.perf_counter()
            try:
                value = work()
            except Exception as err:
                error = PipelineError(thread, None, f"{job}, calibration", err)
                raise error from err
            return value, (time.perf_counter() - tick) * 1e3

        first, _ = timed("camera", "read", lambda: self.source.read(0))
        second, _ = timed("camera", "read", lambda: self.source.read(1 % len(self.source)))
        samples: dict[Stage, list[float]] = {stage: [] for stage in Stage}
        segment_samples: list[float] = []
        for run in range(self.config.calibration_runs + 1):
            prev_input, pre_a = timed("host_vo", "pre", lambda: stages.preprocess(first))
            current, pre_b = timed("host_vo", "pre", lambda: stages.preprocess(second))
            pose_vec, t1 = timed("accelerator", "pose_cnn", lambda: stages.pose_cnn(prev_input, current))
            if stages.host_vo is not None:
                timed("host_vo", "post", lambda: stages.host_vo.first(prev_input, stages.depth_cnn))
            _, post = timed("host_vo", "post",
                            lambda: self._compose(np.eye(4), self._pose_host(prev_input, current, pose_vec)))
            if stages.place_segments is None:
                features, t0 = timed("accelerator", "place_cnn", lambda: stages.place_cnn(current))
                t0_segment = None
            else:
                features, segment_ms = current, []
                for segment in stages.place_segments:
                    features, ms = timed("accelerator", "place_seg", lambda f=features, g=segment: g(f))
                    segment_ms.append(ms)
                t0, t0_segment = sum(segment_ms), max(segment_ms)
            _, t3 = timed("host_netvlad", "vlad_pca", lambda: self._code(stages.place_host(features)))
            if run == 0:
                continue  # the warm-up run (first-call allocations, lazy initialisation)
            if t0_segment is not None:
                segment_samples.append(t0_segment)
                self.scheduler.record_segment(t0_segment)
            for stage, value in zip(Stage, (t0, t1, (pre_a + pre_b) / 2 + post, t3)):
                samples[stage].append(value)
                self.scheduler.record(stage, value)
        self._calibration = StageTimes(*(float(np.median(samples[stage])) for stage in Stage),
                                       t0_segment_ms=float(np.median(segment_samples)) if segment_samples else None)
        self.scheduler.update(0.0)
        if stages.host_vo is not None:
            stages.host_vo.reset()  # the calibration's frames are not the run's

    def _pose_host(self, prev_input: Any, current: Any, answer: Any, depth: Callable | None = None) -> Any:
        """The pose CNN's answer through the optional host stage (:mod:`dslam.runtime.stages`);
        ``depth``: how the host VO stage runs the depth CNN (on the accelerator; calibration: here)."""
        if self.stages.host_vo is not None:
            return self.stages.host_vo.step(prev_input, current, answer, depth or self.stages.depth_cnn)
        if self.stages.pose_host is None:
            return answer
        return self.stages.pose_host(prev_input, current, answer)

    def _depth_per_frame_ms(self, frame: int) -> float:
        """The depth CNN's accelerator time per frame lately: the latest depth jobs' time over the
        frames they span (eqs. 2-3 are about throughput: keyframe depth amortised over the frames,
        not a spike on every third T1 sample)."""
        if not self._depth_jobs:
            return 0.0
        span = max(frame - self._depth_jobs[0][0], 1)
        return sum(ms for _, ms in self._depth_jobs) / span

    def _depth_on_accelerator(self, frame: int) -> Callable[[Any], Any]:
        """``depth(input)`` for the host VO stage: runs ``stages.depth_cnn`` as an accelerator job
        (first in line) and waits for its answer; the host VO thread blocks meanwhile."""
        def depth(network_input: Any) -> Any:
            tick = self._now()
            self._board.put("depth", _Job(frame, (network_input,), tick))
            _, answer, _ = self._vo_inbox.take(("depth",))
            end = self._now()
            self._host_wait_ms += (end - tick) * 1e3
            # inside the frame's "post" job: stage_stats takes it out of T2
            self._logs["host_vo"].events.append(StageEvent("host_vo", "wait_depth", frame, tick, tick, end, 0.0))
            return answer.value

        return depth

    def _compose(self, left_world_from_prev: np.ndarray, pose_vec: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(left world_from_cam, cam0 prev_from_cam)`` after one pose-CNN motion."""
        vec = np.asarray(pose_vec, dtype=float).reshape(-1)
        if vec.shape != (6,) or not np.all(np.isfinite(vec)):
            raise ValueError(f"pose CNN must return 6 finite numbers [tx, ty, tz, rx, ry, rz], got {np.asarray(pose_vec).shape}")
        left_prev_from_cam = se3_from_vec6(vec)
        cam0_prev_from_cam = self._cam0_from_left @ left_prev_from_cam @ self._left_from_cam0
        return left_world_from_prev @ left_prev_from_cam, cam0_prev_from_cam

    @staticmethod
    def _code(code: Any) -> np.ndarray:
        array = np.asarray(code, dtype=np.float32).reshape(-1)
        if array.size == 0 or not np.all(np.isfinite(array)):
            raise ValueError(f"place host stage must return a non-empty finite code, got shape {np.asarray(code).shape}")
        return array

    # -- thread bodies ---------------------------------------------------------------------------

    def _camera(self, log: _ThreadLog) -> None:
        """Read each frame ahead of its due time, wait for it, hand it over (counting it late)."""
        period_s = self.config.frame_period_ms / 1e3
        tolerance_s = self.config.tolerance_ms / 1e3
        realtime = self.config.realtime
        first_due_s = 0.0
        for index in range(len(self.source)):
            if self._stop.is_set():
                break
            problem = None
            try:
                image, read = log.run("read", index, self._now(), lambda i=index: self.source.read(i))
            except (ValueError, OSError) as err:  # a corrupt, truncated or missing file: bridged, never fatal
                image, problem, log.job = None, f"unreadable: {err}", None
                now = self._now()
                read = StageEvent(log.name, "read", index, now, now, now, 0.0)
            if index == 0:
                first_due_s = read.end_s  # the camera's clock starts with its first image
            if realtime:
                due_s = first_due_s + index * period_s
                wait_s = due_s - self._now()
                if wait_s > 0 and self._stop.wait(wait_s):
                    break
            self._slots.acquire()
            handed_s = self._now()
            late = realtime and handed_s - due_s > tolerance_s
            arrival_s = due_s if realtime else handed_s
            self._arrival_s[index] = arrival_s
            if late:
                self._late.append(index)
            self._handed_over = index + 1
            self._vo_inbox.put("frame", _Frame(index, image, arrival_s, late, problem))
        log.frame = None
        self._vo_inbox.put("frame", _END)

    def _host_vo(self, log: _ThreadLog) -> None:
        """Pre-process each frame, submit its CNN jobs, compose the poses in frame order.

        A frame that could not be read, or that the host VO stage's check refuses, gets no pose
        job: its pose is bridged (the host VO stage's ``bridge``, else the last motion again) when
        its turn comes, and the next frame's pose job pairs it with the last usable frame.
        """
        stages = self.stages
        host = stages.host_vo
        scheduler = self.scheduler
        prev_input: Any = None
        left_world_from_cam = np.eye(4)
        left_world_from_used = np.eye(4)  # the last frame that was not bridged
        last_motion = np.zeros(6)  # the last composed motion (constant velocity for a bridged frame)
        have_pose = False
        # frames waiting for their pose, in order: [frame, pre ms, inputs, answer | _WAITING | problem str]
        waiting: deque[list] = deque()
        since_place = 0
        frames_done = False
        while not (frames_done and not waiting):
            lanes = ("result",) if frames_done else ("result", "frame")
            lane, item, put_s = self._vo_inbox.take(lanes)
            if lane == "frame":
                if item is _END:
                    frames_done = True
                    continue
                frame: _Frame = item
                if frame.problem is not None:
                    waiting.append([frame, 0.0, None, frame.problem])
                else:
                    network_input, pre = log.run("pre", frame.index, put_s, lambda f=frame: stages.preprocess(f.image))
                    problem = None if host is None else host.check(frame.image)
                    if problem is not None:
                        waiting.append([frame, pre.duration_ms, None, problem])
                    else:
                        n = scheduler.update(self._now())
                        is_place = place_frame_due(frame.index, n, since_place)
                        since_place = 0 if is_place else since_place + 1
                        inputs = (prev_input, network_input)
                        if prev_input is None:
                            waiting.append([frame, pre.duration_ms, inputs, None])  # the first usable frame
                        else:
                            waiting.append([frame, pre.duration_ms, inputs, _WAITING])
                            self._board.put("pose", _Job(frame.index, inputs, frame.arrival_s))
                        if is_place:
                            self._board.put("place", _Job(frame.index, (network_input,), frame.arrival_s, n))
                        prev_input = network_input
            else:
                result: _Result = item
                for entry in waiting:
                    if entry[0].index == result.frame:
                        entry[3] = result
                        break
            while waiting and waiting[0][3] is not _WAITING:
                frame, pre_ms, inputs, answer = waiting.popleft()
                ready_s = put_s if isinstance(answer, _Result) else self._now()
                if isinstance(answer, str):
                    self._bridged.append((frame.index, answer))

                    def bridged(reason=answer):
                        return np.asarray(host.bridge(reason) if host is not None else last_motion, dtype=float)

                    work = bridged
                elif answer is None:
                    def first(i=inputs, f=frame.index):
                        if host is None:
                            return np.zeros(6)
                        return np.asarray(host.first(i[1], self._depth_on_accelerator(f)), dtype=float)

                    work = first
                else:
                    def work(i=inputs, r=answer):
                        return self._pose_host(*i, r.value, self._depth_on_accelerator(r.frame))
                keyframes_before = 0 if host is None else len(host.keyframes)
                self._host_wait_ms = 0.0
                # the pose CNN alone answers from the last *used* frame; a host VO stage and a bridge
                # answer from the previous frame (bridged or not)
                base = left_world_from_used if host is None and isinstance(answer, _Result) else left_world_from_cam
                (left_world_new, _), post = log.run(
                    "post", frame.index, ready_s, lambda w=base, do=work: self._compose(w, do()),
                )
                left_prev_from_cam = se3_inverse(left_world_from_cam) @ left_world_new
                cam0_prev_from_cam = self._cam0_from_left @ left_prev_from_cam @ self._left_from_cam0
                left_world_from_cam = left_world_new
                if not isinstance(answer, str):
                    left_world_from_used = left_world_new
                is_keyframe = host is not None and len(host.keyframes) > keyframes_before
                if is_keyframe:
                    self._keyframes.append(frame.index)
                last_motion = vec6_from_se3(left_prev_from_cam)
                world_from_cam = self._cam0_from_left @ left_world_from_cam @ self._left_from_cam0
                self._finish_pose(log, frame, world_from_cam, cam0_prev_from_cam if have_pose else None, post.end_s,
                                  is_keyframe, answer if isinstance(answer, str) else None)
                have_pose = True
                scheduler.record(Stage.T2, pre_ms + post.duration_ms - self._host_wait_ms)
        self._board.put("pose", _END)
        log.frame = None
        self._outputs.put(_END)

    def _finish_pose(self, log: _ThreadLog, frame: _Frame, world_from_cam: np.ndarray, prev_from_cam: np.ndarray | None,
                     out_s: float, keyframe: bool = False, bridged: str | None = None) -> None:
        self._world_from_cam[frame.index] = world_from_cam
        self._pose_out_s[frame.index] = out_s
        self._slots.release()
        self._emit(log, PoseOutput(frame.index, world_from_cam, prev_from_cam, frame.arrival_s, out_s, frame.late,
                                   keyframe, bridged))

    def _accelerator(self, log: _ThreadLog) -> None:
        """CNN jobs in priority order: depth, pose, the next segment of a running place job, a new
        place job. A segmented place job (``stages.place_segments``) runs one segment per job and
        queues the rest as a ``_Segment``, so that pose jobs that arrived meanwhile go first."""
        stages = self.stages
        scheduler = self.scheduler
        segments = stages.place_segments
        ending = False
        while True:
            got = self._board.take(("depth", "pose", "segment", "place"), block=not ending)
            if got is None:
                break  # ending and no place job left
            lane, job, put_s = got
            if job is _END:
                ending = True  # every pose job is done; drain the place jobs still queued
                continue
            if lane == "depth":
                value, event = log.run("depth_cnn", job.frame, put_s, lambda j=job: stages.depth_cnn(*j.inputs))
                self._depth_jobs.append((job.frame, event.duration_ms))
                self._vo_inbox.put("depth", _Result(job.frame, value))
            elif lane == "pose":
                value, event = log.run("pose_cnn", job.frame, put_s, lambda j=job: stages.pose_cnn(*j.inputs))
                scheduler.record(Stage.T1, event.duration_ms + self._depth_per_frame_ms(job.frame))
                self._vo_inbox.put("result", _Result(job.frame, value))
            elif segments is None:
                value, event = log.run("place_cnn", job.frame, put_s, lambda j=job: stages.place_cnn(*j.inputs))
                scheduler.record(Stage.T0, event.duration_ms)
                self._place_inbox.put("features", _Job(job.frame, (value,), job.arrival_s, job.n))
            else:
                step = job if lane == "segment" else _Segment(job, 0, job.inputs[0], 0.0, 0.0)
                value, event = log.run("place_seg", step.job.frame, put_s,
                                       lambda g=segments[step.index], x=step.value: g(x))
                total_ms = step.total_ms + event.duration_ms
                longest_ms = max(step.longest_ms, event.duration_ms)
                if step.index + 1 < len(segments):
                    self._board.put("segment", _Segment(step.job, step.index + 1, value, total_ms, longest_ms))
                else:
                    scheduler.record(Stage.T0, total_ms)
                    scheduler.record_segment(longest_ms)
                    place = step.job
                    self._place_inbox.put("features", _Job(place.frame, (value,), place.arrival_s, place.n))
        log.frame = None
        self._place_inbox.put("features", _END)

    def _host_netvlad(self, log: _ThreadLog) -> None:
        stages = self.stages
        while True:
            _, job, put_s = self._place_inbox.take(("features",))
            if job is _END:
                break
            code, event = log.run("vlad_pca", job.frame, put_s, lambda j=job: self._code(stages.place_host(*j.inputs)))
            self.scheduler.record(Stage.T3, event.duration_ms)
            self._code_frames.append(job.frame)
            self._codes.append(code)
            self._emit(log, CodeOutput(job.frame, code, job.n, job.arrival_s, event.end_s))
        log.frame = None
        self._outputs.put(_END)
