"""The N solver of eqs. 2-4, the timing windows, and the adaptive scheduler's hysteresis."""
import logging
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dslam.runtime.schedule import (
    PAPER_FRAME_PERIOD_MS,
    PAPER_N,
    PAPER_TIMES,
    AdaptiveScheduler,
    Inequality,
    SchedulerConfig,
    SlidingWindow,
    Stage,
    StageTimes,
    StageTimings,
    budget_for_n,
    inequality_slack_ms,
    solve_n,
)


def test_paper_table_one_gives_n_8_bound_by_the_host_netvlad():
    solution = solve_n(PAPER_TIMES, PAPER_FRAME_PERIOD_MS)
    assert solution.n == PAPER_N == 8
    assert solution.binding == (Inequality.PLACE_HOST,)
    # eq. 2: 47 N > 72.6 -> 2; eq. 3: 39 N > 64.9 -> 2; eq. 4: 50 N > 389.4 -> 8
    assert solution.n_per_inequality == {Inequality.ACCELERATOR: 2, Inequality.VO_HOST: 2, Inequality.PLACE_HOST: 8}
    slack = inequality_slack_ms(PAPER_TIMES, 8, PAPER_FRAME_PERIOD_MS)
    assert slack[Inequality.PLACE_HOST] == pytest.approx(400 - 1.1 * 354)
    assert inequality_slack_ms(PAPER_TIMES, 7, PAPER_FRAME_PERIOD_MS)[Inequality.PLACE_HOST] < 0


def test_margin_inflates_every_right_hand_side():
    assert solve_n(PAPER_TIMES, 50.0, margin=0.0).n == 8  # 400 > 354
    assert solve_n(PAPER_TIMES, 50.0, margin=0.15).n == 9  # 1.15 * 354 = 407.1 > 400
    # an exact tie fails: the inequalities are strict
    assert solve_n(StageTimes(0.0, 0.0, 0.0, 100.0), 50.0, margin=0.0).n == 3


def test_accelerator_bound_case():
    times = StageTimes(t0_ms=120.0, t1_ms=20.0, t2_ms=1.0, t3_ms=5.0)
    solution = solve_n(times, 50.0, margin=0.0)
    # eq. 2: 30 N > 120 -> N = 5; eq. 3: 49 N > 140 -> 3; eq. 4: 1
    assert solution.n == 5 and solution.binding == (Inequality.ACCELERATOR,)


def test_vo_host_bound_case():
    times = StageTimes(t0_ms=100.0, t1_ms=1.0, t2_ms=40.0, t3_ms=5.0)
    solution = solve_n(times, 50.0, margin=0.0)
    # eq. 2: 49 N > 100 -> 3; eq. 3: 10 N > 61 -> 7
    assert solution.n == 7 and solution.binding == (Inequality.VO_HOST,)


@pytest.mark.parametrize(
    ("times", "slow"),
    [
        (StageTimes(66.0, 50.0, 10.0, 354.0), "pose CNN"),
        (StageTimes(66.0, 3.0, 60.0, 354.0), "host VO"),
        (StageTimes(66.0, 46.0, 10.0, 354.0), "pose CNN"),  # 1.1 * 46 = 50.6 >= 50: the margin counts
    ],
)
def test_infeasible_when_vo_cannot_keep_up(times, slow):
    solution = solve_n(times, 50.0)
    assert solution.n is None and not solution.feasible
    assert slow in solution.reason and "no N exists" in solution.reason
    assert solution.binding


def test_without_margin_the_near_miss_is_feasible():
    assert solve_n(StageTimes(66.0, 46.0, 10.0, 354.0), 50.0, margin=0.0).feasible


def test_n_max_caps_the_solution():
    solution = solve_n(PAPER_TIMES, 50.0, n_max=5)
    assert solution.n is None and "N = 8" in solution.reason
    assert solve_n(PAPER_TIMES, 50.0, n_max=8).n == 8


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="frame period"):
        solve_n(PAPER_TIMES, 0.0)
    with pytest.raises(ValueError, match="margin"):
        solve_n(PAPER_TIMES, 50.0, margin=-0.1)
    with pytest.raises(ValueError, match="t2_ms"):
        StageTimes(1.0, 1.0, float("nan"), 1.0)


times_ms = st.floats(min_value=0.0, max_value=500.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(times_ms, times_ms, times_ms, times_ms, st.floats(10.0, 200.0), st.floats(0.0, 0.5))
def test_solution_is_the_smallest_n_that_satisfies_all_three(t0, t1, t2, t3, tf, margin):
    times = StageTimes(t0, t1, t2, t3)
    solution = solve_n(times, tf, margin)
    if solution.n is None:
        assert (1 + margin) * t1 >= tf or (1 + margin) * t2 >= tf
        return
    assert all(value > 0 for value in inequality_slack_ms(times, solution.n, tf, margin).values())
    if solution.n > 1:
        assert min(inequality_slack_ms(times, solution.n - 1, tf, margin).values()) <= 0


def test_budget_for_n_is_the_edge_of_feasibility():
    budget = budget_for_n(2, t1_ms=3.0, t2_ms=10.0, frame_period_ms=50.0, margin=0.1)
    assert budget.t3_max_ms == pytest.approx(100 / 1.1)
    assert budget.t0_max_ms == pytest.approx(min(100 / 1.1 - 6, 100 / 1.1 - 3 - 10))
    below = StageTimes(budget.t0_max_ms - 0.01, 3.0, 10.0, budget.t3_max_ms - 0.01)
    above_t3 = StageTimes(budget.t0_max_ms - 0.01, 3.0, 10.0, budget.t3_max_ms + 0.01)
    above_t0 = StageTimes(budget.t0_max_ms + 0.01, 3.0, 10.0, budget.t3_max_ms - 0.01)
    assert solve_n(below, 50.0, 0.1).n <= 2
    assert solve_n(above_t3, 50.0, 0.1).n > 2
    assert solve_n(above_t0, 50.0, 0.1).n > 2


def test_sliding_window_keeps_the_last_samples():
    window = SlidingWindow(5)
    assert window.stats() is None
    for value in range(10):
        window.add(float(value))
    stats = window.stats()
    assert stats.count == 5 and stats.last_ms == 9.0
    assert stats.median_ms == 7.0
    assert stats.p95_ms == pytest.approx(np.percentile([5, 6, 7, 8, 9], 95))
    with pytest.raises(ValueError):
        window.add(-1.0)


def test_stage_timings_wait_for_every_stage():
    timings = StageTimings(window=10)
    for stage in (Stage.T0, Stage.T1, Stage.T2):
        timings.add(stage, 1.0)
    assert timings.times() is None
    timings.add(Stage.T3, 4.0)
    assert timings.times() == StageTimes(1.0, 1.0, 1.0, 4.0)
    assert timings.times(min_samples=2) is None


def feed(scheduler: AdaptiveScheduler, times: StageTimes, count: int = 1) -> None:
    for _ in range(count):
        for stage, value in zip(Stage, (times.t0_ms, times.t1_ms, times.t2_ms, times.t3_ms)):
            scheduler.record(stage, value)


def test_scheduler_raises_at_once_and_logs_the_change(caplog):
    scheduler = AdaptiveScheduler(SchedulerConfig(frame_period_ms=50.0, window=4, min_samples=1))
    assert scheduler.update(0.0) == 1  # no timings yet: the initial N
    feed(scheduler, PAPER_TIMES, 4)
    with caplog.at_level(logging.INFO, logger="dslam.runtime.schedule"):
        assert scheduler.update(1.5) == 8
    (change,) = scheduler.changes
    assert (change.time_s, change.old_n, change.new_n) == (1.5, 1, 8)
    assert change.times == PAPER_TIMES
    assert "N 1 -> 8" in caplog.text


def test_scheduler_lowers_only_after_patience_with_the_extra_margin():
    config = SchedulerConfig(frame_period_ms=50.0, window=4, min_samples=1, hysteresis=0.1, patience=5)
    scheduler = AdaptiveScheduler(config)
    feed(scheduler, PAPER_TIMES, 4)
    scheduler.update(0.0)
    # T3 falls to 200 ms: N = 5 satisfies the margin (250 > 220) and the margin + hysteresis (250 > 240)
    feed(scheduler, StageTimes(66.0, 3.0, 10.0, 200.0), 4)
    for step in range(4):
        assert scheduler.update(1.0 + step) == 8
    assert scheduler.update(5.0) == 5
    assert [(c.old_n, c.new_n) for c in scheduler.changes] == [(1, 8), (8, 5)]


def test_scheduler_does_not_flap_near_a_boundary():
    config = SchedulerConfig(frame_period_ms=50.0, window=1, min_samples=1, hysteresis=0.1, patience=3)
    scheduler = AdaptiveScheduler(config)
    # T3 alternates between 330 and 310 ms; N = 7 needs T3 < 350 / 1.1 = 318.2 ms to be chosen, and
    # T3 < 350 / 1.2 = 291.7 ms (margin + hysteresis) before N may come down from 8
    slow, fast = StageTimes(66.0, 3.0, 10.0, 330.0), StageTimes(66.0, 3.0, 10.0, 310.0)
    history = []
    for step in range(40):
        feed(scheduler, slow if step % 2 == 0 else fast)
        history.append(scheduler.update(float(step)))
    # 310 ms would allow N = 7 with the margin but not with margin + hysteresis (1.2 * 310 = 372 > 350)
    assert set(history) == {8}
    assert len(scheduler.changes) == 1


def test_scheduler_keeps_n_and_warns_when_infeasible(caplog):
    scheduler = AdaptiveScheduler(SchedulerConfig(frame_period_ms=50.0, window=2, min_samples=1))
    feed(scheduler, PAPER_TIMES, 2)
    scheduler.update(0.0)
    feed(scheduler, StageTimes(66.0, 60.0, 10.0, 354.0), 2)
    with caplog.at_level(logging.WARNING, logger="dslam.runtime.schedule"):
        assert scheduler.update(1.0) == 8
        assert scheduler.update(2.0) == 8
    assert not scheduler.solution.feasible
    assert caplog.text.count("cannot keep up") == 1  # warned once, not every frame


def test_fixed_n_is_kept_but_the_solution_is_reported():
    scheduler = AdaptiveScheduler(SchedulerConfig(frame_period_ms=50.0, fixed_n=2, window=2, min_samples=1))
    feed(scheduler, PAPER_TIMES, 2)
    assert scheduler.update(0.0) == 2
    assert scheduler.solution.n == 8 and not scheduler.changes


def test_scheduler_config_checks():
    with pytest.raises(ValueError, match="statistic"):
        SchedulerConfig(frame_period_ms=50.0, statistic="mean")
    with pytest.raises(ValueError, match="patience"):
        SchedulerConfig(frame_period_ms=50.0, patience=0)
    assert math.isclose(SchedulerConfig(frame_period_ms=50.0).margin, 0.1)


def test_scheduler_runs_netvlad_as_rarely_as_n_max_allows():
    scheduler = AdaptiveScheduler(SchedulerConfig(frame_period_ms=50.0, n_max=5, window=2, min_samples=1))
    feed(scheduler, PAPER_TIMES, 2)
    assert scheduler.update(0.0) == 5
    assert not scheduler.solution.feasible and "N = 8" in scheduler.solution.reason


def test_scheduler_gives_the_vo_room_when_it_cannot_keep_up():
    """The host VO alone slower than the camera: no N exists, NetVLAD runs as rarely as n_max allows."""
    scheduler = AdaptiveScheduler(SchedulerConfig(frame_period_ms=50.0, n_max=12, window=2, min_samples=1))
    feed(scheduler, StageTimes(20.0, 5.0, 58.0, 3.0), 2)
    assert scheduler.update(0.0) == 12
    assert not scheduler.solution.feasible and "host VO" in scheduler.solution.reason


def test_segmented_place_cnn_uses_its_longest_segment_in_eq_3_only():
    # T0 170 ms whole, T1 10, T2 30 at 20 fps: eq. 3 with T0 needs 1.1 * (170 + 10 - 30) / (50 - 33) -> N = 10
    whole = StageTimes(t0_ms=170.0, t1_ms=10.0, t2_ms=30.0, t3_ms=5.0)
    cut = StageTimes(t0_ms=170.0, t1_ms=10.0, t2_ms=30.0, t3_ms=5.0, t0_segment_ms=50.0)
    assert whole.t0_wait_ms == 170.0 and cut.t0_wait_ms == 50.0
    full = solve_n(whole, 50.0)
    assert full.n_per_inequality[Inequality.VO_HOST] == 10 and full.n == 10
    segmented = solve_n(cut, 50.0)
    # eq. 3 with T0s: 1.1 * (50 + 10 - 30) = 33 < 17 N -> 2; eq. 2 keeps the whole T0: 1.1 * 170 < 39 N -> 5
    assert segmented.n_per_inequality[Inequality.VO_HOST] == 2
    assert segmented.n_per_inequality[Inequality.ACCELERATOR] == full.n_per_inequality[Inequality.ACCELERATOR] == 5
    assert segmented.n == 5 and segmented.binding == (Inequality.ACCELERATOR,)
    slack = inequality_slack_ms(cut, 2, 50.0)
    assert slack[Inequality.VO_HOST] == pytest.approx(100 - 1.1 * (50 + 10 + 30))
    assert inequality_slack_ms(cut, 5, 50.0)[Inequality.ACCELERATOR] == inequality_slack_ms(whole, 5, 50.0)[Inequality.ACCELERATOR]
    with pytest.raises(ValueError, match="t0_segment_ms"):
        StageTimes(170.0, 10.0, 30.0, 5.0, t0_segment_ms=-1.0)


def test_segmented_budget_bounds_the_sum_and_each_segment():
    budget = budget_for_n(3, t1_ms=10.0, t2_ms=30.0, frame_period_ms=50.0, margin=0.1, segmented=True)
    available = 150 / 1.1
    assert budget.t0_max_ms == pytest.approx(available - 30)
    assert budget.t0_segment_max_ms == pytest.approx(available - 10 - 60)
    fits = StageTimes(budget.t0_max_ms - 0.01, 10.0, 30.0, 5.0, t0_segment_ms=budget.t0_segment_max_ms - 0.01)
    long_segment = StageTimes(budget.t0_max_ms - 0.01, 10.0, 30.0, 5.0, t0_segment_ms=budget.t0_segment_max_ms + 0.01)
    assert solve_n(fits, 50.0, 0.1).n <= 3
    assert solve_n(long_segment, 50.0, 0.1).n > 3
    assert budget_for_n(3, 10.0, 30.0, 50.0).t0_segment_max_ms is None


def test_timings_report_the_segment_statistic():
    timings = StageTimings(window=10)
    for stage in Stage:
        timings.add(stage, 10.0)
    assert timings.times("median").t0_segment_ms is None
    for value in (20.0, 30.0, 40.0):
        timings.add_segment(value)
    assert timings.times("median").t0_segment_ms == pytest.approx(30.0)
    assert timings.times("p95").t0_segment_ms == pytest.approx(39.0)
