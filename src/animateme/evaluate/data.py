"""The plain-array view of a prepared dataset that evaluation and the baselines work on.

:class:`EvalData` holds the same fields as :class:`animateme.data.prepare.PreparedDataset`
(deformations [A,K,N,3] metres, label [A], subject [A], neutral [A,N,3], progression [A,K],
extremeness [A], classes, train/test indices, template), so a PreparedDataset — or anything with
those attributes — converts with :func:`as_eval_data`, and tests can build one from arrays.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import AnimateMeError
from ..expression import class_signal, dataset_signal

__all__ = ["EvalData", "as_eval_data", "load_eval_data"]


@dataclass
class EvalData:
    """Animations of a prepared dataset as plain arrays.

    deformations: float32 [A,K,N,3] (metres, d_k = x_k - x_0); label: int64 [A] (index into
    ``classes``); subject: int64 [A]; neutral: float32 [A,N,3] (metres); progression: float32
    [A,K] in [0,1]; extremeness: float32 [A] (global, max 1 per class); classes: list[str];
    train_indices / test_indices: int64 [*]; subjects: list[str] (names); faces: int64 [F,3];
    template: an ``animateme.mesh.template.Template`` (needed by the spiral baselines) or None;
    landmarks: int64 [L] vertex indices or None.
    """

    deformations: np.ndarray
    label: np.ndarray
    subject: np.ndarray
    neutral: np.ndarray
    progression: np.ndarray
    extremeness: np.ndarray
    classes: list
    train_indices: np.ndarray
    test_indices: np.ndarray
    subjects: list = field(default_factory=list)
    faces: np.ndarray | None = None
    template: Any = None
    landmarks: np.ndarray | None = None

    def __post_init__(self):
        self.deformations = np.asarray(self.deformations, dtype=np.float32)
        if self.deformations.ndim != 4 or self.deformations.shape[-1] != 3:
            raise AnimateMeError(f"deformations: expected [A,K,N,3], found shape {list(self.deformations.shape)}")
        a, k, n, _ = self.deformations.shape
        self.label = np.asarray(self.label, dtype=np.int64).reshape(-1)
        self.subject = np.asarray(self.subject, dtype=np.int64).reshape(-1)
        self.neutral = np.asarray(self.neutral, dtype=np.float32)
        self.progression = np.asarray(self.progression, dtype=np.float32)
        self.extremeness = np.asarray(self.extremeness, dtype=np.float32).reshape(-1)
        self.classes = [str(c) for c in self.classes]
        self.train_indices = np.asarray(self.train_indices, dtype=np.int64).reshape(-1)
        self.test_indices = np.asarray(self.test_indices, dtype=np.int64).reshape(-1)
        if not self.subjects:
            self.subjects = [str(s) for s in range(int(self.subject.max(initial=-1)) + 1)]
        self.subjects = [str(s) for s in self.subjects]
        for name, arr, shape in (("label", self.label, (a,)), ("subject", self.subject, (a,)),
                                 ("neutral", self.neutral, (a, n, 3)), ("progression", self.progression, (a, k)),
                                 ("extremeness", self.extremeness, (a,))):
            if arr.shape != shape:
                raise AnimateMeError(f"{name}: expected shape {list(shape)}, found {list(arr.shape)}")
        if a and (self.label.min() < 0 or self.label.max() >= len(self.classes)):
            raise AnimateMeError(f"label: expected values in [0, {len(self.classes)}), "
                                 f"found [{self.label.min()}, {self.label.max()}]")
        for name, idx in (("train_indices", self.train_indices), ("test_indices", self.test_indices)):
            if idx.size and (idx.min() < 0 or idx.max() >= a):
                raise AnimateMeError(f"{name}: expected indices in [0, {a}), found [{idx.min()}, {idx.max()}]")
        if self.faces is None and self.template is not None:
            self.faces = np.asarray(self.template.faces, dtype=np.int64)
        if self.faces is not None:
            self.faces = np.asarray(self.faces, dtype=np.int64)
        if self.landmarks is not None:
            self.landmarks = np.asarray(self.landmarks, dtype=np.int64).reshape(-1)

    @property
    def num_frames(self) -> int:
        return int(self.deformations.shape[1])

    @property
    def num_vertices(self) -> int:
        return int(self.deformations.shape[2])

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    def expression_signal(self, scaling: str = "global") -> np.ndarray:
        """float32 [A,K,M]: onehot(class) * progression * extremeness ("global") or without the
        extremeness ("local"), as in the paper's e_i."""
        return dataset_signal(self.label, self.progression, self.extremeness, self.num_classes, scaling)

    def signal_for(self, label: int, progression, intensity: float) -> np.ndarray:
        """float32 [K,M]: the expression signal for one requested animation."""
        return class_signal(label, progression, intensity, self.num_classes)

    def to_prepared(self):
        """A :class:`animateme.data.prepare.PreparedDataset` with these arrays (needs a template)."""
        from ..data.prepare import PrepareConfig, PreparedDataset

        if self.template is None:
            raise AnimateMeError("template: expected a Template to build a PreparedDataset, found None")
        is_test = np.zeros(self.label.shape[0], bool)
        is_test[self.test_indices] = True
        return PreparedDataset(template=self.template, classes=list(self.classes), subjects=list(self.subjects),
                               neutral=self.neutral, deformations=self.deformations, progression=self.progression,
                               extremeness=self.extremeness, label=self.label, subject=self.subject, is_test=is_test,
                               config=PrepareConfig(frames=self.num_frames))


def as_eval_data(obj) -> EvalData:
    """An :class:`EvalData` from a PreparedDataset (or any object with its fields), a path to one,
    or an EvalData (returned as is)."""
    if isinstance(obj, EvalData):
        return obj
    if isinstance(obj, (str, Path)):
        return load_eval_data(obj)
    template = getattr(obj, "template", None)
    landmarks = getattr(obj, "landmarks", None)
    if landmarks is None and template is not None:
        landmarks = getattr(template, "landmarks", None)
        if landmarks is None:
            cfg = getattr(template, "config", None) or {}
            landmarks = cfg.get("landmarks") if isinstance(cfg, dict) else None
    if landmarks is None:
        stats = getattr(obj, "stats", None)
        landmarks = stats.get("landmarks") if isinstance(stats, dict) else None
    try:
        return EvalData(
            deformations=obj.deformations, label=obj.label, subject=obj.subject, neutral=obj.neutral,
            progression=obj.progression, extremeness=obj.extremeness, classes=list(obj.classes),
            train_indices=obj.train_indices, test_indices=obj.test_indices,
            subjects=list(getattr(obj, "subjects", []) or []),
            faces=getattr(template, "faces", None) if template is not None else getattr(obj, "faces", None),
            template=template, landmarks=landmarks)
    except AttributeError as exc:
        raise AnimateMeError(f"data: expected a PreparedDataset, found {type(obj).__name__} ({exc})") from None


def load_eval_data(path) -> EvalData:
    """Load a prepared dataset file (``animateme data prepare`` output) as :class:`EvalData`."""
    path = Path(path)
    if not path.exists():
        raise AnimateMeError(f"{path}: expected a prepared dataset file, found nothing")
    try:
        from ..data.prepare import PreparedDataset
    except ImportError as exc:  # pragma: no cover - module written by another helper
        raise AnimateMeError(f"{path}: animateme.data.prepare is not available ({exc})") from None
    return as_eval_data(PreparedDataset.load(path))


def toy_eval_data(subjects: int = 6, test_subjects: int = 2, frames: int = 10, nx: int = 10, ny: int = 10,
                  reps: int = 2, noise: float = 2e-4, seed: int = 0, with_template: bool = True,
                  factors=(2, 2)) -> EvalData:
    """A tiny, fast dataset for tests and benchmarks: a ``nx*ny``-vertex grid "face" (0.15 m wide)
    and 3 expressions with distinct deformation patterns — "open" (lower part moves down),
    "brows" (upper part moves up), "smile" (lower corners move out and up).

    Each subject has its own neutral (small z bumps) and amplitude (0.6..1); each animation its own
    onset (progression ramps 0 -> 1 after it) and small per-frame noise. The last ``test_subjects``
    subjects are held out. ``with_template`` builds the mesh hierarchy (for the spiral baselines).
    """
    rng = np.random.default_rng(seed)
    w = 0.15
    xs, ys = np.meshgrid(np.linspace(-w / 2, w / 2, nx), np.linspace(-w / 2, w / 2, ny))
    x, y = xs.ravel(), ys.ravel()
    grid = np.stack([x, y, 0.02 * np.cos(12 * x) * np.cos(12 * y)], 1).astype(np.float32)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a_, b_, c_, d_ = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a_, b_, c_], 1), np.stack([a_, c_, d_], 1)]).astype(np.int64)
    n = grid.shape[0]

    def ramp(v, lo, hi):
        return np.clip((v - lo) / (hi - lo), 0, 1)

    pat = np.zeros((3, n, 3), np.float32)
    pat[0, :, 1] = -0.010 * ramp(-y, 0.0, w / 2)                       # open: lower half down
    pat[1, :, 1] = 0.008 * ramp(y, 0.01, w / 2)                        # brows: upper part up
    side = ramp(np.abs(x), 0.01, w / 2) * ramp(-y, -0.02, 0.03)
    pat[2, :, 0] = 0.008 * np.sign(x) * side                           # smile: corners out
    pat[2, :, 1] = 0.004 * side                                        #        and up
    classes = ["open", "brows", "smile"]

    neutral, deform, prog, label, subj, amp_all = [], [], [], [], [], []
    t = np.linspace(0, 1, frames)
    for s in range(subjects):
        shape = grid.copy()
        shape[:, 2] += 0.003 * np.sin(rng.uniform(2, 6) * x + rng.uniform(0, 6)) * np.cos(rng.uniform(2, 6) * y)
        shape[:, 0] *= rng.uniform(0.95, 1.05)
        amp = rng.uniform(0.6, 1.0)
        for c in range(3):
            for _ in range(reps):
                onset = rng.uniform(0.0, 0.3)
                p = ramp(t, onset, 1.0) ** rng.uniform(0.8, 1.3)
                p[0] = 0.0
                a = amp * rng.uniform(0.9, 1.1)
                d = p[:, None, None] * a * pat[c][None] + noise * rng.standard_normal((frames, n, 3))
                d[0] = 0.0
                neutral.append(shape); deform.append(d); prog.append(p); label.append(c); subj.append(s)
                amp_all.append(a)
    label = np.asarray(label)
    amp_all = np.asarray(amp_all)
    ext = np.zeros_like(amp_all)
    for c in range(3):
        ext[label == c] = amp_all[label == c] / amp_all[label == c].max()
    subj = np.asarray(subj)
    is_test = subj >= subjects - test_subjects
    template = None
    if with_template:
        from ..mesh.template import Template

        template = Template.build(grid, faces, factors=factors)
    return EvalData(deformations=np.asarray(deform, np.float32), label=label, subject=subj,
                    neutral=np.asarray(neutral, np.float32), progression=np.asarray(prog, np.float32),
                    extremeness=ext.astype(np.float32), classes=classes,
                    train_indices=np.flatnonzero(~is_test), test_indices=np.flatnonzero(is_test),
                    subjects=[f"S{s}" for s in range(subjects)], faces=faces, template=template)
