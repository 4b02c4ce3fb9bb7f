"""The training toolkit's shared pieces: the learning-rate schedule and the EMA of weights, used by
the geometry (``animateme.train``), the texture autoencoder and the texture denoiser (issue #14)."""
from __future__ import annotations

import math

import torch

__all__ = ["warmup_lr", "ema_decay", "ema_update_", "EMA", "fused_adam"]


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
    rounding may differ). A checkpoint keeps its optimiser's kind: an older run resumes unfused."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, ValueError):  # a device / dtype without the fused kernel
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)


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
