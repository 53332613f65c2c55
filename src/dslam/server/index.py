"""Descriptor index over all robots' place codes (faiss), with same-robot exclusion.

Metric: **cosine distance** ``1 - cos(q, c)`` in ``[0, 2]``, computed as ``1 - <q, c>`` by a
faiss ``IndexFlatIP`` over L2-normalised codes. Why inner product on unit vectors rather than
``IndexFlatL2``: NetVLAD codes are compared by the angle between them (the VLAD vector is
L2-normalised, and after PCA whitening only the direction is meaningful: the norm of a whitened
code depends on how many components were kept), ``dslam eval place --metric cosine`` scores
them the same way, and the distance then has a fixed range so one threshold fits any code
dimension. On unit vectors the two rankings are identical (``|q - c|^2 = 2 - 2 <q, c>``); the
flat index is exact, so nothing is approximated. At 8 x 5,000 codes a brute-force scan costs
1-2 ms on one core (``docs/server.md``); an IVF or HNSW index would only pay off well beyond
10^5 codes.

Exclusion: a query from robot ``r`` at frame ``f`` never returns robot ``r``'s codes with
``|frame - f| < exclusion_frames`` (the frames just driven, which always look alike); other
robots' codes and robot ``r``'s older codes are returned.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Hashable

import numpy as np

__all__ = ["Neighbour", "PlaceIndex", "RobotId"]

#: A robot's name as the server knows it (a string such as ``"R0"``, or an integer id).
RobotId = Hashable


@dataclass(frozen=True)
class Neighbour:
    """One code returned by :meth:`PlaceIndex.query`: its robot, frame and cosine distance to the query."""

    robot: RobotId
    frame: int
    distance: float


class PlaceIndex:
    """Codes of all robots in one exact inner-product index (see the module docstring).

    Example::

        index = PlaceIndex(dim=128)
        index.add("R0", 0, code0)
        neighbours = index.query(code, k=5, robot="R1", frame=120, exclusion_frames=50)
    """

    def __init__(self, dim: int) -> None:
        import faiss

        if dim < 1:
            raise ValueError(f"PlaceIndex: dim must be >= 1, got {dim}")
        self.dim = int(dim)
        self._index = faiss.IndexFlatIP(self.dim)
        self._robots: list[RobotId] = []
        self._robot_codes: dict[RobotId, int] = {}
        self._frames = np.zeros(0, dtype=np.int64)
        self._keys: set[tuple[RobotId, int]] = set()

    def __len__(self) -> int:
        return int(self._index.ntotal)

    def _normalised(self, code: np.ndarray, what: str) -> np.ndarray:
        code = np.asarray(code, dtype=np.float32).reshape(-1)
        if code.shape != (self.dim,):
            raise ValueError(f"{what}: code must have {self.dim} values, got {code.size}")
        norm = float(np.linalg.norm(code))
        if not np.isfinite(norm) or norm == 0.0:
            raise ValueError(f"{what}: code must be finite and non-zero")
        return (code / norm)[None, :]

    def add(self, robot: RobotId, frame: int, code: np.ndarray) -> None:
        """Add the code of ``robot``'s ``frame`` (normalised here). Each (robot, frame) may be added once."""
        key = (robot, int(frame))
        if key in self._keys:
            raise ValueError(f"PlaceIndex.add: robot {robot!r} frame {frame} is already in the index")
        self._index.add(self._normalised(code, f"PlaceIndex.add (robot {robot!r}, frame {frame})"))
        self._keys.add(key)
        self._robots.append(robot)
        self._robot_codes[robot] = self._robot_codes.get(robot, 0) + 1
        if len(self._frames) < len(self._robots):
            grown = np.zeros(max(16, 2 * len(self._frames)), dtype=np.int64)
            grown[: len(self._frames)] = self._frames
            self._frames = grown
        self._frames[len(self._robots) - 1] = int(frame)

    def codes_of(self, robot: RobotId) -> int:
        """How many codes of ``robot`` are in the index."""
        return self._robot_codes.get(robot, 0)

    def query(
        self,
        code: np.ndarray,
        k: int,
        robot: RobotId | None = None,
        frame: int | None = None,
        exclusion_frames: int = 0,
        max_distance: float | None = None,
    ) -> list[Neighbour]:
        """The ``k`` nearest codes (nearest first) by cosine distance, with exclusion.

        When ``robot`` and ``frame`` are given, codes of that robot whose frame is within
        ``exclusion_frames`` of ``frame`` (``|f' - frame| < exclusion_frames``) are skipped
        (the query's own code, if already added, is skipped whenever ``exclusion_frames >= 1``).
        ``max_distance`` drops neighbours farther than that. Returns fewer than ``k`` when the
        index holds fewer eligible codes.
        """
        if k < 1:
            raise ValueError(f"PlaceIndex.query: k must be >= 1, got {k}")
        if len(self) == 0:
            return []
        query = self._normalised(code, "PlaceIndex.query")
        excluded = 0
        if robot is not None and frame is not None and exclusion_frames > 0:
            # At most this many of the robot's codes can fall in the window: fetch that many more.
            excluded = min(self._robot_codes.get(robot, 0), 2 * int(exclusion_frames) - 1)
        fetch = min(len(self), k + excluded)
        similarity, rows = self._index.search(query, fetch)
        out: list[Neighbour] = []
        for sim, row in zip(similarity[0], rows[0]):
            if row < 0:
                break
            distance = float(1.0 - sim)
            if max_distance is not None and distance > max_distance:
                break  # results are sorted nearest first
            neighbour_robot = self._robots[row]
            neighbour_frame = int(self._frames[row])
            if excluded and neighbour_robot == robot and abs(neighbour_frame - int(frame)) < exclusion_frames:
                continue
            out.append(Neighbour(neighbour_robot, neighbour_frame, max(distance, 0.0)))
            if len(out) == k:
                break
        return out
