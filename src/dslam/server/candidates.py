"""Loop candidates from place codes: a distance threshold plus a sequence-consistency check.

Every incoming code (robot ``a``, frame ``i``) is matched against the index
(:class:`~dslam.server.index.PlaceIndex`): its ``neighbours`` nearest codes within
``max_distance`` (cosine distance) become *matches* ``(a, i) ~ (b, j)``; codes of robot ``a``
itself count only outside the exclusion window (``|i - j| >= exclusion_frames``), and only when
``intra_robot`` is on. All matches are kept (a few integers each), in both orientations.

A match becomes a **loop candidate** only when the places around it match too: two robots that
really drove through the same street see a *sequence* of similar places. For the new match
``(i, j)`` the check looks at robot ``a``'s other codes ``i'`` with ``|i' - i| <= support_radius_frames``
(before *and* after ``i``: the ones after arrive later, so a candidate can be confirmed by codes
that come after it) and counts those that match some code ``j'`` of robot ``b`` with a
consistent frame offset, for one travel direction ``s`` (``+1``: same direction, ``-1``:
opposite) for all of them; the same count is made from robot ``b``'s side (its codes ``j'``
around ``j``) and the larger kept, so that a match at the end of a trajectory, where one side
has no codes after it, can still be confirmed. Within the support radius of a robot's *first*
code its window has no codes before the match, so that side needs only half of ``min_support``
(rounded up): a robot that starts in a place already mapped joins at once::

    di = i' - i,   dj = s * (j' - j)
    consistent  <=>  dj has the sign of di (or |dj| <= tol)  and
                     |di| / r - tol  <=  |dj|  <=  |di| * r + tol

with ``r = max_speed_ratio`` (the two passes may differ in speed by that factor) and
``tol = offset_tolerance_frames``. The candidate needs ``min_support`` such codes ``i'``: a single
coincidental match of two unrelated places (or a match whose neighbours point elsewhere) is
rejected. One candidate is emitted per place: a new one is suppressed when the same pair of
robots already has a candidate within ``min_separation_frames`` of both its frames.
"""
from __future__ import annotations

import bisect
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from dslam.server.index import PlaceIndex, RobotId

__all__ = ["CandidateConfig", "CandidateDetector", "CandidateStats", "LoopCandidate"]


@dataclass(frozen=True)
class CandidateConfig:
    """Thresholds of :class:`CandidateDetector` (see the module docstring for the check).

    ``max_distance``: cosine distance under which two codes match. 0.3 (cosine similarity
    >= 0.7) is a starting point; tune it on real codes with ``dslam eval place`` (take the
    threshold near 100 % precision: the consistency check and the verification remove the rest).
    ``neighbours``: nearest codes examined per query. ``exclusion_frames``: same-robot frames
    closer than this never match (100 frames = 10 s at KITTI's 10 Hz). ``intra_robot``: also
    look for a robot's loops with itself. ``support_radius_frames``, ``min_support``,
    ``max_speed_ratio``, ``offset_tolerance_frames``: the consistency check (with a code every
    5 frames, a radius of 25 frames sees 5 codes on each side). ``min_separation_frames``: one
    candidate per place and robot pair.
    """

    max_distance: float = 0.3
    neighbours: int = 5
    exclusion_frames: int = 100
    intra_robot: bool = True
    support_radius_frames: int = 25
    min_support: int = 2
    max_speed_ratio: float = 2.0
    offset_tolerance_frames: int = 5
    min_separation_frames: int = 50

    def __post_init__(self) -> None:
        if not 0.0 < self.max_distance <= 2.0:
            raise ValueError(f"CandidateConfig: max_distance must be in (0, 2] (cosine distance), got {self.max_distance}")
        if self.neighbours < 1 or self.min_support < 1:
            raise ValueError(f"CandidateConfig: neighbours and min_support must be >= 1, got {self.neighbours}, {self.min_support}")
        if self.max_speed_ratio < 1.0:
            raise ValueError(f"CandidateConfig: max_speed_ratio must be >= 1, got {self.max_speed_ratio}")
        if min(self.exclusion_frames, self.support_radius_frames, self.offset_tolerance_frames, self.min_separation_frames) < 0:
            raise ValueError("CandidateConfig: frame counts must be >= 0")


@dataclass(frozen=True)
class LoopCandidate:
    """Robot ``robot_a``'s frame ``frame_a`` seems to show the place of ``robot_b``'s frame ``frame_b``.

    ``robot_a`` is the robot whose code triggered the candidate. ``distance``: cosine distance
    of the two codes. ``support``: consistent neighbouring matches found. ``direction``: +1 if
    the two passes go the same way, -1 if opposite.
    """

    robot_a: RobotId
    frame_a: int
    robot_b: RobotId
    frame_b: int
    distance: float
    support: int
    direction: int

    @property
    def inter_robot(self) -> bool:
        return self.robot_a != self.robot_b

    @property
    def key(self) -> tuple[RobotId, int, RobotId, int]:
        return (self.robot_a, self.frame_a, self.robot_b, self.frame_b)


@dataclass
class CandidateStats:
    """Counters of :class:`CandidateDetector`: codes seen, matches under the threshold, matches
    without consistent support (``unsupported``), candidates suppressed as duplicates of a place, and emitted."""

    codes: int = 0
    matches: int = 0
    unsupported: int = 0
    suppressed: int = 0
    candidates: int = 0


#: matches[robot_a][robot_b][frame_a] -> [(frame_b, cosine distance), ...]
_Matches = dict[RobotId, dict[RobotId, dict[int, list[tuple[int, float]]]]]


class CandidateDetector:
    """Index + matches + consistency check; feed it codes with :meth:`add_code`.

    ``candidates`` lists every candidate emitted so far, ``stats`` counts what happened.

    Example::

        detector = CandidateDetector(dim=128)
        for robot, frame, code in stream:
            for candidate in detector.add_code(robot, frame, code):
                ...  # request the two images, verify
    """

    def __init__(self, dim: int, config: CandidateConfig = CandidateConfig()) -> None:
        self.config = config
        self.index = PlaceIndex(dim)
        self.stats = CandidateStats()
        self.candidates: list[LoopCandidate] = []
        self._code_frames: dict[RobotId, list[int]] = defaultdict(list)  # sorted frames with a code
        self._matches: _Matches = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
        self._emitted: dict[tuple[RobotId, RobotId], list[tuple[int, int]]] = defaultdict(list)
        # Matches already decided (emitted, or suppressed by a candidate nearby): never re-checked.
        self._settled: set[tuple[RobotId, int, RobotId, int]] = set()

    def add_code(self, robot: RobotId, frame: int, code: np.ndarray) -> list[LoopCandidate]:
        """Query the index with the code, add it, record its matches; return the new candidates.

        The new code may confirm its own matches or older matches of the robot's codes around it
        (their support from codes after them). At most one candidate per robot pair comes from
        one code.
        """
        config = self.config
        frame = int(frame)
        neighbours = self.index.query(
            code,
            k=config.neighbours,
            robot=robot,
            frame=frame,
            exclusion_frames=max(config.exclusion_frames, 1),
            max_distance=config.max_distance,
        )
        self.index.add(robot, frame, code)
        bisect.insort(self._code_frames[robot], frame)
        self.stats.codes += 1
        if not config.intra_robot:
            neighbours = [n for n in neighbours if n.robot != robot]
        for neighbour in neighbours:
            self._matches[robot][neighbour.robot][frame].append((neighbour.frame, neighbour.distance))
            self._matches[neighbour.robot][robot][neighbour.frame].append((frame, neighbour.distance))
        self.stats.matches += len(neighbours)
        out: list[LoopCandidate] = []
        done: set[RobotId] = set()
        for neighbour in neighbours:  # nearest first
            if neighbour.robot not in done:
                candidate = self._check(robot, frame, neighbour.robot, neighbour.frame, neighbour.distance, fresh=True)
                if candidate is not None:
                    out.append(candidate)
                    done.add(neighbour.robot)
        for other_frame in self._neighbouring_frames(robot, frame):
            for other_robot, by_frame in self._matches[robot].items():
                if other_robot in done:
                    continue
                for frame_b, distance in by_frame.get(other_frame, ()):
                    if (robot, other_frame, other_robot, frame_b) in self._settled:
                        continue
                    candidate = self._check(robot, other_frame, other_robot, frame_b, distance, fresh=False)
                    if candidate is not None:
                        out.append(candidate)
                        done.add(other_robot)
                        break
        self.candidates.extend(out)
        return out

    def _neighbouring_frames(self, robot: RobotId, frame: int) -> list[int]:
        """Robot's code frames within the support radius of ``frame``, ``frame`` itself excluded."""
        frames = self._code_frames[robot]
        radius = self.config.support_radius_frames
        lo = bisect.bisect_left(frames, frame - radius)
        hi = bisect.bisect_right(frames, frame + radius)
        return [f for f in frames[lo:hi] if f != frame]

    def support(self, robot_a: RobotId, frame_a: int, robot_b: RobotId, frame_b: int) -> tuple[int, int]:
        """``(count, direction)``: the consistent neighbouring matches of ``(a, frame_a) ~ (b, frame_b)``
        for the better of the two travel directions (+1 same, -1 opposite); see the module docstring.

        The count is taken on robot ``a``'s codes around ``frame_a`` and, where that is not enough,
        on robot ``b``'s around ``frame_b``, the larger one kept: a match at the end of one
        robot's trajectory (nothing after it: the last code a robot sent, or the very first
        frames where one robot's route starts at another's end) is confirmed by the other
        robot's codes around it."""
        return self._supported(robot_a, frame_a, robot_b, frame_b)[1:]

    def needed_support(self, robot: RobotId, frame: int) -> int:
        """Support a match needs from ``robot``'s codes around ``frame``: ``min_support``, or half of
        it (rounded up) within the support radius of the robot's first code, where its window has
        no codes before the match (a robot that starts in a place already mapped, or where another
        robot's route ended)."""
        frames = self._code_frames[robot]
        if frames and frame - frames[0] < self.config.support_radius_frames:
            return -(-self.config.min_support // 2)
        return self.config.min_support

    def _supported(self, robot_a: RobotId, frame_a: int, robot_b: RobotId, frame_b: int) -> tuple[bool, int, int]:
        """``(enough, count, direction)``: ``enough`` when one side's count reaches what that side
        needs (:meth:`needed_support`); the direction with enough support first, then the larger
        count. Robot ``b``'s side is counted only where robot ``a``'s falls short (the common
        case, a match in the middle of both drives, then costs one count per direction)."""
        needed_a, needed_b = self.needed_support(robot_a, frame_a), self.needed_support(robot_b, frame_b)
        best = (False, 0, 1)
        for direction in (1, -1):
            count = self._one_side(robot_a, frame_a, robot_b, frame_b, direction)
            enough = count >= needed_a
            if not enough:
                count_b = self._one_side(robot_b, frame_b, robot_a, frame_a, direction)
                enough, count = count_b >= needed_b, max(count, count_b)
            if (enough, count) > best[:2]:
                best = (enough, count, direction)
        return best

    def _one_side(self, robot_a: RobotId, frame_a: int, robot_b: RobotId, frame_b: int, direction: int) -> int:
        """Robot ``a``'s codes around ``frame_a`` that match a code of ``b`` at a consistent offset."""
        by_frame = self._matches.get(robot_a, {}).get(robot_b)
        if not by_frame:
            return 0
        tol = self.config.offset_tolerance_frames
        ratio = self.config.max_speed_ratio
        count = 0
        for other_a in self._neighbouring_frames(robot_a, frame_a):
            di = other_a - frame_a
            for other_b, _ in by_frame.get(other_a, ()):
                dj = direction * (other_b - frame_b)
                same_way = (dj > 0) == (di > 0) or abs(dj) <= tol
                if same_way and abs(di) / ratio - tol <= abs(dj) <= abs(di) * ratio + tol:
                    count += 1
                    break
        return count

    def _check(
        self, robot_a: RobotId, frame_a: int, robot_b: RobotId, frame_b: int, distance: float, fresh: bool
    ) -> LoopCandidate | None:
        """The candidate of one match if it is supported and not a duplicate; ``fresh``: a new match (counted in stats)."""
        config = self.config
        enough, support, direction = self._supported(robot_a, frame_a, robot_b, frame_b)
        if not enough:
            self.stats.unsupported += int(fresh)
            return None
        separation = config.min_separation_frames
        self._settled.add((robot_a, frame_a, robot_b, frame_b))
        self._settled.add((robot_b, frame_b, robot_a, frame_a))
        for earlier_a, earlier_b in self._emitted[(robot_a, robot_b)]:
            if abs(earlier_a - frame_a) < separation and abs(earlier_b - frame_b) < separation:
                self.stats.suppressed += int(fresh)
                return None
        self._emitted[(robot_a, robot_b)].append((frame_a, frame_b))
        self._emitted[(robot_b, robot_a)].append((frame_b, frame_a))
        self.stats.candidates += 1
        return LoopCandidate(robot_a, frame_a, robot_b, frame_b, distance, support, direction)
