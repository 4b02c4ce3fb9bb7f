"""Shared pieces of the baselines: the safe checkpoint format, the Baseline interface and the
Neural3DMM-style spiral encoder / decoder over the template hierarchy (built from
:mod:`animateme.nn.spiral` — SpiralConv and sparse D/U pooling, vertex-major ``[N, B, C]``).

Checkpoint = ``torch.save`` of a flat dict of tensors and JSON strings, loadable with
``torch.load(path, weights_only=True)``:
``format`` ("animateme.baseline/1"), ``kind`` (lstm | mo3dgan | mean), ``config`` (JSON),
``meta`` (JSON: classes, frames, vertices, topology hash, training log), ``state/<module>/<param>``,
``array/<name>`` (normalisation constants, landmark indices, ...) and ``template/...`` (the
template hierarchy, :meth:`animateme.mesh.template.Template.to_arrays`).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from ...errors import AnimateMeError
from ...utils import load_torch_safe, save_torch_atomic

FORMAT = "animateme.baseline/1"

__all__ = ["FORMAT", "STATE_FORMAT", "Baseline", "BaselineRun", "cosine_lr", "save_blob", "load_blob",
           "SpiralEncoder", "SpiralDecoder", "template_from_blob", "check_template"]

STATE_FORMAT = "animateme.baseline_state/1"
METRICS_HEADER = ["step", "stage", "loss", "lr", "time", "critic_loss"]


class Baseline:
    """A trained baseline. ``generate`` returns deformations float32 [S,K,N,3] (metres)."""

    kind: str = ""
    name: str = ""
    stochastic: bool = False

    def generate(self, neutral, label: int, progression, intensity: float, n_samples: int = 1,
                 seed: int = 0) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def __call__(self, neutral, label, progression, intensity, n_samples=1, seed=0) -> np.ndarray:
        return self.generate(neutral, label, progression, intensity, n_samples, seed)

    def save(self, path) -> Path:  # pragma: no cover - interface
        raise NotImplementedError


def save_blob(path, kind: str, config: dict, meta: dict, modules: dict[str, nn.Module] | None = None,
              arrays: dict[str, Any] | None = None, template=None) -> Path:
    """Write a baseline checkpoint (tensors + JSON strings only) atomically."""
    path = Path(path)
    blob: dict[str, Any] = {"format": FORMAT, "kind": kind, "config": json.dumps(config),
                            "meta": json.dumps(meta)}
    for mname, mod in (modules or {}).items():
        for pname, t in mod.state_dict().items():
            blob[f"state/{mname}/{pname}"] = t.detach().cpu().clone()
    for aname, a in (arrays or {}).items():
        blob[f"array/{aname}"] = torch.as_tensor(np.asarray(a)).clone()
    if template is not None:
        for k, v in template.to_arrays(prefix="template/").items():
            blob[k] = torch.from_numpy(np.ascontiguousarray(v))
    return save_torch_atomic(path, blob)


def load_blob(path) -> dict:
    """Read a baseline checkpoint with ``weights_only=True``; validates the format."""
    blob = load_torch_safe(path, "a baseline checkpoint", (FORMAT,))
    blob = dict(blob)
    blob["config"] = json.loads(blob["config"])
    blob["meta"] = json.loads(blob["meta"])
    return blob


def module_state(blob: dict, mname: str) -> dict:
    p = f"state/{mname}/"
    return {k[len(p):]: v for k, v in blob.items() if k.startswith(p)}


def blob_array(blob: dict, name: str) -> np.ndarray:
    key = f"array/{name}"
    if key not in blob:
        raise AnimateMeError(f"{key}: expected an array in the baseline checkpoint, found it missing")
    return blob[key].numpy()


def template_from_blob(blob: dict):
    if "template/num_levels" not in blob:
        return None
    from ...mesh.template import Template

    return Template.from_arrays(blob, prefix="template/")


def check_template(template, what: str):
    if template is None:
        raise AnimateMeError(f"data.template: expected a template hierarchy for the {what} baseline, found None")
    return template


# ---------------------------------------------------------------------------- training runs
def cosine_lr(lr: float, total: int, final_fraction: float = 0.05):
    """The baselines' schedule, from the toolkit (``optim.warmup_lr``): cosine from ``lr`` to
    ``final_fraction * lr`` over ``total`` steps, no warm-up (what torch's CosineAnnealingLR with
    ``T_max=total, eta_min=final_fraction * lr`` gives). -> step -> LR."""
    from ...optim import warmup_lr

    total = max(int(total), 1)
    return lambda step: warmup_lr(step, total, 0, lr, lr * final_fraction, "cosine")


class BaselineRun:
    """The baselines' training loops on the training toolkit (``animateme.training``): the stages
    of one training run, with, when ``state_path`` is given, a resumable training state
    (``utils.save_torch_atomic``: weights, the stage's optimizers, the run's generator and the
    global RNGs via ``training.rng_state``, the log; ``weights_only``-loadable) written every
    ``checkpoint_every`` steps and on Ctrl-C / SIGTERM (``training.InterruptGuard``: the step
    finishes, the state is saved, ``training.TrainingInterrupted`` is raised), a CSV log
    (``training.MetricsLog``: ``metrics_path``) and ``resume`` from that state, bit for bit.

    ``modules``: name -> nn.Module (every trained module; their weights are in the state).
    ``gen``: the run's torch.Generator. Use::

        with run:
            for step in run.stage("autoencoder", total, [opt], lr=cosine_lr(lr, total)):
                ... one optimisation step ...
                run.log(step, loss)          # every 50 steps and the last: log, CSV, progress
    """

    def __init__(self, kind: str, config: dict, modules: dict, gen: torch.Generator, log: dict, *,
                 state_path=None, metrics_path=None, checkpoint_every: int = 0, resume: bool = False,
                 progress=None, log_every: int = 50):
        import time

        from ...training import InterruptGuard, MetricsLog

        self.kind, self.config, self.modules, self.gen, self.log_rows = kind, config, modules, gen, log
        self.state_path = Path(state_path) if state_path is not None else None
        self.every = int(checkpoint_every)
        self.progress, self.log_every = progress, int(log_every)
        self.metrics = MetricsLog(metrics_path, METRICS_HEADER, time_column=4) if metrics_path else None
        self.guard = InterruptGuard(verbose=True, first_message="stopping after this step and saving the "
                                    "baseline's training state (Ctrl-C again to stop at once without saving)")
        self._offset = 0          # global step of the current stage's step 0
        self._t0, self._elapsed0 = time.perf_counter(), 0.0
        self._stage = self._total = None
        self._lr = None
        self._opts: list = []
        self.saved = None
        if resume:
            self._load()
        elif self.metrics is not None:
            self.metrics.start()

    def __enter__(self) -> "BaselineRun":
        if self.state_path is not None:
            self.guard.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.guard.__exit__(*exc)

    # -- state
    def _load(self) -> None:
        from ...utils import load_torch_safe

        if self.state_path is None or not self.state_path.is_file():
            raise AnimateMeError(f"{self.state_path}: expected a {self.kind} training state to resume, found none")
        st = load_torch_safe(self.state_path, "a baseline training state", (STATE_FORMAT,))
        if st.get("kind") != self.kind or json.loads(st["config"]) != json.loads(json.dumps(self.config)):
            raise AnimateMeError(f"{self.state_path}: expected the state of this {self.kind} run (same config), "
                                 f"found a {st.get('kind')} state with config {st['config']}")
        for name, mod in self.modules.items():
            mod.load_state_dict({k[len(name) + 1:]: v for k, v in st["modules"].items()
                                 if k.startswith(name + "/")})
        self.log_rows.clear()
        self.log_rows.update(json.loads(st["log"]))
        self._elapsed0 = float(st.get("elapsed", 0.0))
        self.saved = st

    def save(self, step: int) -> Path:
        import time

        from ...training import rng_state
        from ...utils import save_torch_atomic

        mods = {f"{n}/{k}": v.detach().cpu().clone() for n, m in self.modules.items()
                for k, v in m.state_dict().items()}
        return save_torch_atomic(self.state_path, {
            "format": STATE_FORMAT, "kind": self.kind, "config": json.dumps(self.config), "stage": self._stage,
            "step": int(step), "modules": mods, "optimizers": [o.state_dict() for o in self._opts],
            "rng": rng_state(self.gen), "log": json.dumps(self.log_rows),
            "elapsed": self._elapsed0 + time.perf_counter() - self._t0})

    # -- the loop
    def stage(self, name: str, total: int, optimizers, lr=None):
        """Yield the steps of stage ``name`` (``total`` of them; from the saved step on resume,
        none when the saved run was past it); ``lr(step)`` sets the optimizers' LR before each."""
        from ...training import TrainingInterrupted, set_rng_state

        self._stage, self._total, self._opts, self._lr = name, int(total), list(optimizers), lr
        start = 0
        st = self.saved
        if st is not None:
            if st["stage"] == name:
                for o, sd in zip(self._opts, st["optimizers"]):
                    o.load_state_dict(sd)
                set_rng_state(st["rng"], self.gen)
                start = int(st["step"])
                if self.metrics is not None:
                    self.metrics.resume(self._offset + start)
                self.saved = None
            else:
                start = self._total                       # a stage the saved run had finished
        for step in range(start, self._total):
            if lr is not None:
                for o in self._opts:
                    for g in o.param_groups:
                        g["lr"] = lr(step)
            yield step
            if self.state_path is not None and (self.guard.stop or (self.every and (step + 1) % self.every == 0)):
                self.save(step + 1)
                if self.guard.stop:
                    raise TrainingInterrupted(self.state_path, self._offset + step + 1)
        self._offset += self._total

    def log(self, step: int, loss: float, key: str, extra: dict | None = None) -> None:
        """Every ``log_every`` steps and the last: ``log[key]`` (and ``log[k]`` for each ``extra``
        k: value, logged first), a CSV row, ``progress(stage, step + 1, total)``."""
        import time

        if not (step % self.log_every == 0 or step == self._total - 1):
            return
        for k, v in (extra or {}).items():
            self.log_rows.setdefault(k, []).append([step, float(v)])
        self.log_rows.setdefault(key, []).append([step, float(loss)])
        if self.metrics is not None:
            lr = self._opts[0].param_groups[0]["lr"] if self._opts else float("nan")
            critic = (extra or {}).get("critic_loss")
            self.metrics.append([self._offset + step, self._stage, f"{float(loss):.6g}", f"{lr:.6g}",
                                 f"{self._elapsed0 + time.perf_counter() - self._t0:.2f}",
                                 "" if critic is None else f"{float(critic):.6g}"])
        if self.progress:
            self.progress(self._stage, step + 1, self._total)


# ---------------------------------------------------------------------------- spiral networks
def _pool_pairs(template, device=None):
    from ...nn.spiral import scipy_to_torch_csr

    down = [(scipy_to_torch_csr(m), scipy_to_torch_csr(m.T.tocsr())) for m in template.down]
    up = [(scipy_to_torch_csr(m), scipy_to_torch_csr(m.T.tocsr())) for m in template.up]
    return down, up


class _Pools(nn.Module):
    """Holds the sparse D/U matrices (and transposes) as non-persistent buffers."""

    def __init__(self, template, levels: int):
        super().__init__()
        down, up = _pool_pairs(template)
        self.levels = levels
        for i in range(levels):
            self.register_buffer(f"d{i}", down[i][0], persistent=False)
            self.register_buffer(f"dt{i}", down[i][1], persistent=False)
            self.register_buffer(f"u{i}", up[i][0], persistent=False)
            self.register_buffer(f"ut{i}", up[i][1], persistent=False)

    def down(self, i: int, x: torch.Tensor) -> torch.Tensor:
        from ...nn.spiral import sparse_pool

        return sparse_pool(getattr(self, f"d{i}"), getattr(self, f"dt{i}"), x)

    def up(self, i: int, x: torch.Tensor) -> torch.Tensor:
        from ...nn.spiral import sparse_pool

        return sparse_pool(getattr(self, f"u{i}"), getattr(self, f"ut{i}"), x)


def _num_pool_levels(template, channels: Sequence[int]) -> int:
    return int(min(len(channels), template.num_levels - 1))


class SpiralEncoder(nn.Module):
    """Neural3DMM-style encoder: per level SpiralConv + ELU + down-pool, then a linear layer.

    forward(x [B,N,in_ch]) -> latent [B, latent]. ``channels[l]`` is the width at level l
    (levels used: min(len(channels), template levels - 1)).
    """

    def __init__(self, template, in_ch: int, channels: Sequence[int], latent: int):
        super().__init__()
        from ...nn.spiral import SpiralConv

        self.levels = _num_pool_levels(template, channels)
        chans = [in_ch] + [int(c) for c in channels[: self.levels]]
        self.convs = nn.ModuleList(SpiralConv(chans[i], chans[i + 1], template.spirals[i]) for i in range(self.levels))
        self.pools = _Pools(template, self.levels)
        self.n_last = int(template.level_vertices[self.levels].shape[0])
        self.fc = nn.Linear(self.n_last * chans[-1], latent)
        self.act = nn.ELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.permute(1, 0, 2).contiguous()  # [N,B,C]
        for i, conv in enumerate(self.convs):
            h = self.pools.down(i, self.act(conv(h)))
        b = h.shape[1]
        return self.fc(h.permute(1, 0, 2).reshape(b, -1))


class SpiralDecoder(nn.Module):
    """Neural3DMM-style decoder: linear -> coarsest level, then per level up-pool + SpiralConv + ELU,
    and a final SpiralConv to ``out_ch`` on the full mesh.

    forward(z [B, latent], extra [B,N,extra_ch] | None) -> [B,N,out_ch]. ``extra`` (e.g. the
    neutral face) is concatenated to the full-resolution features before the last two convs.
    """

    def __init__(self, template, channels: Sequence[int], latent: int, out_ch: int = 3, extra_ch: int = 0):
        super().__init__()
        from ...nn.spiral import SpiralConv

        self.levels = _num_pool_levels(template, channels)
        chans = [int(c) for c in channels[: self.levels]]  # width at levels 0..levels-1
        self.n_last = int(template.level_vertices[self.levels].shape[0])
        self.c_last = chans[-1]
        self.fc = nn.Linear(latent, self.n_last * self.c_last)
        # level i+1 -> up to level i -> conv at level i: c(i+1) -> c(i)   (c(levels) := c_last)
        widths = chans + [self.c_last]
        self.convs = nn.ModuleList(
            SpiralConv(widths[i + 1], widths[i], template.spirals[i]) for i in range(self.levels))
        self.extra_ch = int(extra_ch)
        self.fuse = SpiralConv(widths[0] + self.extra_ch, widths[0], template.spirals[0]) if extra_ch else None
        self.out = SpiralConv(widths[0], out_ch, template.spirals[0])
        self.pools = _Pools(template, self.levels)
        self.act = nn.ELU()

    def forward(self, z: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        b = z.shape[0]
        h = self.fc(z).view(b, self.n_last, self.c_last).permute(1, 0, 2).contiguous()
        for i in reversed(range(self.levels)):
            h = self.act(self.convs[i](self.pools.up(i, h)))
        if self.fuse is not None:
            if extra is None:
                raise ValueError("SpiralDecoder: this decoder needs the extra input")
            h = self.act(self.fuse(torch.cat([h, extra.permute(1, 0, 2)], dim=-1)))
        return self.out(h).permute(1, 0, 2)


def rng(seed: int) -> torch.Generator:
    return torch.Generator(device="cpu").manual_seed(int(seed) & 0x7FFFFFFFFFFFFFFF)
