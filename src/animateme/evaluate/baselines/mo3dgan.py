"""The MO3DGAN baseline (after Otberdout et al., CVPR 2022), simplified:

1. a conditional WGAN-GP that generates sparse LANDMARK displacement sequences [K, L, 3] from
   noise + expression label (1-D temporal convolutions; the original generates SRVF-encoded
   landmark curves — here displacement sequences directly);
2. a sparse-to-dense spiral decoder that maps one frame's landmark displacements [L, 3] plus the
   neutral face [N, 3] to the dense deformation [N, 3] (trained on ground-truth frames, L1).

Landmarks: user-supplied indices, else the dataset/template's own (the synthetic face's 68), else
farthest point sampling of ``num_landmarks`` template vertices among those that move most in the
training data (deformation std above the median), starting at the most moving vertex.
Stochastic: different seeds give different sequences. Progression and intensity are ignored
(the GAN is conditioned on the label only, as in the original).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ...errors import AnimateMeError
from ...mesh.hierarchy import farthest_point_sampling
from ...utils import from_known_fields, resolve_device
from ...data.prepare import PreparedDataset, as_dataset
from .common import (Baseline, BaselineRun, SpiralDecoder, blob_array, check_template, cosine_lr, module_state, rng,
                     save_blob, template_from_blob)

__all__ = ["MO3DGANConfig", "MO3DGANBaseline", "train_mo3dgan", "select_landmarks", "farthest_point_sampling"]


@dataclass
class MO3DGANConfig:
    num_landmarks: int = 68
    noise_dim: int = 64
    gen_width: int = 128
    critic_width: int = 128
    gan_steps: int = 3000       # generator steps
    critic_steps: int = 5       # critic steps per generator step
    gp_weight: float = 10.0
    gan_lr: float = 1e-4
    gan_batch: int = 32
    channels: tuple = (16, 32, 32, 64)
    s2d_latent: int = 64
    s2d_steps: int = 3000
    s2d_batch: int = 32
    s2d_lr: float = 1e-3
    seed: int = 0

    @classmethod
    def from_dict(cls, d: dict) -> "MO3DGANConfig":
        out = from_known_fields(cls, d)
        out.channels = tuple(out.channels)
        return out


def select_landmarks(data: PreparedDataset, count: int = 68, landmarks=None) -> tuple[np.ndarray, str]:
    """(indices int64 [L], source) — user-supplied, the data's own, or motion-aware FPS."""
    n = data.num_vertices
    for src, lm in (("user", landmarks), ("dataset", data.landmarks)):
        if lm is not None:
            lm = np.asarray(lm, dtype=np.int64).reshape(-1)
            if lm.size == 0 or lm.min() < 0 or lm.max() >= n:
                raise AnimateMeError(f"landmarks: expected vertex indices in [0, {n}), found {lm.size} values "
                                     f"in [{lm.min() if lm.size else '-'}, {lm.max() if lm.size else '-'}]")
            return lm, src
    verts = data.template.vertices if data.template is not None else data.neutral.mean(0)
    motion = data.deformations[data.train_indices].std(axis=(0, 1))  # [N,3]
    motion = np.linalg.norm(motion, axis=-1)
    cand = np.flatnonzero(motion >= np.median(motion))
    if cand.size < count:
        cand = np.arange(n)
    start = int(np.argmax(motion[cand]))
    picked = farthest_point_sampling(verts[cand], count, start)
    return np.sort(cand[picked]), "fps"


class _Generator(nn.Module):
    """(z [B,Z], onehot [B,C]) -> landmark displacement sequences [B,K,L*3] (normalised)."""

    def __init__(self, noise_dim: int, num_classes: int, frames: int, out_dim: int, width: int):
        super().__init__()
        self.frames, self.width = frames, width
        self.fc = nn.Sequential(nn.Linear(noise_dim + num_classes, 256), nn.LeakyReLU(0.2),
                                nn.Linear(256, width * frames))
        self.conv = nn.Sequential(
            nn.LeakyReLU(0.2), nn.Conv1d(width + num_classes, width, 5, padding=2), nn.LeakyReLU(0.2),
            nn.Conv1d(width, width, 5, padding=2), nn.LeakyReLU(0.2), nn.Conv1d(width, out_dim, 5, padding=2))

    def forward(self, z: torch.Tensor, onehot: torch.Tensor) -> torch.Tensor:
        b = z.shape[0]
        h = self.fc(torch.cat([z, onehot], 1)).view(b, self.width, self.frames)
        h = torch.cat([h, onehot[:, :, None].expand(b, onehot.shape[1], self.frames)], 1)
        return self.conv(h).transpose(1, 2)


class _Critic(nn.Module):
    """(sequence [B,K,L*3], onehot [B,C]) -> score [B] (no normalisation layers: WGAN-GP)."""

    def __init__(self, in_dim: int, num_classes: int, frames: int, width: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv1d(in_dim + num_classes, width, 5, padding=2), nn.LeakyReLU(0.2),
            nn.Conv1d(width, width, 4, stride=2, padding=1), nn.LeakyReLU(0.2),
            nn.Conv1d(width, width, 4, stride=2, padding=1), nn.LeakyReLU(0.2))
        with torch.no_grad():
            k_out = self.conv(torch.zeros(1, in_dim + num_classes, frames)).shape[-1]
        self.fc = nn.Sequential(nn.Linear(width * k_out, 256), nn.LeakyReLU(0.2), nn.Linear(256, 1))

    def forward(self, seq: torch.Tensor, onehot: torch.Tensor) -> torch.Tensor:
        b, k, _ = seq.shape
        h = torch.cat([seq.transpose(1, 2), onehot[:, :, None].expand(b, onehot.shape[1], k)], 1)
        return self.fc(self.conv(h).reshape(b, -1)).squeeze(1)


class _S2D(nn.Module):
    """(landmark displacements [B,L*3], neutral [B,N,3] normalised) -> deformation [B,N,3]."""

    def __init__(self, template, lm_dim: int, channels, latent: int):
        super().__init__()
        self.enc = nn.Sequential(nn.Linear(lm_dim, 256), nn.ELU(), nn.Linear(256, latent))
        self.dec = SpiralDecoder(template, channels, latent, out_ch=3, extra_ch=3)

    def forward(self, lm: torch.Tensor, neutral: torch.Tensor) -> torch.Tensor:
        return self.dec(self.enc(lm), neutral)


class MO3DGANBaseline(Baseline):
    kind = "mo3dgan"
    name = "MO3DGAN"
    stochastic = True

    def __init__(self, template, config: MO3DGANConfig, classes: list, frames: int, landmarks: np.ndarray,
                 landmark_source: str, lm_scale: float, scale: float, neutral_mean: np.ndarray,
                 neutral_scale: float, device=None):
        self.template, self.config = template, config
        self.classes, self.frames = list(classes), int(frames)
        self.landmarks = np.asarray(landmarks, dtype=np.int64)
        self.landmark_source = landmark_source
        self.lm_scale, self.scale = float(lm_scale), float(scale)
        self.neutral_mean = np.asarray(neutral_mean, dtype=np.float32)
        self.neutral_scale = float(neutral_scale)
        self.device = resolve_device(device)
        c, l3 = len(self.classes), 3 * len(self.landmarks)
        torch.manual_seed(config.seed)
        self.gen = _Generator(config.noise_dim, c, self.frames, l3, config.gen_width).to(self.device)
        self.critic = _Critic(l3, c, self.frames, config.critic_width).to(self.device)
        self.s2d = _S2D(template, l3, config.channels, config.s2d_latent).to(self.device)
        self.log: dict = {}

    @property
    def num_vertices(self) -> int:
        return int(self.template.vertices.shape[0])

    def _onehot(self, labels: torch.Tensor) -> torch.Tensor:
        return nn.functional.one_hot(labels, len(self.classes)).float()

    @torch.no_grad()
    def sample_landmarks(self, label: int, n_samples: int, seed: int) -> np.ndarray:
        """Landmark displacement sequences float32 [S,K,L,3] (metres)."""
        self.gen.eval()
        z = torch.randn(n_samples, self.config.noise_dim, generator=rng(seed)).to(self.device)
        oh = self._onehot(torch.full((n_samples,), int(label), dtype=torch.long, device=self.device))
        seq = self.gen(z, oh).cpu().numpy() * self.lm_scale
        return seq.reshape(n_samples, self.frames, -1, 3).astype(np.float32)

    @torch.no_grad()
    def generate(self, neutral, label, progression, intensity, n_samples=1, seed=0) -> np.ndarray:
        """Deformations float32 [S,K,N,3]; progression and intensity are ignored."""
        n_samples = max(int(n_samples), 1)
        self.s2d.eval()
        lm = self.sample_landmarks(label, n_samples, seed).reshape(n_samples * self.frames, -1) / self.lm_scale
        neu = (np.asarray(neutral, np.float32) - self.neutral_mean) / self.neutral_scale
        out = []
        for i in range(0, lm.shape[0], 64):
            x = torch.from_numpy(lm[i:i + 64]).to(self.device)
            nb = torch.from_numpy(neu).to(self.device)[None].expand(x.shape[0], -1, -1)
            out.append(self.s2d(x, nb).cpu().numpy())
        d = np.concatenate(out) * self.scale
        return d.reshape(n_samples, self.frames, -1, 3).astype(np.float32)

    def save(self, path) -> Path:
        meta = {"classes": self.classes, "frames": self.frames, "num_vertices": self.num_vertices,
                "topology_hash": self.template.topology_hash, "landmark_source": self.landmark_source,
                "log": self.log}
        arrays = {"landmarks": self.landmarks, "lm_scale": np.float32(self.lm_scale), "scale": np.float32(self.scale),
                  "neutral_mean": self.neutral_mean, "neutral_scale": np.float32(self.neutral_scale)}
        cfg = asdict(self.config)
        cfg["channels"] = list(cfg["channels"])
        return save_blob(path, self.kind, cfg, meta, modules={"gen": self.gen, "critic": self.critic, "s2d": self.s2d},
                         arrays=arrays, template=self.template)

    @classmethod
    def from_blob(cls, blob: dict, device=None) -> "MO3DGANBaseline":
        meta = blob["meta"]
        m = cls(template_from_blob(blob), MO3DGANConfig.from_dict(blob["config"]), meta["classes"], meta["frames"],
                blob_array(blob, "landmarks"), meta.get("landmark_source", "?"), float(blob_array(blob, "lm_scale")),
                float(blob_array(blob, "scale")), blob_array(blob, "neutral_mean"),
                float(blob_array(blob, "neutral_scale")), device)
        for name in ("gen", "critic", "s2d"):
            getattr(m, name).load_state_dict(module_state(blob, name))
        m.log = meta.get("log", {})
        return m


def _gradient_penalty(critic, real, fake, onehot, g):
    b = real.shape[0]
    eps = torch.rand(b, 1, 1, generator=g).to(real.device)
    mix = (eps * real + (1 - eps) * fake).requires_grad_(True)
    score = critic(mix, onehot)
    grad, = torch.autograd.grad(score.sum(), mix, create_graph=True)
    return ((grad.reshape(b, -1).norm(dim=1) - 1.0) ** 2).mean()


def train_mo3dgan(data, config: MO3DGANConfig | None = None, device=None, progress=None,
                  landmarks=None, *, state_path=None, metrics_path=None, checkpoint_every: int = 0,
                  resume: bool = False) -> MO3DGANBaseline:
    """Train the WGAN-GP and the sparse-to-dense decoder on ``data.train_indices``.
    ``progress(stage, step, total)``; ``landmarks``: optional user vertex indices.
    ``state_path`` / ``metrics_path`` / ``checkpoint_every`` / ``resume``: a resumable run
    (:class:`~animateme.evaluate.baselines.common.BaselineRun`)."""
    data: PreparedDataset = as_dataset(data)
    config = config or MO3DGANConfig()
    template = check_template(data.template, "mo3dgan")
    idx = data.train_indices
    if idx.size == 0:
        raise AnimateMeError("data.train_indices: expected training animations, found none")
    lm, lm_src = select_landmarks(data, config.num_landmarks, landmarks)
    d = data.deformations[idx]  # [T,K,N,3]
    scale = float(d.std()) or 1.0
    lm_seq = d[:, :, lm, :]  # [T,K,L,3]
    lm_scale = float(lm_seq.std()) or 1.0
    neutral = data.neutral[idx]
    neutral_mean = neutral.mean(0)
    neutral_scale = float((neutral - neutral_mean).std()) or 1.0
    model = MO3DGANBaseline(template, config, data.classes, data.num_frames, lm, lm_src, lm_scale, scale,
                            neutral_mean, neutral_scale, device)
    dev = model.device
    g = rng(config.seed)
    t_, k = d.shape[:2]
    real_all = torch.from_numpy((lm_seq / lm_scale).reshape(t_, k, -1)).to(dev)
    labels = torch.from_numpy(data.label[idx]).to(dev)
    log = {"critic_loss": [], "gen_loss": [], "s2d_loss": []}
    run = BaselineRun("mo3dgan", asdict(config), {"gen": model.gen, "critic": model.critic, "s2d": model.s2d}, g, log,
                      state_path=state_path, metrics_path=metrics_path, checkpoint_every=checkpoint_every,
                      resume=resume, progress=progress)

    with run:
        # 1. WGAN-GP on landmark sequences (constant LR, as WGAN-GP)
        opt_g = torch.optim.Adam(model.gen.parameters(), lr=config.gan_lr, betas=(0.5, 0.9))
        opt_c = torch.optim.Adam(model.critic.parameters(), lr=config.gan_lr, betas=(0.5, 0.9))
        bs = min(config.gan_batch, t_)
        model.gen.train(); model.critic.train()
        for step in run.stage("wgan-gp", config.gan_steps, [opt_g, opt_c]):
            for _ in range(config.critic_steps):
                sel = torch.randint(0, t_, (bs,), generator=g).to(dev)
                real, oh = real_all[sel], model._onehot(labels[sel])
                z = torch.randn(bs, config.noise_dim, generator=g).to(dev)
                with torch.no_grad():
                    fake = model.gen(z, oh)
                c_loss = (model.critic(fake, oh).mean() - model.critic(real, oh).mean()
                          + config.gp_weight * _gradient_penalty(model.critic, real, fake, oh, g))
                opt_c.zero_grad(set_to_none=True); c_loss.backward(); opt_c.step()
            sel = torch.randint(0, t_, (bs,), generator=g).to(dev)
            oh = model._onehot(labels[sel])
            z = torch.randn(bs, config.noise_dim, generator=g).to(dev)
            g_loss = -model.critic(model.gen(z, oh), oh).mean()
            opt_g.zero_grad(set_to_none=True); g_loss.backward(); opt_g.step()
            run.log(step, float(g_loss.detach()), "gen_loss", extra={"critic_loss": float(c_loss.detach())})

        # 2. sparse-to-dense decoder on ground-truth frames
        frames = torch.from_numpy((d / scale).reshape(t_ * k, -1, 3)).to(dev)
        lm_frames = real_all.reshape(t_ * k, -1)
        neu = torch.from_numpy((neutral - neutral_mean) / neutral_scale).to(dev)
        owner = torch.arange(t_, device=dev).repeat_interleave(k)
        opt = torch.optim.Adam(model.s2d.parameters(), lr=config.s2d_lr)
        model.s2d.train()
        for step in run.stage("sparse-to-dense", config.s2d_steps, [opt], lr=cosine_lr(config.s2d_lr, config.s2d_steps)):
            sel = torch.randint(0, frames.shape[0], (min(config.s2d_batch, frames.shape[0]),), generator=g).to(dev)
            loss = (model.s2d(lm_frames[sel], neu[owner[sel]]) - frames[sel]).abs().mean()
            opt.zero_grad(set_to_none=True); loss.backward(); opt.step()
            run.log(step, float(loss.detach()), "s2d_loss")
    model.gen.eval(); model.critic.eval(); model.s2d.eval()
    model.log = log
    return model
