"""``dslam quantize place`` / ``vo --ptq-only`` on a tiny sequence: files, cards, the ONNX check."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from dslam.cli import main
from dslam.data.kitti import KittiSequence
from dslam.models import PoseNet, PoseNetConfig
from dslam.models.netvlad import PlaceRecognizer
from dslam.quant.models import QuantPoseNet, load_quant_pose_net
from dslam.runtime.models import load_place_describer, load_pose_runner, weights_fingerprint
from dslam.vo.cnn import open_sequence_for, run_cnn_vo
from test_train_dataset import write_tiny_sequence
from tiny_models import TINY_PLACE_CONFIG, int8_exact_here


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_tiny_sequence(tmp_path_factory.mktemp("ptq") / "seq", frames=8)


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("models")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        images = torch.rand(8, 3, TINY_PLACE_CONFIG.height, TINY_PLACE_CONFIG.width)
        recognizer = PlaceRecognizer.from_training_images(images, TINY_PLACE_CONFIG, seed=0)
        net = PoseNet(PoseNetConfig(height=64, width=128))
    place = recognizer.save(folder / "netvlad.pt")
    pose = folder / "posenet.pt"
    torch.save({"pose_net": net.state_dict(), "pose_config": asdict(net.config)}, pose)
    return place, pose


def test_quantize_place_writes_onnx_files_and_a_card_with_fractional_bits(data, models, tmp_path, capsys):
    place, _ = models
    out = tmp_path / "q"
    assert main(["quantize", "place", "--model", str(place), "--data", str(data), "--frames", "6",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "conv2_1.output" in printed and "output steps" in printed
    card = json.loads((out / "netvlad_tiny.int8.json").read_text())
    fixed_point = card["fixed_point"]
    assert list(fixed_point["fractional_bits"]) == ["input", "conv1_1.weight", "conv1_1.output", "conv2_1.weight",
                                                     "conv2_1.output"]
    assert all(isinstance(f, int) for f in fixed_point["fractional_bits"].values())
    assert all(t["scale"] == 2.0 ** -t["fractional_bits"] for t in fixed_point["tensors"])
    assert card["calibration"]["frames_used"] == 6 and card["precision"] == "int8"
    assert card["onnx_check"]["max_diff_steps"] <= 1.0 or not int8_exact_here()  # see int8_exact_here
    recognizer = PlaceRecognizer.load(place)
    assert card["float_weights_sha256"] == weights_fingerprint(recognizer.encoder)
    fp32_card = json.loads((out / "netvlad_tiny.fp32.json").read_text())
    assert fp32_card["onnx_check"]["max_abs_diff"] <= 1e-4 and "fixed_point" not in fp32_card
    # The files work as the runtime loads them: codes close to the float recognizer's on the frames.
    sequence = KittiSequence.open(data, size=recognizer.input_size, load_right=False)
    images = np.stack([sequence.frame(i).left for i in range(len(sequence))])
    describer = load_place_describer("int8", model=place, onnx_path=out / "netvlad_tiny.int8.onnx")
    cosine = (describer.describe_images(images) * recognizer.describe_images(images)).sum(axis=1)
    assert cosine.min() > 0.9  # 0.96-0.98 measured (random tiny encoder, 3-D whitened codes)


def test_quantize_vo_ptq_only_gives_a_fixed_point_net_for_vo(data, models, tmp_path):
    _, pose = models
    out = tmp_path / "q"
    assert main(["quantize", "vo", "--ptq-only", "--model", str(pose), "--data", str(data), "--frames", "5",
                 "--out", str(out)]) == 0
    card = json.loads((out / "posenet.int8.json").read_text())
    names = list(card["fixed_point"]["fractional_bits"])
    assert names[:3] == ["input", "conv1.weight", "conv1.output"] and names[-1] == "fc3.weight"
    assert card["onnx_check"]["max_diff_steps"] <= 1.0 or not int8_exact_here()  # see int8_exact_here
    assert card["calibration"]["frames_used"] == 5  # consecutive pairs of the 8 frames
    fixed = load_quant_pose_net(out / "posenet.ptq.pt")
    assert isinstance(fixed, QuantPoseNet)
    assert fixed.plan().fractional_bits == card["fixed_point"]["fractional_bits"]
    # Post-training fixed-point VO runs in torch through the float VO code, and in ONNX Runtime.
    sequence = open_sequence_for(fixed, data)
    result = run_cnn_vo(sequence, fixed, max_frames=4)
    assert result.world_from_cam.shape == (4, 4, 4) and np.all(np.isfinite(result.world_from_cam))
    runner = load_pose_runner("int8", out / "posenet.int8.onnx")
    frames = [sequence.frame(i).left for i in range(2)]
    with torch.no_grad():
        expected = fixed.cam1_from_cam2(*(torch.from_numpy(f.transpose(2, 0, 1))[None].float() / 255 for f in frames))
    from dslam.geometry import se3_from_vec6

    assert np.abs(se3_from_vec6(runner(*frames).astype(float)) - expected[0].double().numpy()).max() < 1e-5


def test_quantize_errors_are_one_line(data, models, tmp_path, capsys):
    _, pose = models
    assert main(["quantize", "vo", "--model", str(pose), "--data", str(data), "--out", str(tmp_path / "x")]) == 2
    assert "--depth-model" in capsys.readouterr().err
    assert main(["quantize", "place", "--model", str(tmp_path / "none.pt"), "--data", str(data),
                 "--out", str(tmp_path / "y")]) == 2
    assert "none.pt" in capsys.readouterr().err
