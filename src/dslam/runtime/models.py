"""The accelerator: ONNX Runtime sessions for the pose net and the place encoders, int8 or fp32.

Two runners, one per CNN, both thin wrappers of an ``onnxruntime.InferenceSession``:

* :class:`PoseRunner`: two frames -> the ``(6,)`` pose vector ``[tx, ty, tz, rx, ry, rz]`` (metres,
  radians) of ``cam1_from_cam2``, the convention of :mod:`dslam.models.pose_net`
  (``world_from_cam[t+1] = world_from_cam[t] @ se3_from_vec6(runner(frame_t, frame_t1))``).
* :class:`PlaceEncoderRunner`: an image -> the ``(D, h, w)`` local features that the host stage
  (VLAD + PCA, :meth:`dslam.models.PlaceRecognizer.host`) turns into a place code.
  :class:`OnnxPlaceDescriber` joins the two into a describer for :mod:`dslam.place.describe`.

Both take images as ``(H, W, 3)`` / ``(B, H, W, 3)`` uint8 RGB at the model's size (what
:class:`dslam.data.kitti.KittiSequence` delivers), or already as float32 network input
``(B, C, H, W)`` in [0, 1]; batches give batched outputs. Images are not resized here.

Files
-----
``precision="int8"`` runs the 8-bit fixed-point model (QCDQ ONNX, fused by ONNX Runtime into
integer kernels), ``"fp32"`` the float one. Without a ``path`` the loaders look in the package's
weights folder (:data:`WEIGHTS_DIR`) for ``posenet.{int8,fp32}.onnx``,
``netvlad_light.{int8,fp32}.onnx`` (light VGG encoder) and ``netvlad_vgg16.{int8,fp32}.onnx``
(:func:`dslam.quant.export.onnx_file_name`); a missing file raises :class:`ModelFileMissing`,
whose message names the file and the ``dslam quantize`` command that writes it. The fp32 ONNX
files are not shipped (they would duplicate ``posenet.pt`` / ``netvlad.pt``): without one, the
fp32 loaders export the shipped float weights in memory when loading (a second or two).

Threads
-------
Each session runs one model at a time with ``threads`` intra-op threads and one inter-op thread
(sequential execution). Idle pool threads do not spin by default (``spin=False``): on the
2-core robots several sessions and the host threads share the cores, and spinning workers slow
the others down; ``spin=True`` may lower one session's latency when it has the cores alone.

Example::

    pose = load_pose_runner("int8", threads=1)
    cam_t_from_cam_t1 = se3_from_vec6(pose(frame_t.left, frame_t1.left))
    describer = load_place_describer("int8", model="netvlad.pt")
    codes = describer.describe_images(images)            # (B, code_dim)
"""
from __future__ import annotations

import hashlib
import json
import tempfile
import warnings
from pathlib import Path
from typing import Literal

import numpy as np

# Re-exported: the sessions are made in dslam.onnx_session, below the runtime (see its docstring).
from dslam.onnx_session import make_session, session_options

__all__ = [
    "ENCODER_STEMS",
    "POSE_STEM",
    "PRECISIONS",
    "WEIGHTS_DIR",
    "ModelFileMissing",
    "OnnxModel",
    "OnnxPlaceDescriber",
    "PlaceEncoderRunner",
    "PoseRunner",
    "Precision",
    "card_path",
    "encoder_file_stem",
    "load_place_describer",
    "load_place_runner",
    "load_pose_runner",
    "make_session",
    "onnx_file_name",
    "pipeline_runners",
    "session_options",
    "shipped_model_path",
    "weights_fingerprint",
]

Precision = Literal["int8", "fp32"]
PRECISIONS = ("int8", "fp32")
#: The package's weights folder, where shipped ONNX files and their cards live.
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"

#: File stem of the pose net's ONNX files, and of the place encoders' by encoder name.
POSE_STEM = "posenet"
ENCODER_STEMS = {"light_vgg": "netvlad_light", "vgg16_conv5": "netvlad_vgg16"}


class ModelFileMissing(FileNotFoundError):
    """An ONNX model file the runtime needs is not there (the message says how to make it)."""


def _check_precision(precision: str) -> None:
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be 'int8' or 'fp32', got {precision!r}")


def encoder_file_stem(encoder: str) -> str:
    """``"light_vgg"`` -> ``"netvlad_light"``, ``"vgg16_conv5"`` -> ``"netvlad_vgg16"``, other
    encoders -> ``"netvlad_<name>"``."""
    return ENCODER_STEMS.get(encoder, f"netvlad_{encoder}")


def onnx_file_name(stem: str, precision: Precision) -> str:
    """``("posenet", "int8")`` -> ``"posenet.int8.onnx"``; its card is ``posenet.int8.json``."""
    _check_precision(precision)
    return f"{stem}.{precision}.onnx"


def card_path(onnx_path: str | Path) -> Path:
    """The JSON card beside an ONNX file: ``posenet.int8.onnx`` -> ``posenet.int8.json``."""
    onnx_path = Path(onnx_path)
    return onnx_path.with_name(onnx_path.name.removesuffix(".onnx") + ".json")


def _make_command(stem: str, precision: str) -> str:
    if stem == POSE_STEM:
        if precision == "int8":
            return ("`dslam quantize vo --model posenet.pt --depth-model CKPT --data SEQ [SEQ ...] --steps N --out DIR` "
                    "(fixed-point fine-tuning; `--ptq-only` for post-training quantization)")
        return "`dslam quantize vo --ptq-only --model posenet.pt --data SEQ [SEQ ...] --out DIR`"
    return "`dslam quantize place --model netvlad.pt --data SEQ [SEQ ...] --out DIR`"


def shipped_model_path(stem: str, precision: Precision, weights_dir: str | Path | None = None) -> Path:
    """``weights_dir/<stem>.<precision>.onnx`` (default :data:`WEIGHTS_DIR`), or :class:`ModelFileMissing`."""
    _check_precision(precision)
    folder = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
    path = folder / onnx_file_name(stem, precision)
    if not path.is_file():
        raise ModelFileMissing(
            f"no {precision} model {path.name} in {folder}: make it with {_make_command(stem, precision)} and copy "
            f"DIR/{path.name} with its card DIR/{card_path(path).name} there, or pass the file's path"
        )
    return path


class OnnxModel:
    """One ONNX Runtime session with one float input ``(B, C, H, W)`` and one output.

    ``source``: where the model came from (a path or a description), ``precision``: ``"int8"``
    or ``"fp32"``, ``threads``: its intra-op threads.
    """

    def __init__(self, session, precision: Precision, source: str, threads: int) -> None:
        inputs, outputs = session.get_inputs(), session.get_outputs()
        if len(inputs) != 1 or len(outputs) != 1:
            raise ValueError(f"{source}: expected one input and one output, got {len(inputs)} and {len(outputs)}")
        shape = inputs[0].shape
        if len(shape) != 4 or not all(isinstance(d, int) for d in shape[1:]):
            raise ValueError(f"{source}: expected an input (B, C, H, W) with fixed C, H, W, got {shape}")
        self.session = session
        self.precision = precision
        self.source = source
        self.threads = threads
        self.input_name = inputs[0].name
        self.output_name = outputs[0].name
        self.input_channels, self.height, self.width = (int(d) for d in shape[1:])

    @property
    def input_size(self) -> tuple[int, int]:
        """``(width, height)`` the images must have."""
        return self.width, self.height

    def run(self, batch: np.ndarray) -> np.ndarray:
        """``(B, C, H, W)`` float32 network input -> the raw output (float32, batch first)."""
        batch = np.ascontiguousarray(batch, dtype=np.float32)
        expected = (self.input_channels, self.height, self.width)
        if batch.ndim != 4 or batch.shape[1:] != expected:
            raise ValueError(f"{self.source}: input must have shape (B, {', '.join(map(str, expected))}), "
                             f"got {batch.shape}")
        return self.session.run([self.output_name], {self.input_name: batch})[0]

    def _to_nchw(self, images: np.ndarray, channels: int) -> tuple[np.ndarray, bool]:
        """uint8 ``(H, W, 3)`` / ``(B, H, W, 3)`` or float ``(C, H, W)`` / ``(B, C, H, W)`` ->
        ``((B, C, H, W) float32, was_batched)``."""
        images = np.asarray(images)
        if images.dtype == np.uint8:
            batched = images.ndim == 4
            if images.ndim not in (3, 4) or images.shape[-1] != channels:
                raise ValueError(f"{self.source}: uint8 images must be (H, W, {channels}) or (B, H, W, {channels}), "
                                 f"got {images.shape}")
            if images.shape[-3:-1] != (self.height, self.width):
                raise ValueError(f"{self.source}: images are {images.shape[-2]}x{images.shape[-3]}, the model takes "
                                 f"{self.width}x{self.height} (resize them first)")
            nchw = (images if batched else images[None]).transpose(0, 3, 1, 2).astype(np.float32) * np.float32(1 / 255)
            return np.ascontiguousarray(nchw), batched
        if not np.issubdtype(images.dtype, np.floating) or images.ndim not in (3, 4):
            raise ValueError(f"{self.source}: expected uint8 (H, W, C) images or float (C, H, W) arrays in [0, 1], "
                             f"got {images.shape} {images.dtype}")
        batched = images.ndim == 4
        return (images if batched else images[None]).astype(np.float32, copy=False), batched


class PoseRunner(OnnxModel):
    """The pose net in ONNX Runtime (module docstring).

    ``runner(frame1, frame2)``: two images (uint8 ``(H, W, 3)`` RGB, or float ``(3, H, W)`` in
    [0, 1]), or two batches of them -> ``(6,)`` (or ``(B, 6)``) float32 ``cam1_from_cam2``.
    ``runner(pairs)``: ``(B, 6, H, W)`` float32 pairs already stacked on channels (frame 1 first)
    -> ``(B, 6)``.
    """

    def __call__(self, first: np.ndarray, second: np.ndarray | None = None) -> np.ndarray:
        if second is None:
            pairs, batched = self._to_nchw(first, self.input_channels)
            return self.run(pairs) if batched else self.run(pairs)[0]
        per_image = self.input_channels // 2
        one, batched = self._to_nchw(first, per_image)
        two, batched_two = self._to_nchw(second, per_image)
        if batched != batched_two or one.shape != two.shape:
            raise ValueError(f"{self.source}: frame 1 and frame 2 differ in shape ({one.shape} vs {two.shape})")
        pose_vec = self.run(np.concatenate([one, two], axis=1))
        return pose_vec if batched else pose_vec[0]


class PlaceEncoderRunner(OnnxModel):
    """A place encoder in ONNX Runtime (module docstring).

    ``runner(images)``: uint8 ``(H, W, 3)`` / ``(B, H, W, 3)`` RGB, or float32 ``(3, H, W)`` /
    ``(B, 3, H, W)`` in [0, 1] -> ``(D, h, w)`` / ``(B, D, h, w)`` float32 local features.
    """

    def __call__(self, images: np.ndarray) -> np.ndarray:
        batch, batched = self._to_nchw(images, self.input_channels)
        features = self.run(batch)
        return features if batched else features[0]


def _card_of(path: Path) -> dict:
    card = card_path(path)
    return json.loads(card.read_text()) if card.is_file() else {}


def load_pose_runner(
    precision: Precision = "int8",
    path: str | Path | None = None,
    threads: int = 1,
    spin: bool = False,
    weights_dir: str | Path | None = None,
) -> PoseRunner:
    """The pose net at ``path``, or the shipped ``posenet.<precision>.onnx`` (:class:`ModelFileMissing`
    when there is none)."""
    _check_precision(precision)
    if path is None and precision == "fp32" and weights_dir is None and not (WEIGHTS_DIR / onnx_file_name(POSE_STEM, "fp32")).is_file():
        runner = _float_fallback_runner(POSE_STEM, threads, spin)
    else:
        path = Path(path) if path is not None else shipped_model_path(POSE_STEM, precision, weights_dir)
        runner = PoseRunner(make_session(path, threads, spin), precision, str(path), threads)
    if runner.input_channels % 2:
        raise ValueError(f"{path}: a pose net takes an even number of channels (two frames), got {runner.input_channels}")
    return runner


def load_place_runner(
    precision: Precision = "int8",
    encoder: str = "light_vgg",
    path: str | Path | None = None,
    threads: int = 1,
    spin: bool = False,
    weights_dir: str | Path | None = None,
) -> PlaceEncoderRunner:
    """The place encoder at ``path``, or the shipped one of ``encoder`` (``"light_vgg"`` ->
    ``netvlad_light.<precision>.onnx``, ``"vgg16_conv5"`` -> ``netvlad_vgg16...``)."""
    _check_precision(precision)
    stem = encoder_file_stem(encoder)
    if path is None and precision == "fp32" and weights_dir is None and not (WEIGHTS_DIR / onnx_file_name(stem, "fp32")).is_file():
        return _float_fallback_runner(stem, threads, spin)
    path = Path(path) if path is not None else shipped_model_path(stem, precision, weights_dir)
    return PlaceEncoderRunner(make_session(path, threads, spin), precision, str(path), threads)


def _float_fallback_runner(stem: str, threads: int, spin: bool):
    """The fp32 runner of a shipped float model whose fp32 ONNX file is not shipped (it would duplicate
    the ``.pt``): exported from ``posenet.pt`` / ``netvlad.pt`` in memory, in a second or two."""
    if stem == POSE_STEM:
        from dslam.vo.cnn import load_pose_net

        net = load_pose_net(None)  # NoShippedWeightsError (a FileNotFoundError) says how to train one
        return PoseRunner(make_session(_export_on_the_spot("pose", net, "fp32", None, None), threads, spin), "fp32",
                          f"{WEIGHTS_DIR / 'posenet.pt'} (fp32, exported on load)", threads)
    from dslam.models.netvlad import PlaceRecognizer
    from dslam.place.describe import SHIPPED_PLACE_MODEL

    if not SHIPPED_PLACE_MODEL.is_file():
        raise ModelFileMissing(f"no place-recognition model ships ({SHIPPED_PLACE_MODEL}): train one with `dslam train place`")
    recognizer = PlaceRecognizer.load(SHIPPED_PLACE_MODEL)
    if encoder_file_stem(recognizer.config.encoder.name) != stem:
        raise ModelFileMissing(f"no {stem}.fp32.onnx in {WEIGHTS_DIR}, and the shipped recognizer's encoder is "
                               f"{recognizer.config.encoder.name}: make it with {_make_command(stem, 'fp32')}")
    onnx_bytes = _export_on_the_spot("place", recognizer.encoder, "fp32", None, tuple(recognizer.input_size))
    return PlaceEncoderRunner(make_session(onnx_bytes, threads, spin), "fp32",
                              f"{SHIPPED_PLACE_MODEL} encoder (fp32, exported on load)", threads)


class OnnxPlaceDescriber:
    """Place codes with the encoder in ONNX Runtime and VLAD + PCA on the host (float, torch).

    Has what :func:`dslam.place.describe.describe_sequence` needs: ``input_size``, ``code_dim``,
    ``describe_images((B, H, W, 3) uint8) -> (B, code_dim) float32``.
    """

    def __init__(self, runner: PlaceEncoderRunner, recognizer) -> None:
        if tuple(runner.input_size) != tuple(recognizer.input_size):
            raise ValueError(f"{runner.source} takes {runner.width}x{runner.height} images, the recognizer "
                             f"{recognizer.input_size[0]}x{recognizer.input_size[1]}")
        self.runner = runner
        self.recognizer = recognizer.eval()
        self._checked = False

    @property
    def input_size(self) -> tuple[int, int]:
        return self.runner.input_size

    @property
    def code_dim(self) -> int:
        return self.recognizer.code_dim

    def describe_images(self, images: np.ndarray) -> np.ndarray:
        """``(B, H, W, 3)`` uint8 RGB -> ``(B, code_dim)`` float32 unit codes."""
        import torch

        images = np.asarray(images)
        if images.ndim != 4 or images.dtype != np.uint8:
            raise ValueError(f"describe_images: expected (B, H, W, 3) uint8 RGB images, got {images.shape} {images.dtype}")
        features = self.runner(images)
        if not self._checked:
            expected = tuple(self.recognizer.config.feature_shape)
            if features.shape[1:] != expected:
                raise ValueError(f"{self.runner.source} gives features {features.shape[1:]}, the recognizer's VLAD "
                                 f"layer takes {expected}")
            self._checked = True
        with torch.inference_mode():
            return self.recognizer.host(torch.from_numpy(features)).numpy().astype(np.float32)


def load_place_describer(
    precision: Precision = "int8",
    model: str | Path | None = None,
    onnx_path: str | Path | None = None,
    threads: int = 1,
    spin: bool = False,
    weights_dir: str | Path | None = None,
) -> OnnxPlaceDescriber:
    """A describer from a NetVLAD recognizer ``model`` (``.pt``, default the shipped ``netvlad.pt``;
    its VLAD + PCA run on the host) and the ONNX encoder at ``onnx_path`` (default the shipped file
    of the recognizer's encoder and ``precision``)."""
    from dslam.models.netvlad import PlaceRecognizer

    if model is None:
        from dslam.place.describe import SHIPPED_PLACE_MODEL

        if not SHIPPED_PLACE_MODEL.is_file():
            raise ModelFileMissing(f"no place-recognition model ships yet ({SHIPPED_PLACE_MODEL}): train one with "
                                   "`dslam train place` and pass its netvlad.pt")
        model = SHIPPED_PLACE_MODEL
    recognizer = PlaceRecognizer.load(model)
    runner = load_place_runner(precision, recognizer.config.encoder.name, onnx_path, threads, spin, weights_dir)
    card = _card_of(Path(runner.source))
    expected = card.get("float_weights_sha256")
    if expected is not None and expected != weights_fingerprint(recognizer.encoder):
        warnings.warn(f"{runner.source} was made from other encoder weights than {model} "
                      f"({card.get('source', 'unknown source')}): the codes will not match that recognizer's",
                      stacklevel=2)
    return OnnxPlaceDescriber(runner, recognizer)


def weights_fingerprint(module) -> str:
    """SHA-256 over a module's ``state_dict`` (names, dtypes, shapes, values): which float weights
    an ONNX file was made from (the ``float_weights_sha256`` of its card)."""
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        array = tensor.detach().cpu().contiguous().numpy()
        digest.update(f"{name}:{array.dtype}:{array.shape};".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def pipeline_runners(
    pose_net,
    recognizer,
    precision: Precision = "int8",
    threads: int = 1,
    spin: bool = False,
    weights_dir: str | Path | None = None,
    calibration: tuple | None = None,
    place_segments: str | None = None,
    place_threads: int | None = None,
) -> tuple[PoseRunner, PlaceEncoderRunner]:
    """ONNX runners for the given float models (what :func:`dslam.runtime.stages.build_stages` asks for).

    ``pose_net``: a :class:`~dslam.models.PoseNet`; ``recognizer``: a
    :class:`~dslam.models.PlaceRecognizer` (its encoder runs here, its host part stays with the
    caller). ``fp32``: both are exported as they are (in a temporary folder). ``int8``: the file
    in ``weights_dir`` (default :data:`WEIGHTS_DIR`) is used when its card says it was made from
    these very weights (``float_weights_sha256``); otherwise the model is quantized on the spot,
    its decimal points calibrated on ``calibration`` = ``(pairs (b, 6, H, W), images (b, 3, H, W))``
    float tensors in [0, 1], or by default on 8 seeded random inputs with a warning (timings
    hold, accuracy needs ``dslam quantize``). ``place_segments`` (``"pool"`` or ``"conv"``): the
    place runner is a :class:`dslam.runtime.segments.SegmentedPlaceRunner` of the same graph cut
    there (one session per segment); None: one session. ``place_threads``: intra-op threads of the
    place sessions (default ``threads``).
    """
    from dslam.runtime.segments import load_segmented_place_runner

    _check_precision(precision)
    runners = []
    jobs = (("pose", pose_net, None), ("place", recognizer.encoder, tuple(recognizer.input_size)))
    for kind, model, size in jobs:
        stem = POSE_STEM if kind == "pose" else encoder_file_stem(model.config.name)
        runner_class = PoseRunner if kind == "pose" else PlaceEncoderRunner
        path = (Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR) / onnx_file_name(stem, precision)
        if path.is_file() and _card_of(path).get("float_weights_sha256") == weights_fingerprint(model):
            graph, source = path, str(path)
        else:
            graph = _export_on_the_spot(kind, model, precision, calibration, size)
            source = f"{stem} ({precision}, exported from the given weights)"
        count = threads if kind == "pose" or place_threads is None else place_threads
        if kind == "place" and place_segments is not None:
            runners.append(load_segmented_place_runner(graph, place_segments, precision, count, spin, source))
        else:
            runners.append(runner_class(make_session(graph, count, spin), precision, source, count))
    return runners[0], runners[1]


def _export_on_the_spot(kind: str, model, precision: str, calibration: tuple | None,
                        size: tuple[int, int] | None) -> bytes:
    """ONNX bytes of a float model, or of its fixed-point version calibrated on ``calibration``.

    ``size``: ``(width, height)`` of a place encoder's input (the pose net's is in its config).
    """
    import torch

    from dslam.quant.export import export_fp32_onnx, export_int8_onnx

    if kind == "pose":
        config = model.config
        example = torch.rand(1, config.input_channels, config.height, config.width)
    else:
        example = torch.rand(1, model.config.in_channels, size[1], size[0])
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "model.onnx"
        if precision == "fp32":
            export_fp32_onnx(model, example, path)
        else:
            from dslam.quant.calibrate import calibrate_encoder, calibrate_pose_net
            from dslam.quant.models import QuantEncoder, QuantPoseNet

            if calibration is None:
                warnings.warn(f"int8 {kind} model quantized on the spot with decimal points from random inputs "
                              "(timings are valid, accuracy is not): run `dslam quantize` for calibrated models",
                              stacklevel=3)
                generator = torch.Generator().manual_seed(0)
                batches = [torch.rand((8, *example.shape[1:]), generator=generator)]
            else:
                batches = [calibration[0] if kind == "pose" else calibration[1]]
            if kind == "pose":
                fixed = QuantPoseNet.from_float(model, calibrate_pose_net(model, batches))
            else:
                fixed = QuantEncoder.from_float(model, calibrate_encoder(model, batches))
            export_int8_onnx(fixed, example, path)
        return path.read_bytes()
