"""A tiny synthetic evaluation dataset: a public helper for tests, benchmarks and trying the
evaluation without data (like scikit-learn's ``make_*`` generators), not used by the pipeline.

``toy_eval_data()`` -> :class:`animateme.data.prepare.PreparedDataset` of a grid "face" with
three expressions (moved out of ``evaluate/data.py``, issue #14).
"""
from __future__ import annotations

import numpy as np

from ..data.prepare import PreparedDataset

__all__ = ["toy_eval_data"]


def toy_eval_data(subjects: int = 6, test_subjects: int = 2, frames: int = 10, nx: int = 10, ny: int = 10,
                  reps: int = 2, noise: float = 2e-4, seed: int = 0, with_template: bool = True,
                  factors=(2, 2)) -> PreparedDataset:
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
    return PreparedDataset.from_arrays(deformations=np.asarray(deform, np.float32), label=label, subject=subj,
                                       neutral=np.asarray(neutral, np.float32), progression=np.asarray(prog, np.float32),
                                       extremeness=ext.astype(np.float32), classes=classes,
                                       train_indices=np.flatnonzero(~is_test), test_indices=np.flatnonzero(is_test),
                                       subjects=[f"S{s}" for s in range(subjects)], faces=faces, template=template)
