"""Frame-wise DDPM training of the AnimateMe denoiser.

Every batch element is one random frame (animation a, frame k) of a random *training* animation,
with its own expression signal e_{a,k}; the loss is the epsilon-prediction MSE
``mean ||eps - s_theta(sqrt(ab_t) d + sqrt(1-ab_t) eps, t, e, neutral)||^2`` on normalised
deformations (the paper sums over vertices; the mean differs by the constant 3N, to which Adam is
invariant, and keeps the logged numbers comparable across meshes).

Frame sampling ("progression", the default): frame k of an animation is drawn with probability
proportional to ``progression_floor + progression[a,k]``, so the many near-neutral frames at the
start of every animation do not dominate (with floor 0.25 a neutral frame is drawn 5x less often
than an apex frame); "uniform" draws all frames equally.

Distributed: launched by ``torchrun`` (WORLD_SIZE > 1), each rank draws a disjoint shard of the
global batch (batch_size / world_size frames) from its own rank-seeded generator; gradients are
averaged by DDP; only rank 0 writes checkpoints, metrics and the progress bar.
"""
from __future__ import annotations

import json
import os
import random
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from .checkpoint import (CHECKPOINT_FORMAT, FORMAT_VERSION, Normalisation, checkpoint_hierarchy,
                         read_checkpoint, save_checkpoint, schedule_config_json, template_payload)
from .diffusion.schedule import DiffusionSchedule, ScheduleConfig
from .errors import AnimateMeError
from .expression import TrainingSignals
from .nn.denoiser import DenoiserConfig, Hierarchy, build_denoiser, count_parameters
from .optim import (EMA, SUBNORMAL_SWEEP_EVERY, flush_denormals, fused_adam,  # noqa: F401  (EMA: also
                    warmup_lr, zero_subnormals_)                            # importable from here)
from .training import InterruptGuard, MetricsLog, TrainingInterrupted, rng_state, set_rng_state
from .utils import resolve_device

METRICS_HEADER = ["step", "loss", "lr", "frames_per_s", "time", "heldout_loss"]


@dataclass
class TrainConfig:
    """Training hyper-parameters (saved as JSON in every checkpoint).

    steps: optimisation steps; batch_size: frames per step (global, split across ranks);
    lr -> lr_final: cosine (or exponential) decay over ``steps`` after ``warmup_steps`` linear warm-up;
    ema_decay: EMA of weights, with warm-up decay_t = min(ema_decay, (1+t)/(10+t));
    grad_clip: max global gradient norm (0 = off); weight_decay: decoupled (AdamW's: w <- w - lr *
    weight_decay * w; :func:`animateme.optim.fused_adam`); identity_swap: probability that a training
    frame's deformation is paired with another training animation's neutral (all animations share
    the topology), which decouples identity and motion so the model cannot key a subject's
    performance style to its face; identity_dropout: probability that a training frame is
    conditioned on the mean face (a zero normalised neutral) instead of its own, so a model with
    identity inputs (``model.identity_encoder`` / ``neutral_input``) must also denoise without
    them and cannot rely on the face alone (no effect without identity inputs: the network never
    reads the neutral then); intensity_augment: sigma of a log-normal factor r (clamped to
    exp(+-2 sigma)) by which a training frame's deformation *and* its signal are scaled together, so
    every performance's style is also seen at other intensities (0 = off). With the paper's global
    scaling the signal's extremeness comes from the apex magnitude, so a performance's frames reach a
    signal level only up to its own extremeness: at the training-mean extremeness fewer than half
    of a class's performances contribute to the apex frames, which narrows the takes (docs/NOTES.md,
    session 16); style_mix: probability that a training frame is a region-wise blend of two
    training performances of its class (:class:`StyleMixer`: a smooth random cut across the face
    takes one side from each, the partner's frame at the same progression, the signal's
    extremeness that of the blended apex), so the model sees new combinations of how each region
    moves instead of only the few performances a class has (0 = off); signal_jitter: sigma of a
    log-normal factor (clamped to exp(+-2 sigma)) by which a training frame's *signal* alone is
    scaled, its deformation left as it is (0 = off). With global scaling a performance's
    extremeness nearly identifies it within its class, so the training data hold one performance
    per signal value and the model has little to be diverse about at a given signal; jittering
    the signal lets neighbouring performances share it (conditioning augmentation), at the price
    of looser intensity control; min_snr: gamma of Min-SNR-gamma loss weighting (Hang et al.
    2023; 0 = off, the default): each frame's eps MSE weighted by min(SNR_t, gamma) / SNR_t,
    i.e. the clean-sample MSE capped at SNR gamma, so the nearly clean steps, where the eps
    target is hardest and matters least, weigh less against the noisy ones where an animation's
    style is decided (``DiffusionSchedule.loss_weights``; with ``model.prediction = "v"`` and
    min_snr 0 the loss is the v MSE); style_prior: with ``model.style_dim`` > 0, the weight of
    the mean squared norm of the batch's style codes added to the loss (the auto-decoder's
    Gaussian prior, which keeps the codes near the origin; docs/NOTES.md, session 19);
    scaling: expression-signal scaling
    ("global" = onehot*progression*extremeness, "local" = without extremeness);
    normalisation: the deformation scale, saved with the model: "global" (one scalar RMS: unit
    variance) | "per_vertex" | "face" (the neutral face's RMS size, the paper's scale);
    signal_prior: diffuse around the training frames' least-squares linear map from signal to
    deformation (per class its average motion per unit of signal), on the residual at unit scale
    (:attr:`animateme.checkpoint.Normalisation.basis`; False = the deformation itself, as before);
    frame_sampling: "progression" | "uniform" (see module doc); eval_every: held-out denoising loss
    every N steps (0 = off), on ``eval_frames`` fixed test frames; threads: torch CPU threads
    (0 = auto: re-measures every 1000 steps whether 1 thread or all cores / local ranks is faster —
    fix it for bit-exact resume, as float summation order depends on the thread count);
    device: None = cuda if present. model: the network (:class:`DenoiserConfig`, a ``[model]``
    TOML table); schedule: the noise schedule (:class:`ScheduleConfig`, a ``[schedule]`` table;
    ``diffusion_steps`` / ``beta_start`` / ``beta_end`` in a ``[model]`` table, as configs written
    before it had its own, are read into it). compile: "auto" | "on" | "off": train through
    ``torch.compile`` (TorchInductor's fused kernels) after a one-off compilation of ~1-3 minutes
    (seconds once cached). "auto" (the default) trains eagerly: since the spiral convs have their
    own backward (session 7) the eager step is faster than the compiled one (1 thread: 0.59x
    compiled / eager; before it, compiling gained 1.21x on one thread and lost on two;
    docs/NOTES.md). A compiled step that fails falls back to eager with one warning line. The compiled model
    computes the same function (the same losses to the digit) and the checkpoint is the same; with
    ``threads = 0`` and "on" the thread count is measured once, before compiling, since compiled kernels keep theirs.
    """

    steps: int = 20000
    batch_size: int = 32
    lr: float = 1e-3
    lr_final: float = 1e-4
    lr_schedule: str = "cosine"
    warmup_steps: int = 100
    ema_decay: float = 0.999
    grad_clip: float = 1.0
    weight_decay: float = 0.0
    identity_swap: float = 0.0
    identity_dropout: float = 0.0
    intensity_augment: float = 0.0
    style_mix: float = 0.0
    signal_jitter: float = 0.0
    min_snr: float = 0.0
    style_prior: float = 1e-3
    scaling: str = "global"
    normalisation: str = "global"
    signal_prior: bool = False
    frame_sampling: str = "progression"
    progression_floor: float = 0.25
    seed: int = 0
    checkpoint_every: int = 1000
    keep_checkpoints: bool = False
    log_every: int = 50
    eval_every: int = 0
    eval_frames: int = 256
    device: str | None = None
    num_workers: int = 0
    threads: int = 0
    compile: str = "auto"
    model: DenoiserConfig = field(default_factory=DenoiserConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)

    def validate(self) -> None:
        def bad(name, exp, found):
            raise AnimateMeError(f"train config {name}: expected {exp}, found {found!r}")

        from .utils import check_field_types

        check_field_types(self, "train config")
        check_field_types(self.model, "train config model")
        check_field_types(self.schedule, "train config schedule")

        if self.steps < 1:
            bad("steps", ">= 1", self.steps)
        if self.batch_size < 1:
            bad("batch_size", ">= 1", self.batch_size)
        if not self.lr > 0 or not self.lr_final > 0:
            bad("lr/lr_final", "> 0", (self.lr, self.lr_final))
        if self.lr_schedule not in ("cosine", "exponential", "constant"):
            bad("lr_schedule", "cosine|exponential|constant", self.lr_schedule)
        if not 0 <= self.ema_decay < 1:
            bad("ema_decay", "in [0, 1)", self.ema_decay)
        if not 0.0 <= float(self.identity_swap) <= 1.0:
            bad("identity_swap", "a probability in [0, 1]", self.identity_swap)
        if not 0.0 <= float(self.identity_dropout) <= 1.0:
            bad("identity_dropout", "a probability in [0, 1]", self.identity_dropout)
        if self.scaling not in ("global", "local"):
            bad("scaling", "global|local", self.scaling)
        if not 0.0 <= float(self.intensity_augment) <= 2.0:
            bad("intensity_augment", "a log-normal sigma in [0, 2]", self.intensity_augment)
        if self.intensity_augment > 0 and self.scaling != "global":
            bad("intensity_augment", "0 with scaling 'local' (its signal carries no intensity to scale with "
                "the deformation)", self.intensity_augment)
        if not 0.0 <= float(self.signal_jitter) <= 2.0:
            bad("signal_jitter", "a log-normal sigma in [0, 2]", self.signal_jitter)
        if self.signal_jitter > 0 and self.scaling != "global":
            bad("signal_jitter", "0 with scaling 'local' (its signal carries no intensity to jitter)",
                self.signal_jitter)
        if not 0.0 <= float(self.style_prior) or self.model.style_dim < 0:
            bad("style_prior/model.style_dim", ">= 0 / >= 0", (self.style_prior, self.model.style_dim))
        if not 0.0 <= float(self.min_snr) <= 1e4:
            bad("min_snr", "a Min-SNR gamma in [0, 1e4] (0 = off)", self.min_snr)
        if self.model.prediction not in ("eps", "v"):
            bad("model.prediction", "eps|v", self.model.prediction)
        if self.model.prediction == "v" and not self.model.prior_skip:
            bad("model.prior_skip", "true with prediction 'v' (its eps is the prior skip plus the scaled "
                "output)", self.model.prior_skip)
        if not 0.0 <= float(self.style_mix) <= 1.0:
            bad("style_mix", "a probability in [0, 1]", self.style_mix)
        if self.normalisation not in ("global", "per_vertex", "face"):
            bad("normalisation", "global|per_vertex|face", self.normalisation)
        if self.model.architecture not in ("unet", "scn"):
            bad("model.architecture", "unet|scn", self.model.architecture)
        if self.frame_sampling not in ("progression", "uniform"):
            bad("frame_sampling", "progression|uniform", self.frame_sampling)
        if self.checkpoint_every < 0 or self.log_every < 1:
            bad("checkpoint_every/log_every", ">= 0 / >= 1", (self.checkpoint_every, self.log_every))
        if self.threads < 0:
            bad("threads", ">= 0 (0 = all cores)", self.threads)
        if self.compile not in ("auto", "on", "off"):
            bad("compile", "auto|on|off", self.compile)
        if self.warmup_steps < 0 or self.eval_every < 0 or self.eval_frames < 1 or self.num_workers < 0:
            bad("warmup_steps/eval_every/eval_frames/num_workers", ">= 0 / >= 0 / >= 1 / >= 0",
                (self.warmup_steps, self.eval_every, self.eval_frames, self.num_workers))
        if not 0 <= self.grad_clip or not 0 <= self.weight_decay or not 0 <= self.progression_floor:
            bad("grad_clip/weight_decay/progression_floor", ">= 0", (self.grad_clip, self.weight_decay,
                                                                  self.progression_floor))
        if self.model.time_embedding not in ("luo", "sinusoidal", "learned"):
            bad("model.time_embedding", "luo|sinusoidal|learned", self.model.time_embedding)
        if self.schedule.num_steps < 2 or self.schedule.kind != "linear":
            bad("schedule", "num_steps >= 2 and kind 'linear'", self.schedule)
        if not 0 < self.schedule.beta_start <= self.schedule.beta_end < 1:
            bad("schedule.beta_start/beta_end", "0 < beta_start <= beta_end < 1",
                (self.schedule.beta_start, self.schedule.beta_end))

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("model", "schedule")}
        d["model"] = self.model.to_dict()
        d["schedule"] = self.schedule.to_dict()
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise AnimateMeError(f"train config: unknown field(s) {unknown}; expected some of {sorted(names)}")
        model = d.pop("model", None)
        schedule = d.pop("schedule", None)
        if not isinstance(model, DenoiserConfig):  # a [model] table may still carry the schedule's keys
            model, old = ScheduleConfig.split_model_config(dict(model or {}))
            if old is not None and not isinstance(schedule, ScheduleConfig):
                schedule = {**old.to_dict(), **(schedule or {})}
        mc = model if isinstance(model, DenoiserConfig) else DenoiserConfig.from_dict(model)
        try:
            sc = schedule if isinstance(schedule, ScheduleConfig) else ScheduleConfig.from_dict(
                schedule or {}, "train config schedule")
        except ValueError as exc:
            raise AnimateMeError(str(exc)) from None
        return cls(model=mc, schedule=sc, **d)

    @classmethod
    def preset(cls, name: str | None) -> "TrainConfig":
        """The defaults (``None``) or a named preset: ``"paper"`` is the paper's configuration
        (its full-resolution network without identity inputs, a learned 128-d timestep embedding,
        the face-scale normalisation); sample it with ``--preset paper`` too (DDPM-1000
        consistent noise, t_s = 400)."""
        if name is None:
            return cls()
        if name not in TRAIN_PRESETS:
            raise AnimateMeError(f"--preset: expected one of {sorted(TRAIN_PRESETS)}, found {name!r}")
        return cls().replace(**TRAIN_PRESETS[name])

    @classmethod
    def from_toml(cls, path: str | os.PathLike, overrides: dict | None = None,
                  base: "TrainConfig | None" = None) -> "TrainConfig":
        """Read a TOML file (top-level TrainConfig keys, a [model] table for DenoiserConfig) over
        ``base`` (default: the defaults); ``overrides`` (non-None values) win. Unknown keys are errors."""
        from .utils import read_toml

        p = Path(path)
        d = read_toml(p, table="train")  # a [train] table is allowed too
        if base is not None:
            b = base.to_dict()
            m, old = ScheduleConfig.split_model_config(dict(d.get("model") or {}))
            sch = {**b["schedule"], **(old.to_dict() if old else {}), **(d.get("schedule") or {})}
            d = {**b, **d, "model": {**b["model"], **m}, "schedule": sch}
        from .utils import check_field_types

        try:
            cfg = cls.from_dict(d)
            check_field_types(cfg, "train config")  # value ranges are checked after the flags (validate)
            check_field_types(cfg.model, "train config model")
        except AnimateMeError as exc:
            raise AnimateMeError(f"{p}: {exc}") from exc
        except (TypeError, ValueError) as exc:
            raise AnimateMeError(f"{p}: expected TrainConfig fields, found {exc}") from exc
        return cfg.replace(**(overrides or {}))

    @classmethod
    def for_run(cls, out: str | os.PathLike, *, preset: str | None = None, config: str | os.PathLike | None = None,
                overrides: dict | None = None, resume: bool = False) -> "TrainConfig":
        """The config of a ``train`` run into ``out``: the ``preset`` (None = the defaults) under a
        TOML ``config``; or, resuming without one, the run's own ``out/config.json`` (defaults may
        have changed since); ``overrides`` (non-None values; ``model`` / ``schedule`` dicts merge)
        win. What ``animateme train`` does with its flags."""
        base = cls.preset(preset)
        if config:
            return cls.from_toml(config, overrides, base=base)
        stored = Path(out) / "config.json"
        if resume and stored.is_file():
            try:
                d = json.loads(stored.read_text("utf-8"))
            except (OSError, ValueError) as exc:
                raise AnimateMeError(f"{stored}: expected the run's JSON config, found {exc}") from exc
            return cls.from_dict(d).replace(**(overrides or {}))
        return base.replace(**(overrides or {}))

    def replace(self, **kw) -> "TrainConfig":
        d = self.to_dict()
        for k, v in kw.items():
            if v is None:
                continue
            if k in ("model", "schedule") and isinstance(v, dict):
                d[k] = {**d[k], **v}
            else:
                d[k] = v
        return TrainConfig.from_dict(d)


TRAIN_PRESETS = {
    "paper": dict(normalisation="face",
                  model=dict(architecture="scn", identity_encoder=False, neutral_input=False,
                             time_embedding="learned", time_dim=128)),
    # the decoder narrowed before each up-sampling, the two coarsest levels wider: 1.13x the
    # default's training throughput (1.26x before session 9), held-out eps-MSE +2.3% [-0.8, +5.4]
    # at equal steps (docs/NOTES.md, session 8)
    "fast": dict(model=dict(decoder_width="next", channels=(8, 16, 32, 96, 192))),
}


# --------------------------------------------------------------------------------------------
# Learning rate, EMA
# --------------------------------------------------------------------------------------------
def learning_rate(cfg: TrainConfig, step: int) -> float:
    """LR used for optimisation step ``step`` (0-based)."""
    return warmup_lr(step, cfg.steps, cfg.warmup_steps, cfg.lr, cfg.lr_final, cfg.lr_schedule)


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------
def _load_data(data):
    if isinstance(data, (str, os.PathLike)):
        from .data.prepare import PreparedDataset

        return PreparedDataset.load(data)
    if getattr(data, "template", None) is None:
        raise AnimateMeError("data.template: expected a dataset with a mesh template to train on, found none")
    return data


class FrameSampler:
    """Draws (animation, frame) pairs of the training animations, reproducibly from a generator."""

    def __init__(self, train_idx: np.ndarray, progression: np.ndarray, mode: str, floor: float):
        self.train_idx = torch.as_tensor(np.asarray(train_idx, dtype=np.int64))
        k = progression.shape[1]
        self.k = k
        p = np.asarray(progression[train_idx], dtype=np.float64)  # [A_tr, K]
        w = np.ones_like(p) if mode == "uniform" else floor + np.clip(p, 0, None)
        w = w / w.sum(axis=1, keepdims=True) / len(train_idx)  # each animation equally likely
        self.weights = torch.as_tensor(w.reshape(-1))

    def draw(self, n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        flat = torch.multinomial(self.weights, n, replacement=True, generator=gen)
        return self.train_idx[flat // self.k], flat % self.k


# --------------------------------------------------------------------------------------------
# Distributed helpers
# --------------------------------------------------------------------------------------------
def swap_identities(anim: torch.Tensor, train_idx: torch.Tensor, p: float, gen: torch.Generator) -> torch.Tensor:
    """Whose neutral each drawn frame is conditioned on: ``anim`` [B] (its own) or, with
    probability ``p``, a random training animation's (``train_idx`` [A_train]). All animations
    share the topology, so a deformation can be applied to another subject's face; this keeps the
    model from keying a performance style to the face it was captured on. p = 0 draws nothing
    from ``gen`` (runs without the augmentation stay bit-identical)."""
    if p <= 0:
        return anim
    b = anim.shape[0]
    other = train_idx[torch.randint(0, len(train_idx), (b,), generator=gen)]
    return torch.where(torch.rand(b, generator=gen) < p, other, anim)


def identity_keep(batch: int, p: float, gen: torch.Generator) -> torch.Tensor | None:
    """Identity dropout: a [batch, 1, 1] float mask, 0 (the frame sees the mean face: a zero
    normalised neutral) with probability ``p``, else 1; None for p = 0, which draws nothing from
    ``gen`` (runs without it stay bit-identical)."""
    if p <= 0:
        return None
    return (torch.rand(batch, generator=gen) >= p).float().view(batch, 1, 1)


def intensity_factors(batch: int, sigma: float, gen: torch.Generator) -> torch.Tensor | None:
    """Intensity augmentation: [batch] factors r = exp(sigma * z), z ~ N(0, 1) clamped to [-2, 2],
    by which a frame's deformation and its expression signal are scaled together; None for
    sigma = 0, which draws nothing from ``gen`` (runs without it stay bit-identical)."""
    if sigma <= 0:
        return None
    return torch.exp(sigma * torch.randn(batch, generator=gen).clamp_(-2.0, 2.0))


class StyleMixer:
    """Style mixing: region-wise blends of two training performances of the same class.

    A performance style is *where and how much* each region moves; a class has only as many of
    them as training subjects. With probability ``p`` a drawn frame (a, k) is replaced by
    w * d[a, k] + (1 - w) * d[b, j]: b another training animation of a's class, j its frame
    whose progression is nearest a's at k, and w [N] a smooth random cut across the face (a
    sigmoid across a random plane through the template, at a random quantile in [0.25, 0.75] of
    the vertices, soft over ``width`` of their spread), so each side moves as one of the two
    performances does. The frame keeps a's progression, and its signal's extremeness is a's
    scaled by the blended apex's mean displacement over a's (extremeness is the class-normalised
    apex displacement). Classes with one training animation are never mixed.

    train_idx [A_tr]; label [A]; progression [A,K]; apex [A,N,3] (each animation's last,
    apex frame); vertices [N,3] (the template's positions).
    """

    def __init__(self, train_idx, label, progression, apex, vertices, p: float, width: float = 0.1):
        self.p = float(p)
        self.width = float(width)
        train_idx = np.asarray(train_idx, dtype=np.int64)
        label = np.asarray(label, dtype=np.int64)
        a_count = len(label)
        # per animation: the other training animations of its class, padded ([A, M]); count [A]
        members = {c: train_idx[label[train_idx] == c] for c in np.unique(label[train_idx])}
        width_m = max(1, max(len(m) for m in members.values()))
        others = np.zeros((a_count, width_m), dtype=np.int64)
        count = np.zeros(a_count, dtype=np.int64)
        for i in train_idx:
            o = members[label[i]]
            o = o[o != i]
            others[i, :len(o)] = o
            count[i] = len(o)
        self.others, self.count = torch.from_numpy(others), torch.from_numpy(count)
        self.progression = torch.as_tensor(np.asarray(progression, dtype=np.float32))
        v = torch.as_tensor(np.asarray(vertices, dtype=np.float32))
        v = v - v.mean(0)
        self.vertices = v / v.pow(2).sum(1).mean().sqrt().clamp_min(1e-12)
        apex = torch.as_tensor(np.asarray(apex, dtype=np.float32))
        self.apex = apex
        self.apex_mag = apex.norm(dim=-1).mean(-1).clamp_min(1e-12)  # [A]

    def draw(self, a: torch.Tensor, k: torch.Tensor, gen: torch.Generator):
        """For frames (a [B], k [B]): (mixed [B] bool, partner b [B], its frame j [B], weights
        w [B, N] on a's side, extremeness ratio [B]); None for p = 0, which draws nothing from
        ``gen`` (runs without it stay bit-identical). Unmixed rows have w = 1 and ratio 1."""
        if self.p <= 0:
            return None
        bsz, n = a.shape[0], self.vertices.shape[0]
        cnt = self.count[a]
        mixed = (torch.rand(bsz, generator=gen) < self.p) & (cnt > 0)
        pick = (torch.rand(bsz, generator=gen) * cnt.clamp_min(1)).long().clamp_max(cnt.clamp_min(1) - 1)
        b = torch.where(mixed, self.others[a, pick], a)
        j = (self.progression[b] - self.progression[a, k][:, None]).abs().argmin(dim=1)
        u = torch.randn(bsz, 3, generator=gen)
        u = u / u.norm(dim=1, keepdim=True).clamp_min(1e-12)
        q = 0.25 + 0.5 * torch.rand(bsz, generator=gen)
        proj = u @ self.vertices.T  # [B, N]
        srt = proj.sort(dim=1).values
        cut = srt.gather(1, (q * (n - 1)).round().long()[:, None])
        spread = proj.std(dim=1, keepdim=True).clamp_min(1e-12)
        w = torch.sigmoid((proj - cut) / (self.width * spread))
        w = torch.where(mixed[:, None], w, torch.ones_like(w))
        blend = w[..., None] * self.apex[a] + (1 - w[..., None]) * self.apex[b]
        ratio = blend.norm(dim=-1).mean(-1) / self.apex_mag[a]
        ratio = torch.where(mixed, ratio, torch.ones_like(ratio))
        return mixed, b, j, w, ratio


@dataclass
class _Dist:
    world: int = 1
    rank: int = 0
    local_rank: int = 0
    local_world: int = 1
    initialised_here: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_str: str | None) -> _Dist:
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    here = False
    if not dist.is_initialized():
        dev = resolve_device(device_str)
        backend = "nccl" if dev.type == "cuda" else "gloo"
        if dev.type == "cuda":
            torch.cuda.set_device(local_rank)
        dist.init_process_group(backend=backend, init_method="env://")
        here = True
    return _Dist(dist.get_world_size(), dist.get_rank(), local_rank, local_world, here)


class _ThreadTuner:
    """``threads = 0``: time one step with 1 and one with all intra-op threads every ``period``
    steps (after a 1-thread warm-up step) and keep the faster: on an oversubscribed CPU more
    OpenMP threads can be far slower than one, on an idle machine all threads win (docs/NOTES.md
    "Measurements moved from code comments")."""

    def __init__(self, max_threads: int, period: int = 1000):
        self.cands = [1, max_threads] if max_threads > 1 else [1]
        self.best = 1
        self.period = period
        self.times: dict[int, float] = {}

    def _slot(self, i: int):
        if len(self.cands) == 1 or i == 0:
            return None, False
        ph = (i - 1) % self.period
        return (self.cands[ph], ph == len(self.cands) - 1) if ph < len(self.cands) else (None, False)

    def threads_for(self, i: int) -> int:
        c, _ = self._slot(i)
        return self.best if c is None else c

    def record(self, i: int, dt: float) -> None:
        c, last = self._slot(i)
        if c is None:
            return
        self.times[c] = dt
        if last:
            self.best = min(self.times, key=self.times.get)
            self.times = {}


# --------------------------------------------------------------------------------------------
# Metrics / progress
# --------------------------------------------------------------------------------------------
class _Progress:
    def __init__(self, enabled: bool, total: int, start: int):
        self.enabled = enabled
        self.bar = None
        self.total = total
        if not enabled:
            return
        from rich.console import Console

        self.console = Console(stderr=True)
        if self.console.is_terminal:
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)

            self.bar = Progress(TextColumn("train"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("loss {task.fields[loss]:.4f}"),
                                TextColumn("{task.fields[fps]:.0f} frames/s"),
                                TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                                console=self.console, transient=False)
            self.bar.start()
            self.task = self.bar.add_task("train", total=total, completed=start, loss=float("nan"), fps=0.0)

    def update(self, step: int, loss: float, fps: float, lr: float, eta_s: float, heldout=None,
               threads: int | None = None) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(self.task, completed=step, loss=loss, fps=fps)
        else:
            h = f" heldout {heldout:.4f}" if heldout is not None else ""
            self.console.print(f"step {step}/{self.total} loss {loss:.4f}{h} lr {lr:.2e} "
                               f"{fps:.0f} frames/s ETA {eta_s / 60:.1f} min"
                               + (f" threads {threads}" if threads else ""), highlight=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


# --------------------------------------------------------------------------------------------
# Held-out loss
# --------------------------------------------------------------------------------------------
@torch.no_grad()
def heldout_metrics(model: torch.nn.Module, schedule: DiffusionSchedule, norm: Normalisation,
                    deformations: torch.Tensor, signal: torch.Tensor, neutral_n: torch.Tensor,
                    anim: np.ndarray, n_frames: int = 256, seed: int = 1234, batch: int = 64,
                    x0_steps: tuple = (50, 250), device=None) -> dict:
    """Denoising metrics on fixed draws (animation in ``anim``, frame, t, noise; same for the same seed).

    eps_mse: mean squared eps error (t uniform in 0..T-1; normalised units, the training loss).
    x0_mm_t<s>: mean per-vertex error (mm) of the one-step x0 estimate
    ``(x_t - sqrt(1-ab) eps_hat) / sqrt(ab)`` after denormalising, at fixed t = s — comparable
    across normalisations. deformations [A,K,N,3] metres; signal [A,K,M]; neutral_n [A,N,3] normalised.
    """
    g = torch.Generator().manual_seed(seed)
    anim_t = torch.as_tensor(np.asarray(anim, dtype=np.int64))
    k = deformations.shape[1]
    a = anim_t[torch.randint(0, len(anim_t), (n_frames,), generator=g)]
    f = torch.randint(1, k, (n_frames,), generator=g) if k > 1 else torch.zeros(n_frames, dtype=torch.long)
    t = torch.randint(0, schedule.num_steps, (n_frames,), generator=g)
    n_vert = deformations.shape[2]
    noise = torch.randn(n_frames, n_vert, 3, generator=g)
    dev = device or next(model.parameters()).device
    was = model.training
    model.eval()
    ab_all = schedule.alpha_bar.to(dev, torch.float32)
    tot = 0.0
    x0err = {s: 0.0 for s in x0_steps}
    for i in range(0, n_frames, batch):
        sl = slice(i, i + batch)
        aa, ff = a[sl].to(deformations.device), f[sl].to(deformations.device)
        d0 = deformations[aa, ff].to(dev)
        sig, neu = signal[aa, ff].to(dev), neutral_n[aa].to(dev)
        x0 = norm.normalise(d0, sig)
        nz = noise[sl].to(dev)
        tt = t[sl].to(dev)
        eps = model.eps(schedule.q_sample(x0, tt, nz), tt, sig, neu, schedule=schedule)
        tot += float(F.mse_loss(eps, nz, reduction="sum"))
        for s_ in x0_steps:
            ts = torch.full_like(tt, int(s_))
            ab = ab_all[ts].view(-1, 1, 1)
            xt = ab.sqrt() * x0 + (1 - ab).sqrt() * nz
            e = model.eps(xt, ts, sig, neu, schedule=schedule)
            x0h = norm.denormalise((xt - (1 - ab).sqrt() * e) / ab.sqrt(), sig)
            x0err[s_] += float((x0h - d0).norm(dim=-1).mean(dim=-1).sum()) * 1e3
    model.train(was)
    out = {"eps_mse": tot / (n_frames * n_vert * 3)}
    out.update({f"x0_mm_t{s_}": v / n_frames for s_, v in x0err.items()})
    return out


def denoising_loss(model, schedule, norm, deformations, signal, neutral_n, anim, n_frames: int = 256,
                   seed: int = 1234, batch: int = 64, device=None) -> float:
    """Held-out eps-MSE (see :func:`heldout_metrics`)."""
    return heldout_metrics(model, schedule, norm, deformations, signal, neutral_n, anim, n_frames,
                           seed, batch, x0_steps=(), device=device)["eps_mse"]


# --------------------------------------------------------------------------------------------
# Training: setup / step / log / save (GeometryTrainer); train() runs it
# --------------------------------------------------------------------------------------------
def train(data, out_dir: str | os.PathLike, config: TrainConfig | None = None, resume: bool = False,
          callback: Callable[[dict], None] | None = None, progress: bool = True,
          export: str | os.PathLike | None = None) -> Path:
    """Train the denoiser on a PreparedDataset (or the path of one); returns the final checkpoint path.

    Writes into ``out_dir``: ``checkpoint.pt`` (every ``checkpoint_every`` steps, on Ctrl-C/SIGTERM
    and at the end; atomic), optional ``checkpoint_<step>.pt``, ``metrics.csv``
    (step, loss, lr, frames_per_s, time, heldout_loss) and ``config.json``.
    Ctrl-C / SIGTERM: the current step finishes, the checkpoint is saved, then
    :class:`TrainingInterrupted` (a KeyboardInterrupt) is raised. ``resume=True`` continues from ``out_dir/checkpoint.pt`` on the same trajectory as an
    uninterrupted run (model, EMA, optimiser, sampler and global RNG states restored; the LR is a
    function of the step). ``callback(info)`` runs on every rank after every step with
    info = {step, loss, rank, model, ema, optimizer} (tests, notebooks). ``export``: also write a
    shipped model there at the end (``checkpoint.export_model``, by rank 0; its location is
    checked before training).
    """
    cfg = config or TrainConfig()
    cfg.validate()
    out = Path(out_dir)
    if export is not None:  # before training, not after it
        from .utils import check_output_location

        check_output_location(export, "export", folder=False)
    dist_info = _init_distributed(cfg.device)
    import torch.distributed as dist

    try:
        with flush_denormals():  # subnormal weights / Adam moments are 10-100x slower on the CPU
            path = GeometryTrainer(data, out, cfg, resume=resume, progress=progress, dist_info=dist_info).run(callback)
        if export is not None and dist_info.main:
            from .checkpoint import export_model

            export_model(path, export)
        if dist_info.initialised_here and dist.is_initialized():
            dist.barrier()  # no rank tears the group down while another is still in a collective
        return path
    finally:
        if dist_info.initialised_here and dist.is_initialized():
            dist.destroy_process_group()


def optimisation_step(net: torch.nn.Module, model: torch.nn.Module, opt: torch.optim.Optimizer, ema: EMA,
                      step: int, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor, signal: torch.Tensor,
                      neutral: torch.Tensor, alpha_bar: torch.Tensor, grad_clip: float, *,
                      schedule: DiffusionSchedule, loss_weight: torch.Tensor | None = None,
                      style: torch.Tensor | None = None, style_prior: float = 0.0) -> torch.Tensor:
    """One DDPM training step: x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) noise, loss = MSE(net(x_t, t,
    signal, neutral), noise), backward, gradient clipping (``grad_clip`` > 0), optimiser step and
    EMA update of ``model`` (``net`` is ``model`` or its DDP wrapper; the prior skip, with
    ``prior_skip``, from ``schedule``). x0, noise [B,N,3] (normalised), t int64 [B], signal [B,M],
    neutral [B,N,3] (normalised), alpha_bar [T] (``schedule``'s, float32 on the device).
    ``loss_weight`` [T] (float32 on the device, ``DiffusionSchedule.loss_weights``): each frame's
    eps MSE weighted by its step's entry (v prediction, Min-SNR); None is the plain eps MSE.
    ``style`` [B, D]: each frame's learned style code (rows of ``model.style_codes``, in the graph),
    appended to its signal, with ``style_prior`` x their mean squared norm added to the loss.
    Returns the loss (a 0-d tensor). The benchmark (benchmarks/bench_train.py) times this."""
    ab = alpha_bar[t].view(-1, 1, 1)
    x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * noise
    if style is not None:
        signal = torch.cat([signal, style.to(signal.dtype)], dim=1)
    eps = model.add_prior(net(x_t, t, signal, neutral), x_t, t, schedule)
    if loss_weight is None:
        loss = F.mse_loss(eps, noise)
    else:
        loss = (loss_weight[t] * (eps - noise).square().mean(dim=(1, 2))).mean()
    if style is not None and style_prior > 0:
        loss = loss + style_prior * style.square().sum(dim=1).mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    opt.step()
    ema.update(model, step)
    return loss


def compile_wanted(mode: str) -> bool:
    """Whether a run trains through torch.compile: only when asked ("on"). "auto" stays eager
    everywhere: with the spiral convs' own backward the compiled step measured 0.59x the eager one
    on one CPU thread (it had been 1.21x before; two threads: 0.95x), and CUDA was not measured."""
    return mode == "on"


class GeometryTrainer:
    """The geometry training run, in four parts: ``__init__`` is the setup (device, data,
    normalisation, model / EMA / optimiser, resume, DDP), :meth:`step` one optimisation step,
    :meth:`log` one metrics row, :meth:`save` the checkpoint; :meth:`run` loops them under an
    :class:`~animateme.training.InterruptGuard`. ``train()`` is the public entry point."""

    def __init__(self, data, out: Path, cfg: TrainConfig, *, resume: bool = False, progress: bool = True,
                 dist_info: _Dist | None = None):
        from .utils import check_output_location, remove_stale_temps

        di = dist_info or _Dist()
        self.di = di
        self.out = out = Path(out)
        self.ckpt_path = ckpt_path = out / "checkpoint.pt"
        self.progress = progress
        device = resolve_device(cfg.device)  # before any long work: a bad --device is one line
        check_output_location(out, "--out", folder=True)
        if out.is_dir():
            remove_stale_temps(out)  # temporaries of a checkpoint write killed by SIGKILL
        data = _load_data(data)
        if device.type == "cuda" and di.world > 1:
            device = torch.device("cuda", di.local_rank)
        self.device = device
        self.threads = cfg.threads or max(1, (os.cpu_count() or 1) // max(1, di.local_world))
        torch.set_num_threads(self.threads)
        self.tuner = _ThreadTuner(self.threads) if (cfg.threads == 0 and device.type == "cpu") else None

        if cfg.batch_size % di.world:
            raise AnimateMeError(f"batch_size: expected a multiple of the world size {di.world}, "
                                 f"found {cfg.batch_size}")
        self.local_batch = cfg.batch_size // di.world
        train_idx = np.asarray(data.train_indices, dtype=np.int64)
        if len(train_idx) == 0:
            raise AnimateMeError("data: expected at least one training animation, found none")
        self.train_idx = train_idx
        self.test_idx = test_idx = np.asarray(data.test_indices, dtype=np.int64)
        if len(data.classes) != int(cfg.model.signal_dim):
            cfg = cfg.replace(model={"signal_dim": len(data.classes)})
        if cfg.model.style_dim > 0 and cfg.model.style_codes != len(train_idx):  # one code per training animation
            cfg = cfg.replace(model={"style_codes": int(len(train_idx))})
        self.cfg = cfg
        # animation -> its style code's row (-1: a test animation, which has none)
        self.style_row = torch.full((int(np.asarray(data.deformations).shape[0]),), -1, dtype=torch.long)
        self.style_row[torch.from_numpy(train_idx)] = torch.arange(len(train_idx))

        ck = None
        if resume and ckpt_path.is_file():
            ck = read_checkpoint(ckpt_path, map_location="cpu")
            if ck.get("format") != CHECKPOINT_FORMAT:
                raise AnimateMeError(f"{ckpt_path}: expected a training checkpoint to resume, found an exported model")
            th = getattr(data.template, "topology_hash", None)
            if th is not None and ck.get("template_hash") not in (None, th):
                raise AnimateMeError(f"{ckpt_path}: expected a run on a template with topology {th}, "
                                     f"found {ck.get('template_hash')}")
            _check_resume_data(ckpt_path, ck, data)
        defs_np = np.asarray(data.deformations, dtype=np.float32)
        sig_np = np.asarray(data.expression_signal(cfg.scaling), dtype=np.float32)
        if ck is not None:  # keep the run's normalisation
            norm = Normalisation.from_tensors(ck)
            if (norm.basis is not None) != bool(cfg.signal_prior):
                raise AnimateMeError(f"{ckpt_path}: expected signal_prior {norm.basis is not None} to resume "
                                     f"(the run's own), found {bool(cfg.signal_prior)}")
        else:
            norm = Normalisation.fit(defs_np, np.asarray(data.neutral), cfg.normalisation, indices=train_idx,
                                     signal=sig_np if cfg.signal_prior else None)
        self.deformations = torch.from_numpy(defs_np).to(device)
        self.signal = torch.from_numpy(sig_np).to(device)
        self.norm_dev = norm.to(device)
        self.neutral_n = self.norm_dev.normalise_neutral(
            torch.from_numpy(np.asarray(data.neutral, dtype=np.float32)).to(device))
        self.sampler = FrameSampler(train_idx, np.asarray(data.progression), cfg.frame_sampling, cfg.progression_floor)
        self.mixer = None
        if cfg.style_mix > 0:
            tpl_v = getattr(data.template, "vertices", None)
            if tpl_v is None:
                tpl_v = np.asarray(data.neutral)[train_idx].mean(0)
            self.mixer = StyleMixer(train_idx, np.asarray(data.label), np.asarray(data.progression),
                                    defs_np[:, -1], tpl_v, cfg.style_mix)
        self.train_idx_t = torch.from_numpy(train_idx)
        self.schedule = DiffusionSchedule.from_config(cfg.schedule)
        self.alpha_bar = self.schedule.alpha_bar.to(device=device, dtype=torch.float32)
        lw = self.schedule.loss_weights(cfg.model.prediction, float(cfg.min_snr))
        self.loss_weight = None if lw is None else lw.to(device=device, dtype=torch.float32)

        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed % (2 ** 32))
        random.seed(cfg.seed)
        self.model = model = build_denoiser(data.template, cfg.model, self.schedule).to(device)
        self.ema = EMA(model, cfg.ema_decay)
        self.opt = fused_adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + 7919 * di.rank + 17)
        self.step_count = 0
        self.elapsed0 = 0.0
        self.saved_step: int | None = None  # the step in ckpt_path written by / resumed from this run
        self.metrics = MetricsLog(out / "metrics.csv", METRICS_HEADER)
        if ck is not None:
            self._resume(ck)
            self.saved_step = self.step_count or None
        elif resume and di.main:
            print(f"resume: no {ckpt_path}, starting from scratch")
        self.net = self._wrap_ddp(model)
        self.compiled = None  # torch.compile(self.net) once compiling starts (see run)
        self._compile_pending = compile_wanted(cfg.compile)

        static = template_payload(data.template)
        static.update(norm.to_tensors())
        static["classes"] = json.dumps(list(data.classes))
        static["data_info"] = json.dumps({
            "num_animations": int(data.deformations.shape[0]), "num_frames": int(data.deformations.shape[1]),
            "num_vertices": int(data.deformations.shape[2]), "train_animations": int(len(train_idx)),
            "test_animations": int(len(test_idx)),
            "test_subjects": list(getattr(data, "test_subjects", []) or []),
        })
        # the training animations' signals: what `generate --progression training`, `--intensity
        # training` and `--vary` draw on (a user has no dataset at generation time)
        static.update(TrainingSignals.from_dataset(data, train_idx, cfg.scaling).to_tensors())
        self.static = static
        # the metrics window (rows average the steps since the last row)
        self._win_loss = torch.zeros((), dtype=torch.float64)
        self._win_n = 0

    # ---- setup helpers ---------------------------------------------------------------------
    def _resume(self, ck: dict) -> None:
        cfg, di = self.cfg, self.di
        old = TrainConfig.from_dict(json.loads(ck["train_config"]))  # older files: the schedule in [model]
        for name, was, now in (("model", old.model, cfg.model), ("schedule", old.schedule, cfg.schedule)):
            if was != now:
                raise AnimateMeError(f"{self.ckpt_path}: expected the same {name} config to resume, found "
                                     f"{json.dumps(was.to_dict(), sort_keys=True)}")
        try:
            self.model.load_state_dict(ck["model"])
            self.ema.load_state_dict(ck["ema"])
            self.opt.load_state_dict(ck["optimizer"])
        except (RuntimeError, KeyError, ValueError) as exc:
            raise AnimateMeError(f"{self.ckpt_path}: expected weights that fit the model built from the data's "
                                 f"template, found others ({str(exc).strip().splitlines()[0][:120]})") from None
        self.step_count = step = int(ck["step"])
        rng = ck["rng"]
        ranks = rng.get("ranks", [rng])
        if len(ranks) == di.world:
            set_rng_state(ranks[di.rank], self.gen)
        else:  # world size changed: fresh, still rank-disjoint streams
            self.gen.manual_seed(cfg.seed * 1_000_003 + 7919 * di.rank + 17 + 104_729 * step)
        if di.main:
            self.elapsed0 = self.metrics.resume(step)

    def _wrap_ddp(self, model: torch.nn.Module) -> torch.nn.Module:
        if self.di.world <= 1:
            return model
        from torch.nn.parallel import DistributedDataParallel as DDP

        import inspect
        import warnings

        # all buffers are constants (spiral indices, betas): never sync them
        kw = ({"forward_sync_buffers": False, "init_sync_buffers": False}
              if "init_sync_buffers" in inspect.signature(DDP.__init__).parameters
              else {"broadcast_buffers": False})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            dev = self.device
            return DDP(model, device_ids=[dev.index] if dev.type == "cuda" else None, **kw)

    # ---- step ------------------------------------------------------------------------------
    def draw(self) -> tuple[torch.Tensor, ...]:
        """One local batch from the run's generator: (animation [B], frame [B], t [B], noise
        [B,N,3], whose neutral [B], identity-dropout keep mask [B,1,1] or None, intensity factor
        [B] or None, style mix (:meth:`StyleMixer.draw`) or None, signal jitter factor [B] or
        None), in this order of draws (resume depends on it)."""
        b, n_vert = self.local_batch, self.deformations.shape[2]
        a, k = self.sampler.draw(b, self.gen)
        t = torch.randint(0, self.schedule.num_steps, (b,), generator=self.gen)
        noise = torch.randn(b, n_vert, 3, generator=self.gen)
        a_neu = swap_identities(a, self.train_idx_t, self.cfg.identity_swap, self.gen)
        keep = identity_keep(b, float(self.cfg.identity_dropout), self.gen)
        r = intensity_factors(b, float(self.cfg.intensity_augment), self.gen)
        mix = self.mixer.draw(a, k, self.gen) if self.mixer is not None else None
        jit = intensity_factors(b, float(self.cfg.signal_jitter), self.gen)
        return a, k, t, noise, a_neu, keep, r, mix, jit

    def _state_tensors(self):
        """The run's float state: weights, their EMA, Adam's moments."""
        yield from self.model.parameters()
        yield from self.ema.shadow
        for st in self.opt.state.values():
            yield from (v for k, v in st.items() if k != "step")

    def step(self) -> torch.Tensor:
        """One optimisation step at ``self.step_count`` (LR, batch, :func:`optimisation_step`);
        advances the step count and returns the loss (0-d, detached, on the CPU, float64)."""
        cfg, dev = self.cfg, self.device
        self.lr = lr = learning_rate(cfg, self.step_count)
        for gparam in self.opt.param_groups:
            gparam["lr"] = lr
        a, k, t, noise, a_neu, keep, r, mix, jit = self.draw()
        a_d, k_d, t_d = a.to(dev), k.to(dev), t.to(dev)
        d, sig = self.deformations[a_d, k_d], self.signal[a_d, k_d]
        if mix is not None:  # region-wise blends of two performances of the class (style_mix)
            _, pb, pj, w, ratio = (x.to(dev) for x in mix)
            d = w[..., None] * d + (1 - w[..., None]) * self.deformations[pb, pj]
            if cfg.scaling == "global":  # the blended apex's extremeness
                sig = sig * ratio[:, None]
        if r is not None:  # the deformation and its signal scaled together (intensity_augment)
            r = r.to(dev)
            d, sig = d * r.view(-1, 1, 1), sig * r.view(-1, 1)
        if jit is not None:  # the signal alone scaled (signal_jitter)
            sig = sig * jit.to(dev).view(-1, 1)
        x0 = self.norm_dev.normalise(d, sig)
        neutral = self.neutral_n[a_neu.to(dev)]
        if keep is not None:
            neutral = neutral * keep.to(dev)
        args = (self.model, self.opt, self.ema, self.step_count, x0, t_d, noise.to(dev), sig,
                neutral, self.alpha_bar, cfg.grad_clip)
        kw = {"schedule": self.schedule, "loss_weight": self.loss_weight}
        if self.model.style_codes is not None:
            kw.update(style=self.model.style_codes[self.style_row[a].to(dev)], style_prior=float(cfg.style_prior))
        if self.compiled is not None:
            try:
                loss = optimisation_step(self.compiled, *args, **kw)
            except Exception as exc:  # noqa: BLE001 - any compiler failure: train eagerly instead
                # it fails in the forward or backward pass, before the optimiser step; the eager
                # step below starts by zeroing the gradients, so it is the same step
                self.compiled = None
                if self.di.main:
                    msg = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
                    print(f"warning: torch.compile failed ({msg}); training without it (--compile off "
                          "skips the attempt)", flush=True)
                loss = optimisation_step(self.net, *args, **kw)
        else:
            loss = optimisation_step(self.net, *args, **kw)
        self.step_count += 1
        if self.step_count % SUBNORMAL_SWEEP_EVERY == 0:
            zero_subnormals_(self._state_tensors())
        lval = loss.detach().double().cpu()
        self._win_loss += lval
        self._win_n += 1
        return lval

    def start_compile(self) -> None:
        """Train through ``torch.compile(self.net)`` from the next step on (compiled lazily there)."""
        self._compile_pending = False
        self.compiled = torch.compile(self.net)
        if self.di.main:
            print(f"compiling the training step with torch.compile ({torch.get_num_threads()} threads; "
                  "a one-off 1-3 minutes; --compile off skips it)", flush=True)

    # ---- log -------------------------------------------------------------------------------
    def start_log(self) -> None:
        """config.json, the metrics header (a fresh run) and the start line (rank 0)."""
        if not self.di.main:
            return
        cfg, out = self.cfg, self.out
        out.mkdir(parents=True, exist_ok=True)
        from .utils import write_json_atomic

        write_json_atomic(out / "config.json", cfg.to_dict())
        if not self.metrics.path.is_file() or self.step_count == 0:
            self.metrics.start()
            self.elapsed0 = 0.0 if self.step_count == 0 else self.elapsed0
        print(f"animateme train: {count_parameters(self.model):,} parameters, {len(self.train_idx)} train / "
              f"{len(self.test_idx)} test animations, device {self.device}, world {self.di.world}, "
              f"threads {self.threads}{' (auto)' if self.tuner else ''}, steps {self.step_count}->{cfg.steps}",
              flush=True)

    def heldout_loss(self) -> float:
        """Held-out denoising loss of the EMA weights on ``eval_frames`` fixed test frames."""
        return eval_ema(self.model, self.ema, self.schedule, self.norm_dev, self.deformations, self.signal,
                        self.neutral_n, self.test_idx, self.cfg.eval_frames)

    def log(self, heldout: float | None, bar: "_Progress") -> None:
        """One metrics row (mean loss since the last row, LR, frames/s, elapsed time, held-out
        loss) on rank 0, and the progress bar; resets the window."""
        cfg, di, step = self.cfg, self.di, self.step_count
        wl = self._win_loss.clone()
        if di.world > 1:
            import torch.distributed as dist

            dist.all_reduce(wl)
            wl /= di.world
        now = time.perf_counter()
        fps = self._win_n * cfg.batch_size / max(now - self._t_win, 1e-9)
        mean_loss = float(wl) / max(self._win_n, 1)
        el = self.elapsed0 + (now - self._t_start)
        rate = (step - self._step0) / max(now - self._t_start, 1e-9)
        if di.main:
            self.metrics.append([step, f"{mean_loss:.6g}", f"{self.lr:.6g}", f"{fps:.2f}", f"{el:.2f}",
                                 "" if heldout is None else f"{heldout:.6g}"])
            bar.update(step, mean_loss, fps, self.lr, (cfg.steps - step) / max(rate, 1e-9), heldout,
                       torch.get_num_threads())
        self._t_win = now
        self._win_loss.zero_()
        self._win_n = 0

    # ---- save ------------------------------------------------------------------------------
    def payload(self) -> dict:
        """The checkpoint's entries (every rank takes part: all_gather of the RNG states)."""
        di, cfg, model = self.di, self.cfg, self.model
        rng = rng_state(self.gen)
        if di.world > 1:
            import torch.distributed as dist

            gathered = [None] * di.world
            dist.all_gather_object(gathered, rng)
            rng_all = {"ranks": gathered}
        else:
            rng_all = {"ranks": [rng]}
        return {"format": CHECKPOINT_FORMAT, "version": FORMAT_VERSION, "step": self.step_count,
                "train_config": cfg.to_json(), "model_config": cfg.model.to_json(),
                "schedule_config": schedule_config_json(cfg.schedule),
                "world_size": di.world, "model": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
                "ema": {k: v.cpu() for k, v in self.ema.state_dict(model).items()},
                "optimizer": _to_cpu(self.opt.state_dict()), "rng": rng_all, **self.static}

    def save(self) -> None:
        """``checkpoint.pt`` (and ``checkpoint_<step>.pt`` with keep_checkpoints), atomically, by rank 0."""
        p = self.payload()
        if self.di.main:
            save_checkpoint(self.ckpt_path, p)
            self.saved_step = self.step_count
            if self.cfg.keep_checkpoints:
                save_checkpoint(self.out / f"checkpoint_{self.step_count}.pt", p)

    # ---- the loop --------------------------------------------------------------------------
    def _second_interrupt_message(self) -> str:
        last = self.saved_step
        return (f"second Ctrl-C: stopping at once without saving; {self.ckpt_path} "
                + (f"holds step {last}" if last is not None else "was not written by this run")
                + " (continue with --resume)")

    def run(self, callback: Callable[[dict], None] | None = None) -> Path:
        """Steps until ``cfg.steps`` (logging, held-out loss, periodic checkpoints), then the final
        checkpoint; after Ctrl-C / SIGTERM the checkpoint is saved and TrainingInterrupted raised."""
        cfg, di, model, tuner = self.cfg, self.di, self.model, self.tuner
        guard = InterruptGuard(verbose=di.main, second_message=self._second_interrupt_message)
        interrupted = False
        with guard:
            self.start_log()
            bar = _Progress(self.progress and di.main, cfg.steps, self.step_count)
            self._t_start = self._t_win = time.perf_counter()
            self._step0 = self.step_count
            model.train()
            try:
                i_local = 0
                while self.step_count < cfg.steps:
                    if self._compile_pending and (tuner is None or i_local > len(tuner.cands)):
                        # compiled kernels keep the thread count they were built with: measure it first
                        if tuner is not None:
                            torch.set_num_threads(tuner.best)
                            self.threads, tuner = tuner.best, None
                            self.tuner = None
                        self.start_compile()
                    t_step = time.perf_counter()
                    if tuner is not None:
                        nt = tuner.threads_for(i_local)
                        if nt != torch.get_num_threads():
                            torch.set_num_threads(nt)
                    lval = self.step()
                    step = self.step_count
                    if tuner is not None:
                        tuner.record(i_local, time.perf_counter() - t_step)
                    i_local += 1
                    if callback is not None:
                        callback({"step": step, "loss": float(lval), "rank": di.rank, "model": model,
                                  "ema": self.ema, "optimizer": self.opt})
                    if di.world > 1:
                        import torch.distributed as dist

                        flag = torch.tensor([1.0 if guard.stop else 0.0])
                        dist.all_reduce(flag)
                        guard.stop = bool(flag.item() > 0)
                    do_log = step % cfg.log_every == 0 or step == cfg.steps or guard.stop
                    heldout = None
                    if (cfg.eval_every and (step % cfg.eval_every == 0 or step == cfg.steps) and len(self.test_idx)
                            and di.main):
                        heldout = self.heldout_loss()
                        do_log = True
                    if do_log:
                        self.log(heldout, bar)
                    if cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and step < cfg.steps:
                        self.save()
                    if guard.stop:
                        interrupted = True
                        break
                self.save()
            finally:
                bar.close()
        if interrupted:
            if di.main:
                print(f"interrupted: saved {self.ckpt_path} at step {self.step_count}; continue with --resume",
                      flush=True)
            raise TrainingInterrupted(self.ckpt_path, self.step_count)
        return self.ckpt_path


def _check_resume_data(ckpt_path: Path, ck: dict, data) -> None:
    """``train --resume`` continues only on the dataset the run was trained on (same classes, frame
    count and network hierarchy): one line naming the first difference."""
    old = json.loads(ck.get("classes", "[]"))
    new = list(data.classes)
    if old != new:
        if sorted(old) == sorted(new):
            diff = "the same names in another order"
        else:
            diff = ", ".join(x for x in (
                f"missing {', '.join(c for c in old if c not in new)}" if any(c not in new for c in old) else "",
                f"new {', '.join(c for c in new if c not in old)}" if any(c not in old for c in new) else "") if x)
        raise AnimateMeError(f"{ckpt_path}: expected the run's expression classes ({', '.join(old)}) in --data, "
                             f"found {diff}; resume only on the dataset the run was trained on, or train into a new --out")
    info = json.loads(ck.get("data_info", "{}") or "{}")
    nv = int(data.deformations.shape[2])
    if info.get("num_vertices") not in (None, nv):
        raise AnimateMeError(f"{ckpt_path}: expected data with {info['num_vertices']} vertices (the run's), found {nv}")
    hier = Hierarchy.from_template(data.template).to_arrays(prefix="graph/")
    try:
        run = checkpoint_hierarchy(ck).to_arrays(prefix="graph/")
    except (KeyError, ValueError):
        run = {}
    for k, v in hier.items():
        if k in run and tuple(np.asarray(v).shape) != tuple(run[k].shape):
            raise AnimateMeError(f"{ckpt_path}: expected data prepared like the run's (network hierarchy {k} of "
                                 f"shape {tuple(run[k].shape)}), found shape {tuple(np.asarray(v).shape)}; "
                                 "resume only on the dataset the run was trained on")


def eval_ema(model, ema: EMA, schedule, norm, deformations, signal, neutral_n, anim, n_frames) -> float:
    """Held-out denoising loss of the EMA weights (the live weights are restored afterwards)."""
    live = [p.detach().clone() for p in model.parameters()]
    with torch.no_grad():
        for p, s in zip(model.parameters(), ema.shadow):
            p.copy_(s)
    try:
        return denoising_loss(model, schedule, norm, deformations, signal, neutral_n, anim, n_frames)
    finally:
        with torch.no_grad():
            for p, s in zip(model.parameters(), live):
                p.copy_(s)


def _to_cpu(obj):
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().clone()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_cpu(v) for v in obj]
    return obj


__all__ = ["TrainConfig", "TrainingInterrupted", "train", "learning_rate", "EMA", "FrameSampler", "denoising_loss", "heldout_metrics",
           "METRICS_HEADER", "GeometryTrainer", "optimisation_step"]
