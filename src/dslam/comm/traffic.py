"""Byte accounting: every message sent or received, per type and per robot, binned in time.

What is counted is the encoded message (:func:`dslam.comm.messages.encode`, header
included), the application payload Zenoh carries. Zenoh's own framing (key expression or its
declared id, sequence numbers, batching) and TCP/IP headers come on top; they are not
visible to the application and are not counted here.

A :class:`TrafficLog` keeps counts in bins of ``bin_s`` seconds (1 s by default) keyed by
``(direction, kind, robot, bin)``, so memory grows with the run's duration, not with the
number of messages. ``kind`` is a message type label (``"odometry"``, ``"place_code"``, ...)
or ``"malformed"`` for received bytes that did not decode. Times are UNIX seconds
(``time.time()``), so the logs of several processes on one machine line up. All methods are
thread-safe (Zenoh calls back from its own threads).
"""
from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["DIRECTIONS", "MALFORMED", "TrafficLog", "TrafficTotals"]

#: The two directions, as seen by the process that owns the log.
DIRECTIONS = ("sent", "received")
#: The kind recorded for received bytes that are not a valid message.
MALFORMED = "malformed"
#: Robot recorded when the bytes name no valid robot.
UNKNOWN_ROBOT = "?"


@dataclass(frozen=True)
class TrafficTotals:
    """Bytes and message counts for one selection of a log."""

    size_bytes: int
    messages: int


class TrafficLog:
    """Thread-safe counts of bytes per (direction, kind, robot), in time bins of ``bin_s`` seconds.

    Args:
        bin_s: width of a time bin (s).
        clock: the clock of :meth:`record` when no time is given (UNIX seconds).
    """

    def __init__(self, bin_s: float = 1.0, clock: Callable[[], float] = time.time):
        if not (math.isfinite(bin_s) and bin_s > 0):
            raise ValueError(f"bin_s must be a positive number of seconds, got {bin_s}")
        self.bin_s = float(bin_s)
        self._clock = clock
        self._lock = threading.Lock()
        # (direction, kind, robot, bin index) -> [bytes, messages]
        self._bins: dict[tuple[str, str, str, int], list[int]] = {}
        # kind -> bytes, both directions, every bin: what a live view asks for often (kept as bins are added)
        self._kind_bytes: dict[str, int] = {}
        self._first_s: float | None = None
        self._last_s: float | None = None

    def record(self, direction: str, kind: str, robot: str, size_bytes: int, time_s: float | None = None) -> None:
        """Count one message of ``size_bytes`` bytes sent or received at ``time_s`` (default: now)."""
        if direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
        if size_bytes < 0:
            raise ValueError(f"size_bytes must be >= 0, got {size_bytes}")
        now = self._clock() if time_s is None else float(time_s)
        key = (direction, kind, robot, int(math.floor(now / self.bin_s)))
        with self._lock:
            entry = self._bins.setdefault(key, [0, 0])
            entry[0] += int(size_bytes)
            entry[1] += 1
            self._kind_bytes[kind] = self._kind_bytes.get(kind, 0) + int(size_bytes)
            self._first_s = now if self._first_s is None else min(self._first_s, now)
            self._last_s = now if self._last_s is None else max(self._last_s, now)

    def _snapshot(self) -> list[tuple[tuple[str, str, str, int], int, int]]:
        with self._lock:
            return [(key, value[0], value[1]) for key, value in self._bins.items()]

    @property
    def span_s(self) -> tuple[float, float] | None:
        """First and last recorded time (UNIX s), or ``None`` for an empty log."""
        with self._lock:
            return None if self._first_s is None else (self._first_s, self._last_s)  # type: ignore[return-value]

    def total(self, direction: str | None = None, kind: str | None = None, robot: str | None = None) -> TrafficTotals:
        """Bytes and messages of the records that match every given field (``None``: any)."""
        size = count = 0
        for (d, k, r, _), n_bytes, n_messages in self._snapshot():
            if (direction is None or d == direction) and (kind is None or k == kind) and (robot is None or r == robot):
                size += n_bytes
                count += n_messages
        return TrafficTotals(size, count)

    def bytes_by_kind(self) -> dict[str, int]:
        """Bytes per message type so far, both directions together (``kind -> bytes``, in the order
        the types were first counted); the sums of :meth:`totals`' ``by_kind`` without walking the
        bins (a live view asks for it every few seconds, whatever the length of the run)."""
        with self._lock:
            return dict(self._kind_bytes)

    def totals(self) -> dict[str, dict]:
        """``{direction: {"bytes", "messages", "by_kind": {kind: {...}}, "by_robot": {robot: {...}}}}``."""
        out: dict[str, dict] = {d: {"bytes": 0, "messages": 0, "by_kind": {}, "by_robot": {}} for d in DIRECTIONS}
        for (d, k, r, _), n_bytes, n_messages in self._snapshot():
            entry = out[d]
            entry["bytes"] += n_bytes
            entry["messages"] += n_messages
            for group, name in (("by_kind", k), ("by_robot", r)):
                sub = entry[group].setdefault(name, {"bytes": 0, "messages": 0})
                sub["bytes"] += n_bytes
                sub["messages"] += n_messages
        for entry in out.values():
            for group in ("by_kind", "by_robot"):
                entry[group] = dict(sorted(entry[group].items()))
        return out

    def series(
        self, direction: str = "sent", by: str = "kind", start_s: float | None = None, stop_s: float | None = None
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Bytes per bin over time, one row per kind (``by="kind"``) or robot (``by="robot"``).

        Returns ``(bin_start_s, {name: (T,) bytes})`` with ``bin_start_s`` the UNIX start time of
        each of the T bins from ``start_s`` (default: the first record) to ``stop_s`` (default:
        the last), empty bins included. Divide by ``bin_s`` for bytes per second.
        """
        if by not in ("kind", "robot"):
            raise ValueError(f"by must be 'kind' or 'robot', got {by!r}")
        if direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
        span = self.span_s
        if span is None and (start_s is None or stop_s is None):
            return np.zeros(0), {}
        first = int(math.floor((span[0] if start_s is None else start_s) / self.bin_s))  # type: ignore[index]
        last = int(math.floor((span[1] if stop_s is None else stop_s) / self.bin_s))  # type: ignore[index]
        n_bins = max(0, last - first + 1)
        rows: dict[str, np.ndarray] = {}
        for (d, k, r, index), n_bytes, _ in self._snapshot():
            if d != direction or not first <= index <= last:
                continue
            name = k if by == "kind" else r
            row = rows.setdefault(name, np.zeros(n_bins, dtype=np.int64))
            row[index - first] += n_bytes
        return (first + np.arange(n_bins)) * self.bin_s, dict(sorted(rows.items()))

    def merge(self, other: "TrafficLog") -> None:
        """Add ``other``'s counts to this log (the bins must have the same width)."""
        if other.bin_s != self.bin_s:
            raise ValueError(f"cannot merge logs with bins of {other.bin_s} s and {self.bin_s} s")
        entries = other._snapshot()
        span = other.span_s
        with self._lock:
            for key, n_bytes, n_messages in entries:
                entry = self._bins.setdefault(key, [0, 0])
                entry[0] += n_bytes
                entry[1] += n_messages
                self._kind_bytes[key[1]] = self._kind_bytes.get(key[1], 0) + n_bytes
            if span is not None:
                self._first_s = span[0] if self._first_s is None else min(self._first_s, span[0])
                self._last_s = span[1] if self._last_s is None else max(self._last_s, span[1])

    def to_dict(self) -> dict:
        """JSON-ready: ``bin_s``, ``span_s``, ``totals`` (see :meth:`totals`) and ``bins``, one
        row per non-empty (direction, kind, robot, bin) with ``t_s`` the bin's start."""
        entries = sorted(self._snapshot(), key=lambda item: (item[0][3], item[0][:3]))
        return {
            "bin_s": self.bin_s,
            "span_s": list(self.span_s) if self.span_s else None,
            "totals": self.totals(),
            "bins": [
                {"t_s": index * self.bin_s, "direction": d, "kind": k, "robot": r, "bytes": b, "messages": m}
                for (d, k, r, index), b, m in entries
            ],
        }

    def save(self, path: str | Path) -> Path:
        """Write :meth:`to_dict` as JSON to ``path``; returns the path."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path

    @classmethod
    def from_dict(cls, data: dict) -> "TrafficLog":
        """The log :meth:`to_dict` wrote (``totals`` is recomputed from the bins)."""
        log = cls(bin_s=float(data["bin_s"]))
        for row in data["bins"]:
            index = int(round(float(row["t_s"]) / log.bin_s))
            key = (str(row["direction"]), str(row["kind"]), str(row["robot"]), index)
            if key[0] not in DIRECTIONS:
                raise ValueError(f"traffic log row {row}: unknown direction {key[0]!r}")
            entry = log._bins.setdefault(key, [0, 0])
            entry[0] += int(row["bytes"])
            entry[1] += int(row["messages"])
            log._kind_bytes[key[1]] = log._kind_bytes.get(key[1], 0) + int(row["bytes"])
        if data.get("span_s"):
            log._first_s, log._last_s = (float(v) for v in data["span_s"])
        return log

    @classmethod
    def load(cls, path: str | Path) -> "TrafficLog":
        return cls.from_dict(json.loads(Path(path).read_text()))

    @classmethod
    def merged(cls, logs: Iterable["TrafficLog"], bin_s: float = 1.0) -> "TrafficLog":
        """One log holding the counts of all ``logs``."""
        out = cls(bin_s=bin_s)
        for log in logs:
            out.merge(log)
        return out
