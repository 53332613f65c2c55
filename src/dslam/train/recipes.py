"""Named training recipes: the simulated data a model is trained on and the config of each stage.

A :class:`Recipe` lists the sequences to render (:class:`SimSequence`: a KITTI route or a
street-grid robot, in a seeded world), the held-out validation sequences, and one
:class:`StageRecipe` per training stage. :func:`render_training_data` renders what is missing
into a data folder and returns the folders (hloc style: finished sequences are skipped);
:meth:`Recipe.stage_config` gives the :class:`~dslam.train.trainer.TrainConfig` of a stage.

Test data never enters training
-------------------------------
KITTI routes 00, 05, 09 and 10 (:data:`TEST_ROUTES`) are the evaluation routes of this project
(00 and 05 carry the real loop-closure ground truth). No recipe may render them for training, in
any world: :class:`SimSequence` refuses them, :func:`render_training_data` checks again, and the
trainer refuses any data folder whose ``sim.json`` says it was rendered from one
(:func:`check_training_folder`). Training worlds use seeds from :data:`MIN_TRAINING_WORLD_SEED`
up; evaluation and demo worlds use seeds below it, so a test city is never a training city either.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

from dslam.train.losses import LossWeights
from dslam.train.trainer import TrainConfig

__all__ = [
    "MIN_TRAINING_WORLD_SEED",
    "RECIPES",
    "TEST_ROUTES",
    "Recipe",
    "SimSequence",
    "StageRecipe",
    "TestRouteError",
    "check_training_folder",
    "check_training_route",
    "get_recipe",
    "render_training_data",
    "train_recipe",
]

#: KITTI odometry routes kept for evaluation: never rendered for training, in any world.
TEST_ROUTES = frozenset({"00", "05", "09", "10"})
#: Training worlds take seeds from here up; evaluation and demo worlds stay below.
MIN_TRAINING_WORLD_SEED = 1000


class TestRouteError(ValueError):
    """A test route (or a test world seed) was about to enter training."""

    __test__ = False  # not a pytest test class, despite the name


def check_training_route(route: str, world_seed: int | None = None) -> None:
    """Raise :class:`TestRouteError` when ``route`` (``"07"``, ``"kitti:07"``, ``"07.txt"``) is a
    test route, or ``world_seed`` is below :data:`MIN_TRAINING_WORLD_SEED`."""
    name = Path(str(route).removeprefix("kitti:")).stem
    if name in TEST_ROUTES:
        raise TestRouteError(
            f"KITTI route {name} is a test route ({', '.join(sorted(TEST_ROUTES))}): it never enters training"
        )
    if world_seed is not None and world_seed < MIN_TRAINING_WORLD_SEED:
        raise TestRouteError(
            f"world seed {world_seed} is below {MIN_TRAINING_WORLD_SEED}: seeds below it are kept for evaluation worlds"
        )


def check_training_folder(folder: str | Path) -> None:
    """Refuse a data folder rendered from a test route (read from its ``sim.json``, when present).

    Real KITTI folders named ``00``, ``05``, ``09`` or ``10`` are refused too.
    """
    folder = Path(folder)
    info_path = folder / "sim.json"
    if info_path.is_file():
        try:
            info = json.loads(info_path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{info_path}: not valid JSON ({err})") from None
        source = str(info.get("source", ""))
        if source and source != "grid":
            try:
                check_training_route(Path(source).stem)
            except TestRouteError as err:
                raise TestRouteError(f"{folder}: rendered from {source}: {err}") from None
        return
    try:
        check_training_route(folder.name)
    except TestRouteError as err:
        raise TestRouteError(f"{folder}: {err}") from None


@dataclass(frozen=True)
class SimSequence:
    """One simulated sequence to render.

    ``name``: folder name in the data folder. ``route``: ``"kitti:NN"`` (poses from
    ``shared_data_dir()/kitti_odometry_poses/NN.txt``) or ``"grid"``. ``world_seed``: seed of
    the city (:func:`dslam.sim.build_world`), at least :data:`MIN_TRAINING_WORLD_SEED`.
    ``frames``: ``(start, stop)`` of the route, or ``None`` for all of it. Grid routes:
    ``grid_seed``, ``grid_robots`` robots of ``grid_frames`` frames sharing ``grid_overlap`` of
    their paths; this sequence is robot ``grid_robot`` (the world is built around all of them).
    """

    name: str
    route: str
    world_seed: int
    frames: tuple[int, int] | None = None
    grid_seed: int = 0
    grid_robots: int = 1
    grid_robot: int = 0
    grid_frames: int = 600
    grid_overlap: float = 0.3

    def __post_init__(self) -> None:
        if self.route != "grid" and not self.route.startswith("kitti:"):
            raise ValueError(f"SimSequence {self.name}: route must be 'kitti:NN' or 'grid', got {self.route!r}")
        check_training_route(self.route, self.world_seed)
        if not 0 <= self.grid_robot < self.grid_robots:
            raise ValueError(f"SimSequence {self.name}: grid_robot {self.grid_robot} of {self.grid_robots} robots")


@dataclass(frozen=True)
class StageRecipe:
    """The parts of a :class:`TrainConfig` a recipe fixes for one stage (see its fields).

    ``stage`` is the kind of training (1, 2 or 3, :class:`~dslam.train.trainer.Stage`); a
    recipe's parts after its third are further stage-3 runs that continue from the one before.
    ``extra_train``: sequences this stage trains on in addition to the recipe's ``train``.
    """

    stage: int
    steps: int
    depth_size: tuple[int, int] = (608, 160)
    pose_size: tuple[int, int] = (608, 160)
    batch_size: int = 4
    learning_rate: float = 1e-4
    weights: LossWeights = LossWeights()
    num_scales: int = 4
    strides: tuple[int, ...] = (1,)
    channels_last: bool = True
    checkpoint_every: int = 500
    validate_every: int = 1000
    pose_rotation_scale: float = 1.0
    reverse_pairs: float = 0.0
    learning_rate_final: float | None = None
    validation_frames: int = 200
    extra_train: tuple[SimSequence, ...] = ()


@dataclass(frozen=True)
class Recipe:
    """A named way to train the shipped model.

    ``train``: sequences the losses see. ``validation``: held-out sequences (other routes and
    worlds) for the periodic validation. ``stages``: stage 1, 2, 3 in order, then optionally
    further parts (run folders ``stage4``, ``stage5``, ...), each a stage-3 continuation or a
    stage-1 part that trains the depth net alone. ``size``:
    ``(width, height)`` of the rendering. ``seed``: training seed of every stage.
    """

    name: str
    description: str
    train: tuple[SimSequence, ...]
    validation: tuple[SimSequence, ...]
    stages: tuple[StageRecipe, ...]
    size: tuple[int, int] = (608, 160)
    seed: int = 0

    def __post_init__(self) -> None:
        # One name, one sequence: several stages may share an extra sequence (``sequences`` lists it
        # once), but a name may not stand for two renderings, nor appear twice in train or validation.
        names = [s.name for s in self.sequences]
        duplicates = {n for n in names if names.count(n) > 1}
        if duplicates:
            raise ValueError(f"recipe {self.name}: sequence names used twice: {sorted(duplicates)}")
        kinds = [s.stage for s in self.stages]
        if kinds[:3] != [1, 2, 3][:len(kinds)] or not all(k in (1, 3) for k in kinds[3:]):
            raise ValueError(f"recipe {self.name}: stages must be 1, 2, 3 in order, then only stage-1 or stage-3 "
                             f"parts; got {kinds}")

    @property
    def sequences(self) -> tuple[SimSequence, ...]:
        """Every sequence to render, once: ``train``, each stage's ``extra_train``, then ``validation``."""
        extra = tuple(dict.fromkeys(s for part in self.stages for s in part.extra_train))
        return self.train + extra + self.validation

    def stage_config(
        self,
        stage: int,
        data_root: str | Path,
        run_root: str | Path,
        steps: int | None = None,
        num_threads: int = 2,
    ) -> TrainConfig:
        """The :class:`TrainConfig` of ``stage`` with data in ``data_root`` and runs in ``run_root/stageN``.

        Each stage starts from the previous one's ``final.pt``; stage 3 and the parts after it use
        stage 1's depth encoder, frozen, as the feature extractor. ``steps`` overrides the recipe's step count;
        ``num_threads`` is the machine's choice, not the recipe's (see docs/training.md).
        """
        if not 1 <= stage <= len(self.stages):
            raise ValueError(f"recipe {self.name} has stages 1..{len(self.stages)}, not {stage}")
        part = self.stages[stage - 1]
        data_root, run_root = Path(data_root), Path(run_root)
        return TrainConfig(
            stage=part.stage,
            data=tuple(str(data_root / s.name) for s in self.train + part.extra_train),
            validation=tuple(str(data_root / s.name) for s in self.validation),
            depth_size=part.depth_size,
            pose_size=part.pose_size,
            batch_size=part.batch_size,
            learning_rate=part.learning_rate,
            learning_rate_final=part.learning_rate_final,
            steps=part.steps if steps is None else steps,
            weights=part.weights,
            num_scales=part.num_scales,
            strides=part.strides,
            channels_last=part.channels_last,
            seed=self.seed,
            num_threads=num_threads,
            init_from=str(run_root / f"stage{stage - 1}" / "final.pt") if stage > 1 else None,
            features_from=str(run_root / "stage1" / "final.pt") if part.stage == 3 else None,
            checkpoint_every=part.checkpoint_every,
            validate_every=part.validate_every,
            validation_frames=part.validation_frames,
            pose_rotation_scale=part.pose_rotation_scale,
            reverse_pairs=part.reverse_pairs,
        )


def _kitti(number: str, world_seed: int, frames: tuple[int, int] | None = None, suffix: str = "") -> SimSequence:
    return SimSequence(f"kitti{number}_w{world_seed}{suffix}", f"kitti:{number}", world_seed, frames)


def _grid(grid_seed: int, robots: int, frames: int, world_seed: int) -> tuple[SimSequence, ...]:
    return tuple(
        SimSequence(f"grid{grid_seed}_r{k}_w{world_seed}", "grid", world_seed, None, grid_seed, robots, k, frames)
        for k in range(robots)
    )


#: sim-s1's training sequences (9,175 frames), shared by the recipes built on it.
SIM_S1_TRAIN = (
    _kitti("01", 1001),
    _kitti("02", 1002, (0, 1500), suffix="_0-1500"),
    _kitti("03", 1003),
    _kitti("04", 1004),
    _kitti("06", 1006),
    _kitti("07", 1007),
    _kitti("08", 1008, (0, 1500), suffix="_0-1500"),
    *_grid(1101, 3, 600, 1101),
)
#: sim-s1's stages 1 and 2 (depth from stereo; depth + odometry), shared likewise.
SIM_S1_STAGES = (
    StageRecipe(stage=1, steps=1200, depth_size=(416, 128), checkpoint_every=200, validate_every=600),
    StageRecipe(stage=2, steps=2000, depth_size=(416, 128), strides=(1, 2, 4, 8),
                checkpoint_every=200, validate_every=500),
)

#: sim-s2's three stages: sim-s1's first two and a 7,000-step stage 3.
SIM_S2_STAGES = (
    *SIM_S1_STAGES,
    StageRecipe(stage=3, steps=7000, depth_size=(416, 128), strides=(1, 2, 4, 8), learning_rate=1e-4,
                checkpoint_every=250, validate_every=1000, pose_rotation_scale=0.01, reverse_pairs=0.5),
)

#: sim-s3's four parts: sim-s2's and a 4,000-step continuation of stage 3 (shared with sim-s4).
SIM_S3_STAGES = (
    *SIM_S2_STAGES,
    StageRecipe(stage=3, steps=4000, depth_size=(416, 128), strides=(1, 2, 4, 8), learning_rate=1e-4,
                learning_rate_final=1e-5, checkpoint_every=250, validate_every=1000, validation_frames=300,
                pose_rotation_scale=0.01, reverse_pairs=0.5, extra_train=_grid(1102, 3, 600, 1102)),
)

RECIPES: dict[str, Recipe] = {
    "sim-v1": Recipe(
        name="sim-v1",
        description=(
            "The full recipe (not run on this machine: about 10 hours of it). Training: the full KITTI routes 01-04 and 06-08 (13,107 frames), each in "
            "its own world, 06 and 07 again in a second world, and two three-robot street grids (3,600 frames); "
            "validation: a street grid of its own seed and world. Depth and losses at 416x128 in stages 1-2 "
            "(cheap), 608x160 in stage 3; the pose net always at 608x160 (its published input)."
        ),
        train=(
            _kitti("01", 1001),
            _kitti("02", 1002),
            _kitti("03", 1003),
            _kitti("04", 1004),
            _kitti("06", 1006),
            _kitti("07", 1007),
            _kitti("08", 1008),
            _kitti("06", 1016),
            _kitti("07", 1017),
            *_grid(1101, 3, 600, 1101),
            *_grid(1102, 3, 600, 1102),
        ),
        validation=_grid(1201, 1, 300, 1201),
        stages=(
            StageRecipe(stage=1, steps=10_000, depth_size=(416, 128)),
            StageRecipe(stage=2, steps=20_000, depth_size=(416, 128), strides=(1, 2, 4, 8)),
            StageRecipe(stage=3, steps=10_000, strides=(1, 2, 4, 8), learning_rate=5e-5),
        ),
    ),
    "sim-s1": Recipe(
        name="sim-s1",
        description=(
            "A session-sized model: what one 3-hour session on a 2-core machine can train (about 1.5 h at one "
            "thread). Training: KITTI routes 01, 03, 04, 06, 07 in full and the first 1,500 frames of 02 and 08, "
            "each in its own world, and a three-robot street grid (9,175 frames); validation: a street grid of its "
            "own seed and world. Depth and losses at 416x128 in every stage; the pose net at 608x160."
        ),
        train=SIM_S1_TRAIN,
        validation=_grid(1201, 1, 300, 1201),
        stages=(
            *SIM_S1_STAGES,
            StageRecipe(stage=3, steps=200, depth_size=(416, 128), strides=(1, 2, 4, 8), learning_rate=5e-5,
                        checkpoint_every=100, validate_every=200),
        ),
    ),
    "sim-s2": Recipe(
        name="sim-s2",
        description=(
            "sim-s1 with a longer stage 3 that also feeds every temporal pair reversed with probability 0.5 "
            "(the server compares two robots' frames in either order) and scales the pose net's rotation "
            "outputs by 0.01 (radians and metres at one magnitude in its last layer). Same data as sim-s1; "
            "stages 1 and 2 are sim-s1's."
        ),
        train=SIM_S1_TRAIN,
        validation=_grid(1201, 1, 300, 1201),
        stages=SIM_S2_STAGES,
    ),
    "sim-s3": Recipe(
        name="sim-s3",
        description=(
            "sim-s2 and a fourth part: stage 3 continued for 4,000 steps with the learning rate decayed on a half "
            "cosine from 1e-4 to 1e-5, on sim-s1's data plus a second three-robot street grid (1,800 frames of "
            "90-degree turns, where the pose net's rotations were worst); validation over all 300 frames of its grid."
        ),
        train=SIM_S1_TRAIN,
        validation=_grid(1201, 1, 300, 1201),
        stages=SIM_S3_STAGES,
    ),
    "sim-s4": Recipe(
        name="sim-s4",
        description=(
            "sim-s3 and a fifth part for the depth net alone (the pose net stays sim-s3's): stage 1's stereo "
            "reconstruction and smoothness plus the sparse depth term at weight 1 (10 % of the pixels with a "
            "true depth within 80 m, a lidar-like sample: not the paper's self-supervised training), 4,000 "
            "steps from stage 4's depth net, learning rate 1e-4 to 1e-5 on a half cosine, on sim-s3's data."
        ),
        train=SIM_S1_TRAIN,
        validation=_grid(1201, 1, 300, 1201),
        stages=(
            *SIM_S3_STAGES,
            StageRecipe(stage=1, steps=4000, depth_size=(416, 128), learning_rate=1e-4, learning_rate_final=1e-5,
                        checkpoint_every=500, validate_every=1000, validation_frames=300,
                        weights=LossWeights(depth_supervision=1.0), extra_train=_grid(1102, 3, 600, 1102)),
        ),
    ),
    "smoke": Recipe(
        name="smoke",
        description=(
            "A pipeline check in a few minutes, not a model: 40 frames of KITTI 07 and one short grid robot "
            "at 160x64, depth at 128x64, 20 steps a stage."
        ),
        train=(_kitti("07", 1907, (0, 40), suffix="_0-40"),),
        validation=_grid(1908, 1, 30, 1908),
        stages=(
            StageRecipe(stage=1, steps=20, depth_size=(128, 64), pose_size=(160, 64), batch_size=2,
                        checkpoint_every=10, validate_every=10),
            StageRecipe(stage=2, steps=20, depth_size=(128, 64), pose_size=(160, 64), batch_size=2,
                        strides=(1, 2), checkpoint_every=10, validate_every=10),
            StageRecipe(stage=3, steps=20, depth_size=(128, 64), pose_size=(160, 64), batch_size=2,
                        strides=(1, 2), checkpoint_every=10, validate_every=10),
        ),
        size=(160, 64),
    ),
}


def get_recipe(name: str) -> Recipe:
    """The recipe called ``name`` (``ValueError`` listing the known ones otherwise)."""
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; known: {', '.join(sorted(RECIPES))}")
    return RECIPES[name]


def _route_of(sequence: SimSequence, poses_dir: Path):
    from dslam.sim import grid_routes, kitti_route

    if sequence.route == "grid":
        routes = grid_routes(sequence.grid_robots, sequence.grid_frames, sequence.grid_overlap, seed=sequence.grid_seed)
        route, world_routes = routes[sequence.grid_robot], routes
    else:
        number = sequence.route.removeprefix("kitti:")
        route = kitti_route(poses_dir / f"{number}.txt")
        world_routes = [route]
    if sequence.frames is not None:
        route = route.frames(*sequence.frames)
    return route, world_routes


def _is_rendered(folder: Path) -> bool:
    """A sequence is finished when ``sim.json`` exists: :func:`render_sequence` writes it last."""
    return (folder / "sim.json").is_file()


def render_training_data(
    recipe: Recipe, out_dir: str | Path, poses_dir: str | Path | None = None, progress: bool = False
) -> list[Path]:
    """Render every sequence of ``recipe`` (:attr:`Recipe.sequences`) into ``out_dir/NAME``.

    Sequences already rendered (their ``sim.json`` exists) are skipped. ``poses_dir`` holds the
    KITTI poses files ``NN.txt`` (default ``shared_data_dir()/kitti_odometry_poses``). Depth
    maps are written (for the depth validation). Returns the folders in that order.
    """
    from dslam.sim import build_world, kitti_camera, render_sequence

    out_dir = Path(out_dir)
    if poses_dir is None:
        from dslam.data.reference import shared_data_dir

        shared = shared_data_dir()
        if shared is None:
            raise FileNotFoundError(
                "the KITTI poses files are needed for the recipe's routes: reference data ../shared/data not found "
                "(set DSLAM_SHARED_DATA, or pass poses_dir)"
            )
        poses_dir = shared / "kitti_odometry_poses"
    poses_dir = Path(poses_dir)
    folders = []
    for sequence in recipe.sequences:
        check_training_route(sequence.route, sequence.world_seed)
        folder = out_dir / sequence.name
        folders.append(folder)
        if _is_rendered(folder):
            continue
        route, world_routes = _route_of(sequence, poses_dir)
        world = build_world(world_routes, seed=sequence.world_seed)
        meta = {"recipe": recipe.name, "sequence": sequence.name}
        render_sequence(world, route, folder, kitti_camera(*recipe.size), depth=True, progress=progress, meta=meta)
    return folders



def _stage_finished(stage_dir: Path, config: TrainConfig) -> bool:
    """``final.pt`` exists and the stored config is ``config`` (same steps): nothing left to do."""
    stored = stage_dir / "config.json"
    if not (stage_dir / "final.pt").is_file() or not stored.is_file():
        return False
    stored_config = TrainConfig.from_dict(json.loads(stored.read_text()))
    return replace(stored_config, num_threads=config.num_threads, device=config.device, amp=config.amp) == config


def train_recipe(
    recipe: Recipe,
    run_root: str | Path,
    data_root: str | Path | None = None,
    steps: int | None = None,
    resume: bool = False,
    stages: tuple[int, ...] | None = None,
    progress: bool = True,
    command: list[str] | None = None,
    num_threads: int = 2,
    device: str = "cpu",
    amp: bool = False,
) -> list[Path]:
    """Render the recipe's data if missing, then train its stages in ``run_root/stage1``, ``stage2``, ...

    ``data_root`` defaults to ``run_root/data``. A stage whose ``final.pt`` matches its config is
    skipped; ``resume`` continues an interrupted stage from its latest checkpoint. ``steps``
    overrides every stage's step count (smoke runs); ``stages`` limits the run to some stages
    (their predecessors must be finished); ``num_threads``: torch threads; ``device`` / ``amp``:
    where and in what precision the stages train (:class:`TrainConfig`). Returns the stage
    folders that hold a finished run.
    """
    from dslam.train.trainer import train

    run_root = Path(run_root)
    data_root = run_root / "data" if data_root is None else Path(data_root)
    render_training_data(recipe, data_root, progress=progress)
    wanted = tuple(range(1, len(recipe.stages) + 1)) if stages is None else tuple(stages)
    done = []
    for stage in wanted:
        config = recipe.stage_config(stage, data_root, run_root, steps=steps, num_threads=num_threads)
        config = replace(config, device=device, amp=amp)
        stage_dir = run_root / f"stage{stage}"
        for needed in (config.init_from, config.features_from):
            if needed and not Path(needed).is_file():
                raise FileNotFoundError(f"stage {stage} of recipe {recipe.name} starts from {needed}: train stage {stage - 1} first")
        if not _stage_finished(stage_dir, config):
            train(config, stage_dir, resume=resume, command=command, progress=progress)
        done.append(stage_dir)
    return done
