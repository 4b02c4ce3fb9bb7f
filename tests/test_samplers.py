"""Consistent noise sampling and its ablations, checked with mocked noise predictors."""
import pytest
import torch

from animateme.diffusion import DiffusionSchedule, SamplerStats, ddim_timesteps, sample

N = 7
FRAME = (N, 3)


def mock_eps(x, t, cond):
    """A deterministic, elementwise 'network' whose output depends on x, t and the signal."""
    sig = cond["signal"].sum(-1).view(-1, 1, 1)
    return 0.4 * torch.tanh(x) + 0.2 * sig + 1e-4 * t.view(-1, 1, 1).to(x.dtype)


def signals(S, K, same=False):
    p = torch.linspace(0, 1, K)
    if same:
        p = torch.full((K,), 0.7)
    e = torch.zeros(S, K, 3)
    e[:, :, 1] = p
    return {"signal": e}


def test_identical_conditions_give_identical_frames():
    out = sample(mock_eps, signals(2, 5, same=True), FRAME, seed=3)
    assert out.shape == (2, 5, N, 3)
    for k in range(1, 5):
        assert torch.equal(out[:, k], out[:, 0])
    # the two samples differ: different (eps, z) draws
    assert not torch.allclose(out[0], out[1])


def test_frames_start_from_frame0_at_branch_step():
    seen = {}

    def recorder(x, t, cond):
        seen.setdefault(int(t[0]), []).append(x.clone())
        return mock_eps(x, t, cond)

    ts = 400
    out, branch = sample(recorder, signals(1, 4), FRAME, seed=1, branch_step=ts, return_branch_state=True)
    first, second = seen[ts - 1]  # frame 0's own call, then the branched frames' first call
    assert first.shape[0] == 1 and second.shape[0] == 3
    for row in second:
        assert torch.equal(row, first[0])
    assert torch.equal(branch[0], first[0])
    assert out.shape == (1, 4, N, 3)
    # above the branch step only frame 0 is evaluated
    assert all(len(v) == 1 and v[0].shape[0] == 1 for t, v in seen.items() if t >= ts)


def test_network_evaluation_counts():
    T, ts, K, S = 1000, 400, 6, 2
    st = SamplerStats()
    sample(mock_eps, signals(S, K), FRAME, seed=0, branch_step=ts, stats=st)
    assert st.network_calls == T + ts
    assert st.frame_evaluations == S * (T + ts * (K - 1))
    st = SamplerStats()
    sample(mock_eps, signals(S, K), FRAME, sampler="independent", seed=0, stats=st)
    assert st.network_calls == T
    assert st.frame_evaluations == S * K * T
    st = SamplerStats()
    sample(mock_eps, signals(S, K), FRAME, sampler="ddim", steps=50, seed=0, stats=st)
    assert st.network_calls == 50 + 20
    assert st.frame_evaluations == S * (50 + 20 * (K - 1))


def test_independent_and_shared_differ_from_consistent():
    c = sample(mock_eps, signals(1, 4), FRAME, seed=5)
    i = sample(mock_eps, signals(1, 4), FRAME, seed=5, sampler="independent")
    s = sample(mock_eps, signals(1, 4), FRAME, seed=5, sampler="shared")
    assert not torch.allclose(c[:, 1:], i[:, 1:])
    # independent frames with identical signals still differ (own noise); shared ones do not
    same = signals(1, 3, same=True)
    ii = sample(mock_eps, same, FRAME, seed=5, sampler="independent")
    ss = sample(mock_eps, same, FRAME, seed=5, sampler="shared")
    assert not torch.allclose(ii[0, 0], ii[0, 1])
    assert torch.equal(ss[0, 0], ss[0, 1])
    # frame 0 of every sampler uses the same initial noise and z_t
    assert torch.equal(c[:, 0], s[:, 0]) and torch.equal(c[:, 0], i[:, 0])


def test_seeds_reproduce_and_differ():
    a = sample(mock_eps, signals(2, 3), FRAME, seed=11)
    b = sample(mock_eps, signals(2, 3), FRAME, seed=11)
    c = sample(mock_eps, signals(2, 3), FRAME, seed=12)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_samples_do_not_depend_on_batching():
    both = sample(mock_eps, signals(3, 4), FRAME, seed=2, max_batch=2)
    alone = sample(mock_eps, signals(1, 4), FRAME, seed=2, sample_ids=[2])
    assert torch.equal(both[2], alone[0])


def test_ddim_eta0_is_deterministic_function_of_initial_noise():
    a = sample(mock_eps, signals(1, 3), FRAME, sampler="ddim", steps=20, seed=4)
    b = sample(mock_eps, signals(1, 3), FRAME, sampler="ddim", steps=20, seed=4, eta=1.0)
    assert a.shape == (1, 3, N, 3)
    assert not torch.allclose(a, b)
    assert ddim_timesteps(1000, 50)[0] == 999 and ddim_timesteps(1000, 50)[-1] == 0


def test_ddpm_recovers_known_x0_with_oracle():
    """With the exact noise of a known clean sample x0 the reverse chain lands on x0."""
    sched = DiffusionSchedule()
    target = torch.randn(1, N, 3)

    def oracle(x, t, cond):
        ab = sched.alpha_bar[t].to(x.dtype).view(-1, 1, 1)
        return (x - ab.sqrt() * target) / (1 - ab).sqrt()

    out = sample(oracle, signals(1, 3), FRAME, sampler="ddim", steps=50, seed=0, dtype=torch.float64)
    assert torch.allclose(out[0, 0].float(), target[0], atol=1e-4)
    out = sample(oracle, signals(1, 2), FRAME, seed=0, dtype=torch.float64)
    assert torch.allclose(out[0, 1].float(), target[0], atol=1e-3)


@pytest.mark.parametrize("sampler,kw", [("consistent", {"branch_step": 300}), ("ddim", {"steps": 20, "eta": 1.0}),
                                        ("independent", {})])
def test_temperature_scales_the_output_of_a_linear_model(sampler, kw):
    """With an eps model linear in x and no other input, every sampler is a linear map of all its
    noise draws, so scaling the draws by the temperature scales the result by it exactly."""
    def linear_eps(x, t, cond):
        return (0.3 + 1e-4 * t.view(-1, 1, 1).to(x.dtype)) * x

    cond = signals(2, 3)
    one = sample(linear_eps, cond, FRAME, sampler=sampler, seed=5, dtype=torch.float64, **kw)
    half = sample(linear_eps, cond, FRAME, sampler=sampler, seed=5, temperature=0.5, dtype=torch.float64, **kw)
    default = sample(linear_eps, cond, FRAME, sampler=sampler, seed=5, temperature=1.0, dtype=torch.float64, **kw)
    assert torch.equal(one, default)
    assert torch.allclose(half, 0.5 * one, rtol=1e-9, atol=1e-12)
    assert one.abs().max() > 1e-3


def test_temperature_zero_is_one_deterministic_take():
    out = sample(mock_eps, signals(3, 4), FRAME, sampler="ddim", steps=10, seed=1, temperature=0.0)
    assert torch.equal(out[0], out[1]) and torch.equal(out[0], out[2])
    other_seed = sample(mock_eps, signals(1, 4), FRAME, sampler="ddim", steps=10, seed=9, temperature=0.0)
    assert torch.equal(other_seed[0], out[0])
    warm = sample(mock_eps, signals(3, 4), FRAME, sampler="ddim", steps=10, seed=1, temperature=0.7)
    assert not torch.equal(warm[0], warm[1])


def test_bad_arguments():
    with pytest.raises(ValueError, match="temperature"):
        sample(mock_eps, signals(1, 2), FRAME, temperature=-0.1)
    with pytest.raises(ValueError, match="sampler"):
        sample(mock_eps, signals(1, 2), FRAME, sampler="nope")
    with pytest.raises(ValueError, match="steps"):
        sample(mock_eps, signals(1, 2), FRAME, steps=50)
    with pytest.raises(ValueError, match="branch_step"):
        sample(mock_eps, signals(1, 2), FRAME, branch_step=2000)
