"""Recipes: test routes never enter training, stage wiring, rendering that skips finished work."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from dslam.train.recipes import (
    MIN_TRAINING_WORLD_SEED,
    RECIPES,
    TEST_ROUTES,
    Recipe,
    SimSequence,
    StageRecipe,
    TestRouteError,
    check_training_folder,
    check_training_route,
    get_recipe,
    render_training_data,
)
from dslam.train.trainer import TrainConfig, train
from test_train_dataset import write_tiny_sequence


@pytest.mark.parametrize("route", ["00", "05", "09", "10", "kitti:05", "09.txt", "/data/poses/10.txt"])
def test_the_guard_refuses_test_routes(route):
    with pytest.raises(TestRouteError, match="test route"):
        check_training_route(route)


@pytest.mark.parametrize("route", ["01", "02", "03", "04", "06", "07", "08", "kitti:07", "grid"])
def test_the_guard_lets_training_routes_through(route):
    check_training_route(route, MIN_TRAINING_WORLD_SEED)


def test_sequences_refuse_test_routes_and_test_world_seeds():
    with pytest.raises(TestRouteError):
        SimSequence("bad", "kitti:00", world_seed=2000)
    with pytest.raises(TestRouteError, match="world seed"):
        SimSequence("bad", "kitti:07", world_seed=3)
    with pytest.raises(ValueError, match="route must be"):
        SimSequence("bad", "07", world_seed=2000)


def test_no_recipe_trains_or_validates_on_a_test_route():
    for recipe in RECIPES.values():
        for sequence in recipe.train + recipe.validation:
            assert sequence.route.removeprefix("kitti:") not in TEST_ROUTES
            assert sequence.world_seed >= MIN_TRAINING_WORLD_SEED
    shipped = get_recipe("sim-v1")
    assert {s.route for s in shipped.train if s.route != "grid"} == {f"kitti:{n}" for n in ("01", "02", "03", "04", "06", "07", "08")}
    with pytest.raises(ValueError, match="known"):
        get_recipe("nope")


def test_the_trainer_refuses_a_folder_rendered_from_a_test_route(tmp_path):
    folder = write_tiny_sequence(tmp_path / "looks_harmless", frames=4)
    (folder / "sim.json").write_text(json.dumps({"source": "/somewhere/kitti_odometry_poses/05.txt"}))
    with pytest.raises(TestRouteError, match="05"):
        check_training_folder(folder)
    config = TrainConfig(stage=1, data=(str(folder),), depth_size=(64, 32), batch_size=1, steps=1)
    with pytest.raises(TestRouteError):
        train(config, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
    real_kitti = tmp_path / "sequences" / "09"
    real_kitti.mkdir(parents=True)
    with pytest.raises(TestRouteError):
        check_training_folder(real_kitti)


def test_stage_configs_chain_the_stages(tmp_path):
    recipe = get_recipe("sim-v1")
    first, second, third = (recipe.stage_config(s, tmp_path / "data", tmp_path / "run") for s in (1, 2, 3))
    assert first.init_from is None and first.depth_size == (416, 128)
    assert second.init_from == str(tmp_path / "run" / "stage1" / "final.pt")
    assert third.init_from == str(tmp_path / "run" / "stage2" / "final.pt")
    assert third.features_from == str(tmp_path / "run" / "stage1" / "final.pt")
    assert second.pose_size == third.pose_size == (608, 160)
    assert len(first.data) == len(recipe.train) and first.validation == (str(tmp_path / "data" / recipe.validation[0].name),)
    assert recipe.stage_config(2, "d", "r", steps=7).steps == 7


def test_parts_after_stage_three_continue_it_on_their_extra_data(tmp_path):
    recipe = get_recipe("sim-s3")
    third, fourth = (recipe.stage_config(s, tmp_path / "data", tmp_path / "run") for s in (3, 4))
    assert third == get_recipe("sim-s2").stage_config(3, tmp_path / "data", tmp_path / "run")  # sim-s2's stage 3
    assert fourth.stage == 3 and fourth.init_from == str(tmp_path / "run" / "stage3" / "final.pt")
    assert fourth.features_from == str(tmp_path / "run" / "stage1" / "final.pt")
    extra = recipe.stages[3].extra_train
    assert fourth.data == third.data + tuple(str(tmp_path / "data" / s.name) for s in extra) and extra
    assert fourth.learning_rate_final == 1e-5 and fourth.validation_frames == 300
    assert [s.name for s in recipe.sequences] == [s.name for s in recipe.train + extra + recipe.validation]
    sim_s2 = get_recipe("sim-s2")
    with pytest.raises(ValueError, match="1, 2, 3 in order"):
        Recipe(name="bad", description="", train=sim_s2.train, validation=(),
               stages=(*sim_s2.stages[:2], sim_s2.stages[1]))
    with pytest.raises(ValueError, match="used twice"):
        Recipe(name="bad", description="", train=sim_s2.train, validation=(),
               stages=(*sim_s2.stages, replace(sim_s2.stages[2], extra_train=sim_s2.train[:1])))


def test_a_depth_only_part_after_stage_four_trains_with_the_sparse_depth_term(tmp_path):
    recipe = get_recipe("sim-s4")
    fourth = get_recipe("sim-s3").stage_config(4, tmp_path / "data", tmp_path / "run")
    assert recipe.stage_config(4, tmp_path / "data", tmp_path / "run") == fourth  # sim-s3's parts unchanged
    fifth = recipe.stage_config(5, tmp_path / "data", tmp_path / "run")
    assert fifth.stage == 1 and fifth.init_from == str(tmp_path / "run" / "stage4" / "final.pt")
    assert fifth.features_from is None and fifth.weights.depth_supervision == 1.0 and fifth.data == fourth.data
    # The grid both parts add is rendered once.
    names = [s.name for s in recipe.sequences]
    assert len(names) == len(set(names)) == len(get_recipe("sim-s3").sequences)
    sim_s3 = get_recipe("sim-s3")
    with pytest.raises(ValueError, match="only stage-1 or stage-3"):
        Recipe(name="bad", description="", train=sim_s3.train, validation=(),
               stages=(*sim_s3.stages, replace(sim_s3.stages[1])))


@pytest.mark.slow
def test_render_training_data_skips_finished_sequences(tmp_path):
    recipe = Recipe(
        name="tiny",
        description="two frames of a grid robot",
        train=(SimSequence("grid_a", "grid", 1500, None, grid_seed=1500, grid_robots=1, grid_frames=3),),
        validation=(),
        stages=(StageRecipe(stage=1, steps=1),),
        size=(32, 16),
    )
    (folder,) = render_training_data(recipe, tmp_path, poses_dir=tmp_path)
    assert folder == tmp_path / "grid_a"
    info = json.loads((folder / "sim.json").read_text())
    assert info["world_seed"] == 1500 and info["recipe"] == "tiny"
    assert len(list((folder / "image_2").glob("*.png"))) == 3 and (folder / "depth").is_dir()
    written = (folder / "image_2" / "000000.png").stat().st_mtime_ns
    assert render_training_data(recipe, tmp_path, poses_dir=tmp_path) == [folder]
    assert (folder / "image_2" / "000000.png").stat().st_mtime_ns == written
