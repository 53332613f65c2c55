"""Fixed-point numbers, the truncation-error search and the brevitas quantizers that hold its choice."""
from __future__ import annotations

import brevitas.nn as qnn
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dslam.quant.fixed_point import (
    FixedPointFormat,
    TruncationErrorSearch,
    best_fractional_bits,
    quantize_fixed_point,
    truncation_error,
)
from dslam.quant.plan import FixedPointPlan, TensorFixedPoint
from dslam.quant.quantizers import (
    FixedPointInt8Act,
    FixedPointUint8Act,
    FixedPointWeight,
    format_of,
    fractional_bits_of,
    set_fractional_bits,
)

INT8 = FixedPointFormat(8, signed=True)
UINT8 = FixedPointFormat(8, signed=False)
WEIGHT8 = FixedPointFormat(8, signed=True, narrow_range=True)


def test_integer_ranges_and_steps():
    assert (INT8.q_min, INT8.q_max) == (-128, 127)
    assert (UINT8.q_min, UINT8.q_max) == (0, 255)
    assert (WEIGHT8.q_min, WEIGHT8.q_max) == (-127, 127)
    assert INT8.step(3) == 0.125 and INT8.step(-2) == 4.0
    # The covering length keeps the maximum unsaturated and is the largest that does.
    for max_abs in (0.001, 0.3, 1.0, 1.9, 127.0, 500.0):
        f = INT8.covering_fractional_bits(max_abs)
        assert INT8.q_max * 2.0**-f >= max_abs > INT8.q_max * 2.0 ** -(f + 1)
    with pytest.raises(ValueError, match="narrow_range"):
        FixedPointFormat(8, signed=False, narrow_range=True)


def test_quantize_rounds_half_to_even_and_saturates():
    x = torch.tensor([0.3, 0.375, 0.625, -0.375, 100.0, -100.0])
    q = quantize_fixed_point(x, 2, INT8)  # step 0.25, range [-32, 31.75]
    assert q.tolist() == [0.25, 0.5, 0.5, -0.5, 31.75, -32.0]
    assert quantize_fixed_point(torch.tensor([-1.0, 2.6]), 0, UINT8).tolist() == [0.0, 3.0]


def test_search_finds_the_exact_grid():
    # Every value lies on the grid of f = 6 within its range: zero error there; f = 5 rounds,
    # f = 7 saturates everything above 255 / 128.
    x = torch.arange(256, dtype=torch.float32) / 64.0
    assert truncation_error(x, 6, UINT8) == 0.0
    assert truncation_error(x, 5, UINT8) > 0 and truncation_error(x, 7, UINT8) > 0
    assert best_fractional_bits(x, UINT8) == 6


def test_an_outlier_is_saturated_when_that_costs_less_than_coarse_rounding():
    rng = np.random.default_rng(0)
    x = torch.from_numpy(np.append(rng.uniform(-1.0, 1.0, 10_000), 9.0)).float()
    covering = INT8.covering_fractional_bits(9.0)  # 3: a step of 1/8 for everything
    chosen = best_fractional_bits(x, INT8)
    assert chosen > covering
    assert truncation_error(x, chosen, INT8) < truncation_error(x, covering, INT8)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    log_scale=st.floats(-8.0, 8.0),
    signed=st.booleans(),
)
def test_window_search_equals_brute_force(seed, log_scale, signed):
    fmt = FixedPointFormat(8, signed=signed)
    rng = np.random.default_rng(seed)
    values = rng.standard_normal(2000) * 2.0**log_scale
    x = torch.from_numpy(values if signed else np.abs(values)).float()
    errors = {f: truncation_error(x, f, fmt) for f in range(-30, 40)}
    best = min(errors.values())
    assert errors[best_fractional_bits(x, fmt)] == pytest.approx(best, rel=1e-12)


def test_streaming_over_batches_equals_the_whole_tensor():
    rng = np.random.default_rng(1)
    x = torch.from_numpy(np.abs(rng.standard_normal(6000))).float()
    search = TruncationErrorSearch(UINT8)
    for chunk in x.split(1000):
        search.update(chunk)
    assert search.count == 6000 and search.max_abs == pytest.approx(float(x.max()))
    assert search.best() == best_fractional_bits(x, UINT8)
    for f, error in search.errors.items():
        assert error == pytest.approx(truncation_error(x, f, UINT8), rel=1e-9)
    assert search.mean_abs_error(search.best()) == pytest.approx(truncation_error(x, search.best(), UINT8) / 6000)


def test_search_refuses_data_far_beyond_its_window_and_empty_input():
    search = TruncationErrorSearch(INT8, "conv1.output")
    search.update(torch.full((10,), 0.01))
    search.update(torch.full((1000,), 50.0))  # 5000x the first batch: outside the candidates
    with pytest.raises(ValueError, match="conv1.output.*beyond the range searched"):
        search.best()
    with pytest.raises(ValueError, match="no calibration values"):
        TruncationErrorSearch(INT8).best()
    zeros = TruncationErrorSearch(UINT8)
    zeros.update(torch.zeros(5))
    assert zeros.best() == UINT8.covering_fractional_bits(0.0)


@pytest.mark.parametrize("fractional_bits", [-2, 0, 5, 11])
def test_brevitas_activation_quantizers_compute_the_same_numbers(fractional_bits):
    torch.manual_seed(0)
    x = torch.randn(4, 3, 5, 7) * 2.0 ** (7 - fractional_bits)
    for quantizer, fmt in ((FixedPointInt8Act, INT8), (FixedPointUint8Act, UINT8)):
        assert format_of(quantizer) == fmt
        layer = qnn.QuantIdentity(act_quant=quantizer, return_quant_tensor=True)
        set_fractional_bits(layer.act_quant, fractional_bits)
        assert fractional_bits_of(layer.act_quant) == fractional_bits
        out = layer(x)
        assert float(out.scale) == 2.0**-fractional_bits
        assert torch.equal(out.value, quantize_fixed_point(x, fractional_bits, fmt))
        assert not any(p.requires_grad for name, p in layer.named_parameters() if "scaling" in name)


def test_brevitas_weight_quantizer_computes_the_same_numbers():
    torch.manual_seed(0)
    conv = qnn.QuantConv2d(3, 4, 3, weight_quant=FixedPointWeight)
    assert format_of(FixedPointWeight) == WEIGHT8
    set_fractional_bits(conv.weight_quant, 9)
    weight = conv.quant_weight()
    assert float(weight.scale) == 2.0**-9
    assert torch.equal(weight.value, quantize_fixed_point(conv.weight.detach(), 9, WEIGHT8))


def test_plan_round_trips_through_its_card_entry():
    plan = FixedPointPlan("posenet", (
        TensorFixedPoint("input", "activation", 8, True, 8, max_abs=0.5, mean_abs_error=1e-3),
        TensorFixedPoint("conv1.weight", "weight", 8, True, 7, narrow_range=True),
    ))
    card = plan.to_dict()
    assert card["fractional_bits"] == {"input": 8, "conv1.weight": 7}
    assert card["tensors"][1]["scale"] == 2.0**-7 and card["tensors"][1]["range_max"] == 127 / 128
    assert FixedPointPlan.from_dict(card) == plan
    with pytest.raises(KeyError, match="conv9"):
        plan["conv9.weight"]
    with pytest.raises(ValueError, match="repeat"):
        FixedPointPlan("x", plan.tensors + plan.tensors[:1])
    with pytest.raises(ValueError, match="not a fixed-point plan"):
        FixedPointPlan.from_dict({"model": "x"})
