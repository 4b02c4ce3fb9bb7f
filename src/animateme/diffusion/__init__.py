"""animateme.diffusion: the DDPM schedule and the samplers (consistent noise and ablations)."""
from .schedule import DiffusionSchedule, ScheduleConfig  # noqa: F401
from .samplers import SAMPLERS, KeyedNoise, SamplerStats, ddim_timesteps, sample  # noqa: F401
