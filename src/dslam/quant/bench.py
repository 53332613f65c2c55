"""fp32 against int8 latency of the CNNs in ONNX Runtime, measured side by side (``dslam bench models``).

For each model (pose net, light VGG place encoder, VGG-16 place encoder) the fp32 and the int8
session run the same input in alternation (fp32 then int8, then int8 then fp32, ...), so that
both see the same load on a shared machine; each figure is the median of ``runs`` timed runs
after ``warmup`` untimed ones, at each thread count asked for; at one thread the CPU time of
the computing thread is reported too (:class:`ModelTiming`). Batch 1, 608x160 (the shipped
models' size; random-init models are built at it).

Models come from the package's weights folder (:data:`dslam.runtime.models.WEIGHTS_DIR`) when
both ``<stem>.fp32.onnx`` and ``<stem>.int8.onnx`` are there (``source: "shipped"``); otherwise
from randomly initialised float models, quantized with decimal points calibrated on random inputs
(``source: "random-init"``, with a note): latency does not depend on the weights' values, so the
timings hold, but such models compute nothing useful.
"""
from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

__all__ = ["BENCH_MODELS", "ModelTiming", "benchmark_models", "format_table", "model_files", "time_side_by_side"]

#: Model names (file stems) and the float model each is built from when none ships.
BENCH_MODELS = ("posenet", "netvlad_light", "netvlad_vgg16")
NETWORK_SIZE = (608, 160)


@dataclass(frozen=True)
class ModelTiming:
    """One model at one thread count: median (and fastest) latency in ms, ``ratio = fp32 / int8``.

    ``fp32_cpu_ms`` / ``int8_cpu_ms`` (one thread only, else ``None``): median CPU time of the
    calling thread, on which ONNX Runtime computes when it has one intra-op thread. It leaves out
    the time other processes held the core, so on a loaded machine it estimates the latency on a
    core of one's own (cache and memory sharing still count).
    """

    model: str
    source: str
    threads: int
    input_shape: tuple[int, ...]
    fp32_ms: float
    int8_ms: float
    ratio: float
    fp32_min_ms: float
    int8_min_ms: float
    runs: int
    fp32_cpu_ms: float | None = None
    int8_cpu_ms: float | None = None


def _random_models(name: str, folder: Path, seed: int) -> tuple[Path, Path]:
    """Random-init float model ``name``, its fp32 and int8 ONNX in ``folder`` (module docstring)."""
    import torch

    from dslam.models.encoders import LIGHT_VGG, VGG16_CONV5, ConvEncoder
    from dslam.models.pose_net import PoseNet, PoseNetConfig
    from dslam.quant.calibrate import calibrate_encoder, calibrate_pose_net
    from dslam.quant.export import export_fp32_onnx, export_int8_onnx
    from dslam.quant.models import QuantEncoder, QuantPoseNet

    width, height = NETWORK_SIZE
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        if name == "posenet":
            model = PoseNet(PoseNetConfig(height=height, width=width)).eval()
        elif name in ("netvlad_light", "netvlad_vgg16"):
            model = ConvEncoder(LIGHT_VGG if name == "netvlad_light" else VGG16_CONV5).eval()
        else:
            raise ValueError(f"unknown model {name!r} (expected one of {BENCH_MODELS})")
        channels = model.config.input_channels if name == "posenet" else model.config.in_channels
        inputs = torch.rand(2, channels, height, width)
    if name == "posenet":
        fixed = QuantPoseNet.from_float(model, calibrate_pose_net(model, [inputs]))
    else:
        fixed = QuantEncoder.from_float(model, calibrate_encoder(model, [inputs]))
    fp32 = export_fp32_onnx(model, inputs[:1], folder / f"{name}.fp32.onnx")
    int8 = export_int8_onnx(fixed, inputs[:1], folder / f"{name}.int8.onnx")
    return fp32, int8


def _shipped_float_onnx(name: str, folder: Path) -> Path | None:
    """The shipped float model ``name`` (``posenet.pt`` / ``netvlad.pt``) as fp32 ONNX in ``folder``, or None."""
    import torch

    from dslam.quant.export import export_fp32_onnx

    width, height = NETWORK_SIZE
    if name == "posenet":
        from dslam.vo.cnn import SHIPPED_WEIGHTS, load_pose_net

        if not SHIPPED_WEIGHTS.is_file():
            return None
        model = load_pose_net(None)
        example = torch.rand(1, model.config.input_channels, model.config.height, model.config.width)
    else:
        from dslam.models.netvlad import PlaceRecognizer
        from dslam.place.describe import SHIPPED_PLACE_MODEL
        from dslam.runtime.models import encoder_file_stem

        if not SHIPPED_PLACE_MODEL.is_file():
            return None
        recognizer = PlaceRecognizer.load(SHIPPED_PLACE_MODEL)
        if encoder_file_stem(recognizer.config.encoder.name) != name:
            return None
        model = recognizer.encoder
        example = torch.rand(1, model.config.in_channels, height, width)
    return export_fp32_onnx(model, example, folder / f"{name}.fp32.onnx")


def model_files(name: str, weights_dir: str | Path | None, scratch: Path, seed: int = 0) -> tuple[Path, Path, str]:
    """``(fp32 path, int8 path, source)`` of a model: shipped files, else random-init ones in ``scratch``."""
    from dslam.runtime.models import WEIGHTS_DIR, onnx_file_name

    folder = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
    fp32, int8 = folder / onnx_file_name(name, "fp32"), folder / onnx_file_name(name, "int8")
    if fp32.is_file() and int8.is_file():
        return fp32, int8, "shipped"
    if int8.is_file() and weights_dir is None:
        exported = _shipped_float_onnx(name, scratch)
        if exported is not None:  # the fp32 file does not ship: export it from the shipped float weights
            return exported, int8, "shipped (fp32 exported from the .pt)"
    fp32, int8 = _random_models(name, scratch, seed)
    return fp32, int8, "random-init"


def time_side_by_side(
    runners: dict[str, object], batch: np.ndarray, runs: int, warmup: int
) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """``(wall, cpu)``: wall times and calling-thread CPU times (ms) of each runner's ``run(batch)``,
    interleaved, the order swapped every round."""
    if runs < 1 or warmup < 0:
        raise ValueError(f"runs must be >= 1 and warmup >= 0, got runs={runs}, warmup={warmup}")
    names = list(runners)
    for _ in range(warmup):
        for name in names:
            runners[name].run(batch)
    wall: dict[str, list[float]] = {name: [] for name in names}
    cpu: dict[str, list[float]] = {name: [] for name in names}
    for index in range(runs):
        for name in names if index % 2 == 0 else names[::-1]:
            tick, cpu_tick = time.perf_counter(), time.thread_time()
            runners[name].run(batch)
            wall[name].append((time.perf_counter() - tick) * 1e3)
            cpu[name].append((time.thread_time() - cpu_tick) * 1e3)
    return wall, cpu


def _machine() -> dict:
    import onnxruntime as ort

    return {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor() or None,
            "onnxruntime": ort.__version__, "load_average_1m_before": os.getloadavg()[0]}


def benchmark_models(
    models: Sequence[str] = BENCH_MODELS,
    threads: Sequence[int] = (1, 2),
    runs: int = 30,
    warmup: int = 5,
    weights_dir: str | Path | None = None,
    spin: bool = False,
    seed: int = 0,
) -> dict:
    """fp32 and int8 latency of each model at each thread count (module docstring), as a JSON-ready dict.

    Keys: ``machine`` (cores, platform, ONNX Runtime version, 1-minute load average before and
    after), ``settings`` (runs, warm-up, input size, spinning), ``models`` (one
    :class:`ModelTiming` dict per model and thread count) and ``notes`` (which models are random).
    """
    from dslam.onnx_session import make_session
    from dslam.runtime.models import OnnxModel

    unknown = [name for name in models if name not in BENCH_MODELS]
    if unknown or not models:
        raise ValueError(f"unknown models {unknown} (expected some of {BENCH_MODELS})")
    if not threads or any(t < 1 for t in threads):
        raise ValueError(f"thread counts must be >= 1, got {list(threads)}")
    report = {"machine": _machine(),
              "settings": {"runs": runs, "warmup": warmup, "input_size": list(NETWORK_SIZE), "batch": 1,
                           "spin": spin, "statistic": "median of runs, fp32 and int8 interleaved"},
              "models": [], "notes": []}
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory(prefix="dslam-bench-") as scratch:
        for name in models:
            fp32_path, int8_path, source = model_files(name, weights_dir, Path(scratch), seed)
            if source != "shipped":
                report["notes"].append(f"{name}: no shipped {fp32_path.name} + {int8_path.name}; random-init models "
                                       "(int8 decimal points from random inputs): timings hold, outputs are meaningless")
            for count in threads:
                runners = {precision: OnnxModel(make_session(path, count, spin), precision, str(path), count)
                           for precision, path in (("fp32", fp32_path), ("int8", int8_path))}
                shape = (1, runners["fp32"].input_channels, runners["fp32"].height, runners["fp32"].width)
                batch = (rng.integers(0, 256, size=shape) / 255.0).astype(np.float32)
                times, cpu = time_side_by_side(runners, batch, runs, warmup)
                fp32_ms, int8_ms = statistics.median(times["fp32"]), statistics.median(times["int8"])
                one = count == 1  # one intra-op thread: ONNX Runtime computes on the calling thread
                report["models"].append(asdict(ModelTiming(
                    name, source, count, shape, fp32_ms, int8_ms, fp32_ms / int8_ms,
                    min(times["fp32"]), min(times["int8"]), runs,
                    statistics.median(cpu["fp32"]) if one else None, statistics.median(cpu["int8"]) if one else None,
                )))
    report["machine"]["load_average_1m_after"] = os.getloadavg()[0]
    return report


def format_table(report: dict) -> str:
    """The report as a text table (one row per model and thread count)."""
    lines = [f"{'model':<15} {'source':<12} {'threads':>7} {'fp32 ms':>9} {'int8 ms':>9} {'ratio':>6} "
             f"{'fp32 cpu':>9} {'int8 cpu':>9}"]
    for row in report["models"]:
        cpu = "".join(f" {row[key]:>9.2f}" if row[key] is not None else f" {'':>9}"
                      for key in ("fp32_cpu_ms", "int8_cpu_ms"))
        lines.append(f"{row['model']:<15} {row['source']:<12} {row['threads']:>7} {row['fp32_ms']:>9.2f} "
                     f"{row['int8_ms']:>9.2f} {row['ratio']:>6.2f}{cpu}")
    machine = report["machine"]
    lines.append(f"median of {report['settings']['runs']} runs after {report['settings']['warmup']} warm-up, "
                 f"{machine['cpu_count']} cores, load average {machine['load_average_1m_before']:.2f} before, "
                 f"{machine['load_average_1m_after']:.2f} after")
    lines += [f"note: {note}" for note in report["notes"]]
    return "\n".join(lines)
