"""The AnimateMe denoiser s_theta(x_t, t, e_i [, identity]) -> eps: a conditioned spiral U-Net.

Public layout is batch-major ``[B, N, 3]``; internally features are vertex-major ``[N, B, C]``
(see :mod:`animateme.nn.spiral`). Inputs and outputs are *normalised* (see
:mod:`animateme.checkpoint`): ``x_t`` is a noised normalised deformation, ``neutral`` the
normalised neutral face (centred, minus the training mean neutral, divided by a scalar std).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from typing import Sequence

import numpy as np
import torch
from torch import nn

from . import spiral as _spiral
from .spiral import ConditionedSpiralBlock, SpiralConv, UpSampling, _activation, scipy_to_torch_csr, sparse_pool


# --------------------------------------------------------------------------------------------
# The mesh hierarchy the network needs (a subset of animateme.mesh.Template)
# --------------------------------------------------------------------------------------------
@dataclass
class Hierarchy:
    """Spirals and sparse pooling matrices per level (level 0 = full mesh).

    ``spirals[l]`` int64 [N_l, L_l]; ``down[l]`` scipy CSR [N_{l+1}, N_l];
    ``up[l]`` scipy CSR [N_l, N_{l+1}].
    """

    spirals: list
    down: list
    up: list

    @classmethod
    def from_template(cls, template) -> "Hierarchy":
        if isinstance(template, Hierarchy):
            return template
        return cls(list(template.spirals), list(template.down), list(template.up))

    @property
    def num_levels(self) -> int:
        return len(self.spirals)

    @property
    def level_sizes(self) -> list[int]:
        return [int(np.asarray(s).shape[0]) for s in self.spirals]

    def validate(self) -> None:
        sizes = self.level_sizes
        if len(self.down) != len(sizes) - 1 or len(self.up) != len(sizes) - 1:
            raise ValueError(f"hierarchy: expected {len(sizes) - 1} down/up matrices, found "
                             f"{len(self.down)}/{len(self.up)}")
        for l in range(len(sizes) - 1):
            if tuple(self.down[l].shape) != (sizes[l + 1], sizes[l]):
                raise ValueError(f"hierarchy down[{l}]: expected shape {(sizes[l + 1], sizes[l])}, "
                                 f"found {tuple(self.down[l].shape)}")
            if tuple(self.up[l].shape) != (sizes[l], sizes[l + 1]):
                raise ValueError(f"hierarchy up[{l}]: expected shape {(sizes[l], sizes[l + 1])}, "
                                 f"found {tuple(self.up[l].shape)}")

    def to_arrays(self, prefix: str = "graph/") -> dict[str, np.ndarray]:
        import scipy.sparse as sp

        out: dict[str, np.ndarray] = {f"{prefix}num_levels": np.array(self.num_levels, dtype=np.int64)}
        for l, s in enumerate(self.spirals):
            out[f"{prefix}spirals/{l}"] = np.asarray(s, dtype=np.int64)
        for name, mats in (("down", self.down), ("up", self.up)):
            for l, m in enumerate(mats):
                m = sp.csr_matrix(m)
                out[f"{prefix}{name}/{l}/indptr"] = m.indptr.astype(np.int64)
                out[f"{prefix}{name}/{l}/indices"] = m.indices.astype(np.int64)
                out[f"{prefix}{name}/{l}/data"] = m.data.astype(np.float32)
                out[f"{prefix}{name}/{l}/shape"] = np.array(m.shape, dtype=np.int64)
        return out

    @classmethod
    def from_arrays(cls, d: dict, prefix: str = "graph/") -> "Hierarchy":
        import scipy.sparse as sp

        def a(k):
            v = d[f"{prefix}{k}"]
            return v.numpy() if isinstance(v, torch.Tensor) else np.asarray(v)

        n = int(a("num_levels").reshape(-1)[0])
        spirals = [a(f"spirals/{l}") for l in range(n)]
        mats = {}
        for name in ("down", "up"):
            mats[name] = [sp.csr_matrix((a(f"{name}/{l}/data"), a(f"{name}/{l}/indices"),
                                         a(f"{name}/{l}/indptr")), shape=tuple(a(f"{name}/{l}/shape")))
                          for l in range(n - 1)]
        return cls(spirals, mats["down"], mats["up"])


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------
@dataclass
class DenoiserConfig:
    """Denoiser hyper-parameters (saved as JSON in every checkpoint).

    channels: feature width per hierarchy level (level 0 = full mesh); narrow where vertices are
        many, wide at the coarse levels. Extra entries are ignored; missing ones repeat the last.
    encoder_convs / decoder_convs: conditioned spiral blocks per level on the way down / up
        (encoder level 0 always has the conditioned input conv; encoder_convs[0] - 1 more blocks;
        decoder_convs[0] = 0 lets the output spiral conv read [upsampled ; skip] at level 0
        directly — the full-resolution level is the expensive one on CPU).
    bottleneck_convs: extra conditioned blocks at the coarsest level.
    decoder_width: "same" (the default) -- every decoder block keeps its level's width, so a
        level's first block reads [upsampled ; skip] = 3x its width (the coarser level's features
        arrive at twice it); "next" -- the last block of each decoder level (and of the
        bottleneck) narrows to the next finer level's width before up-sampling, so every decoder
        level reads 2x its width. ``train --preset fast`` is "next" with channels 8/16/32/96/192
        (wider at the two coarsest, cheap levels): 1.13x the training throughput (1.26x before the
        decoder read its up-sampled features through up_spiral_conv, session 9), held-out eps-MSE
        +2.3% [-0.8, +5.4] at 2,000 steps over six seeds (docs/NOTES.md, session 8). Configs
        saved without the field are "same".
    time_embedding: "luo" ([beta_t, sin beta_t, cos beta_t], Luo & Hu 2021), "sinusoidal"
        (transformer sinusoid of t + 2-layer MLP, width time_dim) or "learned" (nn.Embedding(T, time_dim)).
    signal_dim: M, the expression-signal size (12 CoMA classes).
    identity_encoder: spiral encoder of the (normalised) neutral mesh at the coarse levels
        (from identity_level down), its code (identity_dim) concatenated into c. Off by default.
    neutral_input: also feed the normalised neutral per vertex as 3 extra input channels. Off by
        default: like the paper's CoMA model, the default denoiser sees no identity, so it cannot
        key a training subject's performance style to its face: with identity inputs the model
        fitted its training subjects and generalised worse to held-out ones (docs/NOTES.md
        "Measurements moved from code comments").
    prior_skip: predict eps = sqrt(1 - alpha_bar_t) * x_t + network(...) (the first term added by
        :meth:`Denoiser.eps` from the schedule: ``DiffusionSchedule.prior_skip``). It is the exact
        E[eps | x_t] under a unit-Gaussian prior on the (normalised) deformation, so the network only
        learns the residual. Without it the network must reproduce x_t through its narrow level-0
        path at high t, where any error is amplified by 1/sqrt(alpha_bar_t) into the clean estimate
        (boundary vertices diverged during sampling without it: docs/NOTES.md "Denoiser and training").
    style_dim: size of a learned per-performance style code (0 = none, the default). With it,
        every training animation has its own code (``style_codes`` rows, an auto-decoder's latent,
        learned with the network), appended to the expression signal in the conditioning vector,
        so a take need not get its style from the diffusion noise alone: at sampling each take
        draws a code from the Gaussian fitted to the learned ones (:meth:`Denoiser.draw_styles`;
        its deviation from their mean scaled by the temperature). A signal given without a code
        (M columns) is conditioned on the codes' mean.
    style_codes: number of learned codes (training animations); set by training.
    prediction: what the network predicts: "eps" (the noise, the paper's and the default) or "v"
        (v = sqrt(alpha_bar_t) eps - sqrt(1 - alpha_bar_t) x0, Salimans & Ho 2022): then
        eps = sqrt(1 - alpha_bar_t) x_t + sqrt(alpha_bar_t) network(...), the prior skip's term
        plus the output scaled down where the noise dominates, so the network's output keeps unit
        scale at every step and its errors there count as errors on the clean sample
        (``DiffusionSchedule.v_to_eps``; ``prior_skip`` must be on). Training then minimises the v
        MSE (``DiffusionSchedule.loss_weights``).
    architecture: "unet" (the multi-resolution spiral U-Net above, the default) or "scn" (the
        paper's network: full resolution throughout, no down-sampling; ``scn_channels[i]`` filters
        and spirals of ``scn_lengths[i]`` vertices at layer i, both growing with depth; the first
        layer is the conditioned input conv, then one conditioned block per further entry, then the
        output spiral conv on the last length). The longer spirals are derived from the stored
        level-0 ones (:func:`animateme.mesh.spirals.extend_spirals`). The identity encoder, when on,
        still reads the template's coarse levels.
    index_embedding_dim: learnable per-vertex embedding (level 0) added as input features (0 = off);
        it is concatenated to the input channels, evaluated as its own batch-free spiral conv whose
        [N, C0] result is added to the input conv's output (identical maths, B times cheaper).

    The noise schedule (T, betas) is not part of it: it has its own config
    (:class:`animateme.diffusion.schedule.ScheduleConfig`, saved beside this one); configs saved
    before carried ``diffusion_steps`` / ``beta_start`` / ``beta_end`` here, which
    ``from_dict(saved=True)`` drops (``ScheduleConfig.split_model_config`` reads them).
    """

    channels: tuple = (8, 16, 32, 64, 128)
    encoder_convs: tuple = (1, 1, 1, 1, 1)
    decoder_convs: tuple = (0, 1, 1, 1, 1)
    bottleneck_convs: int = 1
    decoder_width: str = "same"
    time_embedding: str = "sinusoidal"
    time_dim: int = 64
    signal_dim: int = 12
    identity_encoder: bool = False
    identity_dim: int = 32
    identity_level: int = 2
    identity_channels: tuple = (32, 64, 64)
    neutral_input: bool = False
    index_embedding_dim: int = 8
    architecture: str = "unet"
    scn_channels: tuple = (16, 32, 32, 64)
    scn_lengths: tuple = (9, 9, 12, 16)
    activation: str = "silu"
    prior_skip: bool = True
    prediction: str = "eps"
    style_dim: int = 0
    style_codes: int = 0

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict, *, saved: bool = False) -> "DenoiserConfig":
        """Build from a (possibly partial) dict; missing fields take the defaults. ``saved=True`` is
        for configs read back from a checkpoint, which are always written complete: one without
        ``prior_skip`` predates the option and was trained without it."""
        names = {f.name for f in fields(cls)}
        if saved:  # the schedule keys of configs saved before the schedule had its own config
            from ..diffusion.schedule import ScheduleConfig

            d = ScheduleConfig.split_model_config(d)[0]
        unknown = sorted(set(d) - names)
        if unknown:
            from ..errors import AnimateMeError

            raise AnimateMeError(f"model config: unknown field(s) {unknown}; expected some of {sorted(names)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        if saved:
            kw.setdefault("prior_skip", False)
            kw.setdefault("decoder_width", "same")
        return cls(**kw)


STYLE_INIT_STD = 0.1  # the learned style codes' initial scale (an auto-decoder's small random start)


def _per_level(values: Sequence[int], n: int) -> list[int]:
    v = list(values)
    if not v:
        raise ValueError("per-level setting: expected at least one value")
    return (v + [v[-1]] * n)[:n]


# --------------------------------------------------------------------------------------------
# Time embeddings
# --------------------------------------------------------------------------------------------
class TimeEmbedding(nn.Module):
    """The step t's features: "sinusoidal" (of t), "luo" ([beta_t, sin, cos], the schedule's
    betas) or "learned" (a table of the schedule's T rows). Only the last two read ``schedule``
    (a :class:`~animateme.diffusion.schedule.DiffusionSchedule`)."""

    def __init__(self, kind: str, dim: int, schedule=None):
        super().__init__()
        self.kind = kind
        if kind in ("luo", "learned") and schedule is None:
            raise ValueError(f"time_embedding {kind!r}: expected the schedule it embeds (build the network with "
                             "animateme.nn.build_denoiser(template, config, schedule)), found none")
        if kind == "luo":
            betas = schedule.betas.float()
            self.register_buffer("betas", betas, persistent=False)
            self.dim = 3
        elif kind == "sinusoidal":
            half = dim // 2
            freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
            self.register_buffer("freqs", freqs, persistent=False)
            self.mlp = nn.Sequential(nn.Linear(2 * half, 2 * dim), nn.SiLU(), nn.Linear(2 * dim, dim))
            self.dim = dim
        elif kind == "learned":
            self.table = nn.Embedding(int(schedule.num_steps), dim)
            nn.init.normal_(self.table.weight, std=0.5)
            self.dim = dim
        else:
            raise ValueError(f"time_embedding: expected luo|sinusoidal|learned, found {kind!r}")

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        t = t.long()
        if self.kind == "luo":
            b = self.betas[t][:, None]
            return torch.cat([b, torch.sin(b), torch.cos(b)], dim=1)
        if self.kind == "sinusoidal":
            a = t.float()[:, None] * self.freqs[None, :]
            return self.mlp(torch.cat([torch.sin(a), torch.cos(a)], dim=1))
        return self.table(t)


# --------------------------------------------------------------------------------------------
# Denoiser
# --------------------------------------------------------------------------------------------
class _Pooling(nn.Module):
    """Holds the constant sparse D/U matrices (and transposes) as CSR tensors; moves with .to()."""

    def __init__(self, hierarchy: Hierarchy):
        super().__init__()
        self.down = [scipy_to_torch_csr(m) for m in hierarchy.down]
        self.down_t = [scipy_to_torch_csr(m.T) for m in hierarchy.down]
        self.up = [scipy_to_torch_csr(m) for m in hierarchy.up]
        self.up_t = [scipy_to_torch_csr(m.T) for m in hierarchy.up]

    def _apply(self, fn, recurse=True):
        for name in ("down", "down_t", "up", "up_t"):
            setattr(self, name, [fn(m) for m in getattr(self, name)])
        return super()._apply(fn, recurse) if _accepts_recurse() else super()._apply(fn)

    def pool_down(self, l: int, x: torch.Tensor) -> torch.Tensor:
        return sparse_pool(self.down[l], self.down_t[l], x)

    def pool_up(self, l: int, x: torch.Tensor) -> torch.Tensor:
        return sparse_pool(self.up[l], self.up_t[l], x)


class _UpSpiral(nn.Module):
    """Per decoder level l an :class:`~animateme.nn.spiral.UpSampling` of U_l and level l's spirals:
    the decoder's first conv reads [U_l h ; skip] through its sparse operators without up-sampling
    h. Constant, built from the hierarchy; moves with .to()."""

    def __init__(self, hierarchy: Hierarchy, spirals: Sequence):
        super().__init__()
        self.levels = [UpSampling(hierarchy.up[l], spirals[l]) for l in range(hierarchy.num_levels - 1)]

    def _apply(self, fn, recurse=True):
        for lv in self.levels:
            lv.apply(fn)
        return super()._apply(fn, recurse) if _accepts_recurse() else super()._apply(fn)


def _accepts_recurse() -> bool:
    import inspect

    return "recurse" in inspect.signature(nn.Module._apply).parameters


class IdentityEncoder(nn.Module):
    """Spiral encoder of the neutral mesh at the coarse levels -> identity code [B, identity_dim]."""

    def __init__(self, hierarchy: Hierarchy, pooling: _Pooling, start_level: int, channels: Sequence[int],
                 out_dim: int, act: str):
        super().__init__()
        n_levels = hierarchy.num_levels
        self.start = max(0, min(start_level, n_levels - 1))
        self.pooling = [pooling]  # shared, not a submodule twice
        levels = list(range(self.start, n_levels))
        chans = _per_level(channels, len(levels))
        convs = []
        cin = 3
        for l, ch in zip(levels, chans):
            convs.append(SpiralConv(cin, ch, hierarchy.spirals[l]))
            cin = ch
        self.convs = nn.ModuleList(convs)
        self.levels = levels
        self.act = _activation(act)
        self.head = nn.Linear(hierarchy.level_sizes[-1] * cin, out_dim)

    def forward(self, neutral_vm: torch.Tensor) -> torch.Tensor:
        """neutral_vm: [N0, B, 3] vertex-major normalised neutral -> [B, out_dim]."""
        pool = self.pooling[0]
        h = neutral_vm
        for l in range(self.start):
            h = pool.pool_down(l, h)
        for i, (l, conv) in enumerate(zip(self.levels, self.convs)):
            h = self.act(conv(h))
            if i < len(self.levels) - 1:
                h = pool.pool_down(l, h)
        n, b, c = h.shape
        return self.head(h.permute(1, 0, 2).reshape(b, n * c))


class Denoiser(nn.Module):
    """Conditioned spiral U-Net: ``forward(x_t [B,N,3], t int64 [B], signal [B,M], neutral [B,N,3]|None)
    -> eps [B,N,3]`` (all normalised).

    Conditioning vector ``c = [time embedding ; signal ; identity code]``; every conditioned
    block computes ``act(SpiralConv(x) * sigmoid(W_g c) + W_b c)``. ``neutral=None`` is allowed
    and means a zero (= mean) normalised neutral.
    """

    def __init__(self, template, config: DenoiserConfig | None = None, time_embedding: TimeEmbedding | None = None):
        """``template``: a mesh Template or a :class:`Hierarchy`; ``time_embedding``: a prebuilt
        one (the "luo" and "learned" kinds embed the schedule's betas / T steps:
        :func:`build_denoiser` builds it from the schedule); None builds ``config``'s kind, which
        must then be "sinusoidal". The network holds no schedule: the prior skip is added by
        :meth:`eps`, from the schedule its caller passes."""
        super().__init__()
        cfg = config or DenoiserConfig()
        if cfg.prediction not in ("eps", "v") or (cfg.prediction == "v" and not cfg.prior_skip):
            raise ValueError(f"model config prediction: expected 'eps', or 'v' with prior_skip on, found "
                             f"{cfg.prediction!r} (prior_skip {cfg.prior_skip})")
        self.config = cfg
        hier = Hierarchy.from_template(template)
        hier.validate()
        self.hierarchy = hier
        self.level_sizes = hier.level_sizes
        nl = hier.num_levels
        self.num_levels = nl
        if cfg.architecture not in ("unet", "scn"):
            raise ValueError(f"architecture: expected unet|scn, found {cfg.architecture!r}")
        self.scn = cfg.architecture == "scn"
        ch = _per_level(cfg.channels, nl)
        sp = hier.spirals
        if self.scn:
            from ..mesh.spirals import extend_spirals

            scn_ch = [int(c) for c in cfg.scn_channels]
            scn_len = _per_level(cfg.scn_lengths, len(scn_ch))
            if not scn_ch or min(scn_ch) < 1 or min(scn_len) < 1:
                raise ValueError("scn_channels / scn_lengths: expected positive integers")
            scn_sp = {L: extend_spirals(sp[0], L) for L in sorted(set(scn_len))}
            ch = [scn_ch[0]] + ch[1:]
            sp = [scn_sp[scn_len[0]]] + list(sp[1:])
        enc_n = _per_level(cfg.encoder_convs, nl)
        dec_n = _per_level(cfg.decoder_convs, nl)
        act = cfg.activation
        self.pooling = _Pooling(hier)

        if time_embedding is not None and (time_embedding.kind != cfg.time_embedding
                                           or (cfg.time_embedding != "luo" and time_embedding.dim != cfg.time_dim)):
            raise ValueError(f"time_embedding: expected a {cfg.time_embedding!r} embedding of dim {cfg.time_dim}, "
                             f"found {time_embedding.kind!r} of dim {time_embedding.dim}")
        self.time_embed = time_embedding or TimeEmbedding(cfg.time_embedding, cfg.time_dim)
        self.identity = (IdentityEncoder(hier, self.pooling, cfg.identity_level, cfg.identity_channels,
                                         cfg.identity_dim, act) if cfg.identity_encoder else None)
        if cfg.style_dim < 0 or (cfg.style_dim > 0 and cfg.style_codes < 2):
            raise ValueError(f"model config style_dim/style_codes: expected style_dim 0, or > 0 with at least 2 "
                             f"codes, found {cfg.style_dim}/{cfg.style_codes}")
        cond = (self.time_embed.dim + cfg.signal_dim + cfg.style_dim
                + (cfg.identity_dim if cfg.identity_encoder else 0))
        self.cond_dim = cond

        in0 = 3 + (3 if cfg.neutral_input else 0)
        # level-0 input conv; the per-vertex index embedding goes through its own (batch-free) conv
        self.input_conv = SpiralConv(in0, ch[0], sp[0])
        if cfg.index_embedding_dim > 0:
            self.index_embedding = nn.Parameter(torch.randn(self.level_sizes[0], cfg.index_embedding_dim) * 0.1)
            self.index_conv = SpiralConv(cfg.index_embedding_dim, ch[0], sp[0], bias=False)
        else:
            self.index_embedding = None
            self.index_conv = None
        self.input_gate = nn.Linear(cond, ch[0])
        self.input_hbias = nn.Linear(cond, ch[0], bias=False)
        self.act0 = _activation(act)

        self.enc = nn.ModuleList()
        self.mid = nn.ModuleList()
        self.dec = nn.ModuleList()
        self.layers = nn.ModuleList()
        if self.scn:  # the paper's full-resolution stack
            for i in range(1, len(scn_ch)):
                self.layers.append(ConditionedSpiralBlock(scn_ch[i - 1], scn_ch[i], scn_sp[scn_len[i]], cond, act))
            self.output_conv = SpiralConv(scn_ch[-1], 3, scn_sp[scn_len[-1]])
        for l in range(nl if not self.scn else 0):
            blocks = nn.ModuleList()
            cin = ch[l - 1] if l > 0 else ch[0]
            for _ in range(enc_n[l] if l > 0 else enc_n[0] - 1):
                blocks.append(ConditionedSpiralBlock(cin, ch[l], sp[l], cond, act))
                cin = ch[l]
            if l > 0 and enc_n[l] == 0:
                raise ValueError("encoder_convs: expected >= 1 per level above 0")
            self.enc.append(blocks)
        if cfg.decoder_width not in ("same", "next"):
            raise ValueError(f"decoder_width: expected same|next, found {cfg.decoder_width!r}")
        narrow = cfg.decoder_width == "next" and nl > 1 and not self.scn
        nb = cfg.bottleneck_convs
        # without a bottleneck block the coarsest level has no block of its own to narrow

        def up_width(l):  # channels a decoder level l < nl - 1 receives from the level below it
            return ch[l] if narrow and (l + 1 < nl - 1 or nb > 0) else ch[l + 1]

        if not self.scn:
            self.mid.extend([ConditionedSpiralBlock(ch[-1], ch[-2] if narrow and i == nb - 1 else ch[-1],
                                                    sp[-1], cond, act) for i in range(nb)])
        for l in range(nl - 1 if not self.scn else 0):
            blocks = nn.ModuleList()
            cin = up_width(l) + ch[l]
            # decoder_convs[0] = 0: the output conv reads [upsampled ; skip] at level 0 directly
            n_blocks = dec_n[l] if l == 0 else max(1, dec_n[l])
            for i in range(n_blocks):
                cout = ch[l - 1] if narrow and l > 0 and i == n_blocks - 1 else ch[l]
                blocks.append(ConditionedSpiralBlock(cin, cout, sp[l], cond, act))
                cin = cout
            self.dec.append(blocks)
        self.up_spiral = None
        if not self.scn:
            out_in = ch[0] if (nl == 1 or dec_n[0] > 0) else up_width(0) + ch[0]
            self.output_conv = SpiralConv(out_in, 3, sp[0])
            # each decoder level's first conv reads [up-sampled ; skip] without up-sampling
            self.up_spiral = _UpSpiral(hier, sp) if nl > 1 else None
        with torch.no_grad():
            self.output_conv.weight.mul_(0.1)
            self.output_conv.bias.zero_()
        # drawn last, so the network's own weights are those of a run without codes
        self.style_codes = (nn.Parameter(torch.randn(cfg.style_codes, cfg.style_dim) * STYLE_INIT_STD)
                            if cfg.style_dim > 0 else None)

    # ----------------------------------------------------------------------------------------
    def style_distribution(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The Gaussian fitted to the learned style codes: (mean [D], lower Cholesky factor of the
        covariance [D, D], with a 1e-6 ridge), float32 on the codes' device."""
        z = self.style_codes.detach().double()
        mu = z.mean(0)
        cov = torch.cov(z.T).reshape(z.shape[1], z.shape[1]) + 1e-6 * torch.eye(z.shape[1], dtype=z.dtype,
                                                                                    device=z.device)
        return mu.float(), torch.linalg.cholesky(cov).float()

    def draw_styles(self, keys, seed: int = 0, temperature: float = 1.0) -> torch.Tensor:
        """One style code per take [S, D]: mean + temperature x L z, z ~ N(0, I) drawn from take
        ``keys[s]`` of ``seed`` alone (the same take gets the same code however takes are batched)."""
        mu, chol = self.style_distribution()
        zs = []
        for k in keys:
            g = torch.Generator().manual_seed((int(seed) * 1_000_003 + int(k) * 7_919 + 0x5EED) % (2 ** 63))
            zs.append(torch.randn(mu.shape[0], generator=g, dtype=torch.float64))
        z = torch.stack(zs).float().to(mu.device)
        return mu + float(temperature) * z @ chol.T

    def with_style(self, signal: torch.Tensor) -> torch.Tensor:
        """``signal`` [..., M] or [..., M + D]: the conditioning's signal part, the codes' mean
        appended when it carries no code."""
        m = self.config.signal_dim
        if self.style_codes is None or signal.shape[-1] == m + self.config.style_dim:
            return signal
        if signal.shape[-1] != m:
            raise ValueError(f"signal: expected {m} or {m + self.config.style_dim} columns, found {signal.shape[-1]}")
        mu = self.style_codes.detach().mean(0).to(signal.dtype)
        return torch.cat([signal, mu.expand(*signal.shape[:-1], mu.shape[0])], dim=-1)

    # ----------------------------------------------------------------------------------------
    def condition(self, t: torch.Tensor, signal: torch.Tensor, neutral_vm: torch.Tensor | None,
                  identity: torch.Tensor | None = None) -> torch.Tensor:
        parts = [self.time_embed(t), self.with_style(signal).to(self.input_gate.weight.dtype)]
        if identity is not None:
            parts.append(identity)
        elif self.identity is not None:
            if neutral_vm is None:
                b = t.shape[0]
                neutral_vm = signal.new_zeros(self.level_sizes[0], b, 3)
            parts.append(self.identity(neutral_vm))
        return torch.cat(parts, dim=1)

    @torch.no_grad()
    def prepare_neutral(self, neutral: torch.Tensor | None, batch: int = 1) -> dict:
        """The parts of a pass that depend only on the (normalised) neutral, for reuse at every
        sampling step: ``identity`` [B, identity_dim] (the identity encoder's code; absent without
        one) and ``neutral_h`` [B, N, C0], the input conv's response to the neutral input channels
        plus the index embedding's conv and the bias. ``neutral`` [B, N, 3] or None (= the mean
        neutral, ``batch`` rows). ``forward(x, t, signal, prepared=...)`` with these rows equals
        ``forward(x, t, signal, neutral)`` up to float summation order (the input conv is linear)."""
        n0 = self.level_sizes[0]
        if neutral is None:
            w = self.input_gate.weight
            neutral = w.new_zeros(batch, n0, 3)
        nvm = neutral.transpose(0, 1)
        b = nvm.shape[1]
        out = {}
        if self.identity is not None:
            out["identity"] = self.identity(nvm)
        if self.config.neutral_input:
            h = self.input_conv.forward_channels(nvm.contiguous(), 3, bias=True)
        else:
            h = self.input_conv.bias.expand(n0, b, -1).clone()
        if self.index_embedding is not None:
            h = h + self.index_conv(self.index_embedding[:, None, :])
        out["neutral_h"] = h.transpose(0, 1).contiguous()
        return out

    def trunk(self, h: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """The U-Net from the conditioned input features h [N, B, C0] (vertex-major) and the
        condition c [B, D] to the output conv's eps part [B, N, 3] (before the prior skip).
        With ``architecture="scn"`` the full-resolution stack instead."""
        if self.scn:
            for blk in self.layers:
                h = blk(h, c)
            return self.output_conv(h).transpose(0, 1)
        skips = []
        for l in range(self.num_levels):
            if l > 0:
                h = self.pooling.pool_down(l - 1, h)
            for blk in self.enc[l]:
                h = blk(h, c)
            skips.append(h)
        for blk in self.mid:
            h = blk(h, c)
        # the first conv of each decoder level reads [U h ; skip] through the sparse operator of
        # up_spiral_conv (the same sums in another order, ~1.25x faster training);
        # autograd_backward() takes the reference path: up-sample, concatenate, convolve
        fused = _spiral.OWN_BACKWARD and _spiral.FUSED_UP
        for l in range(self.num_levels - 2, -1, -1):
            blocks = list(self.dec[l])
            if fused:
                up = self.up_spiral.levels[l]
                if not blocks:  # level 0 without a decoder block: the output conv reads them
                    return self.output_conv.forward_up(h, skips[l], up).transpose(0, 1)
                h = blocks.pop(0).forward_up(h, skips[l], up, c)
            else:
                h = _cat_channels(self.pooling.pool_up(l, h), skips[l])
            for blk in blocks:
                h = blk(h, c)
        return self.output_conv(h).transpose(0, 1)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, signal: torch.Tensor,
                neutral: torch.Tensor | None = None, prepared: dict | None = None) -> torch.Tensor:
        b, n, _ = x_t.shape
        if n != self.level_sizes[0]:
            raise ValueError(f"x_t: expected {self.level_sizes[0]} vertices, found {n}")
        if t.dim() == 0:
            t = t.expand(b)
        x_vm = x_t.transpose(0, 1)
        if prepared is not None:  # the neutral's share of the pass, computed once (prepare_neutral)
            c = self.condition(t, signal, None, prepared.get("identity"))
            h = self.input_conv.forward_channels(x_vm.contiguous(), 0, bias=False)
            h = h + prepared["neutral_h"].transpose(0, 1)
        else:
            nvm = neutral.transpose(0, 1) if neutral is not None else None
            c = self.condition(t, signal, nvm)

            feats = [x_vm]
            if self.config.neutral_input:
                feats.append(nvm if nvm is not None else x_vm.new_zeros(n, b, 3))
            h = self.input_conv(torch.cat(feats, dim=2) if len(feats) > 1 else x_vm)
            if self.index_embedding is not None:
                h = h + self.index_conv(self.index_embedding[:, None, :])
        h = self.act0(torch.addcmul(self.input_hbias(c), h, torch.sigmoid(self.input_gate(c))))
        return self.trunk(h, c)  # [B, N, 3]

    def add_prior(self, out: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor, schedule) -> torch.Tensor:
        """The eps prediction from the network's output ``out`` = ``forward(x_t, t, ...)``: with
        ``prior_skip``, ``schedule.prior_skip(out, x_t, t)`` (+ sqrt(1 - alpha_bar_t) x_t), or
        ``schedule.v_to_eps(out, x_t, t)`` when the network predicts v, else ``out``. (Training
        calls ``forward`` through DDP, then this.)"""
        if not self.config.prior_skip:
            return out
        if t.dim() == 0:
            t = t.expand(x_t.shape[0])
        if self.config.prediction == "v":
            return schedule.v_to_eps(out, x_t, t)
        return schedule.prior_skip(out, x_t, t)

    def eps(self, x_t: torch.Tensor, t: torch.Tensor, signal: torch.Tensor, neutral: torch.Tensor | None = None,
            prepared: dict | None = None, *, schedule) -> torch.Tensor:
        """Predicted noise [B,N,3]: :meth:`forward` plus, with ``prior_skip``, the prior term of
        ``schedule`` (the :class:`~animateme.diffusion.schedule.DiffusionSchedule` the model was
        trained with)."""
        return self.add_prior(self(x_t, t, signal, neutral, prepared), x_t, t, schedule)


def build_denoiser(template, config: DenoiserConfig | None, schedule) -> Denoiser:
    """A :class:`Denoiser` for ``schedule`` (what training and checkpoint loading build): its time
    embedding is built from the schedule first, in the order the network's weights are drawn."""
    cfg = config or DenoiserConfig()
    return Denoiser(template, cfg, TimeEmbedding(cfg.time_embedding, cfg.time_dim, schedule))


def _cat_channels(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``torch.cat([a, b], dim=2)`` for vertex-major [N, B, C] features, done on [N*B, C] views:
    the same values, but torch's CPU cat of 3-D tensors along a short last dimension is far slower
    than the 2-D one (docs/NOTES.md, "Network pass")."""
    n, bsz = a.shape[:2]
    return torch.cat([a.reshape(n * bsz, -1), b.reshape(n * bsz, -1)], dim=1).view(n, bsz, -1)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = ["Denoiser", "DenoiserConfig", "build_denoiser", "Hierarchy", "TimeEmbedding", "IdentityEncoder", "count_parameters"]
