"""Inference runtimes for the inpainting network: torch (eager), ONNX Runtime or
``torch.compile``.

The network is the only part of ``Inpainter`` that a runtime replaces: encoding (one-hot, the
nearest-observed prior, which needs scipy), pooling, fusion and calibration stay in numpy
around it. A runtime maps an encoded input ``x`` (1, C, h, w) float32 at the working
resolution to class probabilities (19, h, w) float32 (softmax of the refined logits).

ONNX: ``export_onnx`` traces ``InpaintNet.forward_encoded`` + softmax at one working shape
(the contextual attention's reshapes are shape-specific, so the graph is exported per shape)
and stores what ``Inpainter`` needs to rebuild itself in the model's metadata
(``imagine.config``, ``imagine.meta``, ``imagine.version``: the export is self-contained, and
``imagine.version`` is the source weights' version, so their calibration sidecar still
applies). ``OnnxNetwork`` runs such graphs with the CPU execution provider, all graph
optimisations on, ``threads`` intra-op threads; built from a torch model it exports a graph for
each new working shape on first use (a few seconds), built from a file it serves only the
file's shape. Needs the ``onnx`` extra (``pip install onnxruntime``).

Compile: ``CompiledNetwork`` runs ``torch.compile`` (inductor, static shapes: one compiled graph
per working shape, built on first use, 15-30 s on 2 cores) of the same head, channels_last. It
generates and builds C++ kernels, so it needs a C++ compiler on the machine (``g++`` or
``$CXX``; not in the slim Docker image) and says so when none is found.

Architectures (``InpaintConfig.arch``): all three export through the TorchScript exporter at
opset ``ONNX_OPSET``. ``lama``'s FFTs (``torch.fft.rfft2`` / ``irfft2``) have no TorchScript
symbolic (``aten::fft_rfft2`` is unsupported); its export computes them as products with
the DFT matrices of the traced shape instead (``ffc.use_matmul_dft``: the same function, to
1e-6). The dynamo exporter would take the FFTs (ONNX ``DFT``, opset 18, needs onnxscript),
but its export took 80 s against 8 s and its graph ran slower on ONNX Runtime (558 against
345 ms for the 128 x 128 lama network, 1 thread, docs/BENCHMARKS.md).
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from perception.atomic import atomic_write_bytes
from perception.inpainting.config import InpaintConfig
from perception.inpainting.ffc import use_matmul_dft
from perception.inpainting.model import InpaintNet

__all__ = [
    "RUNTIMES",
    "ONNX_OPSET",
    "ProbsNetwork",
    "export_onnx",
    "write_onnx",
    "read_onnx_metadata",
    "OnnxNetwork",
    "CompiledNetwork",
]

RUNTIMES = ("torch", "onnx", "compile")
ONNX_OPSET = 17

ProbsNetwork = Callable[[np.ndarray], np.ndarray]
"""(1, C, h, w) float32 encoded input -> (19, h, w) float32 class probabilities."""


class _ProbsHead(torch.nn.Module):
    """``forward_encoded`` + softmax over classes: what a runtime computes."""

    def __init__(self, net: InpaintNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.net.forward_encoded(x).refined, dim=1)


def _import_onnxruntime() -> Any:
    try:
        import onnxruntime
    except ImportError as exc:
        raise ImportError(
            "the onnx runtime needs onnxruntime: pip install 'planning-by-imagining[onnx]' "
            "(or pip install onnxruntime)"
        ) from exc
    return onnxruntime


def export_onnx(
    model: InpaintNet,
    shape: tuple[int, int],
    meta: dict[str, Any] | None = None,
    version: str = "unversioned",
) -> bytes:
    """The network at working shape ``shape`` (h, w), cells, as an ONNX model (bytes).

    Input ``x`` (1, config.in_channels, h, w) float32, output ``probs`` (1, 19, h, w). The
    metadata carries ``config``, ``meta`` and ``version`` (see the module docstring).
    """
    h, w = shape
    m = model.config.multiple
    if h % m or w % m:
        raise ValueError(f"working shape {h}x{w}: rows and cols must be divisible by {m}")
    # Trace a contiguous fp32 copy: the caller's model may be channels-last or on a GPU.
    net = InpaintNet(model.config)
    net.load_state_dict({k: v.detach().cpu() for k, v in model.state_dict().items()})
    use_matmul_dft(net)  # lama: FFTs as DFT-matrix products (module docstring); else no-op
    head = _ProbsHead(net.eval())
    x = torch.zeros((1, model.config.in_channels, h, w), dtype=torch.float32)
    buf = io.BytesIO()
    import warnings

    with warnings.catch_warnings():
        # The tracer warns about the shape checks it freezes: the graph is per shape by design.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            head, (x,),
            buf,  # type: ignore[arg-type]  # stub says path; the exporter also takes a file-like
            input_names=["x"], output_names=["probs"],
            opset_version=ONNX_OPSET, dynamo=False,
        )
    return _with_metadata(buf.getvalue(), {
        "imagine.config": json.dumps(model.config.to_dict()),
        "imagine.meta": json.dumps(meta or {}),
        "imagine.version": version,
        "imagine.shape": f"{h}x{w}",
    })


def _with_metadata(model_bytes: bytes, props: dict[str, str]) -> bytes:
    try:
        import onnx
    except ImportError:
        return model_bytes  # onnxruntime alone can run it; the metadata needs the onnx package
    proto = onnx.load_from_string(model_bytes)
    for k, v in props.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    return proto.SerializeToString()


def write_onnx(path: str | Path, data: bytes) -> Path:
    """Write an exported model atomically (temp file, then rename)."""
    path = Path(path)
    atomic_write_bytes(path, data)
    return path


def _open_session(path: Path, options: Any = None) -> Any:
    ort = _import_onnxruntime()
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise ValueError(f"{path}: not a readable ONNX model ({exc})") from None


def _session_metadata(
    sess: Any, path: Path
) -> tuple[InpaintConfig, dict[str, Any], str, tuple[int, int]]:
    props = sess.get_modelmeta().custom_metadata_map
    try:
        config = InpaintConfig.from_dict(json.loads(props["imagine.config"]))
        meta = json.loads(props["imagine.meta"])
        version = props["imagine.version"]
        h, w = (int(v) for v in props["imagine.shape"].split("x"))
    except (KeyError, ValueError) as exc:
        raise ValueError(
            f"{path}: no inpainting metadata ({exc}); export with 'imagine export --format onnx'"
        ) from None
    return config, meta, version, (h, w)


def read_onnx_metadata(
    path: str | Path,
) -> tuple[InpaintConfig, dict[str, Any], str, tuple[int, int]]:
    """An export's (config, meta, version, working shape (h, w)); ValueError naming the file
    when it is not one of this project's exports."""
    path = Path(path)
    return _session_metadata(_open_session(path), path)


class OnnxNetwork:
    """ONNX Runtime sessions of one network, one per working shape (see the module docstring).

    ``model``: a torch network to export shapes from on demand; or ``sessions`` loaded from
    files. ``threads``: intra-op threads (None: ONNX Runtime's default, one per core).
    """

    def __init__(
        self,
        model: InpaintNet | None = None,
        threads: int | None = None,
        meta: dict[str, Any] | None = None,
        version: str = "unversioned",
    ) -> None:
        self._ort = _import_onnxruntime()
        self.model = model
        self.threads = threads
        self.meta = meta
        self.version = version
        self.sessions: dict[tuple[int, int], Any] = {}
        self.config: InpaintConfig | None = model.config if model is not None else None

    def _options(self) -> Any:
        so = self._ort.SessionOptions()
        so.graph_optimization_level = self._ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.inter_op_num_threads = 1
        if self.threads is not None:
            so.intra_op_num_threads = int(self.threads)
        return so

    def add(self, shape: tuple[int, int], model_bytes_or_path: bytes | str | Path) -> None:
        """Open a session for working shape ``shape`` (h, w)."""
        src = model_bytes_or_path
        src = str(src) if isinstance(src, Path) else src
        h, w = shape
        self.sessions[(h, w)] = self._ort.InferenceSession(
            src, self._options(), providers=["CPUExecutionProvider"]
        )

    @classmethod
    def from_file(cls, path: str | Path, threads: int | None = None) -> OnnxNetwork:
        path = Path(path)
        net = cls(None, threads=threads)
        sess = _open_session(path, net._options())  # one session: metadata and inference
        net.config, net.meta, net.version, shape = _session_metadata(sess, path)
        net.sessions[shape] = sess
        return net

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(1, C, h, w) float32 -> (19, h, w) float32 class probabilities."""
        shape = (int(x.shape[-2]), int(x.shape[-1]))
        sess = self.sessions.get(shape)
        if sess is None:
            if self.model is None:
                have = ", ".join(f"{h}x{w}" for h, w in self.sessions)
                raise ValueError(
                    f"this ONNX export runs working grids of {have} cells, not "
                    f"{shape[0]}x{shape[1]}; export one for that size (imagine export)"
                )
            self.add(shape, export_onnx(self.model, shape, self.meta, self.version))
            sess = self.sessions[shape]
        (probs,) = sess.run(None, {"x": np.ascontiguousarray(x, dtype=np.float32)})
        return probs[0]


class CompiledNetwork:
    """``torch.compile`` of the network + softmax (module docstring): callable (1, C, h, w)
    float32 -> (19, h, w) float32, like ``OnnxNetwork``."""

    def __init__(self, model: InpaintNet) -> None:
        import os
        import shutil

        cxx = os.environ.get("CXX", "g++")
        if shutil.which(cxx) is None and shutil.which("c++") is None:
            raise RuntimeError(
                f"the compile runtime needs a C++ compiler for torch.compile ({cxx!r} not found); "
                "install g++ or use --runtime onnx"
            )
        net = InpaintNet(model.config)
        net.load_state_dict({k: v.detach().cpu() for k, v in model.state_dict().items()})
        head = _ProbsHead(net.eval()).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self._fn: Any = torch.compile(head, dynamic=False)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(1, C, h, w) float32 -> (19, h, w) float32 class probabilities."""
        t = torch.from_numpy(np.ascontiguousarray(x, np.float32))
        with torch.inference_mode():
            out = self._fn(t.contiguous(memory_format=torch.channels_last))
        return out[0].float().contiguous().numpy()
