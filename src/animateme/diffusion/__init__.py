"""animateme.diffusion: the DDPM schedule and the samplers (consistent noise and ablations)."""
from .schedule import DiffusionSchedule, ScheduleConfig  # noqa: F401
from .samplers import (  # noqa: F401
    DEFAULT_STEPS, FEW_STEP_SAMPLERS, SAMPLERS, KeyedNoise, SamplerStats, ddim_timesteps, logsnr_timesteps, sample,
)
