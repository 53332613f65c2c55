"""The pipeline's timeline as measured: a Gantt chart of its four threads (the paper's fig. 5).

One row per thread (camera, accelerator, host VO, host NetVLAD), one bar per job
(:class:`dslam.runtime.pipeline.StageEvent`), times in milliseconds from the window's start;
dotted vertical lines mark the frames' arrivals. :func:`plot_timeline` draws on a given axes;
:func:`save_timeline` picks a window of a few NetVLAD periods from a report, saves the PNG and
writes the events it drew as JSON beside it (same name, ``.json``).
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dslam.runtime.pipeline import THREADS, PipelineReport, StageEvent

__all__ = ["JOB_COLOURS", "plot_timeline", "save_timeline", "timeline_window"]

#: Colour and legend label of each job kind.
JOB_COLOURS: dict[str, tuple[str, str]] = {
    "read": ("#9e9e9e", "read frame"),
    "pose_cnn": ("#ef6c00", "pose CNN (T1)"),
    "place_cnn": ("#c62828", "place CNN (T0)"),
    "place_seg": ("#e57373", "place CNN segment (T0 = sum, T0s = longest)"),
    "pre": ("#64b5f6", "VO pre-processing (T2)"),
    "post": ("#1565c0", "VO tracking + composition (T2)"),
    "depth_cnn": ("#ffb74d", "depth CNN, keyframes (in T1)"),
    "wait_depth": ("#e0e0e0", "VO waits for keyframe depth"),
    "vlad_pca": ("#2e7d32", "VLAD + PCA (T3)"),
}

_ROW_LABELS = {
    "camera": "camera",
    "accelerator": "accelerator",
    "host_vo": "host: VO",
    "host_netvlad": "host: NetVLAD",
}


def plot_timeline(
    ax,
    events: Sequence[StageEvent],
    start_s: float,
    end_s: float,
    arrivals_s: Sequence[float] | None = None,
    label_frames: bool = True,
) -> None:
    """Draw the jobs of ``events`` that overlap ``[start_s, end_s]`` as a Gantt chart on ``ax``.

    ``arrivals_s``: frame arrival times (s), drawn as dotted lines; ``label_frames``: write the
    frame number in bars wide enough to hold it. The x axis is in ms from ``start_s``.
    """
    if not end_s > start_s:
        raise ValueError(f"plot_timeline: the window must have end_s > start_s, got {start_s} .. {end_s}")
    rows = {name: len(THREADS) - 1 - i for i, name in enumerate(THREADS)}
    width_ms = (end_s - start_s) * 1e3
    drawn: set[str] = set()
    for event in events:
        if event.end_s < start_s or event.start_s > end_s or event.thread not in rows:
            continue
        colour, label = JOB_COLOURS.get(event.job, ("#000000", event.job))
        left_ms = (event.start_s - start_s) * 1e3
        length_ms = max((event.end_s - event.start_s) * 1e3, width_ms * 1e-3)  # keep tiny jobs visible
        y = rows[event.thread]
        ax.broken_barh(
            [(left_ms, length_ms)], (y - 0.35, 0.7), facecolors=colour, edgecolors="black", linewidth=0.3,
            label=None if event.job in drawn else label,
        )
        drawn.add(event.job)
        if label_frames and length_ms > width_ms * 0.025:
            ax.text(left_ms + length_ms / 2, y, str(event.frame), ha="center", va="center", fontsize=6, color="white")
    if arrivals_s is not None:
        for arrival in arrivals_s:
            if start_s <= arrival <= end_s:
                ax.axvline((arrival - start_s) * 1e3, color="black", linestyle=":", linewidth=0.6)
    ax.set_yticks([rows[name] for name in THREADS], [_ROW_LABELS[name] for name in THREADS])
    ax.set_ylim(-0.6, len(THREADS) - 0.4)
    ax.set_xlim(0.0, width_ms)
    ax.set_xlabel("time [ms]  (dotted: frame arrivals)")
    ax.grid(True, axis="x", linewidth=0.3)
    if drawn:
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.28), ncol=3, fontsize="small", frameon=False)


def timeline_window(report: PipelineReport, periods: int = 3, max_frame_periods: int = 40) -> tuple[float, float]:
    """``(start_s, end_s)``: ``periods`` NetVLAD periods from a place frame in the middle of the run.

    The window starts at the arrival of the middle place frame and ends ``periods`` place frames
    later (or, near the end of the run, ``periods * N * T_f`` later), but at most
    ``max_frame_periods`` frame periods after its start, so that bars stay readable for a large N.
    """
    if periods < 1:
        raise ValueError(f"timeline_window: periods must be >= 1, got {periods}")
    if report.frames == 0:
        raise ValueError("timeline_window: the report has no frames")
    period_s = report.frame_period_ms / 1e3
    code_frames = [int(f) for f in report.code_frames if f < report.frames]
    if code_frames:
        middle = len(code_frames) // 2
        start = report.arrival_s[code_frames[middle]]
        if middle + periods < len(code_frames):
            end = report.arrival_s[code_frames[middle + periods]]
        else:
            end = start + periods * report.final_n * period_s
    else:
        start = report.arrival_s[report.frames // 2]
        end = start + periods * report.final_n * period_s
    if not np.isfinite(start):
        raise ValueError("timeline_window: the middle frame never arrived (the run stopped early)")
    end = min(end, start + max_frame_periods * period_s)
    return float(start), float(max(end, start + period_s))


def save_timeline(path: str | Path, report: PipelineReport, periods: int = 3, title: str | None = None) -> Path:
    """Save the Gantt chart of ``periods`` NetVLAD periods of ``report`` at ``path`` (PNG) and the
    events drawn as JSON beside it; returns ``path``."""
    from matplotlib.figure import Figure

    path = Path(path)
    start, end = timeline_window(report, periods)
    # a little before the first arrival, so that the jobs it starts are seen whole
    margin = 0.05 * (end - start)
    start, end = start - margin, end + margin
    fig = Figure(figsize=(11, 3.6), layout="constrained")
    ax = fig.add_subplot()
    plot_timeline(ax, report.events, start, end, arrivals_s=report.arrival_s)
    ax.set_title(title or f"pipeline timeline: T_f = {report.frame_period_ms:g} ms, N = {report.final_n} at the end of the run")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    shown = [
        {
            "thread": e.thread, "job": e.job, "frame": e.frame, "ready_ms": (e.ready_s - start) * 1e3,
            "start_ms": (e.start_s - start) * 1e3, "end_ms": (e.end_s - start) * 1e3, "cpu_ms": e.cpu_ms,
        }
        for e in report.events
        if e.end_s >= start and e.start_s <= end
    ]
    arrivals = [(float(a) - start) * 1e3 for a in report.arrival_s if start <= a <= end]
    data = {"window_start_s": start, "window_end_s": end, "N": report.final_n, "Tf_ms": report.frame_period_ms,
            "arrivals_ms": arrivals, "events": shown}
    path.with_suffix(".json").write_text(json.dumps(data, indent=2) + "\n")
    return path
