"""The Depth-VO-Feat training dataset on a tiny KITTI-layout folder written by the test.

The folder holds a smooth seeded texture seen by a rig driving straight ahead at 1 m per frame:
the images only need to be distinct per frame, the poses and calibration exactly known.
Other train/VO tests import :func:`write_tiny_sequence` from here.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dslam.data.kitti import write_calib, write_depth_png, write_image, write_times
from dslam.data.trajectory import write_kitti_poses
from dslam.data.view import NETWORK_PIXEL_ASPECT, network_view
from dslam.geometry import PinholeCamera, se3, se3_inverse
from dslam.train.dataset import ColourJitter, JitterDraw, StereoTemporalDataset, apply_jitter

NATIVE = PinholeCamera(fx=110.0, fy=100.0, cx=63.5, cy=31.5, width=128, height=64)
BASELINE_M = 0.54
STEP_M = 1.0  # forward motion per frame


def _texture(rng: np.random.Generator, width: int, height: int, shift: float) -> np.ndarray:
    """(H, W, 3) uint8 sum of seeded sinusoids, moved ``shift`` pixels along x."""
    u, v = np.meshgrid(np.arange(width, dtype=float) + shift, np.arange(height, dtype=float))
    channels = []
    for _ in range(3):
        value = np.zeros_like(u)
        for _ in range(4):
            period = rng.uniform(6.0, 24.0)
            angle = rng.uniform(0.0, np.pi)
            value += np.sin(2.0 * np.pi * (u * np.cos(angle) + v * np.sin(angle)) / period + rng.uniform(0, 6.3))
        channels.append(0.5 + 0.12 * value)
    return (np.clip(np.stack(channels, axis=-1), 0.0, 1.0) * 255).round().astype(np.uint8)


def write_tiny_sequence(folder: Path, frames: int = 8, seed: int = 0, depth: bool = False) -> Path:
    """A KITTI-layout folder: colour stereo PNGs, calib (P0 = P2, P1 = P3), times, poses, sim.json."""
    for index in range(frames):
        rng = np.random.default_rng(seed)  # one texture, moved per frame and per eye
        left = _texture(rng, NATIVE.width, NATIVE.height, shift=3.0 * index)
        rng = np.random.default_rng(seed)
        right = _texture(rng, NATIVE.width, NATIVE.height, shift=3.0 * index + 4.0)
        write_image(folder / "image_2" / f"{index:06d}.png", left)
        write_image(folder / "image_3" / f"{index:06d}.png", right)
        if depth:
            write_depth_png(folder / "depth" / f"{index:06d}.png", np.full((NATIVE.height, NATIVE.width), 10.0, np.float32))
    k = NATIVE.K
    left_p = np.hstack([k, np.zeros((3, 1))])
    right_p = left_p.copy()
    right_p[0, 3] = -NATIVE.fx * BASELINE_M
    write_calib(folder / "calib.txt", {"P0": left_p, "P1": right_p, "P2": left_p, "P3": right_p})
    write_times(folder / "times.txt", np.arange(frames) * 0.1)
    poses = np.stack([se3(translation=[0.0, 0.0, STEP_M * i]) for i in range(frames)])
    write_kitti_poses(folder / "poses.txt", poses)
    (folder / "sim.json").write_text('{"source": "grid"}\n')
    return folder


@pytest.fixture(scope="module")
def sequence_dir(tmp_path_factory) -> Path:
    return write_tiny_sequence(tmp_path_factory.mktemp("seq") / "tiny", frames=8)


def test_keys_shapes_and_ranges(sequence_dir):
    dataset = StereoTemporalDataset([sequence_dir], size=(64, 32), strides=(1, 2), with_gt_poses=True)
    # stride 1: targets 1..6; stride 2: targets 2..5.
    assert len(dataset) == 6 + 4
    sample = dataset[7]
    assert (int(sample["frame"]), int(sample["stride"]), int(sample["sequence"])) == (3, 2, 0)
    for key in ("target", "stereo", "previous", "next"):
        assert sample[key].shape == (3, 32, 64) and sample[key].dtype == torch.float32
        assert 0.0 <= float(sample[key].min()) and float(sample[key].max()) <= 1.0
    assert not torch.equal(sample["previous"], sample["next"])
    assert float(sample["baseline_m"]) == pytest.approx(BASELINE_M)
    assert sample["K"].shape == (3, 3) and sample["K"].dtype == torch.float32


def test_intrinsics_are_scaled_to_the_training_size(sequence_dir):
    # images reach training as they reach the nets at run time (dslam.data.view): cropped to the
    # networks' pixel shape (fx/fy = 1.151; this camera's is 1.1), then resized
    for size in ((128, 64), (64, 32), (96, 32)):
        sample = StereoTemporalDataset([sequence_dir], size=size)[0]
        K = sample["K"].double().numpy()  # noqa: N806
        assert np.allclose(K, network_view(NATIVE, size).camera.K, atol=1e-5)
        assert K[0, 0] / K[1, 1] == pytest.approx(NETWORK_PIXEL_ASPECT, rel=0.02)
        assert sample["target"].shape == (3, size[1], size[0])


def test_ground_truth_relative_poses(sequence_dir):
    dataset = StereoTemporalDataset([sequence_dir], size=(64, 32), strides=(2,), with_gt_poses=True)
    sample = dataset[0]
    # Driving forward along z: the camera two frames back sees the target's points 2 m further away.
    assert np.allclose(sample["previous_from_target_gt"].numpy(), se3(translation=[0, 0, 2 * STEP_M]), atol=1e-6)
    assert np.allclose(sample["next_from_target_gt"].numpy(), se3(translation=[0, 0, -2 * STEP_M]), atol=1e-6)
    assert "previous_from_target_gt" not in StereoTemporalDataset([sequence_dir], size=(64, 32))[0]


def test_gt_poses_are_those_of_the_left_camera(tmp_path):
    """With KITTI's colour camera 6 cm left of camera 0, a yawing motion differs between the two frames."""
    folder = write_tiny_sequence(tmp_path / "offset", frames=3)
    offset_p = np.hstack([NATIVE.K, NATIVE.K @ np.array([[0.06], [0.0], [0.0]])])  # centre at x = -0.06
    right_p = np.hstack([NATIVE.K, NATIVE.K @ np.array([[-0.48], [0.0], [0.0]])])
    write_calib(folder / "calib.txt", {"P0": offset_p, "P1": right_p, "P2": offset_p, "P3": right_p})
    yaw = se3(np.array([[np.cos(0.1), 0, np.sin(0.1)], [0, 1, 0], [-np.sin(0.1), 0, np.cos(0.1)]]), [0, 0, 1.0])
    write_kitti_poses(folder / "poses.txt", np.stack([np.eye(4), yaw, yaw @ yaw]))
    sample = StereoTemporalDataset([folder], size=(64, 32), with_gt_poses=True)[0]
    cam0_from_left = se3(translation=[-0.06, 0, 0])
    expected = se3_inverse(cam0_from_left) @ se3_inverse(np.eye(4)) @ yaw @ cam0_from_left
    assert np.allclose(sample["previous_from_target_gt"].numpy(), expected, atol=1e-6)
    assert float(sample["baseline_m"]) == pytest.approx(0.54)


def test_jitter_is_seeded_shared_by_the_sample_and_changes_per_epoch(sequence_dir):
    plain = StereoTemporalDataset([sequence_dir], size=(64, 32))
    jittered = StereoTemporalDataset([sequence_dir], size=(64, 32), jitter=ColourJitter(), seed=5)
    again = StereoTemporalDataset([sequence_dir], size=(64, 32), jitter=ColourJitter(), seed=5)
    a, b = jittered[2], again[2]
    for key in ("target", "stereo", "previous", "next"):
        assert torch.equal(a[key], b[key])
        assert not torch.equal(a[key], plain[2][key])
    jittered.set_epoch(1)
    assert not torch.equal(jittered[2]["target"], a["target"])


def test_apply_jitter_is_one_colour_map_for_all_images():
    rng = np.random.default_rng(0)
    image = torch.from_numpy(rng.uniform(0.2, 0.8, (1, 3, 8, 8)).astype(np.float32))
    identity = JitterDraw(1.0, 1.0, 1.0, (1.0, 1.0, 1.0))
    assert torch.allclose(apply_jitter(image, identity, pivot=0.5), image, atol=1e-6)
    draw = ColourJitter().draw(np.random.default_rng(3))
    # The same pixel colour maps to the same output, whichever image of the sample it is in.
    pair = torch.cat([image, image.flip(-1)])
    out = apply_jitter(pair, draw, pivot=0.5)
    assert torch.equal(out[0], out[1].flip(-1))
    # Brightness alone scales intensities.
    brighter = apply_jitter(image, JitterDraw(1.1, 1.0, 1.0, (1.0, 1.0, 1.0)), pivot=0.5)
    assert torch.allclose(brighter, (image * 1.1).clamp(0, 1), atol=1e-6)


def test_bad_inputs_name_the_problem(sequence_dir, tmp_path):
    with pytest.raises(ValueError, match="strides"):
        StereoTemporalDataset([sequence_dir], size=(64, 32), strides=(0,))
    with pytest.raises(ValueError, match="no samples"):
        StereoTemporalDataset([sequence_dir], size=(64, 32), strides=(4,))
    with pytest.raises(FileNotFoundError, match="missing"):
        StereoTemporalDataset([tmp_path / "missing"], size=(64, 32))
    with pytest.raises(ValueError, match="brightness"):
        ColourJitter(brightness=1.5)
