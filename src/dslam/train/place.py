"""Weakly supervised NetVLAD training on simulated sequences (``dslam train place``).

As in NetVLAD (Arandjelovic et al., CVPR 2016), positions stand in for labels: a frame's
*potential positives* are frames taken within ``pos_radius_m`` of it, its *negatives* frames
taken farther than ``neg_radius_m``. Positions are camera centres of ``poses.txt``, moved into
the common world frame with ``world_from_origin.txt`` when a sequence has one, so another
robot's frames of the same street are positives too. Sequences rendered in different worlds
(``world_seed`` of their ``sim.json``; a folder without one is a world of its own) never share
a place, whatever their coordinates: a frame of another world is always a negative.

Positives (:class:`PlaceDataset`)
---------------------------------
Frames of the same sequence within ``exclude_frames`` of the query are never positives (they are
the previous and next frames, not a revisit). A query with no positive left (a sequence that never
revisits a place and shares no street with another robot) falls back to frames of its own
sequence at ``fallback_min_m`` (3 m) to ``pos_radius_m`` from it, whatever their frame gap, so
that such data still trains something; ``PlaceDataset.fallback_queries`` counts them.

Loss and mining
---------------
For a query ``q`` with best positive ``p`` (the potential positive closest to ``q`` in descriptor
space) and mined negatives ``n_j``, on L2-normalised NetVLAD vectors (before PCA)::

    L(q) = sum_j max(0, ||v_q - v_p||^2 + margin - ||v_q - v_n_j||^2)

The step loss is the mean of ``L(q)`` over the batch's queries. The best positive and the
hard negatives are chosen with a *cache*: the descriptors of every training frame, recomputed
with the current weights every ``refresh_every`` steps. For each query, ``negative_pool``
negatives are drawn (seeded by seed, step and query) and ``num_negatives`` of them are used:

- ``mining="hardest"`` (NetVLAD's choice): the closest to the query in the cache.
- ``mining="semi-hard"`` (FaceNet, Schroff et al., CVPR 2015): the closest among those *farther
  than the best positive*; when fewer than ``num_negatives`` are, the rest are the negatives
  closest to the positive's distance from below. Hardest-negative mining can collapse a model
  (every descriptor alike): it did here, on the light encoder trained from scratch, within 25
  steps of the step-300 cache refresh at learning rate 1e-4 (mean squared distance to the
  negatives 0.36 -> 0.01); FaceNet reports the same of the hardest negatives.

Each cache refresh also logs ``cache_spread``, the mean squared distance between 2,000 seeded
random pairs of cached descriptors: a collapsing model shows it falling towards 0.

A run may start from a trained recognizer (``init_model``, a :class:`PlaceRecognizer` file):
its encoder and VLAD layer are the starting weights (k-means is skipped), the optimiser is new.

Run folder
----------
``config.json``, ``command.txt``, ``git.txt`` as :func:`dslam.train.trainer.train` writes them;
``log.jsonl`` with one record per step (every loss term) and one per cache refresh
(``"event": "cache_refresh"``); ``checkpoints/step_NNNNNNN.pt`` (model, optimiser, RNG state and
the weights the current cache was computed with, so a resumed run rebuilds the same cache and
repeats an uninterrupted run); at the end ``netvlad.pt`` (the :class:`PlaceRecognizer` with PCA
whitening fitted on the training descriptors) and its JSON card ``netvlad.json``.

Example::

    config = PlaceTrainConfig(data=("data/grid1101_r0_w1101", "data/grid1101_r1_w1101"), steps=2000)
    result = train_place(config, "runs/netvlad")
    recognizer = PlaceRecognizer.load(result.model_file)
"""
from __future__ import annotations

import datetime
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from dslam.models.encoders import LIGHT_VGG, ConvEncoder
from dslam.models.netvlad import NetVLAD, PCABasis, PCAWhitening, PlaceConfig, PlaceRecognizer
from dslam.train.runs import append_jsonl, git_state, rng_state, set_rng_state
from dslam.train.trainer import batch_indices, latest_checkpoint, make_deterministic

__all__ = [
    "DEFAULT_WHITENING_GRID",
    "MINING_MODES",
    "PLACE_CHECKPOINT_FORMAT",
    "PcaRefitConfig",
    "PcaRefitResult",
    "PlaceDataset",
    "PlaceTrainConfig",
    "PlaceTrainResult",
    "PlaceTrainer",
    "PlaceValidationSet",
    "WhiteningScore",
    "WhiteningVariant",
    "place_validation_set",
    "refit_place_pca",
    "score_codes",
    "learned_grid",
    "matching_pairs",
    "score_whitening",
    "sequence_vlad_vectors",
    "train_place",
    "training_positions",
    "triplet_margin_loss",
    "whitening_grid",
]

PLACE_CHECKPOINT_FORMAT = "dslam-place-checkpoint-v1"

#: How :meth:`PlaceTrainer.mine` picks negatives (module docstring).
MINING_MODES = ("hardest", "semi-hard")


@dataclass(frozen=True)
class PlaceTrainConfig:
    """Everything that decides a NetVLAD training run.

    ``data``: KITTI-layout sequence folders with ``poses.txt``. ``model``: the recognizer
    (encoder, image size, K, PCA ``dim``). Mining: ``pos_radius_m``, ``neg_radius_m``,
    ``exclude_frames``, ``fallback_min_m`` (module docstring), ``num_negatives`` of
    ``negative_pool`` drawn negatives chosen by ``mining`` (``"hardest"`` or ``"semi-hard"``),
    cache rebuilt every ``refresh_every`` steps. ``init_model``: a recognizer file whose encoder
    and VLAD layer start the run (its encoder, image size and K must be ``model``'s). Optimiser:
    Adam, ``learning_rate``, ``batch_size`` queries a step, ``margin`` on squared distances.
    ``init_images``: frames whose encoder features seed k-means. ``num_threads``: torch threads
    (changes the last bits of results, so it is free on resume).
    """

    data: tuple[str, ...]
    model: PlaceConfig = field(default_factory=lambda: PlaceConfig(encoder=LIGHT_VGG))
    steps: int = 1000
    batch_size: int = 4
    learning_rate: float = 1e-5
    margin: float = 0.1
    pos_radius_m: float = 6.0
    neg_radius_m: float = 25.0
    exclude_frames: int = 10
    fallback_min_m: float = 3.0
    num_negatives: int = 10
    negative_pool: int = 1000
    refresh_every: int = 250
    init_images: int = 200
    seed: int = 0
    num_threads: int = 1
    checkpoint_every: int = 250
    keep_checkpoints: int = 3
    mining: str = "hardest"
    init_model: str | None = None

    def __post_init__(self) -> None:
        if not self.data:
            raise ValueError("PlaceTrainConfig: no training sequences given")
        if not 0 < self.fallback_min_m < self.pos_radius_m < self.neg_radius_m:
            raise ValueError(
                "PlaceTrainConfig: need 0 < fallback_min_m < pos_radius_m < neg_radius_m, got "
                f"{self.fallback_min_m}, {self.pos_radius_m}, {self.neg_radius_m}"
            )
        for name in ("steps", "batch_size", "num_negatives", "negative_pool", "refresh_every", "init_images",
                     "num_threads", "checkpoint_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"PlaceTrainConfig: {name} must be at least 1, got {getattr(self, name)}")
        if self.exclude_frames < 0 or not self.margin > 0 or not self.learning_rate > 0:
            raise ValueError("PlaceTrainConfig: exclude_frames must be >= 0, margin and learning_rate positive")
        if self.mining not in MINING_MODES:
            raise ValueError(f"PlaceTrainConfig: mining must be one of {MINING_MODES}, got {self.mining!r}")

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, values: dict) -> "PlaceTrainConfig":
        return cls(**dict(values, data=tuple(values["data"]), model=PlaceConfig.from_dict(values["model"])))


def _world_key(folder: str | Path) -> str:
    """Which world a sequence shows: its simulator world seed, or (real data) the folder itself."""
    info = Path(folder) / "sim.json"
    if info.is_file():
        try:
            seed = json.loads(info.read_text()).get("world_seed")
        except json.JSONDecodeError as err:
            raise ValueError(f"{info}: not valid JSON ({err})") from None
        if seed is not None:
            return f"sim-world-{int(seed)}"
    return f"folder-{Path(folder).resolve()}"


#: Distance between worlds in the neighbour search: frames of two worlds are never within it.
_WORLD_SEPARATION_M = 1.0e7


def _positions_in_world(poses: np.ndarray, world_from_origin: np.ndarray | None) -> np.ndarray:
    """``(N, 4, 4)`` ``origin_from_cam`` poses -> ``(N, 3)`` camera centres in the common world frame."""
    if world_from_origin is not None:
        poses = world_from_origin[None] @ poses
    return poses[:, :3, 3].copy()


class PlaceDataset:
    """Frames of several sequences, their positions, potential positives and negatives.

    Attributes: ``positions`` ``(N, 3)`` camera centres (common world frame), ``world_ids`` ``(N,)``
    the world each frame shows (see the module docstring), ``sequence_ids``
    ``(N,)`` and ``frame_ids`` ``(N,)`` of each global frame index, ``queries`` ``(Q,)`` global
    indices of frames with at least one positive and one negative, ``fallback_queries`` how many
    of them use the same-sequence fallback. :meth:`image` reads a frame as ``(3, H, W)`` float32
    in [0, 1] at the model size.
    """

    def __init__(self, folders: Sequence[str | Path], size: tuple[int, int], pos_radius_m: float = 6.0,
                 neg_radius_m: float = 25.0, exclude_frames: int = 10, fallback_min_m: float = 3.0) -> None:
        from dslam.data.kitti import KittiSequence

        self.sequences = []
        positions, sequence_ids, frame_ids, world_ids = [], [], [], []
        worlds: dict[str, int] = {}
        for number, folder in enumerate(folders):
            sequence = KittiSequence.open(folder, size=size, load_right=False)
            if sequence.poses is None:
                raise ValueError(f"{folder}: a place-training sequence needs positions (poses.txt)")
            self.sequences.append(sequence)
            positions.append(_positions_in_world(sequence.poses, sequence.world_from_origin))
            sequence_ids.append(np.full(len(sequence), number, dtype=np.int64))
            frame_ids.append(np.arange(len(sequence), dtype=np.int64))
            world_ids.append(np.full(len(sequence), worlds.setdefault(_world_key(folder), len(worlds)), np.int64))
        self.positions = np.concatenate(positions)
        self.world_ids = np.concatenate(world_ids)
        self.sequence_ids = np.concatenate(sequence_ids)
        self.frame_ids = np.concatenate(frame_ids)
        self.pos_radius_m, self.neg_radius_m = pos_radius_m, neg_radius_m
        self.exclude_frames, self.fallback_min_m = exclude_frames, fallback_min_m
        separated = self.positions + (self.world_ids[:, None] * _WORLD_SEPARATION_M) * np.array([1.0, 0.0, 0.0])
        tree = cKDTree(separated)
        near = tree.query_ball_point(separated, pos_radius_m, return_sorted=True)
        not_far = tree.query_ball_point(separated, neg_radius_m, return_sorted=True)
        count = len(self.positions)
        self._positives: list[np.ndarray] = []
        self._negatives: list[np.ndarray] = []
        fallback = 0
        for index in range(count):
            candidates = np.asarray(near[index], dtype=np.int64)
            same = self.sequence_ids[candidates] == self.sequence_ids[index]
            gap = np.abs(self.frame_ids[candidates] - self.frame_ids[index])
            positives = candidates[~same | (gap > exclude_frames)]
            if len(positives) == 0:
                distance = np.linalg.norm(self.positions[candidates] - self.positions[index], axis=1)
                positives = candidates[same & (distance >= fallback_min_m)]
                fallback += int(len(positives) > 0)
            mask = np.ones(count, dtype=bool)
            mask[not_far[index]] = False
            self._positives.append(positives)
            self._negatives.append(np.flatnonzero(mask))
        usable = [i for i in range(count) if len(self._positives[i]) and len(self._negatives[i])]
        self.queries = np.asarray(usable, dtype=np.int64)
        self.fallback_queries = sum(
            1 for i in usable
            if not np.any((self.sequence_ids[self._positives[i]] != self.sequence_ids[i])
                          | (np.abs(self.frame_ids[self._positives[i]] - self.frame_ids[i]) > exclude_frames))
        )
        if len(self.queries) == 0:
            raise ValueError(
                f"no frame of {[str(f) for f in folders]} has both a positive (within {pos_radius_m} m) and a "
                f"negative (beyond {neg_radius_m} m): the sequences are too short or never move far enough"
            )

    def __len__(self) -> int:
        return len(self.positions)

    def positives(self, index: int) -> np.ndarray:
        """Global indices of the potential positives of frame ``index`` (see the module docstring)."""
        return self._positives[index]

    def negatives(self, index: int) -> np.ndarray:
        """Global indices of the frames farther than ``neg_radius_m`` from frame ``index``."""
        return self._negatives[index]

    def image(self, index: int) -> torch.Tensor:
        """Frame ``index`` as ``(3, H, W)`` float32 in [0, 1] at the model size."""
        sequence = self.sequences[int(self.sequence_ids[index])]
        left = sequence.frame(int(self.frame_ids[index])).left
        return torch.from_numpy(np.ascontiguousarray(left.transpose(2, 0, 1))).float().div_(255.0)

    def images(self, indices: Sequence[int] | np.ndarray) -> torch.Tensor:
        """``(B, 3, H, W)`` float32 frames."""
        return torch.stack([self.image(int(i)) for i in indices])


def triplet_margin_loss(query: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor,
                        margin: float) -> dict[str, torch.Tensor]:
    """NetVLAD's triplet ranking loss on squared distances of unit vectors.

    ``query`` ``(B, F)``, ``positive`` ``(B, F)``, ``negatives`` ``(B, M, F)``. Returns ``total``
    (mean over queries of the sum over negatives of the hinge), ``d2_positive`` and
    ``d2_negative`` (mean squared distances) and ``active_fraction`` (triplets with a positive hinge).
    """
    d2_positive = (query - positive).pow(2).sum(dim=1)  # (B,)
    d2_negative = (query[:, None] - negatives).pow(2).sum(dim=2)  # (B, M)
    hinge = F.relu(d2_positive[:, None] + margin - d2_negative)
    return {
        "total": hinge.sum(dim=1).mean(),
        "d2_positive": d2_positive.mean().detach(),
        "d2_negative": d2_negative.mean().detach(),
        "active_fraction": (hinge > 0).float().mean().detach(),
    }


@dataclass(frozen=True)
class PlaceTrainResult:
    """What :func:`train_place` wrote: the run folder, the recognizer file, the step reached, the last loss."""

    run_dir: Path
    model_file: Path
    step: int
    final_loss: float


class PlaceTrainer:
    """Encoder + NetVLAD, the Adam optimiser, the descriptor cache and one training step."""

    def __init__(self, config: PlaceTrainConfig, dataset: PlaceDataset, initialise: bool = True) -> None:
        self.config, self.dataset = config, dataset
        make_deterministic(config.seed)
        self.encoder = ConvEncoder(config.model.encoder)
        if config.init_model is not None:
            self.vlad = NetVLAD(config.model.num_clusters, config.model.encoder.out_channels)
            if initialise:
                start = _initial_recognizer(config)
                self.encoder.load_state_dict(start.encoder.state_dict())
                self.vlad.load_state_dict(start.vlad.state_dict())
        elif initialise:
            rng = np.random.default_rng([config.seed, 1])
            count = min(config.init_images, len(dataset))
            picked = np.sort(rng.choice(len(dataset), count, replace=False))
            with torch.no_grad():
                features = torch.cat([self.encoder(self.dataset.images(picked[i : i + 8]))
                                      for i in range(0, count, 8)])
            self.vlad = NetVLAD.init_from_features(features, config.model.num_clusters, seed=config.seed)
        else:
            self.vlad = NetVLAD(config.model.num_clusters, config.model.encoder.out_channels)
        self.optimizer = torch.optim.Adam(list(self.encoder.parameters()) + list(self.vlad.parameters()),
                                          lr=config.learning_rate)
        self.step = 0
        self.cache: torch.Tensor | None = None
        self.cache_weights: dict | None = None

    def _model_state(self) -> dict:
        return {"encoder": {k: v.clone() for k, v in self.encoder.state_dict().items()},
                "vlad": {k: v.clone() for k, v in self.vlad.state_dict().items()}}

    @torch.no_grad()
    def descriptors(self, indices: np.ndarray, batch: int = 8) -> torch.Tensor:
        """``(len(indices), K*D)`` NetVLAD vectors of frames ``indices`` with the current weights."""
        return torch.cat([self.vlad(self.encoder(self.dataset.images(indices[i : i + batch])))
                          for i in range(0, len(indices), batch)])

    def refresh_cache(self) -> float:
        """Recompute the descriptors of every frame; returns the seconds it took."""
        tick = time.perf_counter()
        self.cache = self.descriptors(np.arange(len(self.dataset)))
        self.cache_weights = self._model_state()
        return time.perf_counter() - tick

    def cache_spread(self, pairs: int = 2000) -> float:
        """Mean squared distance between ``pairs`` seeded random pairs of cached descriptors (2 for
        unrelated unit vectors, 0 for a collapsed model)."""
        if self.cache is None:
            raise RuntimeError("cache_spread: the cache has not been computed")
        rng = np.random.default_rng([self.config.seed, self.step, 2])
        first, second = rng.integers(0, len(self.cache), (2, pairs))
        return float((self.cache[first] - self.cache[second]).pow(2).sum(dim=1).mean())

    def rebuild_cache(self, weights: dict) -> None:
        """The cache as computed with ``weights`` (a resumed run's last refresh), current weights kept."""
        current = self._model_state()
        self.encoder.load_state_dict(weights["encoder"])
        self.vlad.load_state_dict(weights["vlad"])
        self.refresh_cache()
        self.encoder.load_state_dict(current["encoder"])
        self.vlad.load_state_dict(current["vlad"])

    def mine(self, query: int) -> tuple[int, np.ndarray]:
        """``(best positive, (num_negatives,) hardest negatives)`` of global frame ``query`` from the cache."""
        config, cache = self.config, self.cache
        positives = self.dataset.positives(query)
        best = int(positives[torch.argmin((cache[positives] - cache[query]).pow(2).sum(dim=1))])
        negatives = self.dataset.negatives(query)
        rng = np.random.default_rng([config.seed, self.step, query])
        if len(negatives) > config.negative_pool:
            negatives = rng.choice(negatives, config.negative_pool, replace=False)
        distance = (cache[negatives] - cache[query]).pow(2).sum(dim=1)
        if config.mining == "semi-hard":
            beyond = float((cache[best] - cache[query]).pow(2).sum())
            # beyond the positive: nearest first; then those inside it, nearest to its distance first
            key = torch.where(distance > beyond, distance - beyond, 4.0 + (beyond - distance))
            picked = torch.argsort(key)[: config.num_negatives].numpy()
        else:
            picked = torch.argsort(distance)[: config.num_negatives].numpy()
        chosen = negatives[picked]
        if len(chosen) < config.num_negatives:  # fewer negatives than asked: repeat the hardest ones
            chosen = np.resize(chosen, config.num_negatives)
        return best, chosen

    def train_step(self) -> dict[str, float]:
        """One Adam step on ``batch_size`` queries of the step's seeded permutation; every loss term."""
        config = self.config
        _, slots = batch_indices(self.step, len(self.dataset.queries), config.batch_size, config.seed)
        queries = self.dataset.queries[slots]
        mined = [self.mine(int(q)) for q in queries]
        order = np.concatenate([[q, p, *n] for q, (p, n) in zip(queries, mined)])
        vectors = self.vlad(self.encoder(self.dataset.images(order)))
        vectors = vectors.view(len(queries), 2 + config.num_negatives, -1)
        terms = triplet_margin_loss(vectors[:, 0], vectors[:, 1], vectors[:, 2:], config.margin)
        self.optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        self.optimizer.step()
        self.step += 1
        return {key: float(value.detach()) for key, value in terms.items()}

    def state(self) -> dict:
        return {
            "format": PLACE_CHECKPOINT_FORMAT,
            "config": self.config.to_dict(),
            "step": self.step,
            "encoder": self.encoder.state_dict(),
            "vlad": self.vlad.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "cache_weights": self.cache_weights,
            "rng": rng_state(),
        }

    def load_state(self, checkpoint: dict) -> None:
        self.encoder.load_state_dict(checkpoint["encoder"])
        self.vlad.load_state_dict(checkpoint["vlad"])
        self.optimizer.load_state_dict(checkpoint["optimizer"])
        self.step = int(checkpoint["step"])
        set_rng_state(checkpoint["rng"])
        if checkpoint["cache_weights"] is not None and self.step % self.config.refresh_every != 0:
            self.rebuild_cache(checkpoint["cache_weights"])

    @torch.no_grad()
    def recognizer(self) -> PlaceRecognizer:
        """The trained encoder and VLAD layer with PCA whitening fitted on every training frame's vector."""
        pca = None
        if self.config.model.dim is not None:
            vectors = self.descriptors(np.arange(len(self.dataset)))
            model = self.config.model
            pca = PCAWhitening.fit(vectors, model.dim, model.pca_eps, model.pca_power, model.pca_eps_relative)
        return PlaceRecognizer(self.config.model, self.encoder, self.vlad, pca).eval()


def _initial_recognizer(config: PlaceTrainConfig) -> PlaceRecognizer:
    """The recognizer of ``config.init_model``, checked against ``config.model`` (encoder, size, K)."""
    start = PlaceRecognizer.load(config.init_model)
    ours, theirs = config.model, start.config
    differs = [name for name in ("encoder", "height", "width", "num_clusters")
               if getattr(ours, name) != getattr(theirs, name)]
    if differs:
        raise ValueError(f"{config.init_model}: cannot start this run from it, its {', '.join(differs)} "
                         f"differ from the run's model")
    return start


def _load_place_checkpoint(path: Path) -> dict:
    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle, zip and runtime errors for files that are not checkpoints
        raise ValueError(f"{path}: not a readable torch checkpoint ({type(err).__name__}: {err})") from None
    if not isinstance(content, dict) or content.get("format") != PLACE_CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a dslam place-training checkpoint (format {PLACE_CHECKPOINT_FORMAT})")
    return content


def _truncate_log(path: Path, last_step: int) -> None:
    """Keep step records up to ``last_step`` and refresh records before it (a resume redoes the rest)."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        record = json.loads(line) if line else None
        if record is None:
            continue
        limit = last_step if record.get("event") is None else last_step - 1
        if record.get("step", 0) <= limit:
            kept.append(line)
    path.write_text("".join(line + "\n" for line in kept))


def _check_resumable(run_dir: Path, config: PlaceTrainConfig) -> None:
    stored_path = run_dir / "config.json"
    if not stored_path.is_file():
        return
    stored = PlaceTrainConfig.from_dict(json.loads(stored_path.read_text())).to_dict()
    free = ("steps", "num_threads")
    changed = sorted(k for k, v in stored.items() if k not in free and config.to_dict()[k] != v)
    if changed:
        raise ValueError(f"{stored_path}: this run folder was started with another configuration (differs in "
                         f"{changed}); only the steps and the thread count may change on resume")


def _save_checkpoint(trainer: PlaceTrainer, folder: Path, keep: int) -> Path:
    path = folder / f"step_{trainer.step:07d}.pt"
    partial = path.with_suffix(".pt.partial")
    torch.save(trainer.state(), partial)
    partial.replace(path)
    for old in sorted(folder.glob("step_*.pt"))[:-keep]:
        old.unlink()
    return path


def train_place(config: PlaceTrainConfig, run_dir: str | Path, resume: bool = False,
                command: Sequence[str] | None = None, progress: bool = True) -> PlaceTrainResult:
    """Train ``config`` in ``run_dir`` (files: module docstring) and save the recognizer with PCA.

    Test-route folders are refused (:func:`dslam.train.recipes.check_training_folder`).
    ``resume=True`` continues from the latest checkpoint (``steps`` and ``num_threads`` may
    change); a folder that already holds a run is refused otherwise.
    """
    from tqdm import tqdm

    from dslam.train.recipes import check_training_folder

    for folder in config.data:
        check_training_folder(folder)
    run_dir = Path(run_dir)
    checkpoints, log_path = run_dir / "checkpoints", run_dir / "log.jsonl"
    previous = latest_checkpoint(run_dir)
    if resume:
        _check_resumable(run_dir, config)
    elif previous is not None or (run_dir / "config.json").is_file():
        raise ValueError(f"{run_dir}: already holds a training run (resume it, or choose a new run folder)")
    checkpoints.mkdir(parents=True, exist_ok=True)
    command_line = " ".join(command if command is not None else sys.argv)

    threads = torch.get_num_threads()
    torch.set_num_threads(config.num_threads)
    try:
        dataset = PlaceDataset(config.data, (config.model.width, config.model.height), config.pos_radius_m,
                               config.neg_radius_m, config.exclude_frames, config.fallback_min_m)
        resuming = resume and previous is not None
        trainer = PlaceTrainer(config, dataset, initialise=not resuming)
        if resuming:
            trainer.load_state(_load_place_checkpoint(previous))
            _truncate_log(log_path, trainer.step)
        (run_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
        stamp = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        with (run_dir / "command.txt").open("a") as handle:
            handle.write(f"{stamp} {command_line}\n")
        append_jsonl(run_dir / "git.txt", {"time": stamp, "start_step": trainer.step, **git_state()})

        terms: dict[str, float] = {}
        bar = tqdm(total=config.steps, initial=trainer.step, disable=not progress, unit="step",
                   desc="netvlad", dynamic_ncols=True)
        with bar:
            while trainer.step < config.steps:
                if trainer.step % config.refresh_every == 0 or trainer.cache is None:
                    seconds = trainer.refresh_cache()
                    append_jsonl(log_path, {"step": trainer.step, "event": "cache_refresh", "frames": len(dataset),
                                             "seconds": seconds, "cache_spread": trainer.cache_spread()})
                tick = time.perf_counter()
                terms = trainer.train_step()
                append_jsonl(log_path, {"step": trainer.step, "s_per_step": time.perf_counter() - tick, **terms})
                bar.update(1)
                bar.set_postfix({"L": f"{terms['total']:.4g}", "act": f"{terms['active_fraction']:.2f}"},
                                refresh=False)
                if trainer.step % config.checkpoint_every == 0 or trainer.step == config.steps:
                    _save_checkpoint(trainer, checkpoints, config.keep_checkpoints)
        if not terms and log_path.is_file():  # nothing left to train: report the logged last loss
            steps_logged = [json.loads(line) for line in log_path.read_text().splitlines() if line]
            terms = next((r for r in reversed(steps_logged) if "total" in r), {})
        final_loss = float(terms.get("total", float("nan")))
        recognizer = trainer.recognizer()
        card = {"command": command_line, "data": list(config.data), "steps": trainer.step, "seed": config.seed,
                "final_loss": final_loss, "queries": len(dataset.queries), "frames": len(dataset),
                "fallback_queries": dataset.fallback_queries, "train_config": config.to_dict(), **git_state()}
        model_file = recognizer.save(run_dir / "netvlad.pt", card)
        return PlaceTrainResult(run_dir, model_file, trainer.step, final_loss)
    finally:
        torch.set_num_threads(threads)



# --- PCA whitening refit (``dslam train place-pca``) ---------------------------------------------


@dataclass(frozen=True)
class WhiteningVariant:
    """One whitening choice of :class:`~dslam.models.netvlad.PCAWhitening`: ``power`` (1 full,
    0.5 partial, 0 plain PCA, above 1 over-whitening) and ``eps_relative`` (regulariser as a
    fraction of the largest training variance). The absolute ``eps`` stays the model's.
    ``learned_rank > 0``: learned whitening instead (:meth:`PCAWhitening.learned`, from matching
    training pairs) in that many principal directions, with ``learned_shrink``; ``power`` and
    ``eps_relative`` are then unused (kept at 1 and 0)."""

    power: float = 1.0
    eps_relative: float = 0.0
    learned_rank: int = 0
    learned_shrink: float = 0.0

    @property
    def learned(self) -> bool:
        return self.learned_rank > 0

    @property
    def label(self) -> str:
        if self.learned:
            return f"learned, rank {self.learned_rank}, shrink {self.learned_shrink:g}"
        return f"power {self.power:g}, eps_rel {self.eps_relative:g}"

    def layer(self, basis: PCABasis, dim: int, eps: float, train: np.ndarray | None = None,
              pairs: np.ndarray | None = None) -> PCAWhitening:
        """This variant's layer at ``dim`` from ``basis`` (learned ones also need the training
        vectors ``train`` the basis was fitted on and their matching ``pairs``)."""
        if not self.learned:
            return PCAWhitening.from_basis(basis, dim, eps, self.power, self.eps_relative)
        if train is None or pairs is None:
            raise ValueError(f"{self.label}: learned whitening needs the training vectors and their matching pairs")
        return PCAWhitening.learned(basis, train, pairs, dim, self.learned_rank, self.learned_shrink, eps)


def whitening_grid(powers: Sequence[float], eps_relative: Sequence[float]) -> tuple[WhiteningVariant, ...]:
    """Every ``(power, eps_relative)`` pair, in the given order; plain PCA (``power = 0``), on which
    the regulariser has no effect, only once (with ``eps_relative = 0``)."""
    variants: list[WhiteningVariant] = []
    for power in powers:
        for eps in ([0.0] if power == 0 else eps_relative):
            variant = WhiteningVariant(float(power), float(eps))
            if variant not in variants:
                variants.append(variant)
    if not variants:
        raise ValueError("whitening_grid: no power or no eps_relative given")
    return tuple(variants)


def learned_grid(ranks: Sequence[int], shrinks: Sequence[float]) -> tuple[WhiteningVariant, ...]:
    """Every learned-whitening ``(rank, shrink)`` pair, in the given order (empty when either is)."""
    return tuple(WhiteningVariant(learned_rank=int(r), learned_shrink=float(k)) for r in ranks for k in shrinks)


#: The grid ``dslam train place-pca`` compares by default: PCA whitening variants, then learned whitening.
DEFAULT_WHITENING_GRID = (whitening_grid((2.0, 1.5, 1.25, 1.0, 0.75, 0.5, 0.25, 0.0), (0.0, 1e-3, 1e-2, 1e-1))
                          + learned_grid((256, 384, 512), (0.03, 0.1, 0.3)))


def _recognizer_fingerprint(recognizer: PlaceRecognizer) -> str:
    """Which encoder + VLAD weights (and input size) a cached vector file was computed with."""
    import hashlib

    from dslam.runtime.models import weights_fingerprint

    text = f"{weights_fingerprint(recognizer.encoder)}:{weights_fingerprint(recognizer.vlad)}:{recognizer.input_size}"
    return hashlib.sha256(text.encode()).hexdigest()


def sequence_vlad_vectors(recognizer: PlaceRecognizer, folder: str | Path, every: int = 1, batch: int = 8,
                          cache_dir: str | Path | None = None, progress: bool = False,
                          runner=None) -> tuple[np.ndarray, np.ndarray]:
    """Raw (L2-normalised, before PCA) VLAD vectors of left frames ``0, every, 2 every, ...`` of ``folder``.

    Returns ``(M, K*D)`` float32 vectors and ``(M,)`` int64 frame indices. With ``cache_dir``, the
    result is kept as ``CACHE/<name>.npy`` + ``<name>.frames.npy`` + ``<name>.json``, where the
    name holds the folder's name, a hash of its absolute path, ``every`` and a hash of the
    recognizer's encoder + VLAD weights, so a file is reused only for the same weights (the PCA
    does not enter). A cached stride that divides ``every`` serves it too (every 6 from every 2
    or 3): its rows are subsampled, nothing is recomputed.

    ``runner``: an ONNX Runtime encoder (:func:`dslam.runtime.models.load_place_runner`, e.g. the
    int8 one the robots run) computes the local features instead of the recognizer's float CNN;
    the cache name then also holds a hash of the ONNX file, so float and int8 vectors never mix.
    """
    import hashlib

    from dslam.data.kitti import KittiSequence

    if every < 1 or batch < 1:
        raise ValueError(f"sequence_vlad_vectors: every and batch must be >= 1, got every={every}, batch={batch}")
    folder = Path(folder)
    weights = _recognizer_fingerprint(recognizer)
    if runner is not None:
        onnx_digest = hashlib.sha256(Path(runner.source).read_bytes()).hexdigest()
        weights = hashlib.sha256(f"{weights}:onnx:{onnx_digest}".encode()).hexdigest()
    stem = None
    if cache_dir is not None:
        where = hashlib.sha256(str(folder.resolve()).encode()).hexdigest()[:8]
        def cached(stride: int) -> Path:
            return Path(cache_dir) / f"{folder.name}_{where}_every{stride}_{weights[:12]}"

        stem = cached(every)
        vectors_path, frames_path = stem.with_name(stem.name + ".npy"), stem.with_name(stem.name + ".frames.npy")
        for stride in sorted((d for d in range(1, every + 1) if every % d == 0), reverse=True):
            found = cached(stride)
            found_vectors, found_frames = found.with_name(found.name + ".npy"), found.with_name(found.name + ".frames.npy")
            if found_vectors.is_file() and found_frames.is_file():
                step = every // stride
                return np.load(found_vectors)[::step].copy(), np.load(found_frames)[::step].copy()
    sequence = KittiSequence.open(folder, size=recognizer.input_size, load_right=False)
    frames = np.arange(0, len(sequence), every, dtype=np.int64)
    vectors = np.empty((len(frames), recognizer.vlad.output_dim), dtype=np.float32)
    starts = range(0, len(frames), batch)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc=f"vlad {folder.name}", unit="batch", dynamic_ncols=True)
    with torch.inference_mode():
        for start in starts:
            chunk = frames[start : start + batch]
            images = np.stack([sequence.frame(int(f)).left for f in chunk])
            if runner is not None:
                features = torch.from_numpy(np.ascontiguousarray(runner(images), dtype=np.float32))
            else:
                features = recognizer.cnn(torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0))
            vectors[start : start + len(chunk)] = recognizer.vlad_vectors(features).numpy()
    if stem is not None:
        stem.parent.mkdir(parents=True, exist_ok=True)
        for path, array in ((vectors_path, vectors), (frames_path, frames)):
            partial = path.with_name(path.name + ".partial.npy")
            np.save(partial, array)
            partial.replace(path)
        info = {"folder": str(folder.resolve()), "every": every, "frames": int(len(frames)),
                "weights_sha256": weights, "shape": list(vectors.shape),
                "encoder": "torch float" if runner is None else f"ONNX Runtime {runner.source}"}
        stem.with_name(stem.name + ".json").write_text(json.dumps(info, indent=2) + "\n")
    return vectors, frames


@dataclass(frozen=True, eq=False)
class PlaceValidationSet:
    """Held-out sequences pooled into one loop-closure evaluation (:mod:`dslam.eval.place`).

    ``vectors`` ``(M, K*D)`` raw VLAD vectors; ``frames`` ``(M,)`` pooled frame numbers: sequence
    ``k``'s frame ``i`` becomes ``offset_k + i``, the offsets leaving a gap of more than
    ``exclude_frames`` between sequences, so the exclusion window never hides another sequence and
    a later robot's frames are queries against the earlier robots'. ``truth``: pairs whose camera
    centres (common world frame; sequences of different worlds never match) lie within
    ``radius_m``. ``sequences``: the folders, in pooling order.
    """

    vectors: np.ndarray
    frames: np.ndarray
    truth: "LoopGroundTruth"
    exclude_frames: int
    sequences: tuple[str, ...]


def place_validation_set(recognizer: PlaceRecognizer, folders: Sequence[str | Path], every: int = 1,
                         radius_m: float = 6.0, exclude_frames: int = 50, cache_dir: str | Path | None = None,
                         progress: bool = False) -> PlaceValidationSet:
    """VLAD vectors and position ground truth of ``folders`` (see :class:`PlaceValidationSet`)."""
    from dslam.data.kitti import KittiSequence
    from dslam.eval.place import LoopGroundTruth, loop_ground_truth_from_positions

    if not folders:
        raise ValueError("place_validation_set: no validation sequences given")
    worlds: dict[str, int] = {}
    vectors, frames, positions = [], [], []
    offset = 0
    for folder in folders:
        sequence = KittiSequence.open(folder, size=recognizer.input_size, load_right=False)
        if sequence.poses is None:
            raise ValueError(f"{folder}: a validation sequence needs positions (poses.txt)")
        world = worlds.setdefault(_world_key(folder), len(worlds))
        found, described = sequence_vlad_vectors(recognizer, folder, every, cache_dir=cache_dir, progress=progress)
        centres = _positions_in_world(sequence.poses, sequence.world_from_origin)[described]
        positions.append(centres + np.array([world * _WORLD_SEPARATION_M, 0.0, 0.0]))
        vectors.append(found)
        frames.append(described + offset)
        offset += len(sequence) + exclude_frames + 1
    pooled = np.concatenate(frames)
    rows = loop_ground_truth_from_positions(np.concatenate(positions), radius_m=radius_m)
    truth = LoopGroundTruth.from_pairs(pooled[rows.pairs], f"positions within {radius_m:g} m (world frame)")
    return PlaceValidationSet(np.concatenate(vectors), pooled, truth, exclude_frames, tuple(str(f) for f in folders))


@dataclass(frozen=True)
class WhiteningScore:
    """Validation figures of one whitening variant at ``dim``. ``kind``: ``"refit"`` (a variant
    fitted on the training frames), ``"input"`` (the input model's own PCA, unchanged) or ``"raw"``
    (the raw VLAD vectors, no PCA; ``variant`` ``None``)."""

    variant: WhiteningVariant | None
    dim: int
    auc: float
    recall_at_100_precision: float
    max_f1: float
    recall_at_1: float
    kind: str = "refit"

    @property
    def label(self) -> str:
        if self.kind == "raw":
            return "raw VLAD"
        return f"{self.variant.label}" + (" (input model's PCA)" if self.kind == "input" else "")

    def to_dict(self) -> dict:
        variant = None if self.variant is None else asdict(self.variant)
        return {"kind": self.kind, "variant": variant, "dim": self.dim, "auc": self.auc,
                "recall_at_100_precision": self.recall_at_100_precision, "max_f1": self.max_f1,
                "recall_at_1": self.recall_at_1}


def score_whitening(basis: PCABasis, validation: PlaceValidationSet, variants: Sequence[WhiteningVariant],
                    dims: Sequence[int], eps: float = 1e-9, raw: bool = True, train: np.ndarray | None = None,
                    pairs: np.ndarray | None = None) -> list[WhiteningScore]:
    """Loop-closure figures on ``validation`` of every variant at every ``dim`` (cosine, the set's
    exclusion window), PCA from ``basis``; with ``raw``, also the raw VLAD vectors first. Learned
    variants need ``train`` and ``pairs`` (:meth:`WhiteningVariant.layer`) and are scored only at
    the dims their rank covers."""
    scores = [score_codes(validation.vectors, validation, None, "raw")] if raw else []
    inputs = torch.from_numpy(validation.vectors)
    for dim in dims:
        for variant in variants:
            if variant.learned and not dim <= variant.learned_rank <= basis.rank:
                continue
            pca = variant.layer(basis, dim, eps, train, pairs)
            with torch.inference_mode():
                scores.append(score_codes(pca(inputs).numpy(), validation, variant))
    return scores


def matching_pairs(positions: np.ndarray, radius_m: float) -> np.ndarray:
    """``(M, 2)`` row pairs ``i < j`` of ``(N, 3)`` positions closer than ``radius_m`` (the same place)."""
    return cKDTree(positions).query_pairs(radius_m, output_type="ndarray").astype(np.int64).reshape(-1, 2)


def training_positions(folder: str | Path, frames: np.ndarray, world: int) -> np.ndarray:
    """``(len(frames), 3)`` camera centres of ``frames`` of ``folder`` in the common world frame,
    moved ``world`` world separations apart (frames of different worlds never match)."""
    from dslam.data.kitti import KittiSequence

    sequence = KittiSequence.open(folder, load_right=False)
    if sequence.poses is None:
        raise ValueError(f"{folder}: learned whitening needs positions (poses.txt)")
    centres = _positions_in_world(sequence.poses, sequence.world_from_origin)[frames]
    return centres + np.array([world * _WORLD_SEPARATION_M, 0.0, 0.0])


def score_codes(codes: np.ndarray, validation: PlaceValidationSet, variant: WhiteningVariant | None,
                kind: str = "refit") -> WhiteningScore:
    """The :class:`WhiteningScore` of ``(M, dim)`` codes of ``validation``'s frames (cosine)."""
    from dslam.eval.place import evaluate_place_recognition

    result = evaluate_place_recognition(codes, validation.frames, validation.truth, validation.exclude_frames)
    return WhiteningScore(variant, codes.shape[1], result.auc, result.recall_at_100_precision, result.max_f1,
                          result.recall_at_1, kind)


@dataclass(frozen=True)
class PcaRefitConfig:
    """What :func:`refit_place_pca` does.

    ``model``: the recognizer ``.pt`` whose encoder and VLAD layer are kept. ``data``: training
    sequence folders (test routes and test worlds refused), every ``every``-th frame. ``validation``:
    held-out folders (not test routes, not among ``data``, in worlds of their own), every
    ``validation_every``-th frame, scored with position ground truth within ``radius_m`` and an
    exclusion window of ``exclude_frames``. ``variants``: the whitening choices compared; the one
    with the best validation AUC at the model's ``dim`` is fitted (ties: recall at 100 %
    precision, then the earlier in the list). ``reference_dims``: further code lengths scored for
    comparison only (e.g. the paper's 4096; skipped when there are not more training vectors than
    that). ``cache_dir``: where VLAD vectors are kept between
    runs (:func:`sequence_vlad_vectors`). ``num_threads``: torch threads.
    """

    model: str
    data: tuple[str, ...]
    validation: tuple[str, ...]
    every: int = 1
    validation_every: int = 1
    variants: tuple[WhiteningVariant, ...] = DEFAULT_WHITENING_GRID
    reference_dims: tuple[int, ...] = (4096,)
    radius_m: float = 6.0
    exclude_frames: int = 50
    cache_dir: str | None = None
    num_threads: int = 1

    def __post_init__(self) -> None:
        if not self.data or not self.validation:
            raise ValueError("PcaRefitConfig: give training (data) and validation sequences")
        if not self.variants:
            raise ValueError("PcaRefitConfig: no whitening variant to compare")
        for name in ("every", "validation_every", "num_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"PcaRefitConfig: {name} must be at least 1, got {getattr(self, name)}")
        if not self.radius_m > 0 or self.exclude_frames < 0:
            raise ValueError(f"PcaRefitConfig: radius_m must be positive and exclude_frames >= 0, got "
                             f"{self.radius_m}, {self.exclude_frames}")
        shared = sorted({str(Path(f).resolve()) for f in self.data} & {str(Path(f).resolve()) for f in self.validation})
        if shared:
            raise ValueError(f"PcaRefitConfig: {shared} are both training and validation sequences")

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))


@dataclass(frozen=True)
class PcaRefitResult:
    """What :func:`refit_place_pca` wrote and measured: the model file, the variant chosen for the
    model's code length ``dim``, every validation score (raw VLAD first, then the input model's
    own PCA, then the refitted variants), the numbers of training and validation vectors, the
    number of matching training pairs learned whitening used, and the variants that could not be
    fitted (a learned rank above the training vectors' rank, or no matching pair)."""

    model_file: Path
    chosen: WhiteningVariant
    dim: int
    scores: list[WhiteningScore]
    train_frames: int
    validation_frames: int
    matching_pairs: int = 0
    skipped: tuple[WhiteningVariant, ...] = ()


def _refit_card(old: dict, entry: dict) -> dict:
    """The recognizer card after a refit: training provenance kept, the stale metrics moved into
    the history entry, ``pca`` describing the new fit, ``history`` a list ending with ``entry``."""
    card = {k: v for k, v in old.items() if k not in ("metrics", "history", "pca")}
    history = old.get("history", [])
    history = list(history) if isinstance(history, list) else [history]
    if "metrics" in old:
        entry = dict(entry, metrics_before=old["metrics"])
    card["history"] = history + [entry]
    card["pca"] = {k: entry[k] for k in ("command", "data", "every", "train_frames", "variant", "eps", "time")}
    return card


def refit_place_pca(config: PcaRefitConfig, out: str | Path, command: Sequence[str] | None = None,
                    progress: bool = False) -> PcaRefitResult:
    """Refit the PCA whitening of a trained recognizer, choosing the variant on validation data.

    VLAD vectors of the training frames (one :class:`~dslam.models.netvlad.PCABasis`) and of the
    validation frames are computed once (cached with ``config.cache_dir``); every variant is scored
    (:func:`score_whitening`), the best at the model's ``dim`` (see :class:`PcaRefitConfig`) is
    fitted on the training frames, and the recognizer -- same encoder and VLAD weights, config with
    the new ``pca_power`` / ``pca_eps_relative`` (or ``pca_learned_rank`` / ``pca_learned_shrink``
    for learned whitening, whose matching pairs are training frames within ``radius_m`` of each
    other in the world frame) -- is saved to ``out`` (``.pt``, may be the input
    file) with its card: the input's card (``.json`` beside the model) plus a ``history`` entry
    (command, commit, data, frames, variant, the whole validation table) and a ``pca`` summary.
    """
    from dataclasses import replace

    from dslam.train.recipes import check_training_folder

    for folder in (*config.data, *config.validation):
        check_training_folder(folder)
    model_path = Path(config.model)
    recognizer = PlaceRecognizer.load(model_path)
    model = recognizer.config
    if model.dim is None:
        raise ValueError(f"{model_path}: the recognizer has no PCA (dim=None), nothing to refit")
    train_worlds = {_world_key(f) for f in config.data}
    mixed = sorted(str(f) for f in config.validation if _world_key(f) in train_worlds)
    if mixed:
        raise ValueError(f"validation sequences {mixed} show a training world: validate in worlds of their own")
    old_card_path = model_path.with_suffix(".json")
    old_card = json.loads(old_card_path.read_text()) if old_card_path.is_file() else {}
    command_line = " ".join(command if command is not None else sys.argv)

    threads = torch.get_num_threads()
    torch.set_num_threads(config.num_threads)
    try:
        vectors, positions, worlds = [], [], {}
        for folder in config.data:
            found, frames = sequence_vlad_vectors(recognizer, folder, config.every, cache_dir=config.cache_dir,
                                                  progress=progress)
            vectors.append(found)
            positions.append(training_positions(folder, frames, worlds.setdefault(_world_key(folder), len(worlds))))
        train = np.concatenate(vectors)
        del vectors
        pairs = matching_pairs(np.concatenate(positions), config.radius_m)
        validation = place_validation_set(recognizer, config.validation, config.validation_every, config.radius_m,
                                          config.exclude_frames, config.cache_dir, progress)
        capacity = min(len(train) - 1, train.shape[1])
        dims = [model.dim] + [d for d in config.reference_dims if d != model.dim and d < min(len(train), train.shape[1])]
        variants = [v for v in config.variants if not v.learned or (v.learned_rank <= capacity and len(pairs))]
        skipped = [v for v in config.variants if v not in variants]
        if not variants:
            raise ValueError(f"no whitening variant can be fitted on {len(train)} training vectors and "
                             f"{len(pairs)} matching pairs")
        ranks = [v.learned_rank for v in variants if v.learned]
        basis = PCABasis.fit(torch.from_numpy(train), max(dims + ranks))
        scores = score_whitening(basis, validation, variants, dims, model.pca_eps, train=train, pairs=pairs)
        with torch.inference_mode():
            current = recognizer.pca(torch.from_numpy(validation.vectors)).numpy()
        previous = WhiteningVariant(model.pca_power, model.pca_eps_relative, model.pca_learned_rank,
                                    model.pca_learned_shrink)
        scores.insert(1, score_codes(current, validation, previous, "input"))
        candidates = [s for s in scores if s.kind == "refit" and s.dim == model.dim]
        best = max(candidates, key=lambda s: (s.auc, s.recall_at_100_precision, -candidates.index(s)))
        chosen = best.variant
        pca = chosen.layer(basis, model.dim, model.pca_eps, train, pairs)
        del train
        new_config = replace(model, pca_power=chosen.power, pca_eps_relative=chosen.eps_relative,
                             pca_learned_rank=chosen.learned_rank, pca_learned_shrink=chosen.learned_shrink)
        refitted = PlaceRecognizer(new_config, recognizer.encoder, recognizer.vlad, pca).eval()
        stamp = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        entry = {
            "what": "projection (PCA or learned whitening) refitted on training frames; encoder and VLAD layer unchanged",
            "time": stamp, "command": command_line, **git_state(),
            "source_model": str(model_path), "data": list(config.data), "every": config.every,
            "train_frames": basis.count, "variant": asdict(chosen), "eps": model.pca_eps,
            "matching_pairs": {"count": int(len(pairs)), "radius_m": config.radius_m,
                               "what": "training frames within radius_m (world frame): learned whitening's pairs"},
            "skipped_variants": [asdict(v) for v in skipped],
            "previous_variant": {"pca_power": model.pca_power, "pca_eps_relative": model.pca_eps_relative,
                                 "pca_eps": model.pca_eps, "pca_learned_rank": model.pca_learned_rank,
                                 "pca_learned_shrink": model.pca_learned_shrink},
            "validation": {"sequences": list(validation.sequences), "every": config.validation_every,
                           "frames": int(len(validation.frames)), "ground_truth": validation.truth.source,
                           "exclude_frames": config.exclude_frames, "selection": "best AUC at the model's dim",
                           "scores": [s.to_dict() for s in scores]},
        }
        model_file = refitted.save(out, _refit_card(old_card, entry))
        return PcaRefitResult(model_file, chosen, model.dim, scores, basis.count, int(len(validation.frames)),
                              int(len(pairs)), tuple(skipped))
    finally:
        torch.set_num_threads(threads)
