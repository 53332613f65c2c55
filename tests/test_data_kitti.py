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

# --------------------------------------------------------------------------------------------
# calib.txt


def _projections(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {f"P{i}": rng.normal(scale=100.0, size=(3, 4)) for i in range(4)} | {"Tr": rng.normal(size=(3, 4))}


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


@pytest.mark.parametrize(
    ("line2", "message"),
    [
        ("P1: 1 2 3", "expected 12 numbers, found 3"),
        ("P1: " + " ".join(["1"] * 11 + ["abc"]), "not a number"),
        ("P1: " + " ".join(["1"] * 11 + ["nan"]), "non-finite"),
        (" ".join(["1"] * 12), "mixes"),
        ("P0: " + " ".join(["1"] * 12), "given twice"),
    ],
)
def test_calib_malformed_line_names_file_and_line(tmp_path, line2, message):
    path = tmp_path / "calib.txt"
    path.write_text("P0: " + " ".join(["1"] * 12) + "\n" + line2 + "\n")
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
