"""Training of the textured extension (paper §4.2): the autoencoder on all textures, then the
latent diffusion model one frame at a time.

Data: a CoMA-layout dataset whose frames have textures (``<expr>.<frame>.png`` beside each PLY,
or a parallel texture root). The sequences go through the geometry preparation itself
(:func:`animateme.data.prepare.prepare_dataset`: rigid alignment, neutral -> apex selection,
resampling to K frames, progression, the per-class extremeness over the training animations, the
subject-wise split) and each animation's textures are sampled at the source times of its K
frames, so the condition of a texture frame is exactly the geometry model's expression signal
(one-hot x progression x extremeness) and the held-out subjects are the same.

Outputs in ``out_dir``: ``autoencoder.pt`` (stage 1), ``texture.pt`` (the full model: the
EMA denoiser + autoencoder + layout, no optimizer state), ``train_log.json`` (config, data summary,
loss curves, timings), ``metrics.csv`` (one row per log row of both stages). The loops run on the
training toolkit (:mod:`animateme.training`): with ``checkpoint_every`` N > 0, and on Ctrl-C /
SIGTERM (then ``TrainingInterrupted``), each stage writes its training state (``ae_state.pt``;
``ldm_state.pt`` and ``texture.pt``, the EMA so far: weights, EMA, optimizer and RNG states, log
rows); ``train_texture(..., resume=True)`` continues from it bit for bit (and skips an
autoencoder already trained in ``out_dir``).
"""
from __future__ import annotations

import contextlib
import copy
import json
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..errors import AnimateMeError
from ..optim import ema_decay, ema_update_, warmup_lr
from ..utils import dumps_json, from_known_fields, renamed

__all__ = ["TextureTrainConfig", "TextureData", "load_texture_data", "train_texture", "train_denoiser"]

STAGES = ("all", "ae", "ldm")


@dataclass
class TextureTrainConfig:
    """Settings of :func:`train_texture` (saved into the checkpoint and the log)."""

    size: int = 128
    frames: int = 40
    # autoencoder
    ae_steps: int = 4000
    ae_batch: int = 8
    ae_lr: float = 1e-3
    ae_channels: tuple = (32, 64, 64)
    latent_channels: int = 4
    kl_weight: float = 1e-6
    # latent diffusion
    ldm_steps: int = 20000
    ldm_batch: int = 32
    ldm_lr: float = 2e-4
    ldm_warmup: int = 200
    ema: float = 0.999
    unet_channels: tuple = (64, 128, 128)
    attention: tuple = (False, True, True)
    n_tokens: int = 4
    cross_attention_dim: int = 64
    attention_head_dim: int = 8
    residual: bool = True
    prior_skip: bool = True
    scaling: str = "global"
    # data / split (as the geometry preparation)
    test_subjects: list | None = None
    test_fraction: float = 0.25
    align: bool = True
    seed: int = 0
    device: str | None = None
    log_every: int = 50
    checkpoint_every: int = 0

    def __post_init__(self):
        self.ae_channels = tuple(int(c) for c in self.ae_channels)
        self.unet_channels = tuple(int(c) for c in self.unet_channels)
        self.attention = tuple(bool(a) for a in self.attention)
        if isinstance(self.test_subjects, str):
            self.test_subjects = [s.strip() for s in self.test_subjects.split(",") if s.strip()]
        self.validate()

    def validate(self):
        def bad(name, expected):
            raise AnimateMeError(f"TextureTrainConfig.{name}: expected {expected}, found {getattr(self, name)!r}")

        from ..utils import check_field_types

        check_field_types(self, "TextureTrainConfig")
        s = int(self.size)
        if s < 8 or s & (s - 1):
            bad("size", "a power of two >= 8 (128 default, 256 an option)")
        if int(self.frames) < 2:
            bad("frames", "an integer >= 2")
        for name in ("ae_steps", "ldm_steps"):
            if int(getattr(self, name)) < 0:
                bad(name, "an integer >= 0")
        if int(self.checkpoint_every) < 0:
            bad("checkpoint_every", "an integer >= 0 (0 = only at the end)")
        for name in ("ae_batch", "ldm_batch"):
            if int(getattr(self, name)) < 1:
                bad(name, "an integer >= 1")
        if self.scaling not in ("global", "local"):
            bad("scaling", "'global' or 'local'")
        if len(self.attention) != len(self.unet_channels):
            bad("attention", f"{len(self.unet_channels)} flags (one per UNet block)")
        if not 0.0 <= float(self.ema) < 1.0:
            bad("ema", "a decay in [0, 1)")

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("ae_channels", "unet_channels", "attention"):
            d[k] = list(d[k])
        return d

    # names of configs saved before one name per quantity (#14): read (also from TOML), never written
    OLD_NAMES = {"eps_skip": "prior_skip"}

    @classmethod
    def from_dict(cls, d: dict) -> "TextureTrainConfig":
        return from_known_fields(cls, renamed(d, cls.OLD_NAMES))

    @classmethod
    def from_toml(cls, path, overrides: dict | None = None) -> "TextureTrainConfig":
        """Read a TOML file of TextureTrainConfig keys (top level or a ``[texture]`` table);
        ``overrides`` (non-None values) win. Unknown keys are errors."""
        from ..utils import read_toml

        p = Path(path)
        d = renamed(read_toml(p, table="texture"), cls.OLD_NAMES)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise AnimateMeError(f"{p}: unknown key(s) {unknown}; expected some of {sorted(known)}")
        d.update({k: v for k, v in (overrides or {}).items() if v is not None})
        try:
            return cls(**d)
        except AnimateMeError as exc:
            raise AnimateMeError(f"{p}: {exc}") from exc
        except (TypeError, ValueError) as exc:
            raise AnimateMeError(f"{p}: expected TextureTrainConfig values, found {exc}") from exc

    def ae_config(self):
        from .autoencoder import AEConfig

        return AEConfig(size=int(self.size), block_out_channels=self.ae_channels,
                        latent_channels=int(self.latent_channels), kl_weight=float(self.kl_weight),
                        lr=float(self.ae_lr), batch_size=int(self.ae_batch), steps=int(self.ae_steps),
                        norm_num_groups=min(16, min(self.ae_channels)))

    def ldm_config(self, num_classes: int, latent_size: int):
        from .ldm import LDMConfig

        return LDMConfig(latent_channels=int(self.latent_channels), latent_size=int(latent_size),
                         num_classes=int(num_classes), block_out_channels=self.unet_channels,
                         attention=self.attention, cross_attention_dim=int(self.cross_attention_dim),
                         n_tokens=int(self.n_tokens), attention_head_dim=int(self.attention_head_dim),
                         norm_num_groups=min(16, min(self.unet_channels)), residual=bool(self.residual),
                         prior_skip=bool(self.prior_skip))


@dataclass
class TextureData:
    """A textured dataset: the geometry preparation of its sequences plus their textures.

    dataset: the :class:`~animateme.data.prepare.PreparedDataset` of the same sequences
    (``prepare_dataset`` without the mesh hierarchy: split, progression, extremeness, aligned
    neutral meshes, faces); textures uint8 [A,K,H,W,3] at the geometry's K frames (frame 0 = the
    neutral texture); layout (UVLayout); scaling ("global" | "local", the signal's); stats.
    The rest are the dataset's: signal float32 [A,K,M] (``dataset.expression_signal(scaling)``),
    label float32 [A,M] (one-hot), progression, extremeness, is_test, names, classes, subjects,
    neutral, faces, train / test indices.
    """

    dataset: object
    textures: np.ndarray
    layout: object
    scaling: str = "global"
    stats: dict = field(default_factory=dict)

    def __post_init__(self):
        self.signal = self.dataset.expression_signal(self.scaling)

    @property
    def label(self) -> np.ndarray:
        return np.eye(self.dataset.num_classes, dtype=np.float32)[self.dataset.label]

    progression = property(lambda self: self.dataset.progression)
    extremeness = property(lambda self: self.dataset.extremeness)
    is_test = property(lambda self: self.dataset.is_test)
    names = property(lambda self: self.dataset.names)
    classes = property(lambda self: self.dataset.classes)
    subjects = property(lambda self: self.dataset.subjects)
    neutral = property(lambda self: self.dataset.neutral)
    faces = property(lambda self: self.dataset.faces)
    train_indices = property(lambda self: self.dataset.train_indices)
    test_indices = property(lambda self: self.dataset.test_indices)


def _sequence_textures(seq, root: Path, texture_root, size: int, apex: int) -> np.ndarray:
    """uint8 [apex+1,H,W,3]: the textures of source frames 0..apex of ``seq`` (on the geometry's
    frame grid: across a gap in the frame numbers, interpolated as the geometry is)."""
    from ..data.prepare import fill_frame_gaps, frame_gaps
    from .synth import _frame_number, read_texture_image, read_texture_sequence, texture_path_for

    name = f"{seq.subject}/{seq.expression}"
    nums = getattr(seq, "frame_numbers", None)
    gap = nums is not None and len(nums) == len(seq.frames) and frame_gaps(nums) is not None
    last = len(seq.frames) if gap else apex + 1       # a gap: every frame, filled like the geometry's
    if texture_root is not None:
        numbers = [_frame_number(Path(p).name) for p in (seq.frame_paths or [])][:last]
        t = read_texture_sequence(Path(texture_root) / seq.subject / seq.expression, size, frame_numbers=numbers)
    else:
        if not seq.frame_paths:
            raise AnimateMeError(f"{name}: expected frame files to find the textures beside, found none")
        files = []
        for p in seq.frame_paths[:last]:
            f = texture_path_for(root / p)
            if not f.exists() and texture_path_for(root / p, ".jpg").exists():
                f = texture_path_for(root / p, ".jpg")
            files.append(f)
        missing = [f for f in files if not f.exists()]
        if missing:
            raise AnimateMeError(f"{missing[0]}: expected a texture beside the frame's mesh, found none "
                                 "(`animateme synth-texture DATA` adds procedural ones to synthetic data)")
        t = np.stack([read_texture_image(f, size) for f in files])
    if gap:
        t = np.clip(np.rint(fill_frame_gaps(t, nums)), 0, 255).astype(np.uint8)[: apex + 1]
    return t


def load_texture_data(data_root, config: TextureTrainConfig | None = None, texture_root=None, raw=None,
                      progress: Callable[[int, int, str], None] | None = None) -> TextureData:
    """Read a textured CoMA-layout dataset and prepare it with the geometry's
    :func:`~animateme.data.prepare.prepare_dataset` (see the module doc); each animation's
    textures are sampled at the source times of its K geometry frames."""
    from ..data.prepare import PrepareConfig, prepare_dataset, resample_at
    from .uv import layout_for_mesh

    config = config or TextureTrainConfig()
    if raw is None:
        from ..data.coma import read_dataset

        raw = read_dataset(data_root)
    root = Path(data_root) if data_root is not None else Path(raw.root or ".")
    if not raw.sequences:
        raise AnimateMeError(f"{root}: expected sequences, found none")
    pcfg = PrepareConfig(frames=int(config.frames), align=bool(config.align),
                         test_subjects=config.test_subjects, test_fraction=float(config.test_fraction),
                         seed=int(config.seed))
    kept = []
    try:
        ds = prepare_dataset(raw, pcfg, progress=progress, template=False,
                             on_sequence=lambda seq, ps: kept.append((seq, int(ps.apex_frame), ps.times)))
    except AnimateMeError as exc:
        if "usable neutral->apex" in str(exc):
            raise AnimateMeError(f"{root}: expected usable neutral->apex sequences, found none") from None
        raise
    size = int(config.size)
    textures = np.empty((len(kept), int(config.frames), size, size, 3), np.uint8)
    for a, (seq, apex, times) in enumerate(kept):
        t = _sequence_textures(seq, root, texture_root, size, apex)
        textures[a] = np.clip(np.rint(resample_at(t.astype(np.float32), times)), 0, 255).astype(np.uint8)
    layout = layout_for_mesh(np.asarray(raw.sequences[0].frames[0]), np.asarray(raw.faces))
    st = ds.stats
    stats = {"animations": ds.num_animations, "train": int(ds.train_indices.size), "test": int(ds.test_indices.size),
             "skipped": [d["sequence"] for d in st["skipped"]], "test_subjects": sorted(st["test_subjects"]),
             "classes": ds.classes, "frames": int(config.frames), "size": size, "uv_method": layout.method}
    return TextureData(ds, textures, layout, config.scaling, stats)


LDM_STATE_FORMAT = "animateme.texture_ldm_state"


def _save_ldm_state(path, step, den, ema, opt, rng, log, cfg, window=(0.0, 0), elapsed=0.0) -> None:
    from ..training import rng_state
    from ..utils import save_torch_atomic

    save_torch_atomic(path, {
        "format": LDM_STATE_FORMAT, "version": 2, "step": int(step), "ldm_config": json.dumps(cfg.to_dict()),
        "model": {k: v.detach().cpu().clone() for k, v in den.state_dict().items()},
        "ema": {k: v.detach().cpu().clone() for k, v in ema.state_dict().items()},
        "optimizer": opt.state_dict(), "rng": rng_state(rng), "log": dumps_json(log),
        "window": json.dumps([float(window[0]), int(window[1])]), "elapsed": float(elapsed)})


def _load_ldm_state(path, cfg) -> dict:
    from ..utils import load_torch_safe

    d = load_torch_safe(path, "a texture LDM training state", (LDM_STATE_FORMAT,))
    from .ldm import LDMConfig

    saved = json.loads(json.dumps(LDMConfig.from_dict(json.loads(d["ldm_config"])).to_dict()))  # old names read
    if saved != json.loads(json.dumps(cfg.to_dict())):
        raise AnimateMeError(f"{path}: expected a training state of this LDM config, found another one "
                             "(train into a fresh --out, or drop --resume)")
    return d


def train_denoiser(latents: torch.Tensor, signal: np.ndarray, label: np.ndarray, train_idx: np.ndarray,
                   config: TextureTrainConfig, num_classes: int, *, device=None, schedule=None,
                   progress: Callable[[int, int, dict], None] | None = None, state_path=None,
                   resume: bool = False, on_checkpoint: Callable[[object, int], None] | None = None,
                   metrics=None):
    """Train the texture denoiser on latents [A,K,C,h,w] (scaled; frame 0 the neutral) of the
    animations ``train_idx``, one frame at a time (epsilon-prediction, DDPM schedule).

    On the training toolkit (:mod:`animateme.training`): with ``state_path`` the loop runs under
    an ``InterruptGuard``; Ctrl-C / SIGTERM, and every ``config.checkpoint_every`` steps, save the
    training state there atomically (weights, EMA, optimizer, the RNG states, the log and its
    running window) and call ``on_checkpoint(ema, step)``; after Ctrl-C / SIGTERM
    :class:`~animateme.training.TrainingInterrupted` is raised. ``resume`` continues from that
    state, when it exists, bit for bit. ``metrics``: a :class:`~animateme.training.MetricsLog` of
    ``autoencoder.METRICS_HEADER`` the log rows are appended to (its "ldm" rows after the resumed
    step dropped). Returns (EMA denoiser in eval mode, log rows)."""
    from ..diffusion.schedule import DiffusionSchedule
    from ..training import TrainingInterrupted, set_rng_state
    from .autoencoder import interrupt_guard, metrics_row
    from .ldm import TextureDenoiser

    device = torch.device(device) if device is not None else torch.device("cpu")
    sched = schedule or DiffusionSchedule()
    A, K, C, h, w = latents.shape
    cfg = config.ldm_config(num_classes, h)
    torch.manual_seed(int(config.seed) + 1)
    rng = np.random.default_rng(int(config.seed) + 1)
    den = TextureDenoiser(cfg).to(device)
    z = latents.to(device)
    z0 = z[:, 0]
    tr = np.asarray(train_idx, np.int64)
    if cfg.residual:
        r = (z[tr, 1:] - z0[tr, None]) if K > 1 else torch.zeros(1)
        std = float(r.std()) if r.numel() > 1 else 1.0
        den.target_scale.fill_(1.0 / max(std, 1e-4))
    sig = torch.as_tensor(signal, device=device)
    lab = torch.as_tensor(label, device=device)
    ema = copy.deepcopy(den).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    opt = torch.optim.AdamW(den.parameters(), lr=float(config.ldm_lr), weight_decay=0.0)
    ab = sched.alpha_bar.to(device=device, dtype=torch.float32)
    T = sched.num_steps
    log, run = [], [0.0, 0]
    steps = int(config.ldm_steps)
    start, t_prev = 0, 0.0
    resumed = resume and state_path is not None and Path(state_path).is_file()
    if resumed:
        st = _load_ldm_state(state_path, cfg)
        den.load_state_dict(st["model"])
        ema.load_state_dict(st["ema"])
        opt.load_state_dict(st["optimizer"])
        if "rng" in st:
            set_rng_state(st["rng"], rng)
        else:                                  # version 1 (before the toolkit): torch's and the numpy generator's
            torch.set_rng_state(st["torch_rng"])
            rng.bit_generator.state = json.loads(st["numpy_rng"])
        log = json.loads(st["log"])
        run = json.loads(st["window"]) if "window" in st else [0.0, 0]
        start = min(int(st["step"]), steps)
        t_prev = float(st["elapsed"]) if "elapsed" in st else (float(log[-1]["time_s"]) if log else 0.0)
    if metrics is not None:
        metrics.resume(start, stage="ldm")
    every = int(getattr(config, "checkpoint_every", 0) or 0)
    saved = [start if resumed else None]
    guard = interrupt_guard(state_path, saved)
    t0 = time.perf_counter()
    den.train()
    with (guard if state_path is not None else contextlib.nullcontext()):
        for step in range(start, steps):
            for g in opt.param_groups:
                g["lr"] = warmup_lr(step, steps, int(config.ldm_warmup), float(config.ldm_lr),
                                    0.1 * float(config.ldm_lr))
            ai = torch.as_tensor(rng.choice(tr, int(config.ldm_batch)), device=device)
            ki = torch.as_tensor(rng.integers(0, K, int(config.ldm_batch)), device=device)
            y0 = den.to_target(z[ai, ki], z0[ai])
            t = torch.randint(0, T, (len(ai),), device=device)
            noise = torch.randn_like(y0)
            a = ab[t].view(-1, 1, 1, 1)
            xt = a.sqrt() * y0 + (1 - a).sqrt() * noise
            eps = den.eps(xt, t, sig[ai, ki], lab[ai], z0[ai], schedule=sched)
            loss = torch.nn.functional.mse_loss(eps, noise)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(den.parameters(), 1.0)
            opt.step()
            ema_update_(list(ema.parameters()), list(den.parameters()), ema_decay(step, config.ema))
            with torch.no_grad():
                for be, bm in zip(ema.buffers(), den.buffers()):
                    be.copy_(bm)
            run[0] += float(loss.detach())
            run[1] += 1
            if (step + 1) % int(config.log_every) == 0 or step + 1 == steps:
                row = {"stage": "ldm", "step": step + 1, "loss": run[0] / run[1], "lr": opt.param_groups[0]["lr"],
                       "time_s": round(t_prev + time.perf_counter() - t0, 2)}
                log.append(row)
                run = [0.0, 0]
                if metrics is not None:
                    metrics.append(metrics_row(row))
                if progress:
                    progress(step + 1, steps, row)
            if state_path is not None and (guard.stop or (every > 0 and (step + 1) % every == 0 and step + 1 < steps)):
                _save_ldm_state(state_path, step + 1, den, ema, opt, rng, log, cfg, run,
                                t_prev + time.perf_counter() - t0)
                saved[0] = step + 1
                if on_checkpoint:
                    on_checkpoint(ema, step + 1)
                if guard.stop:
                    raise TrainingInterrupted(Path(state_path), step + 1)
    if steps == 0:
        ema.load_state_dict(den.state_dict())
    ema.eval()
    return ema, log


def train_texture(data, out_dir, config: TextureTrainConfig | None = None, *, stage: str = "all",
                  texture_root=None, progress: Callable[[str, int, int, dict], None] | None = None,
                  texture_data: TextureData | None = None, resume: bool = False) -> dict:
    """Train the texture model on a textured dataset ``data`` (CoMA layout root).

    stage "ae": the autoencoder only (-> ``autoencoder.pt``); "ldm": the LDM with the existing
    ``autoencoder.pt`` (-> ``texture.pt``); "all": both. ``resume``: reuse ``out_dir``'s
    ``autoencoder.pt`` (stage "all") and continue the LDM from ``ldm_state.pt`` (written every
    ``config.checkpoint_every`` steps). Returns the summary written to ``train_log.json``.

    Both loops run on the training toolkit: Ctrl-C / SIGTERM saves the stage's training state
    (``ae_state.pt`` or ``ldm_state.pt``, atomically; the LDM's also ``texture.pt``) and raises
    :class:`~animateme.training.TrainingInterrupted` naming it; ``resume=True`` continues from
    it bit for bit (an interrupted autoencoder first); each state is removed once its stage's
    output is written. ``metrics.csv`` (``autoencoder.METRICS_HEADER``: step, stage, loss, lr,
    time, kl; each stage counting its own steps) gets every log row.
    """
    from ..diffusion.schedule import DiffusionSchedule
    from ..training import MetricsLog
    from ..utils import resolve_device, write_json_atomic
    from .autoencoder import METRICS_HEADER, require_diffusers, train_autoencoder
    from .ldm import load_autoencoder, save_autoencoder, save_texture_checkpoint

    require_diffusers()
    config = config or TextureTrainConfig()
    config.validate()
    if stage not in STAGES:
        raise AnimateMeError(f"stage: expected one of {', '.join(STAGES)}, found {stage!r}")
    from ..utils import check_output_location

    out = Path(out_dir)
    device = resolve_device(config.device)
    check_output_location(out, "--out", folder=True)
    ae_path = out / "autoencoder.pt"
    pre_ae = None
    if stage == "ldm" or (stage == "all" and resume and ae_path.is_file()):
        if not ae_path.is_file():
            raise AnimateMeError(f"{ae_path}: expected the autoencoder of `--stage ae` (or --stage all), found no such file")
        pre_ae, _ = load_autoencoder(ae_path, device=device)  # a broken file fails before the data is read
        if pre_ae.config.size != config.size:
            raise AnimateMeError(f"{ae_path}: expected an autoencoder for {config.size}px textures, found "
                                 f"{pre_ae.config.size}px")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    td = texture_data or load_texture_data(data, config, texture_root=texture_root)
    t_data = time.perf_counter() - t0
    tr = td.train_indices
    summary = {"format": "animateme.texture_train", "config": config.to_dict(), "data": td.stats,
               "device": str(device), "data_s": round(t_data, 2), "log": []}
    logp = out / "train_log.json"
    reuse_ae = stage == "ldm" or (stage == "all" and resume and ae_path.is_file())
    if logp.exists() and reuse_ae:
        try:
            prev = json.loads(logp.read_text())
            summary["log"] = [r for r in prev.get("log", []) if r.get("stage") == "ae"]
            summary["ae_s"] = prev.get("ae_s")
        except (OSError, ValueError):
            pass

    def cb(name):
        return (lambda i, n, row: progress(name, i, n, row)) if progress else None

    metrics = MetricsLog(out / "metrics.csv", METRICS_HEADER, time_column=4, stage_column=1)
    ae_state = out / "ae_state.pt"
    resume_ae = not reuse_ae and resume and ae_state.is_file()
    if (not reuse_ae and not resume_ae) or not metrics.path.is_file():
        metrics.start()
    if not reuse_ae:
        t1 = time.perf_counter()
        imgs = td.textures[tr].reshape(-1, config.size, config.size, 3)
        ae, log = train_autoencoder(imgs, config.ae_config(), device=device, seed=config.seed,
                                    progress=cb("ae"), log_every=config.log_every, state_path=ae_state,
                                    resume=resume_ae, checkpoint_every=config.checkpoint_every, metrics=metrics)
        save_autoencoder(ae_path, ae, td.layout, {"train": td.stats})
        ae_state.unlink(missing_ok=True)
        summary["log"] += log
        summary["ae_s"] = round(time.perf_counter() - t1, 2)
        summary["autoencoder"] = str(ae_path)
        write_json_atomic(logp, summary)          # the autoencoder's log survives an interrupted LDM
    else:
        ae = pre_ae
        ae_state.unlink(missing_ok=True)          # a state left behind after autoencoder.pt was written
    if stage in ("all", "ldm"):
        t2 = time.perf_counter()
        A, K = td.textures.shape[:2]
        lat = ae.encode_images(td.textures.reshape(A * K, config.size, config.size, 3), device=device)
        lat = lat.reshape(A, K, *lat.shape[1:])
        sched = DiffusionSchedule()

        def save(den_, step):
            return save_texture_checkpoint(out / "texture.pt", ae, den_, td.layout, td.classes, sched,
                                           config.to_dict(), {"data": td.stats, "ldm_step": int(step)})

        den, log = train_denoiser(lat, td.signal, td.label, tr, config, len(td.classes), device=device,
                                  schedule=sched, progress=cb("ldm"), state_path=out / "ldm_state.pt",
                                  resume=resume, on_checkpoint=save, metrics=metrics)
        ck = save(den, config.ldm_steps)
        (out / "ldm_state.pt").unlink(missing_ok=True)
        summary["log"] += log
        summary["ldm_s"] = round(time.perf_counter() - t2, 2)
        summary["checkpoint"] = str(ck)
    summary["total_s"] = round(time.perf_counter() - t0, 2)
    write_json_atomic(logp, summary)
    return summary
