"""Consistent noise sampling and its ablations, checked with mocked noise predictors."""
import pytest
import torch

from animateme.diffusion import DiffusionSchedule, SamplerStats, ddim_timesteps
from animateme.diffusion import sample as _sample
from animateme.errors import AnimateMeError


def sample(*args, branch_step=400, **kw):
    """These tests were written at the paper's t_s = 400 (of T = 1000); ``sample``'s own default is
    None = T (every frame from the shared initial noise, as generate's)."""
    return _sample(*args, branch_step=branch_step, **kw)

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
                                        ("independent", {}), ("dpm++2m-sde", {"steps": 12, "branch_step": 300})])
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
    with pytest.raises(AnimateMeError, match="temperature"):
        sample(mock_eps, signals(1, 2), FRAME, temperature=-0.1)
    with pytest.raises(AnimateMeError, match="sampler"):
        sample(mock_eps, signals(1, 2), FRAME, sampler="nope")
    with pytest.raises(AnimateMeError, match="steps"):
        sample(mock_eps, signals(1, 2), FRAME, steps=50)
    with pytest.raises(AnimateMeError, match="branch-step"):
        sample(mock_eps, signals(1, 2), FRAME, branch_step=2000)
    with pytest.raises(AnimateMeError, match="eta"):
        sample(mock_eps, signals(1, 2), FRAME, sampler="ddim", eta=1.5)
    # None = T: no shared trunk, one batched chain of all frames (T calls)
    st = SamplerStats()
    _sample(mock_eps, signals(1, 3), FRAME, schedule=DiffusionSchedule(num_steps=50), stats=st)
    assert st.network_calls == 50 and st.frame_evaluations == 3 * 50


# ----------------------------------------------------------------------------- one chain at t_s = T

@pytest.mark.parametrize("sampler,kw", [("consistent", {}), ("ddim", {"steps": 20, "eta": 1.0}),
                                        ("dpm++2m", {"steps": 8}), ("dpm++2m-sde", {"steps": 8}),
                                        ("unipc", {"steps": 8})])
def test_one_chain_at_ts_T_is_bit_identical_to_two_phase_and_shared(sampler, kw):
    sched = DiffusionSchedule(num_steps=200)
    T, S, K = sched.num_steps, 2, 5
    one, two = SamplerStats(), SamplerStats()
    a = sample(mock_eps, signals(S, K), FRAME, schedule=sched, sampler=sampler, seed=7, branch_step=T, stats=one, **kw)
    b = sample(mock_eps, signals(S, K), FRAME, schedule=sched, sampler=sampler, seed=7, branch_step=T, stats=two,
               one_chain=False, **kw)
    assert torch.equal(a, b)
    n = kw.get("steps", T)
    assert one.network_calls == n and one.frame_evaluations == S * K * n
    assert two.network_calls == 2 * n and two.frame_evaluations == S * K * n
    if sampler == "consistent":
        shared = sample(mock_eps, signals(S, K), FRAME, schedule=sched, sampler="shared", seed=7, branch_step=T)
        assert torch.equal(a, shared)
    # the frames differ (own signals), and frame 0 is the frame-0 chain of the paper's branching
    assert not torch.allclose(a[:, 0], a[:, -1])
    paper = sample(mock_eps, signals(S, K), FRAME, schedule=sched, sampler=sampler, seed=7, branch_step=T // 2, **kw)
    assert torch.equal(a[:, 0], paper[:, 0]) and not torch.allclose(a[:, -1], paper[:, -1])


def test_one_chain_with_a_real_denoiser_is_shared_bit_for_bit():
    """The same with the spiral U-Net: the one chain is `shared` bit for bit (the same batches); the
    two-phase form calls the network on batches of S and S*(K-1) instead of S*K, and CPU GEMM
    kernels round differently by batch size (~1 ulp), so it matches to float tolerance."""
    from _nn_fixtures import tiny_template

    from animateme.nn import Denoiser, DenoiserConfig

    torch.manual_seed(0)
    sched = DiffusionSchedule(num_steps=30)
    net = Denoiser(tiny_template(), DenoiserConfig(channels=(8, 16, 16), signal_dim=3)).eval()
    n = net.level_sizes[0]
    with torch.no_grad():
        net.output_conv.weight.mul_(10.0)  # a non-trivial eps
    neutral = torch.randn(2, 1, n, 3) * 0.1

    def eps_fn(x, t, c):
        return net.eps(x, t, c["signal"], c["neutral"], schedule=sched)

    cond = {**signals(2, 4), "neutral": neutral}
    with torch.inference_mode():
        a = sample(eps_fn, cond, (n, 3), schedule=sched, seed=1, branch_step=30)
        b = sample(eps_fn, cond, (n, 3), schedule=sched, seed=1, branch_step=30, one_chain=False)
        s = sample(eps_fn, cond, (n, 3), schedule=sched, seed=1, sampler="shared", branch_step=30)
    assert torch.equal(a, s)
    assert torch.allclose(a, b, rtol=0, atol=1e-5)
    assert not torch.allclose(a[:, 0], a[:, -1])


# ----------------------------------------------------------------------------- multistep solvers

def gaussian_eps(sched, mu, s):
    """The exact E[eps | x_t] when every coordinate of the data is N(mu, s^2): x_t = a x0 + sigma eps
    is Gaussian, so E[eps | x_t] = sigma (x_t - a mu) / (a^2 s^2 + sigma^2)."""
    def eps(x, t, cond):
        ab = sched.alpha_bar[t].to(x.dtype).view(-1, 1, 1)
        a, sig = ab.sqrt(), (1 - ab).sqrt()
        return sig * (x - a * mu) / (ab * s * s + sig * sig)
    return eps


def gaussian_flow_endpoint(sched, x_T, mu, s):
    """The probability-flow ODE of Gaussian data is affine: it maps x_T to mu + s (x_T - a_T mu) / sd_T."""
    ab = float(sched.alpha_bar[-1])
    return mu + s * (x_T - ab ** 0.5 * mu) / (ab * s * s + 1 - ab) ** 0.5


@pytest.mark.parametrize("sampler", ["dpm++2m", "unipc"])
@pytest.mark.parametrize("std", [0.1, 0.3, 1.0])
def test_multistep_solvers_solve_the_gaussian_flow(sampler, std):
    """Gaussian data: the exact eps is known and the probability-flow ODE is affine, so the exact
    endpoint of every initial noise is known. The second-order solvers land within a few % of it
    in 10 calls (DDIM-10: 16-40%), and converge with more steps (to the ~0.5% floor of the final
    first-order step from t = 0 at std 0.1)."""
    from animateme.diffusion import KeyedNoise

    sched = DiffusionSchedule()
    mu = 0.7
    eps = gaussian_eps(sched, mu, std)
    x_T = KeyedNoise(4, FRAME, "cpu", torch.float64).draw([0], [0], -1)[0]
    exact = gaussian_flow_endpoint(sched, x_T, mu, std)
    scale = float((exact - mu).abs().max())

    def rel_err(name, n):
        st = SamplerStats()
        out = sample(eps, signals(1, 1), FRAME, sampler=name, steps=n, seed=4, dtype=torch.float64, stats=st)
        assert st.network_calls == n
        return float((out[0, 0] - exact).abs().max()) / scale

    e10, e50, d10 = rel_err(sampler, 10), rel_err(sampler, 50), rel_err("ddim", 10)
    assert e10 < 0.06 and e10 < 0.4 * d10, (e10, d10)
    assert e50 <= e10 and e50 < 0.005, (e10, e50)  # (floor: the final x_0 step from sigma ~ 0.01)


@pytest.mark.parametrize("sampler,spacing", [("dpm++2m", "diffusers"), ("dpm++2m", "ours"), ("unipc", "diffusers"),
                                             ("dpm++2m-sde", "ours")])
def test_multistep_solvers_match_diffusers(sampler, spacing):
    """diffusers' schedulers as an oracle, configured as ours: epsilon prediction, no clipping /
    thresholding, order 2, a first-order final step to sigma = 0; on diffusers' "linspace"
    timesteps (passed to ours) and on our log-SNR ones (passed to diffusers' DPM-Solver)."""
    import diffusers  # a project dependency (the texture autoencoder)

    from animateme.diffusion import KeyedNoise, logsnr_timesteps

    sched = DiffusionSchedule()
    eps = gaussian_eps(sched, 0.4, 0.5)

    def eps2(x, t, cond):  # non-linear in x, and conditioned
        return eps(x, t, cond) + 0.1 * torch.tanh(x) * cond["signal"].sum(-1).view(-1, 1, 1).to(x.dtype)

    cond = signals(1, 1)
    cond["signal"][:] = 0.8
    kw = dict(num_train_timesteps=1000, beta_start=1e-4, beta_end=0.02, beta_schedule="linear", solver_order=2,
              prediction_type="epsilon", thresholding=False, final_sigmas_type="zero", lower_order_final=True,
              timestep_spacing="linspace")
    for n in (6, 12):
        if sampler.startswith("dpm++2m"):
            algo = "sde-dpmsolver++" if sampler.endswith("sde") else "dpmsolver++"
            oracle = diffusers.DPMSolverMultistepScheduler(algorithm_type=algo, solver_type="midpoint", **kw)
        else:  # diffusers' UniPC takes no custom timesteps
            oracle = diffusers.UniPCMultistepScheduler(predict_x0=True, solver_type="bh2", **kw)
        if spacing == "ours":
            oracle.set_timesteps(timesteps=logsnr_timesteps(sched, n))
        else:
            oracle.set_timesteps(n)
        ts = [int(v) for v in oracle.timesteps]
        assert len(ts) == n and (spacing == "ours") == (ts[-1] == 0)
        keyed = KeyedNoise(9, FRAME, "cpu", torch.float64)
        x = keyed.draw([0], [0], -1)
        for t in oracle.timesteps:  # the SDE solver gets our keyed z_t as its variance noise
            kw_noise = {"variance_noise": keyed.draw([0], [0], int(t))} if sampler.endswith("sde") else {}
            x = oracle.step(eps2(x, torch.full((1,), int(t)), {"signal": cond["signal"][:, 0]}), t, x,
                            **kw_noise).prev_sample
        st = SamplerStats()
        ours = sample(eps2, cond, FRAME, sampler=sampler, steps=n, seed=9, dtype=torch.float64, stats=st,
                      timesteps=None if spacing == "ours" else ts)
        assert st.network_calls == n
        assert torch.allclose(ours[0, 0], x[0], rtol=1e-5, atol=1e-5), float((ours[0, 0] - x[0]).abs().max())


@pytest.mark.parametrize("sampler", ["dpm++2m", "dpm++2m-sde", "unipc"])
def test_multistep_branching_carries_the_solver_history(sampler):
    """Frames branched from frame 0 continue its multistep trajectory: with identical conditions
    they land exactly on frame 0; with their own conditions they differ."""
    st = SamplerStats()
    same = sample(mock_eps, signals(2, 4, same=True), FRAME, sampler=sampler, steps=10, seed=2, branch_step=400,
                  stats=st)
    for k in range(1, 4):
        assert torch.equal(same[:, k], same[:, 0])
    from animateme.diffusion import logsnr_timesteps

    after = sum(t < 400 for t in logsnr_timesteps(DiffusionSchedule(), 10))
    assert 0 < after < 10
    assert st.network_calls == 10 + after and st.frame_evaluations == 2 * (10 + after * 3)
    own = sample(mock_eps, signals(2, 4), FRAME, sampler=sampler, steps=10, seed=2, branch_step=400)
    assert not torch.allclose(own[:, 0], own[:, -1])
    assert torch.equal(sample(mock_eps, signals(2, 4), FRAME, sampler=sampler, steps=10, seed=2, branch_step=400), own)


@pytest.mark.parametrize("steps", [10, 25])
def test_sde_solver_samples_the_gaussian_data_distribution(steps):
    """The SDE solver is stochastic: with the exact eps of N(mu, std^2) data its samples (over many
    noise keys) have that mean and spread (the ODE solvers map noise to the same distribution;
    DDIM-10's first-order error shrinks the spread)."""
    sched = DiffusionSchedule()
    mu, std = 0.7, 0.3
    eps = gaussian_eps(sched, mu, std)
    S = 300
    out = sample(eps, signals(S, 1), FRAME, sampler="dpm++2m-sde", steps=steps, seed=5, dtype=torch.float64)
    assert abs(float(out.mean()) - mu) < 0.03
    assert abs(float(out.std()) / std - 1.0) < 0.06, float(out.std())
    ode = sample(eps, signals(S, 1), FRAME, sampler="dpm++2m", steps=steps, seed=5, dtype=torch.float64)
    assert abs(float(ode.std()) / std - 1.0) < 0.06
    ddim = sample(eps, signals(S, 1), FRAME, sampler="ddim", steps=10, seed=5, dtype=torch.float64)
    assert float(ddim.std()) < 0.9 * std
