"""The key-expression scheme: keys, wildcards (checked with Zenoh's own matcher), parsing, checks."""
from __future__ import annotations

import numpy as np
import pytest
import zenoh

from dslam.comm.keys import KEYS, Channel, KeyMismatch, KeyScheme
from dslam.comm.messages import (Ack, Heartbeat, ImageReply, ImageRequest, InvalidField, MapDelta, MapRequest, MapUpdate,
                                 Odometry, PlaceCode)


def test_documented_keys():
    assert KEYS.odom("r0") == "dslam/robot/r0/odom"
    assert KEYS.code("r0") == "dslam/robot/r0/code"
    assert KEYS.image("r0") == "dslam/robot/r0/image"
    assert KEYS.ack("r0") == "dslam/robot/r0/ack"
    assert KEYS.heartbeat("r0") == "dslam/robot/r0/heartbeat"
    assert KEYS.map("r0") == "dslam/map/r0"
    assert KeyScheme("lab/dslam").odom("a_1") == "lab/dslam/robot/a_1/odom"


def test_every_message_has_its_key():
    pose = np.eye(4)
    cases = {
        Odometry(robot="r3", frame=1, cam_prev_from_cam=pose): "dslam/robot/r3/odom",
        PlaceCode(robot="r3", frame=1, code=np.ones(4)): "dslam/robot/r3/code",
        Heartbeat(robot="r3", frame=1, last_seq=0): "dslam/robot/r3/heartbeat",
        ImageRequest(robot="r3", frame=1): "dslam/robot/r3/image",
        ImageReply(robot="r3", frame=1, image=np.zeros((8, 8), np.uint8)): "dslam/robot/r3/image",
        Ack(robot="r3", acked_seq=4): "dslam/robot/r3/ack",
        MapUpdate(robot="r3", version=1, anchored=False, world_from_origin=pose): "dslam/map/r3",
        MapDelta(robot="r3", version=2, base_version=1): "dslam/map/r3",
        MapRequest(robot="r3", held_version=1): "dslam/robot/r3/heartbeat",
    }
    for message, key in cases.items():
        assert KEYS.for_message(message) == key
        assert KEYS.check(key, message).robot == "r3"


@pytest.mark.parametrize("robot", ["R0", "", "a" * 33, "r/0", "r*", "r 0", "r0/**"])
def test_invalid_robot_ids_make_no_key(robot):
    with pytest.raises(InvalidField, match="robot id"):
        KEYS.odom(robot)


def test_wildcards_match_what_zenoh_matches():
    def matches(expr: str, key: str) -> bool:
        return zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(key))

    assert matches(KEYS.all_robots(Channel.ODOM), KEYS.odom("r7"))
    assert not matches(KEYS.all_robots(Channel.ODOM), KEYS.code("r7"))
    assert matches(KEYS.all_robots(Channel.MAP), KEYS.map("r7"))
    assert not matches(KEYS.all_robots(Channel.MAP), KEYS.odom("r7"))
    assert matches(KEYS.everything_of("r7"), KEYS.image("r7"))
    assert not matches(KEYS.everything_of("r7"), KEYS.image("r8"))
    for key in (KEYS.odom("x"), KEYS.map("x"), KEYS.ack("x")):
        assert matches(KEYS.everything, key)
        zenoh.KeyExpr(key)  # every key is a canonical Zenoh key expression
    assert not matches(KeyScheme("other").everything, KEYS.odom("x"))


def test_parse_round_trips_and_rejects_foreign_keys():
    for channel in Channel:
        parsed = KEYS.parse(KEYS.robot("scout_2", channel))
        assert (parsed.robot, parsed.channel) == ("scout_2", channel)
    for key in ("dslam/robot/r0", "dslam/robot/r0/odom/x", "dslam/robot/R0/odom", "dslam/robot/r0/nope",
                "dslam/robot/r0/map", "other/robot/r0/odom", "dslam/map/r0/x", "dslam/map/"):
        with pytest.raises(KeyMismatch, match="key"):
            KEYS.parse(key)


def test_check_rejects_spoofed_robot_and_wrong_type():
    odom = Odometry(robot="r1", frame=2, cam_prev_from_cam=np.eye(4))
    with pytest.raises(KeyMismatch, match="robot 'r1' arrived on 'dslam/robot/r0/odom'"):
        KEYS.check("dslam/robot/r0/odom", odom)
    with pytest.raises(KeyMismatch, match="carries"):
        KEYS.check("dslam/robot/r1/code", odom)


def test_root_is_validated():
    for root in ("", "dslam/", "a//b", "a/*", "a b"):
        with pytest.raises(ValueError, match="key root"):
            KeyScheme(root)
