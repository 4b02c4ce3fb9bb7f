"""animateme.nn: spiral conv, sparse pooling, conditioned block, denoiser."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from animateme.nn import (ConditionedSpiralBlock, Denoiser, DenoiserConfig, Hierarchy, SpiralConv,
                          TimeEmbedding, scipy_to_torch_csr, sparse_pool)

from _nn_fixtures import tiny_template


# the 2-core CI box is shared: 2 OpenMP threads under oversubscription are 10x slower
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def template():
    return tiny_template(12, (4, 4))


def _naive_spiral(x_bm, idx, weight, bias):
    """Reference SpiralNet++: batch-major gather -> [B,N,L*C] -> Linear."""
    b, n, c = x_bm.shape
    g = x_bm[:, idx.reshape(-1)].reshape(b, n, -1)
    return g @ weight + bias


@pytest.mark.parametrize("cin,cout", [(3, 7), (8, 4), (5, 5), (24, 3), (4, 16)])
@pytest.mark.parametrize("mode", ["gather", "transform"])
@pytest.mark.parametrize("own_first", [True, False])
def test_spiral_conv_matches_reference_and_grads(template, cin, cout, mode, own_first):
    """Both evaluation orders and every hand-written backward (channel-major for <= 4 narrow-side
    channels, per slot otherwise; slot 0 skipped when it is the vertex itself) against autograd
    through the naive batch-major conv."""
    idx = torch.as_tensor(template.spirals[0])
    if not own_first:
        idx = idx.flip(1)  # slot 0 is now a neighbour: every slot gathers
    conv = SpiralConv(cin, cout, idx, mode=mode).double()
    assert conv.identity0 == own_first
    x = torch.randn(4, idx.shape[0], cin, dtype=torch.float64, requires_grad=True)
    y = conv(x.transpose(0, 1)).transpose(0, 1)
    assert y.shape == (4, idx.shape[0], cout)
    ref = _naive_spiral(x, idx, conv.weight, conv.bias)
    torch.testing.assert_close(y, ref)
    gy = torch.randn_like(y)
    gx, gw, gb = torch.autograd.grad(y, (x, conv.weight, conv.bias), gy)
    rgx, rgw, rgb = torch.autograd.grad(ref, (x, conv.weight, conv.bias), gy)
    torch.testing.assert_close(gx, rgx)
    torch.testing.assert_close(gw, rgw)
    torch.testing.assert_close(gb, rgb)


@pytest.mark.parametrize("cu,cs,cout", [(8, 4, 3), (6, 5, 7), (4, 4, 16)])
@pytest.mark.parametrize("own_first", [True, False])
def test_spiral_conv_of_upsampled_features_without_upsampling_them(template, cu, cs, cout, own_first):
    """SpiralConv.forward_up(h, skip) (the coarse products and one sparse product with the
    [S_0 U | ... | S_{L-1} U] operator; for a 3-channel output both parts channel-major in one
    product) equals the conv of [pool_up(h) ; skip], forward and every gradient (h, skip, weight,
    bias), with and without autograd; and the operator is that matrix."""
    from animateme.nn.spiral import UpSampling, up_spiral_operator

    u = template.up[0]
    idx = torch.as_tensor(template.spirals[0])
    if not own_first:
        idx = idx.flip(1)
    n, nc = u.shape
    op = up_spiral_operator(u, idx.numpy())
    dense_u = u.toarray()
    L = idx.shape[1]
    expect = np.concatenate([dense_u[idx[:, l].numpy()] for l in range(L)], axis=1)
    assert op.shape == (n, L * nc) and np.allclose(op.toarray(), expect)
    up = UpSampling(u, idx.numpy())
    up.apply(lambda m: m.double())
    pu, put = scipy_to_torch_csr(u).double(), scipy_to_torch_csr(u.T).double()
    conv = SpiralConv(cu + cs, cout, idx).double()
    with torch.no_grad():
        conv.bias.normal_()
    h = torch.randn(nc, 3, cu, dtype=torch.float64, requires_grad=True)
    skip = torch.randn(n, 3, cs, dtype=torch.float64, requires_grad=True)
    y = conv.forward_up(h, skip, up)
    # a 3-channel output sums both parts' slots channel-major in one sparse product
    assert (type(y.grad_fn).__name__ == "_UpSpiralCMFnBackward") == (cout <= 4)
    ref = conv(torch.cat([sparse_pool(pu, put, h), skip], dim=2))
    torch.testing.assert_close(y, ref, rtol=1e-12, atol=1e-12)
    gy = torch.randn_like(y)
    params = (h, skip, conv.weight, conv.bias)
    for g, r in zip(torch.autograd.grad(y, params, gy), torch.autograd.grad(ref, params, gy)):
        torch.testing.assert_close(g, r, rtol=1e-12, atol=1e-12)
    with torch.no_grad():
        torch.testing.assert_close(conv.forward_up(h, skip, up), ref, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="channels"):
        conv.forward_up(h, skip[:, :, :1], up)


def test_output_conv_forward_in_and_out_of_inference_mode(template):
    """The 3-channel transform conv's forward (its reused product buffer, its CSR slot sum) gives
    the same result under torch.inference_mode, no_grad and autograd, in any order (a buffer made
    in inference mode cannot be written outside it)."""
    idx = torch.as_tensor(template.spirals[0])
    conv = SpiralConv(8, 3, idx)
    x = torch.randn(idx.shape[0], 5, 8)
    with torch.inference_mode():
        a = conv(x).clone()
    with torch.no_grad():
        b = conv(x)
    c = conv(x.requires_grad_())
    with torch.inference_mode():
        d = conv(x.detach()).clone()
    ref = _naive_spiral(x.detach().transpose(0, 1), idx, conv.weight, conv.bias).transpose(0, 1)
    for y in (a, b, c, d):
        torch.testing.assert_close(y, ref, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("k", [4096, 4100, 100])
def test_weight_gradient_products_in_chunks_equal_the_plain_ones(k):
    """_tn / _nn (the weight gradients' long-K products as one chunked bmm) against the plain
    products, including a K the chunks do not divide and one too short to split."""
    from animateme.nn.spiral import _nn, _tn

    g = torch.Generator().manual_seed(k)
    a = torch.randn(k, 12, generator=g, dtype=torch.float64)
    b = torch.randn(k, 5, generator=g, dtype=torch.float64)
    torch.testing.assert_close(_tn(a, b), a.t() @ b, rtol=1e-12, atol=1e-10)
    at = a.t().contiguous()
    torch.testing.assert_close(_nn(at, b), at @ b, rtol=1e-12, atol=1e-10)
    assert _tn(a, b).shape == (12, 5) and _nn(at, b).shape == (12, 5)


def test_sparse_pool_is_one_matmul_with_correct_grad(template):
    d = template.down[0]
    a, at = scipy_to_torch_csr(d).double(), scipy_to_torch_csr(d.T).double()
    x = torch.randn(d.shape[1], 3, 5, dtype=torch.float64, requires_grad=True)
    y = sparse_pool(a, at, x)
    dense = torch.as_tensor(d.toarray(), dtype=torch.float64)
    ref = torch.einsum("ij,jbc->ibc", dense, x)
    torch.testing.assert_close(y, ref)
    gy = torch.randn_like(y)
    (gx,) = torch.autograd.grad(y, x, gy)
    torch.testing.assert_close(gx, torch.einsum("ij,ibc->jbc", dense, gy))


def test_conditioned_block_formula_and_dependence_on_c(template):
    idx = torch.as_tensor(template.spirals[1])
    torch.manual_seed(0)
    blk = ConditionedSpiralBlock(4, 6, idx, cond_dim=5, act="silu")
    x = torch.randn(idx.shape[0], 3, 4)
    c1, c2 = torch.randn(3, 5), torch.randn(3, 5)
    y1, y2 = blk(x, c1), blk(x, c2)
    assert y1.shape == (idx.shape[0], 3, 6)
    assert (y1 - y2).abs().max() > 1e-3  # gate/bias really depend on c
    # full formula
    h = blk.conv(x)
    expect = torch.nn.functional.silu(h * torch.sigmoid(blk.gate(c1)) + blk.hyper_bias(c1))
    torch.testing.assert_close(y1, expect)
    with torch.no_grad():
        blk.gate.weight.zero_()
        blk.gate.bias.zero_()
        blk.hyper_bias.weight.zero_()
    # W_g = 0, b_g = 0 -> gate 0.5; W_b = 0 -> no bias: output independent of c
    torch.testing.assert_close(blk(x, c1), torch.nn.functional.silu(0.5 * h))
    torch.testing.assert_close(blk(x, c1), blk(x, c2))


@pytest.mark.parametrize("kind,dim", [("luo", 3), ("sinusoidal", 16), ("learned", 16)])
def test_time_embeddings(kind, dim):
    from animateme.diffusion.schedule import DiffusionSchedule

    te = TimeEmbedding(kind, 16, DiffusionSchedule())
    t = torch.tensor([0, 1, 999])
    e = te(t)
    assert e.shape == (3, dim)
    assert (e[0] - e[2]).abs().max() > 1e-3
    if kind == "luo":
        torch.testing.assert_close(e[2], torch.tensor([0.02, np.sin(0.02), np.cos(0.02)], dtype=torch.float32))


@pytest.mark.parametrize("cfg", [
    DenoiserConfig(channels=(8, 16, 16), identity_encoder=True),
    DenoiserConfig(channels=(4, 8, 8), time_embedding="luo", identity_encoder=False, neutral_input=False,
                   index_embedding_dim=0, encoder_convs=(2, 2, 1), decoder_convs=(1, 2, 1), bottleneck_convs=0),
    DenoiserConfig(architecture="scn", scn_channels=(8, 16, 16), scn_lengths=(9, 12, 16), identity_encoder=False,
                   neutral_input=False, time_embedding="learned", time_dim=32),
    DenoiserConfig(architecture="scn", scn_channels=(8, 8), identity_encoder=True),
    DenoiserConfig(channels=(4, 8, 16), decoder_width="next", decoder_convs=(0, 2, 1)),
])
def test_denoiser_shapes_and_conditioning(template, cfg):
    torch.manual_seed(0)
    cfg.signal_dim = 4
    from animateme.diffusion.schedule import DiffusionSchedule
    from animateme.nn import build_denoiser

    m = build_denoiser(template, cfg, DiffusionSchedule())
    n = template.vertices.shape[0]
    x = torch.randn(3, n, 3)
    t = torch.tensor([5, 500, 900])
    s = torch.rand(3, 4)
    nu = torch.randn(3, n, 3)
    with torch.no_grad():
        m.output_conv.weight.normal_()  # the zero-ish init would hide differences
        y = m(x, t, s, nu)
        assert y.shape == (3, n, 3) and torch.isfinite(y).all()
        assert (m(x, t.flip(0), s, nu) - y).abs().max() > 1e-4
        assert (m(x, t, s.flip(0), nu) - y).abs().max() > 1e-4
        if cfg.identity_encoder or cfg.neutral_input:
            assert (m(x, t, s, nu.flip(0)) - y).abs().max() > 1e-4
        y0 = m(x, t, s, None)
        assert y0.shape == (3, n, 3)
        # per-sample independence: sample 0 alone gives the same result as in the batch
        torch.testing.assert_close(m(x[:1], t[:1], s[:1], nu[:1]), y[:1], rtol=1e-4, atol=1e-5)


def test_denoiser_overfits_fixed_batch(template):
    """A tiny model drives the eps-loss of a fixed (x0, t, noise) batch down >= 10x."""
    torch.manual_seed(0)
    n = template.vertices.shape[0]
    m = Denoiser(template, DenoiserConfig(channels=(16, 32, 32), signal_dim=3))
    from animateme.diffusion.schedule import DiffusionSchedule

    sch = DiffusionSchedule()
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(8, n, 3, generator=g)
    noise = torch.randn(8, n, 3, generator=g)
    t = torch.randint(100, 1000, (8,), generator=g)
    s = torch.rand(8, 3, generator=g)
    xt = sch.q_sample(x0, t, noise).float()
    opt = torch.optim.Adam(m.parameters(), lr=6e-3)
    losses = []
    for _ in range(150):
        loss = torch.nn.functional.mse_loss(m(xt, t, s, None), noise)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[0] / min(losses[-10:]) >= 10, (losses[0], losses[-10:])


def test_hierarchy_roundtrip_and_validation(template):
    h = Hierarchy.from_template(template)
    h2 = Hierarchy.from_arrays(h.to_arrays())
    assert h2.level_sizes == h.level_sizes
    for a, b in zip(h.spirals, h2.spirals):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(h.down + h.up, h2.down + h2.up):
        assert (a != b).nnz == 0
    bad = Hierarchy(h.spirals, h.down[:1], h.up)
    with pytest.raises(ValueError, match="down/up"):
        bad.validate()


def test_denoiser_moves_and_rejects_wrong_vertex_count(template):
    m = Denoiser(template, DenoiserConfig(channels=(4, 8, 8), signal_dim=2)).double()
    n = template.vertices.shape[0]
    y = m(torch.randn(1, n, 3, dtype=torch.float64), torch.tensor([3]), torch.rand(1, 2, dtype=torch.float64), None)
    assert y.dtype == torch.float64
    with pytest.raises(ValueError, match="vertices"):
        m(torch.randn(1, n - 1, 3, dtype=torch.float64), torch.tensor([3]), torch.rand(1, 2), None)


def test_prior_skip_is_the_gaussian_posterior_mean_of_eps(template):
    """With the network's output conv zeroed, eps = sqrt(1 - alpha_bar_t) * x_t exactly."""
    cfg = DenoiserConfig(channels=(8, 16, 16), identity_encoder=False, time_dim=16, index_embedding_dim=4)
    assert cfg.prior_skip
    m = Denoiser(template, cfg)
    with torch.no_grad():
        m.output_conv.weight.zero_()
        m.output_conv.bias.zero_()
    n = template.vertices.shape[0]
    x = torch.randn(3, n, 3)
    t = torch.tensor([0, 500, 999])
    ab = torch.cumprod(1 - torch.linspace(1e-4, 0.02, 1000, dtype=torch.float64), 0)
    want = (1 - ab[t]).sqrt().float().view(-1, 1, 1) * x
    from animateme.diffusion.schedule import DiffusionSchedule

    sig, neu = torch.zeros(3, cfg.signal_dim), torch.zeros(3, n, 3)
    assert torch.allclose(m.eps(x, t, sig, neu, schedule=DiffusionSchedule()), want, atol=1e-6)
    assert torch.allclose(m(x, t, sig, neu), torch.zeros_like(x))  # the network alone: no skip
    # another schedule, another prior term: the network holds none of its own
    ab50 = DiffusionSchedule(num_steps=50).alpha_bar
    t50 = torch.tensor([0, 20, 49])
    torch.testing.assert_close(m.eps(x, t50, sig, neu, schedule=DiffusionSchedule(num_steps=50)),
                               (1 - ab50[t50]).sqrt().float().view(-1, 1, 1) * x)
    # configs saved before the option existed rebuild without it
    old = cfg.to_dict()
    old.pop("prior_skip")
    assert DenoiserConfig.from_dict(old, saved=True).prior_skip is False
    # a partial user config (TOML [model] table, overrides) keeps the default
    assert DenoiserConfig.from_dict({"channels": [8, 16]}).prior_skip is True


@pytest.mark.parametrize("cfg", [
    DenoiserConfig(channels=(8, 16, 16), identity_encoder=True),
    DenoiserConfig(channels=(8, 16, 16), identity_encoder=True, neutral_input=False, index_embedding_dim=0),
    DenoiserConfig(channels=(4, 8, 8), identity_encoder=False, neutral_input=True, index_embedding_dim=4),
    DenoiserConfig(architecture="scn", scn_channels=(8, 16), scn_lengths=(12, 16), identity_encoder=True),
])
def test_prepared_neutral_pass_equals_the_plain_pass(template, cfg):
    """Sampling reuses the neutral's share of the pass (identity code, input-conv response, index
    embedding): the same eps as the plain pass to float rounding, for every row."""
    torch.manual_seed(1)
    cfg.signal_dim = 4
    m = Denoiser(template, cfg).eval()
    n = template.vertices.shape[0]
    x, t, s = torch.randn(4, n, 3), torch.tensor([0, 5, 500, 999]), torch.rand(4, 4)
    nu = torch.randn(2, n, 3)
    with torch.no_grad():
        m.output_conv.weight.normal_()
        prep = m.prepare_neutral(nu)  # two neutrals, each serving two rows
        c0 = cfg.scn_channels[0] if cfg.architecture == "scn" else cfg.channels[0]
        assert prep["neutral_h"].shape == (2, n, c0)
        assert ("identity" in prep) == cfg.identity_encoder
        rows = torch.tensor([0, 0, 1, 1])
        y = m(x, t, s, prepared={k: v[rows] for k, v in prep.items()})
        ref = m(x, t, s, nu[rows])
        torch.testing.assert_close(y, ref, rtol=1e-5, atol=1e-5)
        assert (ref - m(x, t, s, nu[rows.flip(0)])).abs().max() > 1e-3  # the neutral matters
        none = m.prepare_neutral(None, batch=4)
        torch.testing.assert_close(m(x, t, s, prepared=none), m(x, t, s, None), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("cin,cout", [(6, 3), (6, 16)])
def test_spiral_conv_weight_grad_through_a_channel_slice_without_input_grad(template, cin, cout):
    """The input conv's case: the noisy input needs no gradient and the weight is a channel slice
    (forward_channels); dW must still be the naive conv's, and zero outside the slice."""
    torch.manual_seed(3)
    idx = torch.as_tensor(template.spirals[0])
    conv = SpiralConv(cin, cout, idx).double()
    n = idx.shape[0]
    x = torch.randn(n, 5, 2, dtype=torch.float64)
    y = conv.forward_channels(x, 2)
    gy = torch.randn_like(y)
    (gw,) = torch.autograd.grad(y, (conv.weight,), gy)
    full = torch.zeros(n, 5, cin, dtype=torch.float64)
    full[:, :, 2:4] = x
    ref = _naive_spiral(full.transpose(0, 1), idx, conv.weight, conv.bias).transpose(0, 1)
    (rgw,) = torch.autograd.grad(ref, (conv.weight,), gy)
    torch.testing.assert_close(gw, rgw)
    w3 = gw.view(idx.shape[1], cin, cout)
    assert w3[:, 2:4].abs().max() > 1e-3 and w3[:, :2].abs().max() == 0 and w3[:, 4:].abs().max() == 0


@pytest.mark.parametrize("cin,cout", [(6, 8), (24, 3)])
def test_spiral_conv_of_channel_parts_sums_to_the_conv(template, cin, cout):
    torch.manual_seed(2)
    conv = SpiralConv(cin, cout, template.spirals[0])
    x = torch.randn(template.vertices.shape[0], 3, cin)
    k = cin // 3
    parts = conv.forward_channels(x[:, :, :k].contiguous(), 0) + \
        conv.forward_channels(x[:, :, k:].contiguous(), k, bias=False)
    torch.testing.assert_close(parts, conv(x), rtol=1e-5, atol=1e-5)


def test_scn_is_full_resolution_with_growing_spirals_and_a_local_receptive_field(template):
    """The paper's network: no pooling, spiral length and width growing with depth, so an input
    change reaches only vertices within the stacked spirals' reach (the U-Net's coarse levels
    carry it across the whole mesh)."""
    from animateme.mesh.spirals import extend_spirals

    torch.manual_seed(3)
    cfg = DenoiserConfig(architecture="scn", scn_channels=(8, 16, 16), scn_lengths=(9, 9, 12), signal_dim=2,
                         identity_encoder=False, neutral_input=False, index_embedding_dim=0, prior_skip=False)
    m = Denoiser(template, cfg).eval()
    assert [b.conv.length for b in m.layers] == [9, 12] and m.output_conv.length == 12
    assert [b.conv.out_ch for b in m.layers] == [16, 16] and m.input_conv.length == 9
    n = template.vertices.shape[0]
    # every vertex the stack can read from vertex 0: union of spirals applied layer by layer
    reach = {0}
    for L in (12, 12, 9):  # output conv, block 2, input conv (block 1 is at length 9)
        sp = extend_spirals(template.spirals[0], L)
        reach = set(np.unique(sp[sorted(reach)]).tolist())
    sp9 = template.spirals[0]
    reach = set(np.unique(sp9[sorted(reach)]).tolist())
    far = [v for v in range(n) if v not in reach]
    assert far, "the tiny mesh is too small for the test"
    x, t, s = torch.randn(1, n, 3), torch.tensor([300]), torch.rand(1, 2)
    with torch.no_grad():
        m.output_conv.weight.normal_()
        y = m(x, t, s)
        x2 = x.clone()
        x2[0, far] += 5.0
        y2 = m(x2, t, s)
        assert (y2[0, 0] - y[0, 0]).abs().max() < 1e-5  # vertex 0 cannot see the far vertices
        assert (y2 - y).abs().max() > 1e-2  # ... but they do change their own outputs
        u = Denoiser(template, DenoiserConfig(channels=(8, 16, 16), signal_dim=2, identity_encoder=False,
                                              neutral_input=False, prior_skip=False)).eval()
        u.output_conv.weight.normal_()
        assert (u(x2, t, s)[0, 0] - u(x, t, s)[0, 0]).abs().max() > 1e-5  # the U-Net's do reach it
    with pytest.raises(ValueError, match="architecture"):
        Denoiser(template, DenoiserConfig(architecture="transformer"))


def test_extend_spirals_keeps_the_spiral_and_grows_outwards(template):
    from animateme.mesh.spirals import extend_spirals

    sp = np.asarray(template.spirals[0])
    ext = extend_spirals(sp, 20)
    assert ext.shape == (sp.shape[0], 20) and ext.dtype == np.int64
    np.testing.assert_array_equal(ext[:, :sp.shape[1]], sp)
    np.testing.assert_array_equal(extend_spirals(sp, 5), sp[:, :5])
    # interior rows have no repeats, and every new entry is in some first-spiral entry's spiral
    n_unique = np.array([len(set(r)) for r in ext.tolist()])
    assert (n_unique == 20).mean() > 0.8
    for v in range(0, sp.shape[0], 7):
        two_ring = set(np.unique(sp[sp[v]]).tolist())
        four_ring = set(np.unique(sp[sorted(two_ring)]).tolist())
        assert set(ext[v].tolist()) <= four_ring


def test_cat_channels_equals_torch_cat_on_vertex_major_features():
    from animateme.nn.denoiser import _cat_channels

    a, b = torch.randn(50, 4, 16), torch.randn(50, 4, 8)
    out = _cat_channels(a, b)
    assert out.shape == (50, 4, 24)
    assert torch.equal(out, torch.cat([a, b], dim=2))


@pytest.mark.parametrize("arch", ["unet", "scn", "unet-next", "unet-dec0"])
def test_denoiser_gradients_equal_autograds_own_backward(template, arch):
    """The whole network: every parameter's gradient through the spiral convs' hand-written
    backward and the decoder's fused up-sampling (up_spiral_conv) equals autograd's backward of the
    reference forward (up-sample, concatenate, convolve), and the default really takes both."""
    from animateme.diffusion.schedule import DiffusionSchedule
    from animateme.nn import build_denoiser
    from animateme.nn.spiral import autograd_backward

    torch.manual_seed(4)
    cfg = DenoiserConfig(architecture=arch.split("-")[0], channels=(8, 16, 16), scn_channels=(8, 16),
                         scn_lengths=(9, 12), signal_dim=4, decoder_width="next" if "next" in arch else "same",
                         decoder_convs=(1, 1, 1) if "dec0" in arch else (0, 1, 1, 1, 1))
    m = build_denoiser(template, cfg, DiffusionSchedule()).double()
    with torch.no_grad():
        m.output_conv.weight.normal_()
    n = template.vertices.shape[0]
    x, s, nu = torch.randn(3, n, 3).double(), torch.rand(3, 4).double(), torch.randn(3, n, 3).double()
    t = torch.tensor([5, 500, 900])
    params = [p for p in m.parameters() if p.requires_grad]

    def grads():
        y = m(x, t, s, nu)
        return y, torch.autograd.grad((y * torch.linspace(-1, 1, y.numel()).view_as(y).double()).sum(), params)

    y_own, g_own = grads()
    _, g_again = grads()  # the backward's reused workspaces carry nothing from one pass to the next
    assert all(torch.equal(a, b) for a, b in zip(g_own, g_again))
    with autograd_backward():
        y_ref, g_ref = grads()
    names = []
    node = y_own.grad_fn
    seen = [node]
    while seen:
        node = seen.pop()
        if node is not None:
            names.append(type(node).__name__)
            seen.extend(f for f, _ in node.next_functions)
    assert any("SpiralConvFn" in k for k in names)
    assert any("UpSpiralFn" in k for k in names) == arch.startswith("unet")
    torch.testing.assert_close(y_own, y_ref)
    nonzero = 0
    for a, b in zip(g_own, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
        nonzero += int(b.abs().max() > 0)
    assert nonzero > len(params) // 2


def test_decoder_width_next_narrows_before_upsampling_and_old_configs_stay_same(template):
    """decoder_width="next": the bottleneck's and every decoder level's last block output the next
    finer level's width, so each decoder level reads 2x (not 3x) its width; a saved config without
    the field is the old "same" layout (the shipped checkpoints load unchanged)."""
    from animateme.diffusion.schedule import DiffusionSchedule
    from animateme.nn import build_denoiser

    ch = (4, 8, 16)
    same = build_denoiser(template, DenoiserConfig(channels=ch, signal_dim=4, decoder_width="same"),
                          DiffusionSchedule())
    nxt = build_denoiser(template, DenoiserConfig(channels=ch, signal_dim=4, decoder_width="next"),
                         DiffusionSchedule())
    assert [b.conv.out_ch for b in nxt.mid] == [8] and [b.conv.out_ch for b in same.mid] == [16]
    assert [[(b.conv.in_ch, b.conv.out_ch) for b in blocks] for blocks in nxt.dec] == [[], [(16, 4)]]
    assert [[(b.conv.in_ch, b.conv.out_ch) for b in blocks] for blocks in same.dec] == [[], [(24, 8)]]
    assert (nxt.output_conv.in_ch, same.output_conv.in_ch) == (8, 12)
    from animateme.nn.denoiser import count_parameters
    assert count_parameters(nxt) < count_parameters(same)
    assert DenoiserConfig.from_dict({}, saved=True).decoder_width == "same"
    assert DenoiserConfig.from_dict({"decoder_width": "next"}, saved=True).decoder_width == "next"
    with pytest.raises(ValueError, match="decoder_width"):
        build_denoiser(template, DenoiserConfig(channels=ch, decoder_width="wide"), DiffusionSchedule())
    # without a bottleneck block the coarsest level has nothing to narrow: that boundary stays 3x
    nob = build_denoiser(template, DenoiserConfig(channels=ch, signal_dim=4, bottleneck_convs=0,
                                                  decoder_width="next"), DiffusionSchedule())
    assert [[(b.conv.in_ch, b.conv.out_ch) for b in blocks] for blocks in nob.dec] == [[], [(24, 4)]]
    assert DenoiserConfig().decoder_width == "same"


def test_passes_in_two_threads_at_once_match_one_thread(template):
    """The spiral convs' reused scratch buffers are per thread: two threads running the network's
    forward (the output conv's buffered product and slot sum) and backward at the same time get
    exactly what each gets alone."""
    import threading

    from animateme.diffusion.schedule import DiffusionSchedule
    from animateme.nn import build_denoiser

    torch.manual_seed(0)
    m = build_denoiser(template, DenoiserConfig(channels=(8, 16, 16), signal_dim=4), DiffusionSchedule())
    n = template.vertices.shape[0]
    g = torch.Generator().manual_seed(1)
    inputs = [(torch.randn(6, n, 3, generator=g), torch.randint(0, 1000, (6,), generator=g),
               torch.rand(6, 4, generator=g)) for _ in range(2)]

    def run(i):
        x, t, s = inputs[i]
        y = m(x, t, s)
        (gw,) = torch.autograd.grad(y.square().sum(), [m.output_conv.weight])
        with torch.no_grad():
            return y.detach(), gw, m(x, t, s)

    alone = [run(0), run(1)]
    out = [None, None]

    def worker(i):
        for _ in range(20):
            out[i] = run(i)
            if not all(torch.equal(a, b) for a, b in zip(out[i], alone[i])):
                return

    ths = [threading.Thread(target=worker, args=(i,)) for i in range(2)]
    for th in ths:
        th.start()
    for th in ths:
        th.join()
    for i in range(2):
        assert all(torch.equal(a, b) for a, b in zip(out[i], alone[i])), i
