"""Contextual attention (Yu et al. 2018, section 4): fill hole features from background patches.

Steps, for a foreground map ``f`` (the queries) and a background map ``b`` (the sources), both
(B, C, H, W), and a hole map (B, 1, H, W) at that resolution:

1. Raw patches of ``b`` at full resolution (2r x 2r, stride r; r = ``rate``) are the values.
2. ``f`` and ``b`` are downsampled by r (nearest); every ``k x k`` patch of the small ``b`` is
   L2-normalised and used as a convolution kernel over the small ``f``: the score of each
   (query position, source patch) pair is their normalised cross-correlation.
3. Fusion (the paper's propagation): the score map laid out as (query index, source index)
   in row-major flattened order is convolved with an identity kernel, then the same in
   column-major order, so neighbouring queries favour neighbouring sources.
4. Sources touching the hole are masked out and a softmax (scale 10) over sources gives the
   attention weights; a query whose sample has no valid source gets all-zero weights.
5. The output is the transposed convolution of the weights with the raw patches (averaging
   the overlapping patch contributions).

Masking is strict: a source patch is valid only when no hole cell lies under any cell it reads
(its k x k small patch after the r x r nearest downsampling, and its raw patch), so hole
features can never reach the output. Unlike the paper's code, masked sources get ``-inf``
scores instead of 0 before the softmax, so they take no share of the normaliser either, and
their raw scores are zeroed before the fusion, which would otherwise add them to the scores of
their valid neighbours.
Any even grid size divisible by r works; the number of patches follows the input.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["ContextualAttention", "source_valid", "fuse_scores", "raw_geometry"]


def raw_geometry(rate: int, patch: int) -> tuple[int, int]:
    """(kernel, padding) of the raw value patches: 2r x 2r with stride r (r = 1: the k x k)."""
    if rate == 1:
        return patch, patch // 2
    return 2 * rate, rate // 2


def source_valid(
    hole: torch.Tensor, rate: int, patch: int, max_hole: float = 0.0
) -> torch.Tensor:
    """Which source patches may be copied from.

    Args:
        hole: (B, 1, H, W) bool or float (nonzero = hole) at the feature resolution.
        max_hole: largest share of hole cells allowed under a source's raw patch and under its
            key patch; 0 (the default, the paper's rule) means no hole cell at all.

    Returns: (B, L) bool, L = (H / rate) * (W / rate), row-major over the small grid.
    """
    h = (hole != 0).to(torch.float32)
    kr, pad = raw_geometry(rate, patch)
    small = h[:, :, ::rate, ::rate] if rate > 1 else h
    if max_hole <= 0:
        raw_touch = F.unfold(h, kr, stride=rate, padding=pad).amax(dim=1)
        key_touch = F.unfold(small, patch, padding=patch // 2).amax(dim=1)
        return (raw_touch == 0) & (key_touch == 0)
    raw_share = F.unfold(h, kr, stride=rate, padding=pad).mean(dim=1)
    key_share = F.unfold(small, patch, padding=patch // 2).mean(dim=1)
    return (raw_share <= max_hole) & (key_share <= max_hole)


def _identity_conv(x: torch.Tensor, k: int) -> torch.Tensor:
    """(B, P, Q) -> (B, P, Q): sum over the k diagonal neighbours (p+d, q+d), zero padded."""
    eye = torch.eye(k, dtype=x.dtype, device=x.device).view(1, 1, k, k)
    return F.conv2d(x.unsqueeze(1), eye, padding=k // 2).squeeze(1)


def fuse_scores(scores: torch.Tensor, k: int = 3) -> torch.Tensor:
    """The paper's score propagation along both axes.

    Args:
        scores: (B, L, Hq, Wq): score of source patch l (row-major over an (Hs, Ws) grid of the
            same size as the query grid) for query position (i, j).

    Returns: (B, L, Hq, Wq).
    """
    b, n, hq, wq = scores.shape
    if n != hq * wq:
        raise ValueError(f"fusion needs as many sources as queries, got {n} vs {hq}x{wq}")
    hs, ws = hq, wq
    # (query row-major, source row-major)
    x = scores.reshape(b, n, hq * wq).transpose(1, 2)
    x = _identity_conv(x, k)
    # to (query column-major, source column-major)
    x = x.reshape(b, hq, wq, hs, ws).permute(0, 2, 1, 4, 3).reshape(b, wq * hq, ws * hs)
    x = _identity_conv(x, k)
    x = x.reshape(b, wq, hq, ws, hs).permute(0, 2, 1, 4, 3).reshape(b, hq * wq, hs * ws)
    return x.transpose(1, 2).reshape(b, n, hq, wq)


class ContextualAttention(nn.Module):
    """Contextual attention layer (no parameters).

    Args:
        rate: downsampling of the matching (1, 2 or 4). patch: matching patch size (odd).
        softmax_scale: the softmax temperature's inverse (10 in the paper).
        fuse: apply the score propagation; fuse_k: its kernel size.
        max_hole: share of hole cells a source patch may read (0: none, strict; see
            ``source_valid``). Above 0, hole features of the admitted sources do reach the output.

    Shape: f, b (B, C, H, W), hole (B, 1, H, W) -> (B, C, H, W); H, W divisible by ``rate``.
    """

    def __init__(
        self,
        rate: int = 2,
        patch: int = 3,
        softmax_scale: float = 10.0,
        fuse: bool = True,
        fuse_k: int = 3,
        max_hole: float = 0.0,
    ) -> None:
        super().__init__()
        if rate not in (1, 2, 4):
            raise ValueError(f"rate must be 1, 2 or 4, got {rate}")
        self.rate, self.patch, self.max_hole = rate, patch, max_hole
        self.softmax_scale, self.fuse, self.fuse_k = softmax_scale, fuse, fuse_k

    def forward(
        self,
        f: torch.Tensor,
        b: torch.Tensor,
        hole: torch.Tensor,
        return_weights: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Fill ``f`` from patches of ``b``.

        Args:
            f: (B, C, H, W) queries. b: (B, C, H, W) sources. hole: (B, 1, H, W), nonzero = hole.
            return_weights: also return the attention weights.

        Returns: (B, C, H, W), and with ``return_weights`` the weights (B, L, H/r, W/r) where
        L = (H/r) * (W/r) indexes source patches row-major.
        """
        bsz, c, h, w = b.shape
        r, k = self.rate, self.patch
        if f.shape != b.shape or hole.shape != (bsz, 1, h, w):
            raise ValueError(
                f"contextual attention shapes: f {tuple(f.shape)}, b {tuple(b.shape)}, "
                f"hole {tuple(hole.shape)}"
            )
        if h % r or w % r:
            raise ValueError(f"contextual attention needs H, W divisible by {r}, got {h}x{w}")
        hs, ws = h // r, w // r
        n = hs * ws
        # Values: raw patches at full resolution, one per small-grid cell.
        kr, pad_r = raw_geometry(r, k)
        raw = F.unfold(b, kr, stride=r, padding=pad_r)  # (B, C*kr*kr, L)
        raw = raw.transpose(1, 2).reshape(bsz * n, c, kr, kr)
        # Keys and queries at reduced resolution.
        f_s = f[:, :, ::r, ::r] if r > 1 else f
        b_s = b[:, :, ::r, ::r] if r > 1 else b
        keys = F.unfold(b_s, k, padding=k // 2)  # (B, C*k*k, L)
        keys = keys / keys.norm(dim=1, keepdim=True).clamp_min(1e-4)
        keys = keys.transpose(1, 2).reshape(bsz * n, c, k, k)
        # One grouped convolution scores every sample against its own patches.
        scores = F.conv2d(f_s.reshape(1, bsz * c, hs, ws), keys, padding=k // 2, groups=bsz)
        scores = scores.view(bsz, n, hs, ws)
        valid = source_valid(hole, r, k, self.max_hole)  # (B, L)
        if self.fuse:
            # Zero the hole sources first: fusion adds neighbouring sources' scores, which would
            # otherwise carry hole features into the weights of valid sources.
            scores = fuse_scores(scores * valid[:, :, None, None].to(scores.dtype), self.fuse_k)
        # A sample without any valid source: uniform softmax, zeroed below (no NaN gradients).
        usable = valid | ~valid.any(dim=1, keepdim=True)
        logits = (scores * self.softmax_scale).masked_fill(~usable[:, :, None, None], float("-inf"))
        weights = torch.softmax(logits, dim=1) * valid[:, :, None, None].to(scores.dtype)
        out = F.conv_transpose2d(
            weights.reshape(1, bsz * n, hs, ws), raw, stride=r, padding=pad_r, groups=bsz
        )
        overlap = (kr / r) ** 2 if r > 1 else float(k * k)
        out = out.view(bsz, c, h, w) / overlap
        if return_weights:
            return out, weights
        return out
