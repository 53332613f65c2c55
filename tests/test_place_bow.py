"""The ORB bag-of-binary-words baseline: k-majority words, tf-idf vectors, scores (small, fast)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from dslam.place.bow import (
    BowConfig,
    BowVocabulary,
    bow_l1_score,
    orb_descriptors,
    train_binary_words,
)

SIZE = (320, 96)  # width, height


def _scene(seed: int) -> np.ndarray:
    """An (H, W, 3) uint8 image of random filled shapes: many ORB corners."""
    rng = np.random.default_rng(seed)
    width, height = SIZE
    image = np.full((height, width, 3), 128, dtype=np.uint8)
    for _ in range(60):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        if rng.random() < 0.5:
            cv2.rectangle(image, (x, y), (x + int(rng.integers(5, 40)), y + int(rng.integers(5, 30))), colour, -1)
        else:
            cv2.circle(image, (x, y), int(rng.integers(3, 15)), colour, -1)
    return image


def _tiles_shuffled(image: np.ndarray, seed: int) -> np.ndarray:
    """The image cut into 4 x 2 tiles, put back in another order."""
    height, width = image.shape[:2]
    tiles = [image[r : r + height // 2, c : c + width // 4] for r in (0, height // 2) for c in range(0, width, width // 4)]
    order = np.random.default_rng(seed).permutation(len(tiles))
    rows = [np.hstack([tiles[order[4 * r + c]] for c in range(4)]) for r in range(2)]
    return np.ascontiguousarray(np.vstack(rows))


@pytest.fixture(scope="module")
def vocabulary() -> BowVocabulary:
    config = BowConfig(words=64, orb_features=300, width=SIZE[0], height=SIZE[1])
    return BowVocabulary.train([_scene(seed) for seed in range(6)], config, seed=0)


def test_k_majority_recovers_planted_binary_words():
    rng = np.random.default_rng(0)
    planted = rng.integers(0, 256, (8, 32), dtype=np.uint8)
    members = np.repeat(planted, 40, axis=0)
    flips = np.zeros((len(members), 256), dtype=np.uint8)
    for row in flips:
        row[rng.choice(256, 12, replace=False)] = 1  # 12 of 256 bits flipped per member
    noisy = members ^ np.packbits(flips, axis=1)
    words = train_binary_words(noisy, words=8, seed=1)
    distance = np.bitwise_count(words[:, None] ^ planted[None]).sum(axis=2)
    assert sorted(distance.argmin(axis=1)) == list(range(8))  # one word per planted centre
    assert distance.min(axis=1).max() == 0  # the majority vote removes the noise exactly
    assert np.array_equal(words, train_binary_words(noisy, words=8, seed=1))  # seeded
    with pytest.raises(ValueError, match="320 descriptors for 400 words"):
        train_binary_words(noisy, words=400)


def test_majority_of_three_by_hand():
    members = np.zeros((3, 32), dtype=np.uint8)
    members[0, 0], members[1, 0], members[2, 0] = 0b0011, 0b0101, 0b0001  # bit 0: 3 votes, bit 1: 1, bit 2: 1
    words = train_binary_words(members, words=1, seed=0)
    assert words[0, 0] == 0b0001 and not words[0, 1:].any()


def test_identical_images_score_one_and_rearranged_ones_lower(vocabulary):
    image = _scene(3)
    a, b = vocabulary.describe_image(image), vocabulary.describe_image(image.copy())
    assert a.shape == (64,) and a.dtype == np.float32
    assert np.linalg.norm(a) == pytest.approx(1.0, abs=1e-6)
    assert bow_l1_score(a, b) == pytest.approx(1.0) and float(a @ b) == pytest.approx(1.0, abs=1e-6)

    shuffled = vocabulary.describe_image(_tiles_shuffled(image, seed=1))
    unrelated = vocabulary.describe_image(_scene(100))
    assert bow_l1_score(a, unrelated) < bow_l1_score(a, shuffled) < 1.0  # the words survive, partly

    ids = vocabulary.word_ids(orb_descriptors(image, vocabulary.config.orb_features))
    relabelled = vocabulary.vector(np.random.default_rng(2).permutation(64)[ids])  # same counts, other words
    assert bow_l1_score(a, relabelled) < 0.5


def test_tf_idf_weights_follow_the_definition(vocabulary):
    assert vocabulary.idf.shape == (64,) and np.all(vocabulary.idf >= 0) and np.all(vocabulary.idf <= np.log(6) + 1e-12)
    ids = np.array([0, 0, 0, 5])
    weights = np.zeros(64)
    weights[0], weights[5] = 0.75 * vocabulary.idf[0], 0.25 * vocabulary.idf[5]
    expected = weights / np.linalg.norm(weights) if np.linalg.norm(weights) > 0 else weights
    assert np.allclose(vocabulary.vector(ids), expected, atol=1e-6)
    assert not vocabulary.vector(np.zeros(0, dtype=np.int64)).any()  # no words: no direction
    with pytest.raises(ValueError, match="word ids must lie in"):
        vocabulary.vector(np.array([64]))


def test_blank_image_has_no_words_and_no_score(vocabulary):
    blank = np.full((SIZE[1], SIZE[0], 3), 90, dtype=np.uint8)
    assert orb_descriptors(blank).shape == (0, 32)
    vector = vocabulary.describe_image(blank)
    with pytest.raises(ValueError, match="without any word"):
        bow_l1_score(vector, vocabulary.describe_image(_scene(1)))


def test_save_load_round_trip(vocabulary, tmp_path):
    path = vocabulary.save(tmp_path / "bow.npz")
    loaded = BowVocabulary.load(path)
    assert loaded.config == vocabulary.config
    images = np.stack([_scene(7), _scene(8)])
    assert np.array_equal(loaded.describe_images(images), vocabulary.describe_images(images))
    (tmp_path / "bad.npz").write_bytes(b"nothing")
    with pytest.raises(ValueError, match="bad.npz: not a saved bag-of-words vocabulary"):
        BowVocabulary.load(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match=r"expected \(B, 96, 320, 3\)"):
        vocabulary.describe_images(np.zeros((1, 10, 10, 3), dtype=np.uint8))


def test_on_real_kitti_frames_nearby_frames_score_higher_than_distant_ones(shared_data):
    from dslam.data.kitti import KittiSequence
    from dslam.place.describe import describe_sequence

    folder = shared_data / "kitti_real_stereo" / "seq06_000-050"
    if not folder.is_dir():
        pytest.skip(f"real KITTI snippet not found at {folder}")
    sequence = KittiSequence.open(folder, size=(608, 160), load_right=False)
    training = [sequence.frame(i).left for i in range(0, 51, 2)]  # even frames; odd frames are unseen
    vocabulary = BowVocabulary.train(training, BowConfig(words=200), seed=0)
    codes, frames = describe_sequence(folder, vocabulary, every=1)
    assert frames.tolist() == list(range(51))
    similarity = codes @ codes.T  # about 1.2 m per frame: frame 50 is some 60 m away from frame 0
    assert similarity[0, 1] > similarity[0, 10] > similarity[0, 50]
    assert min(similarity[25, 24], similarity[25, 26]) > max(similarity[25, 0], similarity[25, 50])
