"""Run folders shared by the trainers: the repository state, RNG state for exact resume, JSONL logs."""
from __future__ import annotations

import json
import random
import subprocess
from pathlib import Path

import numpy as np
import torch

__all__ = ["append_jsonl", "git_state", "rng_state", "set_rng_state"]


def git_state() -> dict:
    """Commit and working-tree state of the repository holding this file (or 'unknown')."""
    where = Path(__file__).resolve().parent

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", *args], cwd=where, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit or "unknown", "dirty": bool(status) if status is not None else None}


def rng_state() -> dict:
    """The Python, numpy and torch generator states, as torch.save can store them (weights_only)."""
    kind, keys, position, has_gauss, cached = np.random.get_state()
    return {
        "python": random.getstate(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(position),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` returned."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    saved = state["numpy"]
    np.random.set_state(
        (saved["kind"], saved["keys"].numpy().astype(np.uint32), saved["pos"], saved["has_gauss"], saved["cached_gaussian"])
    )
    torch.set_rng_state(state["torch"])


def append_jsonl(path: Path, record: dict) -> None:
    """Append one JSON record as a line of ``path``."""
    with path.open("a") as handle:
        handle.write(json.dumps(record, allow_nan=True) + "\n")
