"""Bag of binary words over ORB: the classical place-recognition baseline (the idea of DBoW2).

What it does
------------
* **Local features**: ORB keypoints and 256-bit descriptors from OpenCV (``cv2.ORB_create``) on
  the grayscale image.
* **Vocabulary**: a *flat* vocabulary of ``words`` binary centres, learnt by k-majority
  (Grana et al.): k-means++ seeding with Hamming distances, then rounds of assigning every
  training descriptor to its nearest centre (exact Hamming search, faiss ``IndexBinaryFlat``) and
  setting each centre bit to the majority bit of its members (ties give 0), until no assignment
  changes or ``iterations`` rounds. Seeded.
* **Weights**: tf-idf as in DBoW2: ``idf_w = ln(N / n_w)`` over the ``N`` training images, of
  which ``n_w`` contain word ``w`` (words in none get ``ln(N)``); ``tf`` is the word's share of the
  image's words. The global descriptor is the tf-idf histogram, L2-normalised, so that
  :func:`dslam.eval.place.evaluate_place_recognition` (cosine) ranks by it directly;
  :func:`bow_l1_score` gives DBoW2's L1 score ``1 - 0.5 |a/|a|_1 - b/|b|_1|_1`` in [0, 1].

What it does not do (compared with DBoW2 / DLoopDetector)
----------------------------------------------------------
* The vocabulary is one level (flat, exact search) instead of a k^L tree, so it holds thousands
  of words rather than a million, and quantisation costs O(words) per descriptor.
* No inverted index and no direct index: scoring a query is a dense product with every database
  row, and there is no feature matching restricted to shared vocabulary nodes.
* No temporal consistency (islands, consecutive matches) and no geometric check (no fundamental
  matrix / RANSAC verification): a retrieved frame is only a candidate.
* An image without ORB keypoints gets an all-zero row (no direction; the place metrics reject it).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "BowConfig",
    "BowVocabulary",
    "bow_l1_score",
    "orb_descriptors",
    "train_binary_words",
]

DESCRIPTOR_BYTES = 32  # ORB: 256 bits
_FORMAT_VERSION = 1


@dataclass(frozen=True)
class BowConfig:
    """Settings of the ORB bag of words.

    ``words``: vocabulary size. ``orb_features``: keypoints per image (``nfeatures`` of ORB).
    ``iterations``: k-majority rounds at most. ``max_train_descriptors``: descriptors drawn (seeded)
    from the training images to learn the words. ``width`` x ``height``: the image size used.
    """

    words: int = 1000
    orb_features: int = 500
    iterations: int = 10
    max_train_descriptors: int = 100_000
    width: int = 608
    height: int = 160

    def __post_init__(self) -> None:
        if self.words < 1 or self.orb_features < 1 or self.iterations < 1 or self.max_train_descriptors < 1:
            raise ValueError(f"BowConfig: words, orb_features, iterations, max_train_descriptors must be >= 1: {self}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"BowConfig: image size must be positive, got {self.width}x{self.height}")


def orb_descriptors(image: np.ndarray, orb_features: int = 500) -> np.ndarray:
    """``(H, W, 3)`` RGB or ``(H, W)`` gray uint8 image -> ``(N, 32)`` uint8 ORB descriptors (N may be 0)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"orb_descriptors: expected an (H, W, 3) or (H, W) uint8 image, got {image.shape} {image.dtype}")
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    orb = cv2.ORB_create(nfeatures=orb_features)
    _, descriptors = orb.detectAndCompute(gray, None)
    if descriptors is None:
        return np.zeros((0, DESCRIPTOR_BYTES), dtype=np.uint8)
    return descriptors


def _hamming_to(data: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(N,) Hamming distances of (N, 32) uint8 rows to one (32,) uint8 row."""
    return np.bitwise_count(np.bitwise_xor(data, centre)).sum(axis=1, dtype=np.int64)


def _kmeans_pp_seeds(data: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding in Hamming space: ``count`` row indices, each drawn with probability ~ d^2."""
    chosen = [int(rng.integers(len(data)))]
    nearest = _hamming_to(data, data[chosen[0]]).astype(np.float64)
    for _ in range(1, count):
        weight = nearest**2
        total = weight.sum()
        # all remaining rows duplicate a seed: any row will do
        pick = int(rng.integers(len(data))) if total == 0 else int(rng.choice(len(data), p=weight / total))
        chosen.append(pick)
        np.minimum(nearest, _hamming_to(data, data[pick]), out=nearest)
    return np.array(chosen)


def _nearest_words(words: np.ndarray, descriptors: np.ndarray) -> np.ndarray:
    """(N,) index of the nearest of (K, 32) ``words`` for each (N, 32) descriptor (exact, faiss).

    Runs faiss on one thread: its OpenMP team, spinning on a loaded 2-core machine, made a
    search of a few hundred descriptors take 0.8 s instead of well under a millisecond.
    """
    import faiss

    index = faiss.IndexBinaryFlat(DESCRIPTOR_BYTES * 8)
    index.add(np.ascontiguousarray(words))
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        _, labels = index.search(np.ascontiguousarray(descriptors), 1)
    finally:
        faiss.omp_set_num_threads(threads)
    return labels[:, 0].astype(np.int64)


def _majority_words(data: np.ndarray, labels: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """Per-bit majority of each cluster's members; a cluster left empty keeps its ``previous`` word."""
    from scipy.sparse import csr_matrix

    count = len(previous)
    members = csr_matrix((np.ones(len(labels), dtype=np.float32), (labels, np.arange(len(labels)))), shape=(count, len(labels)))
    sizes = np.asarray(members.sum(axis=1)).ravel()
    words = np.zeros_like(previous)
    for bit in range(8):
        bit_counts = members @ ((data >> bit) & 1).astype(np.float32)  # (K, 32) members with this bit set
        words |= ((2 * bit_counts > sizes[:, None]).astype(np.uint8) << bit).astype(np.uint8)
    empty = sizes == 0
    words[empty] = previous[empty]
    return words


def train_binary_words(descriptors: np.ndarray, words: int, seed: int = 0, iterations: int = 10) -> np.ndarray:
    """k-majority clustering of (N, 32) uint8 binary descriptors -> (words, 32) uint8 centres.

    Seeded k-means++ seeding, then at most ``iterations`` assign / majority rounds (see the
    module docstring). Raises ``ValueError`` when there are fewer descriptors than words.
    """
    data = np.ascontiguousarray(descriptors, dtype=np.uint8)
    if data.ndim != 2 or data.shape[1] != DESCRIPTOR_BYTES:
        raise ValueError(f"train_binary_words: expected (N, {DESCRIPTOR_BYTES}) uint8 descriptors, got {data.shape}")
    if len(data) < words:
        raise ValueError(f"train_binary_words: {len(data)} descriptors for {words} words")
    rng = np.random.default_rng(seed)
    centres = data[_kmeans_pp_seeds(data, words, rng)].copy()
    labels = None
    for _ in range(iterations):
        new_labels = _nearest_words(centres, data)
        if labels is not None and np.array_equal(new_labels, labels):
            break
        labels = new_labels
        centres = _majority_words(data, labels, centres)
    return centres


def bow_l1_score(a: np.ndarray, b: np.ndarray) -> float:
    """DBoW2's L1 score of two bag-of-words vectors: ``1 - 0.5 * |a/|a|_1 - b/|b|_1|_1`` in [0, 1].

    1 for the same word distribution, 0 when no word is shared. Raises on an all-zero vector.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    norm_a, norm_b = np.abs(a).sum(), np.abs(b).sum()
    if norm_a == 0 or norm_b == 0:
        raise ValueError("bow_l1_score: a bag of words without any word has no score")
    return float(1.0 - 0.5 * np.abs(a / norm_a - b / norm_b).sum())


@dataclass(frozen=True, eq=False)
class BowVocabulary:
    """Binary words (K, 32) uint8 and their idf weights (K,) float64, with the ORB settings.

    Implements the describer interface of :mod:`dslam.place.describe` (``input_size``,
    ``code_dim``, ``describe_images``). Build with :meth:`train`; :meth:`save` / :meth:`load`
    use one ``.npz`` file.
    """

    words: np.ndarray
    idf: np.ndarray
    config: BowConfig

    @property
    def input_size(self) -> tuple[int, int]:
        """``(width, height)`` the images must have."""
        return self.config.width, self.config.height

    @property
    def code_dim(self) -> int:
        return len(self.words)

    @classmethod
    def train(cls, images: list[np.ndarray] | np.ndarray, config: BowConfig = BowConfig(), seed: int = 0) -> "BowVocabulary":
        """Learn words and idf from training images ((H, W, 3) uint8 RGB each, at the config size)."""
        per_image = [orb_descriptors(image, config.orb_features) for image in images]
        if len(per_image) < 2:
            raise ValueError(f"BowVocabulary.train: need at least 2 training images, got {len(per_image)}")
        data = np.concatenate(per_image)
        rng = np.random.default_rng(seed)
        if len(data) > config.max_train_descriptors:
            data = data[np.sort(rng.choice(len(data), config.max_train_descriptors, replace=False))]
        words = train_binary_words(data, config.words, seed=int(rng.integers(1 << 31)), iterations=config.iterations)
        images_with_word = np.zeros(len(words), dtype=np.int64)
        for descriptors in per_image:
            if len(descriptors):
                images_with_word[np.unique(_nearest_words(words, descriptors))] += 1
        idf = np.log(len(per_image) / np.maximum(images_with_word, 1))
        return cls(words=words, idf=idf, config=config)

    def word_ids(self, descriptors: np.ndarray) -> np.ndarray:
        """(N, 32) uint8 ORB descriptors -> (N,) int64 word of each."""
        if len(descriptors) == 0:
            return np.zeros(0, dtype=np.int64)
        return _nearest_words(self.words, descriptors)

    def vector(self, word_ids: np.ndarray) -> np.ndarray:
        """(N,) word ids of one image -> (K,) float32 tf-idf vector, L2-normalised (zeros when N = 0)."""
        word_ids = np.asarray(word_ids, dtype=np.int64)
        if word_ids.size and (word_ids.min() < 0 or word_ids.max() >= len(self.words)):
            raise ValueError(f"word ids must lie in [0, {len(self.words)}), got {word_ids.min()}..{word_ids.max()}")
        counts = np.bincount(word_ids, minlength=len(self.words)).astype(np.float64)
        weights = counts / max(word_ids.size, 1) * self.idf
        norm = np.linalg.norm(weights)
        return (weights / norm if norm > 0 else weights).astype(np.float32)

    def describe_image(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> (K,) float32 unit tf-idf vector."""
        return self.vector(self.word_ids(orb_descriptors(image, self.config.orb_features)))

    def describe_images(self, images: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8 RGB at :attr:`input_size` -> (B, K) float32 unit tf-idf vectors."""
        images = np.asarray(images)
        if images.ndim != 4 or (images.shape[2], images.shape[1]) != self.input_size:
            raise ValueError(f"expected (B, {self.config.height}, {self.config.width}, 3) images, got {images.shape}")
        return np.stack([self.describe_image(image) for image in images])

    def save(self, path: str | Path) -> Path:
        """Write words, idf and config to ``path`` (``.npz``); returns ``path``."""
        path = Path(path)
        if path.suffix != ".npz":
            raise ValueError(f"{path}: a bag-of-words vocabulary is saved as a .npz file")
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = json.dumps({"format": _FORMAT_VERSION, "config": asdict(self.config)})
        np.savez(path, words=self.words, idf=self.idf, meta=np.array(meta))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "BowVocabulary":
        """Read a vocabulary written by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"bag-of-words vocabulary not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as stored:
                words, idf, meta = stored["words"], stored["idf"], json.loads(str(stored["meta"]))
        except (ValueError, KeyError, OSError) as err:
            raise ValueError(f"{path}: not a saved bag-of-words vocabulary ({err})") from None
        if meta.get("format") != _FORMAT_VERSION:
            raise ValueError(f"{path}: vocabulary format {meta.get('format')}, expected {_FORMAT_VERSION}")
        if words.dtype != np.uint8 or words.ndim != 2 or words.shape[1] != DESCRIPTOR_BYTES or idf.shape != (len(words),):
            raise ValueError(f"{path}: words {words.shape} {words.dtype} and idf {idf.shape} do not fit together")
        return cls(words=words, idf=idf, config=BowConfig(**meta["config"]))
