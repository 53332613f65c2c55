"""Place recognition on simulated KITTI test routes, one or more test worlds: 4096-D and 128-D codes.

The trained NetVLAD's raw VLAD vectors (K x D) are whitened by PCA fitted on *training* frames
(never on a test route) to 4096-D and to 128-D; the 128-D code is the one robots send (the
recogniser's own projection). Baseline: the ORB bag of binary words (:mod:`dslam.place.bow`), its
vocabulary trained on the same training frames. Ground truth: the real loop pairs of the route
each test folder was rendered from (Zhang et al., 6 m,
``../shared/data/kitti_loop_closure_6m/loop_pairs_NN.txt``, ``NN`` read from the folder's
``sim.json``; a render of frames A:B keeps the pairs with both frames inside it, renumbered) and
pairs from the simulated poses within 6 m, both with an exclusion window of ``--exclude`` frames
(a query never matches the frames just before it).

Several ``--test`` folders (e.g. KITTI 00 and 05, each in three test worlds) are scored one by
one; ``pr.json`` then also holds, per route and per code, the mean and the worst (smallest) AUC,
recall at 100 % precision and recall@1 over that route's worlds, and for the recogniser's own
code the threshold check of the server's gate: precision and recall when best matches are
accepted at cosine similarity >= ``--similarity`` (``CandidateConfig.max_distance`` 0.3 ->
0.7), and the lowest similarity from which precision is 1. With ``--cache DIR`` the VLAD vectors
are kept (:func:`dslam.train.place.sequence_vlad_vectors`), so a recogniser whose projection
alone changed is scored again without running the encoder. Writes ``pr.json`` and
``pr_<world>_<truth>.png`` into ``--out``.

Run::

    .venv/bin/python benchmarks/bench_place_pr.py --test RUNS/eval/kitti00_w7_full RUNS/eval/kitti05_w5 \
        --train RUNS/train/grid1111/robot_0 ... --no-bow --cache RUNS/cache --out RUNS/place_pr \
        [--model netvlad.pt] [--onnx netvlad_light.int8.onnx --label ' int8']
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
from dslam.eval.place import (
    LoopGroundTruth,
    PlaceResult,
    evaluate_place_recognition,
    loop_ground_truth_from_positions,
    read_loop_pairs,
)
from dslam.eval.plots import save_json, save_pr_figure
from dslam.models.netvlad import PCAWhitening, PlaceRecognizer
from dslam.place.describe import SHIPPED_PLACE_MODEL
from dslam.train.place import sequence_vlad_vectors


def route_loop_pairs(folder: Path, shared: Path | None) -> tuple[LoopGroundTruth | None, str]:
    """The real loop pairs of the KITTI route ``folder`` was rendered from, renumbered to its frames
    (``None`` when the route has no pair file), and the route's name."""
    info = json.loads((folder / "sim.json").read_text()) if (folder / "sim.json").is_file() else {}
    route = str(info.get("route", "00"))
    if shared is None or not route.isdigit():
        return None, route
    path = shared / "kitti_loop_closure_6m" / f"loop_pairs_{int(route):02d}.txt"
    if not path.is_file():
        return None, route
    truth = read_loop_pairs(path)
    start, stop = info.get("source_frames", [0, None])
    pairs = truth.pairs
    keep = (pairs[:, 1] >= start) & ((pairs[:, 0] < stop) if stop is not None else True)
    if keep.all() and start == 0:
        return truth, route
    return LoopGroundTruth.from_pairs(pairs[keep] - start, f"{path}, frames {start}:{stop} renumbered"), route


def threshold_check(result: PlaceResult, similarity: float) -> dict:
    """Precision and recall of the best matches accepted at cosine similarity >= ``similarity``,
    and the lowest similarity from which precision stays 1 (``None``: the best match is wrong)."""
    accepted = result.thresholds >= similarity
    at = int(np.count_nonzero(accepted)) - 1
    wrong = np.flatnonzero(result.precision < 1.0)
    first_wrong = int(wrong[0]) if len(wrong) else len(result.precision)
    return {
        "similarity": similarity,
        "precision": float(result.precision[at]) if at >= 0 else None,
        "recall": float(result.recall[at]) if at >= 0 else 0.0,
        "precision_1_from_similarity": float(result.thresholds[first_wrong - 1]) if first_wrong > 0 else None,
    }


def summarise(per_world: dict[str, dict[str, dict]], routes: dict[str, str]) -> dict:
    """Per route and code: mean and worst over the route's worlds of AUC, R@100%P and recall@1."""
    summary: dict[str, dict] = {}
    for route in sorted(set(routes.values())):
        worlds = [w for w in per_world if routes[w] == route]
        codes = [c for c in per_world[worlds[0]] if all(c in per_world[w] for w in worlds)]
        summary[route] = {"worlds": worlds}
        for code in codes:
            figures = {}
            for key in ("auc", "recall_at_100_precision", "recall_at_1"):
                values = [per_world[w][code][key] for w in worlds]
                figures[key] = {"mean": float(np.mean(values)), "worst": float(np.min(values))}
            summary[route][code] = figures
    return summary


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--test", type=Path, nargs="+", required=True,
                        help="simulated KITTI test-route folders (test worlds), scored one by one")
    parser.add_argument("--train", type=Path, nargs="+", required=True, help="training sequences (for the 4096-D PCA and the BoW vocabulary)")
    parser.add_argument("--train-every", type=int, default=2, help="every n-th training frame (default 2)")
    parser.add_argument("--model", type=Path, default=SHIPPED_PLACE_MODEL, help="NetVLAD .pt (default: shipped)")
    parser.add_argument("--onnx", type=Path, help="run the encoder from this ONNX file (e.g. the int8 one) instead of torch")
    parser.add_argument("--label", default="", help="suffix of the curve names (e.g. ' int8')")
    parser.add_argument("--exclude", type=int, default=50, help="exclusion window in frames (default 50)")
    parser.add_argument("--similarity", type=float, default=0.7,
                        help="server gate checked on the recogniser's code: cosine similarity (default 0.7)")
    parser.add_argument("--cache", type=Path, help="keep the VLAD vectors here (reused for the same encoder weights)")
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

    def vectors(folder: Path, every: int) -> tuple[np.ndarray, np.ndarray]:
        return sequence_vlad_vectors(recognizer, folder, every, cache_dir=args.cache, runner=runner)

    tick = time.perf_counter()
    train = np.concatenate([vectors(f, args.train_every)[0] for f in args.train])
    dims = [d for d in (4096, 128) if d < min(len(train), train.shape[1])]
    references = {dim: PCAWhitening.fit(torch.from_numpy(train), dim) for dim in dims}
    del train
    vocabulary = None
    if not args.no_bow:
        from dslam.place.describe import train_vocabulary_from_sequences

        vocabulary = train_vocabulary_from_sequences(args.train, every=10 * args.train_every)
    shared = shared_data_dir()
    own = f"NetVLAD {recognizer.code_dim}-D{args.label} (shipped projection)"
    report = {"test": [str(t) for t in args.test], "model": str(args.model),
              "encoder": "torch float" if runner is None else str(args.onnx), "exclude_frames": args.exclude,
              "train": [str(t) for t in args.train], "train_every": args.train_every, "worlds": {}}
    per_world: dict[str, dict[str, dict]] = {}
    routes: dict[str, str] = {}
    for folder in args.test:
        test, frames = vectors(folder, 1)
        descriptors = {}
        with torch.inference_mode():
            for dim, pca in references.items():
                descriptors[f"NetVLAD {dim}-D{args.label} (PCA on training frames)"] = pca(torch.from_numpy(test)).numpy()
            if recognizer.pca is not None:
                descriptors[own] = recognizer.pca(torch.from_numpy(test)).numpy()
        if vocabulary is not None:
            from dslam.place.describe import describe_sequence

            codes, bow_frames = describe_sequence(folder, vocabulary, progress=False)
            assert np.array_equal(bow_frames, frames)
            descriptors["ORB bag of binary words"] = codes
        sequence = KittiSequence.open(folder, load_right=False)
        truths = {"pose_gt": loop_ground_truth_from_positions(sequence.poses[:, :3, 3], radius_m=6.0)}
        real, route = route_loop_pairs(folder, shared)
        if real is not None:
            truths["real_gt"] = real
        world = folder.name
        routes[world] = route
        entry = {"folder": str(folder), "route": route, "frames": int(len(frames)), "results": {}}
        for truth_name, truth in truths.items():
            results = {name: evaluate_place_recognition(d, frames, truth, exclude_frames=args.exclude)
                       for name, d in descriptors.items()}
            entry["results"][truth_name] = {"ground_truth": truth.source,
                                            **{name: r.to_dict() for name, r in results.items()}}
            if own in results:
                entry["results"][truth_name]["threshold_check"] = threshold_check(results[own], args.similarity)
            save_pr_figure(args.out / f"pr_{world}_{truth_name}.png", results,
                           title=f"simulated KITTI {route}, {world}, {truth_name}")
            print(f"{world} (KITTI {route}), ground truth {truth_name}:")
            for name, r in results.items():
                print(f"  {name:48s} AUC {r.auc:.3f}  recall@100%P {r.recall_at_100_precision:.3f}  "
                      f"max F1 {r.max_f1:.3f}  recall@1 {r.recall_at_1:.3f}")
            if own in results:
                print(f"  threshold check: {entry['results'][truth_name]['threshold_check']}")
        per_world[world] = {n: v for n, v in entry["results"].get("real_gt", entry["results"]["pose_gt"]).items()
                            if isinstance(v, dict) and "auc" in v}
        report["worlds"][world] = entry
    report["describe_and_score_s"] = time.perf_counter() - tick
    report["summary_real_gt"] = summarise(per_world, routes)
    for route, figures in report["summary_real_gt"].items():
        print(f"KITTI {route} over {len(figures['worlds'])} worlds (mean / worst):")
        for code, values in figures.items():
            if code == "worlds":
                continue
            print(f"  {code:48s} " + "  ".join(f"{k} {v['mean']:.3f} / {v['worst']:.3f}" for k, v in values.items()))
    save_json(args.out / "pr.json", report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
