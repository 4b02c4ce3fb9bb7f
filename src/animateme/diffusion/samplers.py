"""Samplers for frame-wise diffusion models: consistent noise sampling (the paper's §3.4) and ablations.

All samplers are shape-agnostic: a frame is any tensor shape (``[N, 3]`` deformations of a mesh,
``[C, H, W]`` texture latents...). The model is called as ``eps_fn(x, t, cond)`` with

- ``x``    ``[B, *frame_shape]`` noisy frames,
- ``t``    ``int64 [B]`` 0-based timestep indices (0 .. T-1; the paper's t = index + 1),
- ``cond`` a dict of tensors with leading dimension B (the rows of the per-frame conditions
  selected for this batch, e.g. ``signal [B, M]`` and ``neutral [B, N, 3]``),

and returns the predicted noise ``[B, *frame_shape]``.

Conditions are given per animation and frame: a dict of tensors with leading dims ``[S, K]``
(S animations/samples, K frames); a tensor with leading dims ``[S, 1]`` is broadcast over frames.

Noise is *keyed*: the draw for (seed, sample, frame, step) comes from its own generator, so a
sample's result does not depend on how many other samples are batched with it or on the batch
chunking (up to floating-point summation order of the network itself), and the consistent sampler
reuses exactly the same z_t for every frame without storing T noise tensors.

Samplers
--------
``consistent`` (default): one initial noise eps and one z_t sequence (z at the last step = 0) shared
by all frames of an animation. Frame 0 is denoised over all T steps; at the branch step t_s its
partially denoised state is copied to frames 1..K-1, which are denoised over the last t_s steps in
parallel, each with its own condition and the shared z_t. Network evaluations: T (batch S) +
t_s (batch S·(K-1)); frame-evaluations per animation T + t_s·(K-1).

``independent``: every frame its own full chain with its own noise (the naive ablation): K·T.

``shared``: the same eps and z_t for all frames, full chains, no branching (ablation): K·T.

``ddim``: consistent noise on a DDIM trajectory of ``steps`` steps (eta = 0 deterministic ... 1
DDPM-like), frame 0 over the whole trajectory, the other frames branching at the same fraction
of the trajectory as t_s / T.

``dpm++2m``: DPM-Solver++(2M) (Lu et al. 2022), the second-order multistep solver of the
probability-flow ODE in data (x_0) prediction, on ``steps`` network calls; consistent noise = the
shared keyed initial noise of the animation (the ODE adds none). Frame 0 runs the whole trajectory;
at the branch position the other frames copy its state *and* its solver history (the previous
x_0 estimate), so a branched frame continues the same multistep trajectory.

``dpm++2m-sde``: SDE-DPM-Solver++(2M) (Lu et al. 2022; the "sde-dpmsolver++" of diffusers), the
same multistep data prediction on the reverse SDE: every step adds the step's keyed noise z_t,
shared by all frames of an animation as in the consistent DDPM sampler (so temperature scales it).

``unipc``: UniPC (Zhao et al. 2023), the B(h) = e^h - 1 ("bh2") predictor-corrector of order 2 in
data prediction: each step's network output corrects the state it was evaluated at (no extra
calls) before the order-2 predictor moves on. Consistent noise and branching as ``dpm++2m``.

``ddim`` evaluates at ``ddim_timesteps(T, steps)`` (evenly spaced indices from T-1 down to 0);
the multistep solvers at ``logsnr_timesteps(schedule, steps)`` (evenly spaced in log-SNR from T-1
down to 0). Each takes a final first-order step from t = 0 (sigma ~ 0.01) to the clean sample, so
``steps`` is the number of network calls. Log-SNR spacing because time-uniform spacing's last
steps span a large log-SNR range and err at small data std, and diffusers' "linspace" spacing
stops at about T/steps and jumps to sigma = 0 from there, shrinking the data's spread (measured
on Gaussian data with the exact eps: docs/NOTES.md "Measurements moved from code comments").

Whenever the branch step leaves no shared trunk (t_s >= T for ``consistent`` and every
few-step sampler, i.e. the branch position is the very start of the trajectory) all K frames of
an animation run as one batched chain from the shared initial noise: ``steps`` (or T) calls of
K rows per animation instead of twice as many (frame 0's chain, then the others'). The output is
``shared``'s bit for bit and the two-phase form's up to the network's float rounding (CPU GEMMs
round ~1 ulp differently by batch size; bit for bit with a row-wise eps), since every frame's
chain reads only the shared noise and its own condition.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np
import torch

from ..errors import AnimateMeError
from .schedule import DiffusionSchedule

EpsFn = Callable[[torch.Tensor, torch.Tensor, Mapping[str, torch.Tensor]], torch.Tensor]

SAMPLERS = ("consistent", "independent", "shared", "ddim", "dpm++2m", "dpm++2m-sde", "unipc")
# samplers that run a trajectory of ``steps`` network calls (the others run all T steps)
FEW_STEP_SAMPLERS = ("ddim", "dpm++2m", "dpm++2m-sde", "unipc")
MULTISTEP_SAMPLERS = ("dpm++2m", "dpm++2m-sde", "unipc")
DEFAULT_STEPS = {"ddim": 10, "dpm++2m": 20, "dpm++2m-sde": 10, "unipc": 20}
#: what generate and demo use unless told (session 23): deterministic DDIM over 10 network calls,
#: at :data:`animateme.diffusion.settings.DDIM_TEMPERATURE`. Cross-validated against the previous
#: default (dpm++2m-sde-10 at temperature 1, the fastest sampler within 5% of the paper's DDPM-1000)
#: on 48 held-out animations: the same error a take and a mean of takes, takes 27% more varied
#: (README "How good is it"). ``animateme evaluate`` keeps dpm++2m-sde-10 at temperature 1, the
#: model's learned distribution, as the paper's table scores it.
DEFAULT_SAMPLER = "ddim"

_MASK64 = (1 << 64) - 1


def _mix(*values: int) -> int:
    """A splitmix64-style hash of integers -> a 63-bit seed (deterministic across platforms)."""
    h = 0x9E3779B97F4A7C15
    for v in values:
        h = (h ^ (int(v) & _MASK64)) & _MASK64
        h = (h + 0x9E3779B97F4A7C15) & _MASK64
        z = h
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
        h = z ^ (z >> 31)
    return h & ((1 << 63) - 1)


class KeyedNoise:
    """Standard normal noise addressed by (sample, frame, step); ``step = -1`` is the initial noise."""

    def __init__(self, seed: int, frame_shape: tuple[int, ...], device, dtype=torch.float32,
                 scale: float = 1.0):
        self.seed = int(seed)
        self.scale = float(scale)
        self.frame_shape = tuple(frame_shape)
        self.device = device
        self.dtype = dtype
        self._gen = torch.Generator(device="cpu")

    def draw(self, samples: list[int], frames: list[int], step: int) -> torch.Tensor:
        """``[len(samples), *frame_shape]``: one draw per (sample, frame) pair at ``step``."""
        out = torch.empty((len(samples), *self.frame_shape), dtype=torch.float32)
        for i, (s, k) in enumerate(zip(samples, frames)):
            self._gen.manual_seed(_mix(self.seed, s, k, step))
            out[i] = torch.randn(self.frame_shape, generator=self._gen)
        if self.scale != 1.0:
            out.mul_(self.scale)
        return out.to(device=self.device, dtype=self.dtype)


@dataclass
class SamplerStats:
    """Counts the work a sampler did: sequential network calls and frame-evaluations."""

    network_calls: int = 0
    frame_evaluations: int = 0
    timesteps: list[int] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"network_calls": self.network_calls, "frame_evaluations": self.frame_evaluations}


def _select_cond(cond: Mapping[str, torch.Tensor], s_idx: torch.Tensor, k_idx: torch.Tensor) -> dict:
    out = {}
    for name, v in cond.items():
        kk = k_idx if v.shape[1] > 1 else torch.zeros_like(k_idx)
        out[name] = v[s_idx, kk]
    return out


class _Caller:
    """Calls eps_fn in chunks of at most ``max_batch`` frames and counts the work."""

    def __init__(self, eps_fn: EpsFn, cond, stats: SamplerStats, max_batch: int):
        self.eps_fn = eps_fn
        self.cond = cond
        self.stats = stats
        self.max_batch = max(1, int(max_batch))

    def __call__(self, x: torch.Tensor, t: int, s_idx: torch.Tensor, k_idx: torch.Tensor) -> torch.Tensor:
        self.stats.network_calls += 1
        self.stats.frame_evaluations += x.shape[0]
        outs = []
        for a in range(0, x.shape[0], self.max_batch):
            b = min(a + self.max_batch, x.shape[0])
            tt = torch.full((b - a,), t, dtype=torch.long, device=x.device)
            outs.append(self.eps_fn(x[a:b], tt, _select_cond(self.cond, s_idx[a:b], k_idx[a:b])))
        return outs[0] if len(outs) == 1 else torch.cat(outs, 0)


def _ddpm_step(sched: DiffusionSchedule, x: torch.Tensor, eps: torch.Tensor, t: int,
               z: torch.Tensor | None) -> torch.Tensor:
    """One ancestral DDPM step x_t -> x_{t-1} (0-based t; no noise at t = 0)."""
    alpha = float(sched.alphas[t])
    beta = float(sched.betas[t])
    ab = float(sched.alpha_bar[t])
    mean = (x - (beta / np.sqrt(1.0 - ab)) * eps) / np.sqrt(alpha)
    if t == 0 or z is None:
        return mean
    return mean + float(sched.sigma[t]) * z


def _ddim_step(sched: DiffusionSchedule, x: torch.Tensor, eps: torch.Tensor, t: int, t_prev: int,
               eta: float, z: torch.Tensor | None) -> torch.Tensor:
    """One DDIM step from index t to index t_prev (t_prev = -1 means the clean sample)."""
    ab = float(sched.alpha_bar[t])
    ab_prev = float(sched.alpha_bar[t_prev]) if t_prev >= 0 else 1.0
    x0 = (x - np.sqrt(1.0 - ab) * eps) / np.sqrt(ab)
    sigma = eta * np.sqrt((1.0 - ab_prev) / (1.0 - ab)) * np.sqrt(max(0.0, 1.0 - ab / ab_prev))
    dir_coef = np.sqrt(max(0.0, 1.0 - ab_prev - sigma ** 2))
    out = np.sqrt(ab_prev) * x0 + dir_coef * eps
    if sigma > 0 and z is not None:
        out = out + sigma * z
    return out


def ddim_timesteps(num_steps: int, steps: int) -> list[int]:
    """Descending 0-based timesteps of a DDIM trajectory of ``steps`` steps (always ends at 0)."""
    if not 1 <= steps <= num_steps:
        raise ValueError(f"steps: expected 1..{num_steps}, found {steps}")
    ts = np.unique(np.round(np.linspace(0, num_steps - 1, steps)).astype(int))
    return [int(v) for v in ts[::-1]]


def logsnr_timesteps(sched: DiffusionSchedule, steps: int) -> list[int]:
    """Descending 0-based timesteps evenly spaced in log-SNR lambda_t = log(alpha_t / sigma_t) from
    T-1 to 0 (DPM-Solver's "logSNR" spacing), rounded to the nearest index and kept strictly
    descending; the multistep solvers' default trajectory."""
    T = sched.num_steps
    if not 1 <= steps <= T:
        raise ValueError(f"steps: expected 1..{T}, found {steps}")
    if steps == 1:
        return [T - 1]
    ab = sched.alpha_bar.numpy()
    lam = 0.5 * (np.log(ab) - np.log1p(-ab))  # increasing as t decreases
    targets = np.linspace(lam[-1], lam[0], steps)
    ts = np.clip(np.round(np.interp(targets, lam[::-1], np.arange(T)[::-1])).astype(int), 0, T - 1)
    ts[-1], ts[0] = 0, T - 1
    for j in range(steps - 2, -1, -1):  # strictly descending where rounding collides near t = 0
        ts[j] = max(ts[j], ts[j + 1] + 1)
    if ts[0] > T - 1:
        return ddim_timesteps(T, steps)
    return [int(v) for v in ts]


def _alpha_sigma(sched: DiffusionSchedule, t: int) -> tuple[float, float]:
    """(alpha_t, sigma_t) = (sqrt(alpha_bar), sqrt(1 - alpha_bar)); t = -1 is the clean sample (1, 0)."""
    if t < 0:
        return 1.0, 0.0
    ab = float(sched.alpha_bar[t])
    return float(np.sqrt(ab)), float(np.sqrt(1.0 - ab))


def _lam(sched: DiffusionSchedule, t: int) -> float:
    """Half log-SNR lambda_t = log(alpha_t / sigma_t)."""
    a, s = _alpha_sigma(sched, t)
    return float(np.log(a) - np.log(s))


class _Multistep:
    """DPM-Solver++(2M), its SDE form and UniPC-bh2 (order 2) on a fixed descending trajectory ``ts``.

    ``step(x, eps, i, state, z)`` takes the state x at ``ts[i]``, the network's eps there (and the
    SDE's noise z) and returns (x at ``ts[i+1]`` (the clean sample after the last), new state). The
    state holds the previous x_0 estimates (and for UniPC the pre-corrector sample): tensors with
    the batch dimension of x, so branched frames take a copy of frame 0's (:meth:`expand`)."""

    def __init__(self, kind: str, sched: DiffusionSchedule, ts: list[int]):
        self.kind = kind
        self.sched = sched
        self.ts = list(ts)
        self.n = len(ts)
        self.ab = [_alpha_sigma(sched, t) for t in ts] + [(1.0, 0.0)]
        self.lam = [_lam(sched, t) for t in ts] + [float("inf")]

    @staticmethod
    def expand(state: dict, repeat: int) -> dict:
        out = {}
        for k, v in state.items():
            if isinstance(v, torch.Tensor):
                out[k] = v.repeat_interleave(repeat, dim=0)
            elif isinstance(v, list):
                out[k] = [m.repeat_interleave(repeat, dim=0) for m in v]
            else:
                out[k] = v
        return out

    def x0(self, x: torch.Tensor, eps: torch.Tensor, i: int) -> torch.Tensor:
        a, s = self.ab[i]
        return (x - s * eps) / a

    def step(self, x: torch.Tensor, eps: torch.Tensor, i: int, state: dict, z: torch.Tensor | None = None):
        m = self.x0(x, eps, i)
        if self.kind == "dpm++2m":
            return self._dpm(x, m, i, state)
        if self.kind == "dpm++2m-sde":
            return self._dpm_sde(x, m, i, state, z)
        return self._unipc(x, m, i, state)

    # SDE-DPM-Solver++(2M): x_t = (s_t/s_s) e^{-h} x + a_t (1 - e^{-2h}) D + s_t sqrt(1 - e^{-2h}) z,
    # D as in the ODE solver (midpoint form), z the step's keyed noise.
    def _dpm_sde(self, x, m, i, state, z):
        if i == self.n - 1:
            return m, {}
        (a_t, s_t), (_, s_s) = self.ab[i + 1], self.ab[i]
        h = self.lam[i + 1] - self.lam[i]
        e2 = -np.expm1(-2.0 * h)
        if "m" not in state:
            d = m
        else:
            r = (self.lam[i] - self.lam[i - 1]) / h
            d = (1.0 + 0.5 / r) * m - (0.5 / r) * state["m"]
        out = (s_t / s_s * np.exp(-h)) * x + (a_t * e2) * d
        if z is not None:
            out = out + (s_t * np.sqrt(e2)) * z
        return out, {"m": m}

    # DPM-Solver++(2M): x_t = (s_t/s_s) x - a_t (e^{-h} - 1) D, D = x0 (first / final step) or
    # (1 + 1/(2r)) x0_i - 1/(2r) x0_{i-1}, r = h_{i-1} / h_i.
    def _dpm(self, x, m, i, state):
        if i == self.n - 1:  # the final step to sigma = 0 is first order: the x_0 estimate
            return m, {}
        (a_t, s_t), (_, s_s) = self.ab[i + 1], self.ab[i]
        h = self.lam[i + 1] - self.lam[i]
        c = -np.expm1(-h) * a_t
        if "m" not in state:
            d = m
        else:
            r = (self.lam[i] - self.lam[i - 1]) / h
            d = (1.0 + 0.5 / r) * m - (0.5 / r) * state["m"]
        return (s_t / s_s) * x + c * d, {"m": m}

    # UniPC bh2: R / b system of the paper (Alg. 1-2) at orders 1-2.
    def _coefs(self, i_from: int, i_to: int, order: int, prev: int | None):
        h = self.lam[i_to] - self.lam[i_from]
        hh = -h
        h_phi_1 = np.expm1(hh)
        b_h = np.expm1(hh)
        rks = ([(self.lam[prev] - self.lam[i_from]) / h] if prev is not None else []) + [1.0]
        rks = np.asarray(rks[-order:] if order > 1 else [1.0])
        R, b = [], []
        h_phi_k = h_phi_1 / hh - 1.0
        fact = 1
        for k in range(1, order + 1):
            R.append(rks ** (k - 1))
            b.append(h_phi_k * fact / b_h)
            fact *= k + 1
            h_phi_k = h_phi_k / hh - 1.0 / fact
        return h, h_phi_1, b_h, float(rks[0]), np.stack(R), np.asarray(b)

    def _unipc(self, x, m, i, state):
        if "last" in state:  # corrector: the new output m at ts[i] corrects the predicted x there
            order = state["order"]
            m0 = state["m"][-1]
            (a_t, s_t), (_, s_s) = self.ab[i], self.ab[i - 1]
            h, h_phi_1, b_h, rk, R, b = self._coefs(i - 1, i, order, i - 2 if order > 1 else None)
            xc = (s_t / s_s) * state["last"] - (a_t * h_phi_1) * m0
            if order == 1:
                x = xc - (a_t * b_h * 0.5) * (m - m0)
            else:
                rhos = np.linalg.solve(R, b)
                d1 = (state["m"][-2] - m0) / rk
                x = xc - (a_t * b_h) * (rhos[0] * d1 + rhos[1] * (m - m0))
        ms = (state.get("m", []) + [m])[-2:]
        done = state.get("done", 0)
        order = min(2, self.n - i, done + 1)
        new = {"m": ms, "last": x, "order": order, "done": min(done + 1, 2)}
        if i == self.n - 1:
            return m, new  # the final predictor to sigma = 0 is first order: the x_0 estimate
        (a_t, s_t), (_, s_s) = self.ab[i + 1], self.ab[i]
        h, h_phi_1, b_h, rk, R, b = self._coefs(i, i + 1, order, i - 1 if order > 1 else None)
        xp = (s_t / s_s) * x - (a_t * h_phi_1) * m
        if order > 1:
            d1 = (ms[-2] - m) / rk
            xp = xp - (a_t * b_h * 0.5) * d1
        return xp, new


@torch.no_grad()
def sample(
    eps_fn: EpsFn,
    cond: Mapping[str, torch.Tensor],
    frame_shape: tuple[int, ...],
    *,
    schedule: DiffusionSchedule | None = None,
    sampler: str = "consistent",
    seed: int = 0,
    branch_step: int | None = None,
    steps: int | None = None,
    eta: float = 0.0,
    temperature: float = 1.0,
    sample_ids: list[int] | None = None,
    device=None,
    dtype=torch.float32,
    max_batch: int = 256,
    stats: SamplerStats | None = None,
    return_branch_state: bool = False,
    progress: Callable[[int, int], None] | None = None,
    one_chain: bool = True,
    timesteps: list[int] | None = None,
):
    """Sample S animations of K frames.

    Args:
        eps_fn: the noise predictor, see the module docstring.
        cond: per-frame conditions, tensors with leading dims [S, K] (or [S, 1] to broadcast).
            Must contain at least one tensor with a real K dimension, or ``cond["_frames"]``.
        frame_shape: the shape of one frame, e.g. (N, 3).
        sampler: one of ``SAMPLERS``.
        seed: noise seed; sample s of a call with ``seed`` always gets the same noise.
        branch_step: t_s, the number of final steps that frames 1..K-1 are denoised over (None = T:
            every frame from the shared initial noise; the paper's setting is 400 of 1000).
        steps: network calls of a few-step sampler (``ddim`` and ``dpm++2m-sde`` default 10,
            ``dpm++2m`` / ``unipc`` default 20); the other samplers run all T steps.
        eta: DDIM stochasticity (0 deterministic, 1 DDPM-like).
        temperature: scales every noise draw (the initial noise and each step's z_t); 1 samples
            the learned distribution, < 1 trades diversity for samples closer to the conditional
            mean (0: the noise-free trajectory, one deterministic output per condition).
        sample_ids: noise keys of the S samples (default 0..S-1).
        timesteps: an explicit descending trajectory (0-based indices) for a few-step sampler
            instead of ``ddim_timesteps(T, steps)``.
        one_chain: at t_s >= T (no shared trunk) run all frames as one batched chain (the same
            output as the two-phase form, ``one_chain=False``, at a fraction of the sequential calls).
    Returns:
        ``[S, K, *frame_shape]`` denoised frames (in the model's normalised space), and with
        ``return_branch_state`` also the frame-0 state at the branch step ``[S, *frame_shape]``.
    """
    from .settings import SamplingSettings

    sched = schedule or DiffusionSchedule()
    T = sched.num_steps
    # every check of the sampling arguments is SamplingSettings' (one AnimateMeError naming the flag)
    st = SamplingSettings(sampler, steps, branch_step, eta, temperature).for_schedule(T)
    branch_step, steps, eta, temperature = st.branch_step, st.steps, st.eta, st.temperature
    S, K = _cond_dims(cond)
    device = device or next(iter(cond.values())).device
    cond = {k: v.to(device) for k, v in cond.items() if not k.startswith("_")}
    sample_ids = list(range(S)) if sample_ids is None else [int(s) for s in sample_ids]
    if len(sample_ids) != S:
        raise ValueError(f"sample_ids: expected {S} ids, found {len(sample_ids)}")
    stats = stats if stats is not None else SamplerStats()
    call = _Caller(eps_fn, cond, stats, max_batch)
    noise = KeyedNoise(seed, frame_shape, device, dtype, scale=temperature)

    if sampler in FEW_STEP_SAMPLERS:
        n = steps or DEFAULT_STEPS[sampler]
        if timesteps is not None:
            ts = _check_timesteps(timesteps, T)
        else:
            ts = ddim_timesteps(T, n) if sampler == "ddim" else logsnr_timesteps(sched, n)
    else:
        if timesteps is not None:
            raise AnimateMeError(f"timesteps: the {sampler} sampler runs all {T} steps; use --sampler ddim for "
                                 "an explicit trajectory")
        ts = list(range(T - 1, -1, -1))
    total = len(ts)
    solver = _Multistep(sampler, sched, ts) if sampler in MULTISTEP_SAMPLERS else None
    stoch = sampler not in FEW_STEP_SAMPLERS or (sampler == "ddim" and eta > 0) or sampler == "dpm++2m-sde"

    def step(x, i, s_idx, k_idx, noise_frames, state, repeat=1):
        """Step trajectory position i; with ``repeat`` > 1 each noise draw serves that many rows."""
        t = ts[i]
        eps = call(x, t, s_idx, k_idx)
        last = i == total - 1
        z = None
        if stoch and not last:
            rows = s_idx.tolist()[::repeat]
            z = noise.draw([sample_ids[s] for s in rows], noise_frames[::repeat], t)
            if repeat > 1:
                z = z.repeat_interleave(repeat, dim=0)
        if solver is not None:
            return solver.step(x, eps, i, state, z)
        if sampler == "ddim":
            t_prev = ts[i + 1] if not last else -1
            return _ddim_step(sched, x, eps, t, t_prev, eta, z), state
        return _ddpm_step(sched, x, eps, t, z), state

    ar_s = torch.arange(S, device=device)
    # consistent / few-step: frame 0 over the whole trajectory, the others branch at t_s.
    # The branch index: first trajectory position whose timestep is below t_s (the last t_s steps).
    branch_i = next((i for i, t in enumerate(ts) if t < branch_step), total)
    one = sampler in ("independent", "shared") or (branch_i == 0 and one_chain)
    if progress:  # announce the stage (the calls it will make) before the first call
        progress(0, total if one else total + (total - branch_i if K > 1 else 0))

    if one:
        # one batched chain of all S*K frames (for consistent noise at t_s = T this is exactly
        # `shared`: every frame starts from the shared initial noise and gets the shared z_t)
        s_idx = ar_s.repeat_interleave(K)
        k_idx = torch.arange(K, device=device).repeat(S)
        if sampler == "independent":
            keys_k, rep = k_idx.tolist(), 1
        else:
            keys_k, rep = [0] * (S * K), K
        x = noise.draw([sample_ids[s] for s in s_idx.tolist()[::rep]], keys_k[::rep], -1)
        if rep > 1:
            x = x.repeat_interleave(rep, dim=0)
        branch_state = x.view(S, K, *frame_shape)[:, 0].clone() if return_branch_state else None
        state: dict = {}
        for i in range(total):
            x, state = step(x, i, s_idx, k_idx, keys_k, state, repeat=rep)
            if progress:
                progress(i + 1, total)
        out = x.view(S, K, *frame_shape)
        if sampler in ("independent", "shared"):
            branch_state = None
        return (out, branch_state) if return_branch_state else out

    zeros_k = [0] * S
    k0 = torch.zeros(S, dtype=torch.long, device=device)
    x0 = noise.draw(sample_ids, zeros_k, -1)
    branch_state = x0.clone() if branch_i == 0 else None
    state0: dict = {}
    branch_solver = {}
    for i in range(total):
        x0, state0 = step(x0, i, ar_s, k0, zeros_k, state0)
        if i + 1 == branch_i:
            branch_state = x0.clone()
            branch_solver = state0
        if progress:
            progress(i + 1, total + (total - branch_i if K > 1 else 0))
    out = torch.empty((S, K, *frame_shape), dtype=dtype, device=device)
    out[:, 0] = x0
    if K > 1:
        s_idx = ar_s.repeat_interleave(K - 1)
        k_idx = torch.arange(1, K, device=device).repeat(S)
        x = branch_state.repeat_interleave(K - 1, dim=0)
        state = _Multistep.expand(branch_solver, K - 1)  # the branched frames continue frame 0's history
        keys0 = [0] * (S * (K - 1))  # the shared z_t of frame 0's chain
        for j, i in enumerate(range(branch_i, total)):
            x, state = step(x, i, s_idx, k_idx, keys0, state, repeat=K - 1)
            if progress:
                progress(total + j + 1, total + (total - branch_i))
        out[:, 1:] = x.view(S, K - 1, *frame_shape)
    return (out, branch_state) if return_branch_state else out


def _check_timesteps(timesteps, T: int) -> list[int]:
    ts = [int(t) for t in timesteps]
    if not ts or any(not 0 <= t < T for t in ts) or any(a <= b for a, b in zip(ts, ts[1:])):
        raise ValueError(f"timesteps: expected strictly descending indices in 0..{T - 1}, found {ts[:6]}...")
    return ts


def _cond_dims(cond: Mapping[str, torch.Tensor]) -> tuple[int, int]:
    if not cond:
        raise ValueError("cond: expected at least one per-frame condition tensor")
    S = None
    K = 1
    for name, v in cond.items():
        if v.dim() < 2:
            raise ValueError(f"cond[{name!r}]: expected leading dims [S, K], found shape {tuple(v.shape)}")
        if S is None:
            S = v.shape[0]
        elif v.shape[0] != S:
            raise ValueError(f"cond[{name!r}]: expected {S} samples, found {v.shape[0]}")
        if v.shape[1] != 1:
            if K not in (1, v.shape[1]):
                raise ValueError(f"cond[{name!r}]: expected {K} frames, found {v.shape[1]}")
            K = v.shape[1]
    return int(S), int(K)
