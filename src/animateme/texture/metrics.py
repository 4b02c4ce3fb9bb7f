"""Texture quality metrics: PSNR against ground truth per frame, and temporal flicker."""
from __future__ import annotations

import numpy as np

from ..errors import AnimateMeError

__all__ = ["texture_metrics", "psnr"]


def _as_unit(a, name: str) -> np.ndarray:
    x = np.asarray(a)
    if x.dtype == np.uint8:
        return x.astype(np.float64) / 255.0
    x = x.astype(np.float64)
    if not np.all(np.isfinite(x)):
        raise AnimateMeError(f"{name}: expected finite values, found NaN/inf")
    return x / 255.0 if x.max(initial=0) > 1.0 + 1e-6 else x


def psnr(pred, gt, mask=None) -> float:
    """PSNR (dB, data range 1) of two images [H,W,3] (uint8, or float in [0,1]); ``mask`` bool
    [H,W] restricts it to those texels. Identical images give 100 dB (capped)."""
    p, g = _as_unit(pred, "pred"), _as_unit(gt, "gt")
    d = (p - g) ** 2
    if mask is not None:
        d = d[np.asarray(mask, bool)]
    mse = float(d.mean()) if d.size else 0.0
    return 100.0 if mse <= 1e-10 else float(10.0 * np.log10(1.0 / mse))


def texture_metrics(pred, gt, mask=None) -> dict:
    """Compare a generated texture sequence with the ground truth.

    pred, gt: [K,H,W,3] uint8 (or float in [0,1]); mask: optional bool [H,W] (e.g. the texels
    used by the mesh) to which every number is restricted.
    Returns dict(psnr_per_frame: list[K] (dB), psnr: mean of those (dB), flicker: mean absolute
    frame-to-frame change of pred (intensity in [0,1], averaged over texels, channels and the
    K-1 frame pairs), flicker_gt: the same for gt, flicker_ratio: flicker / flicker_gt,
    mae: mean absolute error (in [0,1])).
    """
    p, g = _as_unit(pred, "pred"), _as_unit(gt, "gt")
    if p.ndim == 3:
        p, g = p[None], g[None] if g.ndim == 3 else g
    if p.shape != g.shape or p.ndim != 4 or p.shape[-1] != 3:
        raise AnimateMeError(f"pred/gt: expected two [K,H,W,3] arrays of one shape, found "
                             f"{list(np.shape(pred))} and {list(np.shape(gt))}")
    m = None
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != p.shape[1:3]:
            raise AnimateMeError(f"mask: expected bool [{p.shape[1]},{p.shape[2]}], found {list(m.shape)}")
        if not m.any():
            raise AnimateMeError("mask: expected some texels, found none")
    per = [psnr(p[k], g[k], m) for k in range(len(p))]

    def flick(x):
        if len(x) < 2:
            return 0.0
        d = np.abs(np.diff(x, axis=0))
        if m is not None:
            d = d[:, m]
        return float(d.mean())

    fp, fg = flick(p), flick(g)
    err = np.abs(p - g)
    if m is not None:
        err = err[:, m]
    return {"psnr_per_frame": per, "psnr": float(np.mean(per)), "flicker": fp, "flicker_gt": fg,
            "flicker_ratio": float(fp / fg) if fg > 0 else (float("inf") if fp > 0 else 1.0),
            "mae": float(err.mean())}
