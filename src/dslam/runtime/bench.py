"""The pipeline benchmark behind ``dslam bench pipeline``: the paper's Table I measured here.

:func:`run_pipeline_benchmark` plays a sequence (a folder in KITTI layout, or a short simulated
street-grid drive rendered at 608x160 and played again from the start until ``frames`` frames
have passed) through the four-thread pipeline at the camera rate, with the adaptive schedule,
and returns the measured stage times next to the paper's, the N chosen, the late frames, the
CPU use of each thread, the VO latency, and the timeline figure (fig. 5 as measured).

Reading the figures: every stage time is a wall time of one job, so it includes any time the
thread waited for a core. On a machine shared with other work they are pessimistic; the load
average before and after the run is part of the result.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from dslam.vo import DEFAULT_REFINE_ABOVE_DEG
from dslam.runtime.schedule import (
    DEFAULT_MARGIN,
    PAPER_FRAME_PERIOD_MS,
    PAPER_N,
    PAPER_TIMES,
    NBudget,
    ScheduleSolution,
    Stage,
    StageTimes,
    budget_for_n,
    solve_n,
)

__all__ = [
    "ENCODERS",
    "PipelineBenchConfig",
    "PipelineBenchmark",
    "format_table",
    "render_bench_sequence",
    "run_pipeline_benchmark",
]

#: ``--encoder`` names -> encoder presets of :mod:`dslam.models.encoders`.
ENCODERS = {"default": "light_vgg", "vgg16": "vgg16_conv5"}

_SIZE = (608, 160)
#: ``--segments`` choices: how the place CNN is cut into accelerator jobs (``none``: one job).
SEGMENTS = ("auto", "pool", "conv", "none")


@dataclass(frozen=True)
class PipelineBenchConfig:
    """Settings of one benchmark run.

    ``encoder``: ``'default'`` (the light VGG-like encoder) or ``'vgg16'`` (VGG-16 to conv5_3).
    ``fps``: camera rate. ``frames``: frames played. ``sequence``: a KITTI-layout folder, or None
    to render (or reuse) a simulated drive of ``render_frames`` frames under ``out_dir``.
    ``backend``: ``'auto'`` (ONNX Runtime when :mod:`dslam.runtime.models` offers the runners,
    else torch), ``'torch'`` (float) or ``'onnxruntime'``; ``precision``: ``'int8'`` or
    ``'fp32'`` (ONNX Runtime only). ``threads``: torch intra-op threads during the run.
    ``margin`` / ``statistic``: of the schedule (see :mod:`dslam.runtime.schedule`).
    ``timeline_periods``: NetVLAD periods drawn in the timeline. ``max_in_flight``: frames the
    pipeline may hold before the camera must wait (its buffer, see :mod:`dslam.runtime.pipeline`).
    ``refine_above_deg``: the pose CNN's de-rotation refinement, as the agents run it
    (:func:`dslam.runtime.stages.refined_stages`); ``None``: the first answers only. ``vo``:
    ``"keyframe"`` (the agents' default: keyframe tracking with the depth net,
    :func:`dslam.runtime.stages.vo_stages`) or ``"posenet"``. ``segments``: how the place CNN runs
    on the accelerator (ONNX Runtime only): ``"auto"`` (cut at its pools when it is long, VGG-16;
    :func:`dslam.runtime.stages.build_stages`), ``"pool"``, ``"conv"`` or ``"none"`` (one job).
    ``place_threads``: ONNX Runtime intra-op threads of the place CNN (None: one, like the pose CNN).
    ``camera_height``: the keyframe VO's road-plane scale, as the agents run it
    (:func:`dslam.vo.robot.ground_config_for`; ``"auto"``: what the sequence states).
    """

    encoder: Literal["default", "vgg16"] = "default"
    fps: float = 20.0
    frames: int = 1000
    sequence: Path | None = None
    out_dir: Path = Path("out/bench_pipeline")
    render_frames: int = 200
    backend: Literal["auto", "torch", "onnxruntime"] = "auto"
    precision: Literal["int8", "fp32"] = "int8"
    pose_model: Path | None = None
    place_model: Path | None = None
    threads: int = 1
    margin: float = DEFAULT_MARGIN
    statistic: Literal["median", "p95"] = "p95"
    seed: int = 0
    timeline_periods: int = 3
    max_in_flight: int = 4
    refine_above_deg: float | None = DEFAULT_REFINE_ABOVE_DEG
    vo: str = "keyframe"
    camera_height: str | float | None = "auto"
    segments: Literal["auto", "pool", "conv", "none"] = "auto"
    place_threads: int | None = None

    def __post_init__(self) -> None:
        if self.segments not in SEGMENTS:
            raise ValueError(f"segments must be one of {SEGMENTS}, got {self.segments!r}")
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {sorted(ENCODERS)}, got {self.encoder!r}")
        if not self.fps > 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        if self.frames < 2:
            raise ValueError(f"frames must be at least 2, got {self.frames}")
        if self.render_frames < 2:
            raise ValueError(f"render_frames must be at least 2, got {self.render_frames}")
        if self.threads < 1:
            raise ValueError(f"threads must be at least 1, got {self.threads}")

    @property
    def frame_period_ms(self) -> float:
        return 1000.0 / self.fps


@dataclass(frozen=True, eq=False)
class PipelineBenchmark:
    """The measured figures (see :meth:`to_dict` for the JSON layout)."""

    config: PipelineBenchConfig
    times_median: StageTimes
    times_p95: StageTimes
    n: int
    n_from_medians: ScheduleSolution
    late_frames: tuple[int, ...]
    frames: int
    codes: int
    cpu_use: dict[str, float]
    vo_latency_ms: np.ndarray
    changes: list[dict]
    budget_smaller_n: NBudget | None
    calibration: StageTimes | None
    stages: dict
    sequence: Path
    loops: int
    wall_s: float
    timeline_png: Path
    load_before: tuple[float, float, float]
    load_after: tuple[float, float, float]
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        latency = self.vo_latency_ms[np.isfinite(self.vo_latency_ms)]
        return {
            "T0_ms": self.times_median.t0_ms,
            "T1_ms": self.times_median.t1_ms,
            "T2_ms": self.times_median.t2_ms,
            "T3_ms": self.times_median.t3_ms,
            "T0_p95_ms": self.times_p95.t0_ms,
            "T1_p95_ms": self.times_p95.t1_ms,
            "T2_p95_ms": self.times_p95.t2_ms,
            "T3_p95_ms": self.times_p95.t3_ms,
            "Tf_ms": self.config.frame_period_ms,
            "T0_p95_frame_periods": self.times_p95.t0_ms / self.config.frame_period_ms,
            # segmented place CNN: the longest segment of each place job (eq. 3), None when it ran whole
            "T0s_ms": self.times_median.t0_segment_ms,
            "T0s_p95_ms": self.times_p95.t0_segment_ms,
            "place_segments": self.stages.get("place_segments", 1),
            "T0_hold_p95_frame_periods": self.times_p95.t0_wait_ms / self.config.frame_period_ms,
            "max_in_flight": self.config.max_in_flight,
            "N": self.n,
            "N_from_medians": self.n_from_medians.n,
            "N_binding": [eq.value for eq in self.n_from_medians.binding],
            "margin": self.config.margin,
            "statistic": self.config.statistic,
            "late_frames": len(self.late_frames),
            "late_frame_indices": list(self.late_frames[:50]),
            "frames": self.frames,
            "codes": self.codes,
            "vo_latency_median_ms": float(np.median(latency)) if latency.size else None,
            "vo_latency_p95_ms": float(np.percentile(latency, 95)) if latency.size else None,
            "cpu_use": self.cpu_use,
            "schedule_changes": self.changes,
            "budget_smaller_N": None if self.budget_smaller_n is None else self.budget_smaller_n.to_dict(),
            "calibration_ms": None if self.calibration is None else self.calibration.to_dict(),
            "paper": {
                "T0_ms": PAPER_TIMES.t0_ms, "T1_ms": PAPER_TIMES.t1_ms, "T2_ms": PAPER_TIMES.t2_ms,
                "T3_ms": PAPER_TIMES.t3_ms, "Tf_ms": PAPER_FRAME_PERIOD_MS, "N": PAPER_N,
            },
            "encoder": self.config.encoder,
            "fps": self.config.fps,
            "stages": self.stages,
            "sequence": str(self.sequence),
            "sequence_loops": self.loops,
            "wall_s": self.wall_s,
            "timeline_png": str(self.timeline_png),
            "load_average_before": list(self.load_before),
            "load_average_after": list(self.load_after),
            "cpus": os.cpu_count(),
            "torch_threads": self.config.threads,
            **self.extra,
        }


def render_bench_sequence(out_dir: str | Path, frames: int = 200, seed: int = 0) -> Path:
    """A simulated one-robot street-grid drive at 608x160 in KITTI layout under ``out_dir``.

    Reused when a previous call rendered the same ``frames`` and ``seed`` there. Returns the
    sequence folder.
    """
    from dslam.sim import build_world, grid_routes, kitti_camera, render_sequence

    folder = Path(out_dir)
    key = {"bench": "pipeline", "frames": int(frames), "seed": int(seed), "size": list(_SIZE)}
    info = folder / "sim.json"
    if info.is_file() and (folder / "times.txt").is_file():
        try:
            if json.loads(info.read_text()).get("bench_key") == key:
                return folder
        except json.JSONDecodeError:
            pass
    routes = grid_routes(1, frames, overlap=0.0, seed=seed)
    world = build_world(routes, seed=seed)
    return render_sequence(world, routes[0], folder, kitti_camera(*_SIZE), threads=1, meta={"bench_key": key})


def _resolve_backend(backend: str) -> str:
    if backend != "auto":
        return backend
    try:
        from dslam.runtime import models
    except ImportError:
        return "torch"
    return "onnxruntime" if hasattr(models, "pipeline_runners") else "torch"


def run_pipeline_benchmark(config: PipelineBenchConfig) -> PipelineBenchmark:
    """Run the benchmark (module docstring); writes the timeline PNG (+ JSON) under ``out_dir``.

    Sets torch's intra-op thread count to ``config.threads`` for the run and restores it after.
    """
    import torch

    from dslam.runtime.pipeline import Pipeline, PipelineConfig
    from dslam.runtime.sources import SequenceSource
    from dslam.runtime.stages import NETWORK_SIZE, build_stages, vo_stages
    from dslam.runtime.schedule import SchedulerConfig
    from dslam.runtime.timeline import save_timeline
    from dslam.vo.robot import keyframe_config_for

    out_dir = Path(config.out_dir)
    load_before = os.getloadavg()
    sequence = config.sequence
    if sequence is None:
        sequence = render_bench_sequence(out_dir / "sequence", config.render_frames, config.seed)
    source = SequenceSource.open(sequence, frames=config.frames)

    backend = _resolve_backend(config.backend)
    precision = config.precision if backend == "onnxruntime" else "fp32"
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        stages = build_stages(
            encoder=ENCODERS[config.encoder], pose_model=config.pose_model, place_model=config.place_model,
            backend=backend, precision=precision, seed=config.seed,
            place_segments=None if config.segments == "none" else config.segments,
            place_threads=config.place_threads,
        )
        width, height = stages.description.get("size", NETWORK_SIZE)
        camera = source.sequence.native_camera.scaled(width, height)
        stages = vo_stages(stages, camera, config.vo, config.refine_above_deg,
                           keyframe_config=keyframe_config_for(sequence, config.camera_height))
        schedule = SchedulerConfig(frame_period_ms=config.frame_period_ms, margin=config.margin, statistic=config.statistic)
        pipeline_config = PipelineConfig(
            schedule=schedule, realtime=True, max_in_flight=config.max_in_flight, buffer_outputs=False
        )
        pipeline = Pipeline(source, stages, pipeline_config)
        report = pipeline.run()
    finally:
        torch.set_num_threads(previous_threads)
    load_after = os.getloadavg()

    stats = report.stage_stats()
    missing = [stage.value for stage, value in stats.items() if value is None]
    if missing:
        raise ValueError(f"the run measured no {', '.join(missing)} job ({report.frames} frames): play more frames")
    segment = report.segment_stats()  # None: the place CNN ran whole
    medians = StageTimes(*(stats[stage].median_ms for stage in Stage),
                         t0_segment_ms=None if segment is None else segment.median_ms)
    p95 = StageTimes(*(stats[stage].p95_ms for stage in Stage),
                     t0_segment_ms=None if segment is None else segment.p95_ms)
    from_medians = solve_n(medians, config.frame_period_ms, config.margin)
    budget = None
    if report.final_n > 1:
        budget = budget_for_n(report.final_n - 1, p95.t1_ms, p95.t2_ms, config.frame_period_ms, config.margin,
                              segmented=segment is not None)
    tag = f"{config.encoder}_{config.fps:g}fps"
    png = save_timeline(
        out_dir / f"timeline_{tag}.png", report, periods=config.timeline_periods,
        title=f"pipeline, {config.encoder} encoder, {backend} {precision}, {config.fps:g} fps (N = {report.final_n} at the end)",
    )
    return PipelineBenchmark(
        config=config,
        times_median=medians,
        times_p95=p95,
        n=report.final_n,
        n_from_medians=from_medians,
        late_frames=report.late_frames,
        frames=report.frames,
        codes=len(report.code_frames),
        cpu_use=report.cpu_use,
        vo_latency_ms=report.vo_latency_ms,
        changes=[change.to_dict() for change in report.changes],
        budget_smaller_n=budget,
        calibration=report.calibration,
        stages=dict(report.stages, backend=backend),
        sequence=Path(sequence),
        loops=source.loops,
        wall_s=report.wall_s,
        timeline_png=png,
        load_before=tuple(load_before),
        load_after=tuple(load_after),
    )


def format_table(result: PipelineBenchmark) -> str:
    """Table I side by side with the paper's, then N, late frames, latency and CPU use."""
    data = result.to_dict()
    paper = data["paper"]
    stages = data["stages"]
    lines = [
        f"pipeline benchmark: {data['encoder']} encoder, {stages.get('backend')} {stages.get('precision')}, "
        f"{data['fps']:g} fps, {data['frames']} frames ({data['codes']} codes), {data['wall_s']:.1f} s; "
        f"load average {data['load_average_before'][0]:.2f} before, {data['load_average_after'][0]:.2f} after",
    ]
    if stages.get("random_weights"):
        lines.append(f"RANDOM weights for {', '.join(stages['random_weights'])}: the timings hold, poses and codes do not")
    lines += [
        "",
        f"{'Table I':<34} {'median ms':>10} {'p95 ms':>10} {'paper ms':>10}",
    ]
    for stage in Stage:
        key = f"{stage.value}_ms"
        lines.append(
            f"{stage.value + ' ' + stage.description:<34} {data[key]:>10.1f} {data[stage.value + '_p95_ms']:>10.1f} {paper[key]:>10.0f}"
        )
        if stage is Stage.T0 and data["T0s_ms"] is not None:
            lines.append(f"{'T0s longest of ' + str(data['place_segments']) + ' segments':<34} "
                         f"{data['T0s_ms']:>10.1f} {data['T0s_p95_ms']:>10.1f} {'':>10}")
    lines.append(f"{'Tf camera period':<34} {data['Tf_ms']:>10.1f} {'':>10} {paper['Tf_ms']:>10.0f}")
    lines.append(
        f"{'N (NetVLAD every N frames)':<34} {data['N']:>10d} {'':>10} {paper['N']:>10d}"
        f"   (scheduler on {data['statistic']}, margin {data['margin']:.0%}; medians alone give N = {data['N_from_medians']},"
        f" bound by {', '.join(data['N_binding']) or '-'})"
    )
    lines += [
        "",
        f"late frames: {data['late_frames']} of {data['frames']}"
        + (f" (first: {data['late_frame_indices'][:10]})" if data["late_frames"] else ""),
        f"VO latency (frame in -> pose out): median {data['vo_latency_median_ms']:.1f} ms, p95 {data['vo_latency_p95_ms']:.1f} ms",
        "CPU use per thread (share of one core): "
        + ", ".join(f"{name} {share:.0%}" for name, share in data["cpu_use"].items()),
    ]
    if data["T0_hold_p95_frame_periods"] > data["max_in_flight"] - 1:
        what = "one segment of the place CNN" if data["T0s_ms"] is not None else "the place CNN"
        lines.append(
            f"{what} holds the accelerator for {data['T0_hold_p95_frame_periods']:.1f} frame periods (p95), longer than "
            f"the {data['max_in_flight']}-frame camera buffer lasts: frames arriving meanwhile are late whatever N is"
        )
    if data["budget_smaller_N"] is not None:
        budget = data["budget_smaller_N"]
        each = ("" if budget.get("t0_segment_max_ms") is None
                else f", each segment < {budget['t0_segment_max_ms']:.1f} ms")
        lines.append(
            f"N = {budget['n']} would need T0 < {budget['t0_max_ms']:.1f} ms{each} and T3 < {budget['t3_max_ms']:.1f} ms "
            f"(with the measured p95 T1, T2 and the {data['margin']:.0%} margin)"
        )
    if data["schedule_changes"]:
        changes = "; ".join(f"t={c['time_s']:.2f} s {c['old_N']}->{c['new_N']}" for c in data["schedule_changes"])
        lines.append(f"changes of N: {changes}")
    lines.append(f"timeline: {data['timeline_png']}")
    return "\n".join(lines)
