"""The depth net's metric calibration: a factor, and a correction curve over its predicted depth.

A self-supervised depth net is not equally right at every distance. The shipped one, measured
against the simulator's exact depth, is 4-8 % too far below 10 m and 3 % too near at 20-30 m,
7 % at 30-40 m, 10 % at 40-60 m and 16-24 % beyond 60 m (``docs/vo.md``, "Depth calibration"):
stereo disparity at 416x128 is a few pixels at 40 m, and the photometric loss cannot resolve
less. The keyframe VO's translation takes its scale from the depth of the pixels it tracks, so
its scale error is what the net gets wrong *at the distances of the scene's texture*: 2-4 %
short in the simulator's KITTI-route cities (façades 15-60 m away), unbiased on its street
grids (nearer walls), whatever the odometry itself does. One factor cannot be right in both.

:class:`DepthCalibration` maps a predicted depth ``z`` to ``scale * z * exp(c(log z))``, ``c``
piecewise linear over knots in ``log z`` (constant beyond the first and last knot), monotone by
construction (checked: a larger prediction never maps to a smaller depth).
:func:`fit_depth_calibration` fits ``c`` as the median of ``log(true / predicted)`` per knot
interval of predicted depth over pixels with a known depth. The curve lives in the depth net's
card (``depth_calibration``), with the data it was fitted on; :func:`calibration_of_card` reads it.

Written by hand (about 80 lines of numpy): a binned median and ``np.interp``; isotonic or spline
fitting from scipy would add nothing at 10-14 knots.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["DepthCalibration", "calibration_of_card", "calibration_pairs", "fit_depth_calibration"]

#: Knots of the fitted curve (metres of predicted depth), about log-spaced over the nets' range.
DEFAULT_KNOTS_M = (1.0, 3.0, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0, 40.0, 60.0, 80.0)


@dataclass(frozen=True)
class DepthCalibration:
    """``depth -> scale * depth * exp(interp(log depth, log_knots, log_correction))``.

    ``scale``: a plain factor (the card's ``depth_scale``); ``knots_m`` (K,) increasing predicted
    depths and ``log_correction`` (K,) the correction there (both empty: the factor alone).
    """

    scale: float = 1.0
    knots_m: tuple[float, ...] = ()
    log_correction: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not (isinstance(self.scale, (int, float)) and math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"DepthCalibration: scale must be a positive number, got {self.scale!r}")
        knots = np.asarray(self.knots_m, dtype=float)
        values = np.asarray(self.log_correction, dtype=float)
        if knots.shape != values.shape or knots.ndim != 1:
            raise ValueError(f"DepthCalibration: {len(self.knots_m)} knots but {len(self.log_correction)} corrections")
        if len(knots) == 1:
            raise ValueError("DepthCalibration: a curve needs at least two knots")
        if len(knots):
            if not (np.all(np.isfinite(knots)) and np.all(np.isfinite(values))):
                raise ValueError("DepthCalibration: knots and corrections must be finite")
            if knots[0] <= 0 or np.any(np.diff(knots) <= 0):
                raise ValueError(f"DepthCalibration: knots must be positive and increasing, got {list(knots)}")
            # z * exp(c(log z)) increasing <=> the slope of c in log z is > -1 on every interval
            slopes = np.diff(values) / np.diff(np.log(knots))
            if np.any(slopes <= -1.0):
                raise ValueError(f"DepthCalibration: the curve is not monotone (slopes in log depth {np.round(slopes, 3)}; "
                                 "each must be > -1)")

    @property
    def identity(self) -> bool:
        return self.scale == 1.0 and not self.knots_m

    def __call__(self, depth: np.ndarray) -> np.ndarray:
        """Calibrated metres of ``depth`` (any shape, float32 out; non-positive values stay as they are)."""
        depth = np.asarray(depth, dtype=np.float32)
        if self.identity:
            return depth
        out = depth * np.float32(self.scale)
        if self.knots_m:
            # the factor exp(c(log z)) from a table over log z (constant beyond the knots): one log and
            # two gathers a pixel, cheaper than np.interp over the knots (keyframes are on the hot path)
            low, step, factors = self._table
            index = np.log(np.maximum(depth, np.float32(1e-6)))
            index -= low
            index *= np.float32(1.0 / step)
            np.clip(index, 0, len(factors) - 2, out=index)
            lower = index.astype(np.int32)
            index -= lower  # the fraction between two samples
            factor = factors[lower]
            factor += index * (factors[lower + 1] - factor)
            out = np.where(depth > 0, out * factor, out)
        return out.astype(np.float32, copy=False)

    @functools.cached_property
    def _table(self) -> tuple[np.float32, float, np.ndarray]:
        """``(log of the first knot, step in log depth, factors)``: the curve sampled every 1e-4 in
        log depth between the first and last knot, interpolated linearly: within 1e-5 relative of the exact curve, float32
        rounding of the log depth included (measured on the shipped curve)."""
        log_knots = np.log(np.asarray(self.knots_m, dtype=float))
        step = 1e-4
        grid = np.arange(log_knots[0], log_knots[-1] + step, step)
        factors = np.exp(np.interp(grid, log_knots, self.log_correction)).astype(np.float32)
        return np.float32(log_knots[0]), step, factors

    def to_card(self) -> dict:
        return {"knots_m": list(self.knots_m), "log_correction": [round(float(v), 6) for v in self.log_correction]}


def fit_depth_calibration(predicted: np.ndarray, true: np.ndarray, knots_m=DEFAULT_KNOTS_M,
                          min_pixels: int = 2000) -> tuple[DepthCalibration, list[dict]]:
    """The curve that makes the median of ``true / calibrated(predicted)`` 1 near every knot.

    ``predicted``, ``true``: the same pixels' depths (any shape; pixels with a non-positive or
    non-finite value in either are left out). For knot k the correction is the median of
    ``log(true / predicted)`` over pixels whose predicted depth lies between the knots around it
    (halfway in log depth); knots with fewer than ``min_pixels`` pixels take their neighbour's
    value. The slopes are then clipped to keep the curve monotone. Returns the calibration and,
    per knot, the pixels used and the correction (for the card).
    """
    predicted = np.asarray(predicted, dtype=np.float64).ravel()
    true = np.asarray(true, dtype=np.float64).ravel()
    if predicted.shape != true.shape:
        raise ValueError(f"fit_depth_calibration: {predicted.size} predicted but {true.size} true depths")
    ok = np.isfinite(predicted) & np.isfinite(true) & (predicted > 0) & (true > 0)
    log_pred, log_ratio = np.log(predicted[ok]), np.log(true[ok] / predicted[ok])
    log_knots = np.log(np.asarray(knots_m, dtype=float))
    edges = np.r_[-np.inf, 0.5 * (log_knots[1:] + log_knots[:-1]), np.inf]
    values, table = [], []
    for k in range(len(log_knots)):
        inside = (log_pred >= edges[k]) & (log_pred < edges[k + 1])
        count = int(inside.sum())
        values.append(float(np.median(log_ratio[inside])) if count >= min_pixels else math.nan)
        table.append({"knot_m": float(knots_m[k]), "pixels": count})
    values = np.asarray(values)
    if np.all(np.isnan(values)):
        raise ValueError(f"fit_depth_calibration: no knot has {min_pixels} pixels ({int(ok.sum())} valid pixels in all)")
    known = np.flatnonzero(~np.isnan(values))
    values = np.interp(np.arange(len(values)), known, values[known])  # empty knots: the nearest known value
    for k in range(1, len(values)):  # monotone: slope in log depth > -1 (kept at -0.9 at most)
        floor = values[k - 1] - 0.9 * (log_knots[k] - log_knots[k - 1])
        values[k] = max(values[k], floor)
    for row, value in zip(table, values):
        row["log_correction"] = round(float(value), 6)
    return DepthCalibration(1.0, tuple(float(k) for k in knots_m), tuple(float(v) for v in values)), table


def calibration_of_card(card: dict, where: str | Path = "card") -> DepthCalibration:
    """The calibration a depth net's card states: ``depth_scale`` (default 1) and
    ``depth_calibration`` (``knots_m``, ``log_correction``; absent: none)."""
    scale = card.get("depth_scale", 1.0)
    if not (isinstance(scale, (int, float)) and not isinstance(scale, bool) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"{where}: depth_scale must be a positive number, got {scale!r}")
    curve = card.get("depth_calibration")
    if curve is None:
        return DepthCalibration(float(scale))
    if not isinstance(curve, dict) or "knots_m" not in curve or "log_correction" not in curve:
        raise ValueError(f"{where}: depth_calibration must hold knots_m and log_correction")
    try:
        return DepthCalibration(float(scale), tuple(float(v) for v in curve["knots_m"]),
                                tuple(float(v) for v in curve["log_correction"]))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: depth_calibration: {err}") from None


def calibration_pairs(sequences, depth_of, step: int = 3, max_depth_m: float = 250.0, min_gradient: float | None = None):
    """Predicted and true depths of every ``step``-th frame of ``sequences`` (KITTI-layout folders
    with ``depth/``, e.g. rendered with ``dslam sim --depth``): ``depth_of(image)`` is the net's
    uncalibrated depth (at its own size; the true depth is resized to it, nearest). Pixels whose
    true depth is not in (0, ``max_depth_m``] are left out (the default keeps everything but the
    sky: a cap near the net's own range would bias the far knots low, since what the net puts at
    80 m is partly farther). ``min_gradient``: keep only pixels whose grey gradient (at the net's
    size, as :func:`dslam.vo.direct.reference` measures it) is at least this: the pixels the direct
    alignment tracks, where the net's depth is least certain (edges). Returns two float32 arrays."""
    import cv2

    from dslam.data.kitti import KittiSequence

    predicted, true = [], []
    for folder in sequences:
        sequence = KittiSequence.open(folder, load_right=False, load_depth=True)
        if sequence.depth_files is None:
            raise FileNotFoundError(f"{folder}: no depth/ folder (render it with dslam sim --depth)")
        for index in range(0, len(sequence), step):
            frame = sequence.frame(index)
            guess = np.asarray(depth_of(frame.left), dtype=np.float32)
            truth = cv2.resize(frame.depth_m, (guess.shape[1], guess.shape[0]), interpolation=cv2.INTER_NEAREST)
            keep = (truth > 0) & (truth <= max_depth_m) & np.isfinite(guess) & (guess > 0)
            if min_gradient is not None:
                from dslam.vo.direct import _gradients, grey

                small = cv2.resize(frame.left, (guess.shape[1], guess.shape[0]), interpolation=cv2.INTER_AREA)
                gx, gy = _gradients(grey(small))
                keep &= np.hypot(gx, gy) >= min_gradient
            predicted.append(guess[keep])
            true.append(truth[keep].astype(np.float32))
    return np.concatenate(predicted), np.concatenate(true)
