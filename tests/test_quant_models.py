"""Fixed-point pose net and place encoders: built from float models, calibrated, on the grid, saved."""
from __future__ import annotations

from dataclasses import asdict, replace

import pytest
import torch

from dslam.models import PoseNet, PoseNetConfig
from dslam.models.encoders import ConvEncoder, EncoderConfig
from dslam.quant.calibrate import calibrate_encoder, calibrate_pose_net, spread_frames
from dslam.quant.fixed_point import FixedPointFormat, best_fractional_bits
from dslam.quant.models import QuantEncoder, QuantPoseNet, apply_plan, load_quant_pose_net, save_quant_pose_net

POSE_CONFIG = PoseNetConfig(height=32, width=64)
ENCODER = EncoderConfig(name="tiny", stages=((8,), (16, 16)), first_stride=2)


def seeded(factory, seed: int = 0):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return factory().eval()


def batches(shape: tuple[int, ...], count: int = 2, seed: int = 1) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return [torch.rand(shape, generator=generator) for _ in range(count)]


@pytest.fixture(scope="module")
def pose_pair():
    net = seeded(lambda: PoseNet(POSE_CONFIG))
    plan = calibrate_pose_net(net, batches((4, 6, 32, 64)))
    return net, plan, QuantPoseNet.from_float(net, plan).eval()


@pytest.fixture(scope="module")
def encoder_pair():
    encoder = seeded(lambda: ConvEncoder(ENCODER))
    plan = calibrate_encoder(encoder, batches((3, 3, 24, 80)))
    return encoder, plan, QuantEncoder.from_float(encoder, plan).eval()


def test_pose_net_tensor_names_and_the_plan_it_holds(pose_pair):
    net, plan, fixed = pose_pair
    names = list(plan.fractional_bits)
    assert names[0] == "input" and names[-1] == "fc3.weight"  # the FC output is not re-quantized
    assert [n for n in names if n.endswith(".weight")] == [f"conv{i}.weight" for i in range(1, 7)] + \
        [f"fc{i}.weight" for i in range(1, 4)]
    assert fixed.plan().fractional_bits == plan.fractional_bits
    assert plan["input"].signed and not plan["conv3.output"].signed and plan["conv3.weight"].narrow_range
    # Weights: the Qiu choice on the float weights; images - 0.5 in [-0.5, 0.5) get a step of 2^-8.
    assert plan["conv2.weight"].fractional_bits == best_fractional_bits(
        net.encoder[2].weight.detach(), FixedPointFormat(8, True, True))
    assert plan["input"].fractional_bits == 8


def test_encoder_tensor_names_follow_vgg(encoder_pair):
    _, plan, fixed = encoder_pair
    assert list(plan.fractional_bits) == ["input", "conv1_1.weight", "conv1_1.output", "conv2_1.weight",
                                          "conv2_1.output", "conv2_2.weight", "conv2_2.output"]
    assert plan["conv2_2.output"].signed  # the pre-activation features keep their sign
    assert fixed.plan().fractional_bits == plan.fractional_bits


def test_weights_are_copied_and_used_on_the_power_of_two_grid(pose_pair, encoder_pair):
    net, plan, fixed = pose_pair
    for index in (0, 2, 10):
        assert torch.equal(fixed.encoder[index].weight, net.encoder[index].weight)
    weight = fixed.encoder[2].quant_weight()
    f = plan["conv2.weight"].fractional_bits
    assert float(weight.scale) == 2.0**-f
    integers = weight.value * 2.0**f
    assert torch.equal(integers, integers.round()) and integers.abs().max() <= 127
    encoder, plan, fixed = encoder_pair
    features = fixed(batches((2, 3, 24, 80), 1, seed=7)[0])
    steps = features * 2.0 ** plan["conv2_2.output"].fractional_bits
    assert torch.equal(steps, steps.round()) and steps.min() >= -128 and steps.max() <= 127


def test_fixed_point_outputs_follow_the_float_models(pose_pair, encoder_pair):
    net, _, fixed = pose_pair
    (x,) = batches((3, 6, 32, 64), 1, seed=5)
    with torch.no_grad():
        float_out, fixed_out = net(x), fixed(x)
    assert fixed_out.shape == (3, 6) and fixed_out.dtype == torch.float32
    assert (fixed_out - float_out).abs().max() < 0.05 * float_out.abs().max()
    encoder, _, fixed = encoder_pair
    (images,) = batches((2, 3, 24, 80), 1, seed=5)
    with torch.no_grad():
        float_out, fixed_out = encoder(images), fixed(images)
    assert fixed_out.shape == float_out.shape
    relative = (fixed_out - float_out).norm() / float_out.norm()
    assert relative < 0.1


def test_gradients_pass_the_rounding_to_the_float_weights(pose_pair):
    net, plan, _ = pose_pair
    fixed = QuantPoseNet.from_float(net, plan).train()
    (x,) = batches((2, 6, 32, 64), 1, seed=9)
    fixed(x).square().sum().backward()
    assert fixed.encoder[0].weight.grad is not None and fixed.encoder[0].weight.grad.abs().sum() > 0
    assert fixed.head[-1].weight.grad.abs().sum() > 0
    scales = [p for name, p in fixed.named_parameters() if name.endswith("scaling_impl.value")]
    assert scales and all(not p.requires_grad and p.grad is None for p in scales)


def test_apply_plan_refuses_a_plan_of_another_model(pose_pair, encoder_pair):
    _, pose_plan, fixed_pose = pose_pair
    _, encoder_plan, _ = encoder_pair
    with pytest.raises(ValueError, match="does not fit QuantPoseNet"):
        apply_plan(fixed_pose, encoder_plan)
    signed_relu = replace(pose_plan, tensors=tuple(
        replace(t, signed=True) if t.name == "conv1.output" else t for t in pose_plan.tensors))
    with pytest.raises(ValueError, match="conv1.output"):
        apply_plan(fixed_pose, signed_relu)


def test_save_and_load_keep_weights_and_decimal_points(pose_pair, tmp_path):
    net, plan, fixed = pose_pair
    path = save_quant_pose_net(fixed, tmp_path / "fixed.pt", {"note": "test"}, plan)
    card = (tmp_path / "fixed.json").read_text()
    assert '"fractional_bits"' in card and '"note": "test"' in card and '"max_abs"' in card
    loaded = load_quant_pose_net(path)
    assert loaded.plan().fractional_bits == plan.fractional_bits and not loaded.training
    (x,) = batches((2, 6, 32, 64), 1, seed=3)
    with torch.no_grad():
        assert torch.equal(loaded(x), fixed(x))
    float_file = tmp_path / "float.pt"
    torch.save({"pose_net": net.state_dict(), "pose_config": asdict(net.config)}, float_file)
    with pytest.raises(ValueError, match="a float pose net.*dslam quantize vo"):
        load_quant_pose_net(float_file)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_quant_pose_net(tmp_path / "missing.pt")


def test_calibration_frames_are_spread_over_sequences():
    chosen = spread_frames([100, 50], 30)
    assert len(chosen) == 30
    assert sum(s == 0 for s, _ in chosen) == 20 and sum(s == 1 for s, _ in chosen) == 10
    assert (0, 0) in chosen and (0, 99) in chosen and (1, 49) in chosen
    pairs = spread_frames([5, 3], 100, pairs=True)  # fewer pairs than asked: all of them
    assert pairs == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1)]
    with pytest.raises(ValueError, match="no frame pairs"):
        spread_frames([1], 10, pairs=True)


def test_building_leaves_the_callers_generator_alone():
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    QuantPoseNet(POSE_CONFIG)
    QuantEncoder(ENCODER)
    assert torch.equal(torch.rand(3), expected)
