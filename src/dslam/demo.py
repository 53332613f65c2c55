"""The demo: the main job on the embedded simulator, end to end, in one call.

Stages (each returns what it wrote, and the scene is reused when it was rendered with the same
settings):

1. **Scene**: several robots' stereo sequences in KITTI layout, rendered by :mod:`dslam.sim`,
   by default on procedural street-grid routes whose paths overlap; with ``route`` a KITTI
   poses file whose route is split between the robots (as the paper splits KITTI 00).
2. **Odometry** per robot, from its own camera. Until the CNN odometry ships, this is the
   classical feature-based baseline (:mod:`dslam.vo.classical`, scale from stereo
   triangulation), stated as such in the report.
3. **Evaluation** per robot against the simulator's exact ground truth: ATE (SE(3)-aligned),
   RPE per frame, and the KITTI odometry metric when a robot drives at least 100 m.
4. **Figures and report**: the robots' trajectories in the common world frame (each estimate
   anchored at its robot's true start, since no merging happens yet), per-length errors, a
   rendered stereo pair with its depth, ``metrics.json`` and ``report.html``.
"""
from __future__ import annotations

import html
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["DemoConfig", "run_demo"]


@dataclass(frozen=True)
class DemoConfig:
    """Settings of one demo run.

    ``frames_per_robot`` of ``None`` takes the preset of ``quick`` (120 frames) or of the full
    demo (600 frames). ``route`` is a KITTI poses file to split among the robots instead of the
    procedural grid. ``threads`` is the renderer's thread count (``None``: all cores).
    """

    out_dir: Path
    quick: bool = False
    robots: int = 2
    frames_per_robot: int | None = None
    overlap: float = 0.3
    route: Path | None = None
    frames: tuple[int | None, int | None] | None = None
    size: tuple[int, int] = (608, 160)
    seed: int = 7
    threads: int | None = None
    progress: bool = True

    @property
    def n_frames(self) -> int:
        if self.frames_per_robot is not None:
            return self.frames_per_robot
        return 120 if self.quick else 600

    def scene_key(self) -> dict:
        """The settings that decide the rendered scene (a scene with the same key is reused)."""
        return {
            "robots": self.robots,
            "frames_per_robot": None if self.route else self.n_frames,
            "overlap": self.overlap,
            "route": str(self.route) if self.route else "grid",
            "frames": list(self.frames) if self.frames else None,
            "size": list(self.size),
            "seed": self.seed,
        }


@dataclass
class _Timer:
    stages_s: dict[str, float] = field(default_factory=dict)

    def record(self, name: str, start: float) -> None:
        self.stages_s[name] = round(time.perf_counter() - start, 3)


def render_scene(config: DemoConfig) -> list[Path]:
    """Render (or reuse) the robots' sequences under ``out_dir/scene``; returns the robot folders."""
    from dslam.sim import build_world, grid_routes, kitti_camera, kitti_route, render_robots, split_route

    scene = Path(config.out_dir) / "scene"
    key_file = scene / "demo_scene.json"
    if key_file.is_file() and json.loads(key_file.read_text()) == config.scene_key():
        robots = json.loads((scene / "robots.json").read_text())["robots"]
        folders = [scene / entry["folder"] for entry in robots]
        if all((folder / "poses.txt").is_file() for folder in folders):
            return folders
    if config.route is not None:
        route = kitti_route(config.route)
        world = build_world(route, seed=config.seed)
        if config.frames is not None:
            first, stop = config.frames
            route = route.frames(first or 0, len(route) if stop is None else min(stop, len(route)))
        routes = split_route(route, config.robots, overlap=0.0)
    else:
        routes = grid_routes(config.robots, config.n_frames, overlap=config.overlap, seed=config.seed)
        world = build_world(routes, seed=config.seed)
    camera = kitti_camera(*config.size)
    folders = render_robots(
        world, routes, scene, camera, depth=True, threads=config.threads, progress=config.progress,
        meta={"demo": config.scene_key()},
    )
    key_file.write_text(json.dumps(config.scene_key(), indent=2) + "\n")
    return folders


@dataclass(frozen=True, eq=False)
class RobotResult:
    """One robot's odometry and its errors; poses are in the robot's own frame (first = identity)."""

    robot: int
    folder: Path
    gt_poses: np.ndarray
    est_poses: np.ndarray
    world_from_origin: np.ndarray
    step_time_ms: np.ndarray
    metrics: dict


def run_odometry(folder: Path, robot: int, progress: bool = True) -> RobotResult:
    """Classical VO on one robot's sequence, evaluated against its ground truth."""
    from dslam.data.kitti import KittiSequence
    from dslam.eval.odometry import NoSegmentsError, kitti_odometry_error
    from dslam.eval.trajectory import ate, rpe
    from dslam.vo.classical import run_classical_vo

    sequence = KittiSequence.open(folder, load_right=True)
    if sequence.poses is None:
        raise ValueError(f"{folder}: the demo needs the ground-truth poses.txt the simulator writes")
    result = run_classical_vo(sequence, progress=progress)
    gt = sequence.poses
    path_m = float(np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))
    metrics: dict = {
        "method": "classical ORB VO, scale from stereo triangulation",
        "frames": len(sequence),
        "path_length_m": path_m,
        "ate_m": ate(gt, result.world_from_cam, "se3").rmse_m,
        "rpe": rpe(gt, result.world_from_cam, 1, "frames", "se3").to_dict(),
        "vo_ms_per_frame_median": float(np.median(result.step_time_ms[1:])),
        "vo_failures": result.n_failures,
    }
    try:
        kitti = kitti_odometry_error(gt, result.world_from_cam)
        metrics["kitti"] = kitti.to_dict()
    except NoSegmentsError as err:
        metrics["kitti"] = None
        metrics["kitti_note"] = str(err)
    world_from_origin = sequence.world_from_origin if sequence.world_from_origin is not None else np.eye(4)
    return RobotResult(robot, folder, gt, result.world_from_cam, world_from_origin, result.step_time_ms, metrics)


def _write_figures(out: Path, folders: list[Path], results: list[RobotResult]) -> dict[str, str]:
    from dslam.data.kitti import KittiSequence
    from dslam.eval.plots import save_per_length_figure, save_trajectory_figure, save_stereo_figure
    from dslam.eval.odometry import kitti_odometry_error

    figures = {}
    estimates = {f"robot {r.robot} VO": r.world_from_origin @ r.est_poses for r in results}
    ground_truth = {f"robot {r.robot} ground truth": r.world_from_origin @ r.gt_poses for r in results}
    figures["trajectories"] = save_trajectory_figure(
        out / "trajectories.png", estimates, ground_truth,
        title="Robots in the common world frame (each VO anchored at its true start)",
    ).name
    with_kitti = {f"robot {r.robot}": kitti_odometry_error(r.gt_poses, r.est_poses) for r in results if r.metrics["kitti"]}
    if with_kitti:
        figures["per_length"] = save_per_length_figure(out / "per_length_errors.png", with_kitti).name
    sequence = KittiSequence.open(folders[0], load_right=True, load_depth=True)
    frame = sequence.frame(len(sequence) // 2)
    figures["stereo"] = save_stereo_figure(out / "stereo_pair.png", frame.left, frame.right, frame.depth_m).name
    return figures


def _report_html(metrics: dict, figures: dict[str, str]) -> str:
    rows = []
    for robot in metrics["robots"]:
        kitti = robot["kitti"]
        t_err = f"{kitti['t_err_pct']:.2f}" if kitti else "n/a (< 100 m)"
        r_err = f"{kitti['r_err_deg_per_100m']:.2f}" if kitti else "n/a"
        rows.append(
            f"<tr><td>{robot['robot']}</td><td>{robot['frames']}</td><td>{robot['path_length_m']:.0f}</td>"
            f"<td>{robot['ate_m']:.2f}</td><td>{t_err}</td><td>{r_err}</td>"
            f"<td>{robot['vo_ms_per_frame_median']:.1f}</td><td>{robot['vo_failures']}</td></tr>"
        )
    images = "".join(
        f'<figure><img src="{html.escape(name)}" alt="{html.escape(key)}"><figcaption>{html.escape(key)}</figcaption></figure>'
        for key, name in figures.items()
    )
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>dslam demo</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}}
table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:4px 8px;text-align:right}}
img{{max-width:100%}}figure{{margin:1.5em 0}}code{{background:#eee;padding:1px 4px}}</style></head>
<body><h1>dslam demo</h1>
<p>Scene: {html.escape(metrics['scene']['route'])} route, {metrics['scene']['robots']} robots,
{metrics['scene']['size'][0]}x{metrics['scene']['size'][1]} images, seed {metrics['scene']['seed']}.
Odometry: {html.escape(metrics['odometry_method'])}. Total time {metrics['time_s']['total']:.0f} s.</p>
<table><tr><th>robot</th><th>frames</th><th>path [m]</th><th>ATE [m] (SE(3))</th><th>t_err [%]</th>
<th>r_err [deg/100 m]</th><th>VO [ms/frame]</th><th>VO fallbacks</th></tr>{''.join(rows)}</table>
{images}
<p>All numbers are in <code>metrics.json</code>; each figure has its data in a JSON file of the same name.</p>
</body></html>
"""


def run_demo(config: DemoConfig) -> dict:
    """Run the demo; writes ``metrics.json``, ``report.html`` and figures in ``out_dir``; returns the metrics."""
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timer = _Timer()
    start_total = time.perf_counter()

    start = time.perf_counter()
    folders = render_scene(config)
    timer.record("scene", start)

    start = time.perf_counter()
    results = [run_odometry(folder, k, progress=config.progress) for k, folder in enumerate(folders)]
    timer.record("odometry", start)

    from dslam.data.trajectory import write_kitti_poses
    from dslam.eval.plots import save_json

    for result in results:
        write_kitti_poses(out / f"robot_{result.robot}_vo.txt", result.est_poses)

    start = time.perf_counter()
    figures = _write_figures(out, folders, results)
    timer.record("figures", start)
    timer.stages_s["total"] = round(time.perf_counter() - start_total, 3)

    metrics = {
        "scene": config.scene_key(),
        "odometry_method": results[0].metrics["method"],
        "robots": [dict(robot=r.robot, folder=str(r.folder), **r.metrics) for r in results],
        "ate_single_m": [r.metrics["ate_m"] for r in results],
        "figures": figures,
        "time_s": timer.stages_s,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
    }
    save_json(out / "metrics.json", metrics)
    (out / "report.html").write_text(_report_html(metrics, figures))
    return metrics
