"""Training on a device (`dslam train vo --device cuda|cpu [--amp]`): checked on the CPU; the
CUDA run itself is tested where torch sees a GPU."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from dslam.cli import main
from dslam.train.trainer import TrainConfig, Trainer, resolve_device, train
from test_train_dataset import write_tiny_sequence


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_tiny_sequence(tmp_path_factory.mktemp("device") / "seq", frames=6)


def small_config(data: Path, **changes) -> TrainConfig:
    base = TrainConfig(stage=2, data=(str(data),), depth_size=(64, 32), pose_size=(128, 64), batch_size=2, steps=2,
                       num_threads=1, checkpoint_every=1, validate_every=0, seed=3)
    return replace(base, **changes)


@pytest.fixture
def no_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_cuda_asked_for_without_a_gpu_is_a_clear_error(data, tmp_path, no_gpu, capsys):
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="--device cuda: torch .* sees no CUDA GPU"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match="sees no CUDA GPU"):
        Trainer(small_config(data, device="cuda:0"))
    with pytest.raises(ValueError, match="device must be"):
        resolve_device("gpu")
    code = main(["train", "vo", "--data", str(data), "--stage", "1", "--run-dir", str(tmp_path / "run"),
                 "--device", "cuda", "--no-progress"])
    assert code == 2 and "sees no CUDA GPU" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_amp_is_refused_on_the_cpu(data, tmp_path, capsys):
    with pytest.raises(ValueError, match="amp .* runs on CUDA only"):
        small_config(data, amp=True)
    code = main(["train", "vo", "--data", str(data), "--stage", "1", "--run-dir", str(tmp_path / "run"), "--amp",
                 "--no-progress"])
    assert code == 2 and "--amp runs on CUDA only" in capsys.readouterr().err


def test_the_nets_batches_and_config_follow_the_device(data, tmp_path):
    config = small_config(data)
    trainer = Trainer(config)
    assert trainer.device == torch.device("cpu") and trainer.scaler is None
    assert all(p.device == trainer.device for net in (trainer.depth_net, trainer.pose_net) for p in net.parameters())
    result = train(config, tmp_path / "run", progress=False, command=["test"])
    stored = json.loads((tmp_path / "run" / "config.json").read_text())
    assert stored["device"] == "cpu" and stored["amp"] is False and result.step == 2
    assert torch.load(result.final_checkpoint, weights_only=True)["grad_scaler"] is None


def test_a_run_may_resume_on_another_device(data, tmp_path):
    run = tmp_path / "run"
    train(small_config(data, steps=1), run, progress=False, command=["test"])
    # as if the first step had run on a GPU with amp: device and amp are free on resume
    stored = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(stored | {"device": "cuda", "amp": True}))
    result = train(small_config(data, steps=2), run, resume=True, progress=False, command=["test"])
    assert result.step == 2
    (run / "config.json").write_text(json.dumps(stored | {"batch_size": 4}))
    with pytest.raises(ValueError, match="device and amp may change on resume"):
        train(small_config(data, steps=3), run, resume=True, progress=False, command=["test"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="torch sees no CUDA GPU here")
def test_two_steps_on_cuda_with_amp(data, tmp_path):
    result = train(small_config(data, device="cuda", amp=True), tmp_path / "run", progress=False, command=["test"])
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert result.step == 2 and all(torch.isfinite(torch.tensor(row["total"])) for row in log)
    assert all(row["amp_scale"] > 0 for row in log)
    state = torch.load(result.final_checkpoint, weights_only=True)
    assert state["grad_scaler"] is not None
