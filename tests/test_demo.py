"""The demo end to end (server + agents as processes on loopback) and its process handling."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from dslam.cli import main
from dslam.demo import DemoConfig, DemoProcessError, ProcessGroup, WeightsChoice, choose_weights, render_scene, run_processes

METRIC_KEYS = ("ate_merged_m", "ate_single_m", "inter_robot_loops_verified", "inter_robot_loops_rejected", "bytes", "N",
               "false_loops_accepted", "bytes_per_loop", "table1", "time_s")
MESSAGE_KINDS = ("odometry", "odometry_batch", "compact_odometry_batch", "place_code", "image_request", "image_reply", "map_update", "ack", "heartbeat")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _processes_mentioning(text: str) -> list[int]:
    """Pids of live processes whose command line contains ``text`` (children of children included)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                if text in (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    found.append(int(entry.name))
            except OSError:
                pass
    return found


def test_demo_quick_runs_server_and_agents_and_leaves_nothing_behind(tmp_path, capsys):
    out = tmp_path / "demo"
    args = ["demo", "--quick", "--out", str(out), "--frames-per-robot", "60", "--overlap", "0.5", "--size", "304x80",
            "--threads", "1", "--backend", "torch", "--precision", "fp32", "--n", "5", "--allow-random-weights"]
    assert main(args) == 0
    printed = capsys.readouterr()
    random_parts = json.loads((out / "metrics.json").read_text())["weights"]["random_weights"]
    assert "report.html" in printed.out and ("RANDOM weights" in printed.out) == bool(random_parts)
    assert "robot r0" in printed.err  # the progress bars

    metrics = json.loads((out / "metrics.json").read_text())
    for key in METRIC_KEYS:
        assert key in metrics, key
    robots = ["r0", "r1"]
    assert sorted(metrics["ate_single_m"]) == robots and all(v >= 0 for v in metrics["ate_single_m"].values())
    assert metrics["ate_merged_m"] is None or metrics["ate_merged_m"] >= 0
    # loop metrics against the ground truth (dslam.eval.loops): the two robots share a corridor
    singles = metrics["ate_single_m"].values()
    assert min(singles) - 1e-9 <= metrics["ate_pooled_single_m"] <= max(singles) + 1e-9
    assert metrics["loop_segments_total"] >= 1 and len(metrics["loop_segments"]["stretches"]) == metrics["loop_segments_total"]
    assert metrics["N"] == {"r0": 5, "r1": 5}
    assert set(MESSAGE_KINDS) <= set(metrics["bytes"])
    # odometry travels in compact (int16) batches now (issue 18); float32 batches only with --odometry float32,
    # single Odometry messages only with --odom-batch 1
    assert metrics["bytes"]["compact_odometry_batch"] > 0 and metrics["bytes"]["odometry_batch"] == 0 and metrics["bytes"]["place_code"] > 0 and metrics["bytes"]["ack"] > 0
    assert metrics["bytes"]["total"] == sum(v for k, v in metrics["bytes"].items() if k != "total")
    assert isinstance(metrics["inter_robot_loops_verified"], int) and isinstance(metrics["false_loops_accepted"], int)
    assert metrics["bytes_per_loop"]["cieslewski"]["n_kp"] == 2000
    assert len(metrics["bytes_per_loop"]["per_loop"]) == metrics["inter_robot_loops_verified"]
    assert set(metrics["table1"]["robots"]) == set(robots) and metrics["table1"]["paper"]["T3_ms"] == 354.0
    assert all(metrics["table1"]["robots"][r]["frames"] == 60 for r in robots)
    assert {"scene", "run", "evaluation", "total"} <= set(metrics["time_s"])

    run = metrics["run"]
    assert run["exit_codes"] == {"server": 0, "agent r0": 0, "agent r1": 0}
    assert run["frames_seen_by_monitor"] == {"r0": 60, "r1": 60}  # progress read from the odometry keys
    for name, log in run["logs"].items():
        assert Path(log).is_file(), name
    # Nothing left behind: the children are reaped and no process names the run's folder.
    assert not [name for name, pid in run["pids"].items() if _alive(pid)]
    assert _processes_mentioning(str(out)) == []

    for name in metrics["figures"].values():
        assert (out / name).is_file() and (out / name).with_suffix(".json").is_file()
    page = (out / "report.html").read_text()
    assert "fig9_merged_map.png" in page and "fig10_traffic.png" in page and "Revisit stretches" in page
    assert ("Random weights" in page) == bool(random_parts)

    # The scene is reused by a run with the same settings.
    stamp = (out / "scene" / "robot_0" / "image_2" / "000000.png").stat().st_mtime_ns
    config = DemoConfig(out_dir=out, quick=True, frames_per_robot=60, overlap=0.5, size=(304, 80), progress=False)
    render_scene(config)
    assert (out / "scene" / "robot_0" / "image_2" / "000000.png").stat().st_mtime_ns == stamp


def test_a_failing_agent_is_reported_with_its_log_and_the_server_is_stopped(tmp_path, monkeypatch):
    import dslam.place.describe
    import dslam.vo.cnn

    monkeypatch.setattr(dslam.vo.cnn, "SHIPPED_WEIGHTS", tmp_path / "none" / "posenet.pt")
    monkeypatch.setattr(dslam.place.describe, "SHIPPED_PLACE_MODEL", tmp_path / "none" / "netvlad.pt")
    weights = choose_weights(tmp_path, allow_random_weights=True)
    folders = [tmp_path / "scene" / "robot_0"]
    (folders[0] / "image_2").mkdir(parents=True)  # a camera folder without calib.txt: the agent refuses it
    config = DemoConfig(out_dir=tmp_path, robots=1, backend="torch", precision="fp32", progress=False, timeout_s=120)
    with pytest.raises(DemoProcessError) as caught:
        run_processes(config, folders, weights)
    message = str(caught.value)
    assert message.startswith("agent r0 exited with code 2") and "calib.txt" in message
    assert str(tmp_path / "logs" / "agent_r0.log") in message
    assert _processes_mentioning(str(tmp_path)) == []  # the server, still running or starting, was stopped


def test_process_group_reports_a_log_tail_and_kills_stubborn_children(tmp_path):
    stubborn = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); time.sleep(60)"
    with ProcessGroup(grace_s=1.0) as group:
        failing = group.start("failing", [sys.executable, "-c", "print('\\n'.join(map(str, range(40)))); raise SystemExit(3)"],
                              tmp_path / "failing.log")
        sleeper = group.start("sleeper", [sys.executable, "-c", stubborn], tmp_path / "sleeper.log")
        assert failing.popen.wait(timeout=30) == 3
        deadline = time.monotonic() + 30
        while "up" not in sleeper.log_path.read_text() and time.monotonic() < deadline:
            time.sleep(0.05)
    text = failing.describe_failure("exited with code 3")
    assert text.startswith("failing exited with code 3") and text.endswith("\n".join(map(str, range(15, 40))))
    assert sleeper.popen.returncode == -signal.SIGKILL  # it ignored SIGTERM
    assert not _alive(sleeper.pid)


SUPERVISOR = textwrap.dedent("""
    import json, signal, sys, time
    from pathlib import Path
    from dslam.demo import ProcessGroup

    # A shell starts background jobs with SIGINT ignored, and children inherit that: restore
    # Python's default so the test means the same under `make test &` as in a terminal.
    signal.signal(signal.SIGINT, signal.default_int_handler)

    out = Path(sys.argv[1])
    with ProcessGroup(grace_s=2.0) as group:
        for k in range(2):
            group.start(f"child {k}", [sys.executable, "-c", "import time; time.sleep(120)"], out / f"child{k}.log")
        (out / "pids.json").write_text(json.dumps([p.pid for p in group.processes]))
        time.sleep(120)
""")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_interrupting_the_parent_stops_every_child(tmp_path, signum):
    parent = subprocess.Popen([sys.executable, "-c", SUPERVISOR, str(tmp_path)], stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "pids.json").is_file():
            assert parent.poll() is None and time.monotonic() < deadline, "the supervisor did not start its children"
            time.sleep(0.05)
        time.sleep(0.2)  # the file is written before the sleep: let the parent reach it
        children = json.loads((tmp_path / "pids.json").read_text())
        assert all(_alive(pid) for pid in children)
        parent.send_signal(signum)
        parent.wait(timeout=30)
        assert "KeyboardInterrupt" in parent.stderr.read().decode()
        assert not [pid for pid in children if _alive(pid)]
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def test_choose_weights(tmp_path, monkeypatch):
    import dslam.place.describe
    import dslam.vo.cnn
    from dslam.vo.cnn import load_pose_net

    monkeypatch.setattr(dslam.vo.cnn, "SHIPPED_WEIGHTS", tmp_path / "none" / "posenet.pt")
    monkeypatch.setattr(dslam.place.describe, "SHIPPED_PLACE_MODEL", tmp_path / "none" / "netvlad.pt")
    with pytest.raises(ValueError, match="--allow-random-weights"):
        choose_weights(tmp_path, allow_random_weights=False)
    choice = choose_weights(tmp_path, allow_random_weights=True)
    assert choice.random == ("pose_net", "place_recognizer") and choice.pose_model == tmp_path / "models" / "random_pose.pt"
    assert load_pose_net(choice.pose_model).config.width == 608

    shipped = tmp_path / "shipped.pt"
    shipped.write_bytes(b"")
    monkeypatch.setattr(dslam.vo.cnn, "SHIPPED_WEIGHTS", shipped)
    monkeypatch.setattr(dslam.place.describe, "SHIPPED_PLACE_MODEL", shipped)
    assert choose_weights(tmp_path, allow_random_weights=False) == WeightsChoice(None, ())


def test_demo_rejects_bad_options(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--route", str(tmp_path / "nope.txt")]) == 2
    assert "nope.txt" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path), "--backend", "torch"]) == 2
    assert "--precision fp32" in capsys.readouterr().err


@pytest.mark.parametrize("quick", [True, False])
def test_the_default_scenes_are_valid_grid_routes(quick):
    from dslam.sim import grid_routes, path_overlap_fractions

    config = DemoConfig(out_dir=Path("unused"), quick=quick)
    assert config.n_frames == (120 if quick else 600)
    routes = grid_routes(config.robots, config.n_frames, overlap=config.overlap, seed=config.seed)
    assert [len(route) for route in routes] == [config.n_frames] * 2
    assert all(fraction >= config.overlap - 0.02 for fraction in path_overlap_fractions(routes))


def test_the_demo_names_the_anchor_and_passes_the_code_gate(tmp_path):
    """The server's anchor is the first robot, not the first heard from (the Sim(3) map's scale
    follows the anchor, docs/server.md), and ``--code-distance`` / ``--code-rotation`` reach the agents."""
    from dslam.comm.policy import CodeGateConfig
    from dslam.demo import DemoConfig, WeightsChoice, _agent_args, _server_args

    weights = WeightsChoice(None, ())
    server = _server_args(DemoConfig(out_dir=tmp_path), weights, "tcp/127.0.0.1:7447", tmp_path, 60.0, "r0")
    assert server[server.index("--anchor") + 1] == "r0"
    plain = _agent_args(DemoConfig(out_dir=tmp_path), weights, "r1", tmp_path, "tcp/127.0.0.1:7447", tmp_path, 60.0)
    assert "--code-distance" not in plain  # the agents' own default
    gated = _agent_args(DemoConfig(out_dir=tmp_path, code_gate=CodeGateConfig(2.0, 15.0)), weights, "r1", tmp_path,
                        "tcp/127.0.0.1:7447", tmp_path, 60.0)
    assert gated[gated.index("--code-distance") + 1] == "2" and gated[gated.index("--code-rotation") + 1] == "15"
    # --camera-height goes to the agents only, and their parser takes it
    from dslam.cli import build_parser

    config = DemoConfig(out_dir=tmp_path, camera_height="none")
    heights = _agent_args(config, weights, "r1", tmp_path, "tcp/127.0.0.1:7447", tmp_path, 60.0)
    assert heights[heights.index("--camera-height") + 1] == "none" and "--camera-height" not in plain
    assert "--camera-height" not in _server_args(config, weights, "tcp/127.0.0.1:7447", tmp_path, 60.0, "r0")
    assert build_parser().parse_args(heights[3:]).camera_height == "none"


def test_the_demo_passes_the_live_view_to_its_server(tmp_path):
    """``--rerun`` / ``--rerun-serve`` / ``--rerun-interval`` reach ``dslam server`` (the interval
    only with a live view, the server's default otherwise), and the server's parser takes them."""
    from dslam.cli import build_parser
    from dslam.demo import DemoConfig, WeightsChoice, _server_args

    weights = WeightsChoice(None, ())

    def server_args(**kwargs) -> list[str]:
        return _server_args(DemoConfig(out_dir=tmp_path, **kwargs), weights, "tcp/127.0.0.1:7447", tmp_path, 60.0, "r0")

    assert not any(arg.startswith("--rerun") for arg in server_args(rerun_interval=2.0))
    args = server_args(rerun=tmp_path / "live.rrd", rerun_interval=2.0)
    assert args[args.index("--rerun") + 1] == str(tmp_path / "live.rrd") and args[args.index("--rerun-interval") + 1] == "2"
    assert "--rerun-interval" not in server_args(rerun=tmp_path / "live.rrd")
    parsed = build_parser().parse_args(args[args.index("server"):])
    assert parsed.rerun == tmp_path / "live.rrd" and parsed.rerun_interval == 2.0
    assert build_parser().parse_args(["server", "--listen", "tcp/127.0.0.1:7447", "--out", str(tmp_path)]).rerun_interval == 5.0
