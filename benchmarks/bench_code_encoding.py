"""Place codes on the wire: does int8 (166 B) lose what float16 (290 B) finds?

Reads a demo run's transmitted codes (``agents/<robot>/codes.npy`` with ``codes.frames.npy``) and
its scene's ground truth (``scene/robot_k/poses.txt`` moved into one world by
``world_from_origin.txt``), round-trips every code through each encoding of
:class:`dslam.comm.messages.PlaceCode`, and prints per encoding: the nearest-neighbour recall at
6 m (queries with a true match at 6 m whose nearest code, own frames closer than 100 left out, is
one), the candidates of the server's :class:`~dslam.server.candidates.CandidateDetector` fed the
codes in frame order, how many of them are false (> 10 m apart), and the largest change of a
cosine distance against the float32 codes.

Run: ``.venv/bin/python benchmarks/bench_code_encoding.py RUN_DIR [--json]`` (RUN_DIR: a ``dslam
demo --out`` folder).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from dslam.comm.messages import CodeEncoding, PlaceCode, decode, encode
from dslam.data.trajectory import read_kitti_poses
from dslam.server.candidates import CandidateConfig, CandidateDetector


def _load(run: Path):
    robots = json.loads((run / "scene" / "robots.json").read_text())["robots"]
    codes, frames, positions = {}, {}, {}
    for entry in robots:
        name, folder = f"r{entry['id']}", run / "scene" / entry["folder"]
        world = np.eye(4)
        world[:3] = np.loadtxt(folder / "world_from_origin.txt").reshape(3, 4)
        positions[name] = np.einsum("ij,njk->nik", world, read_kitti_poses(folder / "poses.txt").poses)[:, :3, 3]
        codes[name] = np.load(run / "agents" / name / "codes.npy").astype(np.float32)
        frames[name] = np.load(run / "agents" / name / "codes.frames.npy").astype(np.int64)
    return codes, frames, positions


def _round_trip(codes: np.ndarray, encoding: CodeEncoding | None) -> np.ndarray:
    if encoding is None:
        return codes
    return np.stack([decode(encode(PlaceCode(robot="r0", time_s=0.0, frame=0, code=code, encoding=encoding))).code
                     for code in codes]).astype(np.float32)


def evaluate(run: Path) -> dict:
    codes, frames, positions = _load(run)
    names = list(codes)
    robot_of = np.concatenate([[k] * len(frames[name]) for k, name in enumerate(names)])
    frame_of = np.concatenate([frames[name] for name in names])
    where = np.concatenate([positions[name][frames[name]] for name in names])
    true_distance = np.linalg.norm(where[:, None] - where[None], axis=2)
    comparable = (robot_of[:, None] != robot_of[None]) | (np.abs(frame_of[:, None] - frame_of[None]) >= 100)
    np.fill_diagonal(comparable, False)
    true = comparable & (true_distance < 6.0)
    queries = np.flatnonzero(true.any(axis=1))

    def cosine(stack):
        unit = stack / np.linalg.norm(stack, axis=1, keepdims=True)
        return 1.0 - unit @ unit.T

    reference = cosine(np.concatenate([codes[name] for name in names]))
    out = {"run": str(run), "queries_with_a_true_match": int(len(queries))}
    for label, encoding in (("float32", None), ("float16", CodeEncoding.FLOAT16), ("int8", CodeEncoding.INT8)):
        sent = {name: _round_trip(codes[name], encoding) for name in names}
        distance = cosine(np.concatenate([sent[name] for name in names]))
        nearest = np.argmin(np.where(comparable, distance, np.inf), axis=1)
        detector = CandidateDetector(codes[names[0]].shape[1], CandidateConfig())
        candidates = []
        for frame, name, row in sorted((int(f), name, row) for name in names for row, f in enumerate(frames[name])):
            candidates += detector.add_code(name, frame, sent[name][row])
        false = sum(np.linalg.norm(positions[c.robot_a][c.frame_a] - positions[c.robot_b][c.frame_b]) > 10.0 for c in candidates)
        out[label] = {
            "recall_at_1_6m": float(np.mean(true[queries, nearest[queries]])) if len(queries) else None,
            "candidates": len(candidates),
            "false_candidates": int(false),
            "max_cosine_change": float(np.abs(distance - reference).max()),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a dslam demo --out folder")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    result = evaluate(args.run)
    if args.json:
        print(json.dumps(result))
        return
    print(f"{result['run']}: {result['queries_with_a_true_match']} codes with a true match at 6 m")
    for label in ("float32", "float16", "int8"):
        r = result[label]
        print(f"  {label:8s} recall@1 {r['recall_at_1_6m']:.3f}, {r['candidates']} candidates ({r['false_candidates']} false), "
              f"cosine distances move by <= {r['max_cosine_change']:.4f}")


if __name__ == "__main__":
    main()
