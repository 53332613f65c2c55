"""dslam.server.index: exact cosine neighbours across robots, same-robot exclusion window."""
import numpy as np
import pytest

from dslam.server.index import PlaceIndex


def _unit(rng, count, dim=16):
    codes = rng.normal(size=(count, dim)).astype(np.float32)
    return codes / np.linalg.norm(codes, axis=1, keepdims=True)


def test_neighbours_are_exact_cosine_nearest_first():
    rng = np.random.default_rng(0)
    codes = _unit(rng, 50)
    index = PlaceIndex(16)
    for row, code in enumerate(codes):
        index.add("R1", row, 3.0 * code)  # the norm must not matter
    query = rng.normal(size=16)
    found = index.query(query, k=5)
    cosine = codes @ (query / np.linalg.norm(query))
    expected = np.argsort(-cosine)[:5]
    assert [n.frame for n in found] == expected.tolist()
    np.testing.assert_allclose([n.distance for n in found], 1.0 - cosine[expected], atol=1e-5)
    assert all(n.robot == "R1" for n in found)


def test_exclusion_window_applies_to_the_same_robot_only():
    rng = np.random.default_rng(1)
    base = _unit(rng, 1)[0]
    index = PlaceIndex(16)
    for frame in range(0, 200, 5):  # R0 sees the same place all along
        index.add("R0", frame, base + 0.01 * rng.normal(size=16))
    index.add("R1", 7, base)
    found = index.query(base, k=50, robot="R0", frame=100, exclusion_frames=50)
    r0_frames = [n.frame for n in found if n.robot == "R0"]
    assert r0_frames and all(abs(f - 100) >= 50 for f in r0_frames)
    assert sorted(r0_frames) == [f for f in range(0, 200, 5) if abs(f - 100) >= 50]
    assert ("R1", 7) in {(n.robot, n.frame) for n in found}
    # k is honoured after exclusion: the window's codes are fetched on top of k.
    assert len(index.query(base, k=3, robot="R0", frame=100, exclusion_frames=50)) == 3


def test_max_distance_and_small_index():
    index = PlaceIndex(4)
    assert index.query(np.ones(4), k=3) == []
    index.add(0, 0, np.array([1.0, 0, 0, 0]))
    index.add(0, 1, np.array([0.0, 1, 0, 0]))
    found = index.query(np.array([1.0, 0.1, 0, 0]), k=10, max_distance=0.5)
    assert [(n.robot, n.frame) for n in found] == [(0, 0)]
    assert len(index) == 2 and index.codes_of(0) == 2 and index.codes_of(1) == 0


def test_bad_input_is_refused_with_its_origin():
    index = PlaceIndex(4)
    index.add("R0", 3, np.ones(4))
    with pytest.raises(ValueError, match="already in the index"):
        index.add("R0", 3, np.ones(4))
    with pytest.raises(ValueError, match="4 values"):
        index.add("R0", 4, np.ones(5))
    with pytest.raises(ValueError, match="non-zero"):
        index.add("R0", 5, np.zeros(4))
    with pytest.raises(ValueError, match="k must be"):
        index.query(np.ones(4), k=0)
