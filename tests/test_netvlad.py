"""NetVLAD: encoders, the VLAD layer, PCA whitening, the two-stage recognizer (tiny sizes, fast)."""
from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from dslam.models.encoders import LIGHT_VGG, VGG16_CONV5, ConvEncoder, EncoderConfig, conv_macs, encoder_preset
from dslam.models.netvlad import (
    NEAREST_TO_SECOND_WEIGHT,
    NetVLAD,
    PCABasis,
    PCAWhitening,
    PlaceConfig,
    PlaceRecognizer,
    local_descriptors,
)

torch.set_num_threads(1)

TINY_ENCODER = EncoderConfig(name="tiny", stages=((8,), (16,)), first_stride=2)
TINY = PlaceConfig(encoder=TINY_ENCODER, height=32, width=64, num_clusters=4, dim=6)


def _images(count: int, seed: int, config: PlaceConfig = TINY) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(count, 3, config.height, config.width, generator=generator)


@functools.lru_cache(maxsize=None)
def _encoder(config: EncoderConfig) -> ConvEncoder:
    """One encoder per preset for the whole module (VGG-16's initialisation alone takes ~1 s)."""
    return ConvEncoder(config).eval()


def _hooked_macs(encoder: ConvEncoder, images: torch.Tensor) -> int:
    """MACs from the shapes a forward pass really produces (independent of ``conv_macs``)."""
    total = 0

    def count(module: nn.Conv2d, _inputs, output: torch.Tensor) -> None:
        nonlocal total
        kernel = module.kernel_size[0] * module.kernel_size[1]
        total += kernel * module.in_channels * output[0].numel()

    handles = [m.register_forward_hook(count) for m in encoder.modules() if isinstance(m, nn.Conv2d)]
    with torch.no_grad():
        encoder(images)
    for handle in handles:
        handle.remove()
    return total


# --- encoders ---------------------------------------------------------------------------------


@pytest.mark.parametrize("config", [VGG16_CONV5, LIGHT_VGG, TINY_ENCODER], ids=lambda c: c.name)
@pytest.mark.parametrize("height, width", [(32, 64), (37, 83)])  # odd sizes: strides and pools floor
def test_encoder_shape_and_macs_match_a_real_forward_pass(config, height, width):
    encoder = _encoder(config)
    images = torch.zeros(1, 3, height, width)
    with torch.no_grad():
        assert tuple(encoder(images).shape[1:]) == config.feature_shape(height, width)
    assert conv_macs(config, height, width) == _hooked_macs(encoder, images)


def test_encoder_presets_have_the_documented_shape():
    assert VGG16_CONV5.num_convs == 13 and VGG16_CONV5.out_channels == 512 and VGG16_CONV5.output_stride == 16
    assert VGG16_CONV5.feature_shape(160, 608) == (512, 10, 38)
    assert LIGHT_VGG.feature_shape(160, 608) == (256, 10, 38)
    assert 8 <= LIGHT_VGG.num_convs <= 10
    assert round(conv_macs(VGG16_CONV5, 160, 608) / 1e9, 2) == 29.75
    assert round(conv_macs(LIGHT_VGG, 160, 608) / 1e9, 2) == 1.48
    assert encoder_preset("light_vgg") is LIGHT_VGG
    with pytest.raises(ValueError, match="unknown encoder"):
        encoder_preset("resnet")


def test_vgg16_layout_is_torchvisions_features_up_to_conv5_3():
    features = _encoder(VGG16_CONV5).features
    convs = [i for i, m in enumerate(features) if isinstance(m, nn.Conv2d)]
    pools = [i for i, m in enumerate(features) if isinstance(m, nn.MaxPool2d)]
    # torchvision vgg16().features: conv indices 0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28
    assert convs == [0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28]
    assert pools == [4, 9, 16, 23]
    assert len(features) == 29  # ends at conv5_3: its ReLU is removed


def test_encoder_keeps_negative_conv5_responses_and_checks_its_input():
    encoder = ConvEncoder(TINY_ENCODER)
    with torch.no_grad():
        out = encoder(_images(2, seed=0))
    assert out.shape == (2, 16, 8, 16)
    assert (out < 0).any()  # no ReLU after the last convolution
    with pytest.raises(ValueError, match="images"):
        encoder(torch.rand(1, 1, 32, 64))


# --- the VLAD layer ---------------------------------------------------------------------------


def test_netvlad_output_is_intra_normalised_and_unit_norm():
    torch.manual_seed(0)
    layer = NetVLAD(num_clusters=5, dim=16)
    features = torch.randn(3, 16, 4, 6)
    out = layer(features)
    assert out.shape == (3, 5 * 16)
    assert torch.allclose(out.norm(dim=1), torch.ones(3), atol=1e-6)
    blocks = out.view(3, 5, 16).norm(dim=2)
    assert torch.allclose(blocks, torch.full((3, 5), 1 / math.sqrt(5)), atol=1e-5)  # equal rows before the last L2


def test_soft_assignment_from_centroids_becomes_hard_as_alpha_grows():
    torch.manual_seed(1)
    centroids = F.normalize(torch.randn(6, 8), dim=1)
    features = torch.randn(2, 8, 5, 7)
    x = local_descriptors(features)  # (70, 8), unit rows
    squared = torch.cdist(x, centroids) ** 2
    nearest = squared.argmin(dim=1)
    two = squared.topk(2, dim=1, largest=False).values
    clear = (two[:, 1] - two[:, 0]) > 1e-2  # well-separated points: alpha * gap >= 20

    layer = NetVLAD(num_clusters=6, dim=8)
    layer.set_centroids(centroids, alpha=2000.0)
    weights = layer.soft_assignment(features).permute(0, 2, 1).reshape(-1, 6)  # (70, K)
    assert torch.equal(weights.argmax(dim=1), nearest)
    assert torch.all(weights[clear].max(dim=1).values > 0.999)

    # The whole descriptor then is the hard-assignment VLAD, computed here in numpy.
    vlad = np.zeros((2, 6, 8))
    xs, labels = x.numpy().reshape(2, 35, 8), nearest.numpy().reshape(2, 35)
    for b in range(2):
        for i in range(35):
            vlad[b, labels[b, i]] += xs[b, i] - centroids[labels[b, i]].numpy()
    norms = np.linalg.norm(vlad, axis=2, keepdims=True)
    vlad = np.divide(vlad, norms, out=np.zeros_like(vlad), where=norms > 0).reshape(2, -1)
    vlad /= np.linalg.norm(vlad, axis=1, keepdims=True)
    assert bool(clear.all())  # this seed has no near-tie, so soft and hard agree everywhere
    assert np.allclose(layer(features).detach().numpy(), vlad, atol=1e-4)

    layer.set_centroids(centroids, alpha=1e-6)  # alpha -> 0: uniform assignment
    assert torch.allclose(layer.soft_assignment(features), torch.full((2, 6, 35), 1 / 6), atol=1e-5)


def test_init_from_features_finds_the_clusters_and_sets_alpha():
    rng = np.random.default_rng(2)
    centres = np.linalg.qr(rng.standard_normal((16, 16)))[0][:4]  # 4 orthonormal directions
    members = centres[rng.integers(0, 4, 800)] + 0.02 * rng.standard_normal((800, 16))
    features = torch.from_numpy(members.T.reshape(1, 16, 20, 40).astype(np.float32))
    layer = NetVLAD.init_from_features(features, num_clusters=4, seed=0)
    found = layer.centroids.detach().numpy()
    distance = np.linalg.norm(found[:, None] - centres[None], axis=2)
    assert np.all(distance.min(axis=1) < 0.02) and len(set(distance.argmin(axis=1))) == 4

    x = local_descriptors(features).numpy()
    squared = np.sort(((x[:, None] - found[None]) ** 2).sum(axis=2), axis=1)
    gap = np.median(squared[:, 1] - squared[:, 0])
    assert float(layer.alpha) * gap == pytest.approx(math.log(NEAREST_TO_SECOND_WEIGHT), rel=1e-3)
    # The assignment conv is 2 alpha c_k and -alpha |c_k|^2.
    assert torch.allclose(layer.assignment.weight[:, :, 0, 0], 2 * layer.alpha * layer.centroids)
    assert torch.allclose(layer.assignment.bias, -layer.alpha * layer.centroids.pow(2).sum(1))
    again = NetVLAD.init_from_features(features, num_clusters=4, seed=0)
    assert torch.equal(again.centroids, layer.centroids)  # seeded
    with pytest.raises(ValueError, match="800 local descriptors for 1000 clusters"):
        NetVLAD.init_from_features(features, num_clusters=1000)


def test_vlad_is_invariant_to_the_order_of_local_features():
    torch.manual_seed(3)
    layer = NetVLAD(num_clusters=4, dim=8)
    features = torch.randn(1, 8, 3, 5)
    shuffled = features.flatten(2)[:, :, torch.randperm(15)].reshape(1, 8, 5, 3)  # other order, other shape
    assert torch.allclose(layer(features), layer(shuffled), atol=1e-6)
    other = torch.randn(1, 8, 3, 5)
    assert float((layer(features) @ layer(other).T).detach()) < 0.999


# --- PCA whitening ----------------------------------------------------------------------------


def test_pca_whitening_gives_identity_covariance_on_the_training_data():
    rng = np.random.default_rng(4)
    mixing = rng.standard_normal((40, 40)) * np.logspace(0, -2, 40)  # strongly unequal variances
    data = torch.from_numpy(rng.standard_normal((500, 40)) @ mixing.T + 3.0)
    pca = PCAWhitening.fit(data, dim=10)
    projected = pca.whiten(data.float()).detach().double()
    assert torch.allclose(projected.mean(dim=0), torch.zeros(10, dtype=torch.float64), atol=1e-4)
    assert torch.allclose(torch.cov(projected.T), torch.eye(10, dtype=torch.float64), atol=1e-3)
    assert torch.all(pca.variances[:-1] >= pca.variances[1:])  # largest variance first
    codes = pca(data.float())
    assert codes.shape == (500, 10) and torch.allclose(codes.norm(dim=1), torch.ones(500), atol=1e-5)
    with pytest.raises(ValueError, match="at most 9 principal directions, 12 asked for"):
        PCAWhitening.fit(data[:10], dim=12)


def _unequal_data(count: int, features: int, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    mixing = rng.standard_normal((features, features)) * np.logspace(0, -2, features)
    return torch.from_numpy(rng.standard_normal((count, features)) @ mixing.T + 1.5)


@pytest.mark.parametrize("count, features", [(30, 80), (300, 20)], ids=["dual (N < F)", "primal (N > F)"])
def test_pca_basis_matches_the_svd_of_the_centred_data(count, features):
    data = _unequal_data(count, features, seed=2)
    basis = PCABasis.fit(data, dim=8)
    centred = data - data.mean(dim=0)
    _, singular, directions_t = torch.linalg.svd(centred, full_matrices=False)
    assert basis.count == count and basis.rank == 8
    assert torch.allclose(basis.variances, singular[:8] ** 2 / (count - 1), rtol=1e-9)
    # the same directions up to sign, orthonormal
    assert torch.allclose((basis.directions * directions_t[:8]).sum(dim=1).abs(), torch.ones(8, dtype=torch.float64))
    assert torch.allclose(basis.directions @ basis.directions.T, torch.eye(8, dtype=torch.float64), atol=1e-9)
    with pytest.raises(ValueError, match="NaN or inf"):
        PCABasis.fit(torch.full((5, 4), float("nan")), dim=2)


@pytest.mark.parametrize("power, eps_relative", [(0.0, 0.0), (0.5, 0.0), (1.0, 0.1), (0.5, 0.01)])
def test_whitening_variants_scale_each_direction_as_documented(power, eps_relative):
    data = _unequal_data(500, 40, seed=4)
    basis = PCABasis.fit(data, dim=10)
    pca = PCAWhitening.from_basis(basis, dim=10, eps=0.0, power=power, eps_relative=eps_relative)
    projected = pca.whiten(data.float()).detach().double()
    # Along u_j the projection has variance lambda_j * (lambda_j + eps_relative * lambda_1) ** -power.
    lam = basis.variances
    expected = lam * (lam + eps_relative * lam[0]) ** -power
    assert torch.allclose(torch.cov(projected.T), torch.diag(expected), rtol=1e-3, atol=1e-6 * float(expected.max()))
    assert (pca.power, pca.eps_relative) == (power, eps_relative)
    assert torch.allclose(pca.variances.double(), lam, rtol=1e-6)  # the unregularised variances are kept


def test_default_whitening_is_the_original_full_whitening():
    data = _unequal_data(200, 30, seed=5)
    pca = PCAWhitening.fit(data, dim=6)
    basis = PCABasis.fit(data, dim=6)
    original = basis.directions / torch.sqrt(basis.variances + 1e-9)[:, None]  # W = diag(1 / sqrt(lambda + eps)) U^T
    assert (pca.eps, pca.power, pca.eps_relative) == (1e-9, 1.0, 0.0)
    assert torch.allclose(pca.projection.weight.double(), original.float().double())
    for bad in (dict(power=-0.5), dict(eps_relative=float("nan")), dict(eps=-1.0)):
        with pytest.raises(ValueError, match="must be finite and >= 0"):
            PCAWhitening.fit(data, dim=6, **bad)
    with pytest.raises(ValueError, match="holds 6 directions, 7 asked for"):
        PCAWhitening.from_basis(basis, dim=7)


# --- the recognizer ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recognizer() -> PlaceRecognizer:
    return PlaceRecognizer.from_training_images(_images(12, seed=5), TINY, seed=0)


def test_two_stage_split_equals_describe_and_is_batch_independent(recognizer):
    images = _images(3, seed=6)
    with torch.no_grad():
        local = recognizer.cnn(images)
        assert local.shape == (3, *TINY.feature_shape)
        codes = recognizer.describe(images)
        assert codes.shape == (3, 6)
        assert torch.allclose(recognizer.host(local), codes)
        one_by_one = torch.cat([recognizer.describe(images[i : i + 1]) for i in range(3)])
    assert torch.allclose(codes, one_by_one, atol=1e-5)
    assert torch.allclose(codes.norm(dim=1), torch.ones(3), atol=1e-5)
    similarity = codes @ codes.T
    assert torch.all(similarity[~torch.eye(3, dtype=torch.bool)] < 0.999)  # different images, different codes
    uint8 = (images.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
    from_uint8 = recognizer.describe_images(uint8)
    assert from_uint8.dtype == np.float32 and np.allclose(from_uint8, codes.numpy(), atol=0.05)


def test_vlad_of_a_translated_image_stays_close(recognizer):
    images = _images(2, seed=11)
    shifted = torch.roll(images[:1], shifts=16, dims=3)  # 16 px = 4 feature columns, wrapped round
    with torch.no_grad():
        vlad = recognizer.vlad_vectors(recognizer.cnn(torch.cat([images, shifted])))
    same_place, other_place = float(vlad[0] @ vlad[2]), float(vlad[0] @ vlad[1])
    # Pooling forgets where features were; only the wrapped seam and the borders differ.
    assert same_place > other_place + 0.5


def test_recognizer_checks_the_image_size(recognizer):
    with pytest.raises(ValueError, match=r"\(B, 3, 32, 64\)"):
        recognizer.describe(torch.rand(1, 3, 48, 64))


def test_raw_vlad_without_pca():
    config = PlaceConfig(encoder=TINY_ENCODER, height=32, width=64, num_clusters=4, dim=None)
    model = PlaceRecognizer.from_training_images(_images(2, seed=7), config, seed=0)
    with torch.no_grad():
        assert model.describe(_images(1, seed=8)).shape == (1, 4 * 16)


def test_save_and_load_give_identical_codes(recognizer, tmp_path):
    path = recognizer.save(tmp_path / "netvlad.pt", card={"command": "test"})
    card = json.loads(path.with_suffix(".json").read_text())
    assert card["command"] == "test" and card["code_dim"] == 6 and card["local_feature_shape"] == [16, 8, 16]
    loaded = PlaceRecognizer.load(path)
    assert loaded.config == recognizer.config
    images = _images(2, seed=9)
    with torch.no_grad():
        assert torch.equal(loaded.describe(images), recognizer.describe(images))

    (tmp_path / "junk.pt").write_text("not a model")
    with pytest.raises(ValueError, match="junk.pt: not a saved place recognizer"):
        PlaceRecognizer.load(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        PlaceRecognizer.load(tmp_path / "missing.pt")


def _places_with_nuisance(seed: int, places: int = 60, views: int = 4):
    """Views of ``places``: a place is a point along 5 weak directions; each view adds a strong
    nuisance (lighting, viewpoint) along 5 other directions. Returns data (N, 20), place ids."""
    rng = np.random.default_rng(seed)
    centres = np.zeros((places, 20))
    centres[:, :5] = rng.standard_normal((places, 5))  # what tells places apart: variance 1
    data = np.repeat(centres, views, axis=0)
    data[:, 5:10] += 4.0 * rng.standard_normal((len(data), 5))  # same-place nuisance: variance 16
    data[:, :5] += 0.05 * rng.standard_normal((len(data), 5))  # a place looks almost the same from each view
    data[:, 10:] += 0.05 * rng.standard_normal((len(data), 10))
    return torch.from_numpy(data), np.repeat(np.arange(places), views)


def test_learned_whitening_keeps_what_tells_places_apart():
    data, place = _places_with_nuisance(seed=3)
    pairs = np.array([(i, j) for i in range(len(data)) for j in range(i + 1, len(data)) if place[i] == place[j]])
    basis = PCABasis.fit(data, dim=19)
    learned = PCAWhitening.learned(basis, data, pairs, dim=5, rank=19, shrink=0.0, eps=1e-9)
    plain = PCAWhitening.from_basis(basis, dim=5)
    assert (learned.learned_rank, learned.learned_shrink) == (19, 0.0)
    # PCA keeps the strong nuisance; learned whitening the place directions (its rows lie near e_0..e_4)
    weight = learned.projection.weight.double()
    place_share = weight[:, :5].norm() / weight.norm()
    assert place_share > 0.95
    assert plain.projection.weight.double()[:, 5:10].norm() / plain.projection.weight.double().norm() > 0.9
    # on fresh views of the same places, every view's nearest neighbour is a view of its own place
    test, test_place = _places_with_nuisance(seed=3)
    rng = np.random.default_rng(8)
    test = test.clone()
    test[:, 5:10] = 4.0 * torch.from_numpy(rng.standard_normal((len(test), 5)))
    test[:, :5] += 0.05 * torch.from_numpy(rng.standard_normal((len(test), 5)))
    def nearest_same(layer):
        with torch.no_grad():
            codes = layer(test.float())
        similarity = codes @ codes.T
        similarity.fill_diagonal_(-2.0)
        return float(np.mean(test_place[similarity.argmax(dim=1).numpy()] == test_place))
    assert nearest_same(learned) > 0.95 > 0.5 > nearest_same(plain)
    codes = learned(data.float())
    assert torch.allclose(codes.norm(dim=1), torch.ones(len(data)), atol=1e-5)


def test_learned_whitening_checks_its_input():
    data, place = _places_with_nuisance(seed=4, places=10, views=2)
    basis = PCABasis.fit(data, dim=12)
    pairs = np.array([(2 * k, 2 * k + 1) for k in range(10)])
    with pytest.raises(ValueError, match="singular"):  # 10 pair differences cannot span 12 dimensions
        PCAWhitening.learned(basis, data, pairs, dim=4, rank=12, shrink=0.0)
    assert PCAWhitening.learned(basis, data, pairs, dim=4, rank=12, shrink=0.1).dim == 4
    with pytest.raises(ValueError, match="matching pairs"):
        PCAWhitening.learned(basis, data, np.zeros((0, 2)), dim=4, rank=8)
    with pytest.raises(ValueError, match="pair indices"):
        PCAWhitening.learned(basis, data, np.array([[0, 20]]), dim=4, rank=8)
    with pytest.raises(ValueError, match="rank >= dim"):
        PCAWhitening.learned(basis, data, pairs, dim=4, rank=3)
    with pytest.raises(ValueError, match="holds 12 directions"):
        PCAWhitening.learned(basis, data, pairs, dim=4, rank=13)
    with pytest.raises(ValueError, match="learned_shrink"):
        PCAWhitening.learned(basis, data, pairs, dim=4, rank=8, shrink=-1.0)


def _round_trip(model: PlaceRecognizer, path) -> PlaceRecognizer:
    """Save and load ``model``: same config, same codes; its PCA layer is refused in the plain TINY config."""
    loaded = PlaceRecognizer.load(model.save(path))
    assert loaded.config == model.config
    images = _images(2, seed=9)
    with torch.no_grad():
        assert torch.equal(loaded.describe(images), model.describe(images))
    with pytest.raises(ValueError, match="differs from the config's"):
        PlaceRecognizer(TINY, model.encoder, model.vlad, model.pca)
    return loaded


def test_learned_whitening_round_trips_through_save_and_load(tmp_path):
    model = PlaceRecognizer.from_training_images(_images(12, seed=5), TINY, seed=0)
    with torch.no_grad():
        vectors = model.vlad(model.encoder(_images(12, seed=5)))
    basis = PCABasis.fit(vectors, dim=11)
    layer = PCAWhitening.learned(basis, vectors, np.array([[0, 1], [2, 3], [4, 5]]), dim=6, rank=8, shrink=0.5)
    config = PlaceConfig(encoder=TINY_ENCODER, height=32, width=64, num_clusters=4, dim=6, pca_learned_rank=8,
                         pca_learned_shrink=0.5)
    loaded = _round_trip(PlaceRecognizer(config, model.encoder, model.vlad, layer), tmp_path / "learned.pt")
    assert (loaded.pca.learned_rank, loaded.pca.learned_shrink) == (8, 0.5)
    with pytest.raises(ValueError, match="rank >= dim"):
        PlaceConfig(encoder=TINY_ENCODER, height=32, width=64, num_clusters=4, dim=6, pca_learned_rank=4)


def test_whitening_variant_round_trips_through_save_and_load(tmp_path):
    config = PlaceConfig(encoder=TINY_ENCODER, height=32, width=64, num_clusters=4, dim=6, pca_power=0.5,
                         pca_eps_relative=0.01)
    model = PlaceRecognizer.from_training_images(_images(12, seed=5), config, seed=0)
    assert (model.pca.power, model.pca.eps_relative) == (0.5, 0.01)
    loaded = _round_trip(model, tmp_path / "partial.pt")
    assert (loaded.pca.power, loaded.pca.eps_relative) == (0.5, 0.01)
    with pytest.raises(ValueError, match="pca_power must be finite and >= 0"):
        PlaceConfig(encoder=TINY_ENCODER, height=32, width=64, num_clusters=4, dim=6, pca_power=-1.0)


def test_files_saved_before_the_whitening_options_load_as_full_whitening(recognizer, tmp_path):
    path = recognizer.save(tmp_path / "old.pt")
    stored = torch.load(path, weights_only=True)
    for key in ("pca_power", "pca_eps_relative"):
        del stored["config"][key]  # what a file written before these options holds
    torch.save(stored, path)
    loaded = PlaceRecognizer.load(path)
    assert (loaded.config.pca_power, loaded.config.pca_eps_relative) == (1.0, 0.0)
    images = _images(2, seed=9)
    with torch.no_grad():
        assert torch.equal(loaded.describe(images), recognizer.describe(images))


def test_cnn_stage_exports_to_onnx_and_runs_the_same_in_onnx_runtime(recognizer, tmp_path):
    import onnxruntime as ort

    images = _images(2, seed=10)

    class CnnStage(nn.Module):
        def __init__(self, model: PlaceRecognizer) -> None:
            super().__init__()
            self.model = model

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.model.cnn(x)

    path = tmp_path / "cnn.onnx"
    torch.onnx.export(CnnStage(recognizer), (images,), str(path), dynamo=False, input_names=["images"])
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    (out,) = session.run(None, {"images": images.numpy()})
    with torch.no_grad():
        assert np.allclose(out, recognizer.cnn(images).numpy(), atol=1e-4)
