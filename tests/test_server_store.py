"""The server's SQLite store: keyframe bits kept with the odometry, schema versions and migration."""
from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from dslam.server.store import SCHEMA_VERSION, ServerStore, StoreError

#: The odometry table and meta rows as schema 1 wrote them (before the keyframe bits).
SCHEMA_1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE odometry (
    robot TEXT NOT NULL, frame INTEGER NOT NULL, seq INTEGER NOT NULL, time_s REAL NOT NULL,
    arrival INTEGER NOT NULL, cam_prev_from_cam BLOB NOT NULL, PRIMARY KEY (robot, frame));
INSERT INTO meta VALUES ('schema_version', '1');
"""


def test_keyframe_bits_are_stored_with_the_odometry(tmp_path):
    with ServerStore(tmp_path / "s.sqlite") as store:
        assert store.migrated_from is None
        for frame in range(6):
            store.add_odometry("r0", frame, frame + 1, frame / 10, np.eye(4), keyframe=frame % 3 == 0)
        store.add_odometry("r1", 0, 1, 0.0, np.eye(4))
        store.commit()
    with ServerStore(tmp_path / "s.sqlite") as store:
        assert store.keyframe_frames() == {"r0": {0, 3}}
        assert store.odometry_frames("r0").tolist() == list(range(6))


def test_a_schema_1_store_is_migrated_in_place_and_keeps_its_rows(tmp_path):
    path = tmp_path / "old.sqlite"
    db = sqlite3.connect(path)
    db.executescript(SCHEMA_1)
    db.execute("INSERT INTO odometry VALUES ('r0', 0, 1, 0.0, 0, ?)", (np.eye(4).astype("<f8").tobytes(),))
    db.commit()
    db.close()
    with ServerStore(path) as store:
        assert store.migrated_from == 1
        assert store.odometry_frames("r0").tolist() == [0] and store.keyframe_frames() == {}  # unknown: no bits
        store.add_odometry("r0", 1, 2, 0.1, np.eye(4), keyframe=True)
        store.commit()
        assert [item.frame for item in store.inputs()] == [0, 1]
    with ServerStore(path) as store:  # now a schema-2 file
        assert store.migrated_from is None and store.keyframe_frames() == {"r0": {1}}
    db = sqlite3.connect(path)
    assert db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0] == str(SCHEMA_VERSION)
    db.close()


def test_a_store_of_a_newer_schema_is_refused_untouched(tmp_path):
    path = tmp_path / "new.sqlite"
    with ServerStore(path):
        pass
    db = sqlite3.connect(path)
    db.execute("UPDATE meta SET value = '7' WHERE key = 'schema_version'")
    db.commit()
    db.close()
    with pytest.raises(StoreError, match="schema version 7, this server reads 1 to 3"):
        ServerStore(path)
    db = sqlite3.connect(path)
    assert db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0] == "7"
    db.close()


def test_a_schema_2_store_is_migrated_to_3_and_stores_cameras(tmp_path):
    """A store written before the cameras (schema 2: no cameras table) opens, keeps its rows and
    gains the table; a camera saved then survives the next opening."""
    from dslam.geometry import PinholeCamera

    path = tmp_path / "v2.sqlite"
    with ServerStore(path) as store:
        store.add_odometry("r0", 0, 1, 0.0, np.eye(4), keyframe=True)
        store.commit()
    db = sqlite3.connect(path)  # make it what schema 2 wrote
    db.execute("DROP TABLE cameras")
    db.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
    db.commit()
    db.close()
    camera = PinholeCamera(352.19, 305.9, 297.22, 78.52, 608, 160)
    with ServerStore(path) as store:
        assert store.migrated_from == 2
        assert store.keyframe_frames() == {"r0": {0}} and store.cameras() == {}
        store.save_camera("r0", camera, 0.54)
        store.commit()
    with ServerStore(path) as store:
        assert store.migrated_from is None and store.cameras() == {"r0": (camera, 0.54)}
    db = sqlite3.connect(path)
    assert db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0] == "3" == str(SCHEMA_VERSION)
    db.close()


def test_a_schema_1_store_is_migrated_through_2_to_3(tmp_path):
    path = tmp_path / "v1.sqlite"
    db = sqlite3.connect(path)
    db.executescript(SCHEMA_1)
    db.close()
    with ServerStore(path) as store:
        assert store.migrated_from == 1 and store.cameras() == {}
    db = sqlite3.connect(path)
    assert db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0] == "3"
    assert {row[1] for row in db.execute("PRAGMA table_info(cameras)")} >= {"fx", "width", "baseline_m"}
    db.close()


def test_a_restored_map_server_has_the_stored_cameras(tmp_path):
    from dslam.geometry import PinholeCamera
    from dslam.server.store import restore_map_server

    camera = PinholeCamera(352.19, 305.9, 297.22, 78.52, 608, 160)
    with ServerStore(tmp_path / "s.sqlite") as store:
        store.add_odometry("r0", 0, 1, 0.0, np.eye(4))
        store.save_camera("r1", camera)
        store.commit()
        server = restore_map_server(store, lambda a, b: np.eye(4))
    assert server.camera_of("r1") == camera and server.camera_of("r0") is None
