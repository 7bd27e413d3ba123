"""Domain randomisation of training images, so a segmenter trained on clean synthetic renders
survives real cameras: exposure, white balance, contrast and saturation, blur, sensor noise,
JPEG artefacts and vignetting, each drawn per crop.

All operations are photometric (labels are untouched) and take and return (H, W, 3) uint8 RGB.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["DomainRandomization", "randomize"]


@dataclass(frozen=True)
class DomainRandomization:
    """Strengths (each applied with probability ``p`` per crop, independently)."""

    p: float = 0.5
    exposure: float = 0.5  # gamma drawn from [1 - e, 1 + e] (and a gain in 1 +- e/2)
    white_balance: float = 0.15  # per-channel gain in 1 +- wb
    contrast: float = 0.3  # contrast around the mean in 1 +- c
    saturation: float = 0.5  # saturation in 1 +- s
    blur_sigma: float = 1.5  # Gaussian blur sigma up to this, pixels
    noise_sigma: float = 8.0  # Gaussian sensor noise up to this, grey levels
    jpeg_quality: tuple[int, int] = (30, 95)  # re-encoding quality range
    vignetting: float = 0.4  # brightness loss at the corners up to this share

    def __post_init__(self) -> None:
        if not 0 <= self.p <= 1:
            raise ValueError(f"p must be in [0, 1], got {self.p}")
        lo, hi = self.jpeg_quality
        if not 1 <= lo <= hi <= 100:
            raise ValueError(f"jpeg_quality must be 1 <= lo <= hi <= 100, got {self.jpeg_quality}")


def randomize(rgb: np.ndarray, rng: np.random.Generator,
              cfg: DomainRandomization = DomainRandomization()) -> np.ndarray:
    """One randomised copy of ``rgb`` (H, W, 3) uint8 -> (H, W, 3) uint8."""
    img = np.asarray(rgb, np.float32) / 255.0
    if rng.random() < cfg.p:  # exposure: gamma and gain
        gamma = rng.uniform(1 - cfg.exposure, 1 + cfg.exposure)
        img = np.clip(img, 0, 1) ** gamma * rng.uniform(1 - cfg.exposure / 2, 1 + cfg.exposure / 2)
    if rng.random() < cfg.p:  # white balance
        img = img * rng.uniform(1 - cfg.white_balance, 1 + cfg.white_balance, size=3)
    if rng.random() < cfg.p:  # contrast
        m = img.mean()
        img = (img - m) * rng.uniform(1 - cfg.contrast, 1 + cfg.contrast) + m
    if rng.random() < cfg.p:  # saturation
        grey = img.mean(axis=2, keepdims=True)
        img = grey + (img - grey) * rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)
    if rng.random() < cfg.p:  # vignetting: radial falloff to the corners
        h, w = img.shape[:2]
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((yy - h / 2) / (h / 2)) ** 2 + ((xx - w / 2) / (w / 2)) ** 2
        img = img * (1 - rng.uniform(0, cfg.vignetting) * np.clip(r2 / 2, 0, 1))[..., None]
    out = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < cfg.p:  # optics
        sigma = rng.uniform(0.3, cfg.blur_sigma)
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=sigma)
    if rng.random() < cfg.p:  # sensor noise
        noise = rng.normal(0, rng.uniform(1, cfg.noise_sigma), out.shape)
        out = np.clip(out.astype(np.float32) + noise, 0, 255).astype(np.uint8)
    if rng.random() < cfg.p:  # compression
        q = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(out[:, :, ::-1]),
                               [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            assert decoded is not None  # the JPEG was encoded just above
            out = decoded[:, :, ::-1]
    return np.ascontiguousarray(out)
