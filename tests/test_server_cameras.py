"""Per-robot cameras in the map server: a loop is refined with depth only when both robots'
cameras are known and equal at the images' size; the reasons otherwise are counted."""
from __future__ import annotations

import numpy as np
import pytest
from dataclasses import replace

from dslam.geometry import se3_from_vec6, se3_inverse
from dslam.server import MapServer, ServerConfig, merge_offline
from test_server_merge import scene  # noqa: F401 - fixture: two robots around one square
from test_server_verify import CAMERA, WALL_M, _texture, _view_from

TRUE = se3_from_vec6([0.8, 0.0, 0.0, 0.0, 0.0, 0.0])  # robot R1's camera 0.8 m right of R0's, same wall
IMAGE_R0 = _texture(3)
IMAGE_R1 = _view_from(IMAGE_R0, TRUE)
# the "net": 0.25 m too far one way, 0.1 m too short the other (consistent to 0.35 m, within 0.5 m)
FORWARD = se3_from_vec6([1.05, 0.0, 0.0, 0.0, 0.0, 0.0])
BACKWARD = se3_inverse(se3_from_vec6([0.7, 0.0, 0.0, 0.0, 0.0, 0.0]))


def image(robot: str, frame: int) -> np.ndarray:
    return IMAGE_R0 if robot == "R0" else IMAGE_R1


def estimate(img_a: np.ndarray, img_b: np.ndarray) -> np.ndarray:
    if np.array_equal(img_a, img_b):
        return np.eye(4)
    return FORWARD if np.array_equal(img_a, IMAGE_R0) else BACKWARD


def depth(img: np.ndarray) -> np.ndarray:
    return np.full(img.shape[:2], WALL_M, np.float32)


def error_m(record) -> float:
    """How far the loop's x translation is from the truth (R1 0.8 m right of R0, either order)."""
    truth = 0.8 if record.candidate.robot_a == "R0" else -0.8
    return abs(record.verification.a_from_b[0, 3] - truth)


def inter_robot(server: MapServer) -> list:
    records = [r for r in server.loops if r.candidate.inter_robot and r.verification is not None]
    assert len(records) >= 3
    return records


def merge(robots, cameras, **kwargs) -> MapServer:
    return merge_offline(robots, image, estimate, ServerConfig(), depth=depth, cameras=cameras, **kwargs)


def test_loops_are_refined_when_both_cameras_are_known_and_equal(scene):  # noqa: F811
    _, robots = scene
    server = merge(robots, {"R0": CAMERA, "R1": CAMERA})
    for record in inter_robot(server):
        assert record.verification.refined and record.verification.accepted, record.to_dict()
        assert error_m(record) < 0.05  # the net was 0.1-0.25 m off
        assert record.to_dict()["verification"]["refined"] is True  # what loops.json carries
    summary = server.summary()
    assert summary["cameras"] == ["R0", "R1"] and summary["verifications_refined"] >= len(inter_robot(server))
    assert "camera unknown" not in summary["verification_without_depth"]


def test_a_camera_given_at_another_size_is_scaled_to_the_images(scene):  # noqa: F811
    _, robots = scene
    double = replace(CAMERA, fx=200.0, fy=200.0, cx=127.5, cy=63.5, width=256, height=128)  # CAMERA.scaled back
    assert double.scaled(CAMERA.width, CAMERA.height) == CAMERA
    server = merge(robots, {"R0": CAMERA, "R1": double})
    assert all(record.verification.refined for record in inter_robot(server))


@pytest.mark.parametrize("cameras, reason", [
    ({"R0": CAMERA}, "camera unknown"),
    ({}, "camera unknown"),
    ({"R0": CAMERA, "R1": replace(CAMERA, fx=CAMERA.fx + 3.0)}, "cameras differ"),
])
def test_without_both_cameras_the_pose_net_answers_are_verified_alone(scene, cameras, reason):  # noqa: F811
    _, robots = scene
    server = merge(robots, cameras)
    records = inter_robot(server)
    for record in records:
        assert not record.verification.refined and not record.verification.photometric_checked
        assert error_m(record) > 0.05  # the mean of the net's two answers
    counts = server.summary()["verification_without_depth"]
    assert counts[reason] >= len(records)
    # intra-robot loops of R0 (both images of R0) are refined only when R0's camera is known
    assert set(counts) <= {reason, "camera unknown"}


def test_no_depth_function_is_counted_as_depth_off(scene):  # noqa: F811
    _, robots = scene
    server = merge_offline(robots, image, estimate, ServerConfig(), cameras={"R0": CAMERA, "R1": CAMERA})
    verified = sum(record.verification is not None for record in server.loops)
    assert server.summary()["verification_without_depth"] == {"depth off": verified}
    assert not any(record.verification.refined for record in inter_robot(server))


def test_set_camera_checks_its_argument():
    server = MapServer(estimate)
    assert server.set_camera("r0", CAMERA) and not server.set_camera("r0", CAMERA)
    assert server.camera_of("r0") == CAMERA and server.camera_of("r1") is None
    with pytest.raises(ValueError, match="expected a PinholeCamera"):
        server.set_camera("r1", (100.0, 100.0, 63.5, 31.5))
