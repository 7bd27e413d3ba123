"""Load the service's models once at start-up (``load_models``) and warm them up.

An explicitly configured checkpoint that fails to load is an error (the service must not run
with something other than what it was told to use). The shipped default inpainting checkpoint
may be absent in a fresh checkout: then the service runs without it, says so in /readyz and
/version, and answers ``unknown=inpaint`` with a 503 naming the missing file.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from perception.grid import GridSpec
from perception.labels import cityscapes_to_train
from service.plan import Models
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
    if settings.weights is not None:
        return Inpainter.load(settings.weights, settings.device), None
    try:
        return Inpainter.default(settings.device), None
    except FileNotFoundError as exc:
        if settings.require_weights:
            raise
        return None, str(exc)


def load_segmenter(
    settings: ServiceSettings,
) -> tuple[Callable[[np.ndarray], np.ndarray] | None, str | None]:
    """A function RGB (H, W, 3) uint8 -> train ids (H, W) uint8, or (None, why not)."""
    if settings.seg_weights is None:
        return None, "no segmentation checkpoint configured (--seg-weights)"
    from perception.segmentation.deeplab import load_deeplabv3plus, segment

    cityscapes = settings.seg_classes == "cityscapes"
    model = load_deeplabv3plus(
        settings.seg_weights,
        backbone=settings.seg_backbone,
        num_classes=19 if cityscapes else 20,
        device=settings.device,
    )

    def segmenter(rgb: np.ndarray) -> np.ndarray:
        ids = segment(model, rgb)
        return cityscapes_to_train(ids) if cityscapes else ids.astype(np.uint8)

    return segmenter, None


def load_stereo() -> tuple[Callable[[np.ndarray, np.ndarray], np.ndarray] | None, str | None]:
    """The disparity function (left, right RGB -> (H, W) float32 px, NaN invalid): SGBM."""
    try:
        from perception.stereo.sgbm import SgbmConfig, sgbm_disparity
    except ImportError as exc:
        return None, f"stereo matching unavailable: {exc}"
    config = SgbmConfig()

    def stereo(left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return sgbm_disparity(left, right, config)

    return stereo, None


def load_models(settings: ServiceSettings) -> Models:
    """Everything the pipeline needs, loaded once."""
    models = Models()
    models.inpainter, models.inpainter_error = load_inpainter(settings)
    models.segmenter, models.segmenter_error = load_segmenter(settings)
    models.stereo, models.stereo_error = load_stereo()
    for name in ("inpainter", "segmenter", "stereo"):
        err = getattr(models, f"{name}_error")
        if err:
            log.warning("%s not available: %s", name, err)
    return models


def warm_up(models: Models, grid: GridSpec) -> None:
    """Compile A* and run the inpainter once, so the first request pays no start-up cost."""
    from planning.astar import warmup

    warmup()
    if models.inpainter is not None:
        classes = np.zeros(grid.shape, np.uint8)
        classes[: grid.rows // 2] = 9  # road in one half, the rest to inpaint
        mask = classes == 0
        models.inpainter(classes, mask)
