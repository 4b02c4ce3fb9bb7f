"""The DDPM variance schedule (T = 1000, betas linear 1e-4 -> 0.02, as in the paper)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch


@dataclass(frozen=True)
class ScheduleConfig:
    """The noise schedule's own config, saved beside a model's (``schedule_config`` of a geometry
    checkpoint, ``schedule`` of a texture one). T is ``num_steps`` everywhere in the package."""

    num_steps: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 0.02
    kind: str = "linear"

    # names under which model configs saved before the schedule had its own config carried it
    # (DenoiserConfig.diffusion_steps, the texture LDMConfig.num_train_steps / num_steps): read, never written
    OLD_NAMES = {"diffusion_steps": "num_steps", "num_train_steps": "num_steps"}
    MODEL_KEYS = ("diffusion_steps", "num_train_steps", "num_steps", "beta_start", "beta_end")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "schedule config") -> "ScheduleConfig":
        """From a saved dict (old names read); an unknown key is a ValueError naming ``where``."""
        from ..utils import renamed

        d = renamed(dict(d), cls.OLD_NAMES)
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {unknown}; expected some of "
                             f"{sorted(f.name for f in fields(cls))}")
        return cls(**d)

    @classmethod
    def split_model_config(cls, d: dict) -> tuple[dict, "ScheduleConfig | None"]:
        """A model config dict saved before the schedule had its own config -> (the model config
        without its schedule keys, the ScheduleConfig they described; None if it had none)."""
        keys = [k for k in cls.MODEL_KEYS if k in d]
        rest = {k: v for k, v in d.items() if k not in keys}
        if not keys:
            return rest, None
        return rest, cls.from_dict({k: d[k] for k in keys})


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
        self._coefs: dict = {}  # (name, device) -> float32 [T], see _coef

    def to_dict(self) -> dict:
        return asdict(self.config)

    @classmethod
    def from_dict(cls, d: dict) -> "DiffusionSchedule":
        return cls.from_config(ScheduleConfig.from_dict(d))

    @classmethod
    def from_config(cls, config: ScheduleConfig) -> "DiffusionSchedule":
        return cls(int(config.num_steps), float(config.beta_start), float(config.beta_end), config.kind)

    def _coef(self, name: str, values, device=None) -> torch.Tensor:
        """``values()`` [T] as float32 on ``device``, computed once and cached under ``name``."""
        key = (name, str(torch.device(device) if device is not None else torch.device("cpu")))
        if key not in self._coefs:
            self._coefs[key] = values().float().to(device)
        return self._coefs[key]

    def prior_coef(self, device=None) -> torch.Tensor:
        """sqrt(1 - alpha_bar_t) as float32 [T] on ``device`` (cached): the prior skip's coefficients."""
        return self._coef("prior", lambda: (1.0 - self.alpha_bar).sqrt(), device)

    def prior_skip(self, out: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``out + sqrt(1 - alpha_bar_t) * x_t`` for a network output ``out`` and its input x_t
        [B, ...], t [B]: the exact E[eps | x_t] under a unit-Gaussian prior on the clean sample, to
        which a network with a prior skip adds only the correction (the geometry
        ``DenoiserConfig.prior_skip``, the texture ``LDMConfig.prior_skip``)."""
        coef = self.prior_coef(x_t.device)[t.to(x_t.device).long()]
        return out + coef.view(-1, *([1] * (x_t.dim() - 1))).to(out.dtype) * x_t

    def v_coef(self, device=None) -> torch.Tensor:
        """sqrt(alpha_bar_t) as float32 [T] on ``device`` (cached): the v parameterisation's
        coefficient on the network's output (:meth:`v_to_eps`)."""
        return self._coef("v", lambda: self.alpha_bar.sqrt(), device)

    def v_to_eps(self, v: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The noise from a prediction of v = sqrt(alpha_bar_t) eps - sqrt(1 - alpha_bar_t) x0
        (Salimans & Ho 2022): eps = sqrt(1 - alpha_bar_t) x_t + sqrt(alpha_bar_t) v, i.e. the prior
        skip plus the output scaled by sqrt(alpha_bar_t). x_t, v [B, ...], t [B]."""
        shape = (-1, *([1] * (x_t.dim() - 1)))
        ti = t.to(x_t.device).long()
        a = self.v_coef(x_t.device)[ti].view(shape).to(v.dtype)
        return self.prior_skip(a * v, x_t, t)

    def snr(self) -> torch.Tensor:
        """The signal-to-noise ratio alpha_bar_t / (1 - alpha_bar_t) [T], float64."""
        return self.alpha_bar / (1.0 - self.alpha_bar)

    def loss_weights(self, prediction: str = "eps", min_snr: float = 0.0) -> torch.Tensor | None:
        """Per-step weights [T] (float64) on the eps MSE that give the training loss of a network
        predicting ``prediction`` ("eps" or "v"), with Min-SNR-gamma weighting when ``min_snr`` > 0
        (Hang et al. 2023); None for the plain eps MSE (eps prediction, no Min-SNR).

        The eps error e relates to the clean-sample error by |x0 error|^2 = |e|^2 / SNR_t and to the
        v error by |v error|^2 = |e|^2 / alpha_bar_t. So the v MSE is the eps MSE weighted by
        1 / alpha_bar_t (= (SNR + 1) / SNR), and Min-SNR-gamma, which weights the clean-sample MSE by
        min(SNR_t, gamma), is the eps MSE weighted by min(SNR_t, gamma) / SNR_t whatever the network
        predicts (for v: the v MSE weighted by min(SNR_t, gamma) / (SNR_t + 1), as in the paper)."""
        if prediction not in ("eps", "v"):
            raise ValueError(f"prediction: expected 'eps' or 'v', found {prediction!r}")
        if min_snr < 0:
            raise ValueError(f"min_snr: expected >= 0, found {min_snr!r}")
        snr = self.snr()
        if min_snr > 0:
            return torch.clamp(snr, max=float(min_snr)) / snr
        if prediction == "v":
            return 1.0 / self.alpha_bar
        return None

    def _gather(self, values: torch.Tensor, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        v = values.to(like.device)[t.to(like.device).long()].to(like.dtype)
        return v.view(-1, *([1] * (like.dim() - 1)))

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Forward diffusion: sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise. x0 [B, ...], t [B]."""
        ab = self._gather(self.alpha_bar, t, x0)
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise
