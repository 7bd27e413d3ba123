"""Process state shared by the routes: the loaded models, the worker pool, readiness, metrics.

One ``Runtime`` per app (``app.state.runtime``); routes get it through the ``get_runtime``
dependency, so tests can hand a route a runtime of their own. ``metrics`` is the app's own
``service.observability.ServiceMetrics`` (set by ``create_app``; None when disabled).
"""

from __future__ import annotations

import logging
import threading
from importlib import metadata
from typing import TYPE_CHECKING

from fastapi import Request

from perception.grid import GridSpec
from planning.pipeline import Models
from service.models import load_models, warm_up
from service.schemas import ModelStatus
from service.settings import ServiceSettings
from service.worker import PlanPool

if TYPE_CHECKING:
    from service.observability import ServiceMetrics

__all__ = ["Runtime", "get_runtime", "package_version"]

log = logging.getLogger("service")


def package_version() -> str:
    """The installed package's version (``0+unknown`` when it is not installed)."""
    try:
        return metadata.version("planning-by-imagining")
    except metadata.PackageNotFoundError:
        return "0+unknown"


class Runtime:
    """Process state shared by the routes: the loaded models, the pool, readiness."""

    def __init__(self, settings: ServiceSettings, grid: GridSpec) -> None:
        self.settings = settings
        self.grid = grid
        self.models: Models | None = None
        self.failure: str | None = None
        self.ready = threading.Event()
        self.pool = PlanPool(settings.workers, settings.queue)
        self.metrics: ServiceMetrics | None = None

    def load(self) -> None:
        """Load and warm the models (runs in a thread; never raises)."""
        try:
            if self.settings.torch_threads is not None:
                import torch

                torch.set_num_threads(self.settings.torch_threads)
            models = load_models(self.settings)
            if self.settings.warmup:
                warm_up(models, self.grid)
            self.models = models
            self.ready.set()
            log.info("models loaded; ready")
        except Exception as exc:  # a bad checkpoint must show in /readyz, not kill the thread
            self.failure = f"{type(exc).__name__}: {exc}"
            log.error("model loading failed: %s", self.failure)

    def model_status(self) -> dict[str, ModelStatus]:
        """Each model's state (empty until loading finished): loaded, name, version, error."""
        m = self.models
        if m is None:
            return {}
        inp = m.inpainter
        return {
            "inpainter": ModelStatus(
                loaded=inp is not None,
                name=str(inp.name) if inp is not None else None,
                version=str(inp.version) if inp is not None else None,
                error=m.inpainter_error,
            ),
            "segmenter": ModelStatus(loaded=m.segmenter is not None, error=m.segmenter_error),
            "stereo": ModelStatus(
                loaded=m.stereo is not None,
                name=self.settings.stereo,
                version=(self.settings.psmnet.name if self.settings.stereo == "psmnet"
                         and self.settings.psmnet is not None else None),
                error=m.stereo_error,
            ),
        }


def get_runtime(request: Request) -> Runtime:
    """FastAPI dependency: the runtime of the app serving ``request``."""
    return request.app.state.runtime
