"""The sampling settings, validated in one place (issue #14).

:class:`SamplingSettings` is what geometry and texture sampling take: the sampler (noise plan x
trajectory, see :mod:`animateme.diffusion.samplers`), its number of network calls, the branch step
t_s, eta and the temperature. The object checks what it can on its own when built
(:meth:`SamplingSettings.__post_init__`) and what depends on the model's schedule in
:meth:`SamplingSettings.for_schedule`; every failure is one :class:`animateme.errors.AnimateMeError`
naming the flag. The public functions (``animateme.generate``, ``generate_textured``, the CLI) keep
their loose keyword arguments and build one of these.

The branch step is relative to the schedule: ``branch_step=None`` means the caller's default for a
schedule of T steps -- T for the geometry (every frame from the shared initial noise), 0.8 T for
textures (``texture.generate.default_texture_branch_step``) -- so a model with a 50-step schedule
gets 50 / 40, not an absolute 1000 / 800 it does not have.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import torch

from ..errors import AnimateMeError
from .samplers import DEFAULT_SAMPLER, DEFAULT_STEPS, FEW_STEP_SAMPLERS, SAMPLERS

__all__ = ["SamplingSettings", "split_anchor", "check_temperature", "default_temperature", "sampling_preset",
           "PAPER_BRANCH_FRACTION", "SAMPLING_PRESETS", "DDIM_TEMPERATURE"]

PAPER_BRANCH_FRACTION = 0.4  # the paper's t_s = 400 of T = 1,000 (``branch_step="paper"``)

#: ``animateme generate``'s temperature for deterministic DDIM (eta 0), where it scales only the
#: initial noise that all frames of a take share. The network's map from that noise to a
#: performance contracts: at temperature 1 the takes vary about half as much as real performances
#: do (0.39-0.44x their spread around the class mean), and 1.5 brings them to ~0.6x for ~7% on a
#: take's error (cross-validated, docs/NOTES.md sessions 22-23). It is what geometry sampling
#: (``animateme generate``, the geometry pipeline) uses for DDIM unless told
#: (:meth:`SamplingSettings.for_schedule`); every other sampler, texture sampling, ``sample`` and
#: ``animateme evaluate`` sample at 1.
DDIM_TEMPERATURE = 1.5


SAMPLING_PRESETS = ("paper",)


def sampling_preset(name: str, sampler: str | None = None, steps: int | None = None,
                    branch_step: int | str | None = None) -> tuple[str, int | None, int | str | None]:
    """(sampler, steps, branch_step) of the named sampling preset over the given ones: ``"paper"``
    is DDPM over all T steps with consistent noise and t_s = 0.4 T (``branch_step="paper"``, unless
    a branch step is given), so at temperature 1 (:func:`default_temperature`); it takes no other
    sampler (None: none given) and no ``steps``. What ``animateme generate --preset`` does."""
    if name not in SAMPLING_PRESETS:
        raise AnimateMeError(f"--preset: expected {' | '.join(SAMPLING_PRESETS)}, found {name!r}")
    if sampler not in (None, "consistent") or steps is not None:
        raise AnimateMeError("--preset paper: sets --sampler consistent (all T steps); "
                             f"found --sampler {sampler} --steps {steps}")
    return "consistent", None, branch_step if branch_step is not None else "paper"


def default_temperature(sampler: str, eta: float = 0.0) -> float:
    """``animateme generate``'s temperature when none is given: :data:`DDIM_TEMPERATURE` for
    deterministic DDIM (eta 0), else 1 (the learned distribution; the stochastic samplers draw
    fresh noise every step, and the paper's DDPM samples at 1)."""
    try:
        deterministic = sampler == "ddim" and float(eta) == 0.0
    except (TypeError, ValueError):  # a bad eta: SamplingSettings names it
        deterministic = False
    return DDIM_TEMPERATURE if deterministic else 1.0


def check_temperature(temperature: float, flag: str = "temperature") -> float:
    """A sampling temperature in [0, 2] as float, else a one-line user error naming ``flag``."""
    try:
        t = float(temperature)
    except (TypeError, ValueError):
        raise AnimateMeError(f"{flag}: expected a value in [0, 2], found {temperature!r}") from None
    if not 0.0 <= t <= 2.0:
        raise AnimateMeError(f"{flag}: expected a value in [0, 2], found {temperature:g}")
    return t


@dataclass(frozen=True)
class SamplingSettings:
    """How to sample: ``sampler`` (one of ``SAMPLERS``), ``steps`` (network calls of a few-step
    sampler; None = its ``DEFAULT_STEPS``; the others run all T), ``branch_step`` (t_s; None = the
    caller's default for the schedule, see the module docstring; ``"paper"`` = 0.4 T), ``eta`` (DDIM stochasticity,
    [0, 1]), ``temperature`` (noise scale, [0, 2]; None = the caller's default, resolved by
    :meth:`for_schedule` like the branch step: :func:`default_temperature` for geometry, 1.5 for
    deterministic DDIM, else 1; 1 for textures), ``anchor`` (the neutral anchor: subtract from
    every frame of a take that take's own output at the neutral signal, so the animation starts
    exactly at the given neutral; see :class:`animateme.pipelines.GeometryPipeline` and, in image
    space, :class:`animateme.texture.pipeline.TexturePipeline`)."""

    sampler: str = DEFAULT_SAMPLER
    steps: int | None = None
    branch_step: int | str | None = None
    eta: float = 0.0
    temperature: float | None = None
    anchor: bool = True

    def __post_init__(self):
        from ..utils import check_number

        if self.sampler not in SAMPLERS:
            raise AnimateMeError(f"sampler: expected one of {', '.join(SAMPLERS)}, found {self.sampler!r}")
        if self.steps is not None:
            object.__setattr__(self, "steps", check_number(self.steps, "steps", 1, None, integer=True))
        if self.branch_step is not None and self.branch_step != "paper":
            b = self.branch_step
            if isinstance(b, bool) or not float(b).is_integer() or int(b) < 0:
                raise AnimateMeError(f"branch-step: expected an integer >= 0, found {b}")
            object.__setattr__(self, "branch_step", int(b))
        object.__setattr__(self, "eta", check_number(self.eta, "eta", 0.0, 1.0))
        if self.temperature is not None:  # None: the caller's default, resolved by for_schedule
            object.__setattr__(self, "temperature", check_temperature(self.temperature))
        if not isinstance(self.anchor, (bool, np.bool_)):
            raise AnimateMeError(f"anchor: expected true or false, found {self.anchor!r}")
        object.__setattr__(self, "anchor", bool(self.anchor))

    def for_schedule(self, num_steps: int, default_branch_step: int | None = None,
                     default_temp: float | None = None) -> "SamplingSettings":
        """These settings checked against a schedule of T = ``num_steps`` steps, with the branch step
        resolved (None -> ``default_branch_step``, itself None = T) and the temperature (None ->
        ``default_temp``, itself None = :func:`default_temperature`, the geometry's; the texture
        pipeline passes 1). Raises AnimateMeError."""
        T = int(num_steps)
        b = self.branch_step
        if b is None:
            b = T if default_branch_step is None else int(default_branch_step)
        elif b == "paper":  # the paper's t_s = 400 of T = 1,000
            b = int(round(PAPER_BRANCH_FRACTION * T))
        if not 0 <= b <= T:
            raise AnimateMeError(f"branch-step: expected 0..{T}, found {b}")
        if self.steps is not None and self.sampler not in FEW_STEP_SAMPLERS and self.steps != T:
            raise AnimateMeError(f"steps: the {self.sampler} sampler runs all {T} steps; use --sampler ddim for fewer")
        if self.steps is not None and not 1 <= self.steps <= T:
            raise AnimateMeError(f"steps: expected 1..{T}, found {self.steps}")
        temp = self.temperature
        if temp is None:
            temp = default_temperature(self.sampler, self.eta) if default_temp is None else float(default_temp)
        return replace(self, branch_step=b, temperature=temp)

    def network_steps(self, num_steps: int) -> int:
        """Trajectory length: ``steps`` (or the sampler's default) of a few-step sampler, else T."""
        if self.sampler in FEW_STEP_SAMPLERS:
            return int(self.steps or DEFAULT_STEPS[self.sampler])
        return int(num_steps)

    def sample_kwargs(self) -> dict:
        """The keyword arguments of :func:`animateme.diffusion.samplers.sample` (after
        :meth:`for_schedule`, so ``branch_step`` is an int)."""
        if self.branch_step is None:
            raise AnimateMeError("branch-step: resolve the settings for the model's schedule first (for_schedule)")
        kw = asdict(self)
        kw.pop("anchor")  # the pipeline's, not the sampler's
        return kw

    @property
    def anchored(self) -> bool:
        """Whether the pipelines anchor the takes: ``anchor`` with a sampler whose frames
        share their noise (every one but ``independent``, whose frames' offsets are unrelated)."""
        return self.anchor and self.sampler != "independent"

    def anchor_signal(self, signal: torch.Tensor) -> tuple[torch.Tensor, bool]:
        """The signal [S, K, M] a pipeline samples under these settings, and whether one neutral
        (zero) frame was appended to it: the anchor of takes whose frame 0 is not the neutral
        (when every take's frame 0 is, frame 0 is the anchor). See :func:`split_anchor`."""
        extra = self.anchored and not bool((signal[:, 0] == 0).all())
        if extra:
            signal = torch.cat([signal, signal.new_zeros(signal.shape[0], 1, signal.shape[2])], dim=1)
        return signal, extra

    def replace(self, **changes) -> "SamplingSettings":
        """A copy with ``changes`` (validated again)."""
        return replace(self, **changes)


def split_anchor(x: torch.Tensor, extra: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """The K frames [S, K, ...] of takes sampled under :meth:`SamplingSettings.anchor_signal`'s
    signal, and each take's anchor, its output at the neutral signal [S, 1, ...]."""
    return (x[:, :-1], x[:, -1:]) if extra else (x, x[:, :1])
