"""``dslam place``: describe a sequence's frames with a place recogniser; build the BoW baseline."""
from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    parser = subparsers.add_parser("place", help="place recognition: describe frames, build the bag-of-words baseline")
    sub = parser.add_subparsers(dest="place_command", required=True, metavar="WHAT")

    describe = sub.add_parser(
        "describe",
        help="write one place code per described frame (D.npy, with the frame indices in D.frames.npy)",
        description="Describe the left images of a KITTI-layout sequence with a place recogniser (a NetVLAD "
        ".pt or a bag-of-words .npz) and write D.npy (one code a row) and D.frames.npy (each row's frame), "
        "the files `dslam eval place` reads.",
    )
    describe.add_argument("--sequence", required=True, type=Path, help="sequence folder (KITTI layout)")
    describe.add_argument("--out", required=True, type=Path, help="descriptor file to write (D.npy)")
    describe.add_argument("--every", type=int, default=1, help="describe every N-th frame (default: 1)")
    describe.add_argument(
        "--model", type=Path, default=None,
        help="a NetVLAD recogniser (.pt) or a bag-of-words vocabulary (.npz); default: the shipped NetVLAD model",
    )
    describe.add_argument("--precision", choices=("int8", "fp32", "torch"), default="int8",
                          help="NetVLAD encoder: int8 (default) or fp32 through ONNX Runtime (the ONNX file of --onnx, "
                               "else the shipped one of the model's encoder), or torch (float, no ONNX file needed); "
                               "VLAD + PCA run in float on the host either way")
    describe.add_argument("--onnx", type=Path, help="ONNX file of the NetVLAD encoder (default: the shipped one)")
    describe.add_argument("--batch", type=int, default=8, help="images per forward pass (default: 8)")
    describe.add_argument("--camera", choices=("auto", "color", "gray"), default="auto",
                          help="which stereo pair's left images to read (default: colour when present)")
    describe.add_argument("--no-progress", action="store_true", help="no progress bar")
    describe.set_defaults(func=_describe)

    vocabulary = sub.add_parser(
        "vocabulary",
        help="learn the ORB bag-of-words baseline's vocabulary from training sequences",
        description="Learn binary ORB words (k-majority) and their idf weights from every N-th frame of "
        "the given sequences; the .npz it writes is a --model for `dslam place describe`.",
    )
    vocabulary.add_argument("--sequence", required=True, nargs="+", type=Path, help="training sequence folders")
    vocabulary.add_argument("--out", required=True, type=Path, help="vocabulary file to write (.npz)")
    vocabulary.add_argument("--words", type=int, default=1000, help="vocabulary size (default: 1000)")
    vocabulary.add_argument("--orb-features", type=int, default=500, help="ORB keypoints per image (default: 500)")
    vocabulary.add_argument("--every", type=int, default=5, help="use every N-th frame (default: 5)")
    vocabulary.add_argument("--seed", type=int, default=0, help="seed of the clustering (default: 0)")
    vocabulary.set_defaults(func=_vocabulary)


def _describe(args: argparse.Namespace) -> int:
    from dslam.place.describe import SHIPPED_PLACE_MODEL, describe_sequence_to_file

    if args.every < 1 or args.batch < 1:
        raise ValueError(f"--every and --batch must be >= 1, got {args.every} and {args.batch}")
    model = args.model
    if model is None:
        if not SHIPPED_PLACE_MODEL.is_file():
            raise FileNotFoundError(
                f"no place-recognition model ships yet ({SHIPPED_PLACE_MODEL}); pass --model PATH: a NetVLAD "
                "recogniser (.pt) or a bag-of-words vocabulary made with `dslam place vocabulary` (.npz)"
            )
        model = SHIPPED_PLACE_MODEL
    if Path(model).suffix == ".npz" or args.precision == "torch":
        if args.onnx is not None:
            raise ValueError("--onnx goes with --precision int8 or fp32 and a NetVLAD model")
        describer, how = model, "float, torch" if Path(model).suffix != ".npz" else "bag of words"
    else:
        from dslam.runtime.models import load_place_describer

        describer = load_place_describer(args.precision, model=model, onnx_path=args.onnx)
        how = f"encoder {describer.runner.source} ({args.precision}, ONNX Runtime), VLAD + PCA float"
    if isinstance(describer, Path):
        out = describe_sequence_to_file(
            args.sequence, describer, args.out, every=args.every, batch=args.batch, camera=args.camera,
            progress=not args.no_progress,
        )
    else:
        from dslam.place.describe import describe_sequence, save_descriptors

        codes, frames = describe_sequence(args.sequence, describer, every=args.every, batch=args.batch,
                                          camera=args.camera, progress=not args.no_progress)
        out = save_descriptors(args.out, codes, frames)
    print(f"wrote {out} and {out.with_suffix('.frames.npy').name} (model {model}; {how})")
    return 0


def _vocabulary(args: argparse.Namespace) -> int:
    from dslam.place.bow import BowConfig
    from dslam.place.describe import train_vocabulary_from_sequences

    config = BowConfig(words=args.words, orb_features=args.orb_features)
    vocabulary = train_vocabulary_from_sequences(args.sequence, config, every=args.every, seed=args.seed)
    path = vocabulary.save(args.out)
    print(f"wrote {path}: {len(vocabulary.words)} words from {len(args.sequence)} sequence(s)")
    return 0
