"""Loop verification and pose-graph optimisation beside the message path of the live server.

The map server's message handlers are cheap (an odometry step is appended, a place code goes
through faiss) except for two steps: verifying a loop candidate (two images fetched from the
robots, the pose CNN run twice) and re-optimising the pose graph (GTSAM, 0.05-1 s on a few
thousand nodes). Run on the thread that takes the messages, a burst of candidates stops
ingestion: no message is acknowledged while the pose CNN or GTSAM runs. This module moves both
off that thread. The ingestion side hands over the images the new candidates need
(:meth:`LoopWorker.submit_fetch`) and says when odometry has made an optimisation due
(:meth:`LoopWorker.request_optimisation`); everything else happens on the worker.

Modes (:class:`LoopMode`)
-------------------------
``inline``
    Everything on the caller's thread, at once (:class:`InlineLoops`): the server as it was,
    and the deterministic choice for tests (the map depends only on the order of the messages).
``thread``
    A second thread fetches, verifies and optimises. Useful for the pose CNN (torch releases
    the GIL in its kernels: a Python thread beside a forward pass kept 27 of 30 of its 1 ms
    ticks, longest gap 4 ms), not for the optimisation: GTSAM's Python wrapper holds the GIL
    during ``optimize()`` (the same probe got 9 of about 750 ticks during a 0.83 s GNC run,
    longest gap 550 ms), so ingestion still stops for every optimisation.
``process`` (default)
    The second thread fetches and verifies; each optimisation is solved in one child process
    (``spawn``, started with the worker and warmed up by importing GTSAM), the worker thread
    waiting on it without the GIL. The problem crosses as a pickle of arrays
    (:class:`~dslam.server.merge.GraphProblem`, about 128 B per received frame).

Scheduling and bounds
---------------------
Fetches are done in the order they were submitted (FIFO). A verified loop makes an
optimisation due; a due optimisation runs once ``optimise_interval_s`` has passed since the end
of the previous one (between fetches if candidates keep coming). Loops verified in between share
one optimisation, and the optimiser takes at most about half the time of a core even when each
run lasts as long as the interval (a batch re-optimisation of a few thousand nodes: 0.05-1 s). The queue holds at most ``queue_size`` fetches; one that does not fit drops the
candidates that needed its image (reason ``"loop worker queue full"``). Since the map server
keeps at most ``max_pending`` candidates waiting (two images each), the default
``queue_size`` = 64 is reached only when candidates come faster than the robots answer.

Locking and the store
---------------------
One lock, the owner's, serialises every call into the :class:`~dslam.server.merge.MapServer`.
The worker holds it only for the quick parts (``add_image``, ``record_verification``,
``graph_problem``, ``apply_graph``, ``cancel_pending``), never while a fetch, a verification or
an optimisation runs. The worker writes nothing to disk: the owner's commits
(:mod:`dslam.server.node`) read the loop records and the map under the lock, so each commit
holds a consistent state. A decision made but not yet committed when the process dies is lost
with it and made again after the restart (the candidate is still pending in the store).

Determinism
-----------
With a worker, which candidates are dropped at ``max_pending`` and how often the graph is
optimised depend on timing; the candidates themselves (the place-code index) and the final
map after :meth:`LoopWorker.drain` and one last :meth:`LoopWorker.optimise_now` over all
odometry do not, up to the optimiser's warm start. Tests that compare maps exactly use
``inline``.
"""
from __future__ import annotations

import enum
import logging
import math
import multiprocessing
import os
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from dslam.server.graph import PoseGraphResult
from dslam.server.heap import HeapConfig, trim_heap, tune_heap
from dslam.server.merge import GraphProblem, MapServer, MapUpdate

__all__ = [
    "InlineLoops",
    "LoopMode",
    "LoopRunner",
    "LoopWorker",
    "LoopWorkerConfig",
    "make_loop_runner",
    "solve_graph_problem",
]

log = logging.getLogger(__name__)

#: ``fetch(robot, frame) -> (H, W, 3) uint8 image, or None`` when the robot does not send it.
ImageFetcher = Callable[[str, int], "np.ndarray | None"]
#: Receives the map updates of an optimisation (called outside the lock).
UpdatePublisher = Callable[[list[MapUpdate]], None]


class LoopMode(str, enum.Enum):
    """Where verification and optimisation run (module docstring)."""

    INLINE = "inline"
    THREAD = "thread"
    PROCESS = "process"


@dataclass(frozen=True)
class LoopWorkerConfig:
    """``mode``: see :class:`LoopMode`. ``queue_size``: image fetches waiting for the worker at
    most. ``optimise_interval_s``: the least time from the end of one optimisation to the start
    of the next (seconds); loops verified meanwhile wait and share the next one.
    ``nice_increment``: the worker thread and the optimiser process run this much nicer than the
    server (Linux scheduling priority, 0 to 19), so that on a busy machine the message path gets
    a core first and the loop work takes what is left."""

    mode: LoopMode = LoopMode.PROCESS
    queue_size: int = 64
    optimise_interval_s: float = 1.0
    nice_increment: int = 5

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", LoopMode(self.mode))
        if self.queue_size < 1:
            raise ValueError(f"LoopWorkerConfig.queue_size must be >= 1, got {self.queue_size}")
        if not self.optimise_interval_s >= 0:
            raise ValueError(f"LoopWorkerConfig.optimise_interval_s must be >= 0, got {self.optimise_interval_s}")
        if not 0 <= self.nice_increment <= 19:
            raise ValueError(f"LoopWorkerConfig.nice_increment must be in 0..19, got {self.nice_increment}")


def solve_graph_problem(problem: GraphProblem) -> PoseGraphResult:
    """``problem.solve()``, as a module-level function for a process pool."""
    return problem.solve()


def _solve_and_trim(problem: GraphProblem, trim: bool) -> PoseGraphResult:
    """In the optimiser process: solve, then hand the solver's freed memory back (``trim``)."""
    result = problem.solve()
    if trim:
        trim_heap()
    return result


#: How often the optimiser process checks that the server is still alive (seconds).
PARENT_CHECK_S = 1.0


def _lower_priority(increment: int, thread_id: int = 0) -> None:
    """Make the calling process (``thread_id`` 0) or one of its threads (a native thread id:
    Linux schedules threads on their own) ``increment`` nicer; where that is not possible, leave it."""
    if increment <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        current = os.getpriority(os.PRIO_PROCESS, thread_id)
        os.setpriority(os.PRIO_PROCESS, thread_id, min(19, current + increment))
    except OSError as err:
        log.debug("server: could not lower the loop worker's priority: %s", err)


def _start_optimiser_process(parent_pid: int, nice_increment: int = 0, heap: HeapConfig | None = None) -> None:
    """Initialiser of the optimiser process: tune its allocator as the server's (``heap``),
    import GTSAM once, and leave when the server dies.

    A process pool's worker never notices a parent killed with SIGKILL (it holds both ends of
    its own call-queue pipe, so it waits for ever); a daemon thread polls ``os.getppid()`` and
    ends the process once the server is gone (measured: without it, the fault test's killed
    server left its optimiser behind)."""
    _lower_priority(nice_increment)
    if heap is not None:
        tune_heap(heap)
    import gtsam  # noqa: F401 - paid once, at start, not at the first loop

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_CHECK_S)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _ready() -> bool:
    return True


class LoopRunner(Protocol):
    """What the server node needs of :class:`InlineLoops` and :class:`LoopWorker`."""

    def submit_fetch(self, robot: str, frame: int) -> None: ...
    def request_optimisation(self) -> None: ...
    def idle(self) -> bool: ...
    def drain(self, timeout_s: float | None = None) -> bool: ...
    def optimise_now(self) -> list[MapUpdate]: ...  # the final one: fresh, not warm-started
    def queue_depth(self) -> int: ...
    def stats(self) -> dict: ...
    def close(self) -> None: ...


class _Counters:
    """Figures both runners report (:meth:`stats`)."""

    def __init__(self) -> None:
        self.fetches = 0
        self.from_memory = 0
        self.fetches_failed = 0
        self.dropped_queue_full = 0
        self.verifications = 0
        self.verify_ms_total = 0.0
        # per kind ("with_depth" / "without_depth"): [count, wall ms, CPU ms of the worker thread]
        self.verify_kinds: dict[str, list[float]] = {"with_depth": [0, 0.0, 0.0], "without_depth": [0, 0.0, 0.0]}
        self.optimisations = 0
        self.optimise_ms_total = 0.0
        self.optimise_ms_max = 0.0
        self.errors: list[str] = []
        self.queue_depth_max = 0

    def record_optimisation(self, elapsed_ms: float) -> None:
        self.optimisations += 1
        self.optimise_ms_total += elapsed_ms
        self.optimise_ms_max = max(self.optimise_ms_max, elapsed_ms)

    def to_dict(self, mode: LoopMode) -> dict:
        return {
            "mode": mode.value,
            "fetches": self.fetches,
            "images_from_memory": self.from_memory,
            "fetches_failed": self.fetches_failed,
            "dropped_queue_full": self.dropped_queue_full,
            "verifications": self.verifications,
            "verify_ms_mean": self.verify_ms_total / self.verifications if self.verifications else None,
            **{f"verify_{kind}": {"count": int(n), "wall_ms_mean": wall / n if n else None,
                                  "cpu_ms_mean": cpu / n if n else None}
               for kind, (n, wall, cpu) in self.verify_kinds.items()},
            "optimisations": self.optimisations,
            "optimise_ms_mean": self.optimise_ms_total / self.optimisations if self.optimisations else None,
            "optimise_ms_max": self.optimise_ms_max if self.optimisations else None,
            "queue_depth_max": self.queue_depth_max,
            "errors": self.errors[:100],
        }


class _LoopSteps:
    """The steps both runners share: one fetch with its verifications, one optimisation."""

    def __init__(self, server: MapServer, lock: threading.RLock, fetch: ImageFetcher, publish: UpdatePublisher) -> None:
        self.server, self.lock, self.fetch, self.publish = server, lock, fetch, publish
        self.counters = _Counters()

    def fetch_and_verify(self, robot: str, frame: int) -> bool:
        """Fetch one image (from the map server's memory when it holds or caches it, else from
        the robot), verify the candidates it completes; True when a loop was accepted."""
        with self.lock:
            image = self.server.image_in_memory(robot, frame)
        if image is None:
            self.counters.fetches += 1
            try:
                image = self.fetch(robot, frame)
            except Exception as err:  # noqa: BLE001 - a failed fetch is the robot's problem, not the server's
                self.report_error(f"fetch {robot}/{frame}", err)
                image = None
        else:
            self.counters.from_memory += 1
        with self.lock:
            if image is None:
                self.counters.fetches_failed += 1
                dropped = self.server.cancel_pending(robot, reason=f"robot {robot} did not send frame {frame}")
                log.warning("server: no image %s/%d (%d candidates dropped)", robot, frame, dropped)
                return False
            jobs = self.server.add_image(robot, frame, image)
        accepted = False
        for job in jobs:
            tick, cpu_tick = time.perf_counter(), time.thread_time()
            try:
                result = self.server.verify(job)  # no lock: reads nothing that messages change
            except Exception as err:  # noqa: BLE001 - one failed pair must not stop the worker
                self.report_error(f"verifying loop {job.number}", err)
                with self.lock:
                    self.server.abandon_verification(job.number, f"verification failed: {type(err).__name__}")
                continue
            wall_ms, cpu_ms = 1e3 * (time.perf_counter() - tick), 1e3 * (time.thread_time() - cpu_tick)
            self.counters.verifications += 1
            self.counters.verify_ms_total += wall_ms
            kind = self.counters.verify_kinds["with_depth" if job.camera is not None else "without_depth"]
            kind[0] += 1
            kind[1] += wall_ms
            kind[2] += cpu_ms
            with self.lock:
                accepted |= self.server.record_verification(job.number, result)
        return accepted

    def optimise(self, solve: Callable[[GraphProblem], PoseGraphResult], fresh: bool = False) -> list[MapUpdate]:
        """Take the problem under the lock, ``solve`` it outside, apply it under the lock."""
        with self.lock:
            problem = self.server.graph_problem(fresh)
        if problem is None:
            return []
        tick = time.perf_counter()
        result = solve(problem)
        self.counters.record_optimisation(1e3 * (time.perf_counter() - tick))
        with self.lock:
            return self.server.apply_graph(problem, result)

    def report_error(self, what: str, err: BaseException) -> None:
        self.counters.errors.append(f"{what}: {type(err).__name__}: {err}")
        log.error("server: %s failed: %s: %s", what, type(err).__name__, err)


class InlineLoops:
    """Fetch, verify and optimise at once on the caller's thread (``LoopMode.INLINE``)."""

    def __init__(self, server: MapServer, lock: threading.RLock, fetch: ImageFetcher, publish: UpdatePublisher) -> None:
        self._steps = _LoopSteps(server, lock, fetch, publish)

    def submit_fetch(self, robot: str, frame: int) -> None:
        if self._steps.fetch_and_verify(robot, frame):
            self._steps.publish(self._steps.optimise(solve_graph_problem))

    def request_optimisation(self) -> None:
        self._steps.publish(self._steps.optimise(solve_graph_problem))

    def idle(self) -> bool:
        return True

    def drain(self, timeout_s: float | None = None) -> bool:
        return True

    def optimise_now(self) -> list[MapUpdate]:
        return self._steps.optimise(solve_graph_problem, fresh=True)

    def queue_depth(self) -> int:
        return 0

    def stats(self) -> dict:
        return self._steps.counters.to_dict(LoopMode.INLINE)

    def close(self) -> None:
        pass


_STOP = object()
_WAKE = object()


class LoopWorker:
    """Fetches, verifications and optimisations on a second thread (``thread``), the
    optimisations solved in a child process (``process``); see the module docstring.

    ``lock`` is the owner's lock around every call into ``server``; ``fetch`` and ``publish``
    run on the worker thread (``publish`` also on the caller's, from :meth:`optimise_now`).
    """

    def __init__(self, server: MapServer, lock: threading.RLock, fetch: ImageFetcher, publish: UpdatePublisher,
                 config: LoopWorkerConfig = LoopWorkerConfig(), heap: HeapConfig | None = None) -> None:
        if config.mode is LoopMode.INLINE:
            raise ValueError("LoopWorker: mode 'inline' needs no worker (use InlineLoops)")
        self.config = config
        self._steps = _LoopSteps(server, lock, fetch, publish)
        self._queue: queue.Queue = queue.Queue(maxsize=config.queue_size + 1)  # + 1: room for one wake-up
        self._due = False  # an optimisation is due; read and written under _due_lock
        self._due_lock = threading.Lock()
        self._optimising = False
        self._last_optimised_s = -math.inf  # the first optimisation need not wait
        self._changed = threading.Condition()
        self._pool: ProcessPoolExecutor | None = None
        self._heap = heap
        self._trim_child = heap is not None and heap.enabled and heap.trim_every_s > 0
        if config.mode is LoopMode.PROCESS:
            self._pool = self._start_pool()
        self._thread = threading.Thread(target=self._run, name="loop-worker", daemon=True)
        self._thread.start()

    def _start_pool(self) -> ProcessPoolExecutor:
        pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_start_optimiser_process,
                                   initargs=(os.getpid(), self.config.nice_increment, self._heap))
        pool.submit(_ready)  # start the child now, not at the first loop
        return pool

    # -- the owner's side ---------------------------------------------------------------------

    def submit_fetch(self, robot: str, frame: int) -> None:
        """Queue the fetch of ``robot``'s ``frame``; when the queue is full, the candidates that
        need that image are dropped instead (never blocks)."""
        if self._queue.unfinished_tasks >= self.config.queue_size:
            self._drop_full(robot, frame)
            return
        try:
            self._queue.put_nowait((robot, int(frame)))
        except queue.Full:
            self._drop_full(robot, frame)
            return
        self._steps.counters.queue_depth_max = max(self._steps.counters.queue_depth_max, self._queue.qsize())

    def _drop_full(self, robot: str, frame: int) -> None:
        with self._steps.lock:
            dropped = self._steps.server.cancel_pending(robot, reason="loop worker queue full", frame=frame)
        self._steps.counters.dropped_queue_full += dropped

    def request_optimisation(self) -> None:
        """Make an optimisation due (e.g. odometry has let a waiting loop into the graph)."""
        with self._due_lock:
            self._due = True
        try:
            self._queue.put_nowait(_WAKE)
        except queue.Full:
            pass  # the worker is busy with a full queue: it sees the flag after its next fetch

    def queue_depth(self) -> int:
        """Fetches waiting (the one being worked on included)."""
        return self._queue.unfinished_tasks

    def idle(self) -> bool:
        """Nothing queued, nothing running, no optimisation due."""
        with self._due_lock:
            due = self._due  # read before _optimising: the worker sets _optimising before clearing _due
        return self._queue.unfinished_tasks == 0 and not due and not self._optimising

    def drain(self, timeout_s: float | None = None) -> bool:
        """Wait until :meth:`idle` (every queued fetch done, every due optimisation run); False
        when ``timeout_s`` passed first or the worker has stopped."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._changed:
            while not self.idle():
                if not self._thread.is_alive():
                    return False
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._changed.wait(0.1 if left is None else min(left, 0.1))
        return True

    def optimise_now(self) -> list[MapUpdate]:
        """One optimisation on the caller's thread (its solve in the child process in
        ``process`` mode), e.g. the final one after :meth:`drain`: from the odometry and the
        joining loops, not the last map (:meth:`MapServer.optimise` ``fresh``), so the final map
        does not depend on the order the loops came in. Returns the updates (the caller publishes them)."""
        return self._steps.optimise(self._solve, fresh=True)

    def stats(self) -> dict:
        out = self._steps.counters.to_dict(self.config.mode)
        out["queue_depth_now"] = self.queue_depth()
        return out

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop after the job in hand (queued fetches are abandoned), stop the child process."""
        if self._thread.is_alive():
            while True:
                try:
                    self._queue.get_nowait()
                    self._queue.task_done()
                except queue.Empty:
                    break
            self._queue.put(_STOP)
            self._thread.join(timeout_s)
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    # -- the worker thread ----------------------------------------------------------------

    def _run(self) -> None:
        _lower_priority(self.config.nice_increment, threading.get_native_id())
        while True:
            with self._due_lock:
                due = self._due
            wait_s = None if not due else self._last_optimised_s + self.config.optimise_interval_s - time.monotonic()
            try:
                item = self._queue.get(timeout=wait_s) if wait_s is None or wait_s > 0 else self._queue.get_nowait()
            except queue.Empty:
                item = None
            try:
                if item is _STOP:
                    return
                if isinstance(item, tuple):
                    try:
                        accepted = self._steps.fetch_and_verify(*item)
                    except Exception as err:  # noqa: BLE001 - the worker must outlive any one candidate
                        self._steps.report_error(f"loop work on {item[0]}/{item[1]}", err)
                        accepted = False
                    if accepted:
                        with self._due_lock:
                            self._due = True
                interval_passed = time.monotonic() - self._last_optimised_s >= self.config.optimise_interval_s
                with self._due_lock:
                    run = self._due and interval_passed
                    if run:
                        self._optimising = True
                        self._due = False
                if run:
                    try:
                        self._steps.publish(self._steps.optimise(self._solve))
                    except Exception as err:  # noqa: BLE001 - keep serving; the next loop tries again
                        self._steps.report_error("optimisation", err)
                    finally:
                        self._last_optimised_s = time.monotonic()
                        self._optimising = False
            finally:
                if item is not None:
                    self._queue.task_done()
                with self._changed:
                    self._changed.notify_all()

    def _solve(self, problem: GraphProblem) -> PoseGraphResult:
        if self._pool is None:
            return problem.solve()
        try:
            return self._pool.submit(_solve_and_trim, problem, self._trim_child).result()
        except BrokenProcessPool:
            log.error("server: the optimiser process died; starting a new one")
            self._pool = self._start_pool()
            return self._pool.submit(_solve_and_trim, problem, self._trim_child).result()


def make_loop_runner(server: MapServer, lock: threading.RLock, fetch: ImageFetcher, publish: UpdatePublisher,
                     config: LoopWorkerConfig = LoopWorkerConfig(), heap: HeapConfig | None = None) -> InlineLoops | LoopWorker:
    """:class:`InlineLoops` for ``LoopMode.INLINE``, else a started :class:`LoopWorker`; ``heap``:
    the allocator settings of the optimiser process (and a trim after each solve there)."""
    if config.mode is LoopMode.INLINE:
        return InlineLoops(server, lock, fetch, publish)
    return LoopWorker(server, lock, fetch, publish, config, heap)
