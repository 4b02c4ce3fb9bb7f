"""The DDPM variance schedule (T = 1000, betas linear 1e-4 -> 0.02, as in the paper)."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch


@dataclass(frozen=True)
class ScheduleConfig:
    num_steps: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 0.02
    kind: str = "linear"


class DiffusionSchedule:
    """Precomputed DDPM quantities, all float64 on CPU, indexed by t = 0 .. T-1.

    ``betas[t]`` is the variance added going from step t to t+1 in the paper's 1-based notation
    (the paper's beta_{t+1}); ``alpha_bar[t] = prod_{s<=t} (1 - betas[s])``.
    ``sigma[t]`` is the reverse-process standard deviation (sigma_t^2 = beta_t, DDPM's choice).
    """

    def __init__(self, num_steps: int = 1000, beta_start: float = 1e-4, beta_end: float = 0.02,
                 kind: str = "linear"):
        if kind != "linear":
            raise ValueError(f"schedule kind: expected 'linear', found {kind!r}")
        if num_steps < 2:
            raise ValueError(f"schedule num_steps: expected >= 2, found {num_steps}")
        self.config = ScheduleConfig(num_steps, beta_start, beta_end, kind)
        self.num_steps = num_steps
        self.betas = torch.linspace(beta_start, beta_end, num_steps, dtype=torch.float64)
        self.alphas = 1.0 - self.betas
        self.alpha_bar = torch.cumprod(self.alphas, dim=0)
        self.sigma = self.betas.sqrt()

    def to_dict(self) -> dict:
        return asdict(self.config)

    @classmethod
    def from_dict(cls, d: dict) -> "DiffusionSchedule":
        return cls(**d)

    def _gather(self, values: torch.Tensor, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        v = values.to(like.device)[t.to(like.device).long()].to(like.dtype)
        return v.view(-1, *([1] * (like.dim() - 1)))

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Forward diffusion: sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise. x0 [B, ...], t [B]."""
        ab = self._gather(self.alpha_bar, t, x0)
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise
