"""The geometry sampling pipeline: a trained denoiser, its schedule and its normalisation composed
into one object that owns the sampling loop (neutral + expression signal -> deformations).

As a diffusers pipeline composes a model and a scheduler, :class:`GeometryPipeline` composes the
:class:`~animateme.nn.Denoiser` (the network alone), the
:class:`~animateme.diffusion.schedule.DiffusionSchedule` it was trained with (from the
checkpoint's ``schedule_config``) and the :class:`~animateme.checkpoint.Normalisation` of its
inputs and outputs, and runs :func:`animateme.diffusion.samplers.sample` (the noise plan and the
trajectory of a :class:`~animateme.diffusion.settings.SamplingSettings`) in the network's units.
``animateme.generate`` composes it with the texture pipeline
(:class:`animateme.texture.pipeline.TexturePipeline`) and the exporters.
"""
from __future__ import annotations

import numpy as np
import torch

from .checkpoint import LoadedModel, Normalisation, load_checkpoint
from .diffusion.samplers import SamplerStats, sample
from .diffusion.schedule import DiffusionSchedule
from .diffusion.settings import SamplingSettings, split_anchor

__all__ = ["GeometryPipeline"]


class GeometryPipeline:
    """Deformations float32 [S, K, N, 3] (metres) of neutrals under expression signals.

    ``model``: a :class:`~animateme.nn.Denoiser` (eval mode); ``schedule``: the schedule it was
    trained with; ``normalisation``: its input / output normalisation; ``classes``: the signal's M
    expression names in order (optional); ``template``: the mesh Template (optional);
    ``default_branch_step``: t_s when the settings leave it None (None = T: every frame from the
    shared initial noise, :data:`animateme.generation.DEFAULT_BRANCH_STEP`).

    **The neutral anchor** (``SamplingSettings.anchor``, on by default): every frame of a take is
    denoised from the same noise, and the network turns that noise into a small deformation of its
    own even where the signal asks for none (about 0.25 mm at frame 0 for the shipped model, where
    the data's deformation is exactly 0). That offset is common to the take's frames, so it is
    subtracted from all of them: the take's own output at the neutral signal -- frame 0 when every
    take starts at the neutral (signal 0, as every progression and a timeline from ``neutral``
    do), else one extra neutral frame sampled with the same noise (1 / K more work). The animation
    then starts exactly at the given neutral, and every frame is closer to the data (docs/NOTES.md,
    "Session 10"). The ``independent`` sampler gives each frame its own noise, so it is not anchored.
    """

    def __init__(self, model: torch.nn.Module, schedule: DiffusionSchedule, normalisation: Normalisation, *,
                 classes: list | None = None, template=None, default_branch_step: int | None = None):
        self.model = model
        self.schedule = schedule
        self.normalisation = normalisation
        self.classes = list(classes) if classes is not None else None
        self.template = template
        self.default_branch_step = default_branch_step

    @classmethod
    def from_checkpoint(cls, checkpoint=None, device=None) -> "GeometryPipeline":
        """From a checkpoint path, a loaded :class:`~animateme.checkpoint.LoadedModel`, or None
        (the shipped model)."""
        lm = load_checkpoint(checkpoint, device)
        if isinstance(lm, GeometryPipeline):
            return lm
        return cls(lm.model, lm.schedule, lm.normalisation, classes=lm.classes, template=lm.template)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @property
    def num_steps(self) -> int:
        """T of the model's schedule."""
        return int(self.schedule.num_steps)

    def resolve(self, settings: SamplingSettings | None = None) -> SamplingSettings:
        """``settings`` (default: the defaults) checked against this schedule, branch step resolved."""
        return (settings or SamplingSettings()).for_schedule(self.num_steps, self.default_branch_step)

    def eps_fn(self, neutral_n: torch.Tensor, signal: torch.Tensor, shared: bool):
        """The sampler's ``(eps_fn(x, t, cond), cond)`` for normalised neutrals ``neutral_n`` [S, N, 3]
        and signals [S, K, M]. The neutral's share of every pass (identity code, its input-conv
        response) is computed once per sample (``shared``: one neutral for all, once) instead of at
        every step for every frame: the same eps to float rounding."""
        net, schedule = self.model, self.schedule
        samples = signal.shape[0]
        if hasattr(net, "prepare_neutral"):
            prep = net.prepare_neutral(neutral_n[:1] if shared else neutral_n)
            keys = sorted(prep)
            cond = {"signal": signal,
                    **{k: (v.expand(samples, *v.shape[1:]) if shared else v)[:, None] for k, v in prep.items()}}

            def eps_fn(x, t, c):
                return net.eps(x, t, c["signal"], prepared={k: c[k] for k in keys}, schedule=schedule)
        else:
            cond = {"signal": signal, "neutral": neutral_n[:, None].contiguous()}

            def eps_fn(x, t, c):
                return net.eps(x, t, c["signal"], c["neutral"], schedule=schedule)
        return eps_fn, cond

    def __call__(self, neutral: np.ndarray, signal: np.ndarray, *, samples: int = 1, seed: int = 0,
                 settings: SamplingSettings | None = None, sample_ids=None, max_batch: int = 256,
                 stats: SamplerStats | None = None, progress=None) -> np.ndarray:
        """Sample: ``neutral`` [N, 3] (shared) or [S, N, 3] (one per sample), metres, in the
        template's orientation; ``signal`` [K, M] (shared) or [S, K, M]. Sample s uses noise key
        ``sample_ids[s]`` (default s) of ``seed``. ``progress``: the sampler's ``progress(network
        calls done, total)``. Returns deformations float32 [S, K, N, 3], metres."""
        settings = self.resolve(settings)
        dev = self.device
        norm = self.normalisation
        neu = norm.normalise_neutral(torch.as_tensor(np.asarray(neutral, np.float32))).to(dev)
        sig = torch.as_tensor(np.asarray(signal, np.float32), device=dev)
        if neu.dim() == 2:
            neu = neu.expand(samples, *neu.shape)
        if sig.dim() == 2:
            sig = sig.expand(samples, *sig.shape)
        sig, extra = settings.anchor_signal(sig)
        sig_e = sig  # the expression signal of every frame (the signal prior's input, without style codes)
        if getattr(self.model, "style_codes", None) is not None:  # each take its own style code, every frame
            keys = range(sig.shape[0]) if sample_ids is None else sample_ids
            z = self.model.draw_styles(list(keys), seed, settings.temperature).to(sig.device, sig.dtype)
            sig = torch.cat([sig, z[:, None, :].expand(-1, sig.shape[1], -1)], dim=2)
        frame_shape = tuple(neu.shape[1:])
        with torch.inference_mode():
            eps_fn, cond = self.eps_fn(neu, sig.contiguous(), shared=np.asarray(neutral).ndim == 2)
            x = sample(eps_fn, cond, frame_shape, schedule=self.schedule, seed=seed, **settings.sample_kwargs(),
                       sample_ids=sample_ids, device=dev, max_batch=max_batch, stats=stats, progress=progress)
            d = norm.denormalise(x.float(), sig_e)
            if settings.anchored:
                d, ref = split_anchor(d, extra)
                d = d - ref
        return d.float().cpu().numpy()


def as_pipeline(model) -> GeometryPipeline:
    """A GeometryPipeline from a pipeline, a LoadedModel, a checkpoint path or None (shipped)."""
    if isinstance(model, GeometryPipeline):
        return model
    if isinstance(model, LoadedModel) or hasattr(model, "normalisation"):
        return GeometryPipeline(model.model, model.schedule, model.normalisation, classes=model.classes,
                                template=model.template)
    return GeometryPipeline.from_checkpoint(model)
