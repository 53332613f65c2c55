"""Loop verification against the compression of the loop images: what quality do the server's checks need?

Takes the loop candidates of finished runs — a ``dslam slam --out`` folder with its sequence
(``--slam OUT=SEQUENCE``) and/or a ``dslam demo --out`` folder (``--demo OUT``, its scene's robot
folders) — reads each candidate's two images as the server gets them (the pose net's 608x160),
round-trips them through WebP at each quality, verifies the pair as the server does
(:func:`dslam.server.verify.verify_candidate` with the shipped pose net, the depth net's
refinement and the photometric check) and prints per quality: bytes per image, the decisions
(accepted / rejected, with each pair's true distance) and the translation error of the accepted
loops against the ground truth.

Run: ``.venv/bin/python benchmarks/bench_loop_images.py --slam OUT=SEQ --demo OUT [--qualities 80 50 30 20 10]``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from dslam.data.kitti import KittiSequence
from dslam.geometry import se3_inverse
from dslam.server.verify import VerifyConfig, estimator_from_pose_net, verify_candidate
from dslam.vo.cnn import load_pose_net
from dslam.vo.direct import DirectRefiner


def _pairs(slams: list[str], demos: list[Path]) -> list[tuple[Path, int, Path, int]]:
    pairs = []
    for item in slams:
        out, sequence = item.split("=", 1)
        for loop in json.loads((Path(out) / "loops.json").read_text())["loops"]:
            pairs.append((Path(sequence), loop["frame_a"], Path(sequence), loop["frame_b"]))
    for out in demos:
        for loop in json.loads((out / "metrics.json").read_text())["loops"]["loops"]:
            pairs.append((out / "scene" / f"robot_{loop['robot_a'][1:]}", loop["frame_a"],
                          out / "scene" / f"robot_{loop['robot_b'][1:]}", loop["frame_b"]))
    return pairs


def _webp(image: np.ndarray, quality: int) -> tuple[np.ndarray, int]:
    ok, stream = cv2.imencode(".webp", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_WEBP_QUALITY, quality])
    if not ok:
        raise RuntimeError("WebP encoding failed")
    return cv2.cvtColor(cv2.imdecode(stream, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB), len(stream)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--slam", nargs="*", default=[], metavar="OUT=SEQUENCE")
    parser.add_argument("--demo", nargs="*", default=[], type=Path, metavar="OUT")
    parser.add_argument("--qualities", nargs="*", type=int, default=[80, 50, 30, 20, 10])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    pairs = _pairs(args.slam, args.demo)
    if not pairs:
        parser.error("no loop candidates: give --slam OUT=SEQUENCE and/or --demo OUT")
    net = load_pose_net(None)
    estimate = estimator_from_pose_net(net)
    size = (net.config.width, net.config.height)
    sequences: dict[Path, KittiSequence] = {}

    def sequence(path: Path) -> KittiSequence:
        if path not in sequences:
            sequences[path] = KittiSequence.open(path, size=size, load_right=False)
        return sequences[path]

    def world(path: Path) -> np.ndarray:
        seq = sequence(path)
        return (seq.world_from_origin if seq.world_from_origin is not None else np.eye(4)) @ seq.poses

    camera = sequence(pairs[0][0]).camera
    depth = DirectRefiner.load(camera).depth
    results = []
    for quality in [None, *args.qualities]:
        decisions, errors, sizes = [], [], []
        for path_a, frame_a, path_b, frame_b in pairs:
            image_a, image_b = sequence(path_a).frame(frame_a).left, sequence(path_b).frame(frame_b).left
            if quality is not None:
                (image_a, bytes_a), (image_b, bytes_b) = _webp(image_a, quality), _webp(image_b, quality)
                sizes += [bytes_a, bytes_b]
            result = verify_candidate(image_a, image_b, estimate, VerifyConfig(), depth, camera)
            true = se3_inverse(world(path_a)[frame_a]) @ world(path_b)[frame_b]
            distance = float(np.linalg.norm(true[:3, 3]))
            decisions.append({"accepted": result.accepted, "reason": result.reason, "true_distance_m": round(distance, 2)})
            if result.accepted:
                errors.append(float(np.linalg.norm(true[:3, 3] - result.a_from_b[:3, 3])))
        row = {"quality": quality, "bytes_per_image": float(np.mean(sizes)) if sizes else None,
               "accepted": sum(d["accepted"] for d in decisions), "pairs": len(decisions),
               "false_accepted": sum(d["accepted"] and d["true_distance_m"] > 10.0 for d in decisions),
               "error_median_m": float(np.median(errors)) if errors else None,
               "error_max_m": float(np.max(errors)) if errors else None, "decisions": decisions}
        results.append(row)
        if not args.json:
            label = "uncompressed" if quality is None else f"WebP {quality}"
            size_text = "" if row["bytes_per_image"] is None else f", {row['bytes_per_image']:.0f} B an image"
            print(f"{label}{size_text}: {row['accepted']}/{row['pairs']} accepted ({row['false_accepted']} false), "
                  f"error median {row['error_median_m']:.3f} m, max {row['error_max_m']:.3f} m; "
                  + ", ".join(f"{'+' if d['accepted'] else '-'}{d['true_distance_m']}" for d in decisions))
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
