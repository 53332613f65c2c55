"""The NetVLAD period N of the per-robot pipeline: the inequalities of the paper's eqs. 2-4, solved
for measured stage times, and re-solved online as the timings drift.

Stage times (milliseconds, one job each)
----------------------------------------
``T0``  place CNN (NetVLAD encoder) on the accelerator, one image.
``T1``  pose CNN on the accelerator, one image pair.
``T2``  host VO work per frame: pre-processing (resize, normalise) plus pose composition.
``T3``  host NetVLAD work per code: VLAD pooling plus PCA whitening.
``T_f`` the camera's frame period.

The accelerator runs the pose CNN on every frame and the place CNN on every N-th frame (VO first
when both wait). The pipeline keeps up with the camera when, over one period of N frames,

* eq. 2 (accelerator):  ``N * T_f > T0 + N * T1``             (N pose jobs and one place job fit)
* eq. 3 (host VO):      ``N * T_f > T0 + T1 + (N - 1) * T2``  (the VO host catches up after the
  place job has delayed its input)
* eq. 4 (host NetVLAD): ``N * T_f > T3``                      (one code is pooled per period)

:func:`solve_n` returns the smallest ``N >= 1`` satisfying all three with a safety *margin*: each
right-hand side is multiplied by ``1 + margin`` (default :data:`DEFAULT_MARGIN` = 0.1, i.e. every
inequality must hold with 10 % of the right-hand side to spare). With the paper's Table I
(T0 66, T1 3, T2 10, T3 354 ms at T_f = 50 ms) eqs. 2 and 3 need N >= 2 and eq. 4 needs N >= 8
(8 * 50 = 400 > 1.1 * 354 = 389.4, while 7 * 50 = 350 is not), so N = 8, bound by eq. 4, as the
paper chose.

No N exists when ``(1 + margin) * T1 >= T_f`` or ``(1 + margin) * T2 >= T_f``: the pose CNN or the
host VO alone cannot keep up with the camera, however rarely NetVLAD runs.

Segmented place CNN
-------------------
When the accelerator runs a long place CNN in segments (:mod:`dslam.runtime.segments`: the
encoder's graph cut at its pooling layers, each segment a job, pose jobs first between them), a
frame's pose job waits for at most the segment that is running, not for the whole place job. Eq. 3
then holds with ``T0s``, the longest segment of a place job, in place of ``T0``:

* eq. 3 (host VO, segmented):  ``N * T_f > T0s + T1 + (N - 1) * T2``

while eq. 2 keeps ``T0``, the sum of the segments (the accelerator still does all of the work in
each period). :attr:`StageTimes.t0_segment_ms` carries ``T0s``; ``None`` (the default) means the
place CNN runs in one piece (``T0s = T0``).

Online
------
:class:`StageTimings` keeps the last ``window`` samples of each stage (median and 95th percentile);
:class:`AdaptiveScheduler` re-solves N from them on every call of :meth:`AdaptiveScheduler.update`
and changes N with hysteresis: it raises N at once when the current N no longer satisfies the
inequalities, and lowers it only when a smaller N satisfies them with ``margin + hysteresis`` for
``patience`` consecutive evaluations. Each change is logged (``logging`` at INFO, and kept in
:attr:`AdaptiveScheduler.changes`) with its time, the old and new N and the timings that caused it.
"""
from __future__ import annotations

import logging
import math
import threading
from collections import deque
from dataclasses import asdict, dataclass
from enum import Enum
from typing import Literal

import numpy as np

__all__ = [
    "DEFAULT_MARGIN",
    "PAPER_FRAME_PERIOD_MS",
    "PAPER_N",
    "PAPER_TIMES",
    "AdaptiveScheduler",
    "Inequality",
    "NBudget",
    "ScheduleChange",
    "ScheduleSolution",
    "SchedulerConfig",
    "SlidingWindow",
    "Stage",
    "StageTimes",
    "StageTimings",
    "TimingStats",
    "budget_for_n",
    "inequality_slack_ms",
    "solve_n",
]

logger = logging.getLogger(__name__)

#: Fraction by which every right-hand side of eqs. 2-4 is inflated before it is compared.
DEFAULT_MARGIN = 0.1


class Stage(str, Enum):
    """The four timed stages, named by their symbol in the paper's Table I."""

    T0 = "T0"  # place CNN on the accelerator
    T1 = "T1"  # pose CNN on the accelerator
    T2 = "T2"  # host VO: pre-processing + pose composition
    T3 = "T3"  # host NetVLAD: VLAD + PCA

    @property
    def description(self) -> str:
        return _STAGE_DESCRIPTIONS[self]


_STAGE_DESCRIPTIONS = {
    Stage.T0: "place CNN (accelerator)",
    Stage.T1: "pose CNN (accelerator)",
    Stage.T2: "VO pre/post-processing (host)",
    Stage.T3: "VLAD + PCA (host)",
}


class Inequality(str, Enum):
    """The three constraints on N (see the module docstring)."""

    ACCELERATOR = "eq2"  # N*Tf > T0 + N*T1
    VO_HOST = "eq3"  # N*Tf > T0 + T1 + (N-1)*T2, T0s for T0 when the place CNN runs in segments
    PLACE_HOST = "eq4"  # N*Tf > T3

    @property
    def formula(self) -> str:
        return _FORMULAS[self]


_FORMULAS = {
    Inequality.ACCELERATOR: "N*Tf > T0 + N*T1 (accelerator)",
    Inequality.VO_HOST: "N*Tf > T0 + T1 + (N-1)*T2 (host VO)",
    Inequality.PLACE_HOST: "N*Tf > T3 (host NetVLAD)",
}


@dataclass(frozen=True)
class StageTimes:
    """One value per stage, in milliseconds (see the module docstring for what each one times)."""

    t0_ms: float
    t1_ms: float
    t2_ms: float
    t3_ms: float
    #: the longest segment of a place-CNN job when it runs in segments (module docstring); None: one piece
    t0_segment_ms: float | None = None

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if value is None and name == "t0_segment_ms":
                continue
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"StageTimes: {name} must be a finite non-negative time, got {value}")

    @property
    def t0_wait_ms(self) -> float:
        """How long a place job can hold a pose job back: its longest segment, or all of it (eq. 3)."""
        return self.t0_ms if self.t0_segment_ms is None else self.t0_segment_ms

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


#: The paper's Table I (ms) and its choice of N at 20 fps.
PAPER_TIMES = StageTimes(t0_ms=66.0, t1_ms=3.0, t2_ms=10.0, t3_ms=354.0)
PAPER_FRAME_PERIOD_MS = 50.0
PAPER_N = 8


def _check_common(frame_period_ms: float, margin: float) -> None:
    if not math.isfinite(frame_period_ms) or frame_period_ms <= 0:
        raise ValueError(f"frame period must be a positive number of ms, got {frame_period_ms}")
    if not math.isfinite(margin) or margin < 0:
        raise ValueError(f"safety margin must be a non-negative fraction, got {margin}")


def inequality_slack_ms(
    times: StageTimes, n: int, frame_period_ms: float, margin: float = DEFAULT_MARGIN
) -> dict[Inequality, float]:
    """``N * T_f - (1 + margin) * rhs`` of each inequality in ms; N satisfies one when it is > 0."""
    _check_common(frame_period_ms, margin)
    if n < 1:
        raise ValueError(f"N must be >= 1, got {n}")
    scale = 1.0 + margin
    available = n * frame_period_ms
    return {
        Inequality.ACCELERATOR: available - scale * (times.t0_ms + n * times.t1_ms),
        Inequality.VO_HOST: available - scale * (times.t0_wait_ms + times.t1_ms + (n - 1) * times.t2_ms),
        Inequality.PLACE_HOST: available - scale * times.t3_ms,
    }


@dataclass(frozen=True)
class ScheduleSolution:
    """What :func:`solve_n` found.

    ``n``: the smallest N satisfying eqs. 2-4 with the margin, or ``None`` when there is none.
    ``n_per_inequality``: the smallest N each inequality alone allows (``None``: none does).
    ``binding``: the inequalities that decide ``n`` (those needing exactly ``n``), or, when
    there is no solution, those that cannot be met. ``reason``: one sentence for people.
    """

    n: int | None
    times: StageTimes
    frame_period_ms: float
    margin: float
    n_per_inequality: dict[Inequality, int | None]
    binding: tuple[Inequality, ...]
    reason: str

    @property
    def feasible(self) -> bool:
        return self.n is not None

    def to_dict(self) -> dict:
        return {
            "N": self.n,
            "feasible": self.feasible,
            "times_ms": self.times.to_dict(),
            "Tf_ms": self.frame_period_ms,
            "margin": self.margin,
            "n_per_inequality": {eq.value: n for eq, n in self.n_per_inequality.items()},
            "binding": [eq.value for eq in self.binding],
            "reason": self.reason,
        }


def _smallest_n(numerator: float, per_frame: float) -> int | None:
    """Smallest integer N >= 1 with ``N * per_frame > numerator``; None when ``per_frame <= 0``."""
    if per_frame <= 0:
        return None
    return max(1, math.floor(numerator / per_frame) + 1)


def solve_n(
    times: StageTimes, frame_period_ms: float, margin: float = DEFAULT_MARGIN, n_max: int | None = None
) -> ScheduleSolution:
    """The smallest NetVLAD period N >= 1 satisfying eqs. 2-4 with ``margin`` (module docstring).

    ``n_max`` caps N (e.g. the agent wants a code at least every ``n_max`` frames); a larger
    requirement is reported as no solution. Raises ``ValueError`` for a non-positive frame period,
    a negative margin or ``n_max < 1``.
    """
    _check_common(frame_period_ms, margin)
    if n_max is not None and n_max < 1:
        raise ValueError(f"n_max must be >= 1, got {n_max}")
    scale = 1.0 + margin
    tf = frame_period_ms
    # each inequality rearranged to N * per_frame > numerator
    per_inequality: dict[Inequality, int | None] = {
        Inequality.ACCELERATOR: _smallest_n(scale * times.t0_ms, tf - scale * times.t1_ms),
        Inequality.VO_HOST: _smallest_n(scale * (times.t0_wait_ms + times.t1_ms - times.t2_ms), tf - scale * times.t2_ms),
        Inequality.PLACE_HOST: _smallest_n(scale * times.t3_ms, tf),
    }
    # floor() of a ratio can land one off where the ratio is an integer up to rounding: settle
    # each value against the inequality itself
    for eq, n in per_inequality.items():
        if n is None:
            continue
        while inequality_slack_ms(times, n, tf, margin)[eq] <= 0:
            n += 1
        while n > 1 and inequality_slack_ms(times, n - 1, tf, margin)[eq] > 0:
            n -= 1
        per_inequality[eq] = n

    impossible = tuple(eq for eq, n in per_inequality.items() if n is None)
    if impossible:
        slow = []
        if scale * times.t1_ms >= tf:
            slow.append(f"the pose CNN (T1 = {times.t1_ms:.1f} ms)")
        if scale * times.t2_ms >= tf:
            slow.append(f"the host VO (T2 = {times.t2_ms:.1f} ms)")
        reason = (
            f"no N exists: {' and '.join(slow)} alone cannot keep up with the camera "
            f"(T_f = {tf:.1f} ms, margin {margin:.0%}); VO itself is too slow, however rarely NetVLAD runs"
        )
        return ScheduleSolution(None, times, tf, margin, per_inequality, impossible, reason)
    n = max(per_inequality.values())
    binding = tuple(eq for eq, value in per_inequality.items() if value == n)
    if n_max is not None and n > n_max:
        reason = f"no N <= {n_max} exists: {', '.join(eq.formula for eq in binding)} needs N = {n}"
        return ScheduleSolution(None, times, tf, margin, per_inequality, binding, reason)
    reason = f"N = {n}, bound by {', '.join(eq.formula for eq in binding)}"
    return ScheduleSolution(n, times, tf, margin, per_inequality, binding, reason)


@dataclass(frozen=True)
class NBudget:
    """The largest place-recognition times a given N tolerates (strict upper bounds, ms).

    ``t0_max_ms``: the place CNN must take less than this (eqs. 2 and 3, with T1 and T2 as given;
    segmented: eq. 2 alone); ``t3_max_ms``: VLAD + PCA must take less than this (eq. 4);
    ``t0_segment_max_ms`` (segmented only, else None): each segment must take less than this (eq. 3).
    Negative when T1 / T2 leave no room.
    """

    n: int
    t0_max_ms: float
    t3_max_ms: float
    t0_segment_max_ms: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def budget_for_n(
    n: int, t1_ms: float, t2_ms: float, frame_period_ms: float, margin: float = DEFAULT_MARGIN,
    segmented: bool = False,
) -> NBudget:
    """What the NetVLAD stages would need for period ``n``: eqs. 2-4 solved for T0 and T3 (and, for a
    ``segmented`` place CNN, eq. 3 for its longest segment instead of T0)."""
    _check_common(frame_period_ms, margin)
    if n < 1:
        raise ValueError(f"N must be >= 1, got {n}")
    available = n * frame_period_ms / (1.0 + margin)
    eq2 = available - n * t1_ms
    eq3 = available - t1_ms - (n - 1) * t2_ms
    if segmented:
        return NBudget(n=n, t0_max_ms=eq2, t3_max_ms=available, t0_segment_max_ms=eq3)
    return NBudget(n=n, t0_max_ms=min(eq2, eq3), t3_max_ms=available)


# ------------------------------------------------------------------------------------------------
# Online timing statistics


@dataclass(frozen=True)
class TimingStats:
    """Median and 95th percentile (ms) of a window of ``count`` samples, and the latest one."""

    median_ms: float
    p95_ms: float
    count: int
    last_ms: float

    def to_dict(self) -> dict:
        return asdict(self)


class SlidingWindow:
    """The last ``size`` samples (ms) of one stage. Not thread-safe on its own (see StageTimings)."""

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"window size must be >= 1, got {size}")
        self._values: deque[float] = deque(maxlen=size)

    def add(self, value_ms: float) -> None:
        if not math.isfinite(value_ms) or value_ms < 0:
            raise ValueError(f"a stage time must be finite and non-negative, got {value_ms}")
        self._values.append(float(value_ms))

    def __len__(self) -> int:
        return len(self._values)

    def stats(self) -> TimingStats | None:
        """Median / p95 (linear interpolation, numpy's default) of the window; None when empty."""
        if not self._values:
            return None
        values = np.fromiter(self._values, dtype=float, count=len(self._values))
        median, p95 = np.percentile(values, [50.0, 95.0])
        return TimingStats(float(median), float(p95), len(values), self._values[-1])


Statistic = Literal["median", "p95"]


class StageTimings:
    """Sliding windows of T0..T3, written by the pipeline's threads and read by the scheduler.

    Thread-safe. ``window`` is the number of samples kept per stage.
    """

    def __init__(self, window: int = 100) -> None:
        self.window = window
        self._windows = {stage: SlidingWindow(window) for stage in Stage}
        self._segments = SlidingWindow(window)  # T0s: the longest segment of each segmented place job
        self._lock = threading.Lock()

    def add(self, stage: Stage, value_ms: float) -> None:
        with self._lock:
            self._windows[Stage(stage)].add(value_ms)

    def add_segment(self, value_ms: float) -> None:
        """The longest segment (ms) of one place-CNN job that ran in segments (T0s, module docstring)."""
        with self._lock:
            self._segments.add(value_ms)

    def segment_stats(self) -> TimingStats | None:
        """Median / p95 of T0s; None when no place job ran in segments."""
        with self._lock:
            return self._segments.stats()

    def count(self, stage: Stage) -> int:
        with self._lock:
            return len(self._windows[Stage(stage)])

    def stats(self, stage: Stage) -> TimingStats | None:
        with self._lock:
            return self._windows[Stage(stage)].stats()

    def summary(self) -> dict[Stage, TimingStats | None]:
        with self._lock:
            return {stage: window.stats() for stage, window in self._windows.items()}

    def times(self, statistic: Statistic = "p95", min_samples: int = 1) -> StageTimes | None:
        """One :class:`StageTimes` from the windows' ``statistic``; None until every stage has
        ``min_samples`` samples."""
        if statistic not in ("median", "p95"):
            raise ValueError(f"statistic must be 'median' or 'p95', got {statistic!r}")
        summary = self.summary()
        if any(stats is None or stats.count < min_samples for stats in summary.values()):
            return None
        pick = (lambda s: s.median_ms) if statistic == "median" else (lambda s: s.p95_ms)
        segments = self.segment_stats()
        return StageTimes(*(pick(summary[stage]) for stage in Stage),
                          t0_segment_ms=None if segments is None else pick(segments))


# ------------------------------------------------------------------------------------------------
# The adaptive scheduler


@dataclass(frozen=True)
class SchedulerConfig:
    """How :class:`AdaptiveScheduler` chooses N.

    ``frame_period_ms``: T_f. ``margin``: safety fraction of eqs. 2-4 (see :func:`solve_n`).
    ``statistic``: which window statistic stands for each stage time (``"p95"``: plan for the
    slow frames; ``"median"``: for the typical one). ``hysteresis``: extra margin a smaller N must
    meet before N is lowered; ``patience``: for how many consecutive evaluations. ``window``:
    samples per stage. ``min_samples``: samples every stage needs before N is solved at all
    (until then N stays ``initial_n``). ``n_max``: the largest N allowed (None: no cap).
    ``fixed_n``: keep N at this value whatever the timings say (the solution is still computed
    and reported).
    """

    frame_period_ms: float
    margin: float = DEFAULT_MARGIN
    statistic: Statistic = "p95"
    hysteresis: float = 0.1
    patience: int = 20
    window: int = 100
    min_samples: int = 3
    initial_n: int = 1
    n_max: int | None = None
    fixed_n: int | None = None

    def __post_init__(self) -> None:
        _check_common(self.frame_period_ms, self.margin)
        if self.statistic not in ("median", "p95"):
            raise ValueError(f"SchedulerConfig: statistic must be 'median' or 'p95', got {self.statistic!r}")
        if not math.isfinite(self.hysteresis) or self.hysteresis < 0:
            raise ValueError(f"SchedulerConfig: hysteresis must be a non-negative fraction, got {self.hysteresis}")
        for name in ("patience", "window", "min_samples", "initial_n"):
            if getattr(self, name) < 1:
                raise ValueError(f"SchedulerConfig: {name} must be >= 1, got {getattr(self, name)}")
        if self.n_max is not None and self.n_max < 1:
            raise ValueError(f"SchedulerConfig: n_max must be >= 1, got {self.n_max}")
        if self.fixed_n is not None and self.fixed_n < 1:
            raise ValueError(f"SchedulerConfig: fixed_n must be >= 1, got {self.fixed_n}")


@dataclass(frozen=True)
class ScheduleChange:
    """One change of N: when (s, on the caller's clock), from what to what, and why."""

    time_s: float
    old_n: int
    new_n: int
    times: StageTimes
    statistic: str
    reason: str

    def to_dict(self) -> dict:
        return {
            "time_s": self.time_s,
            "old_N": self.old_n,
            "new_N": self.new_n,
            "times_ms": self.times.to_dict(),
            "statistic": self.statistic,
            "reason": self.reason,
        }


@dataclass
class _DownCandidate:
    n: int
    evaluations: int = 0


class AdaptiveScheduler:
    """The current N, re-solved from the measured stage times (module docstring, "Online").

    The pipeline's threads call :meth:`record` after each job; the thread that dispatches frames
    calls :meth:`update` (once per frame) and reads :attr:`n`. Thread-safe.
    """

    def __init__(self, config: SchedulerConfig) -> None:
        self.config = config
        self.timings = StageTimings(config.window)
        self._n = config.fixed_n if config.fixed_n is not None else config.initial_n
        if config.n_max is not None:
            self._n = min(self._n, config.n_max)
        self._solution: ScheduleSolution | None = None
        self._down: _DownCandidate | None = None
        self._changes: list[ScheduleChange] = []
        self._infeasible_logged = False
        self._lock = threading.Lock()

    @property
    def n(self) -> int:
        with self._lock:
            return self._n

    @property
    def solution(self) -> ScheduleSolution | None:
        """The latest solution of eqs. 2-4 (None until every stage has ``min_samples`` samples)."""
        with self._lock:
            return self._solution

    @property
    def changes(self) -> list[ScheduleChange]:
        with self._lock:
            return list(self._changes)

    def record(self, stage: Stage, value_ms: float) -> None:
        """Add one measured job time (ms) of ``stage``."""
        self.timings.add(stage, value_ms)

    def record_segment(self, value_ms: float) -> None:
        """Add the longest segment (ms) of one segmented place-CNN job (T0s of eq. 3)."""
        self.timings.add_segment(value_ms)

    def current_times(self) -> StageTimes | None:
        return self.timings.times(self.config.statistic, self.config.min_samples)

    def update(self, now_s: float) -> int:
        """Re-solve N from the current windows; returns the (possibly changed) N."""
        config = self.config
        times = self.current_times()
        if times is None:
            return self.n
        solution = solve_n(times, config.frame_period_ms, config.margin, config.n_max)
        with self._lock:
            self._solution = solution
            if config.fixed_n is not None:
                return self._n
            if not solution.feasible:
                if not self._infeasible_logged:
                    logger.warning("schedule at t=%.3f s: %s; N stays %d", now_s, solution.reason, self._n)
                    self._infeasible_logged = True
                if config.n_max is not None:
                    # NetVLAD needs more than n_max, or the VO alone cannot keep up (a loaded machine):
                    # either way run NetVLAD as rarely as allowed, leaving the most time to the VO
                    self._set(now_s, config.n_max, times, solution.reason)
                self._down = None
                return self._n
            self._infeasible_logged = False
            required = solution.n
            if required > self._n:
                self._set(now_s, required, times, f"raised: {solution.reason}")
                self._down = None
            elif required < self._n:
                relaxed = solve_n(times, config.frame_period_ms, config.margin + config.hysteresis, config.n_max)
                if relaxed.feasible and relaxed.n < self._n:
                    if self._down is None or self._down.n != relaxed.n:
                        self._down = _DownCandidate(relaxed.n)
                    self._down.evaluations += 1
                    if self._down.evaluations >= config.patience:
                        reason = (
                            f"lowered after {config.patience} evaluations with margin "
                            f"{config.margin + config.hysteresis:.0%}: {relaxed.reason}"
                        )
                        self._set(now_s, relaxed.n, times, reason)
                        self._down = None
                else:
                    self._down = None
            else:
                self._down = None
            return self._n

    def _set(self, now_s: float, new_n: int, times: StageTimes, reason: str) -> None:
        if new_n == self._n:
            return
        change = ScheduleChange(now_s, self._n, new_n, times, self.config.statistic, reason)
        self._changes.append(change)
        logger.info(
            "schedule at t=%.3f s: N %d -> %d (%s of T0 %.1f, T1 %.1f, T2 %.1f, T3 %.1f ms; %s)",
            now_s, change.old_n, new_n, self.config.statistic, times.t0_ms, times.t1_ms, times.t2_ms, times.t3_ms, reason,
        )
        self._n = new_n
