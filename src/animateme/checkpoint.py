"""Checkpoints and shipped models: save, load, normalisation, and the sampler-facing eps_fn.

A checkpoint is ``torch.save`` of a flat-ish dict of tensors, ints and JSON strings, loadable with
``torch.load(path, weights_only=True)``:

    format            "animateme-checkpoint" (training state) or "animateme-model" (export)
    version           1
    step              int, optimisation steps done
    train_config      JSON string (TrainConfig, includes the model config)
    model_config      JSON string (DenoiserConfig: the network alone)
    schedule_config   JSON string (diffusion.schedule.ScheduleConfig: num_steps, beta_start, beta_end,
                      kind), the one copy of the schedule, beside the model's config (files written
                      before it, such as the shipped model, carry it in model_config as
                      diffusion_steps / beta_start / beta_end: read from there, see checkpoint_schedule)
    classes           JSON string (list of expression names, the signal's M entries in order)
    norm/<name>       tensors, see :class:`Normalisation`
    template/...      Template.to_arrays() as tensors (vertices, faces, levels, spirals, D/U, hash,
                      ...): the one copy of the mesh hierarchy; the network is rebuilt from it
    graph/...         the network's hierarchy (spirals, D/U as CSR arrays): written only where the
                      training data's template is a bare nn.Hierarchy (no template/), and by versions
                      before the template was stored once (both are read: graph/ first)
    model / ema       state dicts (ema = exponential moving average of the weights)
    optimizer         Adam state dict            (checkpoints only)
    rng               dict of RNG states          (checkpoints only)

Normalisation (what the sampler must know): the network works on
``x = (d - norm.d_mean) / norm.d_std`` (d = deformation x_i - x_0 in metres, [B,N,3]) and on the
neutral ``n' = (neutral - centroid(neutral) - norm.neutral_mean) / norm.neutral_std``. Use
:meth:`LoadedModel.normalise` / :meth:`LoadedModel.denormalise` / :meth:`LoadedModel.normalise_neutral`,
and call the network through :meth:`LoadedModel.eps` / :attr:`LoadedModel.eps_fn`.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from .diffusion.schedule import DiffusionSchedule, ScheduleConfig
from .errors import AnimateMeError
from .expression import SIGNALS_PREFIX, TrainingSignals, class_signal
from .nn.denoiser import Denoiser, DenoiserConfig, Hierarchy, build_denoiser
from .utils import load_torch_safe, resolve_device, save_torch_atomic

SHIPPED_MODEL = "animateme_synthetic.pt"
CHECKPOINT_FORMAT = "animateme-checkpoint"
MODEL_FORMAT = "animateme-model"
FORMAT_VERSION = 1


# --------------------------------------------------------------------------------------------
@dataclass
class Normalisation:
    """Normalisation of deformations and neutrals (metres -> network units).

    kind: "global" (d_mean = 0, d_std = one scalar RMS of all training deformations, broadcast:
    unit-variance deformations), "face" (d_mean = 0, d_std = the RMS of the centred training
    neutrals' coordinates: the face-scale normalisation of Luo & Hu's point clouds, under which a
    few-millimetre deformation is a few hundredths of the noise's scale, so the same branch step
    keeps far less of frame 0) or
    "per_vertex" (per-vertex-coordinate mean and std over training frames, std floored at
    10% of the global RMS). d_mean, d_std: float32 [N,3]. neutral_mean float32 [N,3] (mean centred
    training neutral), neutral_std: float scalar.

    basis: the **signal prior** (``train --signal-prior``; None = none, every model before
    session 22), float32 [M,N,3] metres: the least-squares linear map from a frame's expression
    signal e [M] to its deformation over the training frames, d ~ e . basis (per class the
    training animations' average motion per unit of signal: what per-class mean interpolation
    predicts). The network then works on the residual ``x = (d - e . basis - d_mean) / d_std``,
    with d_mean / d_std fitted on the residuals (for "global", unit-variance residuals), so the
    diffusion models only how a performance departs from its class's average, at unit scale (as
    PriorGrad, Lee et al. 2022, diffuses around a condition-dependent mean). Normalising and
    denormalising then need each frame's signal.
    """

    kind: str
    d_mean: torch.Tensor
    d_std: torch.Tensor
    neutral_mean: torch.Tensor
    neutral_std: float
    basis: torch.Tensor | None = None

    @staticmethod
    def fit_basis(deformations: np.ndarray, signal: np.ndarray, idx) -> np.ndarray:
        """The signal prior's basis float64 [M,N,3]: least squares d ~ e . basis over every frame
        of the animations ``idx`` (deformations [A,K,N,3], signal [A,K,M]); a class no training
        frame carries gets a zero row (the pseudo-inverse)."""
        m = signal.shape[-1]
        n_vert = deformations.shape[-2]
        ete = np.zeros((m, m))
        etd = np.zeros((m, n_vert * 3))
        for a in idx:
            e = np.asarray(signal[a], dtype=np.float64)
            ete += e.T @ e
            etd += e.T @ np.asarray(deformations[a], dtype=np.float64).reshape(e.shape[0], -1)
        return (np.linalg.pinv(ete, hermitian=True) @ etd).reshape(m, n_vert, 3)

    @classmethod
    def fit(cls, deformations: np.ndarray, neutral: np.ndarray, kind: str = "global",
            indices=None, signal: np.ndarray | None = None) -> "Normalisation":
        """Fit on deformations float32 [A,K,N,3] and neutral [A,N,3] of the animations ``indices``
        (default all; pass the *training* animations). ``signal`` [A,K,M]: fit the signal prior
        (:attr:`basis`) too, and the scale on the residuals."""
        deformations = np.asarray(deformations)
        idx = np.arange(deformations.shape[0]) if indices is None else np.asarray(indices, dtype=np.int64)
        n_vert = deformations.shape[-2]
        basis = None
        if signal is not None:
            signal = np.asarray(signal)
            if signal.shape[:2] != deformations.shape[:2]:
                raise ValueError(f"signal: expected [A, K, M] with A, K = {deformations.shape[:2]}, "
                                 f"found {signal.shape}")
            basis = cls.fit_basis(deformations, signal, idx)
        s1 = np.zeros((n_vert, 3))
        s2 = np.zeros((n_vert, 3))
        for a in idx:  # float64 accumulation, one animation at a time (no full copy)
            c = deformations[a].astype(np.float64)
            if basis is not None:
                c = c - np.einsum("km,mnc->knc", np.asarray(signal[a], dtype=np.float64), basis)
            s1 += c.sum(0)
            s2 += (c ** 2).sum(0)
        cnt = max(len(idx) * deformations.shape[1], 1)
        rms = max(float(np.sqrt(s2.sum() / (cnt * n_vert * 3))), 1e-8)
        if kind == "global":
            mean = np.zeros((n_vert, 3))
            std = np.full((n_vert, 3), rms)
        elif kind == "per_vertex":
            mean = s1 / cnt
            std = np.maximum(np.sqrt(np.maximum(s2 / cnt - mean ** 2, 0.0)), 0.1 * rms)
        elif kind != "face":
            raise AnimateMeError(f"normalisation: expected global|per_vertex|face, found {kind!r}")
        nc = np.asarray(neutral, dtype=np.float64)[idx]
        nc = nc - nc.mean(axis=1, keepdims=True)
        if kind == "face":  # the face's own size: RMS of the centred neutral coordinates
            mean = np.zeros((n_vert, 3))
            std = np.full((n_vert, 3), max(float(np.sqrt(np.mean(nc ** 2))), 1e-8))
        nmean = nc.mean(0)
        nstd = float(np.sqrt(np.mean((nc - nmean) ** 2)))
        nstd = max(nstd, 1e-4)
        f = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
        return cls(kind, f(mean), f(std), f(nmean), nstd, None if basis is None else f(basis))

    def to(self, device) -> "Normalisation":
        return Normalisation(self.kind, self.d_mean.to(device), self.d_std.to(device),
                             self.neutral_mean.to(device), self.neutral_std,
                             None if self.basis is None else self.basis.to(device))

    def prior(self, signal: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor | float:
        """The signal prior's deformation e . basis [..., N, 3] (metres) for signals [..., M] (0
        without a basis). A model with one needs every frame's signal."""
        if self.basis is None:
            return 0.0
        if signal is None:
            raise ValueError("normalisation: this model has a signal prior; pass each frame's signal")
        return torch.einsum("...m,mnc->...nc", torch.as_tensor(signal).to(like), self.basis.to(like))

    def normalise(self, d: torch.Tensor, signal: torch.Tensor | None = None) -> torch.Tensor:
        """d [..., N, 3] metres (and with a signal prior its frames' signals [..., M]) -> network units."""
        return (d - self.prior(signal, d) - self.d_mean.to(d)) / self.d_std.to(d)

    def denormalise(self, x: torch.Tensor, signal: torch.Tensor | None = None) -> torch.Tensor:
        """x [..., N, 3] network units (and with a signal prior its frames' signals [..., M]) -> metres."""
        return x * self.d_std.to(x) + self.d_mean.to(x) + self.prior(signal, x)

    def normalise_neutral(self, neutral: torch.Tensor) -> torch.Tensor:
        """neutral [..., N, 3] metres -> centred, mean-subtracted, scaled network input."""
        c = neutral - neutral.mean(dim=-2, keepdim=True)
        return (c - self.neutral_mean.to(neutral)) / self.neutral_std

    def to_tensors(self, prefix: str = "norm/") -> dict[str, Any]:
        out = {f"{prefix}kind": self.kind, f"{prefix}d_mean": self.d_mean.cpu(),
               f"{prefix}d_std": self.d_std.cpu(), f"{prefix}neutral_mean": self.neutral_mean.cpu(),
               f"{prefix}neutral_std": torch.tensor(float(self.neutral_std), dtype=torch.float64)}
        if self.basis is not None:
            out[f"{prefix}basis"] = self.basis.cpu()
        return out

    @classmethod
    def from_tensors(cls, d: dict, prefix: str = "norm/") -> "Normalisation":
        basis = d.get(f"{prefix}basis")
        return cls(str(d[f"{prefix}kind"]), d[f"{prefix}d_mean"].float(), d[f"{prefix}d_std"].float(),
                   d[f"{prefix}neutral_mean"].float(), float(d[f"{prefix}neutral_std"]),
                   None if basis is None else basis.float())


# --------------------------------------------------------------------------------------------
def arrays_to_tensors(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """numpy arrays -> tensors (for checkpoint embedding). Only numeric/bool dtypes."""
    out = {}
    for k, v in arrays.items():
        a = np.asarray(v)
        if a.dtype.kind not in "biuf":
            raise ValueError(f"{k}: expected a numeric array for the checkpoint, found dtype {a.dtype}")
        if a.dtype == np.uint16 or a.dtype == np.uint32 or a.dtype == np.uint64:
            a = a.astype(np.int64)
        out[k] = torch.from_numpy(np.array(a, copy=True, order="C"))
    return out


def save_checkpoint(path: str | os.PathLike, payload: dict) -> Path:
    """torch.save ``payload`` atomically (temp file + rename)."""
    return save_torch_atomic(path, payload)


def read_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    """torch.load(weights_only=True) with one-line AnimateMeErrors for missing/unreadable/foreign files."""
    d = load_torch_safe(path, "an animateme checkpoint", (CHECKPOINT_FORMAT, MODEL_FORMAT), map_location)
    if int(d.get("version", -1)) > FORMAT_VERSION:
        raise AnimateMeError(f"{path}: expected checkpoint version <= {FORMAT_VERSION}, found {d.get('version')}")
    return d


def _sub(d: dict, prefix: str) -> dict:
    return {k: v for k, v in d.items() if isinstance(k, str) and k.startswith(prefix)}


def checkpoint_template(d: dict):
    """The mesh Template stored under ``template/`` (None if there is none)."""
    tpl = _sub(d, "template/")
    if not tpl:
        return None
    from .mesh.template import Template

    return Template.from_arrays(tpl, prefix="template/")


def checkpoint_hierarchy(d: dict, template=None) -> Hierarchy:
    """The network's hierarchy of a checkpoint: ``graph/`` where present (older files, bare
    hierarchies), else the stored template's (``template`` if already read)."""
    if _sub(d, "graph/"):
        return Hierarchy.from_arrays(_sub(d, "graph/"), prefix="graph/")
    template = template if template is not None else checkpoint_template(d)
    if template is None:
        raise KeyError("template/vertices")
    return Hierarchy.from_template(template)


def template_payload(template) -> dict[str, Any]:
    """The checkpoint entries of a training template: ``template/...`` (a mesh Template, which
    holds the network's hierarchy) or ``graph/...`` (a bare :class:`Hierarchy`), and its hash."""
    if isinstance(template, Hierarchy) or not hasattr(template, "to_arrays"):
        out = arrays_to_tensors(Hierarchy.from_template(template).to_arrays(prefix="graph/"))
    else:
        out = arrays_to_tensors(template.to_arrays(prefix="template/"))
    if hasattr(template, "topology_hash"):
        out["template_hash"] = str(template.topology_hash)
    return out


def schedule_config_json(cfg: ScheduleConfig) -> str:
    """The ``schedule_config`` entry of a checkpoint."""
    return json.dumps(asdict(cfg), sort_keys=True)


def checkpoint_schedule_config(d: dict) -> ScheduleConfig:
    """The checkpoint's ScheduleConfig: ``schedule_config``, or for files written before it the
    model config's ``diffusion_steps`` / ``beta_start`` / ``beta_end`` (where both are present they
    must agree); a file with neither had the defaults."""
    old = ScheduleConfig.split_model_config(json.loads(d["model_config"]))[1]
    if "schedule_config" not in d:
        return old or ScheduleConfig()
    sc = ScheduleConfig.from_dict(json.loads(d["schedule_config"]), "schedule_config")
    if old is not None and (old.num_steps, old.beta_start, old.beta_end) != (sc.num_steps, sc.beta_start,
                                                                             sc.beta_end):
        raise ValueError(f"schedule_config {asdict(sc)} disagrees with the model config's diffusion_steps / "
                         f"beta_start / beta_end ({old.num_steps}, {old.beta_start}, {old.beta_end})")
    return sc


def checkpoint_schedule(d: dict) -> DiffusionSchedule:
    """The checkpoint's schedule (:func:`checkpoint_schedule_config`)."""
    return DiffusionSchedule.from_config(checkpoint_schedule_config(d))


def build_model_from_checkpoint(d: dict, template=None, schedule: DiffusionSchedule | None = None) -> Denoiser:
    """The checkpoint's network (untrained weights), built for its schedule."""
    cfg = DenoiserConfig.from_dict(json.loads(d["model_config"]), saved=True)
    return build_denoiser(checkpoint_hierarchy(d, template), cfg, schedule or checkpoint_schedule(d))


# --------------------------------------------------------------------------------------------
@dataclass
class LoadedModel:
    """A trained denoiser ready for sampling (eval mode, no grad).

    model: :class:`Denoiser` (EMA weights unless loaded with ema=False); normalisation:
    :class:`Normalisation`; config: :class:`DenoiserConfig`; template: the mesh Template (None if it
    could not be rebuilt); classes: expression names (signal order); schedule: DiffusionSchedule.
    """

    model: Denoiser
    normalisation: Normalisation
    config: DenoiserConfig
    template: Any
    classes: list
    schedule: DiffusionSchedule
    device: torch.device
    step: int = 0
    train_config: dict = field(default_factory=dict)
    path: str = ""
    training_signals: TrainingSignals | None = None   # None: a checkpoint written before session 13

    @torch.no_grad()
    def eps(self, x_t: torch.Tensor, t: torch.Tensor, signal: torch.Tensor,
            neutral: torch.Tensor | None) -> torch.Tensor:
        """Predicted noise [B,N,3] for normalised x_t [B,N,3], t int64 [B] (0..T-1), signal [B,M] and
        *normalised* neutral [B,N,3] (see :meth:`normalise_neutral`) or None."""
        dev = self.device
        x = x_t.to(dev, torch.float32)
        b = x.shape[0]
        t = torch.as_tensor(t, device=dev).long()
        if t.dim() == 0:
            t = t.expand(b)
        s = torch.as_tensor(signal, device=dev, dtype=torch.float32)
        if s.dim() == 1:
            s = s.expand(b, -1)
        n = None
        if neutral is not None:
            n = torch.as_tensor(neutral, device=dev, dtype=torch.float32)
            if n.dim() == 2:
                n = n.expand(b, -1, -1)
        return self.model.eps(x, t, s, n, schedule=self.schedule)

    @property
    def eps_fn(self) -> Callable:
        """``eps_fn(x [B,N,3] normalised, t [B], signal [B,M], neutral [B,N,3] normalised | None)``."""
        return self.eps

    def normalise(self, d: torch.Tensor, signal=None) -> torch.Tensor:
        """Deformations [..., N, 3] metres -> network units (``signal`` [..., M]: with a signal prior)."""
        return self.normalisation.normalise(torch.as_tensor(d, dtype=torch.float32), signal)

    def denormalise(self, x: torch.Tensor, signal=None) -> torch.Tensor:
        """Network units -> metres (``signal`` [..., M]: with a signal prior)."""
        return self.normalisation.denormalise(torch.as_tensor(x, dtype=torch.float32), signal)

    def normalise_neutral(self, neutral) -> torch.Tensor:
        """neutral [..., N, 3] metres -> network input."""
        return self.normalisation.normalise_neutral(torch.as_tensor(neutral, dtype=torch.float32))

    def signal(self, expression: str | int, progression, intensity: float = 1.0) -> torch.Tensor:
        """Expression signal [K, M] = onehot(class) * progression [K] * intensity."""
        if isinstance(expression, str):
            if expression not in self.classes:
                raise AnimateMeError(f"expression: expected one of {self.classes}, found {expression!r}")
            expression = self.classes.index(expression)
        return torch.from_numpy(class_signal(int(expression), progression, intensity, len(self.classes)))

    @property
    def num_vertices(self) -> int:
        return self.model.level_sizes[0]


def load_model(path: str | os.PathLike, device=None, ema: bool = True) -> LoadedModel:
    """Load a training checkpoint or an exported model. ``ema=True`` uses the EMA weights."""
    d = read_checkpoint(path)
    try:
        template = checkpoint_template(d)
        schedule = checkpoint_schedule(d)
        model = build_model_from_checkpoint(d, template, schedule)
        key = "ema" if (ema and "ema" in d) else "model"
        state = d[key]
        missing, unexpected = model.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise AnimateMeError(f"{path}: expected weights matching the stored config, found "
                                 f"missing {list(missing)[:3]} unexpected {list(unexpected)[:3]}")
        bad = [k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point()
               and not bool(torch.isfinite(v).all())]
        if bad:
            raise AnimateMeError(f"{path}: expected finite weights, found NaN or infinity in {len(bad)} tensor(s) "
                                 f"(e.g. {bad[0]}; the training diverged: retrain with a lower --lr)")
        norm = Normalisation.from_tensors(d)
        classes = json.loads(d["classes"])
        train_cfg = json.loads(d.get("train_config", "{}"))
        signals = TrainingSignals.from_tensors(d)
        if signals is not None and (signals.label.size and (signals.label.min() < 0
                                                             or signals.label.max() >= len(classes))):
            raise AnimateMeError(f"{path}: expected training signals of its {len(classes)} classes, found labels "
                                 f"{int(signals.label.min())}..{int(signals.label.max())}")
    except AnimateMeError:
        raise
    except (KeyError, ValueError, TypeError, RuntimeError) as exc:
        raise AnimateMeError(f"{path}: expected a complete animateme checkpoint, found a broken one "
                             f"({type(exc).__name__}: {str(exc).splitlines()[0][:100] if str(exc) else ''})") from exc
    dev = resolve_device(device)
    model.to(dev).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    cfg = model.config
    return LoadedModel(model, norm.to(dev), cfg, template, classes, schedule, dev,
                       int(d.get("step", 0)), train_cfg, str(path), signals)


def shipped_checkpoint() -> Path:
    """Path of the model shipped with the package (trained on the built-in synthetic faces)."""
    from importlib import resources

    p = Path(str(resources.files("animateme") / "assets" / SHIPPED_MODEL))
    if not p.exists():
        raise AnimateMeError(f"{p}: the shipped model is missing from this installation; pass --ckpt")
    return p


def load_checkpoint(checkpoint=None, device=None) -> LoadedModel:
    """A LoadedModel from a path (default: the shipped model) or pass one through."""
    if checkpoint is None:
        checkpoint = shipped_checkpoint()
    if isinstance(checkpoint, (str, os.PathLike)):
        return load_model(checkpoint, device=device)
    return checkpoint


def export_model(ckpt: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Write a shipped model: EMA weights + configs + normalisation + graph/template arrays + classes
    (no optimizer / RNG state). Returns the path."""
    d = read_checkpoint(ckpt)
    keep = {k: v for k, v in d.items()
            if k in ("step", "train_config", "model_config", "schedule_config", "classes", "data_info")
            or k.startswith(("norm/", "graph/", "template/", SIGNALS_PREFIX))}
    keep["format"] = MODEL_FORMAT
    keep["version"] = FORMAT_VERSION
    keep["ema"] = {k: v.detach().clone().float() for k, v in d["ema" if "ema" in d else "model"].items()}
    return save_checkpoint(path, keep)


__all__ = ["Normalisation", "LoadedModel", "load_model", "export_model", "save_checkpoint",
           "read_checkpoint", "arrays_to_tensors", "shipped_checkpoint", "load_checkpoint", "SHIPPED_MODEL", "CHECKPOINT_FORMAT", "MODEL_FORMAT", "checkpoint_hierarchy",
           "checkpoint_template", "checkpoint_schedule", "checkpoint_schedule_config", "template_payload"]
