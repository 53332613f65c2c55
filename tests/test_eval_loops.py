"""dslam.eval.loops: revisit stretches from hand-made pairs, their closure by loops, the pooled ATE."""
import numpy as np
import pytest

from dslam.eval.loops import (
    RevisitPairs,
    loop_closure_report,
    loop_metrics,
    pooled_single_ate,
    revisit_pairs_from_positions,
    revisit_pairs_from_truth,
    revisit_stretches,
    scene_revisit_pairs,
)
from dslam.eval.place import LoopGroundTruth
from dslam.eval.report import LoopCheck
from dslam.eval.trajectory import ate
from dslam.geometry import se3_from_vec6


def _pairs(rows, robots=("r0",)):
    """RevisitPairs from (robot_q, frame_q, robot_r, frame_r) rows of robot indices."""
    rows = np.asarray(rows, dtype=np.int64).reshape(-1, 4)
    return RevisitPairs(tuple(robots), rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], "hand-made")


def _one_robot(pairs_qr):
    return _pairs([(0, q, 0, r) for q, r in pairs_qr])


def _spans(stretches):
    return [((s.query_first, s.query_last), (s.ref_first, s.ref_last), s.direction) for s in stretches]


def test_a_stretch_breaks_at_a_query_gap_over_20_frames_and_at_a_reference_jump_over_50():
    rows = []
    rows += [(q, q - 200 + d) for q in range(200, 231) for d in (0, 1, 2)]  # one pass, three refs a query
    rows += [(q, q - 200) for q in range(250, 261)]  # 20 frames after 230: still the same stretch
    rows += [(q, q - 200) for q in range(282, 290)]  # 22 frames after 260: a new stretch
    rows += [(q, q - 200) for q in range(330, 341)] + [(q, q - 150) for q in range(341, 350)]  # ref jumps 51
    rows += [(q, 999 - q) for q in range(400, 421)]  # driven the other way
    stretches = revisit_stretches(_one_robot(rows))
    assert _spans(stretches) == [
        ((200, 260), (0, 60), 1),
        ((282, 289), (82, 89), 1),
        ((330, 340), (130, 140), 1),
        ((341, 349), (191, 199), 1),
        ((400, 420), (579, 599), -1),
    ]
    assert [s.number for s in stretches] == [0, 1, 2, 3, 4]
    assert len(stretches[0].pairs) == 31 * 3 + 11 and stretches[0].query_frames == 42


def test_a_jump_of_exactly_50_reference_frames_keeps_the_stretch_and_a_third_pass_makes_two():
    rows = [(q, q - 300) for q in range(300, 311)] + [(q, q - 251) for q in range(311, 320)]  # jump of 50
    rows += [(q, q - 500) for q in range(600, 611)] + [(q, q - 200) for q in range(600, 611)]  # two earlier passes
    assert _spans(revisit_stretches(_one_robot(rows))) == [
        ((300, 319), (0, 68), 1), ((600, 610), (100, 110), 1), ((600, 610), (400, 410), 1)]


def test_stretches_never_mix_robot_pairs():
    rows = [(0, q, 0, q - 200) for q in range(200, 210)] + [(1, q, 0, q - 200) for q in range(200, 210)]
    rows += [(1, q, 1, q - 200) for q in range(200, 210)]
    stretches = revisit_stretches(_pairs(rows, robots=("r0", "r1")))
    assert [(s.robot_query, s.robot_ref) for s in stretches] == [("r0", "r0"), ("r1", "r0"), ("r1", "r1")]
    assert all((s.query_first, s.query_last) == (200, 209) for s in stretches)
    assert revisit_stretches(_one_robot([])) == ()


def _out_and_back(n_out=150):
    """Positions about 1 m apart along a gentle S and back the same way: frame i and 2 n_out - 1 - i coincide."""
    z = np.r_[np.arange(n_out), np.arange(n_out)[::-1]].astype(float)
    return np.c_[5.0 * np.sin(z / 30.0), np.zeros_like(z), z]


def test_revisit_pairs_from_positions_one_robot_keeps_frames_more_than_100_apart():
    positions = _out_and_back()
    pairs = revisit_pairs_from_positions({"r0": positions})
    assert np.all(pairs.frame_q - pairs.frame_r > 100)
    assert np.all(np.linalg.norm(positions[pairs.frame_q] - positions[pairs.frame_r], axis=1) <= 6.0)
    # the return leg 0 m from its outbound frame: 299 - q; the turn (frames 100..199) is too close in time
    assert {(299 - r) for r in range(0, 99)} <= set(pairs.frame_q[pairs.frame_q + pairs.frame_r == 299].tolist())
    (stretch,) = revisit_stretches(pairs)
    assert stretch.direction == -1 and stretch.query_last == 299 and stretch.ref_first == 0


def test_a_split_route_counts_the_gap_along_the_route_and_separate_routes_do_not():
    positions = _out_and_back()
    split = {"r0": positions[:150], "r1": positions[150:]}
    along = revisit_pairs_from_positions(split, route_frames={"r0": np.arange(150), "r1": np.arange(150, 300)})
    alone = revisit_pairs_from_positions({"r0": positions})
    # the same pairs as the one robot's, in the split's terms
    assert sorted(zip(along.frame_q + 150, along.frame_r)) == sorted(zip(alone.frame_q, alone.frame_r))
    assert set(along.robot_q.tolist()) == {1} and set(along.robot_r.tolist()) == {0}
    separate = revisit_pairs_from_positions(split)
    assert len(separate) > len(along)  # the turn itself: two robots within 6 m, whatever their frames
    assert (0, 149) in set(zip(separate.frame_q.tolist(), separate.frame_r.tolist())) and not np.any(along.frame_q == 0)


def test_revisit_pairs_from_a_pair_list_map_route_frames_to_robots():
    truth = LoopGroundTruth.from_pairs(np.array([[250, 10], [260, 140], [400, 20], [205, 190]]), "list")
    pairs = revisit_pairs_from_truth(truth, {"r0": np.arange(0, 150), "r1": np.arange(150, 300)})
    got = sorted(zip(pairs.robot_q.tolist(), pairs.frame_q.tolist(), pairs.robot_r.tolist(), pairs.frame_r.tolist()))
    # 400 was driven by no robot; 205-190 is not more than 100 frames apart
    assert got == [(1, 100, 0, 10), (1, 110, 0, 140)]
    with pytest.raises(ValueError, match="same route frame"):
        revisit_pairs_from_truth(truth, {"r0": np.arange(0, 150), "r1": np.arange(100, 300)})


def _check(number, a, fa, b, fb, status="verified", false=False):
    return LoopCheck(number=number, robot_a=a, frame_a=fa, robot_b=b, frame_b=fb, inter_robot=a != b, status=status,
                     reason="", true_distance_m=20.0 if false else 1.0, false=false, translation_error_m=None,
                     rotation_error_deg=None)


def test_closure_counts_verified_true_loops_within_5_frames_of_a_stretch():
    rows = [(0, q, 0, q - 200) for q in range(200, 231)] + [(0, q, 0, q - 300) for q in range(400, 431)]
    rows += [(1, q, 0, q - 100) for q in range(100, 121)] + [(1, q, 1, q - 150) for q in range(300, 311)]
    stretches = revisit_stretches(_pairs(rows, robots=("r0", "r1")))
    assert [(s.robot_query, s.robot_ref, s.query_first) for s in stretches] == [
        ("r0", "r0", 200), ("r0", "r0", 400), ("r1", "r0", 100), ("r1", "r1", 300)]
    checks = [
        _check(0, "r0", 210, "r0", 15),                        # stretch 0, 5 frames off its pair (210, 10)
        _check(1, "r0", 12, "r0", 212),                        # the ends in the other order: stretch 0
        _check(2, "r0", 16, "r0", 316),                        # between the stretches: on none
        _check(3, "r0", 420, "r0", 123, false=True),           # on stretch 1, but false: closes nothing
        _check(4, "r0", 420, "r0", 120, "rejected"),           # a true candidate on stretch 1
        _check(5, "r0", 236, "r0", 36),                        # 6 frames past stretch 0's last pair (230, 30)
        _check(6, "r0", 10, "r1", 110),                        # r1's frame 110 against r0's 10: stretch 2
        _check(7, "r0", 230, "r0", 30, "outlier"),             # switched off by GNC: a candidate only
        _check(8, "r0", 235, "r0", 35),                        # 5 frames past (230, 30): still stretch 0
    ]
    report = loop_closure_report(stretches, checks)
    assert report.closed_by == ((0, 1, 8), (), (6,), ())
    assert report.candidates_on == ((0, 1, 7, 8), (4,), (6,), ())
    assert report.total == 4 and report.closed == 2 and report.closed_fraction == pytest.approx(0.5)
    assert report.candidates == 9 and report.true_candidates == 8
    assert report.candidate_precision == pytest.approx(8 / 9)
    assert report.candidate_recall == pytest.approx(3 / 4)
    assert report.verified_off_stretch == (2, 5)
    summary = report.to_dict()
    assert summary["loop_segments_closed_count"] == 2
    assert [s["closed"] for s in summary["stretches"]] == [True, False, True, False]


def test_no_stretches_and_no_candidates_give_none_not_zero():
    report = loop_closure_report((), [])
    assert report.closed_fraction is None and report.candidate_precision is None and report.candidate_recall is None


def _line(n, drift=0.0):
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n)
    poses[:, 0, 3] = 3.0 * np.sin(np.arange(n) / 20.0)
    if drift:
        for k in range(n):
            poses[k] = poses[k] @ se3_from_vec6(np.array([0, 0, 0, 0, drift * k, 0]))
            poses[k, 0, 3] += 0.002 * drift * k**2
    return poses


def test_pooled_ate_is_the_rms_over_all_frames_not_the_mean_of_the_robots():
    gt = {"a": _line(300), "b": _line(60)}
    est = {"a": _line(300, drift=0.01), "b": _line(60, drift=0.05)}
    pooled = pooled_single_ate(gt, est)
    a, b = (ate(gt[r], est[r], "se3") for r in ("a", "b"))
    assert pooled.frames == 360
    expected = np.sqrt((np.sum(a.errors_m**2) + np.sum(b.errors_m**2)) / 360)
    assert pooled.rmse_m == pytest.approx(expected)
    assert pooled.rmse_m != pytest.approx((a.rmse_m + b.rmse_m) / 2, rel=1e-3)
    assert pooled.per_robot_rmse_m == pytest.approx({"a": a.rmse_m, "b": b.rmse_m})
    with pytest.raises(ValueError, match="ground truth"):
        pooled_single_ate({"a": gt["a"]}, est)


def test_scene_pairs_use_the_route_frames_of_sim_json_and_loop_metrics_fill_the_fields(tmp_path):
    import json

    positions = _out_and_back()
    poses = np.tile(np.eye(4), (300, 1, 1))
    poses[:, :3, 3] = positions
    folders = {}
    for k, (robot, span) in enumerate((("r0", (0, 150)), ("r1", (150, 300)))):
        folders[robot] = tmp_path / f"robot_{k}"
        folders[robot].mkdir()
        (folders[robot] / "sim.json").write_text(json.dumps({"source": "my_route.txt", "source_frames": list(span)}))
    gt = {"r0": poses[:150], "r1": poses[150:]}
    pairs = scene_revisit_pairs(folders, gt)
    assert set(pairs.robot_q.tolist()) == {1} and "route frame numbers" in pairs.source
    checks = [_check(0, "r1", 149 - 20, "r0", 20)]  # frame 279 of the route against frame 20: the same spot
    metrics = loop_metrics(pairs, checks, gt, {"r0": poses[:150], "r1": poses[150:]})
    assert metrics["loop_segments_total"] == 1 and metrics["loop_segments_closed"] == 1.0
    assert metrics["candidate_precision"] == 1.0 and metrics["ate_pooled_single_m"] == pytest.approx(0.0, abs=1e-9)
    # parts that share route frames meet there: taken as separate routes
    (folders["r1"] / "sim.json").write_text(json.dumps({"source": "my_route.txt", "source_frames": [140, 300]}))
    shared = scene_revisit_pairs(folders, {"r0": poses[:150], "r1": poses[140:]})
    assert "frames of one robot" in shared.source and ((shared.robot_q == 1) & (shared.frame_q == 0)).any()
    (folders["r1"] / "sim.json").write_text(json.dumps({"source": "my_route.txt", "source_frames": [150, 300]}))
    # a pair list in the route's numbers takes over from the positions
    (tmp_path / "pairs.txt").write_text("290 9\n")
    listed = scene_revisit_pairs(folders, gt, loop_pairs=tmp_path / "pairs.txt")
    assert list(zip(listed.frame_q, listed.frame_r)) == [(140, 9)]


def test_eval_loops_reads_a_demo_folder(tmp_path, capsys):
    import json

    from dslam.cli import main
    from dslam.data.trajectory import write_kitti_poses

    poses = np.tile(np.eye(4), (300, 1, 1))
    poses[:, :3, 3] = _out_and_back()
    robots = []
    for k, span in enumerate(((0, 150), (150, 300))):
        scene = tmp_path / "scene" / f"robot_{k}"
        scene.mkdir(parents=True)
        origin = poses[span[0]]
        write_kitti_poses(scene / "poses.txt", np.linalg.inv(origin)[None] @ poses[span[0]:span[1]])
        write_kitti_poses(scene / "world_from_origin.txt", origin[None])
        (scene / "sim.json").write_text(json.dumps({"source": "route.txt", "source_frames": list(span)}))
        agent = tmp_path / "agents" / f"r{k}"
        agent.mkdir(parents=True)
        write_kitti_poses(agent / "odometry.txt", np.linalg.inv(origin)[None] @ poses[span[0]:span[0] + 140])
        robots.append({"id": k, "folder": f"robot_{k}", "frames": list(span)})
    (tmp_path / "scene" / "robots.json").write_text(json.dumps({"robots": robots}))
    (tmp_path / "server").mkdir()
    loops = [{"number": 0, "robot_a": "r1", "frame_a": 129, "robot_b": "r0", "frame_b": 20, "status": "verified"},
             {"number": 1, "robot_a": "r1", "frame_a": 100, "robot_b": "r0", "frame_b": 120, "status": "rejected"}]
    (tmp_path / "server" / "loops.json").write_text(json.dumps(loops))
    assert main(["eval", "loops", "--run", str(tmp_path), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    # r1's frames 140-149 were never reached: pairs of them are left out, the stretch ends at r1's frame 139
    (stretch,) = metrics["loop_segments"]["stretches"]
    assert stretch["robot_query"] == "r1" and stretch["query_frames"][1] <= 139
    assert metrics["loop_segments_closed"] == 1.0 and metrics["candidate_precision"] == 0.5
    assert metrics["ate_pooled_single_m"] == pytest.approx(0.0, abs=1e-6)
    assert main(["eval", "loops", "--run", str(tmp_path)]) == 0
    assert "closed by loops [0]" in capsys.readouterr().out
    assert main(["eval", "loops", "--run", str(tmp_path / "scene")]) == 2
    assert "robots.json" in capsys.readouterr().err
