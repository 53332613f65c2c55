"""``dslam quantize``: 8-bit fixed point of the CNNs (post-training, or fine-tuned), exported to ONNX.

``dslam quantize place --model netvlad.pt --data SEQ [SEQ ...] --frames 300 --out DIR``
    Post-training fixed point of the NetVLAD encoder: writes ``DIR/netvlad_<enc>.int8.onnx`` and
    ``.fp32.onnx`` with JSON cards holding each layer's chosen fractional bits.
``dslam quantize vo --ptq-only --model posenet.pt --data SEQ [SEQ ...] --out DIR``
    The same for the pose net (plus ``DIR/posenet.ptq.pt``, the fixed-point torch model).
``dslam quantize vo --model posenet.pt --depth-model CKPT --data SEQ [SEQ ...] --steps N --out DIR``
    Fixed-point fine-tuning (forward in fixed point, backward in float) with the depth model's
    loss; a run folder like the float trainer's, resumable with ``--resume``.
``dslam quantize depth [--model depthnet.pt] --data SEQ [SEQ ...] --out DIR [--validation SEQ ...]``
    Post-training fixed point of the depth net of the direct refinement (finest inverse depth at
    416x128): ``DIR/depthnet.int8.onnx`` and ``.fp32.onnx`` with cards holding the accuracy
    against fp32 on the validation sequences and the one-thread timing of both.

See ``docs/quant.md``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

PLACE_DESCRIPTION = (
    "Post-training 8-bit fixed point of a NetVLAD recognizer's encoder: calibrate on frames spread over the "
    "sequences, choose each layer's decimal point (fractional bits) for weights and feature maps by minimising "
    "its truncation error (Qiu et al., FPGA 2016), export QCDQ ONNX (int8) and the float encoder (fp32) with "
    "JSON cards. VLAD and PCA stay float on the host. See docs/quant.md."
)
VO_DESCRIPTION = (
    "8-bit fixed point of the pose net. With --ptq-only: post-training quantization as for `quantize place` "
    "(posenet.int8.onnx, posenet.fp32.onnx, posenet.ptq.pt). Otherwise: fixed-point fine-tuning from the "
    "calibrated net, forward in fixed point and backward in float, with the Depth-VO-Feat loss of the depth "
    "model's training run, in a run folder as `dslam train vo` writes (resumable). See docs/quant.md."
)


def register(subparsers) -> None:
    parser = subparsers.add_parser("quantize", help="8-bit fixed point of the CNNs: post-training or fine-tuned, to ONNX")
    sub = parser.add_subparsers(dest="quantize_command", required=True, metavar="WHAT")

    place = sub.add_parser("place", help="post-training fixed point of a NetVLAD encoder", description=PLACE_DESCRIPTION)
    place.add_argument("--model", required=True, type=Path, help="NetVLAD recognizer (.pt, from dslam train place)")
    _common(place)
    place.set_defaults(func=run_quantize_place)

    vo = sub.add_parser("vo", help="fixed-point pose net: fine-tuned, or post-training with --ptq-only",
                        description=VO_DESCRIPTION)
    vo.add_argument("--model", required=True, type=Path, help="float pose-net file (posenet.pt)")
    vo.add_argument("--ptq-only", action="store_true", help="post-training quantization only, no fine-tuning")
    _common(vo)
    tune = vo.add_argument_group("fine-tuning (without --ptq-only)")
    tune.add_argument("--depth-model", type=Path, metavar="CKPT",
                      help="training checkpoint (final.pt of stage 2 or 3) whose depth net and loss settings are used")
    tune.add_argument("--steps", type=int, default=1000, help="fine-tuning steps (default 1000)")
    tune.add_argument("--lr", type=float, default=1e-5, help="Adam learning rate (default 1e-5)")
    tune.add_argument("--batch", type=int, default=None, help="batch size (default: the depth model's run)")
    tune.add_argument("--stage", type=int, choices=(2, 3), default=None,
                      help="loss of stage 2 or 3 (default: the depth model's stage, at least 2)")
    tune.add_argument("--features-from", type=Path, metavar="CKPT",
                      help="stage 3: stage-1 checkpoint of the frozen feature encoder (default: the depth model's run)")
    tune.add_argument("--validation", type=Path, nargs="+", default=[], metavar="DIR",
                      help="held-out sequence folders with poses.txt for the periodic VO validation")
    tune.add_argument("--seed", type=int, default=0, help="seed of batch order and augmentation (default 0)")
    tune.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --out")
    tune.add_argument("--checkpoint-every", type=int, default=500, help="steps between checkpoints (default 500)")
    tune.add_argument("--validate-every", type=int, default=1000, help="steps between validations, 0 = at the end (default 1000)")
    tune.add_argument("--validation-frames", type=int, default=200, help="frames of each validation sequence (default 200)")
    tune.add_argument("--no-progress", action="store_true", help="no progress bar")
    vo.set_defaults(func=run_quantize_vo)
    _register_depth(sub)


DEPTH_DESCRIPTION = (
    "Post-training 8-bit fixed point of the depth net used by the direct refinement (finest inverse depth only), "
    "as for `quantize place`: calibrate on frames spread over the sequences, export depthnet.int8.onnx and "
    "depthnet.fp32.onnx with JSON cards. With --validation (sequences of another world and route; with the "
    "simulator's depth/ also abs_rel against the truth), the card holds int8 against fp32 depth differences; it "
    "always holds the one-thread ONNX Runtime timing of both files and the machine. See docs/quant.md."
)


def _register_depth(sub) -> None:
    from dslam.cli._args import image_size

    depth = sub.add_parser("depth", help="post-training fixed point of the depth net (direct refinement)",
                           description=DEPTH_DESCRIPTION)
    depth.add_argument("--model", type=Path, default=None,
                       help="depth-net file (training checkpoint or depthnet.pt; default: the shipped depthnet.pt)")
    _common(depth)
    depth.add_argument("--size", type=image_size, default=None, metavar="WxH",
                       help="input size of the net, multiples of 32 (default 416x128, the direct refinement's)")
    depth.add_argument("--head", choices=("float", "int8"), default="float",
                       help="the last conv's pre-sigmoid output: its int32 accumulator read back (float, default) "
                            "or quantized to 8 bits")
    depth.add_argument("--float-layers", nargs="*", default=None, metavar="CONV",
                       help="convolutions kept in floating point (default: enc1_1 dec5_fuse, the two at full "
                            "resolution, slower in int8 than in float in ONNX Runtime); given with no names: none, "
                            "every convolution in int8")
    depth.add_argument("--reduce-range", action="store_true",
                       help="7-bit weights: no int16 saturation on x86 CPUs without VNNI (AVX2 only)")
    depth.add_argument("--validation", type=Path, nargs="+", default=[], metavar="SEQ",
                       help="held-out sequences (another world and route) for the card's accuracy")
    depth.add_argument("--validation-frames", type=int, default=50,
                       help="validation frames spread over those sequences (default 50)")
    depth.add_argument("--timing-runs", type=int, default=30,
                       help="timed runs of each file, one thread, side by side (default 30; 0: no timing)")
    depth.set_defaults(func=run_quantize_depth)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=Path, nargs="+", metavar="SEQ",
                        help="calibration (and fine-tuning) sequence folders, KITTI layout")
    parser.add_argument("--frames", type=int, default=300,
                        help="calibration frames (pairs for the pose net) spread over the sequences (default 300)")
    parser.add_argument("--out", required=True, type=Path, help="output folder (a run folder when fine-tuning)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--camera", choices=("auto", "color", "gray"), default="auto",
                        help="which left images to calibrate on (default: colour when present)")


def _print_plan(plan) -> None:
    print(f"{'tensor':<18} {'kind':<10} {'bits':>4} {'frac':>5} {'range':>10} {'max |x|':>10} {'mean |err|':>11}")
    for t in plan.tensors:
        sign = "s" if t.signed else "u"
        max_abs = "" if t.max_abs is None else f"{t.max_abs:.4g}"
        error = "" if t.mean_abs_error is None else f"{t.mean_abs_error:.3g}"
        print(f"{t.name:<18} {t.kind:<10} {sign + str(t.bits):>4} {t.fractional_bits:>5} {t.range_max:>10.4g} "
              f"{max_abs:>10} {error:>11}")


def _check_common(args: argparse.Namespace) -> None:
    if args.frames < 1 or args.threads < 1:
        raise ValueError(f"--frames and --threads must be >= 1, got {args.frames} and {args.threads}")


def _print_result(result) -> None:
    _print_plan(result.plan)
    check = result.onnx_check
    print(f"ONNX Runtime vs PyTorch fixed point on {check['inputs']} inputs: max |diff| {check['max_abs_diff']:.3g} "
          f"({check['max_diff_steps']:.3g} output steps of {check['output_step']:.3g})")
    print(f"wrote {result.int8_onnx} (card {result.int8_card.name}) and {result.fp32_onnx}")
    if result.torch_model is not None:
        print(f"wrote {result.torch_model} (fixed-point torch model)")


def run_quantize_place(args: argparse.Namespace) -> int:
    import torch

    from dslam.quant.ptq import quantize_place_model

    _check_common(args)
    torch.set_num_threads(args.threads)
    result = quantize_place_model(args.model, args.data, args.out, frames=args.frames, camera=args.camera,
                                  command=sys.argv)
    _print_result(result)
    return 0


def run_quantize_vo(args: argparse.Namespace) -> int:
    import torch

    _check_common(args)
    if args.ptq_only:
        from dslam.quant.ptq import quantize_pose_model

        torch.set_num_threads(args.threads)
        result = quantize_pose_model(args.model, args.data, args.out, frames=args.frames, camera=args.camera,
                                     command=sys.argv)
        _print_result(result)
        return 0
    if args.depth_model is None:
        raise ValueError("fine-tuning needs --depth-model (a training checkpoint with the depth net); "
                         "use --ptq-only for post-training quantization alone")
    if args.camera != "auto":
        raise ValueError("--camera applies to --ptq-only; fine-tuning reads the training data as `dslam train vo` does")
    from dslam.quant.finetune import FinetuneConfig, finetune_pose_net

    config = FinetuneConfig(
        pose_model=str(args.model), depth_model=str(args.depth_model), data=tuple(str(d) for d in args.data),
        steps=args.steps, learning_rate=args.lr, validation=tuple(str(v) for v in args.validation),
        calibration_frames=args.frames, stage=args.stage,
        features_from=str(args.features_from) if args.features_from else None, batch_size=args.batch,
        seed=args.seed, num_threads=args.threads, checkpoint_every=args.checkpoint_every,
        validate_every=args.validate_every, validation_frames=args.validation_frames,
    )
    result = finetune_pose_net(config, args.out, resume=args.resume, command=sys.argv, progress=not args.no_progress)
    print(f"fixed-point fine-tuning: {result.step} steps in {result.run_dir}")
    _print_plan(result.plan)
    for report in result.validation:
        shown = {k: v for k, v in report.items() if k != "sequence" and isinstance(v, float)}
        print(f"  validation {report['sequence']}: " + ", ".join(f"{k} {v:.4g}" for k, v in shown.items()))
    print(f"wrote {result.pose_net_file} (fixed-point torch model) and {result.int8_onnx} (card {result.int8_card.name})")
    return 0


def run_quantize_depth(args: argparse.Namespace) -> int:
    import torch

    from dslam.quant.depth import DEFAULT_FLOAT_LAYERS, quantize_depth_model
    from dslam.vo.direct import DEFAULT_DEPTH_SIZE

    _check_common(args)
    size = args.size or DEFAULT_DEPTH_SIZE
    width, height = size
    if width % 32 or height % 32:
        raise ValueError(f"--size must be multiples of 32 (the depth net halves it five times), got {width}x{height}")
    if args.validation_frames < 1 or args.timing_runs < 0:
        raise ValueError(f"--validation-frames must be >= 1 and --timing-runs >= 0, got {args.validation_frames} "
                         f"and {args.timing_runs}")
    torch.set_num_threads(args.threads)
    result = quantize_depth_model(
        args.model, args.data, args.out, frames=args.frames, size=size, head=args.head,
        weight_bits=7 if args.reduce_range else 8,
        float_layers=DEFAULT_FLOAT_LAYERS if args.float_layers is None else args.float_layers,
        validation=args.validation, validation_frames=args.validation_frames, timing_runs=args.timing_runs,
        camera=args.camera, command=sys.argv,
    )
    _print_plan(result.plan)
    check = result.onnx_check
    print(f"ONNX Runtime vs PyTorch fixed point on {check['inputs']} inputs: inverse depth max relative difference "
          f"{check['max_rel_diff']:.3g} (median {check['median_rel_diff']:.3g})")
    if result.accuracy is not None:
        rel = result.accuracy["relative_difference"]
        print(f"int8 vs fp32 depth on {result.accuracy['frames']} validation frames: |d_int8 - d_fp32| / d_fp32 "
              f"median {rel['median']:.4f}, p90 {rel['p90']:.4f}")
        truth = result.accuracy.get("abs_rel_vs_truth")
        if truth is not None:
            print(f"abs_rel against the true depth ({truth['frames']} frames): fp32 {truth['fp32']:.4f}, "
                  f"int8 {truth['int8']:.4f}")
    if result.timing is not None:
        t = result.timing
        print(f"one thread, median of {t['runs']}: fp32 {t['fp32_ms']:.2f} ms, int8 {t['int8_ms']:.2f} ms "
              f"(CPU time {t['fp32_cpu_ms']:.2f} / {t['int8_cpu_ms']:.2f} ms)")
    print(f"AVX2 without VNNI: {result.avx2['verdict']} (largest pair sum {result.avx2['max_bound']}, "
          f"{result.avx2['worst_layer']})")
    print(f"wrote {result.int8_onnx} (card {result.int8_card.name}) and {result.fp32_onnx}")
    return 0
