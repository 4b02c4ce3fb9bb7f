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
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np
import torch

from .schedule import DiffusionSchedule

EpsFn = Callable[[torch.Tensor, torch.Tensor, Mapping[str, torch.Tensor]], torch.Tensor]

SAMPLERS = ("consistent", "independent", "shared", "ddim")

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


@torch.no_grad()
def sample(
    eps_fn: EpsFn,
    cond: Mapping[str, torch.Tensor],
    frame_shape: tuple[int, ...],
    *,
    schedule: DiffusionSchedule | None = None,
    sampler: str = "consistent",
    seed: int = 0,
    branch_step: int = 400,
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
):
    """Sample S animations of K frames.

    Args:
        eps_fn: the noise predictor, see the module docstring.
        cond: per-frame conditions, tensors with leading dims [S, K] (or [S, 1] to broadcast).
            Must contain at least one tensor with a real K dimension, or ``cond["_frames"]``.
        frame_shape: the shape of one frame, e.g. (N, 3).
        sampler: one of ``SAMPLERS``.
        seed: noise seed; sample s of a call with ``seed`` always gets the same noise.
        branch_step: t_s, the number of final steps that frames 1..K-1 are denoised over.
        steps: DDIM steps (``ddim`` only; default 50).
        eta: DDIM stochasticity (0 deterministic, 1 DDPM-like).
        temperature: scales every noise draw (the initial noise and each step's z_t); 1 samples
            the learned distribution, < 1 trades diversity for samples closer to the conditional
            mean (0: the noise-free trajectory, one deterministic output per condition).
        sample_ids: noise keys of the S samples (default 0..S-1).
    Returns:
        ``[S, K, *frame_shape]`` denoised frames (in the model's normalised space), and with
        ``return_branch_state`` also the frame-0 state at the branch step ``[S, *frame_shape]``.
    """
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler: expected one of {', '.join(SAMPLERS)}, found {sampler!r}")
    if not 0.0 <= float(temperature) <= 2.0:
        raise ValueError(f"temperature: expected a value in [0, 2], found {temperature}")
    sched = schedule or DiffusionSchedule()
    T = sched.num_steps
    if not 0 <= branch_step <= T:
        raise ValueError(f"branch_step: expected 0..{T}, found {branch_step}")
    S, K = _cond_dims(cond)
    device = device or next(iter(cond.values())).device
    cond = {k: v.to(device) for k, v in cond.items() if not k.startswith("_")}
    sample_ids = list(range(S)) if sample_ids is None else [int(s) for s in sample_ids]
    if len(sample_ids) != S:
        raise ValueError(f"sample_ids: expected {S} ids, found {len(sample_ids)}")
    stats = stats if stats is not None else SamplerStats()
    call = _Caller(eps_fn, cond, stats, max_batch)
    noise = KeyedNoise(seed, frame_shape, device, dtype, scale=temperature)

    if sampler == "ddim":
        ts = ddim_timesteps(T, steps or 50)
    else:
        if steps not in (None, T):
            raise ValueError(f"steps: the {sampler} sampler runs all {T} steps; use --sampler ddim for fewer")
        ts = list(range(T - 1, -1, -1))
    total = len(ts)

    def step(x, i, s_idx, k_idx, noise_frames, repeat=1):
        """Step trajectory position i; with ``repeat`` > 1 each noise draw serves that many rows."""
        t = ts[i]
        eps = call(x, t, s_idx, k_idx)
        last = i == total - 1
        stoch = sampler != "ddim" or eta > 0
        z = None
        if stoch and not last:
            rows = s_idx.tolist()[::repeat]
            z = noise.draw([sample_ids[s] for s in rows], noise_frames[::repeat], t)
            if repeat > 1:
                z = z.repeat_interleave(repeat, dim=0)
        if sampler == "ddim":
            t_prev = ts[i + 1] if not last else -1
            return _ddim_step(sched, x, eps, t, t_prev, eta, z)
        return _ddpm_step(sched, x, eps, t, z)

    ar_s = torch.arange(S, device=device)

    if sampler in ("independent", "shared"):
        s_idx = ar_s.repeat_interleave(K)
        k_idx = torch.arange(K, device=device).repeat(S)
        keys_k = k_idx.tolist() if sampler == "independent" else [0] * (S * K)
        x = noise.draw([sample_ids[s] for s in s_idx.tolist()], keys_k, -1)
        for i in range(total):
            x = step(x, i, s_idx, k_idx, keys_k)
            if progress:
                progress(i + 1, total)
        out = x.view(S, K, *frame_shape)
        return (out, None) if return_branch_state else out

    # consistent / ddim: frame 0 over the whole trajectory, the others branch at t_s.
    # The branch index: first trajectory position whose timestep is below t_s (the last t_s steps).
    branch_i = next((i for i, t in enumerate(ts) if t < branch_step), total)
    zeros_k = [0] * S
    k0 = torch.zeros(S, dtype=torch.long, device=device)
    x0 = noise.draw(sample_ids, zeros_k, -1)
    branch_state = x0.clone() if branch_i == 0 else None
    for i in range(total):
        x0 = step(x0, i, ar_s, k0, zeros_k)
        if i + 1 == branch_i:
            branch_state = x0.clone()
        if progress:
            progress(i + 1, total + (total - branch_i if K > 1 else 0))
    out = torch.empty((S, K, *frame_shape), dtype=dtype, device=device)
    out[:, 0] = x0
    if K > 1:
        s_idx = ar_s.repeat_interleave(K - 1)
        k_idx = torch.arange(1, K, device=device).repeat(S)
        x = branch_state.repeat_interleave(K - 1, dim=0)
        keys0 = [0] * (S * (K - 1))  # the shared z_t of frame 0's chain
        for j, i in enumerate(range(branch_i, total)):
            x = step(x, i, s_idx, k_idx, keys0, repeat=K - 1)
            if progress:
                progress(total + j + 1, total + (total - branch_i))
        out[:, 1:] = x.view(S, K - 1, *frame_shape)
    return (out, branch_state) if return_branch_state else out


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
