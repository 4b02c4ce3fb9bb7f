"""The texture autoencoder: a small KL-regularised ``diffusers.AutoencoderKL`` trained from scratch.

Images are uint8 [B,H,W,3] outside and float [-1,1] [B,3,H,W] inside; latents are the encoder's
posterior mean (or a sample) times ``latent_scale`` (1 / std of the training latents, like
Stable Diffusion's 0.18215), so the diffusion model sees latents of about unit variance.
With ``block_out_channels`` of length L the latent is ``latent_channels x H/2^(L-1) x W/2^(L-1)``
(default (32, 64, 64): 4 x 32 x 32 for 128 x 128 textures).

``diffusers`` is imported lazily (only when a model is built), so the geometry package works
without it.
"""
from __future__ import annotations

import contextlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from ..errors import AnimateMeError
from ..optim import warmup_lr
from ..utils import from_known_fields

__all__ = ["AEConfig", "TextureAutoencoder", "train_autoencoder", "images_to_tensor", "tensor_to_images",
           "require_diffusers"]


def require_diffusers():
    """Import diffusers or raise a one-line AnimateMeError saying how to install it."""
    try:
        import diffusers
    except ImportError:
        raise AnimateMeError("diffusers: expected the 'diffusers' package for the texture models "
                             "(pip install diffusers), found it missing") from None
    return diffusers


@dataclass
class AEConfig:
    """Architecture and training of the texture autoencoder (saved as JSON in checkpoints)."""

    size: int = 128
    block_out_channels: tuple = (32, 64, 64)
    latent_channels: int = 4
    layers_per_block: int = 1
    norm_num_groups: int = 16
    kl_weight: float = 1e-6
    l2_weight: float = 1.0
    lr: float = 1e-3
    batch_size: int = 8
    steps: int = 2000
    warmup: int = 50

    def __post_init__(self):
        self.block_out_channels = tuple(int(c) for c in self.block_out_channels)
        self.validate()

    def validate(self):
        def bad(name, expected):
            raise AnimateMeError(f"AEConfig.{name}: expected {expected}, found {getattr(self, name)!r}")

        if int(self.size) < 8 or int(self.size) & (int(self.size) - 1):
            bad("size", "a power of two >= 8")
        if not self.block_out_channels or any(c < 1 for c in self.block_out_channels):
            bad("block_out_channels", "positive channel counts")
        if any(c % int(self.norm_num_groups) for c in self.block_out_channels):
            bad("norm_num_groups", "a divisor of every block's channels")
        if int(self.size) >> (len(self.block_out_channels) - 1) < 2:
            bad("block_out_channels", "fewer blocks for this texture size")
        if int(self.latent_channels) < 1:
            bad("latent_channels", "an integer >= 1")
        if int(self.steps) < 0 or int(self.batch_size) < 1:
            bad("steps", "steps >= 0 and batch_size >= 1")

    @property
    def downsample(self) -> int:
        return 2 ** (len(self.block_out_channels) - 1)

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        s = int(self.size) // self.downsample
        return (int(self.latent_channels), s, s)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["block_out_channels"] = list(self.block_out_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "AEConfig":
        return from_known_fields(cls, d)


def images_to_tensor(images, device=None) -> torch.Tensor:
    """uint8 [B,H,W,3] -> float32 [B,3,H,W] in [-1,1]."""
    a = torch.as_tensor(np.ascontiguousarray(images))
    if a.dim() == 3:
        a = a[None]
    x = a.to(device=device, dtype=torch.float32).permute(0, 3, 1, 2) / 127.5 - 1.0
    return x.contiguous()


def tensor_to_images(x: torch.Tensor) -> np.ndarray:
    """float [B,3,H,W] in [-1,1] -> uint8 [B,H,W,3]."""
    y = ((x.detach().float().clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8)
    return y.permute(0, 2, 3, 1).cpu().numpy()


class TextureAutoencoder(nn.Module):
    """AutoencoderKL + the latent scale. ``encode(x [-1,1] [B,3,H,W]) -> z [B,C,h,w]`` (scaled),
    ``decode(z) -> x``."""

    def __init__(self, config: AEConfig):
        super().__init__()
        diffusers = require_diffusers()
        self.config = config
        n = len(config.block_out_channels)
        self.vae = diffusers.AutoencoderKL(
            in_channels=3, out_channels=3,
            down_block_types=("DownEncoderBlock2D",) * n, up_block_types=("UpDecoderBlock2D",) * n,
            block_out_channels=tuple(config.block_out_channels), layers_per_block=int(config.layers_per_block),
            latent_channels=int(config.latent_channels), norm_num_groups=int(config.norm_num_groups),
            sample_size=int(config.size))
        self.register_buffer("latent_scale", torch.tensor(1.0))

    def posterior(self, x: torch.Tensor):
        return self.vae.encode(x).latent_dist

    def encode(self, x: torch.Tensor, sample: bool = False, generator=None) -> torch.Tensor:
        post = self.posterior(x)
        z = post.sample(generator=generator) if sample else post.mean
        return z * self.latent_scale

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.vae.decode(z / self.latent_scale).sample

    @torch.no_grad()
    def encode_images(self, images, batch: int = 32, device=None) -> torch.Tensor:
        """uint8 [B,H,W,3] -> scaled latents float32 [B,C,h,w] (posterior means), on CPU."""
        device = device or next(self.parameters()).device
        out = []
        for a in range(0, len(images), batch):
            out.append(self.encode(images_to_tensor(images[a:a + batch], device)).float().cpu())
        return torch.cat(out, 0) if out else torch.zeros((0,) + self.config.latent_shape)

    @torch.no_grad()
    def decode_float(self, z: torch.Tensor, batch: int = 32) -> torch.Tensor:
        """Scaled latents [B,C,h,w] -> the decoder's float output [B,3,H,W] (about [-1,1], not
        clamped), on the model's device, ``batch`` latents per pass."""
        device = next(self.parameters()).device
        out = [self.decode(z[a:a + batch].to(device).float()).float() for a in range(0, len(z), batch)]
        return torch.cat(out, 0) if out else torch.zeros((0, 3, self.config.size, self.config.size), device=device)

    @torch.no_grad()
    def decode_latents(self, z: torch.Tensor, batch: int = 32) -> np.ndarray:
        """Scaled latents [B,C,h,w] -> uint8 [B,H,W,3]."""
        return tensor_to_images(self.decode_float(z, batch))


AE_STATE_FORMAT = "animateme.texture_ae_state"
#: ``metrics.csv`` of ``train-texture`` (both stages; each counts its own steps)
METRICS_HEADER = ["step", "stage", "loss", "lr", "time", "kl"]


def metrics_row(row: dict) -> list:
    """A log row of the texture loops as a ``metrics.csv`` row (:data:`METRICS_HEADER`)."""
    loss = row.get("loss", row.get("l1"))
    return [int(row["step"]), row["stage"], f"{float(loss):.6g}", f"{float(row['lr']):.6g}",
            f"{float(row['time_s']):.2f}", "" if row.get("kl") is None else f"{float(row['kl']):.6g}"]


def interrupt_guard(state_path, saved: list):
    """The texture loops' :class:`~animateme.training.InterruptGuard` (``saved[0]``: the step
    the state holds, for the second Ctrl-C's message)."""
    from ..training import InterruptGuard

    def second():
        return (f"second Ctrl-C: stopping at once without saving; {state_path} "
                + (f"holds step {saved[0]}" if saved[0] is not None else "was not written by this run")
                + " (continue with --resume)")

    return InterruptGuard(verbose=True, second_message=second,
                          first_message="stopping after this step and saving the training state (Ctrl-C again "
                                        "to stop at once without saving)")


def train_autoencoder(images: np.ndarray, config: AEConfig, *, device=None, seed: int = 0,
                      progress: Callable[[int, int, dict], None] | None = None,
                      log_every: int = 50, state_path=None, resume: bool = False, checkpoint_every: int = 0,
                      metrics=None) -> tuple[TextureAutoencoder, list[dict]]:
    """Train a :class:`TextureAutoencoder` from scratch on uint8 ``images`` [M,H,W,3]
    (H = W = config.size), L1 + ``l2_weight`` L2 + ``kl_weight`` KL, Adam with warm-up and a
    cosine decay. Sets ``latent_scale`` = 1 / std of the latents of (up to 512 of) the images.
    Returns (model in eval mode, log rows).

    On the training toolkit (:mod:`animateme.training`): with ``state_path`` the loop runs under
    an ``InterruptGuard``; Ctrl-C / SIGTERM, and every ``checkpoint_every`` steps, save the
    training state there atomically (weights, Adam, the RNG states, the log and its running
    window); after Ctrl-C / SIGTERM :class:`~animateme.training.TrainingInterrupted` is raised.
    ``resume`` continues from that state bit for bit (same images and config).
    ``metrics``: a :class:`~animateme.training.MetricsLog` of :data:`METRICS_HEADER` (stage
    column 1) the log rows are appended to (its "ae" rows after the resumed step dropped)."""
    from ..training import TrainingInterrupted, rng_state, set_rng_state
    from ..utils import dumps_json, load_torch_safe, save_torch_atomic

    imgs = np.asarray(images)
    s = int(config.size)
    if imgs.ndim != 4 or imgs.shape[1:] != (s, s, 3) or imgs.dtype != np.uint8:
        raise AnimateMeError(f"textures: expected uint8 [M,{s},{s},3], found {imgs.dtype} {list(imgs.shape)}")
    if len(imgs) == 0:
        raise AnimateMeError("textures: expected at least one training image, found none")
    device = torch.device(device) if device is not None else torch.device("cpu")
    torch.manual_seed(int(seed))
    rng = np.random.default_rng(int(seed))
    model = TextureAutoencoder(config).to(device)
    opt = torch.optim.Adam(model.vae.parameters(), lr=config.lr)
    log: list[dict] = []
    steps = int(config.steps)
    run = {"l1": 0.0, "kl": 0.0, "n": 0}
    start, elapsed0 = 0, 0.0
    if resume:
        if state_path is None or not Path(state_path).is_file():
            raise AnimateMeError(f"{state_path}: expected an autoencoder training state to resume, found none")
        st = load_torch_safe(state_path, "a texture autoencoder training state", (AE_STATE_FORMAT,))
        if (json.loads(st["ae_config"]) != json.loads(ae_config_json(config))
                or json.loads(st["images"]) != list(imgs.shape)):
            raise AnimateMeError(f"{state_path}: expected the training state of this autoencoder (same config and "
                                 f"{len(imgs)} training textures), found another one (train into a fresh --out, "
                                 "or drop --resume)")
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        set_rng_state(st["rng"], rng)
        log, run = json.loads(st["log"]), json.loads(st["window"])
        start, elapsed0 = min(int(st["step"]), steps), float(st["elapsed"])
    if metrics is not None:
        metrics.resume(start, stage="ae")
    every = int(checkpoint_every or 0)
    saved = [start if resume else None]
    t0 = time.perf_counter()

    def save(step):
        save_torch_atomic(state_path, {
            "format": AE_STATE_FORMAT, "version": 1, "step": int(step), "ae_config": ae_config_json(config),
            "images": json.dumps(list(imgs.shape)),
            "model": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
            "optimizer": opt.state_dict(), "rng": rng_state(rng), "log": dumps_json(log),
            "window": json.dumps(run), "elapsed": elapsed0 + time.perf_counter() - t0})
        saved[0] = int(step)

    guard = interrupt_guard(state_path, saved)
    model.train()
    with (guard if state_path is not None else contextlib.nullcontext()):
        for step in range(start, steps):
            for g in opt.param_groups:
                g["lr"] = warmup_lr(step, steps, int(config.warmup), float(config.lr), 0.1 * float(config.lr))
            idx = rng.integers(0, len(imgs), int(config.batch_size))
            batch = imgs[idx]
            x = images_to_tensor(batch, device)
            post = model.posterior(x)
            z = post.sample()
            y = model.vae.decode(z).sample
            l1 = (y - x).abs().mean()
            l2 = (y - x).pow(2).mean()
            kl = post.kl().mean() / float(np.prod(config.latent_shape))
            loss = l1 + config.l2_weight * l2 + config.kl_weight * kl * float(np.prod(config.latent_shape))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.vae.parameters(), 1.0)
            opt.step()
            run["l1"] += float(l1.detach())
            run["kl"] += float(kl.detach())
            run["n"] += 1
            if (step + 1) % log_every == 0 or step + 1 == steps:
                row = {"stage": "ae", "step": step + 1, "l1": run["l1"] / run["n"], "kl": run["kl"] / run["n"],
                       "lr": opt.param_groups[0]["lr"], "time_s": round(elapsed0 + time.perf_counter() - t0, 2)}
                log.append(row)
                run = {"l1": 0.0, "kl": 0.0, "n": 0}
                if metrics is not None:
                    metrics.append(metrics_row(row))
                if progress:
                    progress(step + 1, steps, row)
            if state_path is not None and (guard.stop or (every > 0 and (step + 1) % every == 0 and step + 1 < steps)):
                save(step + 1)
                if guard.stop:
                    raise TrainingInterrupted(Path(state_path), step + 1)
    model.eval()
    with torch.no_grad():
        sel = rng.choice(len(imgs), min(512, len(imgs)), replace=False)
        z = model.encode_images(imgs[sel], device=device)
        std = float(z.std()) if z.numel() > 1 else 1.0
        model.latent_scale.fill_(1.0 / max(std, 1e-6))
    return model, log


def ae_config_json(config: AEConfig) -> str:
    return json.dumps(config.to_dict(), sort_keys=True)
