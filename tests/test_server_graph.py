"""dslam.server.graph: two drifting robots merged by loops; GNC switches false loops off."""
import numpy as np
import pytest

from dslam.eval.trajectory import ate
from dslam.geometry import relative_se3, rotation_angle, se3_from_vec6
from dslam.server.graph import GraphConfig, LoopConstraint, optimise_pose_graph
from dslam.server.synthetic import drifting_odometry, polyline_route

SQUARE = np.array([[0, 0], [0, 200], [100, 200], [100, 0], [0, 0]], float)
OFFSET = 300  # robot 1 starts half-way round the 600 m loop


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    route = polyline_route(SQUARE)[:-1]  # 600 poses, the last one before the start
    truth = {"R0": route, "R1": np.roll(route, -OFFSET, axis=0)}
    odometry = {name: drifting_odometry(poses, rng) for name, poses in truth.items()}
    true_loops = []
    for frame_b in range(0, 600, 30):
        frame_a = (frame_b + OFFSET) % 600
        noise = se3_from_vec6(np.r_[rng.normal(0, 0.1, 3), rng.normal(0, 0.005, 3)])
        true_loops.append(LoopConstraint("R0", frame_a, "R1", frame_b, relative_se3(truth["R0"][frame_a], truth["R1"][frame_b]) @ noise))
    false_loops = [
        LoopConstraint("R0", 400, "R1", 10, se3_from_vec6([3.0, 0.0, 1.0, 0.0, 0.2, 0.0])),
        LoopConstraint("R1", 200, "R0", 35, se3_from_vec6([-2.0, 0.0, 4.0, 0.0, -0.1, 0.0])),
    ]
    keyframes = {name: np.arange(0, 600, 5) for name in truth}
    return truth, odometry, true_loops, false_loops, keyframes


def _merged_ate(result, truth):
    estimate = np.concatenate([result.common_from_cam[name] for name in truth])
    reference = np.concatenate([truth[name] for name in truth])
    return ate(reference, estimate).rmse_m


def test_merging_reduces_drift_and_rejects_false_loops(scene):
    truth, odometry, true_loops, false_loops, keyframes = scene
    raw = {name: ate(truth[name], odometry[name]).rmse_m for name in truth}
    clean = optimise_pose_graph(odometry, true_loops, keyframes=keyframes)
    dirty = optimise_pose_graph(odometry, true_loops + false_loops, keyframes=keyframes)
    assert clean.joined == dirty.joined == ("R0", "R1")
    merged = _merged_ate(dirty, truth)
    assert merged < 0.5 * min(raw.values()), (merged, raw)  # one common alignment beats each robot alone
    np.testing.assert_array_equal(dirty.loop_weights[-2:], [0.0, 0.0])
    assert np.all(dirty.loop_weights[:-2] > 0.99) and dirty.loop_inlier.tolist() == [True] * 20 + [False] * 2
    # The false loops do not move the map.
    for name in truth:
        shift = np.linalg.norm(dirty.common_from_cam[name][:, :3, 3] - clean.common_from_cam[name][:, :3, 3], axis=1)
        assert shift.max() < 1e-3, (name, shift.max())
    # GNC ran only where a loop did not fit, and skipping it on the clean graph changed nothing.
    assert dirty.ran_gnc and not clean.ran_gnc
    forced = optimise_pose_graph(odometry, true_loops, GraphConfig(gnc_when_needed=False), keyframes=keyframes)
    assert forced.ran_gnc and np.all(forced.loop_weights > 0.99)
    for name in truth:
        np.testing.assert_allclose(forced.common_from_cam[name][:, :3, 3], clean.common_from_cam[name][:, :3, 3], atol=1e-3)
    # Without robust estimation the same false loops ruin it: the test above can fail.
    plain = optimise_pose_graph(odometry, true_loops + false_loops, GraphConfig(robust="none"), keyframes=keyframes)
    assert _merged_ate(plain, truth) > 3 * merged


def test_common_frame_is_the_anchors_origin(scene):
    truth, odometry, true_loops, _, keyframes = scene
    result = optimise_pose_graph(odometry, true_loops, keyframes=keyframes)
    np.testing.assert_allclose(result.common_from_robot_origin["R0"], np.eye(4), atol=1e-6)
    # Robot 1's origin, seen from robot 0's origin: the true relative pose of their first frames.
    expected = relative_se3(truth["R0"][0], truth["R1"][0])
    found = result.common_from_robot_origin["R1"]
    # (224 m away; a convention error would miss by hundreds of metres, drift leaves a few)
    assert np.linalg.norm(found[:3, 3] - expected[:3, 3]) < 4.0
    assert np.degrees(rotation_angle(found[:3, :3].T @ expected[:3, :3])) < 3.0
    # Every frame is corrected, not only the keyframes, and the keyframes hold the loop ends.
    assert result.common_from_cam["R1"].shape == (600, 4, 4)
    assert set(result.keyframes["R0"]) >= {loop.frame_a for loop in true_loops}


def test_warm_start_from_a_previous_solution_gives_the_same_map(scene):
    truth, odometry, true_loops, false_loops, keyframes = scene
    first = optimise_pose_graph(odometry, true_loops[:10], keyframes=keyframes)
    cold = optimise_pose_graph(odometry, true_loops + false_loops, keyframes=keyframes)
    warm = optimise_pose_graph(odometry, true_loops + false_loops, keyframes=keyframes, initial_common_from_cam=first.common_from_cam)
    np.testing.assert_array_equal(warm.loop_inlier, cold.loop_inlier)
    for name in truth:
        np.testing.assert_allclose(warm.common_from_cam[name][:, :3, 3], cold.common_from_cam[name][:, :3, 3], atol=1e-3)


def test_a_robot_joins_at_its_first_inter_robot_loop(scene):
    truth, odometry, true_loops, _, keyframes = scene
    intra = LoopConstraint("R1", 599, "R1", 0, relative_se3(truth["R1"][599], truth["R1"][0]))
    alone = optimise_pose_graph(odometry, [intra], keyframes=keyframes)
    assert alone.joined == ("R0",) and alone.not_joined == ("R1",)
    assert np.isnan(alone.loop_weights[0]) and not alone.loop_in_graph[0]
    np.testing.assert_allclose(alone.common_from_cam["R0"], odometry["R0"], atol=1e-6)  # nothing to correct
    joined = optimise_pose_graph(odometry, [intra, true_loops[0]], keyframes=keyframes)
    assert joined.joined == ("R0", "R1") and joined.loop_in_graph.all()
    # A loop beyond the odometry received waits outside the graph.
    late = LoopConstraint("R0", 900, "R1", 0, np.eye(4))
    waiting = optimise_pose_graph(odometry, [true_loops[0], late], keyframes=keyframes)
    assert waiting.loop_in_graph.tolist() == [True, False]


def test_a_robot_can_join_through_another_that_joined_later_in_the_list():
    rng = np.random.default_rng(11)
    route = polyline_route(SQUARE)[:-1]
    truth = {"R0": route, "R1": np.roll(route, -300, axis=0), "R2": np.roll(route, -150, axis=0)}
    odometry = {name: drifting_odometry(poses, rng) for name, poses in truth.items()}

    def loop(robot_a, frame_a, robot_b, frame_b):
        return LoopConstraint(robot_a, frame_a, robot_b, frame_b, relative_se3(truth[robot_a][frame_a], truth[robot_b][frame_b]))

    # R1 only meets R2, and R2 only meets R0: R1 joins through R2, listed after it.
    loops = [loop("R2", f, "R1", (f + 450) % 600) for f in range(0, 600, 40)]
    loops += [loop("R0", (f + 150) % 600, "R2", f) for f in range(0, 600, 40)]
    result = optimise_pose_graph(odometry, loops, keyframes={name: np.arange(0, 600, 5) for name in truth})
    assert set(result.joined) == {"R0", "R1", "R2"} and result.joined[0] == "R0"
    assert _merged_ate(result, truth) < 0.5 * min(ate(truth[n], odometry[n]).rmse_m for n in truth)


def test_bad_input():
    with pytest.raises(ValueError, match="no trajectories"):
        optimise_pose_graph({}, [])
    with pytest.raises(ValueError, match="anchor"):
        optimise_pose_graph({"R0": np.tile(np.eye(4), (3, 1, 1))}, [], anchor="R9")
    with pytest.raises(ValueError, match="robust"):
        GraphConfig(robust="cauchy")
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        optimise_pose_graph({"R0": np.eye(4)}, [])


def test_a_robot_whose_odometry_drifts_10_to_15_percent_still_merges(scene):
    """Scale and yaw drift injected into a good trajectory (a weaker VO, or one on real frames):
    its true loops stay inliers (not switched off because the odometry drifted) and the merge
    removes most of the error."""
    truth, odometry, true_loops, _, keyframes = scene
    rng = np.random.default_rng(11)
    drifting = dict(odometry)
    # robot 1: 12 % short and turning 0.05 deg a frame too much (5 deg per 100 m)
    drifting["R1"] = drifting_odometry(truth["R1"], rng, translation_noise_frac=0.01, yaw_bias_deg=0.05)
    steps = np.linalg.inv(drifting["R1"][:-1]) @ drifting["R1"][1:]
    steps[:, :3, 3] *= 0.88
    poses = [np.eye(4)]
    for step in steps:
        poses.append(poses[-1] @ step)
    drifting["R1"] = np.stack(poses)
    raw = ate(truth["R1"], drifting["R1"]).rmse_m
    result = optimise_pose_graph(drifting, true_loops, keyframes=keyframes)
    assert result.joined == ("R0", "R1")
    assert result.loop_inlier.all(), result.loop_weights
    merged = _merged_ate(result, truth)
    assert raw > 10.0 and merged < 0.25 * raw, (raw, merged)
    # the same loops refined with depth (the tighter noise model) stay inliers too
    from dataclasses import replace
    tight = optimise_pose_graph(drifting, [replace(loop, refined=True) for loop in true_loops], keyframes=keyframes)
    assert tight.joined == ("R0", "R1") and tight.loop_inlier.all(), tight.loop_weights
    assert _merged_ate(tight, truth) < 0.25 * raw
    # an SE(3) graph cannot absorb the scale drift: TLS switches most of the true loops off
    rigid = optimise_pose_graph(drifting, true_loops, GraphConfig(similarity=False), keyframes=keyframes)
    assert rigid.loop_inlier.sum() < 0.5 * len(true_loops)


def test_a_metric_scale_prior_makes_the_map_independent_of_the_anchor(scene):
    """With the anchor's scale fixed (the default), a Sim(3) map takes its metric scale from the
    anchor's first keyframe, so which robot anchors changes the map beyond a rigid motion when the
    robots' scales differ; with ``metric_scale_sigma_log`` every robot's mean scale is pulled to 1
    alike and the anchor only fixes the rigid gauge."""
    truth, odometry, true_loops, _, keyframes = scene
    drifting = dict(odometry)
    steps = np.linalg.inv(odometry["R1"][:-1]) @ odometry["R1"][1:]
    steps[:, :3, 3] *= 0.9  # robot 1's VO 10 % short
    poses = [np.eye(4)]
    for step in steps:
        poses.append(poses[-1] @ step)
    drifting["R1"] = np.stack(poses)

    def merged(config: GraphConfig, anchor: str) -> float:
        result = optimise_pose_graph(drifting, true_loops, config, keyframes=keyframes, anchor=anchor)
        assert result.loop_inlier.all()
        return _merged_ate(result, truth)

    fixed = GraphConfig()
    assert abs(merged(fixed, "R0") - merged(fixed, "R1")) > 0.5  # metres: the anchor's scale decides
    metric = GraphConfig(metric_scale_sigma_log=0.1)
    assert merged(metric, "R0") == pytest.approx(merged(metric, "R1"), abs=0.02)
    with pytest.raises(ValueError, match="sigma"):
        GraphConfig(metric_scale_sigma_log=0.0)


def test_refined_loops_get_the_tighter_noise_model(scene):
    """The same loops marked refined (direct alignment with depth) weigh more against the odometry:
    the solution fits them more closely, and the sigmas in GraphConfig are what decides it."""
    truth, odometry, true_loops, _, keyframes = scene
    from dataclasses import replace

    refined = [replace(loop, refined=True) for loop in true_loops]

    def loop_misfit(result, loops):
        worst = 0.0
        for loop in loops:
            fitted = relative_se3(result.common_from_cam[loop.robot_a][loop.frame_a], result.common_from_cam[loop.robot_b][loop.frame_b])
            worst = max(worst, float(np.linalg.norm(fitted[:3, 3] - loop.a_from_b[:3, 3])))
        return worst

    plain = optimise_pose_graph(odometry, true_loops, keyframes=keyframes)
    tight = optimise_pose_graph(odometry, refined, keyframes=keyframes)
    assert loop_misfit(tight, refined) < 0.8 * loop_misfit(plain, true_loops)
    # With the refined sigmas set equal to the plain ones, the flag changes nothing.
    same = GraphConfig(refined_loop_sigma_translation_m=0.5, refined_loop_sigma_rotation_deg=2.0)
    again = optimise_pose_graph(odometry, refined, same, keyframes=keyframes)
    for name in truth:
        np.testing.assert_allclose(again.common_from_cam[name], plain.common_from_cam[name], atol=1e-6)
    with pytest.raises(ValueError, match="sigma"):
        GraphConfig(refined_loop_sigma_translation_m=0.0)
