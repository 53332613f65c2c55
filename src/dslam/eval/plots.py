"""Evaluation figures: drawing functions that take an ``ax``, and wrappers that save figures.

Drawing functions (``plot_*``) only draw on the given matplotlib axes, so figures compose and
can be tested. The ``save_*`` wrappers build a :class:`matplotlib.figure.Figure` (no pyplot, no
global backend state; PNG goes through the Agg canvas), save it, and write a JSON file with the
numbers behind it beside the image (same name, ``.json``), so every figure can be checked.

Trajectories are drawn top-down in KITTI's ground plane: camera x (right) horizontally and
z (forward) vertically, equal axes, a marker at each start.
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from dslam.eval.odometry import KittiOdometryResult
from dslam.eval.place import PlaceResult

__all__ = [
    "new_figure",
    "plot_per_length_errors",
    "plot_pr_curves",
    "plot_stereo_depth",
    "plot_trajectories_top_down",
    "save_figure",
    "save_json",
    "save_per_length_figure",
    "save_pr_figure",
    "save_stereo_figure",
    "save_trajectory_figure",
]


def _jsonable(value):
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def save_json(path: str | Path, data: Mapping) -> Path:
    """Write ``data`` as indented JSON (numpy values converted, NaN/inf as null); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(data), indent=2, allow_nan=False) + "\n")
    return path


def _positions(poses_or_positions: np.ndarray) -> np.ndarray:
    array = np.asarray(poses_or_positions, dtype=float)
    if array.ndim == 3 and array.shape[1:] in ((4, 4), (3, 4)):
        return array[:, :3, 3]
    if array.ndim == 2 and array.shape[1] == 3:
        return array
    raise ValueError(f"expected (N, 4, 4) poses or (N, 3) positions, got shape {array.shape}")


def _ground_truth_items(
    ground_truth: np.ndarray | Mapping[str, np.ndarray] | None, label: str
) -> list[tuple[str, np.ndarray]]:
    if ground_truth is None:
        return []
    if isinstance(ground_truth, Mapping):
        return list(ground_truth.items())
    return [(label, ground_truth)]


def plot_trajectories_top_down(
    ax,
    trajectories: Mapping[str, np.ndarray],
    ground_truth: np.ndarray | Mapping[str, np.ndarray] | None = None,
    ground_truth_label: str = "ground truth",
) -> None:
    """Draw trajectories in the x-z plane (KITTI top-down view) with a start marker each.

    ``trajectories`` maps a label (e.g. a robot's name) to (N, 4, 4) ``world_from_cam`` poses or
    (N, 3) positions; ``ground_truth`` (one trajectory, or a mapping label -> trajectory for
    several robots) is drawn dashed in black.
    """
    for label, truth in _ground_truth_items(ground_truth, ground_truth_label):
        xyz = _positions(truth)
        ax.plot(xyz[:, 0], xyz[:, 2], "--", color="black", linewidth=1.0, label=label)
        ax.plot(xyz[0, 0], xyz[0, 2], "ks", markersize=6)
    for label, poses in trajectories.items():
        xyz = _positions(poses)
        (line,) = ax.plot(xyz[:, 0], xyz[:, 2], linewidth=1.2, label=label)
        ax.plot(xyz[0, 0], xyz[0, 2], "o", color=line.get_color(), markersize=6)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="best", fontsize="small")


def plot_per_length_errors(ax_t, ax_r, results: Mapping[str, KittiOdometryResult]) -> None:
    """Draw per-segment-length mean errors: t_err [%] on ``ax_t``, r_err [deg/100 m] on ``ax_r``."""
    for label, result in results.items():
        lengths = [row.length_m for row in result.per_length]
        ax_t.plot(lengths, [row.t_err_pct for row in result.per_length], "o-", label=label)
        ax_r.plot(lengths, [row.r_err_deg_per_100m for row in result.per_length], "o-", label=label)
    ax_t.set_ylabel("translation error [%]")
    ax_r.set_ylabel("rotation error [deg/100 m]")
    for ax in (ax_t, ax_r):
        ax.set_xlabel("segment length [m]")
        ax.grid(True, linewidth=0.3)
        ax.legend(loc="best", fontsize="small")


def plot_pr_curves(ax, results: Mapping[str, PlaceResult]) -> None:
    """Draw precision-recall curves, one per result, with the AUC in the legend."""
    for label, result in results.items():
        # Step-wise like the AUC: precision P_k holds over the recall interval (R_{k-1}, R_k].
        recall = np.r_[0.0, result.recall]
        precision = np.r_[result.precision[0], result.precision]
        ax.step(recall, precision, where="pre", label=f"{label} (AUC {result.auc:.3f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0.0, 1.0)
    ax.set_ylim(0.0, 1.02)
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="lower left", fontsize="small")


def new_figure(width_in: float, height_in: float):
    """A matplotlib figure (no pyplot state) of the given size in inches, constrained layout."""
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), layout="constrained")


def save_figure(fig, path: str | Path, data: Mapping) -> Path:
    """Save ``fig`` as ``path`` (PNG, 120 dpi) with ``data`` as JSON beside it; returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    save_json(path.with_suffix(".json"), data)
    return path


def save_trajectory_figure(
    path: str | Path,
    trajectories: Mapping[str, np.ndarray],
    ground_truth: np.ndarray | Mapping[str, np.ndarray] | None = None,
    title: str | None = None,
) -> Path:
    """Save a top-down trajectory figure at ``path`` and its positions (x, z) as JSON beside it."""
    fig = new_figure(7, 6)
    ax = fig.add_subplot()
    plot_trajectories_top_down(ax, trajectories, ground_truth)
    if title:
        ax.set_title(title)
    data = {
        "plane": "x-z (KITTI top-down)",
        "trajectories": {label: _positions(p)[:, [0, 2]] for label, p in trajectories.items()},
    }
    if ground_truth is not None:
        data["ground_truth"] = {
            label: _positions(truth)[:, [0, 2]] for label, truth in _ground_truth_items(ground_truth, "ground truth")
        }
    return save_figure(fig, path, data)


def save_per_length_figure(path: str | Path, results: Mapping[str, KittiOdometryResult], title: str | None = None) -> Path:
    """Save the per-length KITTI errors figure at ``path`` and its table as JSON beside it."""
    fig = new_figure(10, 4)
    ax_t, ax_r = fig.subplots(1, 2)
    plot_per_length_errors(ax_t, ax_r, results)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path, {label: r.to_dict() for label, r in results.items()})


def save_pr_figure(path: str | Path, results: Mapping[str, PlaceResult], title: str | None = None) -> Path:
    """Save the PR curves at ``path`` and their figures and curves as JSON beside it."""
    fig = new_figure(6, 5)
    ax = fig.add_subplot()
    plot_pr_curves(ax, results)
    if title:
        ax.set_title(title)
    return save_figure(fig, path, {label: r.to_dict(curve=True) for label, r in results.items()})


def plot_stereo_depth(axes, left: np.ndarray, right: np.ndarray, depth_m: np.ndarray | None, max_depth_m: float = 80.0) -> None:
    """Draw a stereo pair and its depth on three axes: left, right, depth (inverse-depth colours, 0 = none)."""
    axes[0].imshow(left)
    axes[0].set_title("left (image_2)", fontsize="small")
    axes[1].imshow(right)
    axes[1].set_title("right (image_3)", fontsize="small")
    if depth_m is not None:
        depth = np.asarray(depth_m, dtype=float)
        inverse = np.where(depth > 0, 1.0 / np.clip(depth, 1e-3, None), 0.0)
        shown = axes[2].imshow(inverse, cmap="magma", vmin=0.0, vmax=1.0 / 3.0)
        colorbar = axes[2].figure.colorbar(shown, ax=axes[2], fraction=0.025, pad=0.01)
        ticks = np.array([3.0, 5.0, 10.0, 20.0, max_depth_m])
        colorbar.set_ticks(1.0 / ticks, labels=[f"{t:g} m" for t in ticks])
        axes[2].set_title("ground-truth depth (black: sky)", fontsize="small")
    for ax in axes:
        ax.set_axis_off()


def save_stereo_figure(path: str | Path, left: np.ndarray, right: np.ndarray, depth_m: np.ndarray | None) -> Path:
    """Save a stereo pair with its depth (stacked vertically) at ``path``, its depth statistics as JSON."""
    height, width = np.asarray(left).shape[:2]
    fig = new_figure(9, 3 * 9 * height / width + 0.6)
    axes = fig.subplots(3, 1)
    plot_stereo_depth(axes, left, right, depth_m)
    valid = np.asarray(depth_m)[np.asarray(depth_m) > 0] if depth_m is not None else np.zeros(0)
    data = {
        "size": [int(width), int(height)],
        "depth_valid_fraction": float(valid.size / (width * height)) if depth_m is not None else None,
        "depth_median_m": float(np.median(valid)) if valid.size else None,
    }
    return save_figure(fig, path, data)
