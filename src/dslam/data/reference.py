"""Where the small real reference data lives (KITTI poses, loop ground truth, a real snippet).

The data is never part of the repository. It is looked for, in order, at ``$DSLAM_SHARED_DATA``,
then at ``../shared/data`` beside the repository (found by walking up from this file and from
the working directory). Tests and benchmarks skip cleanly when it is absent.
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["shared_data_dir"]

ENV_VAR = "DSLAM_SHARED_DATA"


def shared_data_dir() -> Path | None:
    """The reference data folder, or ``None`` when it cannot be found."""
    env = os.environ.get(ENV_VAR)
    if env:
        path = Path(env)
        return path if path.is_dir() else None
    for start in (Path(__file__).resolve(), Path.cwd().resolve()):
        for parent in start.parents:
            candidate = parent / "shared" / "data"
            if (candidate / "README.md").is_file():
                return candidate
    return None
