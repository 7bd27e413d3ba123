"""Stereo confidence: which disparity pixels are reliable enough to become map points.

A pixel the map cannot trust should give no point, so its cell stays unknown (to be imagined)
instead of becoming a wrong obstacle or a wrong free cell. Four cues, each a pure function
over (H, W) arrays, combined by ``reliable_mask``:

* **Left-right consistency** (``lr_difference``): the right-image disparity (SGBM on the
  mirrored pair, ``perception.stereo.sgbm.sgbm_pair``) seen from the left pixel must agree
  within ``lr_max_diff`` px; occlusions and mismatches fail. Its magnitude also feeds the
  depth error below. SGBM only (PSMNet gives no right-image disparity).
* **Depth uncertainty** (``depth_error``): z = f B / d, so a disparity error sigma_d gives
  dz = z^2 / (f B) * sigma_d = f B sigma_d / d^2. Per pixel sigma_d = max(``sigma_disparity``,
  the left-right difference): a pixel is unreliable when dz exceeds ``max_depth_error`` m, or
  when z exceeds ``max_depth`` m. With the defaults (0.5 px, 1.0 m) and KITTI's f B ~ 383
  px m, a perfectly consistent pixel is kept up to z = sqrt(f B * 1.0 / 0.5) ~ 27.7 m, one
  whose two disparities differ by 1 px up to ~19.6 m.
* **Disparity edges** (``disparity_edges``): within ``edge_radius`` px of a horizontal
  disparity jump > ``edge_jump`` px (a 1 x 3 max - min), SGBM smears foreground onto
  background (the "fattening" of block matching) and the cell rule (highest point wins) turns
  a few such points into a wrong obstacle. Invalid pixels count as disparity 0, so the rims
  of occlusion holes are edges too. Only horizontal jumps: a road's disparity grows by
  ~0.3 px per image row, a vertical 3 x 3 gradient would mark the near road as edges.
* **Label confidence** (``label_probability``, off by default): the segmenter's largest
  softmax probability per pixel must reach ``min_label_prob``.

Measured, not guessed (docs/RESULTS.md, *Stereo confidence*): on the tuning sequence 13 of
the synthetic set, low texture (a Sobel-x box mean below 4 or 8 grey levels) removed correct
road pixels as often as wrong ones and lowered both scores, so it is not a cue; a stricter
left-right threshold (0.5 or 0.25 px instead of 1) changed the map by < 0.5 point; the edge
mask and the depth-error rule carry the gain.

``confident_disparity`` runs a disparity method and applies the mask (NaN where unreliable),
which is what the service's stereo stage and ``imagine eval-stereo`` call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from perception.stereo.sgbm import SgbmConfig, sgbm_pair

if TYPE_CHECKING:
    from perception.pipeline import DisparitySource

__all__ = [
    "StereoConfidence",
    "DEFAULT_CONFIDENCE",
    "STRICT_LABEL_PROB",
    "STRICT_CONFIDENCE",
    "confidence_mode",
    "ConfidentDisparity",
    "lr_difference",
    "depth_error",
    "disparity_edges",
    "label_probability",
    "segment_with_probability",
    "reliable_mask",
    "confident_disparity",
]


@dataclass(frozen=True)
class StereoConfidence:
    """Thresholds of the reliable mask (module docstring). Pixels, metres."""

    lr_max_diff: float = 1.0
    """Left-right check: the two disparities of a pixel may differ by at most this (px)."""
    sigma_disparity: float = 0.5
    """Floor of the per-pixel disparity error (px) in the depth-error rule."""
    max_depth_error: float = 1.0
    """Expected depth error above which a pixel is unreliable (m); inf = rule off."""
    max_depth: float = 35.0
    """Pixels farther than this (m, along the optical axis) are unreliable."""
    edge_jump: float = 1.0
    """A horizontal disparity jump above this (px) is an object edge; 0 = edge rule off."""
    edge_radius: int = 2
    """Pixels within this many px (square window) of an edge are unreliable."""
    min_label_prob: float = 0.0
    """Pixels whose segmenter probability is below this are unreliable; 0 = off."""

    def __post_init__(self) -> None:
        if not self.lr_max_diff >= 0:
            raise ValueError(f"lr_max_diff must be >= 0 px, got {self.lr_max_diff}")
        if not self.sigma_disparity > 0:
            raise ValueError(f"sigma_disparity must be > 0 px, got {self.sigma_disparity}")
        if not self.max_depth_error > 0:
            raise ValueError(f"max_depth_error must be > 0 m, got {self.max_depth_error}")
        if not self.max_depth > 0:
            raise ValueError(f"max_depth must be > 0 m, got {self.max_depth}")
        if not self.edge_jump >= 0:
            raise ValueError(f"edge_jump must be >= 0 px (0 = off), got {self.edge_jump}")
        if self.edge_radius < 0:
            raise ValueError(f"edge_radius must be >= 0 px, got {self.edge_radius}")
        if not 0 <= self.min_label_prob <= 1:
            raise ValueError(f"min_label_prob must be in [0, 1], got {self.min_label_prob}")


DEFAULT_CONFIDENCE = StereoConfidence()
"""The geometric checks alone (the "on" mode; the label rule off)."""
STRICT_LABEL_PROB = 0.7
"""``min_label_prob`` of the strict setting: the smallest probability that brought the
segmenter map (no geometry) over 92 % obstacle accuracy on the tuning sequence 13."""
STRICT_CONFIDENCE = StereoConfidence(min_label_prob=STRICT_LABEL_PROB)
"""The "strict" mode, the service's default since the stereo map imagines the camera's whole
view: a pixel the segmenter is unsure of becomes an imagined cell instead of an observation
(docs/RESULTS.md, *Session 8*)."""


def confidence_mode(mode: str) -> StereoConfidence | None:
    """The ``StereoConfidence`` of a named mode: "strict", "on" (geometric checks only) or
    "off" (None: every matched pixel is kept)."""
    if mode == "strict":
        return STRICT_CONFIDENCE
    if mode == "on":
        return DEFAULT_CONFIDENCE
    if mode == "off":
        return None
    raise ValueError(f"stereo confidence must be on, off or strict, got {mode!r}")


@dataclass(frozen=True, eq=False)
class ConfidentDisparity:
    """``disparity`` (H, W) float32 px, NaN where no match or unreliable; ``reliable`` (H, W)
    bool; ``depth_error`` (H, W) float32 m (inf where no disparity); ``raw`` the method's
    disparity before the mask (NaN where it gave none)."""

    disparity: np.ndarray
    reliable: np.ndarray
    depth_error: np.ndarray
    raw: np.ndarray


def _check_2d(a: np.ndarray, name: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2:
        raise ValueError(f"{name} must be (H, W), got shape {a.shape}")
    if shape is not None and a.shape != shape:
        raise ValueError(f"{name} has shape {a.shape}, the disparity is {shape}")
    return a


def lr_difference(disp_left: np.ndarray, disp_right: np.ndarray) -> np.ndarray:
    """|d_l(x) - d_r(round(x - d_l(x)))| per left pixel -> (H, W) float32 px; inf where the
    left disparity is NaN, the right pixel falls outside the image or has no disparity.
    ``disp_right`` is indexed by right-image pixels (``sgbm_pair``)."""
    dl = _check_2d(disp_left, "disp_left").astype(np.float32, copy=False)
    dr = _check_2d(disp_right, "disp_right", dl.shape).astype(np.float32, copy=False)
    h, w = dl.shape
    finite = np.isfinite(dl)
    xr = np.rint(np.arange(w, dtype=np.float32)[None, :] - np.where(finite, dl, 0.0))
    xr = xr.astype(np.int64)
    inside = finite & (xr >= 0) & (xr < w)
    d_r = dr[np.arange(h)[:, None], np.clip(xr, 0, w - 1)]
    ok = inside & np.isfinite(d_r)
    out = np.full((h, w), np.inf, np.float32)
    out[ok] = np.abs(dl[ok] - d_r[ok])
    return out


def depth_error(disparity: np.ndarray, focal_baseline: float,
                sigma_disparity: float | np.ndarray) -> np.ndarray:
    """Expected depth error f B sigma_d / d^2 (= z^2 sigma_d / (f B)) -> (H, W) float32 m; inf
    where the disparity is NaN or <= 0. ``focal_baseline``: f B in px m; ``sigma_disparity``:
    px, a scalar or (H, W)."""
    d = _check_2d(disparity, "disparity").astype(np.float64)
    if not focal_baseline > 0:
        raise ValueError(f"focal_baseline must be > 0 px m, got {focal_baseline}")
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.where(d > 0, focal_baseline * np.asarray(sigma_disparity) / (d * d), np.inf)
    return np.where(np.isfinite(err), err, np.inf).astype(np.float32)


def disparity_edges(disparity: np.ndarray, jump: float, radius: int) -> np.ndarray:
    """Bool (H, W): pixels within ``radius`` px (square window) of a horizontal disparity jump
    larger than ``jump`` px (max - min over 1 x 3; NaN counts as 0, so hole rims are edges).
    All False when ``jump`` is 0."""
    d = _check_2d(disparity, "disparity")
    if jump <= 0:
        return np.zeros(d.shape, bool)
    d0 = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
    k = np.ones((1, 3), np.uint8)
    edge = ((cv2.dilate(d0, k) - cv2.erode(d0, k)) > jump).astype(np.uint8)
    if radius > 0:
        edge = np.asarray(cv2.dilate(edge, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)))
    return edge > 0


def label_probability(logits: Any) -> np.ndarray:
    """Largest softmax probability per pixel of (C, H, W) logits (a torch tensor or an array)
    -> (H, W) float32 in [1/C, 1]; computed as 1 / sum_c exp(l_c - max_c l)."""
    import torch

    t = torch.as_tensor(logits)
    if t.ndim != 3:
        raise ValueError(f"logits must be (C, H, W), got shape {tuple(t.shape)}")
    with torch.inference_mode():
        t = t.float()
        return _top_probability(t, t.max(dim=0).values).cpu().numpy().astype(np.float32)


def _top_probability(logits: Any, top: Any) -> Any:
    """1 / sum_c exp(l_c - top) for (C, H, W) float logits and their (H, W) maximum; one
    temporary (C, H, W) tensor, exponentiated in place (a 20 x 375 x 1242 map: ~55 ms on one
    core, against ~90 ms with the out-of-place ops)."""
    x = logits.sub(top)
    x.exp_()
    return x.sum(dim=0).reciprocal_()


def segment_with_probability(segmenter: Any, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Train ids (H, W) uint8 and their probability (H, W) float32 from one forward pass of a
    ``perception.segmentation.segmenter.Segmenter`` (anything with ``logits`` and
    ``label_space``); the ids equal ``segmenter(rgb)``."""
    if not hasattr(segmenter, "logits"):
        raise ValueError(f"label confidence needs a segmenter with logits, got "
                         f"{type(segmenter).__name__}")
    import torch

    logits = segmenter.logits(rgb)
    with torch.inference_mode():
        logits = logits.float()
        top, index = logits.max(dim=0)  # one pass gives the ids and the softmax's shift
        prob = _top_probability(logits, top).cpu().numpy().astype(np.float32)
    ids = index.cpu().numpy()
    if getattr(segmenter, "label_space", "semantic_kitti") == "cityscapes":
        from perception.segmentation.segmenter import cityscapes_to_train

        train = cityscapes_to_train(ids)
    else:
        train = ids.astype(np.uint8)
    return train, prob


def reliable_mask(
    disparity: np.ndarray,
    focal_baseline: float,
    config: StereoConfidence = DEFAULT_CONFIDENCE,
    *,
    lr_diff: np.ndarray | None = None,
    label_prob: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(reliable (H, W) bool, depth error (H, W) float32 m) for a left-image disparity (H, W)
    px (NaN = none). ``lr_diff`` (``lr_difference``; None: no left-right check, sigma_d is the
    floor alone, e.g. for PSMNet) and ``label_prob`` (``label_probability``; used when
    ``config.min_label_prob`` > 0) are (H, W)."""
    d = _check_2d(disparity, "disparity")
    sigma: float | np.ndarray = config.sigma_disparity
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0)
        if lr_diff is not None:
            lr = _check_2d(lr_diff, "lr_diff", d.shape)
            ok &= lr <= config.lr_max_diff
            sigma = np.maximum(config.sigma_disparity, np.where(np.isfinite(lr), lr, 0.0))
        err = depth_error(d, focal_baseline, sigma)
        ok &= err <= config.max_depth_error
        ok &= d >= focal_baseline / config.max_depth
    ok &= ~disparity_edges(d, config.edge_jump, config.edge_radius)
    if config.min_label_prob > 0:
        if label_prob is None:
            raise ValueError("min_label_prob > 0 needs the label probabilities (label_prob)")
        ok &= _check_2d(label_prob, "label_prob", d.shape) >= config.min_label_prob
    return ok, err


def confident_disparity(
    left: np.ndarray,
    right: np.ndarray,
    method: DisparitySource,
    focal_baseline: float,
    config: StereoConfidence = DEFAULT_CONFIDENCE,
    *,
    label_prob: np.ndarray | None = None,
) -> ConfidentDisparity:
    """Disparity of a rectified pair (H, W, 3) uint8 by ``method`` (as
    ``perception.pipeline.stereo_disparity``) with unreliable pixels set to NaN.

    SGBM ("sgbm" or an ``SgbmConfig``) is run on both views once: its own left-right check
    (``SgbmConfig.lr_check``) and this one share the pair, so the result equals
    ``sgbm_disparity`` masked by ``reliable_mask``. Other methods (PSMNet, callables, arrays)
    get the depth-error, range and edge rules without the left-right check."""
    from perception.pipeline import stereo_disparity

    sgbm = SgbmConfig() if isinstance(method, str) and method == "sgbm" else method
    if isinstance(sgbm, SgbmConfig):
        for name, img in (("left", left), ("right", right)):
            a = np.asarray(img)
            if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
                raise ValueError(f"{name} image must be (H, W, 3) uint8 RGB, got {a.dtype} "
                                 f"{a.shape}")
        raw, raw_r = sgbm_pair(left, right, sgbm)
        diff = lr_difference(raw, raw_r)
        if sgbm.lr_check:
            raw[~(diff <= sgbm.lr_max_diff)] = np.nan
        lr: np.ndarray | None = diff
    else:
        raw = stereo_disparity(left, right, method)  # its errors for bad input or methods
        lr = None
    reliable, err = reliable_mask(raw, focal_baseline, config, lr_diff=lr, label_prob=label_prob)
    disp = np.where(reliable, raw, np.float32(np.nan)).astype(np.float32)
    return ConfidentDisparity(disparity=disp, reliable=reliable, depth_error=err, raw=raw)

