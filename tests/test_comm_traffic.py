"""Byte accounting: totals, per-second series, JSON, merging, threads."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from dslam.comm.traffic import TrafficLog


def filled_log() -> TrafficLog:
    log = TrafficLog(bin_s=1.0)
    log.record("sent", "odometry", "r0", 56, time_s=100.2)
    log.record("sent", "odometry", "r0", 56, time_s=100.9)
    log.record("sent", "place_code", "r0", 290, time_s=101.5)
    log.record("sent", "odometry", "r1", 56, time_s=103.0)
    log.record("received", "map_update", "r0", 400, time_s=102.0)
    log.record("received", "malformed", "?", 7, time_s=102.5)
    return log


def test_totals_per_direction_kind_and_robot():
    log = filled_log()
    totals = log.totals()
    assert totals["sent"]["bytes"] == 56 * 3 + 290 and totals["sent"]["messages"] == 4
    assert totals["sent"]["by_kind"] == {"odometry": {"bytes": 168, "messages": 3},
                                         "place_code": {"bytes": 290, "messages": 1}}
    assert totals["sent"]["by_robot"]["r1"] == {"bytes": 56, "messages": 1}
    assert totals["received"]["by_kind"]["malformed"] == {"bytes": 7, "messages": 1}
    assert log.total("sent", kind="odometry", robot="r0").size_bytes == 112
    assert log.total(robot="r0").messages == 4
    assert log.span_s == (100.2, 103.0)


def test_bytes_by_kind_are_the_totals_summed_over_directions(tmp_path):
    log = filled_log()
    assert log.bytes_by_kind() == {"odometry": 168, "place_code": 290, "map_update": 400, "malformed": 7}
    back = TrafficLog.load(log.save(tmp_path / "traffic.json"))
    both = TrafficLog.merged([log, back])
    both.record("received", "odometry", "r0", 5, time_s=104.0)
    for each in (back, both):
        totals = each.totals()
        expected = {}
        for direction in totals.values():
            for kind, entry in direction["by_kind"].items():
                expected[kind] = expected.get(kind, 0) + entry["bytes"]
        assert each.bytes_by_kind() == expected
    assert both.bytes_by_kind()["odometry"] == 2 * 168 + 5
    assert TrafficLog().bytes_by_kind() == {}


def test_series_per_second_with_empty_bins():
    starts, rows = filled_log().series("sent", by="kind")
    np.testing.assert_array_equal(starts, [100.0, 101.0, 102.0, 103.0])
    np.testing.assert_array_equal(rows["odometry"], [112, 0, 0, 56])
    np.testing.assert_array_equal(rows["place_code"], [0, 290, 0, 0])
    starts, rows = filled_log().series("sent", by="robot", start_s=99.0, stop_s=104.5)
    assert len(starts) == 6 and rows["r1"].sum() == 56
    starts, rows = TrafficLog().series()
    assert starts.size == 0 and rows == {}


def test_json_round_trip_and_merge(tmp_path):
    log = filled_log()
    path = log.save(tmp_path / "traffic.json")
    back = TrafficLog.load(path)
    assert back.totals() == log.totals() and back.span_s == log.span_s
    both = TrafficLog.merged([log, back])
    assert both.total("sent").size_bytes == 2 * log.total("sent").size_bytes
    with pytest.raises(ValueError, match="bins"):
        log.merge(TrafficLog(bin_s=0.5))


def test_bad_records_are_refused():
    log = TrafficLog()
    with pytest.raises(ValueError, match="direction"):
        log.record("lost", "odometry", "r0", 1)
    with pytest.raises(ValueError, match="size_bytes"):
        log.record("sent", "odometry", "r0", -1)
    with pytest.raises(ValueError, match="bin_s"):
        TrafficLog(bin_s=0)


def test_clock_defaults_and_threads_lose_nothing():
    now = [1000.0]
    log = TrafficLog(bin_s=0.5, clock=lambda: now[0])
    log.record("sent", "ack", "r0", 35)
    assert log.span_s == (1000.0, 1000.0)

    def work(robot: str) -> None:
        for _ in range(2000):
            log.record("received", "odometry", robot, 3)

    threads = [threading.Thread(target=work, args=(f"r{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    total = log.total("received")
    assert (total.size_bytes, total.messages) == (4 * 2000 * 3, 4 * 2000)
