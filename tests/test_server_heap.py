"""The server's allocator tuning (dslam.server.heap): settings, trims, and the effect of a fixed
mmap threshold, checked in a child process so that this one's allocator is left alone."""
from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

from dslam.server.heap import HeapConfig, HeapTrimmer, heap_stats, tune_heap

glibc = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the tuning is glibc's mallopt/malloc_trim")


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="mmap_threshold"):
        HeapConfig(mmap_threshold=0)
    with pytest.raises(ValueError, match="arena_max"):
        HeapConfig(arena_max=0)
    with pytest.raises(ValueError, match="trim_every_s"):
        HeapConfig(trim_every_s=-1.0)
    with pytest.raises(ValueError, match="every_s"):
        HeapTrimmer(-1.0)


def test_the_server_cli_default_is_heap_configs():
    from dslam.cli import build_parser

    args = build_parser().parse_args(["server", "--out", "x", "--listen", "tcp/127.0.0.1:7447"])
    assert args.heap_mmap_threshold == HeapConfig().mmap_threshold and not args.no_heap_tuning


def test_disabled_tuning_does_nothing():
    assert tune_heap(HeapConfig(enabled=False)).applied == ("disabled",)


@glibc
def test_the_trimmer_keeps_its_period():
    trimmer = HeapTrimmer(10.0)
    start = trimmer._next_s - 10.0
    assert not trimmer.maybe_trim(start + 5.0) and trimmer.trims == 0
    assert trimmer.maybe_trim(start + 10.0) and trimmer.trims == 1
    assert not trimmer.maybe_trim(start + 15.0)
    assert trimmer.maybe_trim(start + 21.0) and trimmer.trims == 2
    report = trimmer.to_dict()
    assert report["trims"] == 2 and 0 <= report["trim_ms_mean"] <= report["trim_ms_max"]
    never = HeapTrimmer(0.0)
    assert not never.maybe_trim(1e12) and never.to_dict()["trim_ms_mean"] is None


CHILD = """
import ctypes, json
from dslam.server.heap import HeapConfig, heap_stats, tune_heap
libc = ctypes.CDLL("libc.so.6"); libc.malloc.restype = ctypes.c_void_p; libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
if TUNE:
    print(json.dumps({"applied": tune_heap(HeapConfig()).applied}))
size = 4 * 2**20
mapped = []
for _ in range(3):  # glibc's dynamic threshold rises past a freed mapped block: the next ones come from the arena
    block = libc.malloc(size)
    ctypes.memset(block, 1, size)
    mapped.append(heap_stats().mmapped_bytes)
    libc.free(block)
print(json.dumps({"mapped": mapped, "after": heap_stats().mmapped_bytes}))
"""


def _child(tune: bool) -> list[dict]:
    out = subprocess.run([sys.executable, "-c", f"TUNE = {tune}\n" + CHILD], capture_output=True, text=True,
                         check=True, timeout=60).stdout
    return [json.loads(line) for line in out.splitlines()]


@glibc
def test_a_fixed_mmap_threshold_returns_every_large_block():
    default = _child(False)[-1]
    applied, tuned = _child(True)
    assert applied["applied"] == ["mmap_threshold=262144", "arena_max=2"]
    size = 4 * 2**20
    # tuned: each 4 MiB block is mapped on its own, and unmapped when freed
    assert all(m >= tuned["after"] + size for m in tuned["mapped"]), tuned
    # glibc's default: after the first block is freed, the next ones are carved from the heap
    assert default["mapped"][0] >= default["after"] + size and default["mapped"][1] < default["after"] + size, default


@glibc
def test_heap_stats_reports_this_process():
    stats = heap_stats()
    assert stats is not None and stats.in_use_bytes > 0 and stats.arena_bytes >= stats.in_use_bytes
    assert set(stats.to_dict()) == {"arena_mib", "in_use_mib", "free_mib", "mmapped_mib"}
