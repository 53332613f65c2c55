"""Direct refinement of pose-net answers (dslam.vo.direct) and its use in the VO runs."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dslam.cli import main
from dslam.geometry import se3_from_vec6, se3_inverse
from dslam.vo.direct import DirectConfig, DirectRefiner, DirectResult, align, load_depth_net
from test_train_dataset import write_tiny_sequence
from test_vo_cnn import CONFIG, MOTION_VEC, constant_motion_net, save_pose_file


def _error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) of ``a^-1 b``."""
    change = se3_inverse(a) @ b
    angle = np.degrees(np.arccos(np.clip((np.trace(change[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(change[:3, 3])), float(angle)


@pytest.fixture(scope="module")
def rendered_pair():
    """Two consecutive frames on a street-grid route (1.07 m forward): images, z-depth, camera, a_from_b."""
    from dslam.sim import build_world, grid_routes, kitti_camera
    from dslam.sim.render import Renderer

    routes = grid_routes(1, 60, seed=5)
    world = build_world(routes, seed=1005)
    camera = kitti_camera(416, 128)
    poses = routes[0].world_from_cam
    world_from_a, world_from_b = poses[20], poses[21]
    views, depths = Renderer(world, camera, threads=1).render(np.stack([world_from_a, world_from_b]))
    depth = np.where(depths[0] > 0, depths[0], 1000.0)  # sky: far away (the depth net's answer is its max depth)
    return views[0], views[1], depth, camera, se3_inverse(world_from_a) @ world_from_b


def test_alignment_recovers_a_rendered_motion_from_a_wrong_start(rendered_pair):
    image_a, image_b, depth, camera, truth = rendered_pair
    # start off by 0.25 m forward, 0.1 m sideways and 1.5 degrees of yaw, as a poor pose-net answer
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_euler("y", 1.5, degrees=True).as_matrix()
    offset[:3, 3] = [0.1, 0.0, 0.25]
    start = truth @ offset
    result = align(image_a, image_b, depth, camera, start)
    assert result.accepted, result.reason
    assert result.error_final < 0.5 * result.error_initial
    moved, turned = _error(truth, result.a_from_b)
    assert moved < 0.05 and turned < 0.1, (moved, turned, _error(truth, start))


def test_alignment_keeps_the_start_when_the_images_say_nothing(rendered_pair):
    image_a, _, depth, camera, truth = rendered_pair
    flat = np.full_like(image_a, 120)
    result = align(flat, flat, depth, camera, truth)
    assert not result.accepted and "valid pixels" in result.reason
    assert np.array_equal(result.a_from_b, truth)
    # a pose that the alignment would have to move further than allowed is kept too
    far = truth.copy()
    far[2, 3] += 3.0  # 3 m off: more than the bound below (and than the default 2 m)
    result = align(image_a, rendered_pair[1], depth, camera, far, DirectConfig(max_change_m=0.5))
    assert not result.accepted
    assert np.array_equal(result.a_from_b, far)


def test_alignment_inputs_are_checked(rendered_pair):
    image_a, image_b, depth, camera, truth = rendered_pair
    with pytest.raises(ValueError, match="416x128"):
        align(image_a[:, :200], image_b, depth, camera, truth)
    bad = truth.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="finite 4x4"):
        align(image_a, image_b, depth, camera, bad)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        align(image_a, image_b, depth[None], camera, truth)
    with pytest.raises(ValueError, match="finest_level"):
        DirectConfig(levels=2, finest_level=2)
    with pytest.raises(ValueError, match="max_depth_m"):
        DirectConfig(min_depth_m=5.0, max_depth_m=4.0)


def tiny_depth_file(path: Path, depth_m: float = 8.0) -> Path:
    """A depth-net file whose net answers ``depth_m`` everywhere (last layers' weights zero)."""
    from dslam.models import DepthNet, DepthNetConfig

    net = DepthNet(DepthNetConfig(height=64, width=128))
    with torch.no_grad():
        out = net(torch.zeros(1, 3, 64, 128)).inv_depths[0]
    torch.save({"depth_net": net.state_dict(), "depth_config": asdict(net.config)}, path)
    assert out.shape == (1, 1, 64, 128)
    return path


def test_depth_net_loads_at_another_size_and_refiner_gives_metres(tmp_path):
    from dslam.sim import kitti_camera

    path = tiny_depth_file(tmp_path / "depth.pt")
    net = load_depth_net(path, size=(160, 96))
    assert (net.config.width, net.config.height) == (160, 96)
    refiner = DirectRefiner(net, kitti_camera(128, 64))
    image = np.random.default_rng(3).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    depth = refiner.depth(image)
    assert depth.shape == (96, 160) and np.all(depth > 0) and depth.dtype == np.float32
    # the in-memory ONNX export (the default backend) answers as torch does
    in_torch = DirectRefiner(net, kitti_camera(128, 64), backend="torch").depth(image)
    np.testing.assert_allclose(depth, in_torch, rtol=1e-4)
    with pytest.raises(ValueError, match="backend"):
        DirectRefiner(net, kitti_camera(128, 64), backend="tpu")
    with pytest.raises(ValueError, match="uint8 RGB"):
        refiner.depth(np.zeros((64, 128), dtype=np.uint8))
    with pytest.raises(ValueError, match="do not fit"):
        load_depth_net(path, size=(100, 64))


def test_the_calibration_of_a_model_card_is_applied_to_every_depth(tmp_path):
    """A depth net's metric calibration travels in its card (``depth_scale``, ``depth_calibration``);
    a model without a card, or a card without the keys, gets none."""
    import json

    from dslam.sim import kitti_camera
    from dslam.vo.depth_calibration import DepthCalibration
    from dslam.vo.direct import depth_calibration_of

    path = tiny_depth_file(tmp_path / "depth.pt")
    camera = kitti_camera(128, 64)
    image = np.random.default_rng(4).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    assert depth_calibration_of(path).identity  # no card
    plain = DirectRefiner.load(camera, path, size=(128, 64)).depth(image)
    path.with_suffix(".json").write_text(json.dumps({"depth_scale": 1.25}))
    assert depth_calibration_of(path) == DepthCalibration(1.25)
    scaled = DirectRefiner.load(camera, path, size=(128, 64))
    np.testing.assert_allclose(scaled.depth(image), 1.25 * plain, rtol=1e-6)
    # a curve: the correction at the prediction's own depth, constant beyond the knots
    curve = {"knots_m": [float(plain.min()) * 0.5, float(np.median(plain)), float(plain.max()) * 2.0],
             "log_correction": [0.1, 0.05, -0.1]}
    path.with_suffix(".json").write_text(json.dumps({"depth_calibration": curve}))
    curved = DirectRefiner.load(camera, path, size=(128, 64)).depth(image)
    log_knots = np.log(curve["knots_m"])
    expected = plain * np.exp(np.interp(np.log(plain), log_knots, curve["log_correction"]))
    np.testing.assert_allclose(curved, expected, rtol=1e-5)
    assert curved.flat[np.argmin(np.abs(plain - np.median(plain)))] == pytest.approx(
        plain.flat[np.argmin(np.abs(plain - np.median(plain)))] * np.exp(0.05), rel=1e-3)
    # an explicit calibration wins over the card
    assert DirectRefiner.load(camera, path, size=(128, 64), calibration=DepthCalibration()).calibration.identity
    for bad, words in (({"depth_scale": -2}, "positive"), ({"depth_calibration": {"knots_m": [1, 2]}}, "knots_m and"),
                       ({"depth_calibration": {"knots_m": [2, 1], "log_correction": [0, 0]}}, "increasing"),
                       ({"depth_calibration": {"knots_m": [1, 2], "log_correction": [0, -1]}}, "not monotone"),
                       ([1, 2], "JSON object")):
        path.with_suffix(".json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=words):
            depth_calibration_of(path)
    with pytest.raises(ValueError, match="DepthCalibration"):
        DirectRefiner(load_depth_net(path), camera, calibration=1.0)


def test_a_fitted_calibration_undoes_a_depth_dependent_bias():
    """Predictions 10 % too far below 10 m and 20 % too near beyond 40 m (what a self-supervised
    net does, smoothly in between): the fitted curve brings the median ratio to 1 at every distance,
    and the mapping stays monotone."""
    from dslam.vo.depth_calibration import fit_depth_calibration

    rng = np.random.default_rng(0)
    true = np.exp(rng.uniform(np.log(1.0), np.log(80.0), 400_000))
    bias = np.interp(np.log(true), np.log([10.0, 40.0]), [np.log(1.1), np.log(0.8)])
    predicted = true * np.exp(bias + rng.normal(0, 0.05, true.size))
    calibration, table = fit_depth_calibration(predicted, true)
    corrected = calibration(predicted.astype(np.float32))
    for low, high in ((1, 5), (5, 10), (10, 20), (20, 40), (40, 80)):
        inside = (true >= low) & (true < high)
        assert np.median(corrected[inside] / true[inside]) == pytest.approx(1.0, abs=0.03), (low, high)
        assert abs(np.median(predicted[inside] / true[inside]) - 1.0) > 0.03 or low == 10  # there was a bias to undo
    grid = np.linspace(0.5, 120, 5000, dtype=np.float32)
    assert np.all(np.diff(calibration(grid)) > 0)
    assert [row["knot_m"] for row in table] == list(calibration.knots_m)
    with pytest.raises(ValueError, match="no knot"):
        fit_depth_calibration(predicted[:10], true[:10])


class _RecordingRefiner:
    """Stands in for a DirectRefiner: records the pairs it sees and turns every answer by a fixed yaw."""

    def __init__(self, camera) -> None:
        self.camera = camera
        self.seen: list[tuple[np.ndarray, np.ndarray]] = []
        self.alternatives: list = []
        self.depth_ms, self.align_ms = 2.0, 3.0
        self.turn = np.eye(4)
        self.turn[:3, :3] = Rotation.from_euler("y", 0.7, degrees=True).as_matrix()

    def __call__(self, image_a, image_b, a_from_b, depth_a=None, alternative=None) -> DirectResult:
        self.seen.append((image_a.copy(), image_b.copy()))
        self.alternatives.append(alternative)
        return DirectResult(a_from_b @ self.turn, True, "refined", 0.1, 0.05, 100, 3)


@pytest.fixture(scope="module")
def sequence_dir(tmp_path_factory) -> Path:
    return write_tiny_sequence(tmp_path_factory.mktemp("direct") / "seq", frames=5)


def test_vo_runs_refine_every_pair_in_frame_order(sequence_dir):
    from dslam.vo.cnn import open_sequence_for, run_cnn_vo

    torch.set_num_threads(1)
    net = constant_motion_net()
    sequence = open_sequence_for(net, sequence_dir)
    expected = se3_from_vec6(MOTION_VEC)
    for batch in (1, 3):
        refiner = _RecordingRefiner(sequence.camera)
        result = run_cnn_vo(sequence, net, batch_size=batch, direct=refiner)
        assert len(refiner.seen) == 4 and result.direct.all()
        for index, (image_a, image_b) in enumerate(refiner.seen):
            assert np.array_equal(image_a, sequence.frame(index).left)
            assert np.array_equal(image_b, sequence.frame(index + 1).left)
        assert np.allclose(result.cam_t_from_cam_t1, expected @ refiner.turn, atol=1e-5)
        # the second start of each pair is the previous pair's refined motion (constant velocity)
        assert refiner.alternatives[0] is None
        assert all(np.allclose(alt, expected @ refiner.turn, atol=1e-5) for alt in refiner.alternatives[1:])
        assert np.allclose(result.depth_time_ms, 2.0) and np.allclose(result.time_ms, result.pair_time_ms + 5.0)
    plain = run_cnn_vo(sequence, net)
    assert plain.direct is None and np.array_equal(plain.time_ms, plain.pair_time_ms)
    with pytest.raises(ValueError, match="camera"):
        from dslam.sim import kitti_camera

        run_cnn_vo(sequence, net, direct=_RecordingRefiner(kitti_camera(64, 32)))


def test_runner_vo_refines_every_pair(sequence_dir):
    from dslam.data.kitti import KittiSequence
    from dslam.vo.cnn import run_runner_vo

    class Runner:
        input_size, source = (CONFIG.width, CONFIG.height), "constant"

        def __call__(self, image_a, image_b):
            return MOTION_VEC

    sequence = KittiSequence.open(sequence_dir, size=Runner.input_size, load_right=False)
    refiner = _RecordingRefiner(sequence.camera)
    result = run_runner_vo(sequence, Runner(), direct=refiner)
    assert len(refiner.seen) == 4 and result.direct.all()
    assert np.allclose(result.cam_t_from_cam_t1, se3_from_vec6(MOTION_VEC) @ refiner.turn)


def test_cli_keyframe_options(sequence_dir, tmp_path, capsys):
    model = save_pose_file(constant_motion_net(), tmp_path / "posenet.pt")
    depth = tiny_depth_file(tmp_path / "depth.pt")
    args = ["vo", "run", "--sequence", str(sequence_dir), "--out", str(tmp_path / "e.txt"), "--model", str(model),
            "--json", "--no-refine"]
    assert main(args + ["--depth-model", str(depth)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["vo"] == "keyframe" and report["keyframes"] >= 1 and report["bridged"] == []
    assert report["depth_ms_per_keyframe_median"] > 0 and report["frames"] == 5
    assert 0 < report["time_ms_amortised_median"] <= report["time_ms_amortised_p95"]
    assert report["time_ms_amortised_mean"] > 0
    assert main(args[:-1] + ["--depth-model", str(depth)]) == 0  # de-rotation at the keyframe VO's threshold
    assert json.loads(capsys.readouterr().out)["refine_above_deg"] == 1.5
    assert main(args + ["--vo", "posenet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["vo"] == "posenet" and report["keyframes"] is None
    assert main(args + ["--vo", "posenet", "--depth-model", str(depth)]) == 2
    assert "--vo keyframe only" in capsys.readouterr().err
    assert main(["vo", "run", "--sequence", str(sequence_dir), "--out", str(tmp_path / "c.txt"), "--method",
                 "classical", "--vo", "posenet"]) == 2
    assert "--method cnn only" in capsys.readouterr().err
    assert main(args + ["--depth-model", str(tmp_path / "missing.pt")]) != 0
    assert "missing.pt" in capsys.readouterr().err


def test_cli_keyframe_vo_bridges_a_corrupt_frame(sequence_dir, tmp_path, capsys):
    import shutil

    copy = tmp_path / "seq"
    shutil.copytree(sequence_dir, copy)
    broken = sorted((copy / "image_2").glob("*.png"))[3]
    broken.write_bytes(broken.read_bytes()[:100])  # truncated
    model = save_pose_file(constant_motion_net(), tmp_path / "posenet.pt")
    out = tmp_path / "e.txt"
    assert main(["vo", "run", "--sequence", str(copy), "--out", str(out), "--model", str(model),
                 "--depth-model", str(tiny_depth_file(tmp_path / "depth.pt")), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [entry["frame"] for entry in report["bridged"]] == [3]
    assert broken.name in report["bridged"][0]["reason"]
    assert len(out.read_text().splitlines()) == report["frames"] == 5


def test_cli_relative_pose_direct(tmp_path, capsys):
    sequence = write_tiny_sequence(tmp_path / "seq", frames=12)
    model = save_pose_file(constant_motion_net(), tmp_path / "posenet.pt")
    depth = tiny_depth_file(tmp_path / "depth.pt")
    args = ["eval", "relative-pose", "--sequence", str(sequence), "--model", str(model), "--distances", "1", "2",
            "--per-distance", "3", "--tolerance", "2", "--json"]
    assert main(args + ["--direct", "--depth-model", str(depth)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["direct"] is True and 0 <= report["direct_kept_pairs"] <= report["pairs"]
    assert main(args + ["--depth-model", str(depth)]) == 2
    assert "--direct only" in capsys.readouterr().err


def test_cli_fits_the_curve_into_the_card_and_the_refiner_applies_it(tmp_path, capsys):
    """`dslam train depth-calibration`: a net that answers one depth everywhere, on a scene whose true
    depth is 1.25 times that at every pixel, gets a correction of x1.25 (at every knot: the others take
    the nearest fitted value); the card keeps what it had and what the curve was fitted on, --dry-run
    writes nothing, a folder without depth/ is refused by name."""
    import json

    from dslam.cli import main as dslam
    from dslam.data.images import write_depth_png, write_image
    from dslam.data.kitti import write_calib, write_times
    from dslam.sim import kitti_camera
    from dslam.vo.direct import depth_calibration_of

    net = tiny_depth_file(tmp_path / "depth.pt")
    camera = kitti_camera(128, 64)
    probe = DirectRefiner.load(camera, net).depth(np.zeros((64, 128, 3), np.uint8))  # at the VO's size, as the CLI
    predicted = float(np.median(probe))
    K = camera.K
    seq = tmp_path / "seq"
    write_calib(seq / "calib.txt", {"P0": K @ np.hstack([np.eye(3), np.zeros((3, 1))]),
                                    "P1": K @ np.hstack([np.eye(3), [[-0.5], [0.0], [0.0]]]),
                                    "P2": K @ np.hstack([np.eye(3), np.zeros((3, 1))]),
                                    "P3": K @ np.hstack([np.eye(3), [[-0.5], [0.0], [0.0]]])})
    write_times(seq / "times.txt", 0.1 * np.arange(4))
    rng = np.random.default_rng(1)
    for i in range(4):
        for side in ("image_2", "image_3"):
            write_image(seq / side / f"{i:06d}.png", rng.integers(0, 256, (64, 128, 3), dtype=np.uint8))
        write_depth_png(seq / "depth" / f"{i:06d}.png", np.full((64, 128), 1.25 * predicted, np.float32))
    card = net.with_suffix(".json")
    card.write_text(json.dumps({"note": "kept"}))

    assert dslam(["train", "depth-calibration", "--data", str(seq), "--model", str(net), "--step", "1", "--dry-run"]) == 0
    assert "depth_calibration" not in json.loads(card.read_text())
    assert dslam(["train", "depth-calibration", "--data", str(seq), "--model", str(net), "--step", "1"]) == 0
    written = json.loads(card.read_text())
    assert written["note"] == "kept" and written["depth_calibration"]["fitted_on"] == [str(seq)]
    assert written["depth_calibration"]["pixels"] == 4 * 416 * 128  # the net runs at the VO's size, 416x128
    calibrated = DirectRefiner.load(camera, net)
    assert calibrated.calibration == depth_calibration_of(net) and not calibrated.calibration.identity
    assert np.exp(calibrated.calibration.log_correction) == pytest.approx(1.25, rel=0.02)
    out = calibrated.depth(np.zeros((64, 128, 3), np.uint8))
    assert np.median(out) == pytest.approx(1.25 * predicted, rel=0.02)
    capsys.readouterr()
    (tmp_path / "bare").mkdir()
    for name in ("calib.txt", "times.txt"):
        (tmp_path / "bare" / name).write_bytes((seq / name).read_bytes())
    (tmp_path / "bare" / "image_2").symlink_to(seq / "image_2")
    (tmp_path / "bare" / "image_3").symlink_to(seq / "image_3")
    assert dslam(["train", "depth-calibration", "--data", str(tmp_path / "bare"), "--model", str(net)]) != 0
    assert "bare" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# The compiled Gauss-Newton (session vocost) against plain numpy versions of the same mathematics


def _numpy_normal_equations(points, values, b_from_a, intrinsics, grey_b, huber):
    """The normal equations of the Huber-weighted grey residuals, written with numpy arrays: the
    reference the compiled loop (``_normal_equations``) must reproduce."""
    from dslam.vo.direct import _gradients

    gx, gy = _gradients(grey_b)
    fx, fy, cx, cy = intrinsics
    moved = points @ b_from_a[:3, :3].T + b_from_a[:3, 3]
    x, y, z = moved.T
    u, v = fx * x / z + cx, fy * y / z + cy
    height, width = grey_b.shape
    inside = (z > 1e-3) & (u >= 1) & (u <= width - 2) & (v >= 1) & (v <= height - 2)
    x, y, z, u, v, values = x[inside], y[inside], z[inside], u[inside], v[inside], values[inside]
    u0, v0 = u.astype(int), v.astype(int)
    au, av = u - u0, v - v0

    def bilinear(image):
        image = image.astype(np.float64)
        return ((1 - au) * (1 - av) * image[v0, u0] + au * (1 - av) * image[v0, u0 + 1]
                + (1 - au) * av * image[v0 + 1, u0] + au * av * image[v0 + 1, u0 + 1])

    r = bilinear(grey_b) - values
    du, dv = bilinear(gx), bilinear(gy)
    a = np.abs(r)
    weight = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-30))
    cost = np.where(a <= huber, 0.5 * a * a, huber * (a - 0.5 * huber)).sum()
    g0, g1 = du * fx / z, dv * fy / z
    g2 = -(du * fx * x + dv * fy * y) / z**2
    jac = np.stack([g0, g1, g2, y * g2 - z * g1, z * g0 - x * g2, x * g1 - y * g0], axis=1)
    return (jac * weight[:, None]).T @ jac, (jac * (weight * r)[:, None]).sum(axis=0), cost, int(inside.sum())


@pytest.fixture(scope="module")
def level_problem(rendered_pair):
    """The finest level of a rendered pair as the alignment sees it: points, values, planes, intrinsics, start."""
    from dslam.vo.direct import pyramid, reference

    image_a, image_b, depth, camera, truth = rendered_pair
    config = DirectConfig()
    ref = reference(image_a, depth, camera, config)
    _, points, values, intrinsics = ref.levels[-1]
    prepared = pyramid(image_b, config)
    start = truth.copy()
    start[:3, 3] += [0.05, -0.02, 0.15]
    return points, values, prepared, intrinsics, se3_inverse(start), config


def test_the_compiled_normal_equations_are_the_numpy_ones(level_problem):
    from dslam.vo.direct import _normal_equations

    points, values, prepared, intrinsics, b_from_a, config = level_problem
    hessian, gradient, cost, count = _normal_equations(points, values, b_from_a, *map(float, intrinsics),
                                                       prepared.planes[0], config.huber)
    ref_h, ref_g, ref_cost, ref_count = _numpy_normal_equations(points, values, b_from_a, intrinsics,
                                                                prepared.greys[0], config.huber)
    assert count == ref_count > 1000
    np.testing.assert_allclose(hessian, ref_h, rtol=1e-9, atol=1e-12 * np.abs(ref_h).max())
    np.testing.assert_allclose(gradient, ref_g, rtol=1e-9, atol=1e-12 * np.abs(ref_g).max())
    assert cost == pytest.approx(ref_cost, rel=1e-9)
    np.testing.assert_array_equal(hessian, hessian.T)


def test_the_compiled_solve_and_exponential_are_numpys_and_opencvs():
    import cv2

    from dslam.vo.direct import _exp_se3, _solve

    rng = np.random.default_rng(0)
    for _ in range(20):
        jac = rng.normal(size=(50, 6))
        matrix, rhs = jac.T @ jac + 1e-9 * np.eye(6), rng.normal(size=6)
        x, ok = _solve(matrix, rhs)
        assert ok
        np.testing.assert_allclose(x, np.linalg.solve(matrix, rhs), rtol=1e-9, atol=1e-12)
        delta = rng.normal(size=6) * [0.5, 0.5, 0.5, 0.05, 0.05, 0.05]
        rotation, _ = cv2.Rodrigues(delta[3:].reshape(3, 1))
        np.testing.assert_allclose(_exp_se3(delta)[:3, :3], rotation, atol=1e-14)
        np.testing.assert_array_equal(_exp_se3(delta)[:3, 3], delta[:3])
    assert not _solve(np.zeros((6, 6)), np.ones(6))[1]
    assert not _solve(np.full((6, 6), np.nan), np.ones(6))[1]
    np.testing.assert_array_equal(_exp_se3(np.zeros(6)), np.eye(4))


def test_the_compiled_gauss_newton_is_the_python_loop_it_replaced(level_problem):
    """``_gauss_newton`` against the loop it replaced (numpy's solve, OpenCV's Rodrigues)."""
    import cv2

    from dslam.vo.direct import _gauss_newton, _normal_equations

    points, values, prepared, intrinsics, b_from_a, config = level_problem
    fx, fy, cx, cy = map(float, intrinsics)
    planes = prepared.planes[0]

    def equations(pose):
        return _normal_equations(points, values, pose, fx, fy, cx, cy, planes, config.huber)

    pose, steps = b_from_a.copy(), 0
    hessian, rhs, cost, inside = equations(pose)
    cost /= max(inside, 1)
    for _ in range(config.iterations):
        delta = -np.linalg.solve(hessian + 1e-9 * np.eye(6), rhs)
        step = np.eye(4)
        step[:3, :3] = cv2.Rodrigues(delta[3:].reshape(3, 1))[0]
        step[:3, 3] = delta[:3]
        candidate = step @ pose
        new_hessian, new_rhs, new_cost, new_inside = equations(candidate)
        new_cost /= max(new_inside, 1)
        steps += 1
        if not new_cost < cost:
            break
        pose, cost, hessian, rhs, inside = candidate, new_cost, new_hessian, new_rhs, new_inside
        if np.linalg.norm(delta) < config.tolerance:
            break
    compiled, compiled_steps = _gauss_newton(points, values, b_from_a, fx, fy, cx, cy, planes, config.huber,
                                             config.iterations, config.tolerance)
    assert compiled_steps == steps >= 2
    np.testing.assert_allclose(compiled, pose, atol=1e-10)
    assert not np.allclose(compiled, b_from_a, atol=1e-3)  # it moved


def test_a_prepared_image_aligns_exactly_as_the_image(rendered_pair):
    from dslam.vo.direct import align_to, pyramid, reference

    image_a, image_b, depth, camera, truth = rendered_pair
    config = DirectConfig()
    start = truth.copy()
    start[2, 3] += 0.2
    ref, ref_prepared = reference(image_a, depth, camera), reference(pyramid(image_a, config), depth, camera)
    for (_, p1, v1, k1), (_, p2, v2, k2) in zip(ref.levels, ref_prepared.levels):
        np.testing.assert_array_equal(p1, p2)
        np.testing.assert_array_equal(v1, v2)
    one, two = align_to(ref, image_b, start), align_to(ref, pyramid(image_b, config), start)
    assert one.accepted
    np.testing.assert_array_equal(one.a_from_b, two.a_from_b)
    with pytest.raises(ValueError, match="levels"):
        align_to(ref, pyramid(image_b, DirectConfig(levels=2)), start)


def test_two_starts_that_meet_on_the_coarsest_level_are_refined_once(rendered_pair, monkeypatch):
    import dslam.vo.direct as direct

    image_a, image_b, depth, camera, truth = rendered_pair
    ref = direct.reference(image_a, depth, camera)
    start, alternative = truth.copy(), truth.copy()
    start[2, 3] += 0.15
    alternative[2, 3] -= 0.05  # 0.2 m apart: two starts; both end in the true minimum
    runs = []
    original = direct._align_from
    monkeypatch.setattr(direct, "_align_from", lambda *args: runs.append(1) or original(*args))
    merged = direct.align_to(ref, image_b, start, alternative=alternative)
    assert len(runs) == 1 and merged.accepted and merged.start == "pose net"
    both = direct.align_to(ref, image_b, start, DirectConfig(same_start_m=0.0), alternative=alternative)
    assert len(runs) == 3 and both.accepted
    moved, turned = _error(merged.a_from_b, both.a_from_b)
    assert moved < 0.003 and turned < 0.01, (moved, turned)
    # a pose-net start that fails its own checks still lets the alternative be refined: here the bound
    # on the move from the start (0.1 m) rejects the pose net's refinement, not the alternative's
    near = truth.copy()
    near[2, 3] += 0.01
    far = truth.copy()
    far[2, 3] += 0.15
    result = direct.align_to(ref, image_b, far, DirectConfig(max_change_m=0.1, same_start_m=1.0, same_start_deg=10.0),
                             alternative=near)
    assert result.accepted and result.start == "alternative", result.reason
    with pytest.raises(ValueError, match="same_start_m"):
        DirectConfig(same_start_m=-1.0)
