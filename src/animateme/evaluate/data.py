"""The plain-array view of a prepared dataset that evaluation and the baselines work on.

:class:`EvalData` holds the same fields as :class:`animateme.data.prepare.PreparedDataset` and
shares its methods (``data.prepare.AnimationArrays``)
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
from ..data.prepare import AnimationArrays
from ..expression import class_signal

__all__ = ["EvalData", "as_eval_data", "load_eval_data"]


@dataclass
class EvalData(AnimationArrays):
    """Animations of a prepared dataset as plain arrays: the evaluation's view of a
    :class:`~animateme.data.prepare.PreparedDataset` (same field names; sizes, names and
    ``expression_signal`` are the one implementation both share, ``AnimationArrays``). What it adds:
    a template may be absent (``faces`` then), the index sets are given (the training-subject
    view of the report overlaps them), and the landmarks of the MO3DGAN baseline.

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
