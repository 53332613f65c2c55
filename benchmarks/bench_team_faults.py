"""Faults in a team without a server (issue 21): three protocol-level robots (``python -m
dslam.team_robot``, each a process with its own Zenoh router, on loopback) driving long enough for
a 30 s partition in the middle of the run, through one fault each, against an undisturbed run.

Usage: ``python benchmarks/bench_team_faults.py [--frames 1200] [--fps 20] [--partition-s 30]
[--scenarios undisturbed host_killed partitioned restarted standby_restarted] [--auth] [--repeat K] [--json]``
(``--auth``: the team's credentials, ``dslam credentials --team``: mutual TLS between the robots'
routers and the team's access control on each; ``--repeat``: each fault scenario K times).

Scenarios (T = ``--team-timeout``, 2 s; r0 hosts first, r1 is its standby, r2 neither):

* ``undisturbed``: the reference map.
* ``host_killed``: r0 SIGKILLed at half time, started again once r1 hosts (it resumes as a member).
* ``partitioned``: r2's router closed at a quarter of the run for ``--partition-s`` s (every Zenoh
  session to r2 ends; it keeps driving, its outbox grows), then opened again.
* ``restarted``: r2 (neither host nor standby) SIGKILLed at half time and started again at once
  with the same id and out dir: it asks the host where to resume and drives on from there.
* ``standby_restarted``: the same for the standby r1 (the host streams it a new copy).

Figures per scenario: the final host; every robot's store complete (every odometry frame and place
code of every robot in the final host's store); acknowledged messages lost (frames a robot saw
acknowledged that are not in the final store; for the host kill, the frames acknowledged before
the kill that are not in the copy the standby took over from); merged ATE (RMSE of the merged
positions against the truth, in r0's first camera frame, no alignment) and its ratio to the
undisturbed run's; the map difference (RMS of the position difference between this run's merged
map and the undisturbed run's, over every frame of every robot); the longest acknowledgement gap of
each robot; for the host kill the takeover time after the kill and each survivor's first
acknowledgement after the takeover; for the partition the messages r2 resent.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import numpy as np

from dslam.team_robot import LoopbackTeam

TEAM = ("r0", "r1", "r2")
SCENARIOS = ("undisturbed", "host_killed", "partitioned", "restarted", "standby_restarted")


class FaultTeam(LoopbackTeam):
    """Three team robot processes on loopback ports, each with its router (:class:`dslam.team_robot.LoopbackTeam`)."""

    def __init__(self, root: Path, frames: int, fps: float, timeout_s: float, credentials: dict | None = None,
                 robot_args: tuple[str, ...] = ()) -> None:
        super().__init__(root, TEAM, ("--frames", str(frames), "--fps", str(fps), "--team-timeout", str(timeout_s),
                                      *robot_args), credentials)

    def wait_for(self, name: str, pattern: str, timeout_s: float = 60.0) -> float:
        """The UNIX time of the first log line of ``name`` matching ``pattern``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            text = self.log(name)
            match = re.search(pattern, text)
            if match:
                start = text.rfind("\n", 0, match.start()) + 1
                return datetime.strptime(text[start:start + 23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
            time.sleep(0.05)
        raise RuntimeError(f"{name}: no {pattern!r} within {timeout_s} s")

    def report(self, robot: str) -> dict | None:
        path = self.root / robot / "robot.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def final_host(self) -> Path | None:
        hosts = [self.root / r / "host" for r in TEAM if (self.root / r / "host" / "summary.json").is_file()
                 and all((self.root / r / "host" / f"robot_{x}_merged.txt").is_file() for x in TEAM)]
        return max(hosts, key=lambda h: (h / "summary.json").stat().st_mtime) if hosts else None


def merged_positions(host: Path) -> dict[str, np.ndarray]:
    from dslam.data.trajectory import read_kitti_poses

    return {robot: read_kitti_poses(host / f"robot_{robot}_merged.txt").poses[:, :3, 3] for robot in TEAM}


def acked_frames(report: dict, before_s: float | None = None) -> set[int]:
    """Odometry frames in the messages ``report``'s robot saw acknowledged (before ``before_s``)."""
    acks = [seq for t, seq in report["acks"] if before_s is None or t < before_s]
    limit = max(acks, default=0)
    return {f for seq, (kind, frames) in report["sent"].items() if int(seq) <= limit and kind == "odometry" for f in frames}


def run_scenario(name: str, root: Path, scene, frames: int, fps: float, timeout_s: float, partition_s: float,
                 credentials: dict | None = None, robot_args: tuple[str, ...] = ()) -> dict:
    from dslam.server.store import ServerStore

    team = FaultTeam(root, frames, fps, timeout_s, credentials, robot_args)
    run_s = frames / fps
    out: dict = {"scenario": name}
    started = time.time()
    try:
        for robot in TEAM:
            extra = ("--partition-at", str(frames // 4), "--partition-s", str(partition_s)) \
                if name == "partitioned" and robot == "r2" else ()
            team.start(robot, *extra)
        team.wait_for("r0.log", r"hosting \{'term': 1")
        team.wait_for("r1.log", r"copy complete")
        if name in ("host_killed", "restarted", "standby_restarted"):
            time.sleep(max(0.0, started + run_s / 2 - time.time()))
            victim = {"host_killed": "r0", "restarted": "r2", "standby_restarted": "r1"}[name]
            out["killed"] = victim
            killed_at = team.kill(victim)
            out["killed_at_s"] = round(killed_at - started, 2)
            if name == "host_killed":
                takeover_at = team.wait_for("r1.log", r"hosting \{'term': 2, 'from_copy': True")
                out["takeover_s"] = round(takeover_at - killed_at, 3)
            team.start(victim, log_name=f"{victim}_restarted.log")
        codes = team.wait(run_s + partition_s + 180.0)
    finally:
        team.stop()
    out["wall_s"] = round(time.time() - started, 1)
    out["exit_codes"] = codes
    host = team.final_host()
    out["final_host"] = None if host is None else host.parent.name
    reports = {robot: team.report(robot) for robot in TEAM}
    out["released"] = sorted(r for r, rep in reports.items() if rep is not None and rep["released"])
    out["longest_ack_gap_s"] = {r: round(rep["longest_ack_gap_s"], 2) for r, rep in reports.items()
                                if rep is not None and rep["longest_ack_gap_s"] is not None}
    out["resent"] = {r: rep["resent"] for r, rep in reports.items() if rep is not None}
    out["resent_on_new_host"] = {r: rep.get("resent_on_new_host") for r, rep in reports.items()
                                 if rep is not None and rep.get("resent_on_new_host")}
    if name in ("restarted", "standby_restarted", "host_killed"):
        out["resumed_at_frame"] = reports[out["killed"]]["start_frame"] if reports[out["killed"]] else None
    if name == "partitioned" and reports["r2"] is not None and reports["r2"]["partition"]:
        part = reports["r2"]["partition"]
        out["partition"] = {"from_s": round(part["start"] - started, 2), "length_s": round(part["end"] - part["start"], 2)}
    if host is None:
        out["error"] = "no host wrote a merged map of every robot"
        return out
    summary = json.loads((host / "summary.json").read_text())
    missing, lost = {}, {}
    with ServerStore(host / "server.sqlite") as store:
        for k, robot in enumerate(TEAM):
            odometry = set(store.odometry_frames(robot).tolist())
            codes_in = set(store.code_frames(robot).tolist())
            gap = (len(set(range(frames)) - odometry), len(set(range(0, frames, scene.code_period)) - codes_in))
            if any(gap):
                missing[robot] = {"odometry_frames": gap[0], "codes": gap[1]}
            if reports[robot] is not None:
                lost[robot] = len(acked_frames(reports[robot]) - odometry)
    out["store_missing"] = missing
    out["acknowledged_lost"] = lost
    if name == "host_killed" and summary.get("restored"):
        restored = summary["restored"]["inputs"]["odometry"]
        out["acknowledged_before_kill_not_in_copy"] = {
            r: len({f for f in acked_frames(reports[r], killed_at) if f >= restored.get(r, 0)})
            for r in ("r1", "r2") if reports[r] is not None}
        out["restore"] = {"inputs": summary["restored"]["inputs"], "restore_ms": summary["restored"].get("restore_ms")}
        out["first_ack_after_takeover_s"] = {
            r: round(min((t for t, _ in reports[r]["acks"] if t > takeover_at), default=float("nan")) - takeover_at, 3)
            for r in ("r1", "r2") if reports[r] is not None}
    positions = merged_positions(host)
    errors = [np.linalg.norm(positions[robot] - scene.truth_in_common(k)[:, :3, 3], axis=1) for k, robot in enumerate(TEAM)]
    out["merged_ate_m"] = round(float(np.sqrt(np.mean(np.concatenate(errors) ** 2))), 4)
    out["inter_robot_loops"] = summary.get("inter_robot_loops_verified")
    out["positions"] = positions
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1200, help="frames per robot (default 1200: 60 s at 20 fps)")
    parser.add_argument("--fps", type=float, default=20.0)
    parser.add_argument("--team-timeout", type=float, default=2.0)
    parser.add_argument("--partition-s", type=float, default=30.0)
    parser.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=list(SCENARIOS))
    parser.add_argument("--auth", action="store_true", help="the team's credentials: mutual TLS and access control")
    parser.add_argument("--no-resend-on-new-host", action="store_true",
                        help="robots resend only when acknowledgements stall (the behaviour before the new-host resend)")
    parser.add_argument("--repeat", type=int, default=1, help="run each fault scenario this many times")
    parser.add_argument("--keep", type=Path, help="run in this folder and keep it (logs, stores), not in a temporary one")
    parser.add_argument("--json", action="store_true", help="one line of JSON")
    args = parser.parse_args()
    from dslam.team_robot import ProtocolScene

    scene = ProtocolScene(robots=len(TEAM), frames=args.frames, seed=0)
    faults = [s for s in args.scenarios if s != "undisturbed"]
    scenarios = ["undisturbed"] + [s for s in faults for _ in range(args.repeat)]
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-team-faults-") as scratch:
        tmp = args.keep if args.keep is not None else Path(scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        credentials = None
        if args.auth:
            from dslam.comm.team_auth import generate_team_credentials

            credentials = generate_team_credentials(Path(tmp) / "credentials", TEAM)
        for k, name in enumerate(scenarios):
            root = Path(tmp) / f"{k}-{name}"
            root.mkdir()
            load = os.getloadavg()[0]
            result = run_scenario(name, root, scene, args.frames, args.fps, args.team_timeout, args.partition_s,
                                  credentials, ("--no-resend-on-new-host",) if args.no_resend_on_new_host else ())
            result["load_average_1min"] = [round(load, 2), round(os.getloadavg()[0], 2)]
            results.append(result)
            print(f"{name}: done in {result['wall_s']} s", file=sys.stderr, flush=True)
    reference = results[0].get("positions")
    for result in results:
        positions = result.pop("positions", None)
        if reference is not None and positions is not None:
            diff = np.concatenate([np.linalg.norm(positions[r] - reference[r], axis=1) for r in TEAM])
            result["map_difference_rms_m"] = round(float(np.sqrt(np.mean(diff ** 2))), 4)
            result["map_difference_max_m"] = round(float(diff.max()), 4)
            result["ate_vs_undisturbed"] = round(result["merged_ate_m"] / results[0]["merged_ate_m"], 4)
    report = {"frames": args.frames, "fps": args.fps, "team_timeout_s": args.team_timeout, "auth": args.auth,
              "resend_on_new_host": not args.no_resend_on_new_host,
              "partition_s": args.partition_s, "cpus": os.cpu_count(), "results": results}
    print(json.dumps(report, indent=None if args.json else 1, default=str))
    ok = all(not r.get("error") and not r.get("store_missing") and not any(r.get("acknowledged_lost", {}).values())
             and len(r.get("released", [])) == len(TEAM) for r in results)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
