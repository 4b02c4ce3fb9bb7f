"""The expression classifier of the paper's evaluation (§4.1.3): PCA + LSTM + two FC layers.

PCA is fitted on the deformation frames of the TRAINING animations (each frame [N,3] flattened
to 3N values, centred on the mean training frame; ``pca_dim`` components). An animation
[K,N,3] is encoded frame by frame to [K, pca_dim] and read by a one-layer LSTM; its last hidden
state (the "features", also used for the Fréchet distance) goes through FC -> ReLU -> FC to class
logits. Training is seeded and deterministic on CPU.

Saved as one ``.pt`` of tensors + JSON strings (``torch.load(weights_only=True)``) plus a JSON
config beside it.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..errors import AnimateMeError
from ..utils import resolve_device, write_json_atomic, save_torch_atomic, load_torch_safe

__all__ = ["ClassifierConfig", "ExpressionClassifier", "fit_pca", "train_classifier",
           "save_classifier", "load_classifier"]

FORMAT = "animateme.classifier/1"


@dataclass
class ClassifierConfig:
    pca_dim: int = 64          # PCA components (capped by the number of training frames)
    hidden: int = 128          # LSTM hidden size (= feature dimension)
    fc_hidden: int = 64        # first FC layer width
    dropout: float = 0.2       # before the first FC layer
    steps: int = 1500          # optimiser steps
    batch_size: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    noise: float = 0.05        # Gaussian noise on the (scaled) PCA codes while training
    seed: int = 0

    @classmethod
    def from_dict(cls, d: dict) -> "ClassifierConfig":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def fit_pca(frames: np.ndarray, dim: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
    """PCA of frames [F, D] (float). Returns (mean [D], components [P, D] orthonormal rows,
    scale) where scale is the std of the first component's codes (codes are divided by it)."""
    x = torch.as_tensor(np.asarray(frames, dtype=np.float32))
    if x.ndim != 2 or x.shape[0] < 2:
        raise AnimateMeError(f"training frames: expected [F>=2, D], found {list(x.shape)}")
    mean = x.mean(0)
    xc = x - mean
    p = int(min(dim, x.shape[0] - 1, x.shape[1]))
    if x.numel() <= 4_000_000 or min(x.shape) <= p + 16:
        _, s, vh = torch.linalg.svd(xc.double(), full_matrices=False)
        comps = vh[:p].float()
        s = s[:p].float()
    else:
        g = torch.Generator().manual_seed(seed)
        state = torch.random.get_rng_state()
        torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=g)))
        try:
            _, s, v = torch.svd_lowrank(xc, q=min(p + 16, min(x.shape)), niter=6)
        finally:
            torch.random.set_rng_state(state)
        comps = v[:, :p].T.contiguous()
        s = s[:p]
    # deterministic sign: largest-magnitude entry of each component positive
    idx = comps.abs().argmax(dim=1)
    signs = torch.sign(comps[torch.arange(p), idx])
    signs[signs == 0] = 1
    comps = comps * signs[:, None]
    scale = float(s[0] / math.sqrt(max(x.shape[0] - 1, 1))) if p else 1.0
    return mean.numpy(), comps.numpy(), max(scale, 1e-12)


class ExpressionClassifier(nn.Module):
    """PCA (fixed buffers) + LSTM + FC/ReLU/FC.

    forward(deformations [B,K,N,3] metres) -> logits [B,C]; features(...) -> [B, hidden].
    """

    def __init__(self, num_vertices: int, num_classes: int, config: ClassifierConfig,
                 pca_mean: np.ndarray | None = None, pca_components: np.ndarray | None = None,
                 pca_scale: float = 1.0, classes: list | None = None):
        super().__init__()
        self.config = config
        self.num_vertices = int(num_vertices)
        self.classes = list(classes) if classes is not None else [str(i) for i in range(num_classes)]
        d = 3 * self.num_vertices
        if pca_components is None:
            pca_components = np.zeros((config.pca_dim, d), dtype=np.float32)
        if pca_mean is None:
            pca_mean = np.zeros(d, dtype=np.float32)
        p = int(pca_components.shape[0])
        self.register_buffer("pca_mean", torch.as_tensor(np.asarray(pca_mean, np.float32)))
        self.register_buffer("pca_components", torch.as_tensor(np.asarray(pca_components, np.float32)))
        self.register_buffer("pca_scale", torch.tensor(float(pca_scale), dtype=torch.float32))
        self.lstm = nn.LSTM(p, config.hidden, batch_first=True)
        self.drop = nn.Dropout(config.dropout)
        self.fc1 = nn.Linear(config.hidden, config.fc_hidden)
        self.fc2 = nn.Linear(config.fc_hidden, num_classes)

    @property
    def num_classes(self) -> int:
        return self.fc2.out_features

    def encode(self, deformations: torch.Tensor) -> torch.Tensor:
        """[B,K,N,3] -> PCA codes [B,K,P] (divided by the first component's std)."""
        b, k = deformations.shape[:2]
        x = deformations.reshape(b, k, -1) - self.pca_mean
        return (x @ self.pca_components.T) / self.pca_scale

    def features_from_codes(self, codes: torch.Tensor) -> torch.Tensor:
        _, (h, _) = self.lstm(codes)
        return h[-1]

    def logits_from_codes(self, codes: torch.Tensor) -> torch.Tensor:
        f = self.features_from_codes(codes)
        return self.fc2(torch.relu(self.fc1(self.drop(f))))

    def features(self, deformations: torch.Tensor) -> torch.Tensor:
        """LSTM last hidden state [B, hidden] (the feature space of the Fréchet distance)."""
        return self.features_from_codes(self.encode(deformations))

    def forward(self, deformations: torch.Tensor) -> torch.Tensor:
        return self.logits_from_codes(self.encode(deformations))

    @torch.no_grad()
    def predict(self, deformations, batch_size: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """Numpy in, numpy out: deformations [B,K,N,3] metres -> (labels int64 [B],
        features float32 [B, hidden])."""
        was = self.training
        self.eval()
        dev = self.pca_mean.device
        arr = np.asarray(deformations, dtype=np.float32)
        if arr.ndim == 3:
            arr = arr[None]
        if arr.ndim != 4 or arr.shape[2] != self.num_vertices or arr.shape[3] != 3:
            raise AnimateMeError(f"animations: expected [B,K,{self.num_vertices},3], found {list(arr.shape)}")
        labels, feats = [], []
        for i in range(0, arr.shape[0], batch_size):
            x = torch.from_numpy(arr[i:i + batch_size]).to(dev)
            codes = self.encode(x)
            f = self.features_from_codes(codes)
            logits = self.fc2(torch.relu(self.fc1(f)))
            labels.append(logits.argmax(1).cpu().numpy())
            feats.append(f.cpu().numpy())
        self.train(was)
        if not labels:
            return np.zeros(0, np.int64), np.zeros((0, self.config.hidden), np.float32)
        return np.concatenate(labels).astype(np.int64), np.concatenate(feats).astype(np.float32)


def train_classifier(deformations, labels, train_indices, classes: list | None = None,
                     config: ClassifierConfig | None = None, device=None,
                     progress=None) -> ExpressionClassifier:
    """Fit PCA on the training animations' frames, then train LSTM + FC on them (cross-entropy).

    deformations: [A,K,N,3] metres; labels: int [A]; train_indices: int [T] (only these are used).
    ``progress(step, total)`` is called now and then if given. Returns the model in eval mode on CPU.
    """
    config = config or ClassifierConfig()
    d = np.asarray(deformations, dtype=np.float32)
    y = np.asarray(labels, dtype=np.int64)
    idx = np.asarray(train_indices, dtype=np.int64)
    if idx.size < 2:
        raise AnimateMeError(f"train_indices: expected at least 2 training animations, found {idx.size}")
    a, k, n, _ = d.shape
    num_classes = len(classes) if classes is not None else int(y.max()) + 1
    classes = list(classes) if classes is not None else [str(i) for i in range(num_classes)]
    train = d[idx]
    mean, comps, scale = fit_pca(train.reshape(-1, n * 3), config.pca_dim, seed=config.seed)
    torch.manual_seed(config.seed)
    model = ExpressionClassifier(n, num_classes, config, mean, comps, scale, classes)
    dev = resolve_device(device)
    model.to(dev)
    with torch.no_grad():
        codes = model.encode(torch.from_numpy(train).to(dev))  # [T,K,P]
    yt = torch.from_numpy(y[idx]).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(config.steps, 1), eta_min=config.lr * 0.05)
    g = torch.Generator(device="cpu").manual_seed(config.seed)
    model.train()
    bs = min(config.batch_size, codes.shape[0])
    for step in range(config.steps):
        sel = torch.randperm(codes.shape[0], generator=g)[:bs].to(dev)
        c = codes[sel]
        if config.noise > 0:
            c = c + config.noise * torch.randn(c.shape, generator=g).to(dev)
        loss = nn.functional.cross_entropy(model.logits_from_codes(c), yt[sel])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if progress is not None and (step % 50 == 0 or step == config.steps - 1):
            progress(step + 1, config.steps)
    model.eval()
    return model.cpu()


def save_classifier(model: ExpressionClassifier, path) -> Path:
    """Write ``path`` (.pt: tensors + JSON strings) and ``path`` with suffix .json (the config)."""
    path = Path(path)
    blob = {
        "format": FORMAT,
        "config": json.dumps(asdict(model.config)),
        "meta": json.dumps({"num_vertices": model.num_vertices, "num_classes": model.num_classes,
                            "classes": model.classes, "pca_dim": int(model.pca_components.shape[0])}),
    }
    for name, t in model.state_dict().items():
        blob[f"state/{name}"] = t.detach().cpu().clone()
    save_torch_atomic(path, blob)
    write_json_atomic(path.with_suffix(".json"), {
        "format": FORMAT, "config": asdict(model.config), "classes": model.classes,
        "num_vertices": model.num_vertices, "pca_dim": int(model.pca_components.shape[0])})
    return path


def load_classifier(path, device=None) -> ExpressionClassifier:
    """Load a classifier written by :func:`save_classifier` (``weights_only=True``)."""
    blob = load_torch_safe(path, "a classifier .pt file", (FORMAT,))
    config = ClassifierConfig.from_dict(json.loads(blob["config"]))
    meta = json.loads(blob["meta"])
    state = {k[len("state/"):]: v for k, v in blob.items() if k.startswith("state/")}
    model = ExpressionClassifier(meta["num_vertices"], meta["num_classes"], config,
                                 state["pca_mean"].numpy(), state["pca_components"].numpy(),
                                 float(state["pca_scale"]), meta["classes"])
    model.load_state_dict(state)
    model.eval()
    return model.to(resolve_device(device))
