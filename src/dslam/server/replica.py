"""A copy of the map host's store on a standby robot, kept as the host commits (no transport here).

The map host of a team (:mod:`dslam.team`) runs the ordinary :class:`~dslam.server.node.ServerNode`
with a :class:`JournalingStore`: the same SQLite store (:mod:`dslam.server.store`) that also keeps
the writes of the open transaction as *ops* (``["odometry", robot, frame, seq, time_s, motion16,
keyframe]``, ``["code", ...]``, ``["loop", ...]``, ``["progress", ...]``, ``["camera", ...]``,
``["map", anchor, version]``; :data:`~dslam.comm.messages.REPLICA_OP_FIELDS`) and hands them over
after each commit. :class:`ReplicaSender` turns them into numbered
:class:`~dslam.comm.ReplicaBatch` messages for the standby and keeps those not yet confirmed;
:class:`ReplicaReceiver`, on the standby, applies each batch, in order, to its own store file with
the same store methods, one transaction per batch. The copy therefore holds exactly the host's
inputs in the host's order, its loop decisions (with their verified relative poses), the robots'
sequence numbers and cameras: what :func:`~dslam.server.store.restore_map_server` needs to
rebuild the map. Not copied: the optimised poses (the ``graph`` table, the optimiser's warm start),
so a takeover optimises once from the odometry.

Acknowledgements wait for the copy: :meth:`ReplicaSender.confirmed_seq` is, per robot, the
highest contiguous sequence number in a *confirmed* progress op, and the host's server node
acknowledges no more than that (``ServerNode(ack_gate=...)``). A message a robot has seen
acknowledged is therefore in two stores, the host's and its standby's.

A stream starts, for each new standby, with ``reset`` and a snapshot of the host's whole store
(:func:`snapshot_ops`), cut into batches of at most ``max_batch_bytes`` of JSON; the last one
says ``snapshot_end``. A batch out of order (a gap after a loss, a resend already applied) is not
applied at once: it waits (at most 4,096 batches) until the missing ones arrive; the host sends
again everything not confirmed after ``resend_after_s``.
"""
from __future__ import annotations

import json
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dslam.comm.messages import ReplicaBatch
from dslam.geometry import PinholeCamera
from dslam.server.store import RobotProgressRow, ServerStore, StoreConfig, loop_record, loop_row

__all__ = ["JournalingStore", "ReplicaError", "ReplicaReceiver", "ReplicaSender", "apply_ops", "chunk_ops",
           "snapshot_ops"]

Op = list


class ReplicaError(RuntimeError):
    """A replica batch that cannot be applied to the standby's store (the text says which op and why)."""


class JournalingStore(ServerStore):
    """A :class:`ServerStore` that also journals every write as a replica op and, after each
    :meth:`commit`, calls ``on_commit(store, ops)`` with the ops of that transaction (on the
    committing thread, the server node's worker). ``wants_commit()`` tells the server node to commit
    even when idle (a new standby is waiting for its snapshot)."""

    def __init__(self, path: str | Path, config: StoreConfig = StoreConfig(),
                 on_commit: Callable[["JournalingStore", list[Op]], None] | None = None,
                 wants_commit: Callable[[], bool] | None = None) -> None:
        super().__init__(path, config)
        self._journal: list[Op] = []
        self._on_commit = on_commit
        self._wants_commit = wants_commit

    def wants_commit(self) -> bool:
        return self._wants_commit is not None and self._wants_commit()

    def add_odometry(self, robot, frame, seq, time_s, cam_prev_from_cam, keyframe=False) -> None:
        super().add_odometry(robot, frame, seq, time_s, cam_prev_from_cam, keyframe)
        self._journal.append(["odometry", robot, int(frame), int(seq), float(time_s),
                              np.asarray(cam_prev_from_cam, dtype=float).reshape(16).tolist(), bool(keyframe)])

    def add_code(self, robot, frame, seq, code) -> None:
        super().add_code(robot, frame, seq, code)
        self._journal.append(["code", robot, int(frame), int(seq), np.asarray(code, dtype="<f4").astype(float).tolist()])

    def save_loops(self, records) -> None:
        records = list(records)
        super().save_loops(records)
        self._journal.extend(["loop", *loop_row(record)] for record in records)

    def save_progress(self, robot, progress: RobotProgressRow) -> None:
        super().save_progress(robot, progress)
        self._journal.append(_progress_op(robot, progress))

    def save_map(self, server) -> None:
        super().save_map(server)
        self._journal.append(["map", server.anchor, int(server.version)])

    def save_camera(self, robot, camera: PinholeCamera, baseline_m: float = 0.0) -> None:
        super().save_camera(robot, camera, baseline_m)
        self._journal.append(_camera_op(robot, camera, baseline_m))

    def commit(self) -> None:
        super().commit()
        ops, self._journal = self._journal, []
        if self._on_commit is not None:
            self._on_commit(self, ops)


def _progress_op(robot: str, progress: RobotProgressRow) -> Op:
    return ["progress", robot, int(progress.contiguous_seq), sorted(int(s) for s in progress.processed),
            None if progress.finished_seq is None else int(progress.finished_seq), int(progress.duplicates)]


def _camera_op(robot: str, camera: PinholeCamera, baseline_m: float) -> Op:
    return ["camera", robot, float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy), int(camera.width),
            int(camera.height), float(baseline_m)]


def snapshot_ops(store: ServerStore) -> list[Op]:
    """Everything ``store`` holds (but the optimised poses) as ops, in the order that rebuilds it:
    cameras, inputs in processing order, loop records, progress, the map's anchor and version."""
    ops: list[Op] = [_camera_op(robot, camera, baseline) for robot, (camera, baseline) in store.cameras().items()]
    keyframes = store.keyframe_frames()
    for item in store.inputs():
        if item.kind == "odometry":
            ops.append(["odometry", item.robot, item.frame, item.seq, item.time_s, item.value.reshape(16).tolist(),
                        item.frame in keyframes.get(item.robot, ())])
        else:
            ops.append(["code", item.robot, item.frame, item.seq, item.value.astype(float).tolist()])
    ops.extend(["loop", *loop_row(record)] for record in store.loops())
    ops.extend(_progress_op(robot, row) for robot, row in sorted(store.progress().items()))
    anchor, version, _ = store.map_state()
    ops.append(["map", anchor, version])
    return ops


class _MapMeta:
    def __init__(self, anchor: str | None, version: int) -> None:
        self.anchor, self.version, self.map = anchor, version, None


def apply_ops(store: ServerStore, ops) -> None:
    """Write ``ops`` into ``store`` (not committed) with the store's own methods; :class:`ReplicaError`
    naming the op when one cannot be written (the caller rolls back)."""
    for i, op in enumerate(ops):
        kind = op[0]
        try:
            if kind == "odometry":
                _, robot, frame, seq, time_s, motion, keyframe = op
                store.add_odometry(robot, frame, seq, time_s, np.asarray(motion, dtype=float).reshape(4, 4), keyframe)
            elif kind == "code":
                _, robot, frame, seq, code = op
                store.add_code(robot, frame, seq, np.asarray(code, dtype=np.float32))
            elif kind == "loop":
                store.save_loops([loop_record(tuple(op[1:]))])
            elif kind == "progress":
                _, robot, contiguous, processed, finished, duplicates = op
                store.save_progress(robot, RobotProgressRow(contiguous, set(processed), finished, duplicates))
            elif kind == "camera":
                _, robot, fx, fy, cx, cy, width, height, baseline = op
                store.save_camera(robot, PinholeCamera(fx, fy, cx, cy, width, height), baseline)
            elif kind == "map":
                store.save_map(_MapMeta(op[1], op[2]))
            else:
                raise ValueError(f"unknown kind {kind!r}")
        except Exception as err:  # noqa: BLE001 - bad values, sqlite3 errors: named, never a crash
            raise ReplicaError(f"op {i} ({kind} {op[1:3]}): {type(err).__name__}: {err}") from None


def chunk_ops(ops: list[Op], max_bytes: int) -> list[list[Op]]:
    """``ops`` cut, in order, into lists whose JSON is at most about ``max_bytes`` (an op larger than
    that travels alone)."""
    chunks: list[list[Op]] = []
    current: list[Op] = []
    size = 2
    for op in ops:
        length = len(json.dumps(op, allow_nan=False, separators=(",", ":"))) + 1
        if current and size + length > max_bytes:
            chunks.append(current)
            current, size = [], 2
        current.append(op)
        size += length
    if current:
        chunks.append(current)
    return chunks


class ReplicaSender:
    """The host's side of the stream (thread-safe): :meth:`follow` a standby, :meth:`on_commit` gives
    the batches to publish, :meth:`on_confirmed` takes the standby's confirmation (from its
    :class:`~dslam.comm.TeamStatus`), :meth:`due` what to send again, :meth:`confirmed_seq` how far
    each robot may be acknowledged."""

    def __init__(self, host: str, term: int, max_batch_bytes: int = 256 * 1024) -> None:
        self.host, self.term, self.max_batch_bytes = host, int(term), int(max_batch_bytes)
        self._lock = threading.Lock()
        self.standby: str | None = None
        self.stream = 0
        self._next_index = 1
        self._snapshot_wanted = False
        self._pending: OrderedDict[int, tuple[ReplicaBatch, float]] = OrderedDict()
        self._progress_of: dict[int, dict[str, int]] = {}  # batch index -> robot -> contiguous seq in it
        self._confirmed: dict[str, int] = {}
        self.confirmed_index = 0
        self.snapshot_confirmed = False
        self.counts = {"batches": 0, "ops": 0, "bytes": 0, "resent": 0, "streams": 0, "snapshot_ops": 0,
                       "restarted": 0}

    def follow(self, standby: str | None) -> None:
        """Stream to ``standby`` from now on (a new stream, starting with a snapshot); None: no standby."""
        with self._lock:
            if standby == self.standby:
                return
            self._new_stream(standby)

    def _new_stream(self, standby: str | None) -> None:
        """(under the lock) a new stream to ``standby``, from a snapshot."""
        self.standby = standby
        self._pending.clear()
        self._progress_of.clear()
        self._confirmed = {}
        self.snapshot_confirmed = False
        self.confirmed_index = 0
        self._snapshot_wanted = standby is not None
        if standby is not None:
            self.stream += 1
            self.counts["streams"] += 1

    def snapshot_wanted(self) -> bool:
        with self._lock:
            return self._snapshot_wanted

    def on_commit(self, store: ServerStore, ops: list[Op]) -> list[ReplicaBatch]:
        """The batches of one commit (the worker thread, right after the commit): the snapshot of
        ``store`` when a new standby waits for one, else ``ops``; kept until confirmed."""
        with self._lock:
            if self.standby is None:
                return []
            reset = self._snapshot_wanted
            if reset:
                ops = snapshot_ops(store)
                self._snapshot_wanted = False
                self.counts["snapshot_ops"] += len(ops)
            if not ops and not reset:
                return []
            chunks = chunk_ops(ops, self.max_batch_bytes) or [[]]
            batches = []
            now = time.monotonic()
            for k, chunk in enumerate(chunks):
                index = self._next_index
                self._next_index += 1
                batch = ReplicaBatch(robot=self.host, seq=index, time_s=time.time() % 1e6, term=self.term,
                                     stream=self.stream, reset=reset and k == 0,
                                     snapshot_end=reset and k == len(chunks) - 1, ops=chunk)
                progress = {op[1]: op[2] for op in chunk if op[0] == "progress"}
                if progress:
                    self._progress_of[index] = progress
                self._pending[index] = (batch, now)
                batches.append(batch)
                self.counts["batches"] += 1
                self.counts["ops"] += len(chunk)
            return batches

    def on_confirmed(self, standby: str, term: int, stream: int, index: int, complete: bool) -> bool:
        """The standby says it applied every batch of (``term``, ``stream``) up to ``index``.

        A standby that had confirmed this stream and now reports no stream at all (stream 0: it
        restarted, quicker than the timeout that would have replaced it, and its copy went with its
        process) is sent a new stream from a snapshot; returns True then. Until it confirms that
        one, nothing more is acknowledged. Only stream 0 counts: a standby's statuses go out from two
        threads, so one computed earlier (a lower index, the snapshot not yet complete) may arrive
        after a later one; those are stale, not a lost copy (measured: taking them for one restarted
        the stream about every 15 s and held every robot's acknowledgements for up to 4.6 s)."""
        with self._lock:
            if standby != self.standby or term != self.term:
                return False
            if self.snapshot_confirmed and stream == 0:
                self._new_stream(standby)
                self.counts["restarted"] += 1
                return True
            if stream != self.stream or not complete:
                return False
            if index <= self.confirmed_index:
                return False
            for done in [i for i in self._pending if i <= index]:
                del self._pending[done]
            for done in sorted(i for i in self._progress_of if i <= index):
                for robot, seq in self._progress_of.pop(done).items():
                    self._confirmed[robot] = max(self._confirmed.get(robot, 0), seq)
            self.confirmed_index = index
            self.snapshot_confirmed = True
            return False

    def due(self, now_s: float, older_than_s: float) -> list[ReplicaBatch]:
        """Batches not confirmed and last sent ``older_than_s`` or more ago (marked sent now)."""
        with self._lock:
            due = [batch for batch, sent in self._pending.values() if now_s - sent >= older_than_s]
            for batch in due:
                self._pending[batch.seq] = (batch, now_s)
            self.counts["resent"] += len(due)
            return due

    def confirmed_seq(self, robot: str) -> int:
        """The highest contiguous sequence number of ``robot`` the standby has confirmed (0: none)."""
        with self._lock:
            return self._confirmed.get(robot, 0)

    def unconfirmed(self) -> int:
        with self._lock:
            return len(self._pending)

    def to_dict(self) -> dict:
        with self._lock:
            return {"standby": self.standby, "stream": self.stream, "confirmed_index": self.confirmed_index,
                    "unconfirmed": len(self._pending), **self.counts}


class ReplicaReceiver:
    """The standby's copy: ``path`` is the store file it writes (the one its own server node opens
    if it takes over). :meth:`on_batch` applies a batch of the host it follows, in order; ``term``,
    ``stream``, ``index`` and ``complete`` are what it reports in its :class:`~dslam.comm.TeamStatus`."""

    def __init__(self, path: str | Path, config: StoreConfig = StoreConfig()) -> None:
        self.path = Path(path)
        self.config = config
        self._lock = threading.Lock()
        self.store: ServerStore | None = None
        self.host: str | None = None
        self.term = 0
        self.stream = 0
        self.index = 0
        self.complete = False
        self.counts = {"applied": 0, "ops": 0, "out_of_order": 0, "duplicates_or_stale": 0, "ignored": 0, "errors": 0}
        self.errors: list[str] = []
        self.max_ahead = 4096
        self._ahead: dict[int, ReplicaBatch] = {}

    def _fresh(self) -> None:
        if self.store is not None:
            self.store.close()
        for suffix in ("", "-wal", "-shm"):
            Path(str(self.path) + suffix).unlink(missing_ok=True)
        self.store = ServerStore(self.path, self.config)

    def on_batch(self, batch: ReplicaBatch, host: str, term: int) -> bool:
        """Apply ``batch`` if it comes from ``host`` in ``term`` and is the next of its stream (or
        starts a new stream); True when applied."""
        with self._lock:
            if batch.robot != host or batch.term != term:
                self.counts["ignored"] += 1
                return False
            if batch.reset and (batch.robot, batch.term, batch.stream) != (self.host, self.term, self.stream):
                self._fresh()
                self.host, self.term, self.stream, self.index, self.complete = batch.robot, batch.term, batch.stream, \
                    batch.seq - 1, False
                self._ahead = {seq: b for seq, b in self._ahead.items() if (b.term, b.stream) == (batch.term, batch.stream)}
            if (batch.robot, batch.term, batch.stream) != (self.host, self.term, self.stream) or batch.seq <= self.index:
                self.counts["duplicates_or_stale"] += 1
                return False
            if batch.seq > self.index + 1:  # ahead of a gap: kept until the missing ones come again
                self.counts["out_of_order"] += 1
                if len(self._ahead) < self.max_ahead:
                    self._ahead[batch.seq] = batch
                return False
            applied = self._apply(batch)
            while applied and self.index + 1 in self._ahead:
                applied = self._apply(self._ahead.pop(self.index + 1))
            for stale in [seq for seq in self._ahead if seq <= self.index]:
                del self._ahead[stale]
            return applied

    def _apply(self, batch: ReplicaBatch) -> bool:
        assert self.store is not None
        try:
            apply_ops(self.store, batch.ops)
            self.store.commit()
        except ReplicaError as err:
            self.store.rollback()
            self.counts["errors"] += 1
            self.errors.append(f"batch {batch.seq} of {batch.robot}: {err}")
            return False
        self.index = batch.seq
        self.complete = self.complete or batch.snapshot_end
        self.counts["applied"] += 1
        self.counts["ops"] += len(batch.ops)
        return True

    def holds(self, host: str, term: int, stream: int) -> bool:
        """A complete copy of ``host``'s stream ``stream`` in ``term``."""
        with self._lock:
            return self.complete and (self.host, self.term, self.stream) == (host, term, stream)

    def state(self) -> tuple[int, int, bool]:
        """``(stream, index, complete)`` for the team status."""
        with self._lock:
            return self.stream, self.index, self.complete

    def close(self) -> None:
        with self._lock:
            if self.store is not None:
                self.store.close()
                self.store = None

    def to_dict(self) -> dict:
        with self._lock:
            return {"path": str(self.path), "host": self.host, "term": self.term, "stream": self.stream,
                    "index": self.index, "complete": self.complete, **self.counts, "errors": self.errors[:20]}
