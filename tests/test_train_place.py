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


def render_two_robots(root, route_seed: int, world_seed: int):
    """Two robots of 50 frames sharing half of their drive (fewer frames make a corridor shorter than
    a block), each in its own folder under ``root``."""
    routes = grid_routes(2, 50, overlap=0.5, seed=route_seed)
    world = build_world(routes, seed=world_seed)
    return tuple(render_sequence(world, route, root / f"robot{k}", kitti_camera(WIDTH, HEIGHT))
                 for k, route in enumerate(routes))


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    return render_two_robots(tmp_path_factory.mktemp("place"), route_seed=3, world_seed=1003)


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


def test_semi_hard_mining_takes_the_nearest_negatives_beyond_the_positive(folders, dataset):
    trainer = PlaceTrainer(tiny_config(folders, negative_pool=1000, mining="semi-hard"), dataset)
    trainer.refresh_cache()
    cache = trainer.cache
    checked = 0
    for query in dataset.queries[:20]:
        query = int(query)
        best, chosen = trainer.mine(query)
        d2 = (cache - cache[query]).pow(2).sum(dim=1).numpy()
        positives, negatives = dataset.positives(query), dataset.negatives(query)
        assert best == positives[np.argmin(d2[positives])]
        assert len(chosen) == 3 and len(set(chosen.tolist())) == 3 and np.all(np.isin(chosen, negatives))
        beyond = negatives[d2[negatives] > d2[best]]
        if len(beyond) >= 3:  # all chosen lie beyond the positive, and are the nearest of those
            checked += 1
            assert np.all(d2[chosen] > d2[best])
            assert d2[chosen].max() <= d2[np.setdiff1d(beyond, chosen)].min()
        else:  # every negative beyond the positive is taken, the rest from just inside it
            assert set(beyond.tolist()) <= set(chosen.tolist())
            inside = np.setdiff1d(chosen, beyond)
            rest = np.setdiff1d(negatives[d2[negatives] <= d2[best]], inside)
            assert len(rest) == 0 or d2[inside].min() >= d2[rest].max()
    assert checked > 0
    with pytest.raises(ValueError, match="mining"):
        tiny_config(folders, mining="random")


def test_cache_spread_is_the_mean_pair_distance(folders, dataset):
    trainer = PlaceTrainer(tiny_config(folders), dataset)
    with pytest.raises(RuntimeError, match="cache"):
        trainer.cache_spread()
    trainer.refresh_cache()
    spread = trainer.cache_spread(pairs=5000)
    count = len(trainer.cache)
    full = torch.cdist(trainer.cache, trainer.cache).pow(2).sum() / (count * count)
    assert 0.0 < spread <= 4.0 and spread == pytest.approx(float(full), rel=0.1)
    trainer.cache = torch.nn.functional.normalize(torch.ones_like(trainer.cache), dim=1)  # a collapsed model
    assert trainer.cache_spread() == pytest.approx(0.0, abs=1e-9)


def test_a_run_can_start_from_a_trained_recognizer(folders, dataset, tmp_path):
    first = train_place(tiny_config(folders, steps=2), tmp_path / "first", progress=False)
    start = PlaceRecognizer.load(first.model_file)
    trainer = PlaceTrainer(tiny_config(folders, init_model=str(first.model_file)), dataset)
    for ours, theirs in ((trainer.encoder, start.encoder), (trainer.vlad, start.vlad)):
        for key, value in theirs.state_dict().items():
            assert torch.equal(ours.state_dict()[key], value), key
    result = train_place(tiny_config(folders, steps=2, init_model=str(first.model_file), mining="semi-hard"),
                         tmp_path / "second", progress=False)
    card = json.loads(result.model_file.with_suffix(".json").read_text())
    assert card["train_config"]["init_model"] == str(first.model_file)
    assert card["train_config"]["mining"] == "semi-hard"
    refresh = [json.loads(line) for line in (tmp_path / "second" / "log.jsonl").read_text().splitlines()][0]
    assert refresh["event"] == "cache_refresh" and refresh["cache_spread"] > 0
    other = replace(MODEL, num_clusters=MODEL.num_clusters + 1)
    with pytest.raises(ValueError, match="num_clusters"):
        PlaceTrainer(tiny_config(folders, model=other, init_model=str(first.model_file)), dataset)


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


# --- PCA whitening refit -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def validation_folders(tmp_path_factory):
    # a world of its own (seed 1004): cross-robot revisits
    return render_two_robots(tmp_path_factory.mktemp("place_validation"), route_seed=4, world_seed=1004)


@pytest.fixture(scope="module")
def tiny_model(folders, tmp_path_factory):
    from dslam.data.kitti import KittiSequence

    images = np.concatenate([np.stack([f.left for f in KittiSequence.open(d, size=(WIDTH, HEIGHT), load_right=False)])
                             for d in folders])[::4]
    tensor = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0
    recognizer = PlaceRecognizer.from_training_images(tensor, MODEL, seed=2)
    path = tmp_path_factory.mktemp("tiny_model") / "netvlad.pt"
    return recognizer.save(path, {"command": "dslam train place (tiny)", "history": "trained in a test",
                                  "metrics": {"auc": 0.5}})


def test_whitening_grid_lists_plain_pca_once():
    from dslam.train.place import WhiteningVariant, whitening_grid

    grid = whitening_grid((1.0, 0.0, 0.5), (0.0, 0.1))
    assert grid == (WhiteningVariant(1.0, 0.0), WhiteningVariant(1.0, 0.1), WhiteningVariant(0.0, 0.0),
                    WhiteningVariant(0.5, 0.0), WhiteningVariant(0.5, 0.1))
    with pytest.raises(ValueError, match="no power"):
        whitening_grid((), (0.0,))


def test_validation_set_pools_robots_with_world_positions(tiny_model, validation_folders, tmp_path):
    from dslam.data.kitti import KittiSequence
    from dslam.train.place import place_validation_set

    recognizer = PlaceRecognizer.load(tiny_model)
    pooled = place_validation_set(recognizer, validation_folders, every=2, radius_m=6.0, exclude_frames=10,
                                  cache_dir=tmp_path)
    first = len(KittiSequence.open(validation_folders[0], load_right=False))
    assert np.array_equal(pooled.frames[:25], np.arange(0, 50, 2))
    assert pooled.frames[25] == first + 10 + 1  # the second robot starts after a gap wider than the exclusion
    assert pooled.vectors.shape == (50, recognizer.vlad.output_dim)
    # the truth holds pairs across the two robots (their shared street), found from world positions
    across = (pooled.truth.pairs[:, 0] > first) & (pooled.truth.pairs[:, 1] < first)
    assert across.any()
    cached = sorted(p.name for p in tmp_path.glob("*.npy"))
    assert len(cached) == 4 and all("every2" in name for name in cached)
    # a stride that the cached one divides is served from it, and equals a fresh computation
    from dslam.train.place import sequence_vlad_vectors

    served, frames = sequence_vlad_vectors(recognizer, validation_folders[1], 4, cache_dir=tmp_path)
    fresh, fresh_frames = sequence_vlad_vectors(recognizer, validation_folders[1], 4)
    assert np.array_equal(frames, np.arange(0, 50, 4)) and np.array_equal(frames, fresh_frames)
    assert np.allclose(served, fresh, atol=1e-6)
    assert sorted(p.name for p in tmp_path.glob("*.npy")) == cached


def test_vlad_vectors_from_an_onnx_runner_are_cached_apart_from_the_float_ones(tiny_model, validation_folders, tmp_path):
    from dslam.train.place import sequence_vlad_vectors

    recognizer = PlaceRecognizer.load(tiny_model).eval()

    class FloatRunner:  # stands in for an ONNX Runtime encoder: the recogniser's own CNN on uint8 images
        source = str(tiny_model)

        def __call__(self, images):
            with torch.inference_mode():
                return recognizer.cnn(torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0)).numpy()

    cache = tmp_path / "cache"
    float_vectors, frames = sequence_vlad_vectors(recognizer, validation_folders[0], 5, cache_dir=cache)
    onnx_vectors, onnx_frames = sequence_vlad_vectors(recognizer, validation_folders[0], 5, cache_dir=cache,
                                                      runner=FloatRunner())
    assert np.array_equal(frames, onnx_frames) and np.allclose(float_vectors, onnx_vectors, atol=1e-6)
    infos = [json.loads(p.read_text()) for p in sorted(cache.glob("*.json"))]
    assert len(infos) == 2 and len({i["weights_sha256"] for i in infos}) == 2
    assert sorted(i["encoder"].split()[0] for i in infos) == ["ONNX", "torch"]


def test_refit_chooses_the_best_validation_variant_and_keeps_the_cnn(folders, validation_folders, tiny_model,
                                                                    tmp_path):
    from dslam.models.netvlad import PCABasis, PCAWhitening
    from dslam.train.place import (PcaRefitConfig, WhiteningVariant, place_validation_set, refit_place_pca,
                                   sequence_vlad_vectors)

    variants = (WhiteningVariant(1.0, 0.0), WhiteningVariant(0.5, 0.01), WhiteningVariant(0.0, 0.0))
    config = PcaRefitConfig(model=str(tiny_model), data=tuple(str(f) for f in folders),
                            validation=tuple(str(f) for f in validation_folders), every=2, variants=variants,
                            reference_dims=(5,), exclude_frames=10, cache_dir=str(tmp_path / "cache"))
    result = refit_place_pca(config, tmp_path / "refit.pt", command=["dslam", "train", "place-pca"])
    assert result.train_frames == 50 and result.validation_frames == 100 and result.dim == 3
    assert [s.dim for s in result.scores] == [64, 3, 3, 3, 3, 5, 5, 5]
    assert [s.kind for s in result.scores[:3]] == ["raw", "input", "refit"] and result.scores[0].variant is None
    at_dim = [s for s in result.scores if s.dim == 3 and s.kind == "refit"]
    assert result.chosen == max(at_dim, key=lambda s: (s.auc, s.recall_at_100_precision)).variant

    old, new = PlaceRecognizer.load(tiny_model), PlaceRecognizer.load(result.model_file)
    assert (new.config.pca_power, new.config.pca_eps_relative) == (result.chosen.power, result.chosen.eps_relative)
    for part in ("encoder", "vlad"):
        for key, value in getattr(old, part).state_dict().items():
            assert torch.equal(getattr(new, part).state_dict()[key], value)
    # the saved PCA is the chosen variant fitted on the training frames' VLAD vectors
    train = np.concatenate([sequence_vlad_vectors(old, f, 2)[0] for f in folders])
    expected = PCAWhitening.from_basis(PCABasis.fit(torch.from_numpy(train), 3), 3, 1e-9, result.chosen.power,
                                      result.chosen.eps_relative)
    assert torch.allclose(new.pca.projection.weight, expected.projection.weight, atol=1e-5)
    # ... and its validation score is the one reported for it
    validation = place_validation_set(new, validation_folders, 1, 6.0, 10)
    from dslam.eval.place import evaluate_place_recognition

    with torch.inference_mode():
        codes = new.pca(torch.from_numpy(validation.vectors)).numpy()
    chosen_score = next(s for s in at_dim if s.variant == result.chosen)
    assert evaluate_place_recognition(codes, validation.frames, validation.truth, 10).auc == pytest.approx(
        chosen_score.auc, abs=1e-6)
    with torch.inference_mode():
        before = old.pca(torch.from_numpy(validation.vectors)).numpy()
    assert evaluate_place_recognition(before, validation.frames, validation.truth, 10).auc == pytest.approx(
        result.scores[1].auc, abs=1e-6)  # the input model's own PCA, scored as it was

    card = json.loads(result.model_file.with_suffix(".json").read_text())
    assert card["command"] == "dslam train place (tiny)"  # the training provenance stays
    assert card["history"][0] == "trained in a test" and "metrics" not in card
    entry = card["history"][-1]
    assert entry["command"] == "dslam train place-pca" and entry["train_frames"] == 50
    assert entry["metrics_before"] == {"auc": 0.5} and entry["previous_variant"]["pca_power"] == 1.0
    assert len(entry["validation"]["scores"]) == 8 and card["pca"]["variant"] == {
        "power": result.chosen.power, "eps_relative": result.chosen.eps_relative, "learned_rank": 0,
        "learned_shrink": 0.0}


def test_refit_fits_learned_whitening_from_matching_training_pairs(folders, validation_folders, tiny_model,
                                                                  tmp_path):
    from dslam.models.netvlad import PCABasis, PCAWhitening
    from dslam.train.place import (PcaRefitConfig, learned_grid, matching_pairs, refit_place_pca,
                                   sequence_vlad_vectors, training_positions)

    variants = learned_grid((8, 400), (0.1,))  # rank 400 exceeds 50 training vectors: skipped, said so
    config = PcaRefitConfig(model=str(tiny_model), data=tuple(str(f) for f in folders),
                            validation=tuple(str(f) for f in validation_folders), every=2, variants=variants,
                            reference_dims=(), exclude_frames=10, cache_dir=str(tmp_path / "cache"))
    result = refit_place_pca(config, tmp_path / "learned.pt")
    assert result.chosen == variants[0] and result.skipped == (variants[1],)
    assert result.chosen.label == "learned, rank 8, shrink 0.1"
    # the pairs: training frames within 6 m of each other, across the two robots too
    old = PlaceRecognizer.load(tiny_model)
    found = [sequence_vlad_vectors(old, f, 2) for f in folders]
    positions = np.concatenate([training_positions(f, frames, 0) for f, (_, frames) in zip(folders, found)])
    pairs = matching_pairs(positions, 6.0)
    assert result.matching_pairs == len(pairs) > 0
    assert np.all(np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1) < 6.0)
    assert np.any((pairs[:, 0] < 25) & (pairs[:, 1] >= 25))  # robot 0's frame with robot 1's
    train = np.concatenate([v for v, _ in found])
    expected = PCAWhitening.learned(PCABasis.fit(torch.from_numpy(train), 8), train, pairs, 3, 8, 0.1)
    new = PlaceRecognizer.load(result.model_file)
    assert (new.config.pca_learned_rank, new.config.pca_learned_shrink) == (8, 0.1)
    assert torch.allclose(new.pca.projection.weight, expected.projection.weight, atol=1e-5)
    entry = json.loads(result.model_file.with_suffix(".json").read_text())["history"][-1]
    assert entry["matching_pairs"]["count"] == len(pairs) and len(entry["skipped_variants"]) == 1


def test_refit_refuses_validation_in_a_training_world_and_test_routes(folders, validation_folders, tiny_model,
                                                                     tmp_path, capsys):
    from dslam.train.place import PcaRefitConfig, refit_place_pca

    with pytest.raises(ValueError, match="show a training world"):
        refit_place_pca(PcaRefitConfig(model=str(tiny_model), data=(str(folders[0]),), validation=(str(folders[1]),)),
                        tmp_path / "x.pt")
    with pytest.raises(ValueError, match="both training and validation"):
        PcaRefitConfig(model=str(tiny_model), data=(str(folders[0]),), validation=(str(folders[0]),))
    test_folder = tmp_path / "kitti00_copy"
    shutil.copytree(validation_folders[0], test_folder)
    info = json.loads((test_folder / "sim.json").read_text()) | {"source": "/data/poses/00.txt"}
    (test_folder / "sim.json").write_text(json.dumps(info))
    code = main(["train", "place-pca", "--model", str(tiny_model), "--data", str(folders[0]),
                 "--validation", str(test_folder), "--out", str(tmp_path / "y.pt")])
    assert code == 2 and "test route" in capsys.readouterr().err
    assert not (tmp_path / "y.pt").exists()


def test_place_pca_cli_writes_the_refitted_model(folders, validation_folders, tiny_model, tmp_path, capsys):
    out = tmp_path / "cli.pt"
    code = main(["train", "place-pca", "--model", str(tiny_model), "--data", *map(str, folders),
                 "--validation", *map(str, validation_folders), "--out", str(out), "--every", "3",
                 "--power", "1", "0.5", "--eps-relative", "0", "--reference-dims", "--exclude", "10", "--no-progress"])
    printed = capsys.readouterr().out
    assert code == 0 and out.is_file() and "<- chosen" in printed and "raw VLAD" in printed
    loaded = PlaceRecognizer.load(out)
    assert loaded.config.pca_power in (1.0, 0.5) and loaded.config.pca_eps_relative == 0.0
