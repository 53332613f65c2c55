"""Run one ``dslam`` command (e.g. ``server ...``) with Python's ``tracemalloc`` on, and write what
its memory is made of every ``--every`` seconds: resident memory, glibc's ``mallinfo2`` (bytes in
use and free inside malloc's arenas), Python's traced allocations, the 25 allocation sites that
grew most since the first probe (``tracemalloc`` snapshot diff, by file and line), and the object
types that grew most in number (``gc``). A tool for the memory questions of ``docs/team.md``, not
a benchmark: tracemalloc slows the process.

Usage: ``python benchmarks/probe_memory.py --out DIR [--every 30] -- server --listen ...`` (everything
after ``--`` is ``dslam``'s command line); ``bench_team_netns.py --probe-memory DIR`` starts its
server this way. Writes ``DIR/probe.jsonl`` (one JSON object per probe).
"""
from __future__ import annotations

import argparse
import ctypes
import gc
import json
import sys
import threading
import time
import tracemalloc
from collections import Counter
from pathlib import Path


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


def mallinfo_mib() -> dict | None:
    """glibc's view: bytes in use (``uordblks`` + mmapped ``hblkhd``) and free inside the arenas (``fordblks``)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallinfo2.restype = _Mallinfo2
        info = libc.mallinfo2()
    except (OSError, AttributeError):
        return None
    return {"in_use": round((info.uordblks + info.hblkhd) / 2**20, 1), "free_in_arenas": round(info.fordblks / 2**20, 1)}


def rss_mib() -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        return None
    return None


def object_counts() -> Counter:
    return Counter(type(o).__name__ for o in gc.get_objects())


def probe_loop(out: Path, every_s: float, stop: threading.Event) -> None:
    started = time.monotonic()
    baseline = None
    counts0: Counter | None = None
    ignore = [tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, __file__)]
    with open(out / "probe.jsonl", "a") as handle:
        while not stop.wait(every_s):
            snapshot = tracemalloc.take_snapshot().filter_traces(ignore)
            counts = object_counts()
            current, peak = tracemalloc.get_traced_memory()
            record = {"t_s": round(time.monotonic() - started, 1), "rss_mib": rss_mib(), "malloc": mallinfo_mib(),
                      "traced_mib": round(current / 2**20, 2), "traced_peak_mib": round(peak / 2**20, 2)}
            if baseline is None:
                baseline, counts0 = snapshot, counts
                record["top"] = [{"where": str(s.traceback[0]), "mib": round(s.size / 2**20, 3), "count": s.count}
                                 for s in snapshot.statistics("lineno")[:25]]
            else:
                record["grew"] = [{"where": str(d.traceback[0]), "mib": round(d.size_diff / 2**20, 3),
                                   "now_mib": round(d.size / 2**20, 3), "count": d.count_diff}
                                  for d in snapshot.compare_to(baseline, "lineno")[:25]]
                assert counts0 is not None
                record["objects_grew"] = (counts - counts0).most_common(15)
            handle.write(json.dumps(record) + "\n")
            handle.flush()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--every", type=float, default=30.0, help="seconds between probes")
    parser.add_argument("--frames", type=int, default=1, help="tracemalloc traceback depth")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- then dslam's arguments")
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("no dslam command after --")
    args.out.mkdir(parents=True, exist_ok=True)
    from dslam.cli import main as dslam_main  # imported before the trace starts: the imports are not the question
    import dslam.server.node  # noqa: F401
    import dslam.server.merge  # noqa: F401

    tracemalloc.start(args.frames)
    stop = threading.Event()
    thread = threading.Thread(target=probe_loop, args=(args.out, args.every, stop), daemon=True)
    thread.start()
    try:
        return dslam_main(command)
    finally:
        stop.set()


if __name__ == "__main__":  # the optimiser process imports this file as __mp_main__: nothing may run then
    sys.exit(main())
