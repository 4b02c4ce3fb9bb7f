"""The texture sampling pipeline: autoencoder + latent denoiser + schedule -> texture sequences.

The texture counterpart of :class:`animateme.pipelines.GeometryPipeline`: it composes the
:class:`~animateme.texture.autoencoder.TextureAutoencoder` (neutral texture -> latent, latents
-> textures), the :class:`~animateme.texture.ldm.TextureDenoiser` (the network alone) and the
:class:`~animateme.diffusion.schedule.DiffusionSchedule` it was trained with, and runs the one
sampler shared with the geometry (:func:`animateme.diffusion.samplers.sample`) on the latents.
"""
from __future__ import annotations

import numpy as np
import torch

from ..diffusion.samplers import SamplerStats, sample
from ..diffusion.schedule import DiffusionSchedule
from ..diffusion.settings import SamplingSettings, split_anchor
from ..errors import AnimateMeError
from .autoencoder import images_to_tensor, tensor_to_images

__all__ = ["TexturePipeline", "label_from_signal", "default_texture_branch_step", "TEXTURE_BRANCH_STEP",
           "TEXTURE_TEMPERATURE"]

# Texture t_s of T = 1000 (0.8 T on another schedule): the texture LDM commits to a frame's content
# earlier in the reverse process than the geometry (docs/NOTES.md "Default branch steps").
TEXTURE_BRANCH_STEP = 800
# Textures are sampled at the texture LDM's learned distribution when the settings leave the
# temperature None (geometry's deterministic DDIM defaults to 1.5, animateme.diffusion.settings).
TEXTURE_TEMPERATURE = 1.0


def default_texture_branch_step(model) -> int:
    """:data:`TEXTURE_BRANCH_STEP` for the model's schedule (800 of T = 1000; the same fraction of
    a shorter one). ``model``: anything with a ``schedule`` (a TextureModel, a TexturePipeline)."""
    T = int(model.schedule.num_steps)
    return int(round(TEXTURE_BRANCH_STEP * T / 1000.0))


def label_from_signal(signal: np.ndarray) -> np.ndarray:
    """Class weights [.., M] from an expression signal [.., K, M]: the per-class maximum over
    frames, scaled so the strongest class is 1 (all zeros for an all-zero signal)."""
    s = np.asarray(signal, np.float32)
    mx = np.abs(s).max(axis=-2)
    top = mx.max(axis=-1, keepdims=True)
    return np.where(top > 0, mx / np.maximum(top, 1e-12), 0.0).astype(np.float32)


class TexturePipeline:
    """Texture sequences uint8 [S, K, H, W, 3] from neutral textures and expression signals.

    ``autoencoder``, ``denoiser``: the texture model's networks (eval mode); ``schedule``: the
    schedule the denoiser was trained with; ``classes``: the signal's M expression names;
    ``layout``: the UV layout (optional here, used by the exporters). ``default_branch_step``: t_s
    when the settings leave it None (None = :func:`default_texture_branch_step`, 0.8 T).

    **The neutral anchor** (``SamplingSettings.anchor``, default on; not for the ``independent``
    sampler), as the geometry's: every frame of a take shares its noise, and the decoded frames
    share an error of their own (the autoencoder's reconstruction of the face and the noise's
    offset: frame 0 is not the given neutral texture). Each frame is therefore returned as the
    given neutral texture plus its change from the take's own neutral-signal frame (frame 0 when
    the signal starts at the neutral, else one extra neutral frame with the same noise), in the
    decoder's float output before rounding. Unchanged texels are then the neutral's exactly; the
    latents (``return_latents``) are the raw ones. Measured in docs/NOTES.md, "Session 10".
    """

    def __init__(self, autoencoder, denoiser, schedule: DiffusionSchedule, *, classes, layout=None,
                 default_branch_step: int | None = None):
        self.autoencoder = autoencoder
        self.denoiser = denoiser
        self.schedule = schedule
        self.classes = list(classes)
        self.layout = layout
        self.default_branch_step = (default_texture_branch_step(self) if default_branch_step is None
                                    else int(default_branch_step))

    @classmethod
    def from_model(cls, model) -> "TexturePipeline":
        """From a loaded :class:`~animateme.texture.ldm.TextureModel` (or pass a pipeline through)."""
        if isinstance(model, TexturePipeline):
            return model
        return cls(model.autoencoder, model.denoiser, model.schedule, classes=model.classes, layout=model.layout)

    @classmethod
    def from_checkpoint(cls, checkpoint=None, device=None) -> "TexturePipeline":
        """From a texture checkpoint path, a loaded TextureModel or pipeline, or None (the shipped
        model, ``animateme/assets/animateme_texture.pt``)."""
        from .ldm import TextureModel, load_texture_model

        if isinstance(checkpoint, (TexturePipeline, TextureModel)):
            return cls.from_model(checkpoint)
        from ..utils import resolve_device

        return cls.from_model(load_texture_model(checkpoint, device=resolve_device(device)))

    @property
    def size(self) -> int:
        """The textures' side H = W in texels."""
        return int(self.autoencoder.config.size)

    @property
    def device(self) -> torch.device:
        return next(self.denoiser.parameters()).device

    @property
    def num_steps(self) -> int:
        return int(self.schedule.num_steps)

    def resolve(self, settings: SamplingSettings | None = None) -> SamplingSettings:
        """``settings`` (default: the defaults) checked against this schedule, branch step resolved."""
        return (settings or SamplingSettings()).for_schedule(self.num_steps, self.default_branch_step,
                                                        default_temp=TEXTURE_TEMPERATURE)

    def _inputs(self, neutral_texture, signal, label, samples):
        size, m = self.size, len(self.classes)
        nt = np.asarray(neutral_texture)
        if nt.ndim == 3:
            nt = nt[None]
        if nt.ndim != 4 or nt.shape[1:] != (size, size, 3):
            raise AnimateMeError(f"neutral texture: expected uint8 [{size},{size},3] (the model's size), found "
                                 f"shape {list(np.shape(neutral_texture))}")
        if nt.dtype != np.uint8:
            nt = np.clip(np.rint(nt * 255.0 if nt.max(initial=0) <= 1.0 else nt), 0, 255).astype(np.uint8)
        sig = np.asarray(signal, np.float32)
        if sig.ndim == 2:
            sig = sig[None]
        if sig.ndim != 3 or sig.shape[-1] != m or sig.shape[1] < 1:
            raise AnimateMeError(f"signal: expected float [K,{m}] or [S,K,{m}], found shape {list(np.shape(signal))}")
        if not np.all(np.isfinite(sig)):
            raise AnimateMeError("signal: expected finite values, found NaN/inf")
        lab = label_from_signal(sig) if label is None else np.asarray(label, np.float32)
        if lab.ndim == 1:
            lab = lab[None]
        if lab.ndim != 2 or lab.shape[-1] != m:
            raise AnimateMeError(f"label: expected float [{m}] or [S,{m}], found shape {list(np.shape(label))}")
        S = samples or max(len(nt), len(sig), len(lab))
        for name, arr in (("neutral texture", nt), ("signal", sig), ("label", lab)):
            if len(arr) not in (1, S):
                raise AnimateMeError(f"{name}: expected 1 or {S} samples, found {len(arr)}")
        return nt, sig, lab, S

    def __call__(self, neutral_texture, signal, label=None, *, samples: int | None = None, seed: int = 0,
                 settings: SamplingSettings | None = None, sample_ids=None, max_batch: int = 64,
                 stats: SamplerStats | None = None, progress=None, return_latents: bool = False):
        """Sample: ``neutral_texture`` uint8 [H,W,3] (shared) or [S,H,W,3]; ``signal`` float
        [K,M] (shared) or [S,K,M] (one-hot x progression x intensity in this model's classes);
        ``label`` class weights [M] or [S,M] (default :func:`label_from_signal`); ``samples`` S
        (default: from the leading dims, else 1). Returns uint8 [S,K,H,W,3] (and the latents
        [S,K,C,h,w] with ``return_latents``)."""
        settings = self.resolve(settings)
        nt, sig, lab, S = self._inputs(neutral_texture, signal, label, samples)
        size, m = self.size, len(self.classes)
        dev = self.device
        ae, den, schedule = self.autoencoder, self.denoiser, self.schedule
        with torch.inference_mode():
            z0_all = ae.encode_images(nt, device=dev).to(dev)              # [S|1,C,h,w]
            z0 = z0_all.expand(S, *z0_all.shape[1:]) if len(z0_all) == 1 else z0_all
            sig_t = torch.as_tensor(sig, device=dev)
            sig_t = sig_t.expand(S, *sig_t.shape[1:]) if len(sig_t) == 1 else sig_t
            sig_t, extra = settings.anchor_signal(sig_t)
            lab_t = torch.as_tensor(lab, device=dev)
            lab_t = lab_t.expand(S, m) if len(lab_t) == 1 else lab_t
            cond = {"signal": sig_t.contiguous(), "label": lab_t[:, None].contiguous(),
                    "neutral": z0[:, None].contiguous()}

            def eps_fn(x, t, c):
                return den.eps(x, t, c["signal"], c["label"], c["neutral"], schedule=schedule)

            frame_shape = tuple(z0.shape[1:])
            y = sample(eps_fn, cond, frame_shape, schedule=schedule, seed=seed, **settings.sample_kwargs(),
                       sample_ids=sample_ids, device=dev, max_batch=max_batch, stats=stats,
                       progress=progress)                                  # [S,K,C,h,w]
            K = y.shape[1]
            z = den.from_target(y.reshape(S * K, *frame_shape), z0.repeat_interleave(K, 0))
            x = ae.decode_float(z).reshape(S, K, 3, size, size)
            if settings.anchored:  # the neutral anchor, in image space before rounding (class docstring)
                x, ref = split_anchor(x, extra)
                x = x - ref + images_to_tensor(nt, dev)[:, None]           # [S|1,1,3,H,W] neutral
                z = z.reshape(S, K, *frame_shape)[:, :x.shape[1]].reshape(-1, *frame_shape)
                K = x.shape[1]
            imgs = tensor_to_images(x.reshape(S * K, 3, size, size)).reshape(S, K, size, size, 3)
        if return_latents:
            return imgs, z.reshape(S, K, *frame_shape).float().cpu()
        return imgs
