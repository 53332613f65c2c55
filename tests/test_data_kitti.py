"""The KITTI data layer: calibration, times, image and depth files, and sequences."""
from __future__ import annotations

import numpy as np
import pytest

from dslam.data.kitti import (
    ImageFileError,
    KittiFormatError,
    read_calib,
    read_depth_png,
    read_image,
    read_times,
    write_calib,
    write_depth_png,
    write_image,
    write_times,
)
from dslam.data.view import NETWORK_PIXEL_ASPECT

# --------------------------------------------------------------------------------------------
# calib.txt


def _projections(seed: int = 0) -> dict[str, np.ndarray]:
    """Random camera projection matrices ``K [R | t]`` (positive focal lengths) and a random ``Tr``."""
    rng = np.random.default_rng(seed)
    out = {}
    for i in range(4):
        k = np.array([[rng.uniform(300, 900), 0, rng.uniform(200, 600)], [0, rng.uniform(300, 900), rng.uniform(100, 200)],
                      [0, 0, 1]])
        out[f"P{i}"] = k @ np.hstack([np.eye(3), rng.normal(size=(3, 1))])
    return out | {"Tr": rng.normal(size=(3, 4))}


def test_calib_round_trip_keeps_keys_order_and_values(tmp_path):
    projections = _projections()
    path = write_calib(tmp_path / "calib.txt", projections)
    back = read_calib(path)
    assert list(back) == list(projections)
    for key, matrix in projections.items():
        assert back[key].shape == (3, 4)
        np.testing.assert_allclose(back[key], matrix, rtol=1e-12)
    assert path.read_text().startswith("P0: ")


def test_calib_bare_lines_are_named_in_order(tmp_path):
    projections = _projections(1)
    lines = [" ".join(f"{v:.12e}" for v in projections[k].ravel()) for k in ("P0", "P1")]
    path = tmp_path / "calib_P0_P1.txt"
    path.write_text("\n".join(lines) + "\n\n")
    back = read_calib(path)
    assert list(back) == ["P0", "P1"]
    np.testing.assert_allclose(back["P1"], projections["P1"], rtol=1e-12)


VALID_P = "718.856 0 607.1928 0 0 718.856 185.2157 0 0 0 1 0"


@pytest.mark.parametrize(
    ("line2", "message"),
    [
        ("P1: 1 2 3", "expected 12 numbers, found 3"),
        ("P1: " + " ".join(["1"] * 11 + ["abc"]), "not a number"),
        ("P1: " + " ".join(["1"] * 11 + ["nan"]), "non-finite"),
        (" ".join(["1"] * 12), "mixes"),
        ("P0: " + VALID_P, "given twice"),
        ("P1: " + " ".join(["0"] * 12), "not a camera projection matrix"),
        ("P1 " + VALID_P, "no ':' after the key"),
    ],
)
def test_calib_malformed_line_names_file_and_line(tmp_path, line2, message):
    path = tmp_path / "calib.txt"
    path.write_text("P0: " + VALID_P + "\n" + line2 + "\n")
    with pytest.raises(KittiFormatError, match=message) as info:
        read_calib(path)
    assert f"{path}:2:" in str(info.value)


def test_calib_missing_or_empty_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="calib.txt"):
        read_calib(tmp_path / "calib.txt")
    (tmp_path / "empty.txt").write_text("\n")
    with pytest.raises(KittiFormatError, match="empty.txt"):
        read_calib(tmp_path / "empty.txt")


def test_write_calib_refuses_bad_shapes(tmp_path):
    with pytest.raises(ValueError, match=r"P0 must be a \(3, 4\)"):
        write_calib(tmp_path / "calib.txt", {"P0": np.eye(3)})


# --------------------------------------------------------------------------------------------
# times.txt


def test_times_round_trip(tmp_path):
    times = np.cumsum(np.random.default_rng(2).uniform(0.09, 0.11, size=50))
    back = read_times(write_times(tmp_path / "times.txt", times))
    assert back.dtype == np.float64
    np.testing.assert_allclose(back, times, rtol=1e-9)


def test_times_errors_name_the_line(tmp_path):
    path = tmp_path / "times.txt"
    path.write_text("0.0\n0.1\n0.1\n")
    with pytest.raises(KittiFormatError, match=rf"{path}:3: timestamps must increase"):
        read_times(path)
    path.write_text("0.0\n0.1 0.2\n")
    with pytest.raises(KittiFormatError, match=rf"{path}:2: expected 1 numbers"):
        read_times(path)


# --------------------------------------------------------------------------------------------
# images and depth


def test_image_round_trip_rgb_and_gray(tmp_path):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, size=(20, 30, 3), dtype=np.uint8)
    back = read_image(write_image(tmp_path / "a.png", rgb))
    np.testing.assert_array_equal(back, rgb)  # PNG is lossless and channel order survives
    gray = rng.integers(0, 256, size=(20, 30), dtype=np.uint8)
    path = write_image(tmp_path / "sub" / "g.png", gray)
    expanded = read_image(path)
    assert expanded.shape == (20, 30, 3)
    for channel in range(3):
        np.testing.assert_array_equal(expanded[..., channel], gray)
    np.testing.assert_array_equal(read_image(path, gray=True), gray)


def test_image_errors_name_the_file(tmp_path):
    rgb = np.random.default_rng(4).integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
    path = write_image(tmp_path / "a.png", rgb)
    data = path.read_bytes()
    truncated = tmp_path / "truncated.png"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageFileError, match="truncated.png"):
        read_image(truncated)
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"not a png at all")
    with pytest.raises(ImageFileError, match="garbage.png"):
        read_image(garbage)
    with pytest.raises(FileNotFoundError, match="missing.png"):
        read_image(tmp_path / "missing.png")
    with pytest.raises(ValueError, match="uint8"):
        write_image(tmp_path / "f.png", rgb.astype(np.float32))


def test_depth_png_encoding_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    depth = rng.uniform(0.5, 200.0, size=(12, 16))
    depth[0, 0] = np.nan
    depth[0, 1] = -1.0
    depth[0, 2] = 0.0
    depth[0, 3] = 300.0  # beyond 255.996 m
    depth[0, 4] = np.inf
    depth[0, 5] = 65535 / 256  # the largest storable depth
    path = write_depth_png(tmp_path / "depth" / "000000.png", depth)
    back = read_depth_png(path)
    assert back.dtype == np.float32 and back.shape == depth.shape
    np.testing.assert_array_equal(back[0, :5], 0.0)
    assert back[0, 5] == pytest.approx(65535 / 256)
    valid = np.ones(depth.shape, dtype=bool)
    valid[0, :5] = False
    # Quantisation to 1/256 m: error at most half a unit.
    assert np.max(np.abs(back[valid] - depth[valid])) <= 0.5 / 256 + 1e-6
    # The stored value is KITTI's depth * 256 as uint16, readable by any PNG reader.
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    assert raw[1, 1] == int(np.round(depth[1, 1] * 256))


def test_depth_png_refuses_8bit_files(tmp_path):
    path = write_image(tmp_path / "a.png", np.zeros((4, 4), dtype=np.uint8))
    with pytest.raises(ImageFileError, match="uint16"):
        read_depth_png(path)


# --------------------------------------------------------------------------------------------
# Sequences: the real KITTI 06 snippet and layouts built from it

SNIPPET = "kitti_real_stereo/seq06_000-050"
KITTI_FX = 707.0912  # P0[0, 0] of KITTI odometry sequences 04-12
KITTI_GRAY_BASELINE_M = 379.8145 / 707.0912  # -P1[0, 3] / P1[0, 0]


@pytest.fixture(scope="module")
def snippet():
    from dslam.data.reference import shared_data_dir

    root = shared_data_dir()
    if root is None or not (root / SNIPPET).is_dir():
        pytest.skip(f"real KITTI snippet {SNIPPET} not found (shared data folder absent)")
    return root / SNIPPET


def _link_sequence(src, dst, names=("image_0", "image_1", "calib.txt", "times.txt", "poses.txt")):
    dst.mkdir(parents=True)
    for name in names:
        (dst / name).symlink_to(src / name)
    return dst


def test_snippet_reads_as_gray_stereo_with_poses(snippet):
    from dslam.data.kitti import KittiSequence

    seq = KittiSequence.open(snippet)
    assert len(seq) == 51 and seq.camera_kind == "gray" and seq.name == "seq06_000-050"
    assert seq.camera.fx == pytest.approx(KITTI_FX) and seq.camera.fy == pytest.approx(KITTI_FX)
    assert (seq.camera.width, seq.camera.height) == (1226, 370)
    assert seq.baseline_m == pytest.approx(KITTI_GRAY_BASELINE_M, rel=1e-9)
    assert seq.baseline_m == pytest.approx(0.537, abs=1e-3)
    np.testing.assert_array_equal(seq.cam0_from_left, np.eye(4))
    assert seq.poses.shape == (51, 4, 4) and seq.world_from_origin is None
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-9)
    assert seq.timestamps_s[1] == pytest.approx(0.1044989)
    frame = seq.frame(50)
    assert frame.index == 50 and frame.timestamp_s == pytest.approx(seq.timestamps_s[50])
    assert frame.left.shape == (370, 1226, 3) and frame.left.dtype == np.uint8
    np.testing.assert_array_equal(frame.left[..., 0], frame.left[..., 2])  # gray expanded
    assert frame.right.shape == frame.left.shape and not np.array_equal(frame.left, frame.right)
    assert frame.depth_m is None
    np.testing.assert_array_equal(frame.world_from_cam, seq.poses[50])
    # The car drives forward (+z of camera 0) about 60 m in these 51 frames.
    assert 50.0 < frame.world_from_cam[2, 3] < 70.0
    assert seq.frame(-1).index == 50
    with pytest.raises(IndexError):
        seq.frame(51)


def test_snippet_resized_to_network_input_scales_intrinsics(snippet):
    from dslam.data.kitti import NETWORK_INPUT_SIZE, KittiSequence

    seq = KittiSequence.open(snippet, size=NETWORK_INPUT_SIZE, load_right=False)
    assert NETWORK_INPUT_SIZE == (608, 160)
    assert seq.camera.fx == pytest.approx(KITTI_FX * 608 / 1226)
    assert seq.camera.fy == pytest.approx(KITTI_FX * 160 / 370)
    assert seq.camera.cx == pytest.approx((601.8873 + 0.5) * 608 / 1226 - 0.5)
    assert seq.baseline_m == pytest.approx(KITTI_GRAY_BASELINE_M)  # metres do not scale
    frame = seq.frame(0)
    assert frame.left.shape == (160, 608, 3) and frame.right is None and frame.camera == seq.camera
    # Area resize keeps the mean brightness.
    native = KittiSequence.open(snippet, load_right=False).frame(0).left
    assert abs(float(frame.left.mean()) - float(native.mean())) < 1.0


def test_official_layout_gives_the_same_frames(snippet, tmp_path):
    from dslam.data.kitti import KittiSequence

    names = ("image_0", "image_1", "calib.txt", "times.txt")
    seq_dir = _link_sequence(snippet, tmp_path / "sequences" / "06", names=names)
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "06.txt").symlink_to(snippet / "poses.txt")
    official = KittiSequence.open(seq_dir)
    own = KittiSequence.open(snippet)
    assert official.name == "06" and len(official) == len(own)
    np.testing.assert_array_equal(official.poses, own.poses)
    np.testing.assert_array_equal(official.timestamps_s, own.timestamps_s)
    for index in (0, 27, 50):
        a, b = official.frame(index), own.frame(index)
        np.testing.assert_array_equal(a.left, b.left)
        np.testing.assert_array_equal(a.right, b.right)
    (tmp_path / "poses" / "06.txt").unlink()
    assert KittiSequence.open(seq_dir).poses is None  # a test sequence has no poses


def test_missing_times_means_10_hz_with_a_warning(snippet, tmp_path):
    from dslam.data.kitti import KittiSequence

    seq_dir = _link_sequence(snippet, tmp_path / "seq", names=("image_0", "image_1", "calib.txt", "poses.txt"))
    with pytest.warns(UserWarning, match="no times.txt, assuming 10 Hz"):
        seq = KittiSequence.open(seq_dir)
    np.testing.assert_allclose(seq.timestamps_s, np.arange(51) * 0.1)


def test_missing_or_malformed_calibration(snippet, tmp_path):
    from dslam.data.kitti import KittiSequence

    seq_dir = _link_sequence(snippet, tmp_path / "seq", names=("image_0", "image_1", "times.txt"))
    with pytest.raises(FileNotFoundError, match="calib.txt not found"):
        KittiSequence.open(seq_dir)
    lines = (snippet / "calib.txt").read_text().splitlines()
    lines[1] = lines[1].rsplit(" ", 1)[0]  # P1 loses its last number
    (seq_dir / "calib.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(KittiFormatError, match=rf"{seq_dir / 'calib.txt'}:2: expected 12 numbers, found 11"):
        KittiSequence.open(seq_dir)
    (seq_dir / "calib.txt").write_text("\n".join(lines[:1]) + "\n")
    with pytest.raises(KittiFormatError, match="no P1 for the gray camera"):
        KittiSequence.open(seq_dir)


def test_counts_that_differ_are_named(snippet, tmp_path):
    from dslam.data.kitti import KittiSequence

    seq_dir = _link_sequence(snippet, tmp_path / "seq", names=("image_0", "calib.txt", "times.txt", "poses.txt"))
    (seq_dir / "image_1").mkdir()
    for path in sorted((snippet / "image_1").glob("*.png"))[:50]:
        (seq_dir / "image_1" / path.name).symlink_to(path)
    with pytest.raises(KittiFormatError, match=r"frame counts differ \(image_0/: 51, image_1/: 50, .*poses.txt: 51"):
        KittiSequence.open(seq_dir)
    assert len(KittiSequence.open(seq_dir, load_right=False)) == 51


def test_corrupt_image_is_named_when_read(snippet, tmp_path):
    from dslam.data.kitti import KittiSequence

    seq_dir = _link_sequence(snippet, tmp_path / "seq", names=("image_1", "calib.txt", "times.txt", "poses.txt"))
    (seq_dir / "image_0").mkdir()
    for path in sorted((snippet / "image_0").glob("*.png")):
        (seq_dir / "image_0" / path.name).symlink_to(path)
    bad = seq_dir / "image_0" / "000007.png"
    data = bad.read_bytes()
    bad.unlink()
    bad.write_bytes(data[: len(data) // 3])
    seq = KittiSequence.open(seq_dir)
    seq.frame(6)
    with pytest.raises(ImageFileError, match=str(bad)):
        seq.frame(7)


def test_simulator_layout_colour_depth_and_origin(tmp_path):
    """A sequence as the simulator writes it: colour pair, P0-P3, depth, world_from_origin."""
    from dslam.data.kitti import KittiSequence
    from dslam.data.trajectory import write_kitti_poses
    from dslam.geometry import se3, so3_exp

    rng = np.random.default_rng(6)
    width, height, count = 64, 24, 3
    K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 11.5], [0.0, 0.0, 1.0]])
    baseline = 0.5
    offset = np.array([0.06, 0.0, 0.0])  # colour left camera 6 cm left of camera 0, as in KITTI
    projections = {
        "P0": K @ np.hstack([np.eye(3), np.zeros((3, 1))]),
        "P1": K @ np.hstack([np.eye(3), [[-baseline], [0.0], [0.0]]]),
        "P2": K @ np.hstack([np.eye(3), offset[:, None]]),
        "P3": K @ np.hstack([np.eye(3), (offset - [baseline, 0.0, 0.0])[:, None]]),
    }
    seq_dir = tmp_path / "robot0"
    write_calib(seq_dir / "calib.txt", projections)
    write_times(seq_dir / "times.txt", 0.05 * np.arange(count))
    poses = np.stack([se3(so3_exp([0.0, 0.1 * i, 0.0]), [0.0, 0.0, 1.0 * i]) for i in range(count)])
    write_kitti_poses(seq_dir / "poses.txt", poses)
    origin = se3(so3_exp([0.0, 0.0, 0.3]), [5.0, -2.0, 1.0])
    write_kitti_poses(seq_dir / "world_from_origin.txt", origin[None])
    images = rng.integers(0, 256, size=(count, 2, height, width, 3), dtype=np.uint8)
    depths = rng.uniform(1.0, 80.0, size=(count, height, width))
    for i in range(count):
        write_image(seq_dir / "image_2" / f"{i:06d}.png", images[i, 0])
        write_image(seq_dir / "image_3" / f"{i:06d}.png", images[i, 1])
        write_depth_png(seq_dir / "depth" / f"{i:06d}.png", depths[i])

    seq = KittiSequence.open(seq_dir, load_depth=True)
    assert seq.camera_kind == "color" and len(seq) == count
    assert seq.baseline_m == pytest.approx(baseline)
    np.testing.assert_allclose(seq.cam0_from_left[:3, 3], -offset, atol=1e-12)
    np.testing.assert_allclose(seq.world_from_origin, origin, atol=1e-8)
    np.testing.assert_allclose(seq.camera.K, K)
    frame = seq.frame(2)
    np.testing.assert_array_equal(frame.left, images[2, 0])
    np.testing.assert_array_equal(frame.right, images[2, 1])
    np.testing.assert_allclose(frame.depth_m, depths[2], atol=0.5 / 256 + 1e-5)
    np.testing.assert_allclose(frame.world_from_cam, poses[2], atol=1e-8)
    assert frame.timestamp_s == pytest.approx(0.1)

    half = KittiSequence.open(seq_dir, size=(32, 12), load_depth=True)
    small = half.frame(2)
    assert small.left.shape == (12, 32, 3) and small.depth_m.shape == (12, 32)
    # Nearest resize keeps original depth values (no blending across edges).
    assert np.isin(small.depth_m, read_depth_png(seq_dir / "depth" / "000002.png")).all()
    # 64x24 square pixels are wider than the networks' shape at 32x12 (fx'/fy' = 1.151 wanted):
    # dslam.data.view crops 56 of the 64 columns around cx = 31.5, then halves the width.
    assert half.view.crop == (4, 0, 56, 24)
    assert half.camera.fx == pytest.approx(50.0 * 32 / 56) and half.camera.fy == pytest.approx(25.0)
    assert half.camera.fx / half.camera.fy == pytest.approx(NETWORK_PIXEL_ASPECT, rel=0.02)

    with pytest.raises(FileNotFoundError, match="image_0"):
        KittiSequence.open(seq_dir, camera="gray")
    with pytest.raises(ValueError, match="camera must be"):
        KittiSequence.open(seq_dir, camera="infrared")
