"""Shared helpers of the texture tests: the tiny synthetic face and simple deformations of it."""
from __future__ import annotations

import numpy as np


def open_mouth(tpl, amount=0.012):
    """The template with its jaw dropped: lower-lip copies and the chin moved down by ``amount``."""
    v = tpl.vertices.astype(np.float64).copy()
    w = np.clip((-0.030 - tpl.coords[:, 1]) / 0.02, 0, 1) * (np.abs(tpl.coords[:, 0]) < 0.05)
    w[tpl.slit_lower] = 1.0
    w[tpl.slit_upper] = 0.0
    v[:, 1] -= amount * w
    return v.astype(np.float32)


def raise_brows(tpl, amount=0.007):
    """Brows and lower forehead moved up (compressing the forehead vertically)."""
    v = tpl.vertices.astype(np.float64).copy()
    y = tpl.coords[:, 1]
    w = np.clip((y - 0.030) / 0.012, 0, 1) * np.clip((0.095 - y) / 0.045, 0, 1)
    v[:, 1] += amount * w
    return v.astype(np.float32)
