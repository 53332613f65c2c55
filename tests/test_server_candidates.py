"""dslam.server.candidates: sequences of matching places become candidates, lone matches do not."""
import numpy as np
import pytest

from dslam.server.candidates import CandidateConfig, CandidateDetector
from dslam.server.synthetic import PlaceCodeModel, polyline_route

EVERY = 5
SQUARE = np.array([[0, 0], [0, 200], [100, 200], [100, 0], [0, 0]], float)


def _feed(detector, streams, every=EVERY):
    """Feed {robot: (frames, codes)} interleaved by frame; return all candidates."""
    out = []
    events = sorted((int(f), order, robot, code) for order, (robot, (frames, codes)) in enumerate(streams.items()) for f, code in zip(frames, codes))
    for frame, _, robot, code in events:
        out += detector.add_code(robot, frame, code)
    return out


def test_two_robots_on_one_street_give_one_candidate_per_place():
    rng = np.random.default_rng(0)
    model = PlaceCodeModel.random(rng)
    route = polyline_route(SQUARE)
    frames0 = np.arange(0, 600, EVERY)
    frames1 = np.arange(0, 250, EVERY)  # robot 1 drives route 302..552 while robot 0 drives 0..600
    streams = {
        "R0": (frames0, model.codes(route[frames0], rng)),
        "R1": (frames1, model.codes(route[frames1 + 302], rng)),
    }
    detector = CandidateDetector(128)
    candidates = _feed(detector, streams)
    assert candidates
    for c in candidates:
        assert {c.robot_a, c.robot_b} == {"R0", "R1"}
        frame_r0, frame_r1 = (c.frame_a, c.frame_b) if c.robot_a == "R0" else (c.frame_b, c.frame_a)
        assert abs(frame_r0 - (frame_r1 + 302)) <= 5, c  # the same place
        needed = min(detector.needed_support(c.robot_a, c.frame_a), detector.needed_support(c.robot_b, c.frame_b))
        assert c.direction == 1 and c.support >= needed
    # One per place: candidates at least min_separation_frames apart.
    firsts = sorted(c.frame_a if c.robot_a == "R0" else c.frame_b for c in candidates)
    assert np.all(np.diff(firsts) >= detector.config.min_separation_frames)
    assert 3 <= len(candidates) <= 250 // detector.config.min_separation_frames + 1


def test_a_single_coincidental_match_is_rejected():
    rng = np.random.default_rng(1)
    model = PlaceCodeModel.random(rng)
    route = polyline_route(SQUARE)
    frames = np.arange(0, 200, EVERY)
    codes0 = model.codes(route[frames], rng)
    # Robot 1 drives elsewhere (x offset 500 m) but one of its codes equals robot 0's frame 100.
    elsewhere = route[frames].copy()
    elsewhere[:, 0, 3] += 500.0
    codes1 = model.codes(elsewhere, rng)
    codes1[10] = codes0[20]
    detector = CandidateDetector(128)
    assert _feed(detector, {"R0": (frames, codes0), "R1": (frames, codes1)}) == []
    assert detector.stats.matches >= 1 and detector.stats.unsupported >= 1


def test_opposite_direction_and_intra_robot_loops():
    rng = np.random.default_rng(2)
    model = PlaceCodeModel.random(rng, heading_weight_m=0.0)  # codes that ignore the heading
    there = polyline_route(np.array([[0, 0], [0, 300]], float))
    back = polyline_route(np.array([[0, 300], [0, 0]], float))
    route = np.concatenate([there, back[1:]])
    frames = np.arange(0, len(route), EVERY)
    codes = model.codes(route[frames], rng)
    detector = CandidateDetector(128)
    candidates = _feed(detector, {"R0": (frames, codes)})
    assert candidates and all(c.robot_a == c.robot_b == "R0" and c.direction == -1 for c in candidates)
    for c in candidates:
        assert abs(c.frame_a - c.frame_b) >= detector.config.exclusion_frames
        assert abs(route[c.frame_a][2, 3] - route[c.frame_b][2, 3]) <= 6.0  # same place, driven back
    off = CandidateDetector(128, CandidateConfig(intra_robot=False))
    assert _feed(off, {"R0": (frames, codes)}) == []


def _street_codes(rng, metres, width_m=6.3):
    """Codes along one straight street: unit vectors that vary smoothly with the position (a
    Gaussian-weighted sum of random vectors one metre apart): the cosine distance between codes
    ``d`` metres apart is about ``1 - exp(-d**2 / (4 * width_m**2))``, 0.2 at 6 m and 0.6 at 12 m
    with the default width, so codes 6 m apart match under the default threshold 0.3 and 12 m
    apart do not."""
    anchors = rng.standard_normal((int(np.max(metres)) + 40, 128))
    positions = np.arange(len(anchors)) - 20.0
    weights = np.exp(-((metres[:, None] - positions[None]) ** 2) / (2 * width_m**2))
    codes = weights @ anchors
    return (codes / np.linalg.norm(codes, axis=1, keepdims=True)).astype(np.float32)


def test_a_route_that_starts_where_another_ends_is_linked():
    """Robot 1 starts where robot 0 stops (KITTI 00 split in two): the only shared place is robot 0's
    last codes, which have no codes after them; robot 1's codes after its first ones confirm the
    match. Frames are metres (1 m a frame), a code every 6 frames and on a robot's first two frames
    (as the agents' code gate sends them)."""
    rng = np.random.default_rng(3)
    frames0 = np.concatenate([[0, 1], np.arange(6, 301, 6)])  # robot 0 drives 0..300 m
    frames1 = np.concatenate([[0, 1], np.arange(6, 300, 6)])  # robot 1 from 300 m on
    codes = _street_codes(rng, np.concatenate([frames0, frames1 + 300]).astype(float))
    codes0, codes1 = codes[: len(frames0)], codes[len(frames0):]
    detector = CandidateDetector(128)
    out = []
    for frame, code in zip(frames1, codes1):  # robot 1 starts at once,
        out += detector.add_code("R1", int(frame), code)
    for frame, code in zip(frames0, codes0):  # robot 0 reaches the place at the end
        out += detector.add_code("R0", int(frame), code)
    assert out, "the hand-over place gave no candidate"
    for c in out:
        frame_r0, frame_r1 = (c.frame_a, c.frame_b) if c.robot_a == "R0" else (c.frame_b, c.frame_a)
        assert abs(frame_r0 - (frame_r1 + 300)) <= 10 and c.direction == 1, c
    # Counted on robot 0's side alone the match lacks support (its codes before the place have
    # nothing of robot 1 behind it to match); robot 1's codes after the place confirm it.
    c = out[0]
    sides = sorted([detector._one_side(c.robot_a, c.frame_a, c.robot_b, c.frame_b, 1),
                    detector._one_side(c.robot_b, c.frame_b, c.robot_a, c.frame_a, 1)])
    assert sides[0] < detector.config.min_support <= sides[1], sides


def test_synthetic_codes_behave_like_place_codes():
    rng = np.random.default_rng(4)
    model = PlaceCodeModel.random(rng)
    route = polyline_route(SQUARE)
    codes = model.codes(route, rng)
    again = model.codes(route, rng)  # a second pass, other noise
    same_place = np.sum(codes[:200] * again[:200], axis=1)
    far = np.sum(codes[:200] * again[300:500], axis=1)
    assert np.median(same_place) > 0.85 and np.median(far) < 0.2
    turned = route[:200].copy()
    turned[:, :3, :3] = turned[:, :3, :3] @ np.diag([-1.0, 1.0, -1.0])  # turned 180 deg about y: facing back
    assert np.median(np.sum(codes[:200] * model.codes(turned, rng), axis=1)) < 0.3


def test_config_is_checked():
    with pytest.raises(ValueError, match="max_distance"):
        CandidateConfig(max_distance=0.0)
    with pytest.raises(ValueError, match="max_speed_ratio"):
        CandidateConfig(max_speed_ratio=0.5)


def test_a_robot_that_starts_in_a_mapped_place_joins_on_one_supporting_code():
    """Near a robot's first code its window has nothing before the match: one consistent
    neighbour is enough there; the same two codes in the middle of its drive are not. Robot 1
    drives on from where robot 0's street ended, so each side sees one consistent neighbour."""
    rng = np.random.default_rng(5)
    mapped = np.arange(0, 301, 6)  # robot 0 maps a 300 m street
    street = _street_codes(rng, np.concatenate([mapped, [300.0, 306.0]]).astype(float))
    codes0, visit = street[: len(mapped)], street[len(mapped):]
    elsewhere = _street_codes(np.random.default_rng(6), np.arange(0, 300, 6).astype(float) + 5000.0)

    def run(frames_before: int):
        detector = CandidateDetector(128)
        for frame, code in zip(mapped, codes0):
            detector.add_code("R0", int(frame), code)
        out = []
        for frame, code in zip(range(0, frames_before, 6), elsewhere):  # robot 1 drives elsewhere first
            out += detector.add_code("R1", frame, code)
        for offset, code in zip((0, 6), visit):  # then two codes at the end of robot 0's street
            out += detector.add_code("R1", frames_before + offset, code)
        return detector, out

    at_start, out = run(0)
    assert len(out) == 1 and {out[0].robot_a, out[0].robot_b} == {"R0", "R1"}
    assert out[0].support == 1 and at_start.needed_support("R1", 0) == 1
    later, out = run(300)
    assert out == [] and later.needed_support("R1", 300) == later.config.min_support == 2
