"""The template hierarchy, the vcConv layer against a naive loop, the blocks and the VGAE."""

import numpy as np
import pytest
import torch

from dsm_lite.datasets import synthetic_faces
from dsm_lite.nn import VGAE, MeshBlock, VcConv, adjacency, build_hierarchy, gather, kl_divergence


@pytest.fixture(scope="module")
def face():
    ds = synthetic_faces(n_meshes=1, n_expressions=1, n_vertices=3500, rigid=False)
    return ds.vertices[0], ds.faces


@pytest.fixture(scope="module")
def small():
    ds = synthetic_faces(n_meshes=1, n_expressions=1, n_vertices=300, rigid=False)
    return ds.vertices[0], ds.faces


def test_hierarchy_sizes_at_the_bundled_resolution(face):
    V, F = face
    assert build_hierarchy(F, len(V)).sizes == [3500, 1071, 258, 39, 8]
    assert build_hierarchy(F, len(V), n_latent=None).sizes == [3500, 1071, 258, 39, 6]


@pytest.mark.parametrize("n_latent", [8, None])
def test_hierarchy_covers_every_vertex_and_unpool_is_the_transpose(face, n_latent):
    V, F = face
    h = build_hierarchy(F, len(V), n_latent=n_latent)
    for i, lev in enumerate(h.levels):
        assert h.graphs[i].shape == (lev.n_fine, lev.n_fine)
        assert np.unique(lev.centres).size == lev.n_coarse
        np.testing.assert_array_equal(lev.pool[:, 0], lev.centres)        # centre first
        pooled = lev.pool[lev.pool < lev.n_fine]
        assert np.array_equal(np.unique(pooled), np.arange(lev.n_fine)), f"level {i} misses vertices"
        pairs_pool = {(c, v) for c, row in enumerate(lev.pool) for v in row if v < lev.n_fine}
        pairs_unpool = {(c, v) for v, row in enumerate(lev.unpool) for c in row if c < lev.n_coarse}
        assert pairs_pool == pairs_unpool
        assert (lev.unpool[:, 0] < lev.n_coarse).all()                    # every vertex covered


def test_breadth_first_centres_are_at_least_stride_apart(face):
    V, F = face
    h = build_hierarchy(F, len(V), n_latent=None)
    for i, lev in enumerate(h.levels):
        A = h.graphs[i]
        assert A[lev.centres][:, lev.centres].nnz == 0, f"adjacent centres at level {i}"
        # maximal: every non-centre has a centre among its neighbours
        others = np.setdiff1d(np.arange(lev.n_fine), lev.centres)
        assert (A[others][:, lev.centres].sum(axis=1) > 0).all()


def test_pool_neighbourhood_is_the_two_ring(small):
    V, F = small
    h = build_hierarchy(F, len(V), n_levels=2, n_latent=None)
    A = adjacency(F, len(V)).toarray()
    two = (np.eye(len(V)) + A) @ (np.eye(len(V)) + A) > 0
    lev = h.levels[0]
    for c, row in zip(lev.centres, lev.pool):
        assert set(row[row < lev.n_fine]) == set(np.flatnonzero(two[c]))


def test_template_vertices_compose_the_centres(face):
    V, F = face
    h = build_hierarchy(F, len(V))
    np.testing.assert_array_equal(h.template_vertices(2), h.levels[0].centres[h.levels[1].centres])


def test_bad_hierarchy_settings_are_named(small):
    V, F = small
    with pytest.raises(ValueError, match="stride"):
        build_hierarchy(F, len(V), stride=0)
    with pytest.raises(ValueError, match="n_latent=500"):
        build_hierarchy(F, len(V), n_levels=1, n_latent=500)


def naive_vcconv(layer, x):
    """y_p = sum_s sum_b c[p,s,b] W_b x[q(p,s)] + bias_p, one output vertex and slot at a time."""
    c = layer.masked_coefficients()
    nbr = layer.neighbourhood
    y = []
    for p in range(layer.n_out):
        acc = layer.bias[p].expand(x.shape[1], -1)
        for s in range(layer.K):
            q = int(nbr[p, s])
            if q == layer.n_in:
                continue
            kernel = torch.einsum("b,bio->io", c[p, s], layer.weight)
            acc = acc + x[q] @ kernel
        y.append(acc)
    return torch.stack(y)


@pytest.mark.parametrize("order", ["gather", "scatter"])
@pytest.mark.parametrize("level", [0, 1])
def test_vcconv_equals_a_naive_loop_in_values_and_gradients(small, order, level):
    V, F = small
    h = build_hierarchy(F, len(V), n_levels=2, n_latent=None)
    torch.manual_seed(0)
    lev = h.levels[level]
    cases = [(lev.pool, lev.n_fine), (lev.unpool, lev.n_coarse)]
    for nbr, n_in in cases:
        layer = VcConv(nbr, n_in, 3, 5, n_basis=4, order=order).double()
        with torch.no_grad():
            layer.bias.normal_()
        x = torch.randn(n_in, 2, 3, dtype=torch.float64, requires_grad=True)
        y_fast, y_ref = layer(x), naive_vcconv(layer, x)
        torch.testing.assert_close(y_fast, y_ref, rtol=1e-10, atol=1e-12)
        g = torch.randn_like(y_ref)
        params = [x, layer.weight, layer.coefficients, layer.bias]
        fast = torch.autograd.grad((y_fast * g).sum(), params)
        ref = torch.autograd.grad((y_ref * g).sum(), params)
        for name, a, b in zip(["x", "weight", "coefficients", "bias"], fast, ref):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12, msg=f"gradient of {name}")
        assert layer.masked_coefficients()[torch.from_numpy(nbr == n_in)].abs().max() == 0


def test_gather_backward_is_a_scatter_add():
    x = torch.randn(6, 3, dtype=torch.float64, requires_grad=True)
    idx = torch.tensor([0, 2, 2, 5, 0, 0])
    g = torch.randn(6, 3, dtype=torch.float64)
    (mine,) = torch.autograd.grad((gather(x, idx) * g).sum(), x)
    (ref,) = torch.autograd.grad((x[idx] * g).sum(), x)
    torch.testing.assert_close(mine, ref)


def test_residual_weights_are_a_partition_of_unity(small):
    V, F = small
    lev = build_hierarchy(F, len(V), n_levels=1, n_latent=None).levels[0]
    block = MeshBlock(lev.pool, lev.n_fine, 3, 4, 5)
    with torch.no_grad():
        block.rho.normal_()
    w = block.residual_weights()
    torch.testing.assert_close(w.sum(dim=1), torch.ones(lev.n_coarse))
    assert (w >= 0).all() and (w[torch.from_numpy(lev.pool == lev.n_fine)] == 0).all()


def test_mixed_and_identity_residuals_by_composition(small):
    # each block's output from its own parts: ELU(conv(x)) and the branch, summed or mixed sqrt(1/2) each
    V, F = small
    h = build_hierarchy(F, len(V), n_levels=1, n_latent=None)
    lev, latent = h.levels[0], h.conv_neighbourhood(1)
    torch.manual_seed(0)
    x = torch.randn(lev.n_fine, 2, 3)
    mixed = MeshBlock(lev.pool, lev.n_fine, 3, 4, 5, mix=0.5)
    with torch.no_grad():
        mixed.rho.uniform_(0.5, 2.0)
        branch = torch.einsum("ps,psbc->pbc", mixed.residual_weights(), mixed.conv.gather_neighbours(x))
        expected = (torch.nn.functional.elu(mixed.conv(x)) + mixed.linear(branch)) / np.sqrt(2)
        torch.testing.assert_close(mixed(x), expected)
    z = torch.randn(lev.n_coarse, 2, 4)
    same = MeshBlock(latent, lev.n_coarse, 4, 4, 5, identity=True)
    assert not hasattr(same, "rho") and same.linear is None
    with torch.no_grad():
        torch.testing.assert_close(same(z), torch.nn.functional.elu(same.conv(z)) + z)
    with pytest.raises(ValueError, match="identity residual needs as many output vertices"):
        MeshBlock(lev.pool, lev.n_fine, 3, 4, 5, identity=True)
    with pytest.raises(ValueError, match=r"mix must be in \(0, 1\)"):
        MeshBlock(lev.pool, lev.n_fine, 3, 4, 5, mix=1.0)


@pytest.mark.parametrize("table", ["pool", "unpool"])
def test_inference_reuses_parameter_tensors_until_a_parameter_changes(small, table):
    V, F = small
    lev = build_hierarchy(F, len(V), n_levels=1, n_latent=None).levels[0]
    nbr, n_in = (lev.pool, lev.n_fine) if table == "pool" else (lev.unpool, lev.n_coarse)
    torch.manual_seed(3)
    block = MeshBlock(nbr, n_in, 3, 3, 5)
    fresh = MeshBlock(nbr, n_in, 3, 3, 5)
    x = torch.randn(n_in, 2, 3)

    def reference():          # the same block computed with gradients on: nothing cached
        return block(x).detach()

    with torch.no_grad():
        first = block(x)
        assert block.conv.__dict__["_inference_cache"]                 # filled under no_grad
        torch.testing.assert_close(first, reference(), rtol=0, atol=0)
        block.conv.coefficients.mul_(-0.5)                             # an in-place change, as an optimiser makes
        torch.testing.assert_close(block(x), reference(), rtol=0, atol=0)
        block.rho.add_(torch.rand_like(block.rho))
        torch.testing.assert_close(block(x), reference(), rtol=0, atol=0)
        block.load_state_dict(fresh.state_dict())
        torch.testing.assert_close(block(x), fresh(x), rtol=0, atol=0)
    block.double()
    with torch.no_grad():
        torch.testing.assert_close(block(x.double()), fresh.double()(x.double()), rtol=0, atol=0)
    y = block(x.double()).sum()                                         # training: gradients still reach them
    y.backward()
    assert block.conv.coefficients.grad.abs().sum() > 0 and block.rho.grad.abs().sum() > 0


def test_kl_is_zero_at_the_prior_and_matches_torch_distributions():
    mu, log_sigma = torch.zeros(2, 8, 4), torch.zeros(2, 8, 4)
    assert kl_divergence(mu, log_sigma) == 0
    torch.manual_seed(1)
    mu, log_sigma = torch.randn(2, 8, 4), 0.3 * torch.randn(2, 8, 4)
    q = torch.distributions.Normal(mu, log_sigma.exp())
    p = torch.distributions.Normal(torch.zeros_like(mu), torch.ones_like(mu))
    torch.testing.assert_close(kl_divergence(mu, log_sigma), torch.distributions.kl_divergence(q, p).mean())


def test_vgae_shapes_through_every_layer(face):
    V, F = face
    h = build_hierarchy(F, len(V))
    torch.manual_seed(0)
    net = VGAE(h, 9, channels=(8, 8, 8, 8, 4), n_basis=5, decoder_in=8)
    sizes = h.sizes
    x = torch.randn(2, sizes[0], 9).transpose(0, 1)
    for block, n in zip(net.encoder, sizes[1:]):
        x = block(x)
        assert x.shape[:2] == (n, 2)
    mu, log_sigma = net.encode(torch.randn(2, sizes[0], 9))
    assert mu.shape == log_sigma.shape == (2, 8, 4)
    z = torch.randn(2, 8, 8).transpose(0, 1)
    for block, n in zip(net.decoder, [8] + sizes[::-1][1:]):
        z = block(z)
        assert z.shape[:2] == (n, 2)
    assert net.decode(torch.randn(2, 8, 8)).shape == (2, sizes[0], 9)


def test_vgae_starts_near_the_prior(face):
    V, F = face
    torch.manual_seed(0)
    net = VGAE(build_hierarchy(F, len(V)), 3, channels=(8, 8, 8, 8, 4), n_basis=5)
    mu, log_sigma = net.encode(torch.randn(4, len(V), 3))
    assert log_sigma.abs().max() < 0.2 and mu.abs().max() < 2.0


def test_vgae_refuses_bad_batches(face):
    V, F = face
    net = VGAE(build_hierarchy(F, len(V)), 3, channels=(8, 8, 8, 8, 4), n_basis=5)
    with pytest.raises(ValueError, match=r"features must have shape \(B, 3500, 3\)"):
        net.encode(torch.zeros(2, 100, 3))
    bad = torch.zeros(2, len(V), 3)
    bad[1, 7, 2] = float("nan")
    with pytest.raises(ValueError, match=r"NaN or infinite.*\[1, 7, 2\]"):
        net.encode(bad)
    with pytest.raises(ValueError, match=r"z must have shape \(B, 8, 4\)"):
        net.decode(torch.zeros(2, 8, 5))


def test_patches_and_receptive_fields_compose_the_levels(face):
    V, F = face
    h = build_hierarchy(F, len(V))
    for level in range(len(h.sizes)):
        owner = h.patches(level)
        assert np.array_equal(np.unique(owner), np.arange(h.sizes[level]))     # every patch non-empty
    # one pooling step: the receptive field of a level-1 vertex is its centre's pool neighbourhood
    lev = h.levels[0]
    field = h.receptive_field(1, 5)
    assert set(np.flatnonzero(field)) == set(lev.pool[5][lev.pool[5] < lev.n_fine])
    # the latent vertices see the whole face between them, each much more than its patch
    fields = np.array([h.receptive_field(4, j) for j in range(h.sizes[4])])
    assert fields.any(axis=0).all()
    assert all(fields[j].sum() > (h.patches(4) == j).sum() for j in range(h.sizes[4]))
