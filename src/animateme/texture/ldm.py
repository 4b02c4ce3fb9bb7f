"""The texture latent diffusion model (paper §4.2) and its checkpoints.

Denoiser: a small ``diffusers.UNet2DConditionModel`` trained from scratch. Its input is the noisy
frame latent concatenated channel-wise with the **neutral latent** (the neutral texture encoded
by the autoencoder); the **expression label and intensity** enter through cross-attention:
``n_tokens`` tokens of ``cross_attention_dim`` made by an MLP from
``[label weights (M), signal (M), intensity*progression (1)]`` (signal = one-hot x progression x
intensity, the geometry model's expression signal) plus learned token embeddings. The timestep
enters through the UNet's own sinusoidal embedding. Trained one frame at a time, DDPM T = 1000
with linear betas (the geometry schedule), epsilon-prediction. The schedule is not part of the
model's config: the checkpoint's ``schedule`` entry (a ``ScheduleConfig``) is its one copy.

``residual=True`` (default) diffuses the normalised **latent residual** (z_k - z_0) / res_std
rather than z_k itself, the texture analogue of the geometry model's deformations
d_i = x_i - x_0: frame 0 is exactly the neutral, and a briefly trained model cannot drift from
the subject's identity. ``residual=False`` diffuses z_k (the paper's literal formulation).

``prior_skip=True`` (default; ``eps_skip`` in configs saved before #14, as the geometry
model's ``DenoiserConfig.prior_skip``) adds sqrt(1 - alpha_bar_t) * x_t to the UNet's output
(:meth:`TextureDenoiser.eps`, from the schedule: ``DiffusionSchedule.prior_skip``): the
Bayes-optimal noise estimate for unit-variance Gaussian data, so the model is exact in the
pure-noise regime from the start and the network learns only the correction (still
epsilon-prediction; it keeps briefly trained models from drifting on deterministic DDIM
trajectories).

Checkpoints are ``torch.save`` of a dict of state dicts, tensors and JSON strings, loadable with
``torch.load(..., weights_only=True)``. ``texture.pt`` of ``train-texture`` already holds only the
EMA denoiser (no optimizer state); :func:`export_texture_model` (``animateme export-texture``)
stores its weights as float16 (half the size; loaded back as float32) for shipping.
:func:`shipped_texture_checkpoint` is the model shipped in the package
(``animateme/assets/animateme_texture.pt``), what ``load_texture_model(None)`` loads.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from ..utils import dumps_json
import torch
from torch import nn

from ..utils import from_known_fields, load_torch_safe, renamed, save_torch_atomic
from ..diffusion.schedule import DiffusionSchedule, ScheduleConfig
from ..errors import AnimateMeError
from .autoencoder import AEConfig, TextureAutoencoder, require_diffusers
from .uv import UVLayout

__all__ = ["LDMConfig", "ConditionTokens", "TextureDenoiser", "TextureModel", "save_texture_checkpoint",
           "load_texture_model", "save_autoencoder", "load_autoencoder", "export_texture_model",
           "shipped_texture_checkpoint", "FORMAT", "AE_FORMAT", "SHIPPED_TEXTURE_MODEL"]

FORMAT = "animateme.texture"
AE_FORMAT = "animateme.texture_ae"
VERSION = 1
SHIPPED_TEXTURE_MODEL = "animateme_texture.pt"


def shipped_texture_checkpoint() -> Path:
    """Path of the texture model shipped with the package (trained on the built-in synthetic faces)."""
    from importlib import resources

    p = Path(str(resources.files("animateme") / "assets" / SHIPPED_TEXTURE_MODEL))
    if not p.exists():
        raise AnimateMeError(f"{p}: the shipped texture model is missing from this installation; "
                             "pass --texture-ckpt")
    return p


@dataclass
class LDMConfig:
    """Architecture of the texture denoiser (saved as JSON in checkpoints)."""

    latent_channels: int = 4
    latent_size: int = 32
    num_classes: int = 12
    block_out_channels: tuple = (64, 128, 128)
    attention: tuple = (False, True, True)
    layers_per_block: int = 1
    attention_head_dim: int = 8
    cross_attention_dim: int = 64
    n_tokens: int = 4
    token_hidden: int = 128
    norm_num_groups: int = 16
    residual: bool = True
    prior_skip: bool = True

    def __post_init__(self):
        self.block_out_channels = tuple(int(c) for c in self.block_out_channels)
        self.attention = tuple(bool(a) for a in self.attention)
        self.validate()

    def validate(self):
        def bad(name, expected):
            raise AnimateMeError(f"LDMConfig.{name}: expected {expected}, found {getattr(self, name)!r}")

        if len(self.attention) != len(self.block_out_channels):
            bad("attention", f"{len(self.block_out_channels)} flags (one per block)")
        if any(c % int(self.norm_num_groups) for c in self.block_out_channels):
            bad("norm_num_groups", "a divisor of every block's channels")
        if int(self.latent_size) >> (len(self.block_out_channels) - 1) < 1:
            bad("block_out_channels", "fewer blocks for this latent size")
        if int(self.num_classes) < 1:
            bad("num_classes", "an integer >= 1")
        if int(self.n_tokens) < 1 or int(self.cross_attention_dim) < 1:
            bad("n_tokens", "n_tokens >= 1 and cross_attention_dim >= 1")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["block_out_channels"] = list(self.block_out_channels)
        d["attention"] = list(self.attention)
        return d

    # names of configs saved before one name per quantity (#14): read, never written. Configs
    # saved before the schedule had its own config also carry num_train_steps / num_steps /
    # beta_start / beta_end: ScheduleConfig.split_model_config reads them; this drops them.
    OLD_NAMES = {"eps_skip": "prior_skip"}

    @classmethod
    def from_dict(cls, d: dict) -> "LDMConfig":
        return from_known_fields(cls, renamed(ScheduleConfig.split_model_config(d)[0], cls.OLD_NAMES))


class ConditionTokens(nn.Module):
    """[label weights (M), signal (M), |signal|_1 (1)] -> tokens [B, n_tokens, D]."""

    def __init__(self, num_classes: int, n_tokens: int, dim: int, hidden: int = 128):
        super().__init__()
        self.n_tokens, self.dim = int(n_tokens), int(dim)
        self.mlp = nn.Sequential(nn.Linear(2 * num_classes + 1, hidden), nn.SiLU(),
                                 nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, n_tokens * dim))
        self.pos = nn.Parameter(torch.randn(n_tokens, dim) * 0.02)

    def forward(self, signal: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        s = signal.abs().sum(-1, keepdim=True)
        h = self.mlp(torch.cat([label, signal, s], -1))
        return h.view(-1, self.n_tokens, self.dim) + self.pos


class TextureDenoiser(nn.Module):
    """eps = f(x_t [B,C,h,w], t int64 [B], signal [B,M], label [B,M], neutral latent [B,C,h,w])."""

    def __init__(self, config: LDMConfig):
        super().__init__()
        diffusers = require_diffusers()
        self.config = config
        c = int(config.latent_channels)
        down = tuple("CrossAttnDownBlock2D" if a else "DownBlock2D" for a in config.attention)
        up = tuple("CrossAttnUpBlock2D" if a else "UpBlock2D" for a in config.attention[::-1])
        self.unet = diffusers.UNet2DConditionModel(
            sample_size=int(config.latent_size), in_channels=2 * c, out_channels=c,
            down_block_types=down, up_block_types=up, mid_block_type="UNetMidBlock2DCrossAttn",
            block_out_channels=tuple(config.block_out_channels), layers_per_block=int(config.layers_per_block),
            cross_attention_dim=int(config.cross_attention_dim), attention_head_dim=int(config.attention_head_dim),
            norm_num_groups=int(config.norm_num_groups))
        self.tokens = ConditionTokens(int(config.num_classes), int(config.n_tokens),
                                      int(config.cross_attention_dim), int(config.token_hidden))
        # normalisation of the diffused target (residual std), set by training
        self.register_buffer("target_scale", torch.tensor(1.0))

    def forward(self, x_t, t, signal, label, neutral):
        """The UNet's output (without the prior skip: :meth:`eps` adds it)."""
        h = torch.cat([x_t, neutral], 1)
        ctx = self.tokens(signal, label)
        return self.unet(h, t, encoder_hidden_states=ctx).sample

    def eps(self, x_t, t, signal, label, neutral, *, schedule: DiffusionSchedule):
        """Predicted noise: :meth:`forward` plus, with ``prior_skip``, the Bayes-optimal eps for
        unit-variance Gaussian data E[eps | x_t] = sqrt(1-ab_t) x_t of ``schedule`` (exact in the
        pure-noise regime from the first step; the network learns the correction)."""
        out = self(x_t, t, signal, label, neutral)
        return schedule.prior_skip(out, x_t, t) if self.config.prior_skip else out

    # target <-> latent
    def to_target(self, z: torch.Tensor, z0: torch.Tensor) -> torch.Tensor:
        return ((z - z0) if self.config.residual else z) * self.target_scale

    def from_target(self, y: torch.Tensor, z0: torch.Tensor) -> torch.Tensor:
        y = y / self.target_scale
        return (z0 + y) if self.config.residual else y


@dataclass
class TextureModel:
    """A loaded texture model: autoencoder, denoiser, layout, classes, schedule, configs."""

    autoencoder: TextureAutoencoder
    denoiser: TextureDenoiser
    layout: UVLayout
    classes: list
    schedule: DiffusionSchedule
    ae_config: AEConfig
    ldm_config: LDMConfig
    train_config: dict
    metadata: dict

    @property
    def size(self) -> int:
        return int(self.ae_config.size)

    @property
    def device(self):
        return next(self.denoiser.parameters()).device


def _state(m: nn.Module) -> dict:
    return {k: v.detach().cpu().contiguous() for k, v in m.state_dict().items()}


def save_autoencoder(path, ae: TextureAutoencoder, layout: UVLayout | None = None, metadata: dict | None = None) -> Path:
    """Stage-1 checkpoint: the autoencoder (+ layout)."""

    obj = {"format": AE_FORMAT, "version": VERSION, "ae_config": json.dumps(ae.config.to_dict()),
           "ae": _state(ae), "metadata": dumps_json(metadata or {})}
    if layout is not None:
        obj.update(layout.to_torch())
        obj["uv_method"] = layout.method
    path = Path(path)
    save_torch_atomic(path, obj)
    return path


def _load(path) -> dict:
    return load_torch_safe(path, "a texture checkpoint")


def load_autoencoder(path, device=None) -> tuple[TextureAutoencoder, UVLayout | None]:
    d = _load(path)
    if d.get("format") not in (AE_FORMAT, FORMAT):
        raise AnimateMeError(f"{path}: expected format {AE_FORMAT} or {FORMAT}, found {d.get('format')!r}")
    try:
        ae = TextureAutoencoder(AEConfig.from_dict(json.loads(d["ae_config"])))
        ae.load_state_dict(_float32(d["ae"]))
    except KeyError as exc:
        raise AnimateMeError(f"{path}: expected field {exc.args[0]!r} in the autoencoder checkpoint, found none") from None
    except (RuntimeError, ValueError, TypeError, AttributeError) as exc:
        msg = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise AnimateMeError(f"{path}: expected an autoencoder whose weights match its stored config, found "
                             f"a broken checkpoint ({msg})") from None
    ae.eval()
    if device is not None:
        ae.to(device)
    layout = UVLayout.from_torch(d, d.get("uv_method", "planar")) if "uv/uv" in d else None
    return ae, layout


def save_texture_checkpoint(path, ae: TextureAutoencoder, denoiser: TextureDenoiser, layout: UVLayout,
                            classes, schedule: DiffusionSchedule, train_config: dict | None = None,
                            metadata: dict | None = None) -> Path:
    """Write the full texture model (autoencoder + denoiser + layout) as one checkpoint."""

    obj = {"format": FORMAT, "version": VERSION,
           "ae_config": json.dumps(ae.config.to_dict()), "ldm_config": json.dumps(denoiser.config.to_dict()),
           "train_config": dumps_json(train_config or {}),
           "schedule": json.dumps(schedule.to_dict()), "classes": json.dumps(list(classes)),
           "ae": _state(ae), "ldm": _state(denoiser), "uv_method": layout.method,
           "metadata": dumps_json(metadata or {})}
    obj.update(layout.to_torch())
    path = Path(path)
    save_torch_atomic(path, obj)
    return path


def _float32(state: dict) -> dict:
    return {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in state.items()}


def load_texture_model(path=None, device=None) -> TextureModel:
    """Load a checkpoint written by :func:`save_texture_checkpoint` or :func:`export_texture_model`
    (``weights_only=True``); ``path`` None: the shipped model (:func:`shipped_texture_checkpoint`)."""
    if path is None:
        path = shipped_texture_checkpoint()
    d = _load(path)
    if d.get("format") != FORMAT:
        raise AnimateMeError(f"{path}: expected a texture model (format {FORMAT}), found {d.get('format')!r}")
    if int(d.get("version", 0)) > VERSION:
        raise AnimateMeError(f"{path}: expected checkpoint version <= {VERSION}, found {d.get('version')}")
    try:
        ae_cfg = AEConfig.from_dict(json.loads(d["ae_config"]))
        ldm_cfg = LDMConfig.from_dict(json.loads(d["ldm_config"]))
        ae = TextureAutoencoder(ae_cfg)
        ae.load_state_dict(_float32(d["ae"]))
        den = TextureDenoiser(ldm_cfg)
        den.load_state_dict(_float32(d["ldm"]))
        layout = UVLayout.from_torch(d, d.get("uv_method", "planar"))
        schedule = DiffusionSchedule.from_dict(json.loads(d["schedule"]))
        old = ScheduleConfig.split_model_config(json.loads(d["ldm_config"]))[1]  # files before #14
        sc = schedule.config
        if old is not None and (old.num_steps, old.beta_start, old.beta_end) != (sc.num_steps, sc.beta_start,
                                                                                 sc.beta_end):
            raise ValueError(f"the ldm_config's schedule ({old.num_steps}, {old.beta_start}, {old.beta_end}) "
                             f"disagrees with the checkpoint's schedule {schedule.to_dict()}")
        classes = list(json.loads(d["classes"]))
    except KeyError as exc:
        raise AnimateMeError(f"{path}: expected field {exc.args[0]!r} in the texture checkpoint, found none") from None
    except (RuntimeError, ValueError, TypeError) as exc:
        msg = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise AnimateMeError(f"{path}: expected weights matching the stored texture model config, found "
                             f"a broken checkpoint ({msg})") from None
    ae.eval()
    den.eval()
    if device is not None:
        ae.to(device)
        den.to(device)
    return TextureModel(ae, den, layout, classes, schedule, ae_cfg, ldm_cfg,
                        json.loads(d.get("train_config", "{}")), json.loads(d.get("metadata", "{}")))


def export_texture_model(ckpt, path, half: bool = True) -> Path:
    """Write a texture model for shipping from ``train-texture``'s ``texture.pt``: the same format,
    its weight tensors (not the scalar buffers) stored as float16 when ``half`` (loaded back as
    float32). Returns the path."""
    d = _load(ckpt)
    if d.get("format") != FORMAT:
        raise AnimateMeError(f"{ckpt}: expected a texture model (format {FORMAT}), found {d.get('format')!r}")
    out = dict(d)

    def conv(state):
        return {k: (v.detach().to(torch.float16).clone() if half and torch.is_tensor(v) and v.is_floating_point()
                    and v.numel() > 1 else v.detach().clone() if torch.is_tensor(v) else v) for k, v in state.items()}

    out["ae"], out["ldm"] = conv(d["ae"]), conv(d["ldm"])
    meta = json.loads(d.get("metadata", "{}"))
    meta["exported_from"] = Path(ckpt).name
    meta["weights_dtype"] = "float16" if half else "float32"
    out["metadata"] = dumps_json(meta)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_torch_atomic(path, out)
    return path
