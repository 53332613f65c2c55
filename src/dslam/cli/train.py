"""`dslam train`: the Depth-VO-Feat training runs and the data they are trained on.

``dslam train vo --recipe NAME --run-dir DIR [--steps N] [--resume] [--stage N]``
    Renders the recipe's simulated data (missing sequences only) into ``DIR/data`` (or
    ``--data-root``), then trains its stages into ``DIR/stage1``, ``stage2``, ``stage3``; finished
    stages are skipped. ``--steps`` sets every stage's step count (smoke runs).
``dslam train vo --data DIR [DIR ...] --stage 1|2|3 --run-dir DIR [options]``
    One stage on given sequence folders, every option of :class:`dslam.train.trainer.TrainConfig`.
    Both forms take ``--device cpu|cuda|cuda:N`` (default cpu) and ``--amp`` (mixed precision,
    CUDA only); CUDA asked for where torch sees no GPU is refused before anything is written.
``dslam train place --data DIR [DIR ...] --run-dir DIR [options]``
    NetVLAD training (:mod:`dslam.train.place`): positives and negatives from positions, triplet
    loss with hard negatives; writes ``RUN_DIR/netvlad.pt`` with PCA whitening and its card.
``dslam train place-pca --model M.pt --data DIR [DIR ...] --validation DIR [DIR ...] --out OUT.pt``
    Refit a trained recognizer's PCA whitening (:func:`dslam.train.place.refit_place_pca`): the
    whitening variant is chosen on the validation sequences, the encoder and VLAD layer are kept.
``dslam train render-data --recipe NAME --out DIR``
    Only the rendering (skips finished sequences); prints the folders.
``dslam train recipes``
    Lists the recipes.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from dslam.cli._args import image_size

VO_DESCRIPTION = (
    "Train the depth and pose CNNs (Depth-VO-Feat, three stages: 1 depth from stereo, 2 depth + odometry, "
    "3 + feature reconstruction with a frozen stage-1 encoder). Either --recipe (renders its data, trains "
    "all stages) or --data with --stage (one stage on your folders). A run folder holds config.json, "
    "command.txt, git.txt, log.jsonl (every loss term per step), validation.jsonl, checkpoints/, final.pt "
    "and posenet.pt; --resume continues from its latest checkpoint. See docs/training.md."
)

PLACE_DESCRIPTION = (
    "Train the NetVLAD place recognizer (encoder + VLAD layer, k-means initialised) with the triplet loss, "
    "weakly supervised by positions: positives within --pos-radius (other robots or revisits), hard negatives "
    "beyond --neg-radius mined from a descriptor cache (--mining hardest, NetVLAD's, or semi-hard, FaceNet's, "
    "which does not collapse the model). --init starts from a trained recognizer instead of k-means. At the end PCA whitening is fitted and RUN_DIR/netvlad.pt "
    "is written with a JSON card. The run folder holds config.json, command.txt, git.txt, log.jsonl, checkpoints/."
)


PLACE_PCA_DESCRIPTION = (
    "Refit the PCA whitening of a trained NetVLAD recognizer without retraining its CNN: VLAD vectors of the "
    "training frames give the principal directions; every whitening variant (--power x --eps-relative; power 1 "
    "full whitening, 0.5 partial, 0 plain PCA, above 1 over-whitening; eps-relative a regulariser as a fraction of the largest variance), and learned whitening "
    "(--learned-rank x --learned-shrink: Radenovic et al.'s Lw, from training frames within --radius of each other), "
    "is scored on the validation sequences (AUC, recall at 100 % precision; positives within --radius from the "
    "poses, exclusion --exclude frames); the best AUC at the model's code length is fitted and written to --out "
    "with the input's card plus a history entry. See docs/place.md."
)


def register(subparsers) -> None:
    parser = subparsers.add_parser("train", help="train the VO CNNs, render their training data")
    sub = parser.add_subparsers(dest="train_command", required=True, metavar="WHAT")

    vo = sub.add_parser("vo", help="train the depth and pose nets (a recipe, or one stage on given data)",
                        description=VO_DESCRIPTION)
    source = vo.add_mutually_exclusive_group(required=True)
    source.add_argument("--recipe", help="named recipe (dslam train recipes lists them)")
    source.add_argument("--data", type=Path, nargs="+", metavar="DIR", help="training sequence folders (KITTI layout, stereo)")
    vo.add_argument("--run-dir", required=True, type=Path, help="run folder (a recipe puts stage1/, stage2/, stage3/ in it)")
    vo.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in the run folder")
    vo.add_argument("--steps", type=int, help="training steps (a recipe: of every stage; default: the recipe's, or 1000)")
    vo.add_argument("--stage", type=int, action="append",
                    help="stage to train (with --data: 1, 2 or 3, required; with --recipe: its run folder's number, "
                         "repeat to run only some stages)")
    vo.add_argument("--no-progress", action="store_true", help="no progress bar")
    vo.add_argument("--threads", type=int, default=2,
                    help="torch threads (default 2; use 1 when other jobs share the cores, see docs/training.md)")
    vo.add_argument("--device", default="cpu", metavar="cpu|cuda|cuda:N",
                    help="where the nets and batches live (default cpu; cuda needs a CUDA build of torch and a GPU)")
    vo.add_argument("--amp", action="store_true",
                    help="mixed precision on CUDA (torch.autocast float16 + GradScaler); refused on the CPU")

    recipe = vo.add_argument_group("with --recipe")
    recipe.add_argument("--data-root", type=Path, help="where the recipe's data is rendered (default RUN_DIR/data)")

    one = vo.add_argument_group("with --data (one stage; defaults are TrainConfig's)")
    one.add_argument("--validation", type=Path, nargs="+", default=[], metavar="DIR",
                     help="held-out sequence folders with poses.txt (and depth/) for the periodic validation")
    one.add_argument("--depth-size", type=image_size, default=(608, 160), metavar="WxH",
                     help="depth net input and loss resolution, multiples of 32 (default 608x160)")
    one.add_argument("--pose-size", type=image_size, default=(608, 160), metavar="WxH",
                     help="pose net input; its FC layer is sized from it (default 608x160, the published input)")
    one.add_argument("--batch", type=int, default=4, help="batch size (default 4)")
    one.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (default 1e-4)")
    one.add_argument("--lr-final", type=float, metavar="LR",
                     help="decay the learning rate on a half cosine from --lr to this at the last step (default: constant)")
    one.add_argument("--lambda-ir", type=float, default=1.0, help="weight of image reconstruction (default 1)")
    one.add_argument("--lambda-fr", type=float, default=0.1, help="weight of feature reconstruction, stage 3 (default 0.1)")
    one.add_argument("--lambda-ds", type=float, default=10.0, help="weight of depth smoothness (default 10)")
    one.add_argument("--lambda-depth", type=float, default=0.0,
                     help="weight of the sparse depth term (not in the paper; needs depth/ in the data; default 0)")
    one.add_argument("--depth-density", type=float, default=0.1,
                     help="fraction of the pixels with a true depth the sparse depth term sees each step (default 0.1)")
    one.add_argument("--depth-max", type=float, default=80.0, metavar="M",
                     help="farthest true depth the sparse depth term uses, metres (default 80, a lidar's range)")
    one.add_argument("--num-scales", type=int, default=4, choices=(1, 2, 3, 4), help="inverse-depth scales in the losses (default 4)")
    one.add_argument("--scale-mode", choices=("native", "full_resolution"), default="native",
                     help="photometric error per scale at its own resolution, or upsampled (default native)")
    one.add_argument("--strides", type=int, nargs="+", default=[1], metavar="K",
                     help="frame gaps of the temporal neighbours t-K, t+K (default 1)")
    one.add_argument("--no-jitter", action="store_true", help="no photometric augmentation")
    one.add_argument("--seed", type=int, default=0, help="seed of initialisation, batch order and augmentation (default 0)")
    one.add_argument("--channels-last", action="store_true", help="channels-last memory format for the convolutions")
    one.add_argument("--init-from", type=Path, metavar="CKPT", help="start from this checkpoint's weights (previous stage's final.pt, or a shipped depthnet.pt)")
    one.add_argument("--features-from", type=Path, metavar="CKPT",
                     help="stage 3: checkpoint whose depth encoder, frozen, gives the features (stage 1's final.pt)")
    one.add_argument("--feature-level", type=int, default=1, help="encoder level of the features (default 1, 1/4 resolution)")
    one.add_argument("--rotation-scale", type=float, default=1.0,
                     help="factor on the pose net's rotation outputs (default 1; 0.01 puts radians and metres at one magnitude)")
    one.add_argument("--reverse-pairs", type=float, default=0.0, metavar="P",
                     help="probability that a temporal pair is fed in reverse time order (default 0)")
    one.add_argument("--checkpoint-every", type=int, default=500, help="steps between checkpoints (default 500)")
    one.add_argument("--validate-every", type=int, default=1000, help="steps between validations, 0 = at the end only (default 1000)")
    one.add_argument("--validation-frames", type=int, default=200, help="frames of each validation sequence (default 200)")
    vo.set_defaults(func=run_train_vo)

    place = sub.add_parser("place", help="train the NetVLAD place recognizer on sequences with positions",
                           description=PLACE_DESCRIPTION)
    place.add_argument("--data", type=Path, nargs="+", required=True, metavar="DIR",
                       help="training sequence folders (KITTI layout with poses.txt; world_from_origin.txt is used)")
    place.add_argument("--run-dir", required=True, type=Path, help="run folder (netvlad.pt is written there)")
    place.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in the run folder")
    place.add_argument("--steps", type=int, default=1000, help="training steps (default 1000)")
    place.add_argument("--encoder", choices=("light_vgg", "vgg16_conv5"), default="light_vgg",
                       help="encoder CNN (default light_vgg)")
    place.add_argument("--size", type=image_size, default=(608, 160), metavar="WxH",
                       help="image size of the recognizer (default 608x160)")
    place.add_argument("--clusters", type=int, default=64, help="NetVLAD clusters K (default 64)")
    place.add_argument("--dim", type=int, default=128, help="code length after PCA whitening (default 128)")
    place.add_argument("--batch", type=int, default=4, help="queries per step (default 4)")
    place.add_argument("--lr", type=float, default=1e-5, help="Adam learning rate (default 1e-5)")
    place.add_argument("--margin", type=float, default=0.1, help="triplet margin on squared distances (default 0.1)")
    place.add_argument("--pos-radius", type=float, default=6.0, help="positives within this many metres (default 6)")
    place.add_argument("--neg-radius", type=float, default=25.0, help="negatives beyond this many metres (default 25)")
    place.add_argument("--exclude-frames", type=int, default=10,
                       help="same-sequence frames this close in index are never positives (default 10)")
    place.add_argument("--refresh-every", type=int, default=250, help="steps between descriptor-cache refreshes (default 250)")
    place.add_argument("--checkpoint-every", type=int, default=250, help="steps between checkpoints (default 250)")
    place.add_argument("--seed", type=int, default=0, help="seed of initialisation, query order and mining (default 0)")
    place.add_argument("--mining", choices=("hardest", "semi-hard"), default="hardest",
                       help="negatives: the nearest (NetVLAD), or the nearest beyond the best positive (FaceNet's "
                       "semi-hard) (default hardest)")
    place.add_argument("--init", type=Path, metavar="MODEL",
                       help="start from this trained recognizer's encoder and VLAD layer (same encoder, size, K)")
    place.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    place.add_argument("--no-progress", action="store_true", help="no progress bar")
    place.set_defaults(func=run_train_place)

    pca = sub.add_parser("place-pca", help="refit a NetVLAD recognizer's PCA whitening, variant chosen on validation data",
                         description=PLACE_PCA_DESCRIPTION)
    pca.add_argument("--model", type=Path, required=True, help="trained recognizer .pt (its encoder and VLAD layer are kept)")
    pca.add_argument("--data", type=Path, nargs="+", required=True, metavar="DIR",
                     help="training sequence folders whose VLAD vectors the PCA is fitted on (no test routes)")
    pca.add_argument("--validation", type=Path, nargs="+", required=True, metavar="DIR",
                     help="held-out sequence folders with poses.txt, in worlds not used in --data (no test routes)")
    pca.add_argument("--out", type=Path, required=True, help="where the refitted recognizer is written (.pt, card beside it)")
    pca.add_argument("--every", type=int, default=1, help="every n-th training frame (default 1)")
    pca.add_argument("--validation-every", type=int, default=1, help="every n-th validation frame (default 1)")
    pca.add_argument("--power", type=float, nargs="+", default=[2.0, 1.5, 1.25, 1.0, 0.75, 0.5, 0.25, 0.0],
                     metavar="P", help="whitening powers to compare: 1 full, 0.5 partial, 0 plain PCA, above 1 "
                     "over-whitening (default 2 1.5 1.25 1 0.75 0.5 0.25 0)")
    pca.add_argument("--eps-relative", type=float, nargs="+", default=[0.0, 1e-3, 1e-2, 1e-1], metavar="E",
                     help="relative regularisers to compare, fractions of the largest variance (default 0 1e-3 1e-2 1e-1)")
    pca.add_argument("--learned-rank", type=int, nargs="*", default=[256, 384, 512], metavar="R",
                     help="learned whitening (from training frames within --radius of each other) in R principal "
                     "directions; none given: no learned variant (default 256 384 512)")
    pca.add_argument("--learned-shrink", type=float, nargs="+", default=[0.03, 0.1, 0.3], metavar="S",
                     help="diagonal loading of learned whitening's pair covariance, fraction of its mean eigenvalue "
                     "(default 0.03 0.1 0.3)")
    pca.add_argument("--reference-dims", type=int, nargs="*", default=[4096], metavar="DIM",
                     help="further code lengths scored for comparison only (default 4096)")
    pca.add_argument("--radius", type=float, default=6.0, help="validation positives within this many metres (default 6)")
    pca.add_argument("--exclude", type=int, default=50, help="validation exclusion window in frames (default 50)")
    pca.add_argument("--cache", type=Path, help="folder that keeps the VLAD vectors between runs (default: none)")
    pca.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    pca.add_argument("--no-progress", action="store_true", help="no progress bar")
    pca.set_defaults(func=run_train_place_pca)

    render = sub.add_parser("render-data", help="render a recipe's simulated sequences (skips finished ones)",
                            description="Render the training and validation sequences of a recipe into OUT/NAME "
                            "(KITTI layout with depth); sequences whose sim.json exists are skipped.")
    render.add_argument("--recipe", required=True, help="named recipe (dslam train recipes lists them)")
    render.add_argument("--out", required=True, type=Path, help="data folder")
    render.add_argument("--poses-dir", type=Path,
                        help="folder of KITTI poses files NN.txt (default: shared reference data kitti_odometry_poses)")
    render.add_argument("--no-progress", action="store_true", help="no progress bar")
    render.set_defaults(func=run_render_data)

    calib = sub.add_parser(
        "depth-calibration", help="fit a depth net's correction curve over its predicted depth on sequences with true depth",
        description="Fit the depth net's calibration curve (dslam.vo.depth_calibration: the median of true / predicted "
                    "depth per knot of predicted depth) on sequences with true depth (dslam sim --depth; the training "
                    "worlds, never a validation or test world) and write it into the model's card (MODEL.json) as "
                    "depth_calibration, with the data, frames and command it was fitted with. Prints the table.")
    calib.add_argument("--data", required=True, nargs="+", type=Path, help="sequence folders with depth/")
    calib.add_argument("--model", type=Path, help="depth net .pt (default: the shipped one; its card is updated)")
    calib.add_argument("--step", type=int, default=3, help="every STEP-th frame (default 3)")
    calib.add_argument("--min-gradient", type=float, default=None,
                       help="fit on the pixels with at least this grey gradient only (the direct alignment's 0.02: "
                            "the pixels it tracks); default: every pixel with a true depth")
    calib.add_argument("--dry-run", action="store_true", help="print the fit, write nothing")
    calib.set_defaults(func=run_depth_calibration)

    listing = sub.add_parser("recipes", help="list the training recipes", description="List the named training recipes.")
    listing.set_defaults(func=run_list_recipes)


def run_train_vo(args: argparse.Namespace) -> int:
    if args.threads < 1:
        raise ValueError(f"--threads must be at least 1, got {args.threads}")
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be at least 1, got {args.steps}")
    progress = not args.no_progress
    from dslam.train.trainer import resolve_device

    resolve_device(args.device)  # a clear error before any rendering when CUDA is asked for and absent
    if args.amp and args.device == "cpu":
        raise ValueError("--amp runs on CUDA only (torch.autocast float16 with a GradScaler); add --device cuda")
    if args.recipe:
        from dslam.train.recipes import get_recipe, train_recipe

        stages = tuple(sorted(set(args.stage))) if args.stage else None
        done = train_recipe(get_recipe(args.recipe), args.run_dir, args.data_root, steps=args.steps,
                            resume=args.resume, stages=stages, progress=progress, command=sys.argv,
                            num_threads=args.threads, device=args.device, amp=args.amp)
        for folder in done:
            print(f"finished: {folder}")
        return 0

    from dslam.train.losses import LossWeights
    from dslam.train.dataset import ColourJitter
    from dslam.train.trainer import TrainConfig, train

    if args.data_root is not None:
        raise ValueError("--data-root goes with --recipe; with --data, name the folders")
    if not args.stage or len(args.stage) != 1 or args.stage[0] not in (1, 2, 3):
        raise ValueError(f"with --data, give exactly one --stage, 1, 2 or 3 (got {args.stage})")
    config = TrainConfig(
        stage=args.stage[0],
        data=tuple(str(p) for p in args.data),
        validation=tuple(str(p) for p in args.validation),
        depth_size=args.depth_size,
        pose_size=args.pose_size,
        batch_size=args.batch,
        learning_rate=args.lr,
        learning_rate_final=args.lr_final,
        steps=1000 if args.steps is None else args.steps,
        weights=LossWeights(args.lambda_ir, args.lambda_fr, args.lambda_ds, args.lambda_depth),
        depth_supervision_density=args.depth_density,
        depth_supervision_max_m=args.depth_max,
        num_scales=args.num_scales,
        scale_mode=args.scale_mode,
        strides=tuple(args.strides),
        jitter=None if args.no_jitter else ColourJitter(),
        seed=args.seed,
        num_threads=args.threads,
        channels_last=args.channels_last,
        init_from=str(args.init_from) if args.init_from else None,
        features_from=str(args.features_from) if args.features_from else None,
        feature_level=args.feature_level,
        pose_rotation_scale=args.rotation_scale,
        reverse_pairs=args.reverse_pairs,
        checkpoint_every=args.checkpoint_every,
        validate_every=args.validate_every,
        validation_frames=args.validation_frames,
        device=args.device,
        amp=args.amp,
    )
    result = train(config, args.run_dir, resume=args.resume, command=sys.argv, progress=progress)
    print(f"stage {config.stage}: {result.step} steps in {result.run_dir}; final checkpoint {result.final_checkpoint}")
    if result.pose_net_file:
        print(f"  pose net: {result.pose_net_file}")
    for report in result.validation:
        shown = {k: v for k, v in report.items() if k != "sequence" and isinstance(v, float)}
        print(f"  validation {report['sequence']}: " + ", ".join(f"{k} {v:.4g}" for k, v in shown.items()))
    return 0


def run_train_place(args: argparse.Namespace) -> int:
    from dslam.models.encoders import encoder_preset
    from dslam.models.netvlad import PlaceConfig
    from dslam.train.place import PlaceTrainConfig, train_place

    width, height = args.size
    model = PlaceConfig(encoder=encoder_preset(args.encoder), height=height, width=width,
                        num_clusters=args.clusters, dim=args.dim)
    config = PlaceTrainConfig(
        data=tuple(str(p) for p in args.data), model=model, steps=args.steps, batch_size=args.batch,
        learning_rate=args.lr, margin=args.margin, pos_radius_m=args.pos_radius, neg_radius_m=args.neg_radius,
        exclude_frames=args.exclude_frames, refresh_every=args.refresh_every,
        checkpoint_every=args.checkpoint_every, seed=args.seed, num_threads=args.threads, mining=args.mining,
        init_model=None if args.init is None else str(args.init),
    )
    result = train_place(config, args.run_dir, resume=args.resume, command=sys.argv, progress=not args.no_progress)
    print(f"netvlad: {result.step} steps in {result.run_dir}, final loss {result.final_loss:.4g}; model {result.model_file}")
    return 0


def run_train_place_pca(args: argparse.Namespace) -> int:
    from dslam.train.place import PcaRefitConfig, learned_grid, refit_place_pca, whitening_grid

    config = PcaRefitConfig(
        model=str(args.model), data=tuple(str(p) for p in args.data),
        validation=tuple(str(p) for p in args.validation), every=args.every,
        validation_every=args.validation_every,
        variants=whitening_grid(args.power, args.eps_relative) + learned_grid(args.learned_rank, args.learned_shrink),
        reference_dims=tuple(args.reference_dims), radius_m=args.radius, exclude_frames=args.exclude,
        cache_dir=None if args.cache is None else str(args.cache), num_threads=args.threads,
    )
    result = refit_place_pca(config, args.out, command=sys.argv, progress=not args.no_progress)
    print(f"validation ({result.validation_frames} frames; PCA from {result.train_frames} training frames, "
          f"{result.matching_pairs} matching training pairs):")
    for variant in result.skipped:
        print(f"  skipped {variant.label}: rank above the training vectors' or no matching pair")
    for score in result.scores:
        chosen = score.kind == "refit" and score.variant == result.chosen and score.dim == result.dim
        mark = "  <- chosen" if chosen else ""
        print(f"  {score.dim:6d}-D {score.label:48s} AUC {score.auc:.3f}  recall@100%P {score.recall_at_100_precision:.3f}  "
              f"max F1 {score.max_f1:.3f}  recall@1 {score.recall_at_1:.3f}{mark}")
    print(f"wrote {result.model_file} ({result.chosen.label})")
    return 0


def run_depth_calibration(args: argparse.Namespace) -> int:
    import json

    from dslam.sim import kitti_camera
    from dslam.train.runs import git_state
    from dslam.vo.depth_calibration import DepthCalibration, calibration_pairs, fit_depth_calibration
    from dslam.vo.direct import SHIPPED_DEPTH_WEIGHTS, DirectRefiner

    if args.step < 1:
        raise ValueError(f"--step must be at least 1, got {args.step}")
    model = args.model or SHIPPED_DEPTH_WEIGHTS
    if model.suffix != ".pt":
        raise ValueError(f"--model must be a depth net .pt file (its card is MODEL.json), got {model}")
    card_path = model.with_suffix(".json")
    card = json.loads(card_path.read_text()) if card_path.is_file() else {}
    # the net's own answer, uncalibrated (depth() does not use the camera: only the alignment does)
    refiner = DirectRefiner.load(kitti_camera(608, 160), model, calibration=DepthCalibration())
    predicted, true = calibration_pairs(args.data, refiner.depth, step=args.step, min_gradient=args.min_gradient)
    calibration, table = fit_depth_calibration(predicted, true)
    corrected = calibration(predicted)
    before = float(np.median(np.abs(predicted - true) / true))
    after = float(np.median(np.abs(corrected - true) / true))
    print(f"{len(predicted):,} pixels of {len(args.data)} sequences; median |error| / depth {before:.4f} -> {after:.4f}")
    for row in table:
        print(f"  {row['knot_m']:6.1f} m  {row['pixels']:>10,} px  x{np.exp(row['log_correction']):.4f}")
    if args.dry_run:
        return 0
    card["depth_calibration"] = {
        **calibration.to_card(),
        "fitted_on": [str(p) for p in args.data], "step": args.step, "min_gradient": args.min_gradient,
        "pixels": int(len(predicted)),
        "median_abs_rel_before": round(before, 5), "median_abs_rel_after": round(after, 5),
        "command": " ".join(["dslam", *sys.argv[1:]]), **git_state(),
    }
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    print(f"wrote depth_calibration into {card_path}")
    return 0


def run_render_data(args: argparse.Namespace) -> int:
    from dslam.train.recipes import get_recipe, render_training_data

    for folder in render_training_data(get_recipe(args.recipe), args.out, args.poses_dir, progress=not args.no_progress):
        print(folder)
    return 0


def run_list_recipes(args: argparse.Namespace) -> int:
    from dslam.train.recipes import RECIPES

    for name, recipe in RECIPES.items():
        frames = ", ".join(
            f"stage{index} (stage {s.stage}{', +' + str(len(s.extra_train)) + ' sequences' if s.extra_train else ''}): "
            f"{s.steps} steps"
            for index, s in enumerate(recipe.stages, start=1)
        )
        extra = sum(len(s.extra_train) for s in recipe.stages)
        print(f"{name}: {len(recipe.train) + extra} training + {len(recipe.validation)} validation sequences; {frames}")
        print(f"  {recipe.description}")
    return 0
