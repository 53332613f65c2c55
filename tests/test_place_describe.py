"""Describing a simulated sequence and reading the files back with `dslam eval place`."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dslam.cli import main
from dslam.models.netvlad import PlaceRecognizer
from dslam.place.bow import BowConfig, BowVocabulary
from dslam.place.describe import describe_sequence, describe_sequence_to_file, load_describer, save_descriptors
from dslam.sim import build_world, grid_routes, kitti_camera, render_sequence
from tiny_models import TINY_HEIGHT, TINY_PLACE_CONFIG, TINY_WIDTH

torch.set_num_threads(1)

WIDTH, HEIGHT = TINY_WIDTH, TINY_HEIGHT
CONFIG = TINY_PLACE_CONFIG


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    route = grid_routes(1, 10, overlap=0.0, seed=4)[0]
    world = build_world(route, seed=4)
    return render_sequence(world, route, tmp_path_factory.mktemp("sim") / "seq", kitti_camera(WIDTH, HEIGHT))


@pytest.fixture(scope="module")
def recognizer(sequence) -> PlaceRecognizer:
    from dslam.data.kitti import KittiSequence

    frames = KittiSequence.open(sequence, size=(WIDTH, HEIGHT), load_right=False)
    images = torch.from_numpy(np.stack([frames.frame(i).left for i in range(0, 10, 2)])).permute(0, 3, 1, 2) / 255.0
    return PlaceRecognizer.from_training_images(images.float(), CONFIG, seed=0)


def test_describe_sequence_codes_every_nth_frame(sequence, recognizer):
    codes, frames = describe_sequence(sequence, recognizer, every=2, batch=3)
    assert codes.shape == (5, 3) and codes.dtype == np.float32
    assert frames.tolist() == [0, 2, 4, 6, 8] and frames.dtype == np.int64
    assert np.allclose(np.linalg.norm(codes, axis=1), 1.0, atol=1e-5)
    all_codes, all_frames = describe_sequence(sequence, recognizer, every=1, batch=4)
    assert all_frames.tolist() == list(range(10))
    assert np.allclose(all_codes[::2], codes, atol=1e-5)  # batching does not change a frame's code


def test_written_descriptors_are_read_by_dslam_eval_place(sequence, recognizer, tmp_path, capsys):
    model_path = recognizer.save(tmp_path / "netvlad.pt")
    out = describe_sequence_to_file(sequence, model_path, tmp_path / "D.npy", every=2)
    assert out == tmp_path / "D.npy" and (tmp_path / "D.frames.npy").is_file()
    assert np.load(tmp_path / "D.frames.npy").tolist() == [0, 2, 4, 6, 8]

    code = main(["eval", "place", "--descriptors", str(out), "--poses", str(sequence / "poses.txt"),
                 "--radius", "30", "--exclude", "1", "--json"])  # fmt: skip
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["descriptor_count"] == 5 and report["descriptor_dim"] == 3
    assert report["frames"].endswith("D.frames.npy")
    assert report["queries"] == 4 and report["positives"] == 4  # 10 frames span < 30 m: all are loops
    assert 0.0 <= report["auc"] <= 1.0


def test_the_bag_of_words_describes_a_sequence_too(sequence, tmp_path):
    from dslam.data.kitti import KittiSequence

    # ORB ignores a 31-pixel border: the describer reads the frames at twice the rendered size.
    frames = KittiSequence.open(sequence, size=(2 * WIDTH, 2 * HEIGHT), load_right=False)
    config = BowConfig(words=8, orb_features=200, width=2 * WIDTH, height=2 * HEIGHT)
    vocabulary = BowVocabulary.train([frames.frame(i).left for i in range(10)], config, seed=0)
    path = vocabulary.save(tmp_path / "bow.npz")
    codes, indices = describe_sequence(sequence, load_describer(path), every=5)
    assert codes.shape == (2, 8) and indices.tolist() == [0, 5]


def test_save_descriptors_rejects_bad_input(tmp_path):
    codes = np.ones((3, 4), dtype=np.float32)
    with pytest.raises(ValueError, match="D.txt: descriptors are written as a .npy file"):
        save_descriptors(tmp_path / "D.txt", codes, np.arange(3))
    with pytest.raises(ValueError, match="unique and non-negative"):
        save_descriptors(tmp_path / "D.npy", codes, np.array([0, 1, 1]))
    with pytest.raises(ValueError, match=r"3 codes need \(3,\) integer frame indices"):
        save_descriptors(tmp_path / "D.npy", codes, np.arange(2))
    with pytest.raises(ValueError, match="unknown describer file"):
        load_describer(tmp_path / "model.onnx")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_describer(tmp_path / "missing.pt")


def test_cli_vocabulary_describe_and_eval(sequence, tmp_path, capsys):
    vocab = tmp_path / "vocab.npz"
    assert main(["place", "vocabulary", "--sequence", str(sequence), "--out", str(vocab), "--words", "16",
                 "--orb-features", "100", "--every", "2"]) == 0
    assert BowVocabulary.load(vocab).code_dim == 16
    # The vocabulary's own size (608x160 by default) decides how the frames are read.
    out = tmp_path / "D.npy"
    assert main(["place", "describe", "--sequence", str(sequence), "--out", str(out), "--model", str(vocab),
                 "--every", "3", "--no-progress"]) == 0
    assert np.load(tmp_path / "D.frames.npy").tolist() == [0, 3, 6, 9]
    assert np.load(out).shape == (4, 16)
    capsys.readouterr()
    assert main(["eval", "place", "--descriptors", str(out), "--poses", str(sequence / "poses.txt"),
                 "--exclude", "1", "--json"]) == 0
    assert "auc" in json.loads(capsys.readouterr().out)


def test_cli_describe_without_a_model_says_what_to_do(sequence, tmp_path, capsys, monkeypatch):
    import dslam.place.describe as describe_module

    monkeypatch.setattr(describe_module, "SHIPPED_PLACE_MODEL", tmp_path / "none.pt")
    assert main(["place", "describe", "--sequence", str(sequence), "--out", str(tmp_path / "D.npy")]) == 2
    err = capsys.readouterr().err
    assert "--model" in err and "none.pt" in err


def test_cli_describe_precisions_agree(sequence, recognizer, tmp_path):
    """torch (float) and the encoder's fp32 ONNX file through ONNX Runtime give the same codes."""
    from dslam.quant.export import export_fp32_onnx

    model = recognizer.save(tmp_path / "netvlad.pt")
    onnx_file = export_fp32_onnx(recognizer.encoder, torch.zeros(1, 3, HEIGHT, WIDTH), tmp_path / "encoder.fp32.onnx")
    torch_out, onnx_out = tmp_path / "torch.npy", tmp_path / "onnx.npy"
    assert main(["place", "describe", "--sequence", str(sequence), "--out", str(torch_out), "--model", str(model),
                 "--precision", "torch", "--no-progress"]) == 0
    assert main(["place", "describe", "--sequence", str(sequence), "--out", str(onnx_out), "--model", str(model),
                 "--precision", "fp32", "--onnx", str(onnx_file), "--no-progress"]) == 0
    assert np.allclose(np.load(torch_out), np.load(onnx_out), atol=1e-4)
    assert main(["place", "describe", "--sequence", str(sequence), "--out", str(onnx_out), "--model", str(model),
                 "--precision", "int8", "--onnx", str(tmp_path / "missing.onnx"), "--no-progress"]) == 2
