"""`dslam merge` and run_merge on tiny KITTI-layout sequences written here."""
import json

import numpy as np
import pytest
import torch

from dslam.cli import main
from dslam.data.kitti import write_calib, write_image, write_times
from dslam.data.trajectory import read_kitti_poses, write_kitti_poses
from dslam.geometry import relative_se3
from dslam.place.describe import save_descriptors
from dslam.server.merge import run_merge
from dslam.server.synthetic import PlaceCodeModel, drifting_odometry, polyline_route
from dslam.vo.cnn import SHIPPED_WEIGHTS

WIDTH, HEIGHT = 64, 32
NAMES = ("R0", "R1")
RECTANGLE = np.array([[0, 0], [0, 100], [50, 100], [50, 0], [0, 0]], float)


def _sequence(folder, robot_index, world_from_cam):
    """KITTI layout: calib (P2/P3), times, one image per frame whose first pixel names (robot, frame)."""
    K = np.array([[50.0, 0, WIDTH / 2 - 0.5], [0, 50.0, HEIGHT / 2 - 0.5], [0, 0, 1]])  # noqa: N806
    right = K @ np.c_[np.eye(3), [-0.5, 0, 0]]
    write_calib(folder / "calib.txt", {"P0": K @ np.c_[np.eye(3), np.zeros(3)], "P1": right, "P2": K @ np.c_[np.eye(3), np.zeros(3)], "P3": right})
    write_times(folder / "times.txt", np.arange(len(world_from_cam)) / 10.0)
    write_kitti_poses(folder / "poses.txt", world_from_cam)
    write_kitti_poses(folder / "world_from_origin.txt", np.eye(4)[None])
    rng = np.random.default_rng(robot_index)
    for frame in range(len(world_from_cam)):
        image = rng.integers(0, 255, (HEIGHT, WIDTH, 3), dtype=np.uint8)
        image[0, 0] = (robot_index, frame // 256, frame % 256)
        write_image(folder / "image_2" / f"{frame:06d}.png", image)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("merge")
    rng = np.random.default_rng(5)
    route = polyline_route(RECTANGLE)[:-1]  # 300 frames
    truth = {"R0": route, "R1": np.roll(route, -152, axis=0)}
    model = PlaceCodeModel.random(rng)
    paths = {"trajectories": {}, "codes": {}, "sequences": {}}
    for index, name in enumerate(NAMES):
        _sequence(root / name, index, truth[name])
        write_kitti_poses(root / f"{name}_est.txt", drifting_odometry(truth[name], rng))
        frames = np.arange(0, len(route), 5)
        save_descriptors(root / f"{name}_codes.npy", model.codes(truth[name][frames], rng), frames)
        paths["trajectories"][name] = root / f"{name}_est.txt"
        paths["codes"][name] = root / f"{name}_codes.npy"
        paths["sequences"][name] = root / name
    return root, truth, paths


def _args(paths, out):
    args = []
    for option in ("trajectories", "codes", "sequences"):
        args += [f"--{option}"] + [f"{name}={path}" for name, path in paths[option].items()]
    return args + ["--out", str(out)]


def test_run_merge_with_an_injected_estimator_writes_the_map(files, tmp_path):
    root, truth, paths = files

    def who(image):
        return NAMES[int(image[0, 0, 0])], int(image[0, 0, 1]) * 256 + int(image[0, 0, 2])

    def estimate(img_a, img_b):
        (robot_a, frame_a), (robot_b, frame_b) = who(img_a), who(img_b)
        return relative_se3(truth[robot_a][frame_a], truth[robot_b][frame_b])

    # The images are noise with a token in their first pixel: the depth net's photometric check
    # has nothing to see in them, so the injected estimator's answers are verified alone.
    summary = run_merge(paths["trajectories"], paths["codes"], paths["sequences"], tmp_path, estimate=estimate,
                        use_depth=False)
    assert summary["verification_without_depth"] and summary["verifications_refined"] == 0
    assert summary["joined"] == ["R0", "R1"] and summary["inter_robot_loops_verified"] >= 2
    assert summary["ate_merged_m"] < min(summary["ate_single_m"].values())
    assert summary["ground_truth"] == "world_from_origin.txt @ poses.txt"
    for name in NAMES:
        assert len(read_kitti_poses(tmp_path / f"{name}.txt").poses) == 300
    loops = json.loads((tmp_path / "loops.json").read_text())["loops"]
    assert loops and all(loop["status"] == "verified" and "verification" in loop for loop in loops)
    written = json.loads((tmp_path / "merge.json").read_text())
    assert written["ate_merged_m"] == pytest.approx(summary["ate_merged_m"])
    assert (tmp_path / "merged.png").stat().st_size > 0 and (tmp_path / "merged.json").is_file()


@pytest.mark.skipif(SHIPPED_WEIGHTS.is_file(), reason="pose-net weights are shipped now")
def test_cli_without_shipped_weights_says_so(files, tmp_path, capsys):
    _, _, paths = files
    assert main(["merge", *_args(paths, tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "no shipped pose-net weights" in err and "--model" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_cli_runs_end_to_end_with_a_pose_net_file(files, tmp_path, capsys):
    from dataclasses import asdict

    from dslam.models import PoseNet, PoseNetConfig

    _, _, paths = files
    torch.manual_seed(0)
    config = PoseNetConfig(height=HEIGHT, width=WIDTH, conv_channels=(4, 4, 8, 8, 8, 8), fc_width=8)
    model = tmp_path / "posenet.pt"
    torch.save({"pose_net": PoseNet(config).state_dict(), "pose_config": asdict(config)}, model)
    assert main(["merge", *_args(paths, tmp_path / "out"), "--model", str(model), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["candidates"] >= 2 and summary["codes"] == 120
    assert (tmp_path / "out" / "loops.json").is_file() and (tmp_path / "out" / "merge.json").is_file()


def test_cli_refuses_mismatched_robots(files, tmp_path, capsys):
    _, _, paths = files
    args = _args(paths, tmp_path / "out")
    args[args.index("--codes") + 2] = "R9=" + args[args.index("--codes") + 2].split("=", 1)[1]
    assert main(["merge", *args]) == 2
    assert "robots differ" in capsys.readouterr().err
