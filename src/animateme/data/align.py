"""Rigid alignment of a mesh sequence to its neutral (first) frame (paper §4.1.1).

Every frame is fitted to frame 0 with a *weighted* Kabsch fit (rotation + translation, no scale,
proper rotation, det R = +1). The weights pick the vertices that move least across the sequence,
so the head pose is removed while the expression (which moves the mouth, cheeks, brows) is kept:

1. unweighted fit of every frame to frame 0;
2. per-vertex motion of the aligned sequence = RMS distance over frames from the vertex's
   position in frame 0; the ``static_fraction`` (default 30 %) least-moving vertices get weight 1,
   the rest 0;
3. refit every frame (from the raw frames) with those weights; repeat steps 2-3 until the static
   set stops changing or a refit moves no vertex by more than 20 microns, at most
   ``iterations`` times (default 10: enough to reach the noise floor of the residual head
   rotation, docs/NOTES.md "Measurements moved from code comments"). Steps 1-3 use at most 32 evenly spaced frames; the final
   weighted fit covers every frame.

Fits (centroids, covariances, SVD) are float64; frames are transformed in float32. Metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RigidFit:
    """Result of :func:`align_sequence` for one sequence of T frames and N vertices.

    ``aligned`` float32 [T,N,3] metres: ``aligned[t] = raw[t] @ rotations[t].T + translations[t]``.
    ``rotations`` float64 [T,3,3] (proper, det +1), ``translations`` float64 [T,3] metres.
    ``weights`` float64 [N] (the static-vertex weights of the last fit, sum 1).
    ``iterations``: weighted refits done (stops once the static set no longer changes).
    ``rotation_deg`` float64 [T]: angle of the rotation removed from each frame.
    ``translation_m`` float64 [T]: how far the static region's (weighted) centroid was moved.
    ``correction_m`` float64 [T]: mean vertex displacement the alignment applied to each frame.
    """

    aligned: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    weights: np.ndarray
    rotation_deg: np.ndarray
    translation_m: np.ndarray
    correction_m: np.ndarray
    iterations: int = 0


def weighted_kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Best rigid motion taking ``source`` onto ``target`` in the weighted least-squares sense.

    ``source`` [..., N, 3] (any batch shape), ``target`` [N, 3] or [..., N, 3], ``weights`` [N]
    (non-negative; None = uniform). Returns ``R`` [..., 3, 3] (det +1, no reflection) and
    ``t`` [..., 3] minimising sum_i w_i |R s_i + t - x_i|^2, i.e. ``source @ R.T + t ≈ target``.
    Only the vertices with non-zero weight are touched (cheap for sparse static sets).
    """
    src = np.asarray(source)
    tgt = np.asarray(target)
    n = src.shape[-2]
    if weights is None:
        w = np.full(n, 1.0 / n)
    else:
        w = np.asarray(weights, dtype=np.float64)
        total = w.sum()
        if not np.isfinite(total) or total <= 0:
            raise ValueError("weighted_kabsch: weights must have a positive finite sum")
        keep = np.flatnonzero(w > 0)
        if keep.size < n:
            src, tgt, w = src[..., keep, :], tgt[..., keep, :], w[keep]
        w = w / total
    src = src.astype(np.float64, copy=False)
    tgt = tgt.astype(np.float64, copy=False)
    c_src = w @ src                                   # [..., 3]
    c_tgt = w @ tgt
    a = src - c_src[..., None, :]
    b = (tgt - c_tgt[..., None, :]) * w[:, None]
    # Cross-covariance H = sum_i w_i a_i b_i^T  ->  R = V diag(1, 1, det(V U^T)) U^T
    h = np.swapaxes(a, -1, -2) @ b                    # [..., 3, 3] (BLAS)
    u, _, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, -1, -2)
    ut = np.swapaxes(u, -1, -2)
    d = np.sign(np.linalg.det(v @ ut))
    d = np.where(d == 0, 1.0, d)
    v = v.copy()
    v[..., :, 2] *= d[..., None]                      # V diag(1, 1, d)
    r = v @ ut
    t = c_tgt - np.einsum("...ij,...j->...i", r, c_src)
    return r, t


def rotation_angle_deg(rotations: np.ndarray) -> np.ndarray:
    """Angle (degrees) of each rotation matrix in ``rotations`` [..., 3, 3]."""
    tr = np.trace(rotations, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def static_weights(aligned: np.ndarray, static_fraction: float = 0.3) -> np.ndarray:
    """Weights [N] (sum 1): 1 on the ``static_fraction`` of vertices that move least, 0 elsewhere.

    Motion of a vertex = RMS over frames of its distance from its frame-0 position in ``aligned``
    [T,N,3]. At least 3 vertices always get weight (a rigid fit needs 3 non-collinear points).
    """
    aligned = np.asarray(aligned)
    n = aligned.shape[1]
    diff = aligned - aligned[:1]
    motion = np.einsum("tnd,tnd->n", diff, diff)       # T x mean square motion: same ranking
    k = int(np.clip(round(static_fraction * n), min(3, n), n))
    idx = np.argpartition(motion, k - 1)[:k] if k < n else np.arange(n)
    w = np.zeros(n, dtype=np.float64)
    w[idx] = 1.0
    return w / w.sum()


def _apply(frames: np.ndarray, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """frames [T,N,3] @ R[t].T + t[t] -> [T,N,3] (dtype of ``frames``)."""
    rt = np.swapaxes(r, -1, -2).astype(frames.dtype)
    out = frames @ rt
    out += t[:, None, :].astype(frames.dtype)
    return out


def align_sequence(frames: np.ndarray, iterations: int = 10, static_fraction: float = 0.3,
                   tolerance: float = 2e-5, max_fit_frames: int = 32) -> RigidFit:
    """Rigidly align every frame of ``frames`` [T,N,3] (metres) to frame 0; see the module doc.

    ``iterations`` = most weighted refits after the initial unweighted fit (0 = unweighted
    Kabsch only); it stops early once the static vertex set is unchanged or a refit moves no
    vertex by more than ``tolerance`` metres (default 20 microns, well under capture noise).
    The static set is estimated on at most ``max_fit_frames`` evenly spaced frames (always
    including frame 0 and the last); the final weighted fit is then done on every frame.
    Frame 0 gets the identity. Returns a :class:`RigidFit`.
    """
    raw = np.asarray(frames)
    if raw.ndim != 3 or raw.shape[-1] != 3:
        raise ValueError(f"align_sequence: expected frames [T,N,3], found {raw.shape}")
    raw = raw.astype(np.float32, copy=False) if raw.dtype != np.float64 else raw
    n_t = raw.shape[0]
    ref = raw[0]
    sub = np.unique(np.linspace(0, n_t - 1, min(n_t, max(2, int(max_fit_frames))))
                    .round().astype(np.int64))
    fit_frames = raw[sub]
    weights = None
    r, t = weighted_kabsch(fit_frames, ref, weights)
    used = 0
    aligned = _apply(fit_frames, r, t)
    for _ in range(int(iterations)):
        new = static_weights(aligned, static_fraction)
        if weights is not None and np.array_equal(new > 0, weights > 0):
            break  # the static set is stable: the fit would not change
        weights = new
        r, t = weighted_kabsch(fit_frames, ref, weights)
        previous = aligned
        aligned = _apply(fit_frames, r, t)
        used += 1
        if np.abs(aligned - previous).max() < tolerance:
            break  # converged: the refit moved no vertex by more than ``tolerance``
    if weights is None:
        weights = np.full(raw.shape[1], 1.0 / raw.shape[1])
    r, t = weighted_kabsch(raw, ref, weights)
    # frame 0 is its own reference: make it exactly the identity (the fit gives it to ~1e-16).
    r[0] = np.eye(3)
    t[0] = 0.0
    aligned = _apply(raw, r, t)
    aligned[0] = raw[0]
    centroid = weights @ raw.astype(np.float64)                  # [T,3] static centroids
    moved_centroid = np.einsum("tij,tj->ti", r, centroid) + t
    correction = np.linalg.norm(aligned - raw, axis=-1).mean(axis=-1)
    return RigidFit(
        aligned=aligned.astype(np.float32, copy=False),
        rotations=r,
        translations=t,
        weights=weights,
        rotation_deg=rotation_angle_deg(r),
        translation_m=np.linalg.norm(moved_centroid - centroid, axis=-1),
        correction_m=correction.astype(np.float64),
        iterations=used,
    )
