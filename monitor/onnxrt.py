"""ONNX Runtime for frozen torch modules: the encoder backbone (and, where it pays, F_θ).

Why a second runtime: on this 2-core CPU ONNX Runtime runs the fused EfficientNet-Lite0 faster
than PyTorch, and under load it degrades gracefully where PyTorch's thread pool collapses
(docs/benchmark.md, "Implementation choices"). The torch module stays the reference: the
graph is exported *from* it, so the same weights give the same features (tested: latents to
1e-4) and nothing about an encoder's spec, weights or caches changes.

- **Export**: ``torch.onnx.export`` with the TorchScript exporter (``dynamo=False``, opset 17,
  a dynamic batch axis) — it works offline and needs only the ``onnx`` package, where the
  default dynamo exporter needs ``onnxscript`` too. The graph is exported **in memory** at first
  use (≈1–2 s per process) and never written to disk: a cache file keyed by weights, variant and
  versions would save that second but could go stale, be half-written by a crashed worker or
  sit in a read-only install, and a process that runs the monitor pays far more than a second to
  import torch and load the checkpoint anyway.
- **Threads**: a session's ``intra_op_num_threads`` is ``torch.get_num_threads()`` at the time
  of the call — the one thread setting every command already applies (``--threads`` /
  ``PATCHMON_THREADS``, and 1 in benchmark workers) — with one session per thread count, so a
  later ``torch.set_num_threads`` is honoured. Sequential execution, one inter-op thread.
- **Spinning** is off: ORT's pool threads otherwise busy-wait between operators, which on two
  shared cores takes CPU from the simulator and the web app beside the monitor.
"""

from __future__ import annotations

import io
import threading
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from patchmon.errors import PatchmonError

RUNTIMES = ("onnx", "torch")
"""The runtimes an exported module can run on: ``onnx`` (ONNX Runtime), ``torch`` (PyTorch)."""
OPSET = 17
ORT_VERSION_PIN = "onnxruntime==1.32.0"
ONNX_VERSION_PIN = "onnx==1.23.2"


_EXPORT_LOCK = threading.Lock()


class OnnxRuntimeError(PatchmonError, RuntimeError):
    """ONNX Runtime (or the ``onnx`` package its exporter needs) is missing, or a runtime name is
    unknown."""


def check_runtime(runtime: str) -> str:
    """``runtime`` if it is one of :data:`RUNTIMES` and, for ``"onnx"``, importable; else a
    :class:`OnnxRuntimeError` that names the fix. The torch path is used only when asked for."""
    if runtime not in RUNTIMES:
        raise OnnxRuntimeError(
            f"unknown runtime {runtime!r}; choose one of {', '.join(RUNTIMES)} "
            "(PATCHMON_ENCODER_RUNTIME)"
        )
    if runtime == "onnx":
        _ort()
        try:
            import onnx  # noqa: F401  (the TorchScript exporter serialises through it)
        except ImportError:
            raise OnnxRuntimeError(
                f"the ONNX exporter needs the onnx package: pip install {ONNX_VERSION_PIN} "
                "(or set PATCHMON_ENCODER_RUNTIME=torch to run the slower PyTorch path)"
            ) from None
    return runtime


def _ort() -> Any:
    try:
        import onnxruntime
    except ImportError:
        raise OnnxRuntimeError(
            f"the ONNX Runtime backend needs onnxruntime: pip install {ORT_VERSION_PIN} "
            "(or set PATCHMON_ENCODER_RUNTIME=torch to run the slower PyTorch path)"
        ) from None
    return onnxruntime


def export_onnx(
    module: nn.Module,
    example: Sequence[torch.Tensor],
    input_names: Sequence[str],
    output_names: Sequence[str],
) -> bytes:
    """The ONNX bytes of ``module`` traced on ``example`` (batch axis 0 left dynamic)."""
    buf = io.BytesIO()
    axes = {n: {0: "batch"} for n in (*input_names, *output_names)}
    # the exporter keeps process-global state: one export at a time (two lanes of a tick
    # export their arms' F_θ on first use)
    with _EXPORT_LOCK, warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
        # the exporter's deprecation and constant-folding notes are not the user's concern
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            tuple(example),
            buf,
            dynamo=False,
            opset_version=OPSET,
            input_names=list(input_names),
            output_names=list(output_names),
            dynamic_axes=axes,
            do_constant_folding=True,
        )
    return buf.getvalue()


def session_options(threads: int) -> Any:
    """ORT session options for ``threads`` intra-op threads (sequential, no spinning)."""
    ort = _ort()
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3  # errors only: the optimiser's notes are noise
    return so


class OrtModule:
    """A frozen torch module run by ONNX Runtime: exported on the first :meth:`run`, then one
    session per thread count (``torch.get_num_threads()`` at the call). Thread-safe."""

    def __init__(
        self,
        build: Callable[[], tuple[nn.Module, Sequence[torch.Tensor]]],
        input_names: Sequence[str],
        output_names: Sequence[str],
    ) -> None:
        self._build: Callable[[], tuple[nn.Module, Sequence[torch.Tensor]]] | None = build
        self.input_names = tuple(input_names)
        self.output_names = tuple(output_names)
        self._bytes: bytes | None = None
        self._sessions: dict[int, Any] = {}
        self._lock = threading.Lock()

    def __getstate__(self) -> dict[str, Any]:
        """A copy keeps the exported graph (or how to build it), not the sessions (rebuilt on
        use) nor the lock."""
        return {
            "build": self._build,
            "bytes": self._bytes,
            "in": self.input_names,
            "out": self.output_names,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._build = state["build"]
        self._bytes = state["bytes"]
        self.input_names, self.output_names = state["in"], state["out"]
        self._sessions = {}
        self._lock = threading.Lock()

    def session(self, threads: int | None = None) -> Any:
        """The ORT session for ``threads`` intra-op threads (default: torch's current count)."""
        n = int(threads if threads is not None else torch.get_num_threads())
        sess = self._sessions.get(n)
        if sess is not None:
            return sess
        with self._lock:
            if n not in self._sessions:
                if self._bytes is None:
                    with torch.inference_mode(False):  # trace on ordinary tensors
                        module, example = self._build()
                    self._bytes = export_onnx(module, example, self.input_names, self.output_names)
                    self._build = None  # the graph holds the weights now
                self._sessions[n] = _ort().InferenceSession(
                    self._bytes, session_options(n), providers=["CPUExecutionProvider"]
                )
            return self._sessions[n]

    def run(
        self, *inputs: npt.NDArray[np.float32], threads: int | None = None
    ) -> list[npt.NDArray[np.float32]]:
        """Outputs (in ``output_names`` order) for float32 ``inputs`` (in ``input_names``
        order), on the session of ``threads`` intra-op threads (default: torch's count). The
        call releases the GIL: two Python threads can run two one-thread sessions at once."""
        feeds = {
            n: np.ascontiguousarray(x, dtype=np.float32)
            for n, x in zip(self.input_names, inputs, strict=True)
        }
        return self.session(threads).run(None, feeds)


__all__ = [
    "ONNX_VERSION_PIN",
    "OPSET",
    "ORT_VERSION_PIN",
    "RUNTIMES",
    "OnnxRuntimeError",
    "OrtModule",
    "check_runtime",
    "export_onnx",
    "session_options",
]
