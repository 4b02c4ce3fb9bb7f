"""The LSTM baseline (after Potamias et al., ECCV 2020): a spiral-convolution autoencoder of
deformation frames (Neural3DMM-style, over the template hierarchy) and an LSTM that turns the
expression signal (onehot(label) · progression · intensity, GLOBAL scaling) into the sequence of
latent codes the frozen decoder turns into the animation.

Training: stage 1 fits the autoencoder on training frames (L1); stage 2 fits the LSTM on whole
training animations against the ground truth (L1 on the decoded vertices of ``lstm_frames``
random frames per step + a small L2 pull towards the encoder's codes of all ground-truth frames). Deterministic at generation.
Works in normalised units (deformation / one global std, stored in the checkpoint).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ...errors import AnimateMeError
from ...expression import class_signal
from ...utils import from_known_fields, resolve_device
from ...data.prepare import PreparedDataset, as_dataset
from .common import (Baseline, BaselineRun, SpiralDecoder, SpiralEncoder, blob_array, check_template, cosine_lr,
                     module_state, rng, save_blob, template_from_blob)

__all__ = ["LSTMConfig", "LSTMBaseline", "train_lstm"]


@dataclass
class LSTMConfig:
    channels: list = field(default_factory=lambda: [16, 32, 32, 64])
    latent: int = 32
    hidden: int = 128
    layers: int = 1
    ae_steps: int = 3000
    lstm_steps: int = 3000
    ae_batch: int = 32
    lstm_batch: int = 8
    lstm_frames: int = 10       # frames per animation decoded per LSTM step (random subset; 0 = all)
    lr: float = 1e-3
    latent_weight: float = 0.1
    seed: int = 0

    @classmethod
    def from_dict(cls, d: dict) -> "LSTMConfig":
        return from_known_fields(cls, d)


class _SeqModel(nn.Module):
    """LSTM over [signal (M), k/(K-1)] per frame -> latent codes [B,K,latent]."""

    def __init__(self, signal_dim: int, latent: int, hidden: int, layers: int):
        super().__init__()
        self.inp = nn.Linear(signal_dim + 1, hidden)
        self.lstm = nn.LSTM(hidden, hidden, num_layers=layers, batch_first=True)
        self.out = nn.Linear(hidden, latent)

    def forward(self, signal: torch.Tensor) -> torch.Tensor:
        b, k, _ = signal.shape
        t = torch.linspace(0, 1, k, device=signal.device).view(1, k, 1).expand(b, k, 1)
        h, _ = self.lstm(torch.relu(self.inp(torch.cat([signal, t], -1))))
        return self.out(h)


class LSTMBaseline(Baseline):
    kind = "lstm"
    name = "LSTM"
    stochastic = False

    def __init__(self, template, config: LSTMConfig, classes: list, frames: int, scale: float, device=None):
        self.template = template
        self.config = config
        self.classes = list(classes)
        self.frames = int(frames)
        self.scale = float(scale)
        self.device = resolve_device(device)
        torch.manual_seed(config.seed)
        self.encoder = SpiralEncoder(template, 3, config.channels, config.latent).to(self.device)
        self.decoder = SpiralDecoder(template, config.channels, config.latent, 3).to(self.device)
        self.seq = _SeqModel(len(self.classes), config.latent, config.hidden, config.layers).to(self.device)
        self.log: dict = {}

    @property
    def num_vertices(self) -> int:
        return int(self.template.vertices.shape[0])

    @torch.no_grad()
    def generate(self, neutral, label, progression, intensity, n_samples=1, seed=0) -> np.ndarray:
        """Deformations float32 [n_samples,K,N,3] (identical copies: deterministic)."""
        sig = class_signal(label, progression, intensity, len(self.classes))[None]
        self.seq.eval(); self.decoder.eval()
        z = self.seq(torch.from_numpy(sig).to(self.device))[0]  # [K,latent]
        d = self.decoder(z).cpu().numpy() * self.scale  # [K,N,3]
        return np.repeat(d[None].astype(np.float32), max(int(n_samples), 1), axis=0)

    def save(self, path) -> Path:
        meta = {"classes": self.classes, "frames": self.frames, "num_vertices": self.num_vertices,
                "topology_hash": self.template.topology_hash, "log": self.log}
        return save_blob(path, self.kind, asdict(self.config), meta,
                         modules={"encoder": self.encoder, "decoder": self.decoder, "seq": self.seq},
                         arrays={"scale": np.float32(self.scale)}, template=self.template)

    @classmethod
    def from_blob(cls, blob: dict, device=None) -> "LSTMBaseline":
        meta = blob["meta"]
        m = cls(template_from_blob(blob), LSTMConfig.from_dict(blob["config"]), meta["classes"], meta["frames"],
                float(blob_array(blob, "scale")), device)
        for name in ("encoder", "decoder", "seq"):
            getattr(m, name).load_state_dict(module_state(blob, name))
        m.log = meta.get("log", {})
        return m


def train_lstm(data, config: LSTMConfig | None = None, device=None, progress=None, *, state_path=None,
               metrics_path=None, checkpoint_every: int = 0, resume: bool = False) -> LSTMBaseline:
    """Train the LSTM baseline on ``data.train_indices``. ``progress(stage, step, total)``.
    ``state_path`` / ``metrics_path`` / ``checkpoint_every`` / ``resume``: a resumable run
    (:class:`~animateme.evaluate.baselines.common.BaselineRun`)."""
    data: PreparedDataset = as_dataset(data)
    config = config or LSTMConfig()
    template = check_template(data.template, "lstm")
    if template.vertices.shape[0] != data.num_vertices:
        raise AnimateMeError(f"data.template: expected {data.num_vertices} vertices, found {template.vertices.shape[0]}")
    idx = data.train_indices
    if idx.size == 0:
        raise AnimateMeError("data.train_indices: expected training animations, found none")
    d = data.deformations[idx]  # [T,K,N,3]
    scale = float(d.std()) or 1.0
    model = LSTMBaseline(template, config, data.classes, data.num_frames, scale, device)
    dev = model.device
    x = torch.from_numpy(d / scale).to(dev)
    t_, k, n, _ = x.shape
    frames = x.reshape(t_ * k, n, 3)
    g = rng(config.seed)
    log = {"ae_loss": [], "lstm_loss": []}
    run = BaselineRun("lstm", asdict(config), {"encoder": model.encoder, "decoder": model.decoder, "seq": model.seq},
                      g, log, state_path=state_path, metrics_path=metrics_path, checkpoint_every=checkpoint_every,
                      resume=resume, progress=progress)

    with run:
        # stage 1: autoencoder on frames
        params = list(model.encoder.parameters()) + list(model.decoder.parameters())
        opt = torch.optim.Adam(params, lr=config.lr)
        model.encoder.train(); model.decoder.train()
        for step in run.stage("autoencoder", config.ae_steps, [opt], lr=cosine_lr(config.lr, config.ae_steps)):
            sel = torch.randint(0, frames.shape[0], (min(config.ae_batch, frames.shape[0]),), generator=g).to(dev)
            xb = frames[sel]
            loss = (model.decoder(model.encoder(xb)) - xb).abs().mean()
            opt.zero_grad(set_to_none=True); loss.backward(); opt.step()
            run.log(step, float(loss.detach()), "ae_loss")

        # stage 2: LSTM on whole animations through the frozen decoder
        model.encoder.eval(); model.decoder.eval()
        for p in params:
            p.requires_grad_(False)
        with torch.no_grad():
            codes = torch.cat([model.encoder(frames[i:i + 256]) for i in range(0, frames.shape[0], 256)])
            codes = codes.view(t_, k, -1)
        sig = torch.from_numpy(data.expression_signal("global")[idx]).to(dev)
        opt = torch.optim.Adam(model.seq.parameters(), lr=config.lr)
        model.seq.train()
        for step in run.stage("lstm", config.lstm_steps, [opt], lr=cosine_lr(config.lr, config.lstm_steps)):
            sel = torch.randint(0, t_, (min(config.lstm_batch, t_),), generator=g).to(dev)
            z = model.seq(sig[sel])  # [B,K,latent]
            sub = torch.arange(k)
            if 0 < config.lstm_frames < k:
                sub = torch.randperm(k, generator=g)[: config.lstm_frames]
            sub = sub.to(dev)
            zs = z[:, sub]
            rec = model.decoder(zs.reshape(-1, zs.shape[-1])).view(-1, sub.numel(), n, 3)
            loss = (rec - x[sel][:, sub]).abs().mean() + config.latent_weight * ((z - codes[sel]) ** 2).mean()
            opt.zero_grad(set_to_none=True); loss.backward(); opt.step()
            run.log(step, float(loss.detach()), "lstm_loss")
    for p in params:
        p.requires_grad_(True)
    model.seq.eval()
    model.log = log
    return model
