"""Texture quality metrics: PSNR against ground truth per frame, and temporal flicker.

:func:`texture_metrics` compares one sequence; :func:`texture_scores` a set of sequences (the
held-out animations: PSNR mean ± std over animations and per frame, flicker vs the ground
truth's, PSNR on the dynamic texels, change correlation), as used by the evaluation report and
``benchmarks/bench_texture.py``."""
from __future__ import annotations

import numpy as np

from ..errors import AnimateMeError

__all__ = ["texture_metrics", "texture_scores", "psnr", "CHANGE_THRESHOLD"]

# a texel is "dynamic" where the ground truth apex differs from its neutral by more than this (8-bit levels)
CHANGE_THRESHOLD = 8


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


def texture_scores(pred, gt, mask=None, change_threshold: float = CHANGE_THRESHOLD,
                   skip_first: bool = False) -> dict:
    """Scores of generated texture animations against the ground truth.

    pred: uint8 [A,S,K,H,W,3] (S samples per animation) or [A,K,H,W,3]; gt: [A,K,H,W,3]; mask:
    optional bool [H,W] (e.g. the texels the mesh uses) to which every number is restricted.
    Returns dict(psnr {mean, std} over the A*S generated animations of their mean PSNR over frames
    (dB); psnr_per_frame [K] (mean over animations); psnr_late: frames K/2..K-1; psnr_dynamic:
    PSNR of the last frame on the texels where the ground truth's last frame differs from its
    first by > ``change_threshold`` levels (None if no animation has >= 4 such texels);
    change_corr: cosine of (last - first frame) with the ground truth's on those texels; flicker,
    flicker_gt (mean absolute frame-to-frame change, in [0,1]), flicker_ratio = flicker /
    flicker_gt; animations = A*S). ``skip_first``: the per-animation PSNR (and ``psnr``) averages
    frames 1..K-1 only (frame 0 is the given neutral, not generated); ``psnr_per_frame`` keeps all.
    """
    g = np.asarray(gt)
    p = np.asarray(pred)
    if p.ndim == g.ndim:
        p = p[:, None]
    if g.ndim != 5 or p.ndim != 6 or p.shape[0] != g.shape[0] or p.shape[2:] != g.shape[1:]:
        raise AnimateMeError(f"pred/gt: expected [A,S,K,H,W,3] (or [A,K,H,W,3]) and [A,K,H,W,3], found "
                             f"{list(np.shape(pred))} and {list(np.shape(gt))}")
    used = None if mask is None else np.asarray(mask, bool)
    K = g.shape[1]
    per, anim, dyn, fl, flg, cc = [], [], [], [], [], []
    for a in range(len(g)):
        gd = g[a, -1].astype(np.float64) - g[a, 0]
        change = np.abs(gd).max(-1) > change_threshold
        if used is not None:
            change &= used
        for s in range(p.shape[1]):
            m = texture_metrics(p[a, s], g[a], mask=used)
            per.append(m["psnr_per_frame"])
            pf = m["psnr_per_frame"][1:] if skip_first and K > 1 else m["psnr_per_frame"]
            anim.append(float(np.mean(pf)))
            fl.append(m["flicker"])
            flg.append(m["flicker_gt"])
            if change.sum() >= 4:
                dyn.append(texture_metrics(p[a, s, -1:], g[a, -1:], mask=change)["psnr"])
                pd = p[a, s, -1].astype(np.float64) - p[a, s, 0]
                x, y = pd[change].ravel(), gd[change].ravel()
                cc.append(float(x @ y / (np.linalg.norm(x) * np.linalg.norm(y) + 1e-9)))
    per = np.asarray(per)
    f, fg = float(np.mean(fl)), float(np.mean(flg))
    return {"psnr": {"mean": float(np.mean(anim)), "std": float(np.std(anim))},
            "psnr_per_frame": [float(x) for x in per.mean(0)],
            "psnr_late": float(per[:, K // 2:].mean()),
            "psnr_dynamic": float(np.mean(dyn)) if dyn else None,
            "change_corr": float(np.mean(cc)) if cc else None,
            "flicker": f, "flicker_gt": fg,
            "flicker_ratio": f / fg if fg > 0 else (None if f > 0 else 1.0),
            "animations": int(len(anim))}
