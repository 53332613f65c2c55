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
