"""The road-plane metric scale (dslam.vo.ground): its settings, its bookkeeping, where the height comes from.

The fit itself on rendered frames, and the tracker made metric by it, are tested in
``test_vo_keyframe.py`` (they share its rendered drive)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from dslam.data.sequence import camera_height_of
from dslam.geometry import PinholeCamera, se3
from dslam.sim import CAMERA_HEIGHT_M
from dslam.vo.ground import GroundConfig, GroundScale, PlaneFit
from dslam.vo.robot import ground_config_for, keyframe_config_for, parse_camera_height

CAMERA = PinholeCamera(fx=350.0, fy=350.0, cx=300.0, cy=80.0, width=608, height=160)


def test_the_height_a_sequence_states(tmp_path):
    assert camera_height_of(tmp_path) is None  # no sim.json: a real camera's folder states none
    (tmp_path / "sim.json").write_text(json.dumps({"route": "grid"}))
    assert camera_height_of(tmp_path) == CAMERA_HEIGHT_M  # a render from before the field: the simulator's rig
    (tmp_path / "sim.json").write_text(json.dumps({"camera_height_m": 1.2}))
    assert camera_height_of(tmp_path) == 1.2
    for bad in ({"camera_height_m": -1}, {"camera_height_m": "tall"}, {"camera_height_m": True}, [1.65]):
        (tmp_path / "sim.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match="sim.json"):
            camera_height_of(tmp_path)
    (tmp_path / "sim.json").write_text("{not json")
    with pytest.raises(ValueError, match="sim.json: not readable JSON"):
        camera_height_of(tmp_path)


def test_the_camera_height_option(tmp_path):
    assert parse_camera_height("auto") == "auto" and parse_camera_height(" AUTO ") == "auto"
    assert parse_camera_height("none") is None and parse_camera_height(None) is None
    assert parse_camera_height("1.65") == 1.65 and parse_camera_height(2) == 2.0
    for bad in ("-1", "0", "nan", "high"):
        with pytest.raises(ValueError, match="camera height"):
            parse_camera_height(bad)
    assert ground_config_for(tmp_path) is None and keyframe_config_for(tmp_path).ground is None
    assert ground_config_for(tmp_path, 1.5).camera_height_m == 1.5  # given: used whatever the folder says
    (tmp_path / "sim.json").write_text(json.dumps({"camera_height_m": 1.4}))
    assert keyframe_config_for(tmp_path).ground.camera_height_m == 1.4
    assert ground_config_for(tmp_path, "none") is None


def test_ground_config_checks_its_values():
    for bad in ({"camera_height_m": 0}, {"max_distance_m": 3.0}, {"max_factor": 1.0}, {"window": 0},
                {"min_gradient": -0.1}, {"max_error": 0}):
        with pytest.raises(ValueError, match="GroundConfig"):
            GroundConfig(**bad)


def test_ground_scale_keeps_the_median_of_its_window_and_counts_what_it_refuses(monkeypatch):
    import dslam.vo.ground as ground

    heights = iter([1.5, 1.5, 1.5, 1.65 / 1.2, 1.65, 0.5])
    fits = {"tilt": PlaneFit(1.5, 10.0, 0.004, 900), "residual": PlaneFit(1.5, 1.0, 0.05, 900)}
    kind = {"next": None}

    def fake_fit(planes_a, planes_b, camera, b_from_a, config, start_height=None):
        if kind["next"] is not None:
            return fits[kind["next"]]
        return PlaneFit(next(heights), 1.0, 0.004, 900)

    monkeypatch.setattr(ground, "fit_road_plane", fake_fit)
    scale = GroundScale(CAMERA, GroundConfig(min_samples=3, window=5))
    forward = se3(translation=[0.0, 0.0, -3.0])
    assert scale.factor == 1.0
    assert scale.add((), (), se3(translation=[0.0, 0.0, -0.5])) is None  # too short a baseline
    turning = se3(rotation=cv2.Rodrigues(np.array([0.0, np.radians(8.0), 0.0]))[0], translation=[0.0, 0.0, -3.0])
    assert scale.add((), (), turning) is None
    for _ in range(2):
        scale.add((), (), forward)
    assert scale.factor == 1.0  # fewer than min_samples
    scale.add((), (), forward)
    assert scale.factor == pytest.approx(1.65 / 1.5)  # the camera seen 1.5 m up: the VO is 10 % short
    scale.add((), (), forward, used_factor=1.0)       # one pair at 1.2: the median stays
    assert scale.factor == pytest.approx(1.65 / 1.5)
    # a pair made with depth already scaled by the factor: its VO is metric, the camera at 1.65 m
    scale.add((), (), forward, used_factor=1.65 / 1.5)
    assert scale.factor == pytest.approx(1.65 / 1.5)
    assert scale.add((), (), forward) is None  # 0.5 m: more than max_factor away from the scale
    for reason in ("tilt", "residual"):
        kind["next"] = reason
        assert scale.add((), (), forward) is None
    assert scale.rejected == {"baseline": 1, "turning": 1, "far from the scale": 1, "tilt": 1, "residual": 1}
    summary = scale.summary()
    assert summary["samples"] == 5 and summary["camera_height_m"] == GroundConfig().camera_height_m


def test_a_resumed_tracker_goes_on_with_the_samples_of_the_earlier_run():
    from dslam.vo.keyframe import KeyframeConfig, KeyframeTracker

    config = KeyframeConfig(ground=GroundConfig(min_samples=3))
    tracker = KeyframeTracker(CAMERA, lambda image: np.full((128, 416), 10.0, np.float32), config)
    logged = []
    tracker.on_ground_sample = logged.append
    tracker.resume_ground([1.1, 1.1], [1.1])
    assert tracker.scale_factor == 1.0  # two samples before the resume frame: fewer than min_samples
    image = (np.random.default_rng(0).random((160, 608, 3)) * 255).astype(np.uint8)
    tracker.track(image, None)  # the first keyframe's depth with the scale before the frame's own sample
    assert tracker.scale_factor == pytest.approx(1.1) and tracker.ground.on_sample == logged.append
    tracker.reset()  # (the pipeline resets after its calibration): the resumed samples stay
    assert tracker.scale_factor == 1.0 and tracker.ground.on_sample == logged.append
    tracker.track(image, None)
    assert tracker.scale_factor == pytest.approx(1.1) and logged == []
    with pytest.raises(ValueError, match="positive"):
        GroundScale(CAMERA).restore([0.0])
