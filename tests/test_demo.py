"""The demo end to end on a tiny scene: render, odometry, evaluation, figures, report."""
import json

from dslam.cli import main


def test_demo_writes_report_and_metrics(tmp_path, capsys):
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--robots", "2", "--frames-per-robot", "60", "--overlap", "0.5", "--size", "304x80",
            "--threads", "1", "--no-progress"]
    assert main(args) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(metrics["robots"]) == 2 and len(metrics["ate_single_m"]) == 2
    for robot in metrics["robots"]:
        assert robot["frames"] == 60
        assert robot["path_length_m"] > 20.0  # KITTI-like speeds: about 1 m per frame
        assert 0.0 <= robot["ate_m"] < 0.25 * robot["path_length_m"]
        assert robot["kitti"] is None and "shorter" in robot["kitti_note"]
    for name in metrics["figures"].values():
        assert (out / name).is_file() and (out / name).with_suffix(".json").is_file()
    html = (out / "report.html").read_text()
    assert "trajectories.png" in html and "robot" in html
    assert "report.html" in capsys.readouterr().out

    # A second run with the same settings reuses the rendered scene.
    stamp = (out / "scene" / "robot_0" / "image_2" / "000000.png").stat().st_mtime_ns
    assert main(args) == 0
    assert (out / "scene" / "robot_0" / "image_2" / "000000.png").stat().st_mtime_ns == stamp


def test_demo_rejects_missing_route(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--route", str(tmp_path / "nope.txt")]) == 2
    assert "nope.txt" in capsys.readouterr().err
