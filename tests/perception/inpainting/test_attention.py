import numpy as np
import pytest
import torch

from perception.inpainting.attention import ContextualAttention, fuse_scores, source_valid


def _hole(b: int, h: int, w: int) -> torch.Tensor:
    hole = torch.zeros(b, 1, h, w)
    hole[0, :, h // 4 : h // 2 + 2, w // 3 : w // 2 + 3] = 1
    hole[-1, :, : h // 2, :3] = 1
    return hole


@pytest.mark.parametrize("shape", [(8, 8), (16, 24), (12, 20)])
@pytest.mark.parametrize("rate", [1, 2])
def test_shapes(shape, rate):
    h, w = shape
    ca = ContextualAttention(rate=rate)
    f = torch.randn(2, 5, h, w)
    out, weights = ca(f, f, _hole(2, h, w), return_weights=True)
    assert out.shape == f.shape
    n = (h // rate) * (w // rate)
    assert weights.shape == (2, n, h // rate, w // rate)
    # weights of each query sum to one over the valid sources (zero if a sample has none)
    has = source_valid(_hole(2, h, w), rate, 3).any(1).float()[:, None, None]
    assert torch.allclose(weights.sum(1), has.expand(2, h // rate, w // rate), atol=1e-5)


@pytest.mark.parametrize("rate", [1, 2, 4])
def test_hole_patches_never_contribute(rate):
    torch.manual_seed(0)
    h, w = 16, 24
    f = torch.randn(2, 4, h, w)
    b = torch.rand(2, 4, h, w)
    hole = _hole(2, h, w)
    ca = ContextualAttention(rate=rate, fuse=True)
    out, weights = ca(f, b, hole, return_weights=True)
    valid = source_valid(hole, rate, 3)
    assert valid.any(1).all() and (~valid).any(1).all()
    assert (weights[~valid] == 0).all()
    # huge values in the hole of the background change nothing
    b2 = torch.where(hole.bool(), torch.full_like(b, 1e6), b)
    out2 = ca(f, b2, hole)
    assert torch.equal(out, out2)
    # ...while a change outside the hole does change the output
    b3 = b.clone()
    b3[:, :, -1, -1] += 5.0
    assert not torch.equal(out, ca(f, b3, hole))


def test_output_is_made_of_background_values():
    # background 2.0 outside the hole, -50 inside: the output is an average of background patches
    # (and the zero padding at the border), so it stays within [0, 2] everywhere.
    h, w = 16, 16
    b = torch.full((1, 3, h, w), 2.0)
    hole = torch.zeros(1, 1, h, w)
    hole[:, :, 4:10, 4:10] = 1
    b[hole.expand_as(b).bool()] = -50.0
    f = torch.randn(1, 3, h, w)
    out = ContextualAttention(rate=2)(f, b, hole)
    assert out.min() >= 0.0 and out.max() <= 2.0 + 1e-5
    assert out[:, :, 4:10, 4:10].mean() > 1.0


def test_no_valid_source_gives_zeros_and_finite_gradients():
    f = torch.randn(1, 2, 8, 8, requires_grad=True)
    out = ContextualAttention(rate=2)(f, f, torch.ones(1, 1, 8, 8))
    assert torch.equal(out, torch.zeros_like(out))
    out.sum().backward()
    assert torch.isfinite(f.grad).all()


def test_fuse_matches_bruteforce():
    rng = np.random.default_rng(1)
    hq, wq = 3, 4
    n = hq * wq
    x = rng.random((n, hq, wq))  # (source, query i, query j)
    s = x.reshape(n, n).T  # (query row-major, source row-major)

    def diag_sum(m):
        out = np.zeros_like(m)
        for p in range(n):
            for q in range(n):
                for d in (-1, 0, 1):
                    if 0 <= p + d < n and 0 <= q + d < n:
                        out[p, q] += m[p + d, q + d]
        return out

    s1 = diag_sum(s)
    # column-major re-indexing of queries and sources
    perm = np.array([i * wq + j for j in range(wq) for i in range(hq)])
    s2 = diag_sum(s1[np.ix_(perm, perm)])
    back = np.empty_like(s2)
    back[np.ix_(perm, perm)] = s2
    expect = back.T.reshape(n, hq, wq)
    got = fuse_scores(torch.from_numpy(x)[None], 3)[0].numpy()
    assert np.allclose(got, expect)


def test_bad_shapes():
    ca = ContextualAttention(rate=2)
    with pytest.raises(ValueError, match="divisible"):
        ca(torch.zeros(1, 2, 7, 8), torch.zeros(1, 2, 7, 8), torch.zeros(1, 1, 7, 8))
    with pytest.raises(ValueError, match="shapes"):
        ca(torch.zeros(1, 2, 8, 8), torch.zeros(1, 2, 8, 8), torch.zeros(1, 1, 4, 4))


def test_relaxed_sources_admit_partly_hole_patches_only_up_to_the_share():
    h, w = 16, 16
    hole = torch.zeros(1, 1, h, w)
    hole[:, :, :, ::4] = 1  # every fourth column: a quarter of every patch footprint
    strict = source_valid(hole, 2, 3)
    relaxed = source_valid(hole, 2, 3, max_hole=0.5)
    assert not strict.any() and relaxed.any()
    assert not source_valid(torch.ones(1, 1, h, w), 2, 3, max_hole=0.5).any()
    f = torch.randn(1, 2, h, w)
    _, weights = ContextualAttention(rate=2, max_hole=0.5)(f, f, hole, return_weights=True)
    assert (weights[~relaxed] == 0).all()
