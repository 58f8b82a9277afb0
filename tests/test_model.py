"""The DSM network: conditioning, detached codes, per-band losses and optimisers; the baseline."""

import numpy as np
import pytest
import torch

from dsm_lite.datasets import synthetic_faces
from dsm_lite.model import KL_WEIGHT, DSMNet, WholeMeshNet, conditioning
from dsm_lite.nn import build_hierarchy

CHANNELS = (8, 8, 8, 4)


@pytest.fixture(scope="module")
def hierarchy():
    ds = synthetic_faces(n_meshes=1, n_expressions=1, n_vertices=600, rigid=False)
    return build_hierarchy(ds.faces, ds.vertices.shape[1], n_levels=3)


def make(hierarchy, gamma):
    torch.manual_seed(0)
    n = hierarchy.sizes[0]
    return DSMNet(hierarchy, np.full((n, 3), 0.5), np.linspace(0.1, 0.9, 9), gamma=gamma,
                  channels=CHANNELS, n_basis=4)


def inputs(hierarchy, seed=1):
    g = torch.Generator().manual_seed(seed)
    n = hierarchy.sizes[0]
    return torch.randn(3, n, 3, generator=g), torch.randn(3, n, 9, generator=g)


def outputs(net, F_low, F_high, seed=5):
    torch.manual_seed(seed)          # the same noise and dropout draws for both calls
    return net(F_low, F_high)


@pytest.mark.parametrize("gamma, depends", [(0.0, False), (1.0, True)])
def test_conditioning_factor_decides_whether_a_decoder_reads_the_other_code(hierarchy, gamma, depends):
    net = make(hierarchy, gamma).train()
    F_low, F_high = inputs(hierarchy)
    _, F_high_other = inputs(hierarchy, seed=2)
    a, b = outputs(net, F_low, F_high), outputs(net, F_low, F_high_other)
    assert not torch.equal(a["mu_high"], b["mu_high"])
    assert torch.equal(a["out_low"], b["out_low"]) is not depends
    F_low_other, _ = inputs(hierarchy, seed=3)
    c = outputs(net, F_low_other, F_high)
    assert torch.equal(a["out_high"], c["out_high"]) is not depends


def test_with_gamma_zero_a_decoder_never_reads_the_other_code_at_test_time_either(hierarchy):
    net = make(hierarchy, 0.0).eval()
    F_low, F_high = inputs(hierarchy)
    _, F_high_other = inputs(hierarchy, seed=2)
    assert torch.equal(net(F_low, F_high)["out_low"], net(F_low, F_high_other)["out_low"])
    mu_l, mu_h = net.codes(F_low, F_high)
    low, _ = net.decode(mu_l, torch.randn_like(mu_h))
    torch.testing.assert_close(low, net.decode(mu_l, mu_h)[0])


def test_decode_names_the_code_of_the_wrong_shape(hierarchy):
    net = make(hierarchy, 1.0)
    z = torch.zeros(2, 8, 4)
    with pytest.raises(ValueError, match=r"z_high must have shape \(B, 8, 4\), got \(2, 8, 3\)"):
        net.decode(z, torch.zeros(2, 8, 3))
    with pytest.raises(ValueError, match="same number of codes"):
        net.decode(z, torch.zeros(3, 8, 4))


def test_conditioning_is_inverted_dropout():
    torch.manual_seed(0)
    z = torch.ones(20000)
    kept = conditioning(z, 0.4, training=True)
    assert set(torch.unique(kept).tolist()) == {0.0, 2.5}
    assert abs(float((kept > 0).float().mean()) - 0.4) < 0.02
    assert torch.equal(conditioning(z, 0.4, training=False), z)
    assert torch.equal(conditioning(z, 0.0, training=True), torch.zeros_like(z))


def test_each_loss_reaches_only_its_own_band(hierarchy):
    net = make(hierarchy, 1.0).train()
    batch = inputs(hierarchy)
    parts = net.losses(batch, net(*batch))
    for own, other in (("low", "high"), ("high", "low")):
        own_params = list(net.bands()[own].parameters())
        other_params = list(net.bands()[other].parameters())
        grads = torch.autograd.grad(parts[own], own_params + other_params, retain_graph=True,
                                    allow_unused=True)
        assert any(g is not None and g.abs().max() > 0 for g in grads[:len(own_params)])
        assert all(g is None or g.abs().max() == 0 for g in grads[len(own_params):]), own


def test_each_optimiser_changes_only_its_own_network(hierarchy):
    from dsm_lite.config import TrainConfig
    from dsm_lite.train import optimisers
    net = make(hierarchy, 1.0).train()
    opts, _ = optimisers(TrainConfig(lr=1e-2), net, steps_per_epoch=1)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    batch = inputs(hierarchy)
    parts = net.losses(batch, net(*batch))
    for opt in opts.values():
        opt.zero_grad()
    parts["low"].backward()
    opts["high"].step()                  # the high band's optimiser with the low band's loss only
    after = net.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before), "the high optimiser moved something"
    opts["low"].step()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith("low.") for k in moved)


def test_losses_are_de_normalised_means_plus_weighted_kl(hierarchy):
    net = make(hierarchy, 1.0).eval()
    F_low, F_high = inputs(hierarchy)
    out = net(F_low, F_high)
    parts = net.losses((F_low, F_high), out)
    expected = (0.5 * (F_low - out["out_low"]).abs()).mean()
    torch.testing.assert_close(parts["l1_low"], expected)
    torch.testing.assert_close(parts["low"], parts["l1_low"] + KL_WEIGHT * parts["kl_low"])


def test_eval_mode_is_deterministic_and_decode_matches_forward(hierarchy):
    net = make(hierarchy, 0.4).eval()
    F_low, F_high = inputs(hierarchy)
    a, b = net(F_low, F_high), net(F_low, F_high)
    assert torch.equal(a["out_low"], b["out_low"])
    low, high = net.decode(a["mu_low"], a["mu_high"])
    torch.testing.assert_close(low, a["out_low"])
    torch.testing.assert_close(high, a["out_high"])


def test_baseline_latent_equals_dsm_codes_together(hierarchy):
    torch.manual_seed(0)
    n = hierarchy.sizes[0]
    base = WholeMeshNet(hierarchy, np.ones((n, 3)), 3, CHANNELS, 4)
    F = torch.randn(2, n, 3)
    mu, _ = base.net.encode(F)
    dsm_low, dsm_high = make(hierarchy, 1.0).codes(*inputs(hierarchy))
    assert mu[0].numel() == dsm_low[0].numel() + dsm_high[0].numel()
    z_low, z_high = base.codes(F)
    torch.testing.assert_close(torch.cat([z_low, z_high], dim=-1), mu)        # the code's two halves of channels
    (out,) = base.decode(z_low, z_high)
    torch.testing.assert_close(out, base.net.decode(mu))


def test_gamma_out_of_range_is_named(hierarchy):
    with pytest.raises(ValueError, match="gamma must be in"):
        make(hierarchy, 1.5)
