import numpy as np
import pytest
import torch

from perception.inpainting.config import InpaintConfig
from perception.inpainting.model import (
    InpaintNet,
    complete,
    composite,
    encode_input,
    obstacle_probability,
)
from perception.labels import OBSTACLE_TRAIN

TINY = InpaintConfig(width=4)


def _batch(
    b: int, h: int, w: int, seed: int = 0, unknown_share: float = 0.6
) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    classes = torch.randint(1, 20, (b, h, w), generator=g)
    unknown = torch.rand(b, h, w, generator=g) < unknown_share
    classes[unknown] = 0
    mask = unknown & (torch.rand(b, h, w, generator=g) < 0.7)
    return classes, mask


@pytest.mark.parametrize("shape", [(32, 32), (64, 64), (96, 128), (40, 24)])
def test_shapes(shape):
    net = InpaintNet(TINY)
    c, m = _batch(2, *shape)
    out = net(c, m)
    assert out.coarse.shape == out.refined.shape == (2, 19, *shape)


def test_rejects_sizes_not_divisible_by_8():
    with pytest.raises(ValueError, match="divisible by 8"):
        InpaintNet(TINY)(*_batch(1, 36, 32))


def test_encoding_channels():
    c = torch.tensor([[[0, 9], [0, 13]]])
    m = torch.tensor([[[True, True], [False, False]]])
    x = encode_input(c, m)
    assert x.shape == (1, 22, 2, 2)
    assert x[0, 0].tolist() == [[1, 0], [1, 0]]  # unknown
    assert x[0, 9, 0, 1] == 1 and x[0, 13, 1, 1] == 1
    assert x[0, 20].tolist() == [[1, 0], [0, 0]]  # mask (observed cell in mask is not a hole)
    assert x[0, 21].tolist() == [[0, 0], [1, 0]]  # outside the hull
    assert torch.equal(x[:, :20].sum(1), torch.ones(1, 2, 2))


def test_composite_keeps_known_and_outside():
    c, m = _batch(1, 16, 16)
    x = encode_input(c, m)
    probs = torch.softmax(torch.randn(1, 19, 16, 16), 1)
    y = composite(x, probs)
    hole = (m & (c == 0))[0]
    assert torch.equal(y[0, :, ~hole], x[0, :, ~hole])
    assert torch.allclose(y[0, 1:20, hole], probs[0, :, hole])
    assert (y[0, 0, hole] == 0).all()


def test_complete_keeps_observed_and_outside_unknown():
    c, m = _batch(2, 16, 16)
    logits = torch.randn(2, 19, 16, 16)
    out = complete(c, m, logits)
    known = c > 0
    hole = m & ~known
    assert torch.equal(out[known], c[known])
    assert (out[~known & ~hole] == 0).all()
    assert torch.equal(out[hole], logits.argmax(1)[hole] + 1)


def test_obstacle_probability():
    probs = torch.zeros(1, 19, 1, 2)
    probs[0, 12, 0, 0] = 1.0  # train 13 building: obstacle
    probs[0, 8, 0, 1] = 1.0  # train 9 road: free
    p = obstacle_probability(probs)
    assert p.tolist() == [[[1.0, 0.0]]]
    uniform = torch.full((1, 19, 1, 1), 1 / 19)
    assert np.isclose(float(obstacle_probability(uniform)), OBSTACLE_TRAIN[1:].sum() / 19)


def test_gradients_reach_both_stages_and_attention_is_configurable():
    net = InpaintNet(TINY)
    c, m = _batch(2, 32, 32, unknown_share=0.3)
    assert (~net.attention_hole(encode_input(c, m))).any()
    out = net(c, m)
    (out.coarse.mean() + out.refined.mean()).backward()
    assert net.coarse.encoder[0].conv.weight.grad.abs().sum() > 0
    assert net.refine.attn_in[0].conv.weight.grad.abs().sum() > 0
    no_attn = InpaintNet(InpaintConfig(width=4, attention=False))
    assert no_attn(c, m).refined.shape == (2, 19, 32, 32)


def test_config_roundtrip_and_validation():
    cfg = InpaintConfig(width=8, refine_width=4, dilations=(2, 4))
    assert InpaintConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="width"):
        InpaintConfig(width=3)
    with pytest.raises(ValueError, match="unknown InpaintConfig field"):
        InpaintConfig.from_dict({"widht": 8})


def test_samples_in_a_batch_are_independent():
    # each sample has its own mask; the grouped attention must not mix samples
    net = InpaintNet(TINY).eval()
    c, m = _batch(3, 32, 32, unknown_share=0.3)
    with torch.no_grad():
        full = net(c, m).refined
        for i in range(3):
            one = net(c[i : i + 1], m[i : i + 1]).refined
            assert torch.allclose(full[i : i + 1], one, atol=1e-5)
