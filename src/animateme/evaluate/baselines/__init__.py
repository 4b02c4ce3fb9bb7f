"""Baselines of the paper's comparison (issue 7), trained on the same prepared data and split:

- ``lstm``: spiral autoencoder + LSTM over the expression signal (Potamias et al. 2020), deterministic;
- ``mo3dgan``: conditional WGAN-GP on landmark sequences + sparse-to-dense spiral decoder
  (Otberdout et al. 2022), stochastic;
- ``mean``: per-class mean training deformation curve, deterministic.

``train_baseline(kind, data, out_dir)`` writes ``out_dir/baseline.pt`` (weights-only loadable) and
``out_dir/baseline.json``; ``load_baseline(path)`` returns an object whose ``generate(neutral [N,3],
label, progression [K], intensity, n_samples, seed) -> float32 [S,K,N,3]`` deformations (metres).
"""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from ...errors import AnimateMeError
from ...utils import write_json_atomic
from .common import Baseline, load_blob
from .lstm import LSTMBaseline, LSTMConfig, train_lstm
from .mean import MeanBaseline, fit_mean
from .mo3dgan import MO3DGANBaseline, MO3DGANConfig, train_mo3dgan

KINDS = ("lstm", "mo3dgan", "mean")
STATE_FILE = "baseline_state.pt"   # the resumable training state of an lstm / mo3dgan run

__all__ = ["KINDS", "Baseline", "train_baseline", "load_baseline", "LSTMBaseline", "LSTMConfig", "train_lstm",
           "MO3DGANBaseline", "MO3DGANConfig", "train_mo3dgan", "MeanBaseline", "fit_mean", "make_config"]


def make_config(kind: str, steps: int | None = None, seed: int = 0, **overrides):
    """The config dataclass of ``kind``; ``steps`` sets every training stage's step count."""
    if kind == "lstm":
        cfg = LSTMConfig(seed=seed)
        if steps is not None:
            cfg.ae_steps = cfg.lstm_steps = int(steps)
    elif kind == "mo3dgan":
        cfg = MO3DGANConfig(seed=seed)
        if steps is not None:
            cfg.gan_steps = cfg.s2d_steps = int(steps)
    elif kind == "mean":
        return None
    else:
        raise AnimateMeError(f"baseline: expected one of {', '.join(KINDS)}, found {kind!r}")
    for k, v in overrides.items():
        if not hasattr(cfg, k):
            raise AnimateMeError(f"{kind} config: expected a field of {type(cfg).__name__}, found {k!r}")
        setattr(cfg, k, v)
    return cfg


def train_baseline(kind: str, data, out_dir, steps: int | None = None, seed: int = 0, device=None,
                   progress=None, config=None, *, checkpoint_every: int = 0, resume: bool = False, **kwargs) -> Path:
    """Train baseline ``kind`` on ``data`` (a PreparedDataset or a path to one) and write
    ``out_dir/baseline.pt`` + ``out_dir/baseline.json``. Returns the checkpoint path.

    The lstm and mo3dgan runs log to ``out_dir/metrics.csv`` (step, stage, loss, lr, time,
    critic_loss) and keep a training state ``out_dir/baseline_state.pt`` every
    ``checkpoint_every`` steps (0: only on Ctrl-C / SIGTERM, which save it and raise
    ``training.TrainingInterrupted``); ``resume=True`` continues from it bit for bit (same config).
    The state is removed once ``baseline.pt`` is written."""
    from ...data.prepare import as_dataset
    from ...utils import check_number

    if kind not in KINDS:
        raise AnimateMeError(f"baseline: expected one of {', '.join(KINDS)}, found {kind!r}")
    check_number(checkpoint_every, "checkpoint-every", 0, None, integer=True)
    data = as_dataset(data)
    cfg = config if config is not None else make_config(kind, steps, seed)
    out_dir = Path(out_dir)
    state = out_dir / STATE_FILE
    if kind != "mean":
        if resume and not state.is_file():
            raise AnimateMeError(f"{state}: expected a {kind} training state to resume (from an interrupted "
                                 "`baseline train`), found none")
        out_dir.mkdir(parents=True, exist_ok=True)
        kwargs.update(state_path=state, metrics_path=out_dir / "metrics.csv", checkpoint_every=checkpoint_every,
                      resume=resume)
    trainer = {"lstm": train_lstm, "mo3dgan": train_mo3dgan, "mean": fit_mean}[kind]
    model = trainer(data, cfg, device=device, progress=progress, **kwargs)
    path = model.save(out_dir / "baseline.pt")
    write_json_atomic(out_dir / "baseline.json", {
        "kind": kind, "config": (asdict(cfg) if cfg is not None else {}), "classes": data.classes,
        "frames": data.num_frames, "num_vertices": data.num_vertices,
        "train_animations": int(data.train_indices.size), "log": getattr(model, "log", {})})
    if state.is_file():
        state.unlink()
    return path


def load_baseline(path, device=None) -> Baseline:
    """Load any baseline checkpoint written by :func:`train_baseline` (``weights_only=True``)."""
    path = Path(path)
    if path.is_dir():
        path = path / "baseline.pt"
    blob = load_blob(path)
    cls = {"lstm": LSTMBaseline, "mo3dgan": MO3DGANBaseline, "mean": MeanBaseline}.get(blob.get("kind"))
    if cls is None:
        raise AnimateMeError(f"{path}: expected baseline kind in {', '.join(KINDS)}, found {blob.get('kind')!r}")
    try:
        return cls.from_blob(blob, device=device)
    except (KeyError, RuntimeError) as exc:
        raise AnimateMeError(f"{path}: expected a complete {blob.get('kind')} checkpoint, found {exc}") from None
