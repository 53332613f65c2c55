"""NetVLAD timings on one thread: T0 (encoder CNN, torch and ONNX Runtime fp32) and T3 (host VLAD + PCA).

For each encoder preset at 608x160, batch 1: the analytic multiply-accumulates, T0 in torch
(``inference_mode``; contiguous and channels-last memory) and in ONNX Runtime (``torch.onnx.export(..., dynamo=False)``, CPU provider,
one intra-op and one inter-op thread), and T3: the NetVLAD layer (K = 64) on that encoder's local
feature map plus PCA whitening to 128-D, in torch. Weights are random (the cost does not depend on
them). Each figure is the median of ``--runs`` timed runs after ``--warmup`` runs; the fastest run
is printed too, since other processes on a shared machine inflate single runs. The load average
before and after is printed beside the table.

    .venv/bin/python benchmarks/bench_place.py            # table
    .venv/bin/python benchmarks/bench_place.py --json     # one JSON object
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from dslam.models.encoders import ConvEncoder, conv_macs, encoder_preset
from dslam.models.netvlad import NetVLAD, PCAWhitening


def time_ms(run: Callable[[], object], runs: int, warmup: int) -> tuple[float, float]:
    """Median and fastest wall time of ``run()`` in milliseconds."""
    for _ in range(warmup):
        run()
    times = []
    for _ in range(runs):
        tick = time.perf_counter()
        run()
        times.append((time.perf_counter() - tick) * 1e3)
    return statistics.median(times), min(times)


def ort_session(encoder: ConvEncoder, images: torch.Tensor, folder: Path):
    import onnxruntime as ort

    path = folder / f"{encoder.config.name}.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(encoder, (images,), str(path), dynamo=False, input_names=["images"], output_names=["features"])
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def bench_encoder(name: str, height: int, width: int, clusters: int, dim: int, runs: int, warmup: int, folder: Path) -> dict:
    torch.manual_seed(0)
    config = encoder_preset(name)
    encoder = ConvEncoder(config).eval()
    images = torch.rand(1, 3, height, width)
    channels, h, w = config.feature_shape(height, width)
    vlad = NetVLAD(clusters, channels).eval()
    pca = PCAWhitening(vlad.output_dim, dim).eval()
    features = torch.randn(1, channels, h, w)

    with torch.inference_mode():
        t0_torch = time_ms(lambda: encoder(images), runs, warmup)
        encoder_cl = ConvEncoder(config).eval().to(memory_format=torch.channels_last)
        encoder_cl.load_state_dict(encoder.state_dict())
        images_cl = images.contiguous(memory_format=torch.channels_last)
        t0_torch_cl = time_ms(lambda: encoder_cl(images_cl), runs, warmup)
        vlad_vectors = vlad(features)
        t3_vlad = time_ms(lambda: vlad(features), runs, warmup)
        t3_pca = time_ms(lambda: pca(vlad_vectors), runs, warmup)
        t3 = time_ms(lambda: pca(vlad(features)), runs, warmup)
    session = ort_session(encoder, images, folder)
    feed = {"images": images.numpy()}
    t0_ort = time_ms(lambda: session.run(None, feed), runs, warmup)
    with torch.inference_mode():
        reference = encoder(images).numpy()
    ort_error = float(np.abs(session.run(None, feed)[0] - reference).max())
    return {
        "encoder": name,
        "convs": config.num_convs,
        "gmac": conv_macs(config, height, width) / 1e9,
        "params_m": sum(p.numel() for p in encoder.parameters()) / 1e6,
        "local_features": [channels, h, w],
        "vlad_dim": vlad.output_dim,
        "t0_torch_ms": t0_torch[0],
        "t0_torch_fastest_ms": t0_torch[1],
        "t0_torch_channels_last_ms": t0_torch_cl[0],
        "t0_torch_channels_last_fastest_ms": t0_torch_cl[1],
        "t0_ort_ms": t0_ort[0],
        "t0_ort_fastest_ms": t0_ort[1],
        "ort_max_abs_diff": ort_error,
        "t3_ms": t3[0],
        "t3_fastest_ms": t3[1],
        "t3_vlad_ms": t3_vlad[0],
        "t3_pca_ms": t3_pca[0],
    }


def print_table(report: dict) -> None:
    print(
        f"{report['width']}x{report['height']}, batch 1, one thread, K={report['clusters']}, PCA to {report['dim']}; "
        f"median of {report['runs']} runs (fastest in brackets); load average {report['load_before'][0]:.2f} before, "
        f"{report['load_after'][0]:.2f} after"
    )
    header = f"{'encoder':<12} {'convs':>5} {'GMAC':>6} {'Mparam':>6} {'local (D,h,w)':>14} {'T0 torch ms':>16} {'torch NHWC ms':>16} {'T0 ORT ms':>16} {'T3 ms':>14} {'(VLAD + PCA)':>14}"
    print(header)
    for row in report["encoders"]:
        shape = "x".join(str(n) for n in row["local_features"])
        print(
            f"{row['encoder']:<12} {row['convs']:>5} {row['gmac']:>6.2f} {row['params_m']:>6.2f} {shape:>14} "
            f"{row['t0_torch_ms']:>7.1f} ({row['t0_torch_fastest_ms']:>6.1f}) "
            f"{row['t0_torch_channels_last_ms']:>7.1f} ({row['t0_torch_channels_last_fastest_ms']:>6.1f}) {row['t0_ort_ms']:>7.1f} ({row['t0_ort_fastest_ms']:>6.1f}) "
            f"{row['t3_ms']:>5.2f} ({row['t3_fastest_ms']:>5.2f}) {row['t3_vlad_ms']:>6.2f} + {row['t3_pca_ms']:.2f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--encoders", nargs="+", default=["light_vgg", "vgg16_conv5"], help="encoder presets")
    parser.add_argument("--runs", type=int, default=30, help="timed runs per figure (default 30)")
    parser.add_argument("--warmup", type=int, default=5, help="untimed runs first (default 5)")
    parser.add_argument("--height", type=int, default=160)
    parser.add_argument("--width", type=int, default=608)
    parser.add_argument("--clusters", type=int, default=64, help="K of the VLAD layer")
    parser.add_argument("--dim", type=int, default=128, help="code length after PCA")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    report = {
        "height": args.height, "width": args.width, "clusters": args.clusters, "dim": args.dim,
        "runs": args.runs, "warmup": args.warmup, "threads": 1, "load_before": list(os.getloadavg()),
        "cpus": os.cpu_count(), "torch": torch.__version__,
    }
    with tempfile.TemporaryDirectory() as folder:
        report["encoders"] = [
            bench_encoder(name, args.height, args.width, args.clusters, args.dim, args.runs, args.warmup, Path(folder))
            for name in args.encoders
        ]
    report["load_after"] = list(os.getloadavg())
    if args.json:
        print(json.dumps(report))
    else:
        print_table(report)


if __name__ == "__main__":
    main()
