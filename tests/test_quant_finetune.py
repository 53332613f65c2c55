"""Fixed-point fine-tuning on a tiny folder: the float trainer's loss and run folder, exact resume."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from dslam.models import PoseNet, PoseNetConfig
from dslam.quant.finetune import PLAN_FILE, FinetuneConfig, finetune_pose_net
from dslam.quant.models import load_quant_pose_net
from tiny_models import int8_exact_here
from dslam.train.trainer import TrainConfig, Trainer, train
from dslam.vo.cnn import load_pose_net
from test_train_dataset import write_tiny_sequence

LOSS_TERMS = ("image_reconstruction_stereo", "image_reconstruction_temporal", "smoothness", "total")


@pytest.fixture(scope="module")
def float_run(tmp_path_factory) -> tuple[Path, Path]:
    """A 2-step float stage-2 run: (data folder, run folder with final.pt and posenet.pt)."""
    root = tmp_path_factory.mktemp("finetune")
    data = write_tiny_sequence(root / "seq", frames=8, depth=True)
    config = TrainConfig(stage=2, data=(str(data),), depth_size=(64, 32), pose_size=(128, 64), batch_size=2,
                         steps=2, num_threads=1, checkpoint_every=2, validate_every=0, seed=3)
    train(config, root / "float", progress=False)
    return data, root / "float"


def tune_config(data: Path, run: Path, **changes) -> FinetuneConfig:
    base = FinetuneConfig(pose_model=str(run / "posenet.pt"), depth_model=str(run / "final.pt"), data=(str(data),),
                          steps=2, learning_rate=1e-4, calibration_frames=6, checkpoint_every=1, validate_every=0)
    return replace(base, **changes)


def read_log(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]


def test_finetuning_trains_the_fixed_point_net_with_the_float_loss(float_run, tmp_path):
    data, run = float_run
    result = finetune_pose_net(tune_config(data, run, validation=(str(data),), validation_frames=8),
                               tmp_path / "tune", command=["test"], progress=False)
    folder = result.run_dir
    for name in (PLAN_FILE, "config.json", "log.jsonl", "final.pt", "posenet.pt", "posenet.int8.onnx",
                 "posenet.int8.json", "posenet.fp32.onnx"):
        assert (folder / name).is_file(), name
    stored = TrainConfig.from_dict(json.loads((folder / "config.json").read_text()))
    original = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
    assert (stored.weights, stored.num_scales, stored.depth_size, stored.stage) == \
        (original.weights, original.num_scales, original.depth_size, 2)  # the depth run's loss
    log = read_log(folder)
    assert [row["step"] for row in log] == [1, 2]
    assert all(np.isfinite(row[term]) for row in log for term in LOSS_TERMS)

    tuned = load_quant_pose_net(result.pose_net_file)
    start = load_pose_net(run / "posenet.pt")
    assert tuned.plan().fractional_bits == result.plan.fractional_bits  # decimal points stay as calibrated
    moved = [float((tuned.state_dict()[k] - v).abs().max()) for k, v in start.state_dict().items()]
    assert max(moved) > 0  # the float shadow weights were trained
    # The forward pass used the 8-bit weights: every layer's effective weights lie on its grid.
    weight = tuned.encoder[0].quant_weight()
    integers = weight.value / weight.scale
    assert torch.equal(integers, integers.round())
    card = json.loads((folder / "posenet.int8.json").read_text())
    assert card["fine_tuning"]["step"] == 2
    if int8_exact_here():
        assert card["onnx_check"]["max_diff_steps"] <= 1.0
    else:  # AVX2 without VNNI: ONNX Runtime's u8s8 kernels may saturate (see int8_exact_here)
        assert np.isfinite(card["onnx_check"]["max_diff_steps"])
    assert result.validation and np.isfinite(result.validation[0]["ate_m"])
    with pytest.raises(ValueError, match="already holds"):
        finetune_pose_net(tune_config(data, run), folder, progress=False)


def test_resumed_finetuning_equals_an_uninterrupted_one(float_run, tmp_path):
    data, run = float_run
    first = finetune_pose_net(tune_config(data, run, steps=1), tmp_path / "split", progress=False, export=False)
    assert first.int8_onnx is None and not (tmp_path / "split" / "posenet.int8.onnx").exists()
    finetune_pose_net(tune_config(data, run, steps=2), tmp_path / "split", resume=True, progress=False, export=False)
    finetune_pose_net(tune_config(data, run, steps=2), tmp_path / "whole", progress=False, export=False)
    resumed, whole = read_log(tmp_path / "split"), read_log(tmp_path / "whole")
    assert [row["step"] for row in resumed] == [1, 2]
    for a, b in zip(resumed, whole):
        for term in LOSS_TERMS:
            assert a[term] == pytest.approx(b[term], abs=1e-6, rel=1e-6)
    a = load_quant_pose_net(tmp_path / "split" / "posenet.pt").state_dict()
    b = load_quant_pose_net(tmp_path / "whole" / "posenet.pt").state_dict()
    assert max(float((a[k] - b[k]).abs().max()) for k in b) <= 1e-6


def test_bad_inputs_are_refused(float_run, tmp_path):
    data, run = float_run
    with pytest.raises(ValueError, match="stage 3 needs"):
        finetune_pose_net(tune_config(data, run, stage=3), tmp_path / "a", progress=False)
    with pytest.raises(ValueError, match="not a dslam training checkpoint"):
        finetune_pose_net(tune_config(data, run, depth_model=str(run / "posenet.pt")), tmp_path / "b", progress=False)
    with pytest.raises(ValueError, match="stage must be 2 or 3"):
        tune_config(data, run, stage=1)
    # The trainer hook: a given pose net must fit the run.
    config = TrainConfig(stage=2, data=(str(data),), depth_size=(64, 32), pose_size=(128, 64), num_threads=1)
    with pytest.raises(ValueError, match="takes 64x32"):
        Trainer(config, pose_net=PoseNet(PoseNetConfig(height=32, width=64)))
    with pytest.raises(ValueError, match="stage-1"):
        Trainer(replace(config, stage=1), pose_net=PoseNet(PoseNetConfig(height=64, width=128)))
