"""ROS bags in (dslam.data.rosbag, `dslam data import`): a simulated drive written with rosbags'
writers (ROS 2 and ROS 1) comes back pixel for pixel, with its intrinsics, baseline and times."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from dslam.cli import main as dslam
from dslam.data.kitti import KittiSequence, read_calib
from dslam.data.rosbag import BagImportError, import_bag, info_topic_for

SIZE = (96, 32)
T0_NS = 1_700_000_000_123_456_789


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A 5-frame simulated street drive in KITTI layout."""
    from dslam.sim import build_world, grid_routes, kitti_camera
    from dslam.sim.render import render_sequence

    routes = grid_routes(1, 5, seed=2)
    world = build_world(routes, seed=1002)
    folder = render_sequence(world, routes[0], tmp_path_factory.mktemp("sim") / "seq", kitti_camera(*SIZE), threads=1)
    return KittiSequence.open(folder)


def _stamp(store, ns: int):
    return store.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(store, ns: int, ros1: bool):
    header = store.types["std_msgs/msg/Header"]
    return header(seq=0, stamp=_stamp(store, ns), frame_id="cam") if ros1 else header(stamp=_stamp(store, ns), frame_id="cam")


def _camera_info(store, ns: int, P: np.ndarray, ros1: bool, D=(0.0, 0.0, 0.0, 0.0, 0.0)):  # noqa: N803
    info = store.types["sensor_msgs/msg/CameraInfo"]
    roi = store.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    values = {"D": np.array(D, dtype=np.float64), "K": P[:, :3].reshape(-1).astype(np.float64),
              "R": np.eye(3).reshape(-1), "P": P.reshape(-1).astype(np.float64)}
    if not ros1:
        values = {key.lower(): value for key, value in values.items()}
    return info(header=_header(store, ns, ros1), height=SIZE[1], width=SIZE[0], distortion_model="plumb_bob",
                binning_x=0, binning_y=0, roi=roi, **values)


def _image(store, ns: int, rgb: np.ndarray, ros1: bool, encoding: str):
    if encoding == "png":
        ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        assert ok
        return store.types["sensor_msgs/msg/CompressedImage"](header=_header(store, ns, ros1), format="rgb8; png compressed",
                                                              data=data.reshape(-1))
    pixels = rgb if encoding == "rgb8" else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    return store.types["sensor_msgs/msg/Image"](header=_header(store, ns, ros1), height=SIZE[1], width=SIZE[0],
                                                encoding=encoding, is_bigendian=0, step=SIZE[0] * 3,
                                                data=pixels.reshape(-1))


def _write_bag(path, sequence: KittiSequence, ros1: bool, encodings=("rgb8", "bgr8"), D=(0.0,) * 5):  # noqa: N803
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    calib = read_calib(sequence.path / "calib.txt")
    image_type = ["sensor_msgs/msg/CompressedImage" if e == "png" else "sensor_msgs/msg/Image" for e in encodings]
    topics = [("/stereo/left/image_raw" + ("/compressed" if encodings[0] == "png" else ""), image_type[0]),
              ("/stereo/right/image_raw" + ("/compressed" if encodings[1] == "png" else ""), image_type[1]),
              ("/stereo/left/camera_info", "sensor_msgs/msg/CameraInfo"),
              ("/stereo/right/camera_info", "sensor_msgs/msg/CameraInfo"), ("/imu", "sensor_msgs/msg/Imu")]
    if ros1:
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer

        writer, serialize = Writer(path, version=9), store.serialize_cdr
    with writer:
        conns = [writer.add_connection(topic, msgtype, typestore=store) for topic, msgtype in topics]
        for index in range(len(sequence)):
            ns = T0_NS + int(round(sequence.timestamps_s[index] * 1e9))
            frame = sequence.frame(index)
            messages = [_image(store, ns, frame.left, ros1, encodings[0]), _image(store, ns, frame.right, ros1, encodings[1]),
                        _camera_info(store, ns, calib["P2"], ros1, D), _camera_info(store, ns, calib["P3"], ros1, D)]
            order = [1, 0, 2, 3] if index % 2 else [0, 1, 2, 3]  # right before left now and then
            for k in order:
                writer.write(conns[k], ns + k, serialize(messages[k], topics[k][1]))
    return [topic for topic, _ in topics[:2]]


@pytest.mark.parametrize("ros1, encodings", [(False, ("rgb8", "bgr8")), (True, ("png", "rgb8"))])
def test_a_bag_of_a_simulated_drive_comes_back_exactly(drive, tmp_path, ros1, encodings):
    bag = tmp_path / ("drive.bag" if ros1 else "drive_bag")
    left_topic, right_topic = _write_bag(bag, drive, ros1, encodings)
    result = import_bag(bag, left_topic, right_topic, tmp_path / "seq")
    assert result.frames == len(drive) and result.unpaired == 0 and not result.rectified
    assert result.first_stamp_ns == T0_NS
    back = KittiSequence.open(tmp_path / "seq")
    assert len(back) == len(drive)
    for index in range(len(drive)):
        np.testing.assert_array_equal(back.frame(index).left, drive.frame(index).left)
        np.testing.assert_array_equal(back.frame(index).right, drive.frame(index).right)
    np.testing.assert_allclose(back.camera.K, drive.camera.K, rtol=1e-12)
    assert back.baseline_m == pytest.approx(drive.baseline_m, rel=1e-12)
    np.testing.assert_allclose(back.timestamps_s, drive.timestamps_s - drive.timestamps_s[0], atol=1e-9)


def test_the_cli_imports_and_a_distorted_camera_is_rectified(drive, tmp_path, capsys):
    bag = tmp_path / "distorted"
    left_topic, right_topic = _write_bag(bag, drive, ros1=False, D=(-0.2, 0.05, 0.0, 0.0, 0.0))
    code = dslam(["data", "import", "--bag", str(bag), "--left", left_topic, "--right", right_topic,
                  "--out", str(tmp_path / "seq"), "--json"])
    assert code == 0
    assert '"rectified": true' in capsys.readouterr().out
    back = KittiSequence.open(tmp_path / "seq")
    # undistortion moves pixels: the centre stays, the corners do not
    centre = (SIZE[1] // 2, SIZE[0] // 2)
    assert not np.array_equal(back.frame(0).left, drive.frame(0).left)
    assert abs(int(back.frame(0).left[centre][0]) - int(drive.frame(0).left[centre][0])) < 40


def test_bag_errors_name_the_bag_and_topic(drive, tmp_path):
    bag = tmp_path / "bag"
    left_topic, right_topic = _write_bag(bag, drive, ros1=False)
    with pytest.raises(BagImportError, match=r"no topic /cam0/image_raw \(topics: /imu"):
        import_bag(bag, "/cam0/image_raw", right_topic, tmp_path / "a")
    with pytest.raises(BagImportError, match="topic /imu is sensor_msgs/msg/Imu"):
        import_bag(bag, "/imu", right_topic, tmp_path / "b")
    with pytest.raises(BagImportError, match="no topic /nowhere"):
        import_bag(bag, left_topic, right_topic, tmp_path / "c", left_info_topic="/nowhere")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("x")
    with pytest.raises(BagImportError, match="full: exists and is not empty"):
        import_bag(bag, left_topic, right_topic, tmp_path / "full")
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all")
    with pytest.raises(BagImportError, match="junk.bag: not a readable ROS 1 or ROS 2 bag"):
        import_bag(tmp_path / "junk.bag", left_topic, right_topic, tmp_path / "d")
    assert info_topic_for("/cam0/image_raw/compressed") == "/cam0/camera_info"
