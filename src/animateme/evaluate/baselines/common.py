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

__all__ = ["FORMAT", "Baseline", "save_blob", "load_blob", "SpiralEncoder", "SpiralDecoder",
           "template_from_blob", "check_template"]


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
