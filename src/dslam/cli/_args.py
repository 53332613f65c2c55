"""Argument types shared by the subcommands (argparse ``type=`` callables)."""
from __future__ import annotations

import argparse

__all__ = ["frame_range", "image_size"]


def image_size(text: str) -> tuple[int, int]:
    """``"608x160"`` -> ``(608, 160)``: an image size as WIDTHxHEIGHT, each at least 8 pixels."""
    try:
        width, height = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, e.g. 608x160, got {text!r}") from None
    if width < 8 or height < 8:
        raise argparse.ArgumentTypeError(f"size must be at least 8x8, got {text!r}")
    return width, height


def frame_range(text: str) -> tuple[int | None, int | None]:
    """``"A:B"`` -> ``(A, B)``: frames A to B-1, either end may be left out (``":200"``, ``"100:"``)."""
    start, sep, stop = text.partition(":")
    try:
        first = int(start) if start else None
        last = int(stop) if stop else None
    except ValueError:
        raise argparse.ArgumentTypeError(f"frames must be A:B (frames A to B-1), got {text!r}") from None
    if not sep or (first is not None and first < 0) or (first is not None and last is not None and last <= first):
        raise argparse.ArgumentTypeError(f"frames must be A:B with 0 <= A < B (frames A to B-1), got {text!r}")
    return first, last
