"""Configuration of the HTTP service: one frozen pydantic-settings model.

Every field can be set three ways, the first that applies winning: an explicit keyword (what
``imagine serve`` passes for the flags the user gave), an environment variable ``IMAGINE_`` +
the field name in upper case (``IMAGINE_WORKERS=4``, ``IMAGINE_WEIGHTS=/models/inpaint.pt``,
``IMAGINE_MAX_UPLOAD_MB=50``, ``IMAGINE_LOG_FORMAT=text``; booleans as ``true``/``false``,
an empty variable counts as unset), then the default below.

``IMAGINE_WEIGHTS`` (the ``weights`` field: one inpainting checkpoint file) is not
``IMAGINE_WEIGHTS_DIR`` (``perception.weights_dir``: the folder the *default* checkpoints
``inpaint.pt`` / ``segmenter.pt`` are read from). No field is named ``weights_dir``, so the two
never clash: the folder applies wherever ``weights`` / ``seg_weights`` are left unset.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["ServiceSettings", "MB", "ENV_PREFIX"]

MB = 1024 * 1024
ENV_PREFIX = "IMAGINE_"


class ServiceSettings(BaseSettings):
    """What the app needs to start: model weights, device, pool sizes, upload limits, and how
    ``imagine serve`` binds and logs. Read from ``IMAGINE_*`` environment variables too."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, frozen=True, env_ignore_empty=True, extra="forbid"
    )

    weights: Path | None = Field(
        default=None,
        description=(
            "Inpainting checkpoint. None: the shipped default (inpaint.pt in $IMAGINE_WEIGHTS_DIR, "
            "else weights/inpaint.pt); if that file "
            "is absent the service still starts and answers unknown=inpaint with 503."
        ),
    )
    require_weights: bool = Field(
        default=False,
        description="Fail at start-up when the inpainting checkpoint cannot be loaded.",
    )
    seg_weights: Path | None = Field(
        default=None,
        description=(
            "DeepLabv3+ checkpoint for images sent without labels (any file "
            "perception.segmentation.segmenter.Segmenter.load reads: backbone, label space and "
            "input scale come from the file). None: the shipped segmenter.pt ($IMAGINE_WEIGHTS_DIR "
            "or weights/); if that "
            "is absent, such requests get a 422 asking for labels."
        ),
    )
    segmenter: bool = Field(
        default=True,
        description="Load a segmentation model at all (False: images need client labels).",
    )
    device: str = Field(default="cpu", description="torch device for the models.")
    runtime: Literal["torch", "onnx", "compile"] = Field(
        default="torch",
        description=(
            "Inference runtime of the inpainting network: torch (eager), onnx (ONNX Runtime, "
            "CPU; needs the onnx extra; exported from the weights when the models load) or "
            "compile (torch.compile; needs a C++ compiler; compiled at warm-up, 15-30 s)."
        ),
    )
    stereo: Literal["sgbm", "psmnet"] = Field(
        default="sgbm",
        description="Disparity backend: OpenCV SGBM (no weights) or PSMNet (needs --psmnet).",
    )
    stereo_confidence: Literal["on", "off", "strict"] = Field(
        default="strict",
        description=(
            "Stereo confidence: only reliable disparity pixels (left-right consistent, small "
            "expected depth error, away from disparity edges) become map points; strict (the "
            "default) also drops pixels the segmenter labels with probability < 0.7 (client "
            "labels carry no probability: on); off keeps every matched pixel "
            "(perception.stereo.confidence)."
        ),
    )
    stereo_mask: Literal["view", "hull"] = Field(
        default="view",
        description=(
            "Cells a stereo map imagines: view = every unobserved cell in the camera's field "
            "of view over the grid (stereo depth is trusted only to ~28 m, the rest of the "
            "view is imagined); hull = only those inside the convex hull of the observed "
            "cells, as for a lidar scan (the method's mask)."
        ),
    )
    psmnet: Path | None = Field(
        default=None,
        description=(
            "PSMNet checkpoint (the released format: {'state_dict': module.-prefixed}) for "
            "stereo=psmnet; missing file: stereo requests get 503 naming it."
        ),
    )
    psmnet_align_corners: bool = Field(
        default=True,
        description="True for the 2018 PSMNet releases, False for torch >= 1.x trainings.",
    )
    psmnet_maxdisp: int = Field(default=192, ge=4, le=512, description="PSMNet disparity range.")
    geometry: Literal["auto", "on", "off"] = Field(
        default="auto",
        description=(
            "Let the ground model (open3d RANSAC, height above ground) decide obstacle / free "
            "where labels disagree: auto = when the labels come from the segmenter (it helps "
            "those, and hurts accurate client labels), on, off."
        ),
    )
    workers: int = Field(default=1, ge=1, le=64, description="Plans computed at the same time.")
    queue: int = Field(
        default=8, ge=0, le=4096, description="Requests that may wait for a worker; more get 503."
    )
    max_upload_mb: float = Field(default=20.0, gt=0, description="Limit per uploaded file, MB.")
    torch_threads: int | None = Field(
        default=1,
        ge=1,
        le=256,
        description=(
            "torch.set_num_threads at start-up (None: torch's default, one per core). One "
            "thread per plan worker: scale with workers and replicas, not intra-op threads "
            "(on a shared 2-core box 2 threads took ~1 s per inpainting, 1 thread ~130 ms)."
        ),
    )
    retry_after_s: int = Field(
        default=1, ge=1, le=3600, description="Retry-After seconds sent with a 503 when busy."
    )
    warmup: bool = Field(
        default=True, description="Run one tiny plan at start-up so the first request is fast."
    )
    request_timeout_s: float = Field(
        default=10.0,
        gt=0,
        le=3600,
        description=(
            "Deadline per POST /plan, from the moment its upload is received (queue time "
            "included): the client gets 504 "
            "then, and the worker abandons the job at its next stage."
        ),
    )
    max_stereo_mpx: float = Field(
        default=4.0,
        gt=0,
        le=40,
        description=(
            "Largest image (megapixels) the stereo matcher and the segmenter take; larger "
            "images are a 422 before decoding (KITTI frames have 0.47 Mpx)."
        ),
    )
    max_parsing: int | None = Field(
        default=None,
        ge=1,
        le=4096,
        description=(
            "POST /plan requests accepted at once, body upload included (None: workers + "
            "queue + 2). More get 503 before their body is read, which bounds the temporary "
            "upload bytes to this times the request size limit."
        ),
    )

    host: str = Field(
        default="127.0.0.1", description="Address imagine serve binds (0.0.0.0 in a container)."
    )
    port: int = Field(default=8000, ge=1, le=65535, description="TCP port imagine serve binds.")
    log_level: Literal["critical", "error", "warning", "info", "debug"] = Field(
        default="info", description="Log level of the service and uvicorn."
    )
    log_format: Literal["json", "text"] = Field(
        default="json",
        description=(
            "json: every log line one JSON object (the access lines with their fields at the "
            "top level); text: uvicorn-style lines."
        ),
    )
    access_log: bool = Field(
        default=True,
        description="One line per request on the 'service.access' logger (level info).",
    )
    metrics: bool = Field(
        default=True, description="Record Prometheus metrics and serve them at /metrics."
    )

    @field_validator("torch_threads", mode="before")
    @classmethod
    def _zero_threads_is_default(cls, value: object) -> object:
        # imagine serve --torch-threads 0 (and IMAGINE_TORCH_THREADS=0): torch's own default.
        return None if value in (0, "0") else value

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * MB)

    @property
    def max_stereo_pixels(self) -> int:
        return int(self.max_stereo_mpx * 1e6)

    @property
    def inflight_limit(self) -> int:
        return self.max_parsing or (self.workers + self.queue + 2)
