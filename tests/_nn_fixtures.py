"""Tiny meshes and datasets for the nn/train tests (real Template + PreparedDataset, small sizes)."""
from __future__ import annotations

import numpy as np


def grid_mesh(n: int = 12, size: float = 0.1):
    """A flat-ish n x n vertex grid (metres), triangulated. -> vertices [n*n,3], faces [F,3]."""
    ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    x = ii.ravel() / (n - 1) * size
    y = jj.ravel() / (n - 1) * size
    z = 0.02 * np.sin(3 * x / size) * np.cos(2 * y / size)
    v = np.stack([x, y, z], 1).astype(np.float32)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            f += [[a, b, d], [a, d, c]]
    return v, np.asarray(f, dtype=np.int64)


def open_grid(nx=12, ny=10, width=0.15):
    """Open, counter-clockwise (seen from +z) triangulated grid centred at 0: float32 [nx*ny,3]
    metres, int64 faces [F,3]."""
    xs, ys = np.meshgrid(np.linspace(-width / 2, width / 2, nx), np.linspace(-width / 2, width / 2, ny))
    v = np.stack([xs.ravel(), ys.ravel(), 0.02 * np.cos(12 * xs.ravel()) * np.cos(12 * ys.ravel())], 1)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v.astype(np.float32), f.astype(np.int64)


def tiny_template(n: int = 12, factors=(4, 4)):
    from animateme.mesh.template import Template

    v, f = grid_mesh(n)
    return Template.build(v, f, factors=factors, spiral_length=9)


def tiny_dataset(n: int = 12, subjects: int = 3, classes: int = 3, frames: int = 8, seed: int = 0,
                 factors=(4, 4)):
    """PreparedDataset with `subjects` x `classes` smooth synthetic animations; the last subject is test."""
    from animateme.data.prepare import PrepareConfig, PreparedDataset

    rng = np.random.default_rng(seed)
    tpl = tiny_template(n, factors)
    v = tpl.vertices
    N = v.shape[0]
    x, y = v[:, 0] / v[:, 0].max(), v[:, 1] / v[:, 1].max()
    modes = np.stack([
        np.stack([0 * x, 0 * x, np.exp(-((x - 0.3) ** 2 + (y - 0.5) ** 2) / 0.05)], 1),
        np.stack([0.5 * np.sin(np.pi * x), 0 * x, 0 * x], 1),
        np.stack([0 * x, np.cos(np.pi * y) * x, 0.3 * x * y], 1),
    ])[:classes] * 0.01  # metres
    A = subjects * classes
    neutral = np.zeros((A, N, 3), np.float32)
    defs = np.zeros((A, frames, N, 3), np.float32)
    prog = np.zeros((A, frames), np.float32)
    label = np.zeros(A, np.int64)
    subj = np.zeros(A, np.int64)
    p = np.sin(np.linspace(0, np.pi / 2, frames)).astype(np.float32)
    for s in range(subjects):
        shape = 0.004 * rng.standard_normal((1, 3)) * np.stack([x, y, x * y], 1)
        amp = 1.0 + 0.3 * rng.standard_normal()
        for c in range(classes):
            a = s * classes + c
            neutral[a] = v + shape
            defs[a] = p[:, None, None] * amp * modes[c][None]
            prog[a] = p
            label[a] = c
            subj[a] = s
    names = ["bareteeth", "cheeks_in", "eyebrow", "high_smile"][:classes]
    ext = np.ones(A, np.float32)
    return PreparedDataset(template=tpl, classes=names, subjects=[f"S{s}" for s in range(subjects)],
                           neutral=neutral, deformations=defs, progression=prog, extremeness=ext,
                           label=label, subject=subj, is_test=subj == subjects - 1,
                           config=PrepareConfig(frames=frames))
