"""Seconds per training step of the Depth-VO-Feat trainer, for the settings docs/training.md compares.

Random images (the cost does not depend on their content); each setting runs ``--warmup`` steps,
then reports the median and the fastest of ``--steps`` timed steps (other processes on a shared
machine inflate single steps several-fold; the fastest is the uncontended cost). One line per
setting.

    .venv/bin/python benchmarks/bench_train_step.py --threads 2
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from dslam.geometry import PinholeCamera
from dslam.train.trainer import Stage, TrainConfig, Trainer

CAMERA_608 = PinholeCamera(352.19, 305.90, 297.23, 78.53, 608, 160)


def fake_batch(batch_size: int, size: tuple[int, int], seed: int) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    width, height = size
    camera = CAMERA_608.scaled(width, height)
    images = {key: torch.rand(batch_size, 3, height, width, generator=generator)
              for key in ("target", "stereo", "previous", "next")}
    return images | {
        "K": torch.tensor(camera.K, dtype=torch.float32).expand(batch_size, 3, 3).contiguous(),
        "baseline_m": torch.full((batch_size,), 0.54),
    }


def time_setting(config: TrainConfig, steps: int, warmup: int) -> tuple[float, float]:
    trainer = Trainer(config, initialise=False)
    batch = fake_batch(config.batch_size, config.load_size, config.seed)
    times = []
    for index in range(warmup + steps):
        tick = time.perf_counter()
        trainer.train_step(batch)
        if index >= warmup:
            times.append(time.perf_counter() - tick)
    return statistics.median(times), min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--quick", action="store_true", help="only the first six settings (the recipe's and their baselines)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    # (stage, depth size, num_scales, channels_last); the first five are what docs/training.md compares.
    settings = [
        (1, (608, 160), 4, False),
        (1, (608, 160), 4, True),
        (1, (416, 128), 4, True),
        (2, (608, 160), 4, False),
        (2, (608, 160), 4, True),
        (3, (608, 160), 4, True),
    ]
    if not args.quick:
        settings += [
            (1, (416, 128), 4, False),
            (1, (384, 96), 4, True),
            (1, (608, 160), 1, True),
            (2, (416, 128), 4, True),
            (2, (608, 160), 1, True),
        ]
    print(f"threads {args.threads}, batch {args.batch}, {args.steps} timed steps after {args.warmup} warm-up steps")
    for stage, depth_size, scales, channels_last in settings:
        config = TrainConfig(
            stage=stage, data=("unused",), depth_size=depth_size, batch_size=args.batch, num_scales=scales,
            channels_last=channels_last, num_threads=args.threads,
            features_from="unused" if stage == Stage.FEATURES else None,
        )
        median, fastest = time_setting(config, args.steps, args.warmup)
        print(f"stage {stage}  depth {depth_size[0]}x{depth_size[1]}  scales {scales}  "
              f"channels_last {channels_last!s:5}  median {median:.3f} s/step  fastest {fastest:.3f} s/step", flush=True)


if __name__ == "__main__":
    main()
