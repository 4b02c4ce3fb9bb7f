"""animateme.diffusion: the DDPM schedule and the samplers (consistent noise and ablations)."""
from .schedule import DiffusionSchedule, ScheduleConfig  # noqa: F401
