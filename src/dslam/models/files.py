"""Reading the project's model files (``torch.save`` dicts) with errors that name the file."""
from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import torch

__all__ = ["read_model_file"]


def read_model_file(path: str | Path, what: str, required: Iterable[str] = ()) -> dict:
    """The dict stored at ``path`` (tensors on the CPU, ``weights_only``), holding every key of ``required``.

    ``FileNotFoundError`` when there is no file; ``ValueError`` naming the file when torch cannot read
    it or a required entry is missing or ``None`` (``what`` names the kind of file, e.g. "pose-net file").
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises pickle, zip and runtime errors for foreign files
        raise ValueError(f"{path}: not a torch file dslam can read ({type(err).__name__}: {err})") from None
    required = tuple(required)
    if not isinstance(content, dict) or any(key not in content for key in required):
        keys = " and ".join(repr(k) for k in required)
        raise ValueError(f"{path}: not a {what} (needs {keys} entries)")
    return content
