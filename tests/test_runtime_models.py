"""ONNX Runtime runners: int8 agrees with the PyTorch fixed-point model, fp32 with torch; files and API."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dslam.models import PoseNet, PoseNetConfig
from dslam.models.encoders import ConvEncoder
from dslam.models.netvlad import PlaceRecognizer
from dslam.quant.calibrate import calibrate_encoder, calibrate_pose_net
from dslam.quant.export import export_fp32_onnx, export_int8_onnx
from dslam.quant.models import QuantEncoder, QuantPoseNet
from dslam.quant.ptq import output_step
from dslam.runtime.models import (
    ModelFileMissing,
    OnnxPlaceDescriber,
    load_place_describer,
    load_place_runner,
    load_pose_runner,
    pipeline_runners,
    session_options,
    weights_fingerprint,
)
from tiny_models import TINY_HEIGHT, TINY_PLACE_CONFIG, TINY_WIDTH, int8_exact_here

POSE_CONFIG = PoseNetConfig(height=48, width=96, rotation_scale=0.01)  # exports carry the output scale


def seeded(factory, seed: int = 0):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return factory().eval()


def rand(shape: tuple[int, ...], seed: int) -> torch.Tensor:
    return torch.rand(shape, generator=torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def pose_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pose")
    net = seeded(lambda: PoseNet(POSE_CONFIG))
    plan = calibrate_pose_net(net, [rand((6, 6, 48, 96), 1)])
    fixed = QuantPoseNet.from_float(net, plan).eval()
    export_int8_onnx(fixed, rand((1, 6, 48, 96), 2), folder / "posenet.int8.onnx")
    export_fp32_onnx(net, rand((1, 6, 48, 96), 2), folder / "posenet.fp32.onnx")
    return folder, net, fixed, plan


@pytest.fixture(scope="module")
def place_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("place")
    recognizer = PlaceRecognizer.from_training_images(rand((8, 3, TINY_HEIGHT, TINY_WIDTH), 3), TINY_PLACE_CONFIG)
    encoder = recognizer.encoder
    plan = calibrate_encoder(encoder, [rand((4, 3, TINY_HEIGHT, TINY_WIDTH), 4)])
    fixed = QuantEncoder.from_float(encoder, plan).eval()
    example = rand((1, 3, TINY_HEIGHT, TINY_WIDTH), 5)
    export_int8_onnx(fixed, example, folder / "netvlad_tiny.int8.onnx")
    export_fp32_onnx(encoder, example, folder / "netvlad_tiny.fp32.onnx")
    recognizer.save(folder / "netvlad.pt")
    return folder, recognizer, fixed, plan


def test_int8_pose_net_agrees_with_brevitas_within_one_output_step(pose_files):
    folder, _, fixed, plan = pose_files
    runner = load_pose_runner("int8", folder / "posenet.int8.onnx")
    pairs = rand((5, 6, 48, 96), 10)
    with torch.no_grad():
        expected = fixed(pairs).numpy()
    got = runner(pairs.numpy())
    assert got.shape == (5, 6)
    assert np.all(np.isfinite(got))
    if int8_exact_here():  # else ONNX Runtime's u8s8 kernels saturate on this tiny net (tiny_models)
        assert np.abs(got - expected).max() <= output_step(fixed, plan)
    assert runner.precision == "int8" and runner.input_size == (96, 48)


def test_fp32_pose_net_agrees_with_torch(pose_files):
    folder, net, _, _ = pose_files
    runner = load_pose_runner("fp32", folder / "posenet.fp32.onnx", threads=2)
    pairs = rand((3, 6, 48, 96), 11)
    with torch.no_grad():
        expected = net(pairs).numpy()
    assert np.abs(runner(pairs.numpy()) - expected).max() <= 1e-4


def test_pose_runner_takes_two_frames_as_the_pose_net_convention_says(pose_files):
    folder, net, _, _ = pose_files
    runner = load_pose_runner("fp32", folder / "posenet.fp32.onnx")
    rng = np.random.default_rng(0)
    frame1, frame2 = (rng.integers(0, 256, size=(3, 48, 96, 3), dtype=np.uint8) for _ in range(2))
    pair = torch.from_numpy(np.concatenate([frame1, frame2], axis=-1).transpose(0, 3, 1, 2)).float() / 255
    with torch.no_grad():
        expected = net(pair).numpy()  # frame 1 on channels 0-2: cam1_from_cam2
    single = runner(frame1[0], frame2[0])
    assert single.shape == (6,)
    assert np.abs(single - expected[0]).max() <= 1e-4
    assert np.abs(runner(frame1, frame2) - expected).max() <= 1e-4
    swapped = runner(frame2[0], frame1[0])
    assert np.abs(swapped - expected[0]).max() > 1e-6  # the order matters
    with pytest.raises(ValueError, match="96x48"):
        runner(frame1[0, :40], frame2[0, :40])


def test_int8_and_fp32_place_encoders_agree_with_torch(place_files):
    folder, recognizer, fixed, plan = place_files
    images = rand((3, 3, TINY_HEIGHT, TINY_WIDTH), 12)
    int8 = load_place_runner("int8", path=folder / "netvlad_tiny.int8.onnx")
    fp32 = load_place_runner("fp32", path=folder / "netvlad_tiny.fp32.onnx")
    with torch.no_grad():
        expected_int8, expected_fp32 = fixed(images).numpy(), recognizer.encoder(images).numpy()
    got = int8(images.numpy())
    assert got.shape == (3, *TINY_PLACE_CONFIG.feature_shape)
    within_a_step = np.abs(got - expected_int8) <= output_step(fixed, plan)
    if int8_exact_here():
        assert within_a_step.all()
    else:  # saturating u8s8 kernels (tiny_models.int8_exact_here) move a few outputs only
        assert within_a_step.mean() > 0.9, within_a_step.mean()
    assert np.abs(fp32(images.numpy()) - expected_fp32).max() <= 1e-4
    one = (images[0].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
    assert fp32(one).shape == TINY_PLACE_CONFIG.feature_shape  # one uint8 (H, W, 3) image


def test_place_describer_codes_match_the_recognizer(place_files):
    folder, recognizer, _, _ = place_files
    rng = np.random.default_rng(1)
    images = rng.integers(0, 256, size=(4, TINY_HEIGHT, TINY_WIDTH, 3), dtype=np.uint8)
    describer = load_place_describer("fp32", model=folder / "netvlad.pt", onnx_path=folder / "netvlad_tiny.fp32.onnx")
    codes = describer.describe_images(images)
    assert codes.shape == (4, recognizer.code_dim) and codes.dtype == np.float32
    assert np.abs(codes - recognizer.describe_images(images)).max() <= 1e-4
    assert describer.input_size == recognizer.input_size
    int8 = OnnxPlaceDescriber(load_place_runner("int8", path=folder / "netvlad_tiny.int8.onnx"), recognizer)
    assert np.allclose(np.linalg.norm(int8.describe_images(images), axis=1), 1.0, atol=1e-5)


def test_missing_files_name_the_file_and_the_command(tmp_path):
    with pytest.raises(ModelFileMissing, match=r"posenet\.int8\.onnx.*dslam quantize vo"):
        load_pose_runner("int8", weights_dir=tmp_path)
    with pytest.raises(ModelFileMissing, match=r"netvlad_vgg16\.fp32\.onnx.*dslam quantize place"):
        load_place_runner("fp32", encoder="vgg16_conv5", weights_dir=tmp_path)
    with pytest.raises(ValueError, match="int8' or 'fp32"):
        load_pose_runner("fp16", weights_dir=tmp_path)
    (tmp_path / "broken.onnx").write_bytes(b"not onnx")
    with pytest.raises(ValueError, match="broken.onnx: ONNX Runtime cannot load it"):
        load_pose_runner("fp32", tmp_path / "broken.onnx")


def test_session_options():
    options = session_options(threads=2)
    assert options.intra_op_num_threads == 2 and options.inter_op_num_threads == 1
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert session_options(1, spin=True).get_session_config_entry("session.intra_op.allow_spinning") == "1"
    with pytest.raises(ValueError, match="threads"):
        session_options(0)


def test_pipeline_runners_use_a_file_made_from_these_weights_else_export(pose_files, place_files, tmp_path):
    _, net, fixed, _ = pose_files
    folder, recognizer, _, _ = place_files
    # A weights folder whose int8 pose file is carded as made from ``net``: used as it is.
    (tmp_path / "posenet.int8.onnx").write_bytes((pose_files[0] / "posenet.int8.onnx").read_bytes())
    (tmp_path / "posenet.int8.json").write_text(json.dumps({"float_weights_sha256": weights_fingerprint(net)}))
    calibration = (rand((2, 6, 48, 96), 20), rand((2, 3, TINY_HEIGHT, TINY_WIDTH), 21))
    pose, place = pipeline_runners(net, recognizer, "int8", weights_dir=tmp_path, calibration=calibration)
    assert pose.source == str(tmp_path / "posenet.int8.onnx")
    assert "exported from the given weights" in place.source
    pairs = rand((2, 6, 48, 96), 22)
    np.testing.assert_array_equal(pose(pairs.numpy()), load_pose_runner("int8", tmp_path / "posenet.int8.onnx")(pairs.numpy()))
    if int8_exact_here():  # see tiny_models.int8_exact_here
        with torch.no_grad():
            assert np.abs(pose(pairs.numpy()) - fixed(pairs).numpy()).max() <= 1e-6
    images = rand((1, 3, TINY_HEIGHT, TINY_WIDTH), 23).numpy()
    assert place(images).shape == (1, *TINY_PLACE_CONFIG.feature_shape)
    # fp32: exported from the given models, whatever the folder holds.
    pose32, place32 = pipeline_runners(net, recognizer, "fp32", weights_dir=tmp_path)
    with torch.no_grad():
        assert np.abs(pose32(pairs.numpy()) - net(pairs).numpy()).max() <= 1e-4
        assert np.abs(place32(images) - recognizer.encoder(torch.from_numpy(images)).numpy()).max() <= 1e-4
    # Other weights than the card's: quantized on the spot, from random inputs with a warning.
    other = seeded(lambda: PoseNet(POSE_CONFIG), seed=1)
    with pytest.warns(UserWarning, match="random inputs"):
        pose_other, _ = pipeline_runners(other, recognizer, "int8", weights_dir=tmp_path)
    assert "exported from the given weights" in pose_other.source


def test_weights_fingerprint_tells_weights_apart():
    a, b = seeded(lambda: ConvEncoder(TINY_PLACE_CONFIG.encoder), 0), seeded(lambda: ConvEncoder(TINY_PLACE_CONFIG.encoder), 1)
    assert weights_fingerprint(a) == weights_fingerprint(seeded(lambda: ConvEncoder(TINY_PLACE_CONFIG.encoder), 0))
    assert weights_fingerprint(a) != weights_fingerprint(b)
