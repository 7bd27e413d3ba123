import numpy as np
import pytest
import torch

from perception.inpainting.checkpoint import widen_inputs
from perception.inpainting.config import IN_CHANNELS, InpaintConfig
from perception.inpainting.model import InpaintNet, encode_input, encode_input_np
from perception.inpainting.prior import PRIOR_DISTANCE_CELLS, nearest_label, prior_channels


def test_nearest_label_and_distance():
    c = np.zeros((5, 7), np.uint8)
    c[0, 0] = 9
    c[4, 6] = 15
    near, dist = nearest_label(c)
    assert near[0, 1] == 9 and dist[0, 1] == 1.0
    assert near[4, 4] == 15 and dist[4, 4] == 2.0
    assert near[0, 0] == 9 and dist[0, 0] == 0.0
    assert np.isclose(dist[2, 3], np.hypot(2, 3))  # equidistant from both observed cells
    empty_near, empty_dist = nearest_label(np.zeros((3, 3), np.uint8))
    assert (empty_near == 0).all() and np.isinf(empty_dist).all()


def test_prior_channels_only_on_hole_cells():
    c = torch.zeros(1, 8, 8, dtype=torch.long)
    c[0, 0, :] = 13  # a row of building
    hole = torch.zeros(1, 8, 8, dtype=torch.bool)
    hole[0, 1:5] = True
    p = prior_channels(c, hole)
    assert p.shape == (1, 20, 8, 8)
    assert (p[0, :, 5:] == 0).all() and (p[0, :, 0] == 0).all()  # outside the hole: zero
    assert (p[0, 12, 1:5] == 1).all()  # train id 13 -> channel 12
    assert p[0, :19, 1:5].sum(0).eq(1).all()  # one-hot
    assert torch.allclose(p[0, 19, 3], torch.full((8,), 3 / PRIOR_DISTANCE_CELLS))
    # far cells saturate at 1
    c2 = torch.zeros(1, 80, 80, dtype=torch.long)
    c2[0, 0, 0] = 9
    far = prior_channels(c2, torch.ones(1, 80, 80, dtype=torch.bool))
    assert far[0, 19, 79, 79] == 1.0


@pytest.mark.parametrize("prior", [False, True])
@pytest.mark.parametrize("observed", [0.0, 0.03, 0.4])
def test_numpy_encoder_equals_the_torch_one(prior, observed):
    rng = np.random.default_rng(int(observed * 100) + prior)
    c = rng.integers(1, 20, (24, 40))
    c[rng.random(c.shape) >= observed] = 0  # 0.0: nothing observed, the prior saturates
    m = rng.random(c.shape) < 0.7
    m[c > 0] |= rng.random(int((c > 0).sum())) < 0.5  # observed mask cells stay observed
    want = encode_input(torch.from_numpy(c)[None], torch.from_numpy(m)[None], prior=prior)
    got = encode_input_np(c.astype(np.uint8), m, prior=prior)
    assert got.dtype == np.float32 and got.shape == tuple(want.shape)
    np.testing.assert_array_equal(got, want.numpy())
    with pytest.raises(ValueError, match="equal 2-D grids"):
        encode_input_np(c, m[:, :-1])


@pytest.mark.parametrize("size", [(16, 24), (64, 64)])
def test_prior_network_shapes(size):
    cfg = InpaintConfig(width=4, prior=True)
    assert cfg.in_channels == IN_CHANNELS + 20
    net = InpaintNet(cfg).eval()
    c = torch.randint(0, 20, (2, *size))
    m = torch.rand(2, *size) > 0.5
    assert encode_input(c, m, prior=True).shape == (2, 42, *size)
    out = net(c, m)
    assert out.refined.shape == out.coarse.shape == (2, 19, *size)


def test_widened_network_computes_what_the_old_one_did():
    torch.manual_seed(0)
    old = InpaintNet(InpaintConfig(width=4)).eval()
    new = InpaintNet(InpaintConfig(width=4, prior=True)).eval()
    new.load_state_dict(widen_inputs(old.state_dict(), new.state_dict()))
    c = torch.randint(0, 20, (2, 32, 32))
    c[c > 5] = 0
    m = torch.rand(2, 32, 32) > 0.3
    with torch.no_grad():
        a, b = old(c, m), new(c, m)
    assert torch.allclose(a.refined, b.refined, atol=1e-5)
    # the prior reaches the output once its weights are nonzero
    first = new.coarse.encoder[0].conv.weight
    with torch.no_grad():
        first[:, IN_CHANNELS:] = 0.5
        h_new = new.coarse.encoder[0](encode_input(c, m, prior=True))
        h_old = old.coarse.encoder[0](encode_input(c, m))
        assert (h_new - h_old).abs().max() > 0.1
        assert not torch.equal(new(c, m).coarse, a.coarse)


def test_widen_inputs_rejects_other_shape_changes():
    small = InpaintNet(InpaintConfig(width=4)).state_dict()
    wide = InpaintNet(InpaintConfig(width=8)).state_dict()
    with pytest.raises(ValueError, match="shape"):
        widen_inputs(small, wide)
    missing = dict(small)
    key = next(iter(missing))
    del missing[key]
    with pytest.raises(ValueError, match=key):
        widen_inputs(missing, small)
