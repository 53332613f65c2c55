"""ONNX Runtime sessions on the CPU: :func:`make_session` and its :func:`session_options`.

A top-level module of its own, below everything that runs ONNX models: the runtime's runners
(:mod:`dslam.runtime.models`), the depth net of the direct refinement (:mod:`dslam.vo.direct`)
and the quantization checks (:mod:`dslam.quant`) all make their sessions here, so inference
code does not import :mod:`dslam.runtime` for it. It is not in :mod:`dslam.models` because
importing that package loads torch and the nets, which a session does not need (the runtime's
runners import no torch).

Each session runs one model at a time with ``threads`` intra-op threads and one inter-op thread
(sequential execution); idle pool threads spin only with ``spin=True`` (see the *Threads*
section of :mod:`dslam.runtime.models`).
"""
from __future__ import annotations

from pathlib import Path

__all__ = ["make_session", "session_options"]


def session_options(threads: int = 1, spin: bool = False):
    """``onnxruntime.SessionOptions``: ``threads`` intra-op, 1 inter-op, sequential, all graph
    optimisations, pool threads spinning only with ``spin``."""
    import onnxruntime as ort

    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    options.add_session_config_entry("session.inter_op.allow_spinning", "0")
    options.log_severity_level = 3  # errors only
    return options


def make_session(model: str | Path | bytes, threads: int = 1, spin: bool = False):
    """An ``onnxruntime.InferenceSession`` on the CPU for an ONNX file (or its bytes)."""
    import onnxruntime as ort

    if not isinstance(model, bytes):
        model = Path(model)
        if not model.is_file():
            raise FileNotFoundError(f"ONNX model not found: {model}")
        model = str(model)
    try:
        return ort.InferenceSession(model, session_options(threads, spin), providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime raises its own exception types for unreadable graphs
        where = model if isinstance(model, str) else "the given ONNX bytes"
        raise ValueError(f"{where}: ONNX Runtime cannot load it ({type(err).__name__}: {err})") from None
