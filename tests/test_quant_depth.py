"""``dslam quantize depth``: the fixed-point depth net, its files and card, and the refiner running them."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from dslam.cli import main
from dslam.models import DepthNet, DepthNetConfig
from dslam.quant.depth import (
    DepthFinest,
    QuantDepthNet,
    calibrate_depth_net,
    conv_names,
    int16_pair_bound,
    quantize_depth_model,
)
from dslam.runtime.models import weights_fingerprint
from dslam.vo.direct import SHIPPED_DEPTH_INT8, DirectRefiner, load_depth_net
from test_train_dataset import write_tiny_sequence
from tiny_models import int8_exact_here

WIDTH, HEIGHT = 128, 64
#: A narrow depth net (the default widths at 128x64 would be slower for nothing).
CONFIG = DepthNetConfig(height=HEIGHT, width=WIDTH, encoder_channels=(4, 8, 8, 16, 16),
                        decoder_channels=(16, 8, 8, 4, 4))


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_tiny_sequence(tmp_path_factory.mktemp("qdepth") / "seq", frames=6, depth=True)


@pytest.fixture(scope="module")
def depth_file(tmp_path_factory) -> Path:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = DepthNet(CONFIG)
        with torch.no_grad():  # spread the heads' answers over the depth range (the init answers 10 m everywhere)
            net.heads[0][0].weight.mul_(20.0)
    path = tmp_path_factory.mktemp("qdepth_model") / "depthnet.pt"
    torch.save({"depth_net": net.state_dict(), "depth_config": asdict(net.config)}, path)
    return path


@pytest.fixture(scope="module")
def quantized(data, depth_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("qdepth_out")
    result = quantize_depth_model(depth_file, [data], out, frames=5, size=(WIDTH, HEIGHT), float_layers=(),
                                  validation=[data], validation_frames=3, timing_runs=3, command=["test"])
    return result, json.loads(result.int8_card.read_text())


def test_quantize_depth_writes_files_and_a_card(quantized, depth_file):
    result, card = quantized
    assert result.int8_onnx.name == "depthnet.int8.onnx" and result.fp32_onnx.name == "depthnet.fp32.onnx"
    names = list(card["fixed_point"]["fractional_bits"])
    assert names[:3] == ["input", "enc1_1.weight", "enc1_1.output"] and names[-1] == "head.weight"
    assert "dec1_fuse.input" in names and "dec5_fuse.input" not in names  # the finest level has no skip
    assert card["size"] == [WIDTH, HEIGHT] and card["input"]["shape"] == ["B", 3, HEIGHT, WIDTH]
    assert card["calibration"]["frames_used"] == 5 and card["precision"] == "int8" and card["command"] == "test"
    assert card["options"] == {"head": "float", "weight_bits": 8, "float_layers": []}
    assert card["float_weights_sha256"] == weights_fingerprint(load_depth_net(depth_file))
    accuracy = card["accuracy"]
    assert accuracy["frames"] == 3 and 0 <= accuracy["relative_difference"]["median"] < 0.1
    assert set(accuracy["abs_rel_vs_truth"]) >= {"fp32", "int8", "frames"}  # the tiny sequence has depth/
    assert card["timing"]["runs"] == 3 and card["timing"]["fp32_ms"] > 0 and card["timing"]["int8_ms"] > 0
    assert {"cpu_model", "avx512_vnni", "onnxruntime"} <= set(card["machine"])
    assert card["avx2_without_vnni"]["weight_bits"] == 8 and "verdict" in card["avx2_without_vnni"]
    fp32_card = json.loads(result.fp32_onnx.with_name("depthnet.fp32.json").read_text())
    assert fp32_card["onnx_check"]["max_rel_diff"] < 1e-4 and "fixed_point" not in fp32_card


def test_onnx_runtime_computes_the_fixed_point_torch_model(quantized):
    result, card = quantized
    check = card["onnx_check"]
    assert check["inputs"] == 4
    if int8_exact_here():  # see int8_exact_here: without VNNI the int16 pair sums may saturate
        # the same integers; the float ELU / sigmoid of the two runtimes differ in the last bits
        assert check["median_rel_diff"] < 1e-5 and check["max_rel_diff"] < 1e-3


def test_quant_options_change_the_tensors_quantized(depth_file):
    net = load_depth_net(depth_file)
    images = torch.rand(2, 3, HEIGHT, WIDTH)
    mixed = QuantDepthNet(CONFIG, head="int8", float_layers=["enc1_1", "dec5_fuse"])
    names = [p.name for p in mixed.quant_points]
    assert "input" not in names and "enc1_1.weight" not in names and "enc1_1.output" in names
    assert "dec5_fuse.weight" not in names and "dec5_fuse.output" in names and names[-1] == "head.output"
    plan = calibrate_depth_net(net, [images], "int8", 7, ["enc1_1", "dec5_fuse"])
    fixed = QuantDepthNet.from_float(net, plan, "int8", 7, ["enc1_1", "dec5_fuse"]).eval()
    with torch.no_grad():
        inv_fixed, inv_float = fixed(images), DepthFinest(net)(images)
    low, high = CONFIG.inv_depth_range
    assert inv_fixed.shape == (2, 1, HEIGHT, WIDTH) and torch.all((inv_fixed >= low) & (inv_fixed <= high))
    assert float(((inv_fixed - inv_float).abs() / inv_float).median()) < 0.1
    weights = [m.quant_weight() for m in fixed.modules() if hasattr(m, "quant_weight")]
    assert weights and all(float((w.value / w.scale).abs().max().detach()) <= 63 for w in weights)  # 7-bit
    bounds = int16_pair_bound(fixed, images[:1])
    assert [b["layer"] for b in bounds][:2] == ["enc1_2", "enc2_1"]  # enc1_1 is float
    assert all(b["bound"] <= 2 * 255 * 63 and not b["saturates"] for b in bounds)
    with pytest.raises(ValueError, match="unknown float layers"):
        QuantDepthNet(CONFIG, float_layers=["conv9"])
    with pytest.raises(ValueError, match="head"):
        QuantDepthNet(CONFIG, head="int4")
    assert conv_names(CONFIG)[:2] == ("enc1_1", "enc1_2") and conv_names(CONFIG)[-1] == "head"


def test_quantize_depth_cli_keeps_the_full_resolution_convs_float_by_default(data, depth_file, tmp_path, capsys,
                                                                             monkeypatch):
    out = tmp_path / "q"
    assert main(["quantize", "depth", "--model", str(depth_file), "--data", str(data), "--frames", "3",
                 "--size", f"{WIDTH}x{HEIGHT}", "--timing-runs", "0", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "dec1_fuse.input" in printed and "AVX2 without VNNI" in printed and "int8 vs fp32" not in printed
    card = json.loads((out / "depthnet.int8.json").read_text())
    assert card["options"]["float_layers"] == ["enc1_1", "dec5_fuse"] and card["timing"] is None
    assert "enc1_1.weight" not in card["fixed_point"]["fractional_bits"] and card["accuracy"] is None
    # the options as passed on (the quantization itself stubbed out)
    import dslam.quant.depth

    seen = {}
    monkeypatch.setattr(dslam.quant.depth, "quantize_depth_model", lambda *a, **k: seen.update(k) or 1 / 0)
    with pytest.raises(ZeroDivisionError):
        main(["quantize", "depth", "--data", str(data), "--float-layers", "--reduce-range", "--head", "int8",
              "--validation", str(data), "--out", str(tmp_path / "r")])
    assert seen["float_layers"] == [] and seen["weight_bits"] == 7 and seen["head"] == "int8"
    assert seen["size"] == (416, 128) and seen["validation"] == [data] and seen["timing_runs"] == 30


def test_quantize_depth_argument_errors_are_one_line(data, depth_file, tmp_path, capsys):
    common = ["quantize", "depth", "--model", str(depth_file), "--data", str(data), "--out", str(tmp_path / "q")]
    assert main(common + ["--size", "100x64"]) == 2
    assert "multiples of 32" in capsys.readouterr().err
    assert main(common + ["--size", "128x64", "--float-layers", "conv9"]) == 2
    assert "unknown float layers" in capsys.readouterr().err
    assert main(common + ["--validation-frames", "0"]) == 2
    assert "--validation-frames" in capsys.readouterr().err
    assert main(["quantize", "depth", "--model", str(tmp_path / "none.pt"), "--data", str(data),
                 "--out", str(tmp_path / "r")]) == 2
    assert "none.pt" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(common + ["--head", "int4"])
    assert not (tmp_path / "q").exists()


def test_direct_refiner_runs_an_int8_depth_file(quantized, depth_file):
    from dslam.sim import kitti_camera

    result, _ = quantized
    camera = kitti_camera(2 * WIDTH, 2 * HEIGHT)
    image = np.random.default_rng(1).integers(0, 256, (2 * HEIGHT, 2 * WIDTH, 3), dtype=np.uint8)
    fp32 = DirectRefiner.load(camera, depth_file, size=(WIDTH, HEIGHT))
    int8 = DirectRefiner.load(camera, result.int8_onnx, size=(WIDTH, HEIGHT), precision="int8")
    assert int8.depth_net is None and int8.depth_file == result.int8_onnx and int8.depth_size == (WIDTH, HEIGHT)
    depth_int8, depth_fp32 = int8.depth(image), fp32.depth(image)
    assert depth_int8.shape == (HEIGHT, WIDTH) and depth_int8.dtype == np.float32
    assert float(np.median(np.abs(depth_int8 - depth_fp32) / depth_fp32)) < 0.1
    assert np.array_equal(DirectRefiner(result.int8_onnx, camera).depth(image), depth_int8)  # a path works too
    with pytest.raises(ValueError, match="not 160x64"):  # the card's size
        DirectRefiner.load(camera, result.int8_onnx, size=(160, 64), precision="int8")
    with pytest.raises(ValueError, match="precision"):
        DirectRefiner.load(camera, result.int8_onnx, size=(WIDTH, HEIGHT), precision="fp16")
    with pytest.raises(ValueError, match="ONNX Runtime"):
        DirectRefiner(result.int8_onnx, camera, backend="torch")
    with pytest.raises(FileNotFoundError):
        DirectRefiner.load(camera, result.int8_onnx.with_name("none.onnx"), precision="int8")


@pytest.mark.skipif(not SHIPPED_DEPTH_INT8.is_file(), reason="no shipped depthnet.int8.onnx")
def test_shipped_int8_depth_file_is_picked_for_its_size_and_weights(depth_file):
    from dslam.sim import kitti_camera

    card = json.loads(SHIPPED_DEPTH_INT8.with_suffix(".json").read_text())
    width, height = card["size"]
    camera = kitti_camera(608, 160)
    refiner = DirectRefiner.load(camera, precision="int8")  # the shipped file at the default size
    assert refiner.depth_file == SHIPPED_DEPTH_INT8 and refiner.depth_size == (width, height)
    with pytest.raises(ValueError, match="its card"):
        DirectRefiner.load(camera, size=(width + 32, height), precision="int8")
    with pytest.raises(ValueError, match="not made from the weights"):  # other float weights than the card's
        DirectRefiner.load(camera, depth_file, size=(width, height), precision="int8")
