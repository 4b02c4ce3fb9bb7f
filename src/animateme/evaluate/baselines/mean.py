"""Mean interpolation baseline: per expression, the mean ground-truth deformation curve [K,N,3]
of the training animations of that class. Deformations are relative to the neutral, so the
generated animation of a test subject is simply that mean (added to its neutral by the caller).
Deterministic; progression and intensity are ignored. Exact when each class has one training
animation equal to the held-out one.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import AnimateMeError
from ...data.prepare import PreparedDataset, as_dataset
from .common import Baseline, blob_array, save_blob

__all__ = ["MeanBaseline", "fit_mean"]


class MeanBaseline(Baseline):
    kind = "mean"
    name = "Mean interpolation"
    stochastic = False

    def __init__(self, means: np.ndarray, counts: np.ndarray, classes: list, topology_hash: str = ""):
        self.means = np.asarray(means, dtype=np.float32)  # [C,K,N,3]
        self.counts = np.asarray(counts, dtype=np.int64)   # [C]
        self.classes = list(classes)
        self.topology_hash = topology_hash
        self.frames = int(self.means.shape[1])

    @property
    def num_vertices(self) -> int:
        return int(self.means.shape[2])

    def generate(self, neutral, label, progression, intensity, n_samples=1, seed=0) -> np.ndarray:
        """Deformations float32 [n_samples,K,N,3] (identical copies)."""
        label = int(label)
        if self.counts[label] == 0:
            raise AnimateMeError(f"label: expected a class with training animations, found {self.classes[label]!r} with none")
        return np.repeat(self.means[label][None], max(int(n_samples), 1), axis=0)

    def save(self, path) -> Path:
        meta = {"classes": self.classes, "frames": self.frames, "num_vertices": self.num_vertices,
                "topology_hash": self.topology_hash}
        return save_blob(path, self.kind, {}, meta, arrays={"means": self.means, "counts": self.counts})

    @classmethod
    def from_blob(cls, blob: dict, device=None) -> "MeanBaseline":
        meta = blob["meta"]
        return cls(blob_array(blob, "means"), blob_array(blob, "counts"), meta["classes"],
                   meta.get("topology_hash", ""))


def fit_mean(data, config=None, device=None, progress=None) -> MeanBaseline:
    """Per-class mean of the training deformations."""
    data: PreparedDataset = as_dataset(data)
    c = data.num_classes
    k, n = data.num_frames, data.num_vertices
    sums = np.zeros((c, k, n, 3), np.float64)
    counts = np.zeros(c, np.int64)
    for i in data.train_indices:
        sums[data.label[i]] += data.deformations[i]
        counts[data.label[i]] += 1
    means = (sums / np.maximum(counts, 1)[:, None, None, None]).astype(np.float32)
    thash = getattr(data.template, "topology_hash", "") if data.template is not None else ""
    if progress:
        progress("mean", 1, 1)
    return MeanBaseline(means, counts, data.classes, thash)
