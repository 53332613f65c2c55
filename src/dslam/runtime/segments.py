"""A long place CNN as a chain of accelerator jobs: the encoder's ONNX graph cut into segments.

One VGG-16 job holds the accelerator for several frame periods; the pose jobs that arrive meanwhile
wait, and the frames behind them are late. Cut into segments, each its own ONNX Runtime session,
the encoder becomes a chain of shorter jobs, and the accelerator runs the waiting pose jobs
between them (:mod:`dslam.runtime.pipeline`; eq. 3 of :mod:`dslam.runtime.schedule` then uses the
longest segment, ``T0s``, instead of ``T0``).

Where the graph is cut
----------------------
The encoders are chains (:class:`dslam.models.encoders.ConvEncoder`): convolutions with ReLU,
2x2 max-pools between stages. ``at="pool"`` cuts in front of every max-pool, ``at="conv"`` in
front of every convolution but the first (and of every pool). A cut goes on the tensor that enters
the pool or convolution, walked back through ``DequantizeLinear`` and ``MaxPool`` nodes: in the
int8 (QCDQ) graphs that is the 8-bit activation itself (the output of a ``QuantizeLinear`` or of its
``Clip``), so each later segment starts with the same ``DequantizeLinear -> MaxPool -> Conv``
nodes as the whole graph (ONNX Runtime fuses them the same way) and only 8-bit values cross a cut;
in float graphs it is the ReLU's output. Every node keeps its place, so running the segments one
after the other computes exactly what the whole graph computes (the tests check it).

Example::

    runner = load_segmented_place_runner(onnx_bytes, at="pool", precision="int8")
    x = images                       # (1, 3, H, W) float32 in [0, 1]
    for segment in runner.segments:  # what the accelerator runs as separate jobs
        x = segment(x)
    features = x                     # == runner(images): (1, D, h, w)
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np

from dslam.onnx_session import make_session

__all__ = ["CUTS", "SegmentedPlaceRunner", "cut_points", "load_segmented_place_runner", "split_model"]

Cut = Literal["pool", "conv"]
#: Where :func:`cut_points` may cut (module docstring).
CUTS = ("pool", "conv")

# nodes a cut is moved back through: the 8-bit tensor before a dequantization, the input of a pool
_WALK_BACK = ("DequantizeLinear", "MaxPool")


def _load(model) -> "onnx.ModelProto":  # noqa: F821 - onnx is imported lazily
    import onnx

    if isinstance(model, onnx.ModelProto):
        return model
    if isinstance(model, bytes):
        return onnx.load_from_string(model)
    return onnx.load(str(model))


def cut_points(model, at: Cut = "pool") -> list[str]:
    """Names of the tensors where the encoder graph ``model`` is cut (module docstring), in graph order.

    ``model``: an ``onnx.ModelProto``, ONNX bytes or a path. Raises ``ValueError`` for an unknown
    ``at`` or a graph that is not a chain at a cut (a cut tensor used by more than one node).
    """
    if at not in CUTS:
        raise ValueError(f"cut_points: at must be one of {CUTS}, got {at!r}")
    graph = _load(model).graph
    producer = {output: node for node in graph.node for output in node.output}
    consumers: dict[str, int] = {}
    for node in graph.node:
        for name in node.input:
            consumers[name] = consumers.get(name, 0) + 1
    graph_inputs = {value.name for value in graph.input}
    kinds = ("MaxPool",) if at == "pool" else ("MaxPool", "Conv")
    cuts: list[str] = []
    first_conv_seen = False
    for node in graph.node:
        if node.op_type not in kinds:
            continue
        if node.op_type == "Conv" and not first_conv_seen:
            first_conv_seen = True
            continue
        tensor = node.input[0]
        while tensor in producer and producer[tensor].op_type in _WALK_BACK:
            tensor = producer[tensor].input[0]
        if tensor in graph_inputs or tensor in cuts:
            continue
        if consumers.get(tensor, 0) != 1:
            raise ValueError(f"cut_points: tensor {tensor!r} feeds {consumers.get(tensor, 0)} nodes; "
                             "the encoder graph must be a chain where it is cut")
        cuts.append(tensor)
    return cuts


def split_model(model, cuts: list[str], channels_last: bool = True) -> list[bytes]:
    """``model`` as ``len(cuts) + 1`` ONNX graphs (bytes), segment ``k`` from cut ``k - 1`` (or the
    graph's input) to cut ``k`` (or the graph's output), each with its own share of the weights.

    ``channels_last``: the tensors that cross a cut are passed as ``(B, H, W, C)``: each segment
    ends with a ``Transpose`` to that layout and the next one begins with the inverse. ONNX
    Runtime runs the int8 convolutions in that layout anyway and cancels the pair against the
    transposes it inserts itself, so no segment converts its input and output; with plain
    ``(B, C, H, W)`` cuts each segment paid two layout conversions (VGG-16 int8 cut at its pools:
    about 15 % more than the whole graph, measured).
    """
    from onnx import helper
    from onnx.shape_inference import infer_shapes
    from onnx.utils import Extractor

    model = _load(model)
    graph = model.graph
    if len(graph.input) != 1 or len(graph.output) != 1:
        raise ValueError(f"split_model: expected one input and one output, got {len(graph.input)} and {len(graph.output)}")
    ends = [graph.input[0].name, *cuts, graph.output[0].name]
    extractor = Extractor(infer_shapes(model))  # the cut tensors' types and shapes
    segments = []
    for index, (start, end) in enumerate(zip(ends[:-1], ends[1:])):
        segment = extractor.extract_model([start], [end])
        if not segment.graph.node:
            raise ValueError(f"split_model: no node between {start!r} and {end!r}")
        if channels_last and index > 0:  # the input arrives as (B, H, W, C)
            value = segment.graph.input[0]
            _permute_shape(value, (0, 2, 3, 1))
            value.name = f"{start}.nhwc"
            segment.graph.node.insert(0, helper.make_node("Transpose", [value.name], [start], perm=[0, 3, 1, 2],
                                                          name=f"{start}.to_nchw"))
        if channels_last and index < len(ends) - 2:  # the output leaves as (B, H, W, C)
            value = segment.graph.output[0]
            _permute_shape(value, (0, 2, 3, 1))
            value.name = f"{end}.nhwc"
            segment.graph.node.append(helper.make_node("Transpose", [end], [value.name], perm=[0, 2, 3, 1],
                                                       name=f"{end}.to_nhwc"))
        segments.append(segment.SerializeToString())
    return segments


def _permute_shape(value, perm: tuple[int, ...]) -> None:
    """Permute the dimensions of a 4-D ``ValueInfoProto`` in place (unknown shapes stay unknown)."""
    dims = value.type.tensor_type.shape.dim
    if len(dims) != len(perm):
        return
    copies = [type(dims[0])() for _ in perm]
    for target, source in zip(copies, perm):
        target.CopyFrom(dims[source])
    del dims[:]
    dims.extend(copies)


class SegmentedPlaceRunner:
    """A place encoder as a chain of ONNX Runtime sessions (module docstring).

    ``runner(images)`` takes what :class:`dslam.runtime.models.PlaceEncoderRunner` takes (uint8
    ``(H, W, 3)`` / ``(B, H, W, 3)`` RGB, or float32 ``(B, 3, H, W)`` in [0, 1]) and returns the same
    ``(D, h, w)`` / ``(B, D, h, w)`` features; :attr:`segments` are the chain's steps, each a
    callable on numpy arrays (the first takes ``(B, 3, H, W)`` float32, the last returns the
    features), for an accelerator that runs them as separate jobs. ``cuts``: the tensor names.
    """

    def __init__(self, sessions: list, cuts: list[str], precision: str, source: str, threads: int) -> None:
        from dslam.runtime.models import PlaceEncoderRunner

        if not sessions:
            raise ValueError("SegmentedPlaceRunner: no segments")
        # the first session's input is the encoder's: the whole runner's input checks are those of a
        # plain runner on that session
        self._head = PlaceEncoderRunner(sessions[0], precision, source, threads)
        self.sessions = list(sessions)
        self.cuts = list(cuts)
        self.precision = precision
        self.source = source
        self.threads = threads
        self.segments: tuple[Callable[[np.ndarray], np.ndarray], ...] = tuple(
            self._segment(index, session) for index, session in enumerate(self.sessions))

    @property
    def input_size(self) -> tuple[int, int]:
        """``(width, height)`` the images must have."""
        return self._head.input_size

    def _segment(self, index: int, session) -> Callable[[np.ndarray], np.ndarray]:
        input_name = session.get_inputs()[0].name
        output_name = session.get_outputs()[0].name
        head = self._head

        def run(value: np.ndarray) -> np.ndarray:
            if index == 0:
                value = np.ascontiguousarray(value, dtype=np.float32)
                expected = (head.input_channels, head.height, head.width)
                if value.ndim != 4 or value.shape[1:] != expected:
                    raise ValueError(f"{head.source}: input must have shape (B, {', '.join(map(str, expected))}), "
                                     f"got {value.shape}")
            return session.run([output_name], {input_name: value})[0]

        run.__name__ = f"place_segment_{index}"
        return run

    def __call__(self, images: np.ndarray) -> np.ndarray:
        batch, batched = self._head._to_nchw(images, self._head.input_channels)
        value = batch
        for segment in self.segments:
            value = segment(value)
        return value if batched else value[0]


def load_segmented_place_runner(model: str | Path | bytes, at: Cut = "pool", precision: str = "int8",
                                threads: int = 1, spin: bool = False, source: str | None = None,
                                channels_last: bool = True) -> SegmentedPlaceRunner:
    """A :class:`SegmentedPlaceRunner` for an encoder's ONNX file or bytes, cut ``at`` its pools or
    convolutions (:func:`cut_points`), one session per segment with ``threads`` intra-op threads;
    ``channels_last``: the layout of the tensors between segments (:func:`split_model`)."""
    graph = _load(model)
    cuts = cut_points(graph, at)
    sessions = [make_session(segment, threads, spin) for segment in split_model(graph, cuts, channels_last)]
    if source is None:
        source = str(model) if not isinstance(model, bytes) else "the given ONNX bytes"
    return SegmentedPlaceRunner(sessions, cuts, precision, f"{source} ({len(sessions)} segments at {at})", threads)
