"""NetVLAD training: positives and negatives from positions, the triplet loss, resume, the saved model."""
from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from dslam.cli import main
from dslam.models.netvlad import PlaceRecognizer
from dslam.sim import build_world, grid_routes, kitti_camera, render_sequence
from dslam.train.place import PlaceDataset, PlaceTrainConfig, PlaceTrainer, train_place, triplet_margin_loss
from dslam.train.recipes import TestRouteError
from tiny_models import TINY_HEIGHT, TINY_PLACE_CONFIG, TINY_WIDTH

torch.set_num_threads(1)

WIDTH, HEIGHT = TINY_WIDTH, TINY_HEIGHT
MODEL = TINY_PLACE_CONFIG


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    # two robots of 50 frames sharing half of their drive (fewer frames make a corridor shorter than a block)
    routes = grid_routes(2, 50, overlap=0.5, seed=3)
    world = build_world(routes, seed=1003)
    root = tmp_path_factory.mktemp("place")
    return tuple(render_sequence(world, route, root / f"robot{k}", kitti_camera(WIDTH, HEIGHT))
                 for k, route in enumerate(routes))


def tiny_config(folders, **overrides) -> PlaceTrainConfig:
    values = dict(data=tuple(str(f) for f in folders), model=MODEL, steps=4, batch_size=2, learning_rate=1e-3,
                  num_negatives=3, negative_pool=20, refresh_every=3, init_images=10, checkpoint_every=2, seed=5)
    return PlaceTrainConfig(**(values | overrides))


@pytest.fixture(scope="module")
def dataset(folders) -> PlaceDataset:
    return PlaceDataset(folders, (WIDTH, HEIGHT), pos_radius_m=6.0, neg_radius_m=25.0, exclude_frames=10)


def test_positives_and_negatives_respect_the_radii(dataset):
    positions, sequence, frame = dataset.positions, dataset.sequence_ids, dataset.frame_ids
    assert len(dataset) == 100 and len(dataset.queries) > 50
    other_robot = 0
    for query in dataset.queries:
        distance = np.linalg.norm(positions - positions[query], axis=1)
        positives, negatives = dataset.positives(query), dataset.negatives(query)
        assert np.all(distance[positives] <= 6.0)
        revisit = (sequence[positives] != sequence[query]) | (np.abs(frame[positives] - frame[query]) > 10)
        # either true revisits / other robots only, or the documented same-sequence 3-6 m fallback
        assert revisit.all() or (np.all(distance[positives] >= 3.0) and not revisit.any())
        assert query not in positives
        assert set(negatives.tolist()) == set(np.flatnonzero(distance > 25.0).tolist())
        other_robot += int(np.any(sequence[positives] != sequence[query]))
    assert other_robot >= 20  # the shared corridor gives inter-robot positives
    assert 0 < dataset.fallback_queries < len(dataset.queries)


def test_positions_are_in_the_common_world_frame(dataset, folders):
    origin = np.loadtxt(folders[1] / "world_from_origin.txt").reshape(3, 4)
    poses = np.loadtxt(folders[1] / "poses.txt").reshape(-1, 3, 4)
    expected = poses[:, :, 3] @ origin[:, :3].T + origin[:, 3]
    assert np.allclose(dataset.positions[dataset.sequence_ids == 1], expected)


def test_frames_of_different_worlds_are_never_the_same_place(folders, tmp_path):
    # robot 0's drive again, in another world: the same coordinates, another city
    other = tmp_path / "robot0_other_world"
    shutil.copytree(folders[0], other)
    info = json.loads((other / "sim.json").read_text())
    (other / "sim.json").write_text(json.dumps(info | {"world_seed": info["world_seed"] + 1}))
    mixed = PlaceDataset((folders[0], other), (WIDTH, HEIGHT), pos_radius_m=6.0, neg_radius_m=25.0, exclude_frames=10)
    assert set(np.unique(mixed.world_ids).tolist()) == {0, 1}
    for query in range(len(mixed)):
        assert np.all(mixed.world_ids[mixed.positives(query)] == mixed.world_ids[query])
        other_world = np.flatnonzero(mixed.world_ids != mixed.world_ids[query])
        assert set(other_world.tolist()) <= set(mixed.negatives(query).tolist())
    same = PlaceDataset((folders[0], folders[0]), (WIDTH, HEIGHT), pos_radius_m=6.0, neg_radius_m=25.0, exclude_frames=10)
    assert np.all(same.world_ids == 0)  # one world twice: its frames are positives of each other


def test_triplet_loss_is_the_hinge_on_squared_distances():
    query = torch.tensor([[1.0, 0.0]])
    positive = torch.tensor([[0.8, 0.6]])  # d2 = 0.04 + 0.36 = 0.4
    negatives = torch.tensor([[[0.0, 1.0], [0.6, 0.8], [-1.0, 0.0]]])  # d2 = 2.0, 0.8, 4.0
    terms = triplet_margin_loss(query, positive, negatives, margin=0.5)
    # hinges: max(0, 0.4 + 0.5 - d2) = 0, 0.1, 0
    assert terms["total"].item() == pytest.approx(0.1)
    assert terms["active_fraction"].item() == pytest.approx(1 / 3)
    assert terms["d2_positive"].item() == pytest.approx(0.4)
    assert terms["d2_negative"].item() == pytest.approx((2.0 + 0.8 + 4.0) / 3)


def test_mining_takes_the_closest_positive_and_the_hardest_negatives(folders, dataset):
    trainer = PlaceTrainer(tiny_config(folders, negative_pool=1000), dataset)
    trainer.refresh_cache()
    query = int(dataset.queries[0])
    best, hardest = trainer.mine(query)
    cache = trainer.cache
    d2 = (cache - cache[query]).pow(2).sum(dim=1)
    positives, negatives = dataset.positives(query), dataset.negatives(query)
    assert best == positives[torch.argmin(d2[positives])]
    assert np.all(np.isin(hardest, negatives))
    others = np.setdiff1d(negatives, hardest)
    assert d2[hardest].max() <= d2[others].min()


def test_training_steps_reach_the_encoder_and_lower_the_loss(folders, dataset):
    trainer = PlaceTrainer(tiny_config(folders, batch_size=16), dataset)
    trainer.refresh_cache()
    queries = dataset.queries
    triplets = [trainer.mine(int(q)) for q in queries]
    order = np.concatenate([[q, p, *n] for q, (p, n) in zip(queries, triplets)])
    images = dataset.images(order)

    def fixed_loss() -> float:
        with torch.no_grad():
            vectors = trainer.vlad(trainer.encoder(images)).view(len(queries), 5, -1)
            return float(triplet_margin_loss(vectors[:, 0], vectors[:, 1], vectors[:, 2:], 0.1)["total"])

    before = fixed_loss()
    terms = trainer.train_step()
    assert np.isfinite(terms["total"]) and terms["total"] > 0
    grads = [p.grad for p in trainer.encoder.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)
    for _ in range(7):
        trainer.train_step()
    after = fixed_loss()
    assert after < 0.9 * before, (before, after)


def test_resume_repeats_an_uninterrupted_run(folders, tmp_path):
    config = tiny_config(folders)
    whole = train_place(config, tmp_path / "whole", progress=False, command=["test"])
    # stop at step 2: the cache was refreshed at step 0 and is rebuilt from the stored weights on resume
    train_place(replace(config, steps=2), tmp_path / "split", progress=False)
    split = train_place(config, tmp_path / "split", resume=True, progress=False)
    assert split.step == whole.step == 4
    a = torch.load(tmp_path / "whole" / "checkpoints" / "step_0000004.pt", weights_only=True)
    b = torch.load(tmp_path / "split" / "checkpoints" / "step_0000004.pt", weights_only=True)
    for part in ("encoder", "vlad"):
        for key in a[part]:
            assert torch.allclose(a[part][key], b[part][key], atol=1e-6, rtol=0), (part, key)
    assert split.final_loss == pytest.approx(whole.final_loss, abs=1e-6)

    def records(run):
        return [json.loads(line) for line in (tmp_path / run / "log.jsonl").read_text().splitlines()]

    steps_whole = [(r["step"], r["total"]) for r in records("whole") if "total" in r]
    steps_split = [(r["step"], r["total"]) for r in records("split") if "total" in r]
    assert [s for s, _ in steps_split] == [1, 2, 3, 4]
    assert np.allclose([v for _, v in steps_split], [v for _, v in steps_whole], atol=1e-6)
    refreshes = [r["step"] for r in records("split") if r.get("event") == "cache_refresh"]
    assert refreshes == [0, 3]
    with pytest.raises(ValueError, match="already holds"):
        train_place(config, tmp_path / "whole", progress=False)


def test_the_saved_recognizer_loads_and_describes(folders, tmp_path):
    result = train_place(tiny_config(folders, steps=2), tmp_path / "run", progress=False, command=["dslam", "x"])
    card = json.loads(result.model_file.with_suffix(".json").read_text())
    assert card["steps"] == 2 and card["seed"] == 5 and card["command"] == "dslam x"
    assert card["data"] == [str(f) for f in folders] and "commit" in card
    assert card["final_loss"] == pytest.approx(result.final_loss)
    recognizer = PlaceRecognizer.load(result.model_file)
    from dslam.data.kitti import KittiSequence

    frames = KittiSequence.open(folders[0], size=(WIDTH, HEIGHT), load_right=False)
    codes = recognizer.describe_images(np.stack([frames.frame(i).left for i in range(4)]))
    assert codes.shape == (4, 3)
    assert np.allclose(np.linalg.norm(codes, axis=1), 1.0, atol=1e-5)


def test_test_route_folders_are_refused(folders, tmp_path, capsys):
    test_folder = tmp_path / "kitti09_copy"
    shutil.copytree(folders[0], test_folder)
    info = json.loads((test_folder / "sim.json").read_text()) | {"source": "/data/poses/09.txt"}
    (test_folder / "sim.json").write_text(json.dumps(info))
    with pytest.raises(TestRouteError, match="test route"):
        train_place(tiny_config([test_folder, folders[1]]), tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
    code = main(["train", "place", "--data", str(test_folder), "--run-dir", str(tmp_path / "cli"), "--steps", "1"])
    assert code == 2 and "test route" in capsys.readouterr().err
