"""The inference API the service and the evaluation use.

    inp = Inpainter.load("weights/inpaint.pt")        # or Inpainter.default()
    res = inp(classes, mask)                          # (H, W) uint8, (H, W) bool at 0.2 m
    res.classes, res.obstacle_prob                    # (H, W) uint8, (H, W) float32

The map is pooled to the network's working resolution (``pool_factor``, stored in the weights:
2 for 0.2 m maps and a 0.4 m network; see ``resample``), completed there, and brought back by
nearest upsampling. When the weights carry a fusion (``meta["fusion"]``, written by
``imagine tune-fusion``), the upsampled probabilities are then blended with the nearest
observation of the caller's map (``fusion.fuse_nearest``). Every observed cell of the caller's
map is returned unchanged, every inpaint-mask cell gets a class, cells outside the hull stay 0
(unknown).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from perception.inpainting.calibration import Calibration, load_sidecar
from perception.inpainting.checkpoint import load_export
from perception.inpainting.config import ARCH_NAMES, InpaintConfig
from perception.inpainting.fusion import NearestFusion, fuse_nearest, fused_decision
from perception.inpainting.model import OBSTACLE_CHANNELS, InpaintNet, encode_input_np
from perception.inpainting.resample import pad_to_multiple, pool_map, upsample
from perception.inpainting.runtime import (
    RUNTIMES,
    CompiledNetwork,
    OnnxNetwork,
    ProbsNetwork,
)
from perception.labels import NUM_TRAIN, OBSTACLE_TRAIN
from perception.weights_dir import WEIGHTS_DIR_ENV, weights_file

__all__ = ["Inpainter", "InpaintResult", "default_weights"]


def default_weights() -> Path:
    """The shipped ``inpaint.pt``: in ``$IMAGINE_WEIGHTS_DIR`` when set, else ``weights/`` at
    the repository root (``perception.weights_dir``), resolved at each call."""
    return weights_file("inpaint.pt")


def __getattr__(name: str) -> Path:
    # ``DEFAULT_WEIGHTS`` stays importable, but is computed on access so that it follows
    # IMAGINE_WEIGHTS_DIR rather than freezing the source tree's path at import time.
    if name == "DEFAULT_WEIGHTS":
        return default_weights()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass(frozen=True)
class InpaintResult:
    """A completed map at the caller's resolution.

    classes: (H, W) uint8 train ids: observed cells as given, the mask filled, 0 outside the hull.
    obstacle_prob: (H, W) float32 in [0, 1]: 1 / 0 on observed obstacle / free cells, the
        network's obstacle probability in the mask, NaN outside the hull (unknown).
    probs: (19, H, W) float32 class probabilities (channel k = train id k + 1; observed cells
        one-hot, NaN outside the hull) when asked for, else None.
    """

    classes: np.ndarray
    obstacle_prob: np.ndarray
    probs: np.ndarray | None = None


def _file_version(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:12]


class Inpainter:
    """A loaded inpainting network, callable on one (classes, mask) map at a time."""

    def __init__(
        self,
        model: InpaintNet,
        config: InpaintConfig,
        meta: dict[str, Any] | None = None,
        device: str = "cpu",
        name: str | None = None,
        version: str = "unversioned",
        precision: str = "fp32",
        channels_last: bool = True,
        runtime: str = "torch",
        threads: int | None = None,
    ) -> None:
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
        if runtime != "torch" and precision != "fp32":
            raise ValueError(f"the {runtime} runtime runs fp32 only (precision='fp32')")
        self.device = torch.device(device)
        self.precision = precision
        self.model = model.to(self.device).eval()
        if channels_last and runtime == "torch":
            # Same arithmetic, faster convolutions on CPU (oneDNN prefers NHWC).
            # torch's Module.to overloads omit the memory_format keyword its runtime accepts.
            self.model = self.model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.config = config
        self.meta = dict(meta or {})
        self.name = name or str(self.meta.get("name", ARCH_NAMES[config.arch]))
        self.version = version
        self.pool_factor = int(self.meta.get("pool_factor", 2))
        self.fusion: NearestFusion | None = NearestFusion.from_meta(self.meta)
        """Fine-resolution fusion applied by ``__call__`` (None: off); set None to disable."""
        self.calibration: Calibration | None = Calibration.from_meta(self.meta)
        """Platt scaling of the imagined cells' obstacle probability (``imagine calibrate``;
        None: the network's raw probability); set None to disable."""
        self.runtime = runtime
        self.network: ProbsNetwork | None = None
        """The runtime that replaces the torch network (``perception.inpainting.runtime``);
        None: torch eager."""
        if runtime == "onnx":
            self.network = OnnxNetwork(model, threads=threads, meta=self.meta, version=version)
        elif runtime == "compile":
            self.network = CompiledNetwork(model)

    @classmethod
    def _load_onnx(cls, path: Path, threads: int | None) -> Inpainter:
        """An ONNX export: its graph runs the network; the torch network of the same
        configuration is kept only as the description of the architecture (not run)."""
        network = OnnxNetwork.from_file(path, threads=threads)
        config = network.config
        assert config is not None
        version = network.version
        inp = cls(InpaintNet(config), config, network.meta, version=version, channels_last=False)
        inp.runtime = "onnx"
        inp.network = network
        side = load_sidecar(path, version)
        if side is not None:
            inp.calibration = side
        return inp

    @classmethod
    def load(
        cls,
        path: str | Path,
        device: str = "cpu",
        threads: int | None = None,
        precision: str = "fp32",
        runtime: str = "torch",
    ) -> Inpainter:
        """Load an export or training checkpoint (``torch.load(weights_only=True)``), or an
        ONNX export (``.onnx``, ``imagine export --format onnx``; runs on ONNX Runtime).

        Errors name the file and the first missing, unexpected or mis-shaped key.
        ``threads`` sets ``torch.set_num_threads`` (process-wide) when given, and the ONNX
        runtime's intra-op threads. ``precision`` ``"bf16"`` runs the network under bfloat16
        autocast (about 2.5x faster on CPUs with AMX/AVX512-BF16; class argmax may differ on
        near-ties). ``runtime`` ``"onnx"`` runs the network on ONNX Runtime (exported from the
        checkpoint on first use of each working shape; ``perception.inpainting.runtime``),
        ``"compile"`` through ``torch.compile`` (compiled on first use of each shape; needs a
        C++ compiler).
        """
        path = Path(path)
        if threads is not None:
            torch.set_num_threads(int(threads))
        if path.suffix == ".onnx":
            return cls._load_onnx(path, threads)
        model, config, meta = load_export(path, map_location="cpu")
        assert isinstance(model, InpaintNet)
        version = _file_version(path)
        inp = cls(
            model, config, meta, device=device, version=version, precision=precision,
            runtime=runtime, threads=threads,
        )
        side = load_sidecar(path, version)
        if side is not None:
            inp.calibration = side
        return inp

    @classmethod
    def default(
        cls, device: str = "cpu", threads: int | None = None, precision: str = "fp32",
        runtime: str = "torch",
    ) -> Inpainter:
        """Load the shipped ``inpaint.pt`` (``default_weights()``)."""
        path = default_weights()
        if not path.is_file():
            raise FileNotFoundError(
                f"{path}: shipped inpainting weights not found (set {WEIGHTS_DIR_ENV} to the "
                f"folder holding inpaint.pt, or train with 'imagine train' and copy "
                f"RUN_DIR/inpaint.pt there)"
            )
        return cls.load(
            path, device=device, threads=threads, precision=precision, runtime=runtime
        )

    @torch.inference_mode()
    def predict_working(
        self, classes: np.ndarray, mask: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """At the working resolution: (h, w) uint8 + (h, w) bool (h, w divisible by
        ``config.multiple``) -> (completed (h, w) uint8, probs (19, h, w) float32).

        Observed cells keep their class and get one-hot probabilities.
        """
        if self.network is not None:
            probs = self.network(encode_input_np(classes, mask, self.config.prior))
        else:
            c = torch.from_numpy(classes.astype(np.int64))[None].to(self.device)
            m = torch.from_numpy(mask.astype(bool))[None].to(self.device)
            with torch.autocast(
                self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"
            ):
                logits = self.model(c, m).refined
            probs = torch.softmax(logits.float(), dim=1)[0].cpu().numpy()
        known = classes > 0
        hole = mask & ~known
        out = classes.astype(np.uint8).copy()
        out[hole] = (probs[:, hole].argmax(0) + 1).astype(np.uint8)
        # In place: a runtime's output is this call's own array (torch's .numpy() shares the
        # softmax tensor made above); one-hot on the observed cells.
        probs = np.ascontiguousarray(probs)
        kr, kc = np.nonzero(known)
        probs[:, kr, kc] = 0.0
        probs[classes[known].astype(np.intp) - 1, kr, kc] = 1.0
        return out, probs

    def __call__(
        self,
        classes: np.ndarray,
        mask: np.ndarray,
        return_probs: bool = False,
        pool_factor: int | None = None,
    ) -> InpaintResult:
        """Complete one map.

        Args:
            classes: (H, W) uint8 train ids (0 = unknown), at the resolution the weights were
                trained for before pooling (0.2 m for the shipped weights).
            mask: (H, W) bool, unknown cells to fill (inside the hull).
            return_probs: also return (19, H, W) class probabilities.
            pool_factor: override the stored pooling factor (1 = run at the given resolution).
        """
        classes = np.asarray(classes)
        mask = np.asarray(mask)
        if classes.ndim != 2:
            raise ValueError(f"classes must be a 2-D (H, W) grid, got shape {classes.shape}")
        if mask.shape != classes.shape:
            raise ValueError(f"mask shape {mask.shape} != classes shape {classes.shape}")
        if classes.dtype.kind not in "iu" or (classes.size and classes.max() >= NUM_TRAIN):
            raise ValueError(f"classes must be integer train ids 0..{NUM_TRAIN - 1}")
        if classes.size and classes.min() < 0:
            raise ValueError("classes must be integer train ids >= 0")
        classes = classes.astype(np.uint8)
        mask = mask.astype(bool)
        k = self.pool_factor if pool_factor is None else int(pool_factor)
        if k < 1:
            raise ValueError(f"pool factor must be >= 1, got {k}")
        h, w = classes.shape
        pc, pm = pad_to_multiple(classes, mask, k * self.config.multiple)
        cc, cm = pool_map(pc, pm, k, class_rule=self.config.pool)
        done_c, probs_c = self.predict_working(cc, cm)
        known = classes > 0
        hole = mask & ~known
        outside = ~known & ~hole
        probs = None
        if return_probs:
            probs = upsample(probs_c, k)[:, :h, :w].astype(np.float32, copy=True)
            kr, kc = np.nonzero(known)
            probs[:, known] = 0.0
            probs[classes[known].astype(np.intp) - 1, kr, kc] = 1.0
            if self.fusion is not None:
                probs = fuse_nearest(probs, classes, hole, self.fusion)
        if self.fusion is not None:
            # the same decision as the argmax of fuse_nearest, without the (19, H, W) blend
            filled, obst = fused_decision(
                probs_c, k, classes, hole, self.fusion, OBSTACLE_CHANNELS.numpy()
            )
        else:
            filled = upsample(done_c, k)[:h, :w]
            obst_c = np.clip(probs_c[OBSTACLE_CHANNELS.numpy()].sum(0), 0.0, 1.0)
            obst = upsample(obst_c.astype(np.float32), k)[:h, :w]
        out = np.where(known, classes, np.where(hole, filled, 0)).astype(np.uint8)
        obst = np.clip(obst, 0.0, 1.0).astype(np.float32, copy=True)
        if self.calibration is not None:
            obst[hole] = self.calibration.apply(obst[hole])
        obst[known] = OBSTACLE_TRAIN[classes[known]].astype(np.float32)
        obst[outside] = np.nan
        if probs is not None:
            probs[:, outside] = np.nan
        return InpaintResult(classes=out, obstacle_prob=obst, probs=probs)
