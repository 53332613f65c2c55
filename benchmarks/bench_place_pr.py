"""Place recognition on the simulated KITTI 00 route: the paper's fig. 8 (float curves), 4096-D and 128-D.

The trained NetVLAD's raw VLAD vectors (K x D) are whitened by PCA fitted on *training* frames
(never on the test route) to 4096-D and to 128-D; the 128-D code is the one robots send (the
recogniser's own PCA). Baseline: the ORB bag of binary words (:mod:`dslam.place.bow`), its
vocabulary trained on the same training frames. Ground truth: the real KITTI 00 loop pairs
(Zhang et al., 6 m, ``../shared/data/kitti_loop_closure_6m/loop_pairs_00.txt``) and pairs from
the simulated poses within 6 m, both with an exclusion window of ``--exclude`` frames (a query
never matches the frames just before it). Writes ``pr.json``, ``pr_real_gt.png`` and
``pr_pose_gt.png`` into ``--out``.

Run::

    .venv/bin/python benchmarks/bench_place_pr.py --test RUNS/eval/kitti00_w100 \
        --train RUNS/sim-s1/data/grid1101_r0_w1101 ... --out RUNS/place_pr [--model netvlad.pt]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from dslam.data.kitti import KittiSequence
from dslam.data.reference import shared_data_dir
from dslam.eval.place import LoopGroundTruth, evaluate_place_recognition, loop_ground_truth_from_positions, read_loop_pairs
from dslam.eval.plots import save_json, save_pr_figure
from dslam.models.netvlad import PCAWhitening, PlaceRecognizer
from dslam.place.describe import SHIPPED_PLACE_MODEL


def vlad_vectors(recognizer: PlaceRecognizer, folder: Path, every: int, batch: int = 8,
                 runner=None) -> tuple[np.ndarray, np.ndarray]:
    """Raw (L2-normalised) VLAD vectors of every ``every``-th left frame of ``folder``, and the frames.
    ``runner``: an ONNX Runtime encoder (:func:`dslam.runtime.models.load_place_runner`) instead of
    the recogniser's own float CNN."""
    sequence = KittiSequence.open(folder, size=recognizer.input_size, load_right=False)
    frames = np.arange(0, len(sequence), every)
    out = []
    with torch.inference_mode():
        for start in range(0, len(frames), batch):
            images = np.stack([sequence.frame(int(f)).left for f in frames[start:start + batch]])
            if runner is not None:
                features = torch.from_numpy(runner(images))
            else:
                features = recognizer.cnn(torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0))
            out.append(recognizer.vlad_vectors(features).numpy())
    return np.concatenate(out), frames


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--test", type=Path, required=True, help="simulated KITTI 00 sequence folder (test world)")
    parser.add_argument("--train", type=Path, nargs="+", required=True, help="training sequences (for the 4096-D PCA and the BoW vocabulary)")
    parser.add_argument("--train-every", type=int, default=2, help="every n-th training frame (default 2)")
    parser.add_argument("--model", type=Path, default=SHIPPED_PLACE_MODEL, help="NetVLAD .pt (default: shipped)")
    parser.add_argument("--onnx", type=Path, help="run the encoder from this ONNX file (e.g. the int8 one) instead of torch")
    parser.add_argument("--label", default="", help="suffix of the curve names (e.g. ' int8')")
    parser.add_argument("--exclude", type=int, default=50, help="exclusion window in frames (default 50)")
    parser.add_argument("--no-bow", action="store_true", help="skip the bag-of-words baseline")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    args = parser.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    recognizer = PlaceRecognizer.load(args.model).eval()
    runner = None
    if args.onnx is not None:
        from dslam.runtime.models import load_place_runner

        runner = load_place_runner("int8" if "int8" in args.onnx.name else "fp32", path=args.onnx)

    tick = time.perf_counter()
    train = np.concatenate([vlad_vectors(recognizer, f, args.train_every, runner=runner)[0] for f in args.train])
    test, frames = vlad_vectors(recognizer, args.test, 1, runner=runner)
    describe_s = time.perf_counter() - tick
    dims = [d for d in (4096, 128) if d < min(len(train), train.shape[1])]
    descriptors = {}
    for dim in dims:
        pca = PCAWhitening.fit(torch.from_numpy(train), dim)
        with torch.inference_mode():
            descriptors[f"NetVLAD {dim}-D{args.label} (PCA on training frames)"] = pca(torch.from_numpy(test)).numpy()
    if recognizer.pca is not None:
        with torch.inference_mode():
            descriptors[f"NetVLAD {recognizer.code_dim}-D{args.label} (shipped projection)"] = recognizer.pca(torch.from_numpy(test)).numpy()

    if not args.no_bow:
        from dslam.place.describe import describe_sequence, train_vocabulary_from_sequences

        vocabulary = train_vocabulary_from_sequences(args.train, every=10 * args.train_every)
        codes, bow_frames = describe_sequence(args.test, vocabulary, progress=False)
        assert np.array_equal(bow_frames, frames)
        descriptors["ORB bag of binary words"] = codes

    sequence = KittiSequence.open(args.test, load_right=False)
    truths = {"pose_gt": loop_ground_truth_from_positions(sequence.poses[:, :3, 3], radius_m=6.0)}
    shared = shared_data_dir()
    pairs = None if shared is None else shared / "kitti_loop_closure_6m" / "loop_pairs_00.txt"
    if pairs is not None and pairs.is_file():
        truths["real_gt"] = read_loop_pairs(pairs)
    report = {"test": str(args.test), "model": str(args.model), "exclude_frames": args.exclude,
              "train_vectors": int(len(train)), "describe_s": describe_s, "results": {}}
    for truth_name, truth in truths.items():
        results = {name: evaluate_place_recognition(d, frames, truth, exclude_frames=args.exclude)
                   for name, d in descriptors.items()}
        report["results"][truth_name] = {name: r.to_dict() for name, r in results.items()}
        save_pr_figure(args.out / f"pr_{truth_name}.png", results, title=f"simulated KITTI 00, {truth_name}")
        print(f"ground truth {truth_name}:")
        for name, r in results.items():
            print(f"  {name:45s} AUC {r.auc:.3f}  recall@100%P {r.recall_at_100_precision:.3f}  "
                  f"max F1 {r.max_f1:.3f}  recall@1 {r.recall_at_1:.3f}")
    save_json(args.out / "pr.json", report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
