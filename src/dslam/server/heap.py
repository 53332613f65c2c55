"""Keep a long-running server's C heap from holding on to memory it has freed (glibc only).

Why: under the shared-route load (``benchmarks/bench_load.py --places shared``) the server's
resident memory grew several times faster than what it held. memray and ``mallinfo2`` showed
the live heap growing slowly with the map while glibc kept ever more *freed* memory: the
verification's pose-net activations, decoded images and pickled graph problems are large,
short-lived blocks, allocated on several threads. glibc raises its mmap threshold each time
such a block is freed (up to 32 MiB), so the next ones are carved from the thread arenas, and
the freed pieces stay resident between the long-lived small objects of the map.

What this does, on glibc (elsewhere it does nothing and says so in :attr:`HeapTuning.applied`):

* ``mallopt(M_MMAP_THRESHOLD, ...)``: a fixed threshold, so blocks from ``mmap_threshold``
  bytes up are always mapped on their own and go back to the kernel when freed (setting it
  also switches off the dynamic adjustment);
* ``mallopt(M_ARENA_MAX, ...)``: at most this many malloc arenas, so freed memory is not
  spread over one arena per thread that touched the heap;
* :class:`HeapTrimmer`: ``malloc_trim(0)`` every ``trim_every_s`` seconds, which hands the
  free pages inside every arena back to the kernel (a few ms with a heap of some hundred MiB).

No library does this (it is three libc calls through :mod:`ctypes`); the figures are in
``docs/reliability.md``.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools
import platform
import time
from dataclasses import dataclass

__all__ = ["HeapConfig", "HeapStats", "HeapTrimmer", "HeapTuning", "heap_stats", "trim_heap", "tune_heap"]

# mallopt parameters (glibc's malloc.h)
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8


@dataclass(frozen=True)
class HeapConfig:
    """``mmap_threshold``: bytes from which a block is mapped on its own (``None``: glibc's
    dynamic default). ``arena_max``: malloc arenas at most (``None``: glibc's default, 8 per
    core). ``trim_every_s``: period of ``malloc_trim`` (0: never). ``enabled=False`` leaves the
    allocator as it is."""

    enabled: bool = True
    mmap_threshold: int | None = 256 * 1024
    arena_max: int | None = 2
    trim_every_s: float = 10.0

    def __post_init__(self) -> None:
        if self.mmap_threshold is not None and not 0 < self.mmap_threshold <= 32 * 2**20:
            raise ValueError(f"HeapConfig: mmap_threshold must be in (0, 32 MiB], got {self.mmap_threshold}")
        if self.arena_max is not None and self.arena_max < 1:
            raise ValueError(f"HeapConfig: arena_max must be >= 1, got {self.arena_max}")
        if self.trim_every_s < 0:
            raise ValueError(f"HeapConfig: trim_every_s must be >= 0, got {self.trim_every_s}")


@dataclass(frozen=True)
class HeapTuning:
    """What :func:`tune_heap` did: ``applied`` names the settings that took effect, or says why none did."""

    applied: tuple[str, ...]
    glibc: bool


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]


@functools.cache
def _libc() -> ctypes.CDLL | None:
    """glibc, or ``None`` on any other C library (musl, macOS, Windows)."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    library = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    if not all(hasattr(library, name) for name in ("mallopt", "malloc_trim", "mallinfo2")):
        return None
    library.mallinfo2.restype = _MallInfo2
    library.malloc_trim.argtypes = [ctypes.c_size_t]
    library.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    return library


def tune_heap(config: HeapConfig = HeapConfig()) -> HeapTuning:
    """Apply ``config``'s ``mallopt`` settings to this process (call it early, before the threads
    start). Does nothing when disabled or off glibc."""
    libc = _libc()
    if not config.enabled:
        return HeapTuning(("disabled",), libc is not None)
    if libc is None:
        return HeapTuning(("not glibc: allocator left as it is",), False)
    applied = []
    if config.mmap_threshold is not None and libc.mallopt(_M_MMAP_THRESHOLD, int(config.mmap_threshold)) == 1:
        applied.append(f"mmap_threshold={config.mmap_threshold}")
    if config.arena_max is not None and libc.mallopt(_M_ARENA_MAX, int(config.arena_max)) == 1:
        applied.append(f"arena_max={config.arena_max}")
    return HeapTuning(tuple(applied), True)


@dataclass(frozen=True)
class HeapStats:
    """glibc's ``mallinfo2``: bytes the arenas hold from the kernel (``arena_bytes``), of which in
    use (``in_use_bytes``) and free (``free_bytes``), and bytes in blocks mapped on their own
    (``mmapped_bytes``)."""

    arena_bytes: int
    in_use_bytes: int
    free_bytes: int
    mmapped_bytes: int

    def to_dict(self) -> dict[str, float]:
        mib = 2.0**20
        return {"arena_mib": self.arena_bytes / mib, "in_use_mib": self.in_use_bytes / mib,
                "free_mib": self.free_bytes / mib, "mmapped_mib": self.mmapped_bytes / mib}


def heap_stats() -> HeapStats | None:
    """This process's malloc figures, or ``None`` off glibc."""
    libc = _libc()
    if libc is None:
        return None
    info = libc.mallinfo2()
    return HeapStats(int(info.arena), int(info.uordblks), int(info.fordblks), int(info.hblkhd))


def trim_heap() -> bool:
    """``malloc_trim(0)`` now: True when glibc released memory, False otherwise (or off glibc)."""
    libc = _libc()
    return bool(libc.malloc_trim(0)) if libc is not None else False


class HeapTrimmer:
    """``malloc_trim(0)`` at most every ``every_s`` seconds, from whichever thread calls :meth:`maybe_trim`.

    ``trims`` counts the calls and ``trim_ms_max`` / ``trim_ms_total`` time them. A no-op off
    glibc or with ``every_s == 0``.
    """

    def __init__(self, every_s: float) -> None:
        if every_s < 0:
            raise ValueError(f"HeapTrimmer: every_s must be >= 0, got {every_s}")
        self.every_s = float(every_s)
        self.trims = 0
        self.trim_ms_max = 0.0
        self.trim_ms_total = 0.0
        self._active = every_s > 0 and _libc() is not None
        self._next_s = time.monotonic() + self.every_s

    def maybe_trim(self, now_s: float | None = None) -> bool:
        """Trim when the period has passed; True when it did."""
        if not self._active:
            return False
        now_s = time.monotonic() if now_s is None else now_s
        if now_s < self._next_s:
            return False
        tick = time.perf_counter()
        trim_heap()
        milliseconds = 1e3 * (time.perf_counter() - tick)
        self.trims += 1
        self.trim_ms_total += milliseconds
        self.trim_ms_max = max(self.trim_ms_max, milliseconds)
        self._next_s = now_s + self.every_s
        return True

    def to_dict(self) -> dict:
        return {"every_s": self.every_s, "trims": self.trims, "trim_ms_max": self.trim_ms_max,
                "trim_ms_mean": self.trim_ms_total / self.trims if self.trims else None}
