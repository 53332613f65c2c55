"""Place-recognition metrics for loop closure: PR curve, AUC, recall at 100 % precision, F1, recall@1.

Protocol (the standard single-sequence loop-closure evaluation)
---------------------------------------------------------------
* Descriptors are given for a subset of the frames of one sequence: row ``k`` of the (M, D)
  descriptor array belongs to frame ``frame_indices[k]`` (unique, any order).
* **Ground truth** is a set of frame pairs ``(query, ref)`` with ``ref < query`` that show the same
  place: either all pairs whose camera centres lie within ``radius_m`` (3-D Euclidean distance,
  default 6 m; :func:`loop_ground_truth_from_positions`) or a published pair list such as Zhang et
  al.'s ``loop_pairs_NN.txt`` (:func:`read_loop_pairs`).
* **Eligible database** of a query frame ``q``: the described frames ``r`` with
  ``r < q - exclude_frames`` (default 50), i.e. earlier frames outside a window of recent ones, so
  that simply recognising the previous frame does not count as a loop.
* **Retrieval**: each query takes its single best-scoring eligible frame. The score is the inner
  product of the L2-normalised descriptors (``metric='cosine'``) or the negative Euclidean
  distance of the raw descriptors (``metric='l2'``). Ties go to the earliest frame. Queries
  without any eligible frame are not evaluated.
* A query is a **positive** when at least one of its eligible frames is a true match; its
  retrieval is **correct** when the retrieved frame is a true match.
* **Threshold sweep**: a query is accepted when its best score is >= the threshold; over all
  distinct best scores, TP = accepted and correct, FP = accepted and wrong (a wrong frame, or any
  frame for a query without a true loop), precision = TP / (TP + FP), recall = TP / positives.
* **AUC** is the area under that PR curve by step-wise (rectangle) integration, i.e. the
  non-interpolated average precision ``sum_k (R_k - R_{k-1}) P_k`` with ``R_0 = 0``, as in
  scikit-learn's ``average_precision_score``; it does not reward the optimistic line that
  trapezoidal integration draws between operating points.
* **Recall at 100 % precision**: the largest recall among thresholds with no false positive
  (0 when the best-scoring accepted query is already wrong). **Max F1** over the thresholds.
  **Recall@1**: the fraction of positive queries whose top-1 frame is correct (no threshold).

Example::

    truth = loop_ground_truth_from_positions(poses[:, :3, 3], radius_m=6.0)
    result = evaluate_place_recognition(descriptors, frame_indices, truth, exclude_frames=50)
    print(result.auc, result.recall_at_100_precision, result.max_f1, result.recall_at_1)
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "LoopGroundTruth",
    "PlaceResult",
    "evaluate_place_recognition",
    "loop_ground_truth_from_positions",
    "read_loop_pairs",
]

_QUERY_BLOCK = 1024  # queries scored per matrix product: bounds memory at 1024 x M floats


@dataclass(frozen=True, eq=False)
class LoopGroundTruth:
    """Same-place frame pairs: ``pairs`` (P, 2) int64 rows ``(query_frame, ref_frame)``, ref < query.

    Rows are unique and sorted. ``source`` says where they came from (for reports).
    """

    pairs: np.ndarray
    source: str

    @classmethod
    def from_pairs(cls, pairs: np.ndarray, source: str) -> "LoopGroundTruth":
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        if pairs.size and (pairs.min() < 0 or np.any(pairs[:, 1] >= pairs[:, 0])):
            raise ValueError(f"{source}: loop pairs must be (query, ref) with 0 <= ref < query")
        return cls(pairs=np.unique(pairs, axis=0), source=source)

    def _keys(self, query: np.ndarray, ref: np.ndarray) -> np.ndarray:
        return np.asarray(query, dtype=np.int64) * (1 << 32) + np.asarray(ref, dtype=np.int64)

    def contains(self, query_frames: np.ndarray, ref_frames: np.ndarray) -> np.ndarray:
        """(K,) bool: whether each ``(query_frames[k], ref_frames[k])`` is a true match."""
        keys = self._keys(self.pairs[:, 0], self.pairs[:, 1])  # sorted, since pairs are sorted
        probe = self._keys(query_frames, ref_frames)
        where = np.searchsorted(keys, probe)
        found = where < keys.size
        found[found] = keys[where[found]] == probe[found]
        return found

    def positive_queries(self, exclude_frames: int, frames: np.ndarray | None = None) -> np.ndarray:
        """Sorted query frames with a true match ``ref < query - exclude_frames``.

        With ``frames`` given, both ends of a pair must be among those frames (a described subset).
        """
        pairs = self.pairs[self.pairs[:, 0] - self.pairs[:, 1] > exclude_frames]
        if frames is not None:
            frames = np.asarray(frames, dtype=np.int64)
            pairs = pairs[np.isin(pairs[:, 0], frames) & np.isin(pairs[:, 1], frames)]
        return np.unique(pairs[:, 0])


def loop_ground_truth_from_positions(positions_xyz: np.ndarray, radius_m: float = 6.0) -> LoopGroundTruth:
    """All frame pairs whose (N, 3) camera centres lie within ``radius_m`` of each other (ref < query).

    Uses a k-d tree (``scipy.spatial.cKDTree.query_pairs``); distances are 3-D Euclidean.
    """
    from scipy.spatial import cKDTree

    positions = np.asarray(positions_xyz, dtype=float)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got shape {positions.shape}")
    if not np.all(np.isfinite(positions)):
        raise ValueError("positions contain NaN or inf")
    if radius_m <= 0:
        raise ValueError(f"radius must be positive, got {radius_m} m")
    pairs = cKDTree(positions).query_pairs(r=radius_m, output_type="ndarray")  # (P, 2), i < j
    return LoopGroundTruth.from_pairs(pairs[:, ::-1], source=f"positions within {radius_m:g} m")


def read_loop_pairs(path: str | Path) -> LoopGroundTruth:
    """Read a pair list: ``query ref`` a line (0-based frame indices), ``#`` comments.

    Raises ``ValueError`` naming the file and line of the first malformed entry.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"loop pair file not found: {path}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    pairs = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) != 2 or not all(f.isdigit() for f in fields):
            raise ValueError(f"{path}:{number}: expected two non-negative integers 'query ref', got {line.strip()!r}")
        query, ref = int(fields[0]), int(fields[1])
        if ref >= query:
            raise ValueError(f"{path}:{number}: the reference frame {ref} must precede the query {query}")
        pairs.append((query, ref))
    if not pairs:
        raise ValueError(f"{path}: no loop pairs in the file")
    return LoopGroundTruth.from_pairs(np.array(pairs), source=str(path))


@dataclass(frozen=True, eq=False)
class PlaceResult:
    """Place-recognition figures and the data behind them (see the module docstring).

    Per evaluated query (Q,): ``query_frames``, ``best_frames`` (retrieved), ``best_scores``,
    ``correct`` (retrieved frame is a true match), ``positive`` (some eligible frame is).
    PR curve (K,) over the distinct best scores, highest first: ``thresholds``, ``precision``,
    ``recall``.
    """

    auc: float
    recall_at_100_precision: float
    max_f1: float
    recall_at_1: float
    queries: int
    positives: int
    metric: str
    exclude_frames: int
    ground_truth: str
    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    query_frames: np.ndarray
    best_frames: np.ndarray
    best_scores: np.ndarray
    correct: np.ndarray
    positive: np.ndarray

    def to_dict(self, curve: bool = False) -> dict:
        """JSON-ready figures; with ``curve=True`` also the PR curve."""
        out = {
            "auc": self.auc,
            "auc_integration": "step-wise (average precision)",
            "recall_at_100_precision": self.recall_at_100_precision,
            "max_f1": self.max_f1,
            "recall_at_1": self.recall_at_1,
            "queries": self.queries,
            "positives": self.positives,
            "metric": self.metric,
            "exclude_frames": self.exclude_frames,
            "ground_truth": self.ground_truth,
        }
        if curve:
            out["pr_curve"] = {
                "thresholds": self.thresholds.tolist(),
                "precision": self.precision.tolist(),
                "recall": self.recall.tolist(),
            }
        return out


def _best_matches(
    descriptors: np.ndarray, eligible_count: np.ndarray, metric: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best row among rows ``[0, eligible_count[q])`` for each query row ``q`` (rows sorted by frame).

    Returns the (Q,) query rows that have an eligible row, their best rows and best scores.
    """
    if metric == "cosine":
        norms = np.linalg.norm(descriptors, axis=1, keepdims=True)
        if np.any(norms == 0):
            raise ValueError(f"descriptor row {int(np.flatnonzero(norms[:, 0] == 0)[0])} is all zeros: it has no direction")
        data = descriptors / norms
    else:
        data = descriptors
        sq_norms = np.einsum("ij,ij->i", data, data)
    evaluated = np.flatnonzero(eligible_count > 0)
    best = np.empty(evaluated.size, dtype=np.int64)
    score = np.empty(evaluated.size, dtype=np.float64)
    columns = np.arange(len(data))
    for start in range(0, evaluated.size, _QUERY_BLOCK):
        rows = evaluated[start : start + _QUERY_BLOCK]
        sim = data[rows] @ data.T  # (B, M)
        if metric == "l2":
            sim = -np.sqrt(np.maximum(sq_norms[rows, None] + sq_norms[None, :] - 2.0 * sim, 0.0))
        sim[columns[None, :] >= eligible_count[rows, None]] = -np.inf
        pick = np.argmax(sim, axis=1)  # first maximum: ties go to the earliest frame
        best[start : start + rows.size] = pick
        score[start : start + rows.size] = sim[np.arange(rows.size), pick]
    return evaluated, best, score


def _pr_curve(scores: np.ndarray, correct: np.ndarray, positives: int) -> tuple[np.ndarray, ...]:
    order = np.argsort(-scores, kind="stable")
    scores, correct = scores[order], correct[order]
    tp = np.cumsum(correct)
    fp = np.cumsum(~correct)
    # One operating point per distinct score: the last query of each run of equal scores.
    last_of_run = np.r_[np.flatnonzero(np.diff(scores) != 0), scores.size - 1]
    tp, fp = tp[last_of_run], fp[last_of_run]
    return scores[last_of_run], tp / (tp + fp), tp / positives


def evaluate_place_recognition(
    descriptors: np.ndarray,
    frame_indices: np.ndarray,
    ground_truth: LoopGroundTruth,
    exclude_frames: int = 50,
    metric: str = "cosine",
) -> PlaceResult:
    """Loop-closure PR figures of (M, D) ``descriptors`` for frames ``frame_indices`` (M,).

    ``ground_truth`` from :func:`loop_ground_truth_from_positions` or :func:`read_loop_pairs`;
    ``metric`` is ``'cosine'`` or ``'l2'``. Raises ``ValueError`` on NaN descriptors, shape or
    index mismatches, or when no evaluated query has a true match (the PR curve is undefined).
    """
    if metric not in ("cosine", "l2"):
        raise ValueError(f"unknown metric {metric!r} (expected 'cosine' or 'l2')")
    descriptors = np.asarray(descriptors)
    if descriptors.ndim != 2 or descriptors.shape[0] == 0 or descriptors.shape[1] == 0:
        raise ValueError(f"descriptors must be a non-empty (M, D) array, got shape {descriptors.shape}")
    if not np.issubdtype(descriptors.dtype, np.floating):
        raise ValueError(f"descriptors must be floating point, got {descriptors.dtype}")
    if not np.all(np.isfinite(descriptors)):
        bad = int(np.flatnonzero(~np.isfinite(descriptors).all(axis=1))[0])
        raise ValueError(f"descriptor row {bad} contains NaN or inf")
    frames = np.asarray(frame_indices)
    if frames.shape != (len(descriptors),):
        raise ValueError(f"{len(descriptors)} descriptors but frame indices of shape {frames.shape}")
    if not np.issubdtype(frames.dtype, np.integer):
        raise ValueError(f"frame indices must be integers, got {frames.dtype}")
    frames = frames.astype(np.int64)
    if frames.min() < 0:
        raise ValueError(f"frame indices must be non-negative, found {int(frames.min())}")
    if np.unique(frames).size != frames.size:
        raise ValueError("frame indices repeat: each frame may have one descriptor")
    if exclude_frames < 0:
        raise ValueError(f"exclude_frames must be >= 0, got {exclude_frames}")

    order = np.argsort(frames, kind="stable")
    frames = frames[order]
    data = descriptors[order].astype(np.float64 if descriptors.dtype == np.float64 else np.float32)
    # Rows [0, eligible_count[q]) hold the frames r < frames[q] - exclude_frames.
    eligible_count = np.searchsorted(frames, frames - exclude_frames, side="left")
    rows, best, scores = _best_matches(data, eligible_count, metric)
    query_frames, best_frames = frames[rows], frames[best]
    correct = ground_truth.contains(query_frames, best_frames)
    positive = np.isin(query_frames, ground_truth.positive_queries(exclude_frames, frames))
    positives = int(positive.sum())
    if positives == 0:
        raise ValueError(
            f"no evaluated query has a true match among its eligible frames ({rows.size} queries, "
            f"ground truth: {ground_truth.source}, exclusion {exclude_frames} frames): the PR curve is undefined"
        )

    thresholds, precision, recall = _pr_curve(scores, correct, positives)
    auc = float(np.sum(np.diff(np.r_[0.0, recall]) * precision))
    perfect = precision == 1.0
    total = precision + recall
    f1 = np.divide(2 * precision * recall, total, out=np.zeros_like(total), where=total > 0)
    return PlaceResult(
        auc=auc,
        recall_at_100_precision=float(recall[perfect].max()) if perfect.any() else 0.0,
        max_f1=float(f1.max()),
        recall_at_1=float((correct & positive).sum() / positives),
        queries=int(rows.size),
        positives=positives,
        metric=metric,
        exclude_frames=int(exclude_frames),
        ground_truth=ground_truth.source,
        thresholds=thresholds,
        precision=precision,
        recall=recall,
        query_frames=query_frames,
        best_frames=best_frames,
        best_scores=scores,
        correct=correct,
        positive=positive,
    )
