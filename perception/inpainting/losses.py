"""Training losses: class-weighted cross-entropy on hole / known cells, optional obstacle BCE,
and the WGAN-GP pieces of the optional adversarial loss (global + local critics).

Data-parallel training (``torchrun``, ``perception.inpainting.train``): every reconstruction
term is a ratio, a sum over the batch's cells divided by a count of those cells (weighted
cells for the cross-entropies, cells for the obstacle BCE). The mean of per-process ratios is
not the ratio of the global batch when the processes' counts differ (they always do: holes
vary), so each process instead computes its **share** of the global term, its own numerator
over the **global** count: ``loss_counts`` gives a batch's counts, the trainer sums them over
the processes (one all-reduce of three numbers, no gradient: counts do not depend on the
weights) and passes them as ``inpaint_losses(..., counts=)``. The shares add up over the
processes to the single-process value of every term, and so of ``total``; since
DistributedDataParallel *averages* gradients over the N processes, the trainer back-propagates
``N * total`` so that the averaged gradient is the gradient of the global loss, the gradient a
single process computes on the whole batch (up to float rounding).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from perception.inpainting.config import NUM_CLASSES
from perception.inpainting.model import InpaintOutput, obstacle_probability
from perception.labels import OBSTACLE_TRAIN

__all__ = [
    "class_weights",
    "masked_ce",
    "obstacle_bce",
    "loss_counts",
    "inpaint_losses",
    "critic_pair",
    "local_crops",
    "gradient_penalty",
]


def class_weights(
    counts: np.ndarray,
    method: Literal["inv_sqrt", "median_freq"] = "inv_sqrt",
    clip: tuple[float, float] = (0.1, 10.0),
) -> np.ndarray:
    """Cells per train id (20,) -> loss weights (19,) float32 for train ids 1..19.

    ``inv_sqrt``: w = 1 / sqrt(freq), scaled so the average weight per training cell is 1;
    ``median_freq``: w = median(freq) / freq over the classes present. Then clipped to ``clip``.
    Absent classes get weight 1 (no cell of theirs is ever scored anyway).
    """
    counts = np.asarray(counts, dtype=np.float64)
    if counts.shape != (NUM_CLASSES + 1,):
        raise ValueError(f"class counts must have shape ({NUM_CLASSES + 1},), got {counts.shape}")
    c = counts[1:]
    if c.sum() <= 0:
        return np.ones(NUM_CLASSES, np.float32)
    freq = c / c.sum()
    present = freq > 0
    w = np.ones(NUM_CLASSES)
    if method == "inv_sqrt":
        w[present] = 1.0 / np.sqrt(freq[present])
        w[present] /= (freq[present] * w[present]).sum()
    elif method == "median_freq":
        w[present] = np.median(freq[present]) / freq[present]
    else:
        raise ValueError(f"unknown class weighting {method!r} (inv_sqrt or median_freq)")
    return np.clip(w, *clip).astype(np.float32)


def _ce_denominator(
    target: torch.Tensor, region: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """The weighted count of ``region`` cells with a target (``masked_ce``'s denominator)."""
    valid = region & (target > 0)
    return (weights[(target - 1).clamp_min(0)] * valid).sum()


def masked_ce(
    logits: torch.Tensor,
    target: torch.Tensor,
    region: torch.Tensor,
    weights: torch.Tensor,
    denom: torch.Tensor | None = None,
) -> torch.Tensor:
    """Weighted mean cross-entropy over ``region`` cells that have a target.

    Args:
        logits: (B, 19, H, W). target: (B, H, W) train ids (0 = no truth, ignored).
        region: (B, H, W) bool. weights: (19,) per class.
        denom: the weighted cell count to divide by (default: this batch's own; data-parallel
            training passes the global one, see the module docstring).
    """
    valid = region & (target > 0)
    idx = (target - 1).clamp_min(0)
    ce = F.cross_entropy(logits, idx, weight=weights, reduction="none")
    if denom is None:
        denom = (weights[idx] * valid).sum()
    if denom <= 0:
        return logits.sum() * 0.0
    return (ce * valid).sum() / denom


def obstacle_bce(
    logits: torch.Tensor,
    target: torch.Tensor,
    region: torch.Tensor,
    count: torch.Tensor | None = None,
) -> torch.Tensor:
    """Binary cross-entropy of the obstacle probability on ``region`` cells with a target.

    ``count``: the number of cells to divide the summed BCE by (default: this batch's own, a
    plain mean; data-parallel training passes the global count)."""
    valid = region & (target > 0)
    empty = not valid.any() if count is None else bool(count <= 0)
    if empty:
        return logits.sum() * 0.0
    p = obstacle_probability(torch.softmax(logits, dim=1)).clamp(1e-6, 1 - 1e-6)
    y = torch.from_numpy(OBSTACLE_TRAIN).to(target.device)[target].float()
    if count is None:
        return F.binary_cross_entropy(p[valid], y[valid])
    return F.binary_cross_entropy(p[valid], y[valid], reduction="sum") / count


def loss_counts(
    classes: torch.Tensor, mask: torch.Tensor, target: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """The denominators of ``inpaint_losses``' terms over a batch, (3,) float32: weighted hole
    cells with a target, weighted known cells with a target, hole cells with a target.

    Summed over the processes of a data-parallel step they are the ``counts`` argument of
    ``inpaint_losses`` (module docstring). Constant in the network's weights."""
    known = classes > 0
    hole = mask & ~known
    return torch.stack(
        [
            _ce_denominator(target, hole, weights).float(),
            _ce_denominator(target, known, weights).float(),
            (hole & (target > 0)).sum().float(),
        ]
    )


def inpaint_losses(
    out: InpaintOutput,
    classes: torch.Tensor,
    mask: torch.Tensor,
    target: torch.Tensor,
    weights: torch.Tensor,
    known_weight: float = 0.1,
    obstacle_weight: float = 0.0,
    counts: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Reconstruction losses of both stages; ``total`` is their weighted sum.

    hole cells = mask & unobserved; known cells = observed. Cells without a target are ignored.

    ``counts``: None (a single process): every term is this batch's mean. Data-parallel:
    ``loss_counts`` summed over all processes' batches; every term is then this process's
    share (its sum over the global count) and the shares add up over the processes to the
    term of the whole global batch (module docstring).
    """
    known = classes > 0
    hole = mask & ~known
    c_hole = c_known = n_hole = None
    if counts is not None:
        c_hole, c_known, n_hole = counts[0], counts[1], counts[2]
    terms = {
        "coarse": masked_ce(out.coarse, target, hole, weights, c_hole),
        "refined": masked_ce(out.refined, target, hole, weights, c_hole),
    }
    total = terms["coarse"] + terms["refined"]
    if known_weight > 0:
        terms["known"] = masked_ce(out.coarse, target, known, weights, c_known) + masked_ce(
            out.refined, target, known, weights, c_known
        )
        total = total + known_weight * terms["known"]
    if obstacle_weight > 0:
        terms["obstacle"] = obstacle_bce(out.refined, target, hole, n_hole)
        total = total + obstacle_weight * terms["obstacle"]
    terms["total"] = total
    return terms


def critic_pair(
    logits: torch.Tensor, classes: torch.Tensor, mask: torch.Tensor, target: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(real, fake) critic inputs (B, 20, H, W): 19 class channels + the hole channel.

    Fake: the refined softmax in the hole, the observed one-hot elsewhere. Real: the target's
    one-hot. Cells without a target are zero in both, so the critic cannot tell them apart there.
    """
    known = classes > 0
    hole = (mask & ~known).float()[:, None]
    has = (target > 0).float()[:, None]
    tgt = F.one_hot((target - 1).clamp_min(0), NUM_CLASSES).permute(0, 3, 1, 2).float() * has
    obs = F.one_hot((classes - 1).clamp_min(0), NUM_CLASSES).permute(0, 3, 1, 2).float()
    obs = obs * known.float()[:, None]
    fake = (torch.softmax(logits, dim=1) * hole + obs * (1 - hole)) * has
    real = tgt * hole + obs * (1 - hole) * has
    return torch.cat([real, hole], 1), torch.cat([fake, hole], 1)


def local_crops(x: torch.Tensor, hole: torch.Tensor, size: int) -> torch.Tensor:
    """Crops (B, C, size, size) of ``x`` (B, C, H, W) centred on each sample's hole bounding box."""
    _, _, h, w = x.shape
    crops = []
    for i in range(x.shape[0]):
        rows, cols = torch.nonzero(hole[i], as_tuple=True)
        if rows.numel():
            rc = int((rows.min() + rows.max()) // 2)
            cc = int((cols.min() + cols.max()) // 2)
        else:
            rc, cc = h // 2, w // 2
        r0 = min(max(rc - size // 2, 0), h - size)
        c0 = min(max(cc - size // 2, 0), w - size)
        crops.append(x[i, :, r0 : r0 + size, c0 : c0 + size])
    return torch.stack(crops)


def gradient_penalty(critic: nn.Module, real: torch.Tensor, fake: torch.Tensor) -> torch.Tensor:
    """WGAN-GP penalty (||grad D(x_hat)|| - 1)^2 on random interpolates."""
    eps = torch.rand(real.shape[0], 1, 1, 1, device=real.device)
    x_hat = (eps * real + (1 - eps) * fake).requires_grad_(True)
    score = critic(x_hat)
    (grad,) = torch.autograd.grad(score.sum(), x_hat, create_graph=True)
    return ((grad.flatten(1).norm(dim=1) - 1) ** 2).mean()
