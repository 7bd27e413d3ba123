"""Load the service's models once at start-up (``load_models``) and warm them up.

An explicitly configured checkpoint that fails to load is an error (the service must not run
with something other than what it was told to use). The shipped default checkpoints may be
absent in a fresh checkout: then the service runs without that model and says so in /readyz
and /version; without the inpainter it answers ``unknown=inpaint`` with a 503 naming the
missing file, without the segmenter images sent without labels get a 422 asking for labels.
"""

from __future__ import annotations

import logging

import numpy as np

from perception.grid import GridSpec
from perception.pipeline import DisparitySource
from perception.segmentation.segmenter import (
    Segmenter,
    SegmenterLike,
    default_segmenter,
    default_segmenter_weights,
)
from perception.stereo.sgbm import SgbmConfig
from planning.pipeline import Models
from service.settings import ServiceSettings

__all__ = ["load_models", "warm_up", "load_inpainter", "load_segmenter", "load_stereo"]

log = logging.getLogger("service")


def load_inpainter(settings: ServiceSettings) -> tuple[object | None, str | None]:
    """(inpainter, None) or (None, why it is missing). Raises if a required one fails."""
    try:
        from perception.inpainting.infer import Inpainter
    except ImportError as exc:
        if settings.weights is not None or settings.require_weights:
            raise RuntimeError(f"the inpainting package cannot be imported: {exc}") from exc
        return None, f"inpainting package unavailable: {exc}"
    threads = settings.torch_threads if settings.runtime == "onnx" else None
    if settings.weights is not None:
        inp = Inpainter.load(
            settings.weights, settings.device, threads=threads, runtime=settings.runtime
        )
        return inp, None
    try:
        return Inpainter.default(settings.device, threads=threads, runtime=settings.runtime), None
    except FileNotFoundError as exc:
        if settings.require_weights:
            raise
        return None, str(exc)


def load_segmenter(settings: ServiceSettings) -> tuple[SegmenterLike | None, str | None]:
    """(``Segmenter``, None) or (None, why not). ``seg_weights`` None: the shipped
    segmenter.pt of the weights folder (``$IMAGINE_WEIGHTS_DIR`` or ``weights/``) when present.
    Backbone, label space and input scale come from the checkpoint (``Segmenter.load``). Raises if an explicitly configured one fails to load."""
    if not settings.segmenter:
        return None, "segmentation disabled (--no-segmenter)"
    if settings.seg_weights is not None:
        return Segmenter.load(settings.seg_weights, device=settings.device), None
    default = default_segmenter_weights()  # follows IMAGINE_WEIGHTS_DIR at start-up time
    if not default.is_file():
        return None, f"{default} not found and no --seg-weights given"
    return default_segmenter(settings.device), None


def load_stereo(
    settings: ServiceSettings | None = None,
) -> tuple[DisparitySource | None, str | None]:
    """How disparity is computed (``perception.pipeline.stereo_disparity``): SGBM with the
    tuned ``SgbmConfig`` defaults, or PSMNet from ``settings.psmnet`` (``stereo="psmnet"``).

    A PSMNet checkpoint that is not there leaves stereo unavailable (stereo requests get a
    503 naming the file); one that is there but does not load is an error at start-up."""
    if settings is None or settings.stereo == "sgbm":
        return SgbmConfig(), None
    if settings.psmnet is None:
        return None, "stereo=psmnet needs a checkpoint (imagine serve --psmnet CKPT)"
    if not settings.psmnet.is_file():
        return None, f"PSMNet checkpoint {settings.psmnet} not found"
    from perception.stereo.psmnet import load_psmnet

    model = load_psmnet(settings.psmnet, maxdisp=settings.psmnet_maxdisp,
                        align_corners=settings.psmnet_align_corners, device=settings.device)
    return model, None


def load_models(settings: ServiceSettings) -> Models:
    """Everything the pipeline needs, loaded once."""
    models = Models()
    models.inpainter, models.inpainter_error = load_inpainter(settings)
    models.segmenter, models.segmenter_error = load_segmenter(settings)
    models.stereo, models.stereo_error = load_stereo(settings)
    models.geometry = settings.geometry
    models.stereo_mask = settings.stereo_mask
    from perception.stereo.confidence import confidence_mode

    models.stereo_confidence = confidence_mode(settings.stereo_confidence)
    for name in ("inpainter", "segmenter", "stereo"):
        err = getattr(models, f"{name}_error")
        if err:
            log.warning("%s not available: %s", name, err)
    return models


def warm_up(models: Models, grid: GridSpec) -> None:
    """Compile A* and run the inpainter and the segmenter once, so the first request pays no
    start-up cost (torch's first call allocates and picks kernels)."""
    from planning.astar import warmup

    warmup()
    if models.inpainter is not None:
        classes = np.zeros(grid.shape, np.uint8)
        classes[: grid.rows // 2] = 9  # road in one half, the rest to inpaint
        mask = classes == 0
        models.inpainter(classes, mask)
    if models.segmenter is not None:
        models.segmenter(np.zeros((96, 320, 3), np.uint8))
