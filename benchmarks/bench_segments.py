"""The place encoder whole and in segments (dslam.runtime.segments): what each accelerator job costs.

For an encoder preset at 608x160, batch 1, ONNX Runtime on ``--threads`` intra-op threads: the
whole graph, then the same graph cut at its pools and at every convolution, each segment timed on
its own (median and fastest of ``--runs`` runs after ``--warmup``), their sum, and the largest
difference between the chained segments' output and the whole graph's. ``int8``: quantized on the
spot (decimal points from random inputs, as ``dslam bench pipeline`` does without shipped files:
timings hold, accuracy does not); ``--hed`` uses HED's converted VGG-16 weights
(``dslam.models.load_hed_vgg16``) instead of random ones. Load average before and after.

    .venv/bin/python benchmarks/bench_segments.py --encoder vgg16_conv5 --precision int8 --json
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import warnings

import numpy as np
import torch

from dslam.models.encoders import ConvEncoder, conv_macs, encoder_preset
from dslam.onnx_session import make_session
from dslam.runtime.segments import cut_points, load_segmented_place_runner


def time_ms(run, value, runs: int, warmup: int) -> tuple[float, float]:
    for _ in range(warmup):
        run(value)
    times = []
    for _ in range(runs):
        tick = time.perf_counter()
        run(value)
        times.append((time.perf_counter() - tick) * 1e3)
    return statistics.median(times), min(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--encoder", default="vgg16_conv5", help="encoder preset (vgg16_conv5 or light_vgg)")
    parser.add_argument("--precision", choices=("int8", "fp32"), default="int8")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--hed", action="store_true", help="HED's VGG-16 weights (vgg16_conv5 only)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    from dslam.runtime.models import _export_on_the_spot

    if args.hed:
        from dslam.models import load_hed_vgg16

        encoder = load_hed_vgg16()
    else:
        torch.manual_seed(0)
        encoder = ConvEncoder(encoder_preset(args.encoder)).eval()
    width, height = 608, 160
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        graph = _export_on_the_spot("place", encoder, args.precision, None, (width, height))
    image = np.random.default_rng(0).random((1, 3, height, width), dtype=np.float32)
    whole = make_session(graph, args.threads)
    name = whole.get_inputs()[0].name

    def run_whole(x):
        return whole.run(None, {name: x})[0]

    result = {"encoder": encoder.config.name, "hed_weights": args.hed, "precision": args.precision,
              "threads": args.threads, "gmac": conv_macs(encoder.config, height, width) / 1e9,
              "runs": args.runs, "load_average_before": list(load_before)}
    median, fastest = time_ms(run_whole, image, args.runs, args.warmup)
    expected = run_whole(image)
    result["whole_ms"] = {"median": median, "fastest": fastest}
    for at in ("pool", "conv"):
        runner = load_segmented_place_runner(graph, at, args.precision, args.threads)
        value, rows = image, []
        for segment in runner.segments:
            seg_median, seg_fastest = time_ms(segment, value, args.runs, args.warmup)
            rows.append({"median": seg_median, "fastest": seg_fastest})
            value = segment(value)
        result[at] = {
            "segments": len(rows), "cuts": cut_points(graph, at), "segment_ms": rows,
            "sum_median_ms": sum(row["median"] for row in rows), "longest_median_ms": max(row["median"] for row in rows),
            "max_abs_difference": float(np.abs(value - expected).max()),
        }
    result["load_average_after"] = list(os.getloadavg())
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{result['encoder']} {args.precision}, {args.threads} thread(s), {result['gmac']:.2f} GMAC; load "
          f"{load_before[0]:.2f} -> {result['load_average_after'][0]:.2f}")
    print(f"whole: median {median:.1f} ms (fastest {fastest:.1f})")
    for at in ("pool", "conv"):
        data = result[at]
        times = ", ".join(f"{row['median']:.1f}" for row in data["segment_ms"])
        print(f"cut at {at}: {data['segments']} segments [{times}] ms; sum {data['sum_median_ms']:.1f}, longest "
              f"{data['longest_median_ms']:.1f}; max |chain - whole| = {data['max_abs_difference']:g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
