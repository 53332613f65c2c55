"""NetVLAD place recognition: encoder CNN, VLAD layer, PCA whitening, and the two-stage recognizer.

The pipeline (Arandjelovic et al., "NetVLAD: CNN architecture for weakly supervised place
recognition", CVPR 2016), split as the seed paper splits it between accelerator and host:

1. ``cnn``: :class:`~dslam.models.encoders.ConvEncoder`, ``(B, 3, H, W)`` in [0, 1] ->
   ``(B, D, h, w)`` local features (T0, on the accelerator).
2. ``host``: :class:`NetVLAD` then :class:`PCAWhitening`, ``(B, D, h, w)`` -> ``(B, dim)`` unit
   codes (T3, on the host CPU).

NetVLAD layer
-------------
Each local feature ``x_i`` (a column of the map, L2-normalised over its ``D`` channels first, as
in the paper's implementation) is softly assigned to ``K`` clusters::

    a_k(x_i) = softmax_k( w_k . x_i + b_k )

and the residuals to the cluster centres ``c_k`` are summed: ``V[k] = sum_i a_k(x_i) (x_i - c_k)``,
a ``(K, D)`` matrix. Each row is L2-normalised (*intra-normalisation*), then the flattened
``K * D`` vector is L2-normalised. The assignment weights are decoupled from the centres; from
k-means centres they start at ``w_k = 2 alpha c_k``, ``b_k = -alpha ||c_k||^2``, which makes
``a_k`` the softmax of ``-alpha ||x_i - c_k||^2`` (the ``||x_i||^2`` term is the same for all k
and cancels): hard assignment to the nearest centre as ``alpha`` grows.

PCA whitening
-------------
Learned from training VLAD vectors ``X`` (N, F): mean ``mu``; the eigen-decomposition of their
covariance (:class:`PCABasis`) gives directions ``u_j`` and variances ``lambda_j``, strongest
first; the first ``dim`` become the rows of ``W = diag((lambda_j + eps') ** (-power / 2)) U^T``
with ``eps' = eps + eps_relative * lambda_1``, and the code is ``L2(W (x - mu))``. With the
defaults (``power = 1``, ``eps = 1e-9``, ``eps_relative = 0``: full whitening) the projected
training vectors have identity covariance before the final L2; ``power = 0.5`` is partial
whitening, ``power = 0`` plain PCA, and ``eps_relative`` damps the whitening of weak directions
(see :class:`PCAWhitening`, and ``docs/place.md`` for what each scores). The paper's "4096-D"
NetVLAD is this with ``dim = 4096``; the code base transmits ``dim = 128``.

Learned whitening
-----------------
PCA whitening uses no labels. *Learned* whitening (Mikolajczyk & Matas, ICCV 2007; Radenovic et
al., TPAMI 2019, "Lw") uses pairs of training frames known to show the same place (camera
centres within a few metres): in the space of the ``rank`` leading principal directions
(``y = U_r (x - mu)``), the covariance of matching-pair differences
``C_S = mean (y_i - y_j)(y_i - y_j)^T`` (plus ``shrink * trace(C_S) / rank`` on its diagonal) is
whitened, ``z = C_S^(-1/2) y``, and the ``dim`` leading principal directions ``R`` of the
whitened training vectors are kept: ``W = R^T C_S^(-1/2) U_r``, code ``L2(W (x - mu))``. What
stays the same between views of one place is suppressed, what tells places apart is kept.
Inference is the same linear layer (:meth:`PCAWhitening.learned`).

Example::

    recognizer = PlaceRecognizer.from_training_images(train_images, PlaceConfig(), seed=0)
    codes = recognizer.describe(images)              # (B, 128), unit rows
    local = recognizer.cnn(images)                   # the accelerator part
    assert torch.allclose(recognizer.host(local), codes)
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dslam.models.encoders import LIGHT_VGG, ConvEncoder, EncoderConfig, conv_macs
from dslam.models.spec import TensorSpec

__all__ = [
    "NetVLAD",
    "PCABasis",
    "PCAWhitening",
    "PlaceConfig",
    "PlaceRecognizer",
    "images_to_tensor",
    "local_descriptors",
]

# alpha is chosen so that a typical local feature weighs its nearest centre this many times
# more than its second nearest (the ratio of the two softmax terms is exp(alpha * gap)).
NEAREST_TO_SECOND_WEIGHT = 100.0
_FORMAT_VERSION = 1


def local_descriptors(features: torch.Tensor) -> torch.Tensor:
    """``(B, D, h, w)`` maps (or ``(N, D)`` rows) -> ``(B*h*w, D)`` (or ``(N, D)``) L2-normalised rows."""
    if features.ndim == 4:
        features = features.permute(0, 2, 3, 1).reshape(-1, features.shape[1])
    elif features.ndim != 2:
        raise ValueError(f"local_descriptors: expected (B, D, h, w) or (N, D), got shape {tuple(features.shape)}")
    return F.normalize(features.float(), p=2, dim=1)


class NetVLAD(nn.Module):
    """VLAD pooling of ``(B, D, h, w)`` local features into ``(B, K*D)`` unit vectors (module docstring).

    Parameters: ``assignment`` (a 1x1 convolution, ``K`` outputs: ``w_k``, ``b_k``) and
    ``centroids`` ``(K, D)`` (``c_k``). Use :meth:`init_from_features` to start from k-means.
    """

    output_specs = (TensorSpec("vlad", ("B", "K*D"), "intra-normalised, then L2-normalised VLAD vectors"),)

    def __init__(self, num_clusters: int = 64, dim: int = 512, alpha: float = 1.0) -> None:
        super().__init__()
        if num_clusters < 1 or dim < 1:
            raise ValueError(f"NetVLAD: num_clusters and dim must be >= 1, got {num_clusters} and {dim}")
        self.num_clusters = num_clusters
        self.dim = dim
        self.input_specs = (TensorSpec("features", ("B", dim, "h", "w"), "local features (not yet normalised)"),)
        self.assignment = nn.Conv2d(dim, num_clusters, kernel_size=1, bias=True)
        self.centroids = nn.Parameter(torch.randn(num_clusters, dim) / math.sqrt(dim))
        self.register_buffer("alpha", torch.tensor(float(alpha)))
        self.set_centroids(self.centroids.detach().clone(), alpha)

    @property
    def output_dim(self) -> int:
        return self.num_clusters * self.dim

    @torch.no_grad()
    def set_centroids(self, centroids: torch.Tensor, alpha: float) -> None:
        """Set ``c_k`` and the assignment ``w_k = 2 alpha c_k``, ``b_k = -alpha ||c_k||^2``."""
        centroids = torch.as_tensor(centroids, dtype=torch.float32)
        if centroids.shape != (self.num_clusters, self.dim):
            raise ValueError(
                f"NetVLAD: centroids must have shape ({self.num_clusters}, {self.dim}), got {tuple(centroids.shape)}"
            )
        if not alpha > 0 or not math.isfinite(alpha):
            raise ValueError(f"NetVLAD: alpha must be positive and finite, got {alpha}")
        self.centroids.copy_(centroids)
        self.alpha.fill_(alpha)
        self.assignment.weight.copy_((2.0 * alpha * centroids)[:, :, None, None])
        self.assignment.bias.copy_(-alpha * centroids.pow(2).sum(dim=1))

    @classmethod
    def init_from_features(
        cls,
        features: torch.Tensor,
        num_clusters: int = 64,
        seed: int = 0,
        max_descriptors: int = 100_000,
        iterations: int = 25,
    ) -> "NetVLAD":
        """A layer whose centres are k-means centres of the local descriptors in ``features``.

        ``features``: ``(B, D, h, w)`` maps or ``(N, D)`` rows (L2-normalised here, as in
        :meth:`forward`). At most ``max_descriptors`` rows, drawn with ``seed``, go into faiss
        k-means (``iterations`` rounds, seeded; one thread). ``alpha`` is set so that the median
        descriptor weighs its nearest centre :data:`NEAREST_TO_SECOND_WEIGHT` times its second
        nearest: ``alpha = ln(100) / median(d2_second - d2_nearest)`` in squared distances.
        """
        import faiss

        descriptors = local_descriptors(torch.as_tensor(features))
        count, dim = descriptors.shape
        if count < num_clusters:
            raise ValueError(f"NetVLAD.init_from_features: {count} local descriptors for {num_clusters} clusters")
        rng = np.random.default_rng(seed)
        if count > max_descriptors:
            descriptors = descriptors[torch.from_numpy(np.sort(rng.choice(count, max_descriptors, replace=False)))]
        data = np.ascontiguousarray(descriptors.numpy(), dtype=np.float32)
        threads = faiss.omp_get_max_threads()
        faiss.omp_set_num_threads(1)
        try:
            kmeans = faiss.Kmeans(dim, num_clusters, niter=iterations, seed=int(rng.integers(1 << 30)), verbose=False)
            kmeans.train(data)
            squared, _ = kmeans.index.search(data, 2)  # (N, 2) squared distances, nearest first
        finally:
            faiss.omp_set_num_threads(threads)
        gap = float(np.median(squared[:, 1] - squared[:, 0]))
        if num_clusters == 1 or not gap > 0:
            gap = 1.0  # one cluster, or duplicated centres: the assignment is uniform anyway
        layer = cls(num_clusters=num_clusters, dim=dim)
        layer.set_centroids(torch.from_numpy(kmeans.centroids.copy()), alpha=math.log(NEAREST_TO_SECOND_WEIGHT) / gap)
        return layer

    def soft_assignment(self, features: torch.Tensor) -> torch.Tensor:
        """``(B, D, h, w)`` -> ``(B, K, h*w)`` assignment weights of each (normalised) local feature."""
        normalised = F.normalize(features, p=2, dim=1)
        return F.softmax(self.assignment(normalised).flatten(2), dim=1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``(B, D, h, w)`` local features -> ``(B, K*D)`` NetVLAD vectors (unit L2 norm)."""
        self.input_specs[0].check(features, type(self).__name__)
        normalised = F.normalize(features, p=2, dim=1)
        weights = F.softmax(self.assignment(normalised).flatten(2), dim=1)  # (B, K, N)
        columns = normalised.flatten(2)  # (B, D, N)
        # sum_i a_k(x_i) (x_i - c_k) = (a @ x^T)[k] - (sum_i a_k(x_i)) c_k
        vlad = weights @ columns.transpose(1, 2) - weights.sum(dim=2, keepdim=True) * self.centroids  # (B, K, D)
        vlad = F.normalize(vlad, p=2, dim=2)
        return F.normalize(vlad.flatten(1), p=2, dim=1)


def _check_whitening(eps: float, power: float, eps_relative: float, where: str, prefix: str = "") -> None:
    """Raise ``ValueError`` naming ``where`` and the field (``prefix`` + name) unless the whitening
    settings are finite and non-negative."""
    for name, value in (("eps", eps), ("power", power), ("eps_relative", eps_relative)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{where}: {prefix}{name} must be finite and >= 0, got {value}")


def _check_learned(rank: int, shrink: float, dim: int, where: str) -> None:
    """Raise ``ValueError`` unless ``rank`` is 0 (not learned) or at least ``dim``, and ``shrink`` finite, >= 0."""
    if rank != 0 and rank < dim:
        raise ValueError(f"{where}: learned whitening needs rank >= dim ({dim}) or 0, got {rank}")
    if not (math.isfinite(shrink) and shrink >= 0):
        raise ValueError(f"{where}: learned_shrink must be finite and >= 0, got {shrink}")


@dataclass(frozen=True, eq=False)
class PCABasis:
    """Principal directions of training descriptors, strongest first (what :class:`PCAWhitening` is built from).

    ``mean`` ``(F,)``, ``directions`` ``(r, F)`` orthonormal rows ``u_j``, ``variances`` ``(r,)``
    ``lambda_j`` in descending order (the sample variance along ``u_j``, divisor ``count - 1``),
    ``count`` the number of training descriptors. All float64. One basis gives every whitening
    variant and every ``dim <= r`` (:meth:`PCAWhitening.from_basis`) without another decomposition.
    """

    mean: torch.Tensor
    directions: torch.Tensor
    variances: torch.Tensor
    count: int

    @property
    def rank(self) -> int:
        return int(self.variances.shape[0])

    @classmethod
    def fit(cls, descriptors: torch.Tensor | np.ndarray, dim: int) -> "PCABasis":
        """The ``dim`` leading principal directions of ``(N, F)`` descriptors (float64, on the host).

        The eigen-decomposition runs on the smaller of the two Gram matrices: ``X X^T`` (N x N,
        the *dual* PCA; ``u_j = X^T v_j / sqrt(mu_j)``) when ``N < F`` -- the usual case, VLAD
        vectors are long -- else the ``F x F`` scatter matrix ``X^T X``, with ``X`` the centred
        descriptors. Needs ``dim <= min(N - 1, F)`` directions with positive variance; raises
        ``ValueError`` otherwise.
        """
        data = torch.as_tensor(descriptors).detach().to(torch.float64)
        if data.ndim != 2:
            raise ValueError(f"PCABasis.fit: expected (N, F) descriptors, got shape {tuple(data.shape)}")
        count, in_dim = data.shape
        if not 1 <= dim <= min(count - 1, in_dim):
            raise ValueError(
                f"PCABasis.fit: {count} training descriptors of dimension {in_dim} give at most "
                f"{max(min(count - 1, in_dim), 0)} principal directions, {dim} asked for"
            )
        if not torch.all(torch.isfinite(data)):
            raise ValueError("PCABasis.fit: the training descriptors contain NaN or inf")
        mean = data.mean(dim=0)
        centred = data - mean
        if count < in_dim:
            eigenvalues, vectors = torch.linalg.eigh(centred @ centred.T)  # ascending; vectors (N, N)
            eigenvalues, vectors = eigenvalues.flip(0)[:dim], vectors.flip(1)[:, :dim]
            if not eigenvalues[-1] > 0:
                raise ValueError(f"PCABasis.fit: the training descriptors span fewer than {dim} directions")
            directions = (centred.T @ vectors / torch.sqrt(eigenvalues)).T  # (dim, F), unit rows
        else:
            eigenvalues, vectors = torch.linalg.eigh(centred.T @ centred)  # vectors (F, F)
            eigenvalues, directions = eigenvalues.flip(0)[:dim], vectors.flip(1)[:, :dim].T.contiguous()
        del centred
        variances = eigenvalues / (count - 1)
        if not variances[-1] > 0:
            raise ValueError(f"PCABasis.fit: the training descriptors span fewer than {dim} directions")
        return cls(mean=mean, directions=directions, variances=variances, count=count)


class PCAWhitening(nn.Module):
    """``(B, F)`` -> ``(B, dim)``: ``L2(W (x - mu))`` as one linear layer (see the module docstring).

    Whitening variants (all fixed at :meth:`fit` time; inference is the same linear layer):
    row ``j`` of ``W`` is ``u_j^T (lambda_j + eps + eps_relative * lambda_1) ** (-power / 2)``.

    * ``power``: 1 full whitening (the default, the code base's original choice), 0.5 partial
      (square-root) whitening, 0 plain PCA (rotation only; ``eps`` terms then have no effect);
      above 1 over-whitening (weak directions weigh more than the strong ones).
    * ``eps``: absolute regulariser, in the units of the input's squared components (default 1e-9).
    * ``eps_relative``: regulariser as a fraction of the largest variance ``lambda_1`` (default 0):
      directions weaker than that are whitened less, so noise directions are not blown up.

    The defaults reproduce the files saved before these options existed.

    ``learned_rank > 0`` marks a layer of :meth:`learned` (learned whitening, module docstring)
    fitted within that many principal directions with ``learned_shrink``; ``power`` and the
    ``eps`` terms then played no part in the fit.
    """

    def __init__(self, in_dim: int, dim: int = 128, eps: float = 1e-9, power: float = 1.0,
                 eps_relative: float = 0.0, learned_rank: int = 0, learned_shrink: float = 0.0) -> None:
        super().__init__()
        if not 1 <= dim <= in_dim:
            raise ValueError(f"PCAWhitening: dim must be in [1, {in_dim}], got {dim}")
        _check_whitening(eps, power, eps_relative, "PCAWhitening")
        _check_learned(learned_rank, learned_shrink, dim, "PCAWhitening")
        self.in_dim = in_dim
        self.dim = dim
        self.eps = eps
        self.power = power
        self.eps_relative = eps_relative
        self.learned_rank = int(learned_rank)
        self.learned_shrink = float(learned_shrink)
        self.input_specs = (TensorSpec("vlad", ("B", in_dim), "vectors to project"),)
        self.projection = nn.Linear(in_dim, dim, bias=True)
        self.register_buffer("variances", torch.ones(dim))

    @classmethod
    def fit(cls, descriptors: torch.Tensor, dim: int = 128, eps: float = 1e-9, power: float = 1.0,
            eps_relative: float = 0.0) -> "PCAWhitening":
        """Learn ``mu`` and ``W`` from ``(N, F)`` training descriptors (float64 on the host).

        Needs ``dim <= rank``: at most ``N - 1`` directions carry variance. Raises ``ValueError``
        when the data has fewer. Same as ``from_basis(PCABasis.fit(descriptors, dim), ...)``.
        """
        return cls.from_basis(PCABasis.fit(descriptors, dim), dim, eps, power, eps_relative)

    @classmethod
    def from_basis(cls, basis: PCABasis, dim: int = 128, eps: float = 1e-9, power: float = 1.0,
                   eps_relative: float = 0.0) -> "PCAWhitening":
        """The layer for the ``dim`` leading directions of ``basis`` with the given variant (class docstring)."""
        if not 1 <= dim <= basis.rank:
            raise ValueError(f"PCAWhitening.from_basis: the basis holds {basis.rank} directions, {dim} asked for")
        _check_whitening(eps, power, eps_relative, "PCAWhitening.from_basis")
        variances = basis.variances[:dim]
        regularised = variances + eps + eps_relative * basis.variances[0]
        weight = basis.directions[:dim] * regularised.pow(-power / 2.0)[:, None]  # (dim, F)
        layer = cls(basis.directions.shape[1], dim, eps, power, eps_relative)
        with torch.no_grad():
            layer.projection.weight.copy_(weight.float())
            layer.projection.bias.copy_((-weight @ basis.mean).float())
            layer.variances.copy_(variances.float())
        return layer

    @classmethod
    def learned(cls, basis: PCABasis, descriptors: torch.Tensor | np.ndarray, pairs: np.ndarray, dim: int = 128,
                rank: int = 512, shrink: float = 0.1, eps: float = 1e-9) -> "PCAWhitening":
        """Learned whitening (module docstring) from ``(N, F)`` training ``descriptors``, the
        ``basis`` fitted on them, and ``(M, 2)`` row indices of matching pairs (same place).

        ``rank``: principal directions of ``basis`` the fit works in (``dim <= rank <= basis.rank``).
        ``shrink``: diagonal loading of ``C_S`` as a fraction of its mean eigenvalue. Raises
        ``ValueError`` when there are no pairs, an index is out of range, or ``C_S`` is singular
        (fewer independent pair differences than ``rank``: raise ``shrink`` or lower ``rank``).
        """
        _check_learned(rank, shrink, dim, "PCAWhitening.learned")
        if rank > basis.rank:
            raise ValueError(f"PCAWhitening.learned: the basis holds {basis.rank} directions, rank {rank} asked for")
        data = torch.as_tensor(descriptors).detach().to(torch.float64)
        pairs = np.asarray(pairs, dtype=np.int64)
        if pairs.ndim != 2 or pairs.shape[1] != 2 or len(pairs) == 0:
            raise ValueError(f"PCAWhitening.learned: expected (M, 2) matching pairs, M >= 1, got shape {pairs.shape}")
        if pairs.min() < 0 or pairs.max() >= len(data):
            raise ValueError(f"PCAWhitening.learned: pair indices must lie in [0, {len(data)}), got "
                             f"[{pairs.min()}, {pairs.max()}]")
        directions = basis.directions[:rank]  # (r, F)
        projected = (data - basis.mean) @ directions.T  # (N, r)
        difference = projected[pairs[:, 0]] - projected[pairs[:, 1]]
        scatter = difference.T @ difference / len(difference)
        scatter += shrink * torch.trace(scatter) / rank * torch.eye(rank, dtype=torch.float64)
        values, vectors = torch.linalg.eigh(scatter)
        if not values[0] > 1e-12 * values[-1]:
            raise ValueError(f"PCAWhitening.learned: the matching-pair covariance is singular in {rank} dimensions "
                             f"({len(pairs)} pairs); use shrink > 0 or a lower rank")
        inverse_root = vectors @ torch.diag(values.rsqrt()) @ vectors.T  # C_S^(-1/2), symmetric
        whitened = projected @ inverse_root  # (N, r)
        whitened = whitened - whitened.mean(dim=0)
        spread, rotation = torch.linalg.eigh(whitened.T @ whitened / max(len(whitened) - 1, 1))
        rotation, spread = rotation.flip(1)[:, :dim], spread.flip(0)[:dim]
        weight = rotation.T @ inverse_root @ directions  # (dim, F)
        layer = cls(basis.directions.shape[1], dim, eps, learned_rank=rank, learned_shrink=shrink)
        with torch.no_grad():
            layer.projection.weight.copy_(weight.float())
            layer.projection.bias.copy_((-weight @ basis.mean).float())
            layer.variances.copy_(spread.float())
        return layer

    def whiten(self, descriptors: torch.Tensor) -> torch.Tensor:
        """``(B, F)`` -> ``(B, dim)`` whitened projections, before the final L2."""
        self.input_specs[0].check(descriptors, type(self).__name__)
        return self.projection(descriptors)

    def forward(self, descriptors: torch.Tensor) -> torch.Tensor:
        """``(B, F)`` -> ``(B, dim)`` unit codes."""
        return F.normalize(self.whiten(descriptors), p=2, dim=1)


@dataclass(frozen=True)
class PlaceConfig:
    """Shape of a :class:`PlaceRecognizer`.

    ``encoder``: the CNN (default :data:`~dslam.models.encoders.LIGHT_VGG`).
    ``height`` x ``width``: the image size the recognizer is used at (frames are resized to it).
    ``num_clusters``: K of the VLAD layer. ``dim``: length of the code after PCA whitening, or
    ``None`` to keep the raw ``K * D`` VLAD vector. ``pca_eps`` (absolute), ``pca_eps_relative``
    (a fraction of the largest training variance) and ``pca_power`` (1 full whitening, 0.5
    partial, 0 plain PCA): the whitening variant of :class:`PCAWhitening`. Configurations saved
    before ``pca_power`` / ``pca_eps_relative`` existed load with their defaults (1 and 0), which
    is what those files were fitted with. ``pca_learned_rank`` > 0 (with ``pca_learned_shrink``):
    the projection is learned whitening (module docstring) instead, fitted by
    ``dslam train place-pca``; 0 (the default, and every file saved before it existed) is PCA.
    """

    encoder: EncoderConfig = field(default_factory=lambda: LIGHT_VGG)
    height: int = 160
    width: int = 608
    num_clusters: int = 64
    dim: int | None = 128
    pca_eps: float = 1e-9
    pca_power: float = 1.0
    pca_eps_relative: float = 0.0
    pca_learned_rank: int = 0
    pca_learned_shrink: float = 0.0

    def __post_init__(self) -> None:
        if self.height < 1 or self.width < 1:
            raise ValueError(f"PlaceConfig: image size must be positive, got {self.width}x{self.height}")
        if self.num_clusters < 1:
            raise ValueError(f"PlaceConfig: num_clusters must be >= 1, got {self.num_clusters}")
        if self.dim is not None and not 1 <= self.dim <= self.vlad_dim:
            raise ValueError(f"PlaceConfig: dim must be in [1, {self.vlad_dim}] or None, got {self.dim}")
        _check_whitening(self.pca_eps, self.pca_power, self.pca_eps_relative, "PlaceConfig", prefix="pca_")
        if self.dim is not None:
            _check_learned(self.pca_learned_rank, self.pca_learned_shrink, self.dim, "PlaceConfig")
        self.encoder.feature_shape(self.height, self.width)  # raises when the image is too small

    @property
    def vlad_dim(self) -> int:
        return self.num_clusters * self.encoder.out_channels

    @property
    def code_dim(self) -> int:
        return self.vlad_dim if self.dim is None else self.dim

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """``(D, h, w)`` of the local feature map at ``height`` x ``width``."""
        return self.encoder.feature_shape(self.height, self.width)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, data: dict) -> "PlaceConfig":
        encoder = data["encoder"]
        encoder = EncoderConfig(**dict(encoder, stages=tuple(tuple(stage) for stage in encoder["stages"])))
        return cls(**dict(data, encoder=encoder))


class PlaceRecognizer(nn.Module):
    """Images -> unit place codes, in two stages: :meth:`cnn` (accelerator) and :meth:`host`.

    ``describe(images) == host(cnn(images))``; :meth:`forward` is :meth:`describe`. Build one with
    :meth:`from_training_images` (k-means centres and PCA from images; the encoder as given, e.g.
    random or loaded weights), or :meth:`load` a saved one.
    """

    def __init__(
        self,
        config: PlaceConfig = PlaceConfig(),
        encoder: ConvEncoder | None = None,
        vlad: NetVLAD | None = None,
        pca: PCAWhitening | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        self.encoder = encoder if encoder is not None else ConvEncoder(config.encoder)
        if self.encoder.config != config.encoder:
            raise ValueError(f"PlaceRecognizer: encoder {self.encoder.config.name!r} differs from the config's")
        self.vlad = vlad if vlad is not None else NetVLAD(config.num_clusters, config.encoder.out_channels)
        if (self.vlad.num_clusters, self.vlad.dim) != (config.num_clusters, config.encoder.out_channels):
            raise ValueError(
                f"PlaceRecognizer: VLAD layer ({self.vlad.num_clusters} x {self.vlad.dim}) differs from the config "
                f"({config.num_clusters} x {config.encoder.out_channels})"
            )
        if config.dim is None:
            if pca is not None:
                raise ValueError("PlaceRecognizer: a PCA layer was given but the config has dim=None")
            self.pca = None
        else:
            if pca is None:
                pca = PCAWhitening(config.vlad_dim, config.dim, config.pca_eps, config.pca_power,
                                   config.pca_eps_relative, config.pca_learned_rank, config.pca_learned_shrink)
            self.pca = pca
            if (self.pca.in_dim, self.pca.dim) != (config.vlad_dim, config.dim):
                raise ValueError(
                    f"PlaceRecognizer: PCA {self.pca.in_dim} -> {self.pca.dim} differs from the config "
                    f"({config.vlad_dim} -> {config.dim})"
                )
            given = (self.pca.eps, self.pca.power, self.pca.eps_relative, self.pca.learned_rank,
                     self.pca.learned_shrink)
            wanted = (config.pca_eps, config.pca_power, config.pca_eps_relative, config.pca_learned_rank,
                      config.pca_learned_shrink)
            if given != wanted:
                raise ValueError(
                    f"PlaceRecognizer: PCA whitening (eps, power, eps_relative, learned_rank, learned_shrink) = "
                    f"{given} differs from the config's {wanted}"
                )
        self.input_specs = (
            TensorSpec("images", ("B", 3, config.height, config.width), "RGB images, floats in [0, 1]"),
        )
        self.output_specs = (TensorSpec("codes", ("B", config.code_dim), "unit-norm place codes"),)

    @property
    def input_size(self) -> tuple[int, int]:
        """``(width, height)`` the images must have."""
        return self.config.width, self.config.height

    @property
    def code_dim(self) -> int:
        return self.config.code_dim

    def cnn(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` in [0, 1] -> ``(B, D, h, w)`` local features (the accelerator stage, T0)."""
        self.input_specs[0].check(images, type(self).__name__)
        return self.encoder(images)

    def vlad_vectors(self, local_features: torch.Tensor) -> torch.Tensor:
        """``(B, D, h, w)`` -> ``(B, K*D)`` NetVLAD vectors, before PCA."""
        return self.vlad(local_features)

    def host(self, local_features: torch.Tensor) -> torch.Tensor:
        """``(B, D, h, w)`` local features -> ``(B, code_dim)`` unit codes (VLAD + PCA, T3)."""
        vlad = self.vlad(local_features)
        return vlad if self.pca is None else self.pca(vlad)

    def describe(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` in [0, 1] -> ``(B, code_dim)`` unit codes: ``host(cnn(images))``."""
        return self.host(self.cnn(images))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.describe(images)

    @torch.inference_mode()
    def describe_images(self, images: np.ndarray) -> np.ndarray:
        """``(B, H, W, 3)`` uint8 RGB at :attr:`input_size` -> ``(B, code_dim)`` float32 codes."""
        return self.describe(images_to_tensor(images, self.input_size)).numpy().astype(np.float32)

    @classmethod
    @torch.no_grad()
    def from_training_images(
        cls,
        images: torch.Tensor,
        config: PlaceConfig = PlaceConfig(),
        encoder: ConvEncoder | None = None,
        seed: int = 0,
        batch: int = 8,
        max_descriptors: int = 100_000,
    ) -> "PlaceRecognizer":
        """k-means centres from the local features of ``images`` (B, 3, H, W) in [0, 1], then PCA
        from their VLAD vectors (needs more than ``config.dim`` images). ``encoder`` defaults to a
        freshly initialised one (seeded with ``seed``)."""
        if encoder is None:
            with torch.random.fork_rng(devices=[]):  # seeded without touching the caller's generator
                torch.manual_seed(seed)
                encoder = ConvEncoder(config.encoder)
        encoder = encoder.eval()
        features = torch.cat([encoder(images[i : i + batch]) for i in range(0, len(images), batch)])
        vlad = NetVLAD.init_from_features(features, config.num_clusters, seed=seed, max_descriptors=max_descriptors)
        pca = None
        if config.dim is not None:
            vectors = torch.cat([vlad(features[i : i + batch]) for i in range(0, len(features), batch)])
            pca = PCAWhitening.fit(vectors, config.dim, config.pca_eps, config.pca_power, config.pca_eps_relative)
        return cls(config, encoder, vlad, pca).eval()

    def save(self, path: str | Path, card: dict | None = None) -> Path:
        """Write the whole recognizer to ``path`` (``.pt``) and a JSON card beside it; returns ``path``.

        The card (``path`` with ``.json``) holds ``card`` plus the configuration, the local
        feature shape and the encoder's multiply-accumulates per image.
        """
        path = Path(path)
        if path.suffix != ".pt":
            raise ValueError(f"{path}: a place recognizer is saved as a .pt file")
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"format": _FORMAT_VERSION, "config": self.config.to_dict(), "state": self.state_dict()}, path)
        full_card = dict(
            card or {},
            model="NetVLAD place recognizer",
            config=self.config.to_dict(),
            local_feature_shape=list(self.config.feature_shape),
            code_dim=self.code_dim,
            encoder_macs=conv_macs(self.config.encoder, self.config.height, self.config.width),
        )
        path.with_suffix(".json").write_text(json.dumps(full_card, indent=2, sort_keys=True) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "PlaceRecognizer":
        """Read a recognizer written by :meth:`save` (in eval mode)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"place recognizer not found: {path}")
        try:
            stored = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises several types for a file that is not a checkpoint
            raise ValueError(f"{path}: not a saved place recognizer ({type(err).__name__}: {err})") from None
        if not isinstance(stored, dict) or stored.get("format") != _FORMAT_VERSION:
            raise ValueError(f"{path}: not a saved place recognizer (format {_FORMAT_VERSION} expected)")
        try:
            config = PlaceConfig.from_dict(stored["config"])
        except (KeyError, TypeError) as err:
            raise ValueError(f"{path}: bad recognizer configuration ({err})") from None
        model = cls(config)
        try:
            model.load_state_dict(stored["state"])
        except RuntimeError as err:
            raise ValueError(f"{path}: weights do not fit the configuration ({err})") from None
        return model.eval()


def images_to_tensor(images: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """``(B, H, W, 3)`` uint8 RGB -> ``(B, 3, H, W)`` float32 in [0, 1]; checks ``(W, H) == size``."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[3] != 3 or images.dtype != np.uint8:
        raise ValueError(f"expected (B, H, W, 3) uint8 RGB images, got shape {images.shape} {images.dtype}")
    if (images.shape[2], images.shape[1]) != tuple(size):
        raise ValueError(f"images are {images.shape[2]}x{images.shape[1]}, the model takes {size[0]}x{size[1]}")
    return torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))).float().div_(255.0)
