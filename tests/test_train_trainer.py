"""The trainer on a tiny folder: run files, checkpoints, exact resume, the three stages, validation."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from dslam.train.trainer import TrainConfig, batch_indices, latest_checkpoint, train
from test_train_dataset import write_tiny_sequence

LOSS_TERMS = ("image_reconstruction_stereo", "image_reconstruction_temporal", "image_reconstruction", "smoothness", "total")


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_tiny_sequence(tmp_path_factory.mktemp("train") / "seq", frames=8, depth=True)


def small_config(data: Path, **changes) -> TrainConfig:
    base = TrainConfig(
        stage=2, data=(str(data),), depth_size=(64, 32), pose_size=(128, 64), batch_size=2, steps=3,
        num_threads=1, checkpoint_every=3, validate_every=0, seed=11,
    )
    return replace(base, **changes)


def read_log(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]


def final_weights(run_dir: Path) -> dict[str, torch.Tensor]:
    state = torch.load(run_dir / "final.pt", weights_only=True)
    return {f"depth.{k}": v for k, v in state["depth_net"].items()} | {f"pose.{k}": v for k, v in state["pose_net"].items()}


def test_batch_order_is_a_seeded_permutation_per_epoch():
    seen = np.concatenate([batch_indices(step, 10, 3, seed=4)[1] for step in range(3)])
    assert sorted(seen) == sorted(set(seen)) and len(seen) == 9  # one epoch: 3 batches, no repeats
    assert batch_indices(3, 10, 3, seed=4)[0] == 1
    assert np.array_equal(batch_indices(5, 10, 3, 4)[1], batch_indices(5, 10, 3, 4)[1])
    assert not np.array_equal(batch_indices(0, 10, 3, 4)[1], batch_indices(0, 10, 3, 5)[1])
    with pytest.raises(ValueError, match="fewer than one batch"):
        batch_indices(0, 2, 3, 0)


def test_run_folder_checkpoint_and_exact_resume(data, tmp_path):
    config = small_config(data)
    first = train(config, tmp_path / "split", command=["dslam", "train", "test"], progress=False)
    run = tmp_path / "split"
    for name in ("config.json", "command.txt", "git.txt", "log.jsonl", "final.pt", "posenet.pt", "posenet.json",
                 "depthnet.pt", "depthnet.json"):
        assert (run / name).is_file(), name
    assert latest_checkpoint(run).name == "step_0000003.pt"
    assert first.step == 3
    log = read_log(run)
    assert [row["step"] for row in log] == [1, 2, 3]
    assert all(np.isfinite(row[term]) for row in log for term in LOSS_TERMS)
    assert TrainConfig.from_dict(json.loads((run / "config.json").read_text())) == config
    assert "commit" in json.loads((run / "git.txt").read_text().splitlines()[0])

    # Continue to step 6; compare with 6 uninterrupted steps.
    longer = replace(config, steps=6)
    train(longer, run, resume=True, progress=False)
    train(longer, tmp_path / "whole", progress=False)
    resumed, whole = read_log(run), read_log(tmp_path / "whole")
    assert [row["step"] for row in resumed] == [1, 2, 3, 4, 5, 6]
    for a, b in zip(resumed, whole):
        for term in LOSS_TERMS:
            assert a[term] == pytest.approx(b[term], abs=1e-6, rel=1e-6)
    weights_resumed, weights_whole = final_weights(run), final_weights(tmp_path / "whole")
    assert max(float((weights_resumed[k] - weights_whole[k]).abs().max()) for k in weights_whole) <= 1e-6
    # Training moved the weights.
    start = torch.load(run / "checkpoints" / "step_0000006.pt", weights_only=True)
    assert start["step"] == 6
    assert len(list((run / "checkpoints").glob("step_*.pt"))) == 2
    assert len((run / "command.txt").read_text().splitlines()) == 2


def test_a_run_folder_is_not_reused_or_resumed_with_another_config(data, tmp_path):
    config = small_config(data, steps=1, checkpoint_every=1)
    train(config, tmp_path / "run", progress=False)
    with pytest.raises(ValueError, match="already holds"):
        train(config, tmp_path / "run", progress=False)
    with pytest.raises(ValueError, match="learning_rate"):
        train(replace(config, learning_rate=1e-3, steps=2), tmp_path / "run", resume=True, progress=False)


def test_stages_one_then_three_with_a_frozen_encoder_and_validation(data, tmp_path):
    stage1 = train(small_config(data, stage=1, steps=2, strides=(1,)), tmp_path / "s1", progress=False)
    assert stage1.pose_net_file is None
    assert "image_reconstruction_temporal" not in read_log(tmp_path / "s1")[0]
    stage3_config = small_config(
        data, stage=3, steps=2, init_from=str(stage1.final_checkpoint), features_from=str(stage1.final_checkpoint),
        validation=(str(data),), validation_frames=8,
    )
    result = train(stage3_config, tmp_path / "s3", progress=False)
    row = read_log(tmp_path / "s3")[-1]
    for term in ("feature_reconstruction_stereo", "feature_reconstruction_temporal", "pose_translation_m"):
        assert np.isfinite(row[term])
    # The feature encoder stayed what stage 1 left; the trained depth encoder moved away from it.
    s1 = torch.load(stage1.final_checkpoint, weights_only=True)
    s3 = torch.load(result.final_checkpoint, weights_only=True)
    frozen = s3["feature_net"]["levels.0.0.weight"]
    assert torch.equal(frozen, s1["depth_net"]["encoder.levels.0.0.weight"])
    assert not torch.equal(s3["depth_net"]["encoder.levels.0.0.weight"], frozen)
    (report,) = result.validation
    assert report["frames"] == 8 and report["path_length_m"] == pytest.approx(7.0)
    for key in ("ate_m", "rpe_trans_m", "rpe_rot_deg", "abs_rel", "rmse_m", "scale_ratio"):
        assert np.isfinite(report[key]), key
    assert report["ate_se3_m"] is None  # a straight path leaves the rigid fit undetermined
    assert report["t_err_pct"] is None  # 7 m is shorter than the KITTI metric's 100 m segments
    logged = json.loads((tmp_path / "s3" / "validation.jsonl").read_text().splitlines()[-1])
    assert logged["step"] == 2 and logged["ate_m"] == pytest.approx(report["ate_m"])


def test_the_learning_rate_decays_on_a_half_cosine_and_is_applied(data, tmp_path):
    constant = small_config(data)
    assert constant.learning_rate_at(0) == constant.learning_rate_at(10**6) == constant.learning_rate
    config = small_config(data, steps=4, learning_rate=1e-3, learning_rate_final=1e-4, checkpoint_every=2)
    rates = [config.learning_rate_at(step) for step in range(5)]
    assert rates[0] == pytest.approx(1e-3) and rates[2] == pytest.approx(5.5e-4) and rates[4] == pytest.approx(1e-4)
    assert all(a > b for a, b in zip(rates, rates[1:]))
    assert config.learning_rate_at(99) == pytest.approx(1e-4)
    train(config, tmp_path / "run", progress=False)
    assert [row["learning_rate"] for row in read_log(tmp_path / "run")] == pytest.approx(rates[:4])
    state = torch.load(tmp_path / "run" / "final.pt", weights_only=False)
    assert state["optimizer"]["param_groups"][0]["lr"] == pytest.approx(rates[3])
    with pytest.raises(ValueError, match="learning_rate_final"):
        small_config(data, learning_rate_final=2 * constant.learning_rate)


def test_bad_configs_are_refused(data):
    with pytest.raises(ValueError, match="features_from"):
        small_config(data, stage=3)
    with pytest.raises(ValueError, match="stage"):
        small_config(data, stage=4)
    with pytest.raises(ValueError, match="unknown fields"):
        TrainConfig.from_dict({"stage": 1, "data": ["x"], "learning_rat": 1.0})


def test_cli_trains_one_stage_and_reports_user_errors(data, tmp_path, capsys):
    from dslam.cli import main

    run = tmp_path / "cli"
    base = ["train", "vo", "--data", str(data), "--run-dir", str(run), "--no-progress", "--threads", "1"]
    assert main(base) == 2
    assert "exactly one --stage" in capsys.readouterr().err
    small = ["--depth-size", "64x32", "--pose-size", "128x64", "--batch", "2", "--steps", "1"]
    assert main(base + ["--stage", "1", *small]) == 0
    assert "stage 1: 1 steps" in capsys.readouterr().out
    assert TrainConfig.from_dict(json.loads((run / "config.json").read_text())).depth_size == (64, 32)
    assert main(base + ["--stage", "1", *small]) == 2  # the folder holds a run now
    assert "already holds" in capsys.readouterr().err


class _MeanPoseNet(torch.nn.Module):
    """A pose 'net' whose x-translation is ``c * (mean(frame 1) - sign * mean(frame 2))``, no rotation.

    With ``sign = 1`` it is antisymmetric: the reversed pair, inverted, is the same motion, so a
    trainer that reverses pairs correctly computes the same losses as one that does not.
    """

    def __init__(self, config, sign: float) -> None:
        super().__init__()
        self.config = config
        self.sign = sign
        self.c = torch.nn.Parameter(torch.tensor(0.5))

    def forward(self, pair: torch.Tensor) -> torch.Tensor:
        first, second = pair[:, :3].mean(dim=(1, 2, 3)), pair[:, 3:].mean(dim=(1, 2, 3))
        out = torch.zeros(pair.shape[0], 6)
        out[:, 0] = self.c * (first - self.sign * second)
        return out


def test_reversed_pairs_are_fed_swapped_and_their_prediction_inverted(data):
    from dslam.models import PoseNetConfig
    from dslam.train.dataset import StereoTemporalDataset
    from dslam.train.trainer import Trainer

    dataset = StereoTemporalDataset([data], size=(128, 64), strides=(1,), jitter=None)
    batch = {k: torch.stack([dataset[i][k] for i in (0, 1)]) for k in dataset[0]}
    losses = {}
    for sign in (1.0, 0.0):
        for reverse in (0.0, 1.0):
            config = small_config(data, reverse_pairs=reverse)
            trainer = Trainer(config, pose_net=_MeanPoseNet(PoseNetConfig(height=64, width=128), sign))
            losses[sign, reverse] = trainer.train_step(batch)["total"]
    assert losses[1.0, 0.0] == pytest.approx(losses[1.0, 1.0], rel=1e-5)  # antisymmetric: same motions
    assert losses[0.0, 0.0] != pytest.approx(losses[0.0, 1.0], rel=1e-5)  # not: reversal visible
    draws = Trainer(small_config(data, reverse_pairs=0.5))._reversed_pairs(1000)
    assert 400 < int(draws.sum()) < 600
    with pytest.raises(ValueError, match="reverse_pairs"):
        small_config(data, reverse_pairs=1.5)


def test_init_from_converts_weights_of_another_rotation_scale(data, tmp_path):
    from dslam.train.trainer import Trainer

    train(small_config(data), tmp_path / "plain", progress=False)
    source = Trainer(small_config(data, init_from=str(tmp_path / "plain" / "final.pt")))
    target = Trainer(small_config(data, init_from=str(tmp_path / "plain" / "final.pt"), pose_rotation_scale=0.01))
    assert target.pose_net.config.rotation_scale == 0.01
    pair = torch.rand(1, 6, 64, 128)
    source.pose_net.eval(), target.pose_net.eval()
    with torch.no_grad():
        assert torch.allclose(source.pose_net(pair), target.pose_net(pair), atol=1e-6)


def test_the_exported_depth_net_predicts_what_the_checkpoint_does(data, tmp_path):
    from dslam.server.verify import load_depth_net
    from dslam.train.trainer import Trainer, export_depth_net

    train(small_config(data, stage=1), tmp_path / "depth", progress=False)
    run = tmp_path / "depth"
    assert json.loads((run / "depthnet.json").read_text())["storage"] == "float16"
    exported = load_depth_net(run / "depthnet.pt")
    full = Trainer(small_config(data, stage=1, init_from=str(run / "final.pt"))).depth_net.eval()
    image = torch.rand(1, 3, 32, 64)
    with torch.no_grad():
        a, b = exported(image).inv_depths[0], full(image).inv_depths[0]
    assert torch.allclose(a, b, rtol=1e-2, atol=1e-4)
    export_depth_net(run / "final.pt", tmp_path / "d32.pt", {}, half=False)
    with torch.no_grad():
        assert torch.equal(load_depth_net(tmp_path / "d32.pt")(image).inv_depths[0], b)


def test_the_sparse_depth_term_pulls_the_depth_net_to_the_true_depth(data, tmp_path):
    from dslam.train.dataset import StereoTemporalDataset
    from dslam.train.losses import LossWeights
    from dslam.train.trainer import Trainer

    config = small_config(data, stage=1, weights=LossWeights(depth_supervision=1.0), depth_supervision_density=0.5,
                          learning_rate=1e-3, steps=1)
    dataset = StereoTemporalDataset(config.data, size=config.load_size, with_depth=True)
    assert dataset[0]["depth"].shape == (1, 32, 64)
    trainer = Trainer(config)
    batch = torch.utils.data.default_collate([dataset[i] for i in range(2)])
    sample = trainer._depth_sample(batch, (32, 64))
    valid = (batch["depth"] > 0) & (batch["depth"] <= config.depth_supervision_max_m)
    kept = sample > 0
    assert bool((~kept | valid).all()) and torch.equal(sample[kept], batch["depth"][kept])
    assert 0.35 < kept.sum().item() / valid.sum().item() < 0.65  # about the density
    first = [trainer.train_step(batch)["depth_supervision"] for _ in range(15)]
    assert first[-1] < 0.7 * first[0]
    # A stage-1 run with the weight trains from depth/ and logs the term; without depth/ it is refused.
    result = train(config, tmp_path / "supervised", progress=False)
    assert "depth_supervision" in read_log(result.run_dir)[0]
    bare = tmp_path / "bare"
    import shutil

    shutil.copytree(data, bare)
    shutil.rmtree(bare / "depth")
    with pytest.raises(ValueError, match="depth/"):
        train(replace(config, data=(str(bare),)), tmp_path / "refused", progress=False)


def test_a_run_starts_from_a_shipped_depth_net_file(data, tmp_path):
    from dslam.train.trainer import Trainer, export_depth_net

    run = train(small_config(data, stage=1), tmp_path / "depth", progress=False).run_dir
    export_depth_net(run / "final.pt", tmp_path / "shipped.pt", {}, half=False)
    started = Trainer(small_config(data, stage=1, init_from=str(tmp_path / "shipped.pt"))).depth_net
    reference = torch.load(run / "final.pt", weights_only=True)["depth_net"]
    assert all(torch.equal(started.state_dict()[k], v) for k, v in reference.items())
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="neither"):
        Trainer(small_config(data, stage=1, init_from=str(tmp_path / "other.pt")))
