"""ROS 1 / ROS 2 bags in: a stereo pair of image topics and their camera_info, written in KITTI layout.

Read through the `rosbags` package (pure Python, no ROS install): ROS 1 ``.bag`` files and
ROS 2 bag folders (sqlite3 or MCAP storage). :func:`import_bag` writes what every reader of the
project opens (:class:`dslam.data.kitti.KittiSequence`)::

    OUT/image_2/000000.png ...  left images (8-bit grey or RGB, the pixels of the bag)
    OUT/image_3/000000.png ...  right images
    OUT/calib.txt               P2, P3: the camera_info P matrices of the left and right camera
                                (ROS's P is KITTI's: K [R | t] of the rectified pair, P_right[0, 3]
                                = -fx * baseline)
    OUT/times.txt               the left header stamps, seconds after the first frame's
    OUT/import.json             the bag, topics, first stamp (ns), frames, unpaired images, rectification

Messages: ``sensor_msgs/Image`` (encodings mono8 / 8UC1, rgb8, bgr8, rgba8, bgra8, 8UC3 as
bgr8) and ``sensor_msgs/CompressedImage`` (anything OpenCV decodes); ``sensor_msgs/CameraInfo``
on ``--left-info`` / ``--right-info``, by default the topic beside each image topic
(``/cam0/image_raw`` -> ``/cam0/camera_info``; a trailing ``/compressed`` is dropped first).
Left and right images are paired by header stamp (equal, or within ``max_pair_dt_s``); images
without a partner are left out and counted.

**Rectification**: a topic whose name holds ``rect`` is taken as rectified already (its
camera_info then describes the raw camera, as ROS publishes it); otherwise, when a camera_info
has distortion or a rectification rotation, the images are undistorted and rectified with OpenCV
from its K, D, R and P (``initUndistortRectifyMap``; ``plumb_bob`` / ``rational_polynomial``,
``equidistant`` through ``cv2.fisheye``). ``rectify="yes"`` / ``"no"`` overrides the choice.
Images without distortion and rotation are written byte for byte as they were.

Errors (:class:`BagImportError`, a ``ValueError``) name the bag and the topic or message.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from dslam.data.images import write_image
from dslam.data.kitti import write_calib, write_times

__all__ = ["BagImport", "BagImportError", "CameraInfo", "decode_image", "import_bag", "info_topic_for"]

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
#: channels and the OpenCV conversion to RGB of each 8-bit encoding that is read
_ENCODINGS = {"mono8": (1, None), "8UC1": (1, None), "rgb8": (3, None), "bgr8": (3, cv2.COLOR_BGR2RGB),
              "8UC3": (3, cv2.COLOR_BGR2RGB), "rgba8": (4, cv2.COLOR_RGBA2RGB), "bgra8": (4, cv2.COLOR_BGRA2RGB)}


class BagImportError(ValueError):
    """A bag that cannot be imported; the message names the bag and what is wrong."""


@dataclass(frozen=True)
class CameraInfo:
    """A ``sensor_msgs/CameraInfo``: ``size`` (width, height), ``K`` (3, 3), ``D`` (n,),
    ``R`` (3, 3), ``P`` (3, 4), ``distortion_model``."""

    size: tuple[int, int]
    K: np.ndarray  # noqa: N815
    D: np.ndarray  # noqa: N815
    R: np.ndarray  # noqa: N815
    P: np.ndarray  # noqa: N815
    distortion_model: str

    @property
    def needs_rectification(self) -> bool:
        return bool(np.any(self.D != 0.0)) or not np.allclose(self.R, np.eye(3))


@dataclass(frozen=True)
class BagImport:
    """What :func:`import_bag` wrote: ``out`` (the KITTI-layout folder), ``frames``, ``unpaired``
    (images left out for want of a partner), ``rectified`` (whether OpenCV rectified them),
    ``first_stamp_ns``, the topics used."""

    out: Path
    frames: int
    unpaired: int
    rectified: bool
    first_stamp_ns: int
    left_topic: str
    right_topic: str
    left_info_topic: str
    right_info_topic: str


def info_topic_for(image_topic: str) -> str:
    """The camera_info topic ROS publishes beside an image topic."""
    topic = image_topic[: -len("/compressed")] if image_topic.endswith("/compressed") else image_topic
    head, _, _ = topic.rpartition("/")
    return f"{head}/camera_info"


def _field(message, *names):
    for name in names:
        if hasattr(message, name):
            return getattr(message, name)
    raise AttributeError(names[0])


def _camera_info(message, where: str) -> CameraInfo:
    try:
        width, height = int(message.width), int(message.height)
        K = np.asarray(_field(message, "k", "K"), dtype=np.float64).reshape(3, 3)  # noqa: N806
        D = np.asarray(_field(message, "d", "D"), dtype=np.float64).reshape(-1)  # noqa: N806
        R = np.asarray(_field(message, "r", "R"), dtype=np.float64).reshape(3, 3)  # noqa: N806
        P = np.asarray(_field(message, "p", "P"), dtype=np.float64).reshape(3, 4)  # noqa: N806
    except (AttributeError, ValueError) as err:
        raise BagImportError(f"{where}: not a usable CameraInfo ({err})") from None
    if width <= 0 or height <= 0 or not (P[0, 0] > 0 and P[1, 1] > 0):
        raise BagImportError(f"{where}: CameraInfo without a size or a projection P (width {width}, height {height}, "
                             f"P fx {P[0, 0]}, fy {P[1, 1]}): the camera is not calibrated")
    return CameraInfo((width, height), K, D, R, P, str(message.distortion_model))


def decode_image(message, msgtype: str, where: str) -> np.ndarray:
    """An image message as ``(H, W) uint8`` grey or ``(H, W, 3) uint8`` RGB."""
    if msgtype.endswith("CompressedImage"):
        image = cv2.imdecode(np.frombuffer(bytes(message.data), dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None or image.dtype != np.uint8:
            raise BagImportError(f"{where}: compressed image ({message.format}) does not decode to 8 bits")
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
        return image
    encoding = str(message.encoding)
    if encoding not in _ENCODINGS:
        raise BagImportError(f"{where}: image encoding {encoding!r} is not read (8-bit {', '.join(_ENCODINGS)})")
    channels, conversion = _ENCODINGS[encoding]
    height, width, step = int(message.height), int(message.width), int(message.step)
    data = np.frombuffer(bytes(message.data), dtype=np.uint8)
    if step < width * channels or data.size < step * height:
        raise BagImportError(f"{where}: {data.size} bytes for a {width}x{height} {encoding} image of step {step}")
    rows = data[: step * height].reshape(height, step)[:, : width * channels]
    image = rows.reshape(height, width) if channels == 1 else rows.reshape(height, width, channels)
    return np.ascontiguousarray(image if conversion is None else cv2.cvtColor(image, conversion))


def _rectifier(info: CameraInfo, where: str):
    size = info.size
    new_k = info.P[:, :3]
    if info.distortion_model == "equidistant":
        maps = cv2.fisheye.initUndistortRectifyMap(info.K, info.D[:4], info.R, new_k, size, cv2.CV_32FC1)
    elif info.distortion_model in ("plumb_bob", "rational_polynomial", ""):
        maps = cv2.initUndistortRectifyMap(info.K, info.D, info.R, new_k, size, cv2.CV_32FC1)
    else:
        raise BagImportError(f"{where}: distortion model {info.distortion_model!r} is not supported "
                             "(plumb_bob, rational_polynomial, equidistant)")
    return lambda image: cv2.remap(image, maps[0], maps[1], interpolation=cv2.INTER_LINEAR)


def import_bag(bag: str | Path, left_topic: str, right_topic: str, out: str | Path,
               left_info_topic: str | None = None, right_info_topic: str | None = None,
               max_pair_dt_s: float = 1e-3, rectify: str = "auto") -> BagImport:
    """Write a bag's stereo pair in KITTI layout under ``out`` (see the module docstring)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag = Path(bag)
    out = Path(out)
    if rectify not in ("auto", "yes", "no"):
        raise ValueError(f"rectify must be 'auto', 'yes' or 'no', got {rectify!r}")
    if not bag.exists():
        raise FileNotFoundError(f"bag not found: {bag}")
    if out.exists() and any(out.iterdir()):
        raise BagImportError(f"{out}: exists and is not empty (the import writes a new folder)")
    left_info_topic = left_info_topic or info_topic_for(left_topic)
    right_info_topic = right_info_topic or info_topic_for(right_topic)
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as err:  # rosbags raises its own reader errors for unreadable files
        raise BagImportError(f"{bag}: not a readable ROS 1 or ROS 2 bag ({err})") from None
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}

        def connection(topic: str, wanted: tuple[str, ...]):
            if topic not in topics:
                listed = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
                raise BagImportError(f"{bag}: no topic {topic} (topics: {listed})")
            if topics[topic] not in wanted:
                raise BagImportError(f"{bag}: topic {topic} is {topics[topic]}, expected {' or '.join(wanted)}")
            return [c for c in reader.connections if c.topic == topic]

        image_conns = {"left": connection(left_topic, IMAGE_TYPES), "right": connection(right_topic, IMAGE_TYPES)}
        infos: dict[str, CameraInfo] = {}
        for side, topic in (("left", left_info_topic), ("right", right_info_topic)):
            for conn, _, raw in reader.messages(connections=connection(topic, (INFO_TYPE,))):
                infos[side] = _camera_info(reader.deserialize(raw, conn.msgtype), f"{bag}: {topic}")
                break
            if side not in infos:
                raise BagImportError(f"{bag}: no message on {topic}")
        rectified = {side: False for side in infos}
        rectifiers = {}
        for side, topic in (("left", left_topic), ("right", right_topic)):
            wanted = infos[side].needs_rectification and "rect" not in topic if rectify == "auto" else rectify == "yes"
            if wanted:
                rectifiers[side] = _rectifier(infos[side], f"{bag}: {topic}")
                rectified[side] = True
        if rectified["left"] != rectified["right"]:
            raise BagImportError(f"{bag}: only one of {left_topic} and {right_topic} would be rectified; "
                                 "pass rectify='yes' or 'no'")

        out.mkdir(parents=True, exist_ok=True)
        pending: dict[str, dict[int, np.ndarray]] = {"left": {}, "right": {}}
        side_of = {c.id: ("left" if c.topic == left_topic else "right") for conns in image_conns.values() for c in conns}
        stamps: list[int] = []
        tolerance_ns = int(round(max_pair_dt_s * 1e9))
        received = 0
        for conn, _, raw in reader.messages(connections=image_conns["left"] + image_conns["right"]):
            side = side_of[conn.id]
            message = reader.deserialize(raw, conn.msgtype)
            stamp = int(message.header.stamp.sec) * 1_000_000_000 + int(message.header.stamp.nanosec)
            where = f"{bag}: {conn.topic} at {stamp} ns"
            image = decode_image(message, conn.msgtype, where)
            if (image.shape[1], image.shape[0]) != infos[side].size:
                raise BagImportError(f"{where}: image is {image.shape[1]}x{image.shape[0]}, its camera_info says "
                                     f"{infos[side].size[0]}x{infos[side].size[1]}")
            received += 1
            other = "right" if side == "left" else "left"
            match = min(pending[other], key=lambda s: abs(s - stamp), default=None)
            if match is None or abs(match - stamp) > tolerance_ns:
                pending[side][stamp] = image
                continue
            partner = pending[other].pop(match)
            left, right = (image, partner) if side == "left" else (partner, image)
            left_stamp = stamp if side == "left" else match
            if stamps and left_stamp <= stamps[-1]:
                raise BagImportError(f"{where}: header stamps of {left_topic} go back in time "
                                     f"({left_stamp} ns after {stamps[-1]} ns)")
            # a pending image older than this pair has no partner any more
            for queue in pending.values():
                for old in [s for s in queue if s < left_stamp - tolerance_ns]:
                    del queue[old]
            index = len(stamps)
            for folder, picture in (("image_2", left), ("image_3", right)):
                fix = rectifiers.get("left" if folder == "image_2" else "right")
                write_image(out / folder / f"{index:06d}.png", picture if fix is None else fix(picture))
            stamps.append(left_stamp)
    finally:
        reader.close()
    if not stamps:
        raise BagImportError(f"{bag}: no pair of {left_topic} and {right_topic} images within {max_pair_dt_s} s "
                             "of each other")
    first = stamps[0]
    write_calib(out / "calib.txt", {"P2": infos["left"].P, "P3": infos["right"].P})
    write_times(out / "times.txt", (np.array(stamps, dtype=np.int64) - first).astype(np.float64) * 1e-9)
    result = BagImport(out, len(stamps), received - 2 * len(stamps), rectified["left"], first, left_topic,
                       right_topic, left_info_topic, right_info_topic)
    record = {key: (str(value) if isinstance(value, Path) else value) for key, value in asdict(result).items()}
    record["bag"] = str(bag)
    (out / "import.json").write_text(json.dumps(record, indent=2) + "\n")
    return result
