"""Describe the frames of a sequence with a place describer and write the descriptors to disk.

A *describer* is anything with ``input_size`` ``(width, height)``, ``code_dim`` and
``describe_images((B, H, W, 3) uint8 RGB) -> (B, code_dim) float32``: a NetVLAD
:class:`~dslam.models.netvlad.PlaceRecognizer` (``.pt``) or the ORB bag of words
:class:`~dslam.place.bow.BowVocabulary` (``.npz``).

Files written (what ``dslam eval place --descriptors D.npy`` reads)::

    D.npy          (M, dim) float32, one code a row
    D.frames.npy   (M,) int64, the frame index of each row

Example::

    recognizer = PlaceRecognizer.load("netvlad.pt")
    codes, frames = describe_sequence("data/00", recognizer, every=5)
    save_descriptors("out/00_netvlad.npy", codes, frames)
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

__all__ = [
    "SHIPPED_PLACE_MODEL",
    "ImageDescriber",
    "describe_sequence",
    "describe_sequence_to_file",
    "load_describer",
    "save_descriptors",
    "train_vocabulary_from_sequences",
]

#: Where the shipped place recogniser lives (inside the package, with its JSON card beside it).
SHIPPED_PLACE_MODEL = Path(__file__).resolve().parent.parent / "weights" / "netvlad.pt"


class ImageDescriber(Protocol):
    """What :func:`describe_sequence` needs of a place describer."""

    @property
    def input_size(self) -> tuple[int, int]: ...

    @property
    def code_dim(self) -> int: ...

    def describe_images(self, images: np.ndarray) -> np.ndarray: ...


def describe_sequence(
    sequence_dir: str | Path,
    recognizer: ImageDescriber,
    every: int = 1,
    batch: int = 8,
    camera: str = "auto",
    progress: bool = False,
    frames: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Codes of frames ``0, every, 2*every, ...`` of a KITTI-layout sequence, or of the given
    ``frames`` (frame indices, in that order; ``every`` is then ignored).

    Left images (``camera``: ``'auto'``, ``'color'`` or ``'gray'``, see
    :meth:`dslam.data.kitti.KittiSequence.open`) are resized to ``recognizer.input_size`` and
    described ``batch`` at a time. Returns ``codes`` (M, code_dim) float32 and
    ``frame_indices`` (M,) int64.
    """
    from dslam.data.sequence import open_sequence

    if every < 1 or batch < 1:
        raise ValueError(f"every and batch must be >= 1, got every={every}, batch={batch}")
    sequence = open_sequence(sequence_dir, camera=camera, size=recognizer.input_size, load_right=False)
    if frames is None:
        frame_indices = np.arange(0, len(sequence), every, dtype=np.int64)
    else:
        frame_indices = np.asarray(frames, dtype=np.int64).reshape(-1)
        if frame_indices.size and (frame_indices.min() < 0 or frame_indices.max() >= len(sequence)):
            raise ValueError(f"{sequence.path}: frames to describe must be in 0..{len(sequence) - 1}, got "
                             f"{frame_indices.min()}..{frame_indices.max()}")
    starts = range(0, len(frame_indices), batch)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc=f"describe {sequence.name}", unit="batch")
    codes = np.empty((len(frame_indices), recognizer.code_dim), dtype=np.float32)
    for start in starts:
        chunk = frame_indices[start : start + batch]
        images = np.stack([sequence.frame(int(index)).left for index in chunk])
        codes[start : start + len(chunk)] = recognizer.describe_images(images)
    return codes, frame_indices


def save_descriptors(path: str | Path, codes: np.ndarray, frame_indices: np.ndarray) -> Path:
    """Write ``codes`` (M, dim) float to ``path`` (``D.npy``) and ``frame_indices`` (M,) to ``D.frames.npy``.

    Returns ``path``. Raises ``ValueError`` for a path not ending in ``.npy``, non-finite codes,
    or frame indices that are not M unique non-negative integers.
    """
    path = Path(path)
    if path.suffix != ".npy":
        raise ValueError(f"{path}: descriptors are written as a .npy file")
    codes = np.asarray(codes)
    frames = np.asarray(frame_indices)
    if codes.ndim != 2 or 0 in codes.shape or not np.issubdtype(codes.dtype, np.floating):
        raise ValueError(f"{path}: codes must be a non-empty (M, dim) float array, got {codes.shape} {codes.dtype}")
    if not np.all(np.isfinite(codes)):
        raise ValueError(f"{path}: code row {int(np.flatnonzero(~np.isfinite(codes).all(axis=1))[0])} is not finite")
    if frames.shape != (len(codes),) or not np.issubdtype(frames.dtype, np.integer):
        raise ValueError(f"{path}: {len(codes)} codes need ({len(codes)},) integer frame indices, got {frames.shape} {frames.dtype}")
    if frames.size and (frames.min() < 0 or np.unique(frames).size != frames.size):
        raise ValueError(f"{path}: frame indices must be unique and non-negative")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, codes.astype(np.float32, copy=False))
    np.save(path.with_suffix(".frames.npy"), frames.astype(np.int64, copy=False))
    return path


def load_describer(path: str | Path) -> ImageDescriber:
    """A saved describer: a NetVLAD recognizer (``.pt``) or an ORB bag of words (``.npz``)."""
    path = Path(path)
    if path.suffix == ".pt":
        from dslam.models.netvlad import PlaceRecognizer

        return PlaceRecognizer.load(path)
    if path.suffix == ".npz":
        from dslam.place.bow import BowVocabulary

        return BowVocabulary.load(path)
    raise ValueError(f"{path}: unknown describer file (expected a NetVLAD .pt or a bag-of-words .npz)")


def describe_sequence_to_file(
    sequence_dir: str | Path,
    model_path: str | Path,
    out_path: str | Path,
    every: int = 1,
    batch: int = 8,
    camera: str = "auto",
    progress: bool = False,
) -> Path:
    """``dslam place describe``: load the describer at ``model_path``, describe the sequence, write
    ``out_path`` (``D.npy``) and ``D.frames.npy``; returns ``out_path``."""
    describer = load_describer(model_path)
    codes, frames = describe_sequence(sequence_dir, describer, every=every, batch=batch, camera=camera, progress=progress)
    return save_descriptors(out_path, codes, frames)


def train_vocabulary_from_sequences(
    sequence_dirs: list[str | Path],
    config: "BowConfig | None" = None,
    every: int = 5,
    seed: int = 0,
    camera: str = "auto",
) -> "BowVocabulary":
    """Learn an ORB bag-of-words vocabulary from every ``every``-th left image of the sequences.

    Images are read at ``config``'s size (608x160 by default), as :func:`describe_sequence` will
    read them. Train on sequences that are not evaluated with the vocabulary.
    """
    from dslam.data.kitti import KittiSequence
    from dslam.place.bow import BowConfig, BowVocabulary

    config = config or BowConfig()
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    images = []
    for folder in sequence_dirs:
        sequence = KittiSequence.open(folder, camera=camera, size=(config.width, config.height), load_right=False)
        images.extend(sequence.frame(i).left for i in range(0, len(sequence), every))
    return BowVocabulary.train(images, config, seed=seed)
