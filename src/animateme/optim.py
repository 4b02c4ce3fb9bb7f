"""The training toolkit's shared pieces: the learning-rate schedule and the EMA of weights, used by
the geometry (``animateme.train``), the texture autoencoder and the texture denoiser (issue #14)."""
from __future__ import annotations

import contextlib
import math

import torch

__all__ = ["warmup_lr", "ema_decay", "ema_update_", "EMA", "fused_adam", "flush_denormals", "zero_subnormals_",
           "SUBNORMAL_SWEEP_EVERY"]


def warmup_lr(step: int, total: int, warmup: int, lr: float, lr_final: float, schedule: str = "cosine") -> float:
    """LR of optimisation step ``step`` (0-based) of ``total``: linear warm-up to ``lr`` over
    ``warmup`` steps, then ``schedule`` -- "cosine" (to ``lr_final`` at ``total``), "exponential"
    (geometric to ``lr_final``) or "constant"."""
    if warmup > 0 and step < warmup:
        return lr * (step + 1) / warmup
    if schedule == "constant":
        return lr
    span = max(1, total - warmup)
    frac = min(1.0, max(0.0, (step - warmup) / span))
    if schedule == "cosine":
        return lr_final + 0.5 * (lr - lr_final) * (1 + math.cos(math.pi * frac))
    return lr * (lr_final / lr) ** frac


def fused_adam(params, lr: float, weight_decay: float = 0.0) -> torch.optim.Adam:
    """``torch.optim.Adam`` with ``fused=True`` (one kernel over all parameters) where torch has it
    for the parameters' device, else the default implementation. On the CPU the default runs a
    Python loop of ~10 ops per parameter: 3.1 ms a step for the default denoiser's 53 tensors
    against 0.6 ms fused (docs/NOTES.md, session 9). The update is the same formula (float
    rounding may differ). A checkpoint keeps its optimiser's kind: an older run resumes unfused.

    ``weight_decay`` > 0 is decoupled (AdamW's w <- w - lr * weight_decay * w, torch's
    ``decoupled_weight_decay=True``). Adam's own L2 term is divided by each weight's gradient
    scale, so weights with small data gradients are pulled to zero at full step size: with
    1e-3 the U-Net's coarse levels died within 2,000 steps (65% of the weights below float32's
    normal range; docs/NOTES.md, session 11). A run resumed from a checkpoint keeps the kind its
    optimiser state was saved with."""
    params = list(params)
    kw = dict(lr=lr, weight_decay=weight_decay)
    if weight_decay > 0:
        kw["decoupled_weight_decay"] = True
    try:
        return torch.optim.Adam(params, fused=True, **kw)
    except (RuntimeError, ValueError):  # a device / dtype without the fused kernel
        return torch.optim.Adam(params, **kw)


@contextlib.contextmanager
def flush_denormals():
    """Treat float32 values below the normal range (< 1.2e-38) as 0 on the CPU for the block,
    then restore the previous mode. Arithmetic on such subnormal values is 10-100x slower on x86:
    a run whose weights and Adam moments had decayed into that range trained at 42 frames/s
    instead of 436, and 13x faster from the same checkpoint with this on (1 thread; docs/NOTES.md,
    session 11). torch sets the mode for the calling thread only, so with several threads the
    pool's other threads still compute with subnormals: :func:`zero_subnormals_` keeps a run's
    state free of them. A no-op where torch cannot set the mode."""
    before = _flushes_subnormals()
    on = torch.set_flush_denormal(True)
    try:
        yield on
    finally:
        if on and not before:
            torch.set_flush_denormal(False)


def _flushes_subnormals() -> bool:
    """Whether the calling thread flushes subnormals now (a subnormal result comes out 0)."""
    return bool((torch.tensor(torch.finfo(torch.float32).tiny) / 4).item() == 0.0)


_EXPONENT_BITS = {torch.float32: (torch.int32, 0x7F800000), torch.float64: (torch.int64, 0x7FF0000000000000),
                  torch.float16: (torch.int16, 0x7C00), torch.bfloat16: (torch.int16, 0x7F80)}


@torch.no_grad()
def zero_subnormals_(tensors) -> int:
    """Set the subnormal entries (exponent bits 0, mantissa not) of floating-point ``tensors`` to
    0, in place; returns how many there were. The test runs on the bits (an integer view), so it
    holds whatever the threads' flush modes are. The trainer sweeps its weights, EMA and Adam
    moments with it every :data:`SUBNORMAL_SWEEP_EVERY` steps, so that no thread of a
    multi-threaded run computes with them for longer than that."""
    n = 0
    for t in tensors:
        if not (torch.is_tensor(t) and t.dtype in _EXPONENT_BITS) or t.numel() == 0:
            continue
        itype, exp = _EXPONENT_BITS[t.dtype]
        bits = t.detach().view(itype)
        sub = ((bits & exp) == 0) & ((bits & ~exp) != 0) & (bits != torch.iinfo(itype).min)  # not -0.0
        k = int(sub.sum())
        if k:
            bits.masked_fill_(sub, 0)
            n += k
    return n


SUBNORMAL_SWEEP_EVERY = 100  # a sweep of the default model's state: ~20 ms, a step ~100 ms


def ema_decay(step: int, decay: float) -> float:
    """The EMA decay at update ``step`` (0-based), with warm-up: min(decay, (1 + n) / (10 + n))."""
    return min(float(decay), (1.0 + step) / (10.0 + step))


@torch.no_grad()
def ema_update_(shadow: list[torch.Tensor], params: list[torch.Tensor], decay: float) -> None:
    """shadow <- decay * shadow + (1 - decay) * params, in place (one fused op per tensor list)."""
    torch._foreach_lerp_(shadow, [p.detach() for p in params], 1.0 - decay)


class EMA:
    """Exponential moving average of a model's parameters (warm-up: :func:`ema_decay`)."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.names = [n for n, _ in model.named_parameters()]
        self.shadow = [p.detach().clone() for p in model.parameters()]

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        ema_update_(self.shadow, list(model.parameters()), ema_decay(step, self.decay))

    def state_dict(self, model: torch.nn.Module) -> dict:
        """Full model state dict with parameters replaced by their averages."""
        sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
        for n, s in zip(self.names, self.shadow):
            sd[n] = s.detach().clone()
        return sd

    def load_state_dict(self, sd: dict) -> None:
        for i, n in enumerate(self.names):
            self.shadow[i].copy_(sd[n])
