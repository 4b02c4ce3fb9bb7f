"""Evaluation metrics on expression animations (all inputs in metres, all outputs in millimetres).

Shapes: an animation is ``[K, N, 3]`` (frames, vertices, xyz) of deformations from the neutral
(d_k = x_k - x_0); a set of S samples is ``[S, K, N, 3]``. Because generated and ground-truth
animations of one test item share the same neutral, distances between deformations equal
distances between the meshes themselves.

- :func:`per_frame_error` — mean Euclidean vertex distance per frame (the paper's specificity,
  §4.1.3, and its per-frame curve, Fig. 4).
- :func:`per_vertex_error` — per-vertex distance of one frame (the heat maps, Fig. 5).
- :func:`diversity` — mean pairwise distance between samples of one subject + expression.
- :func:`mean_acceleration` — temporal smoothness (mean vertex acceleration, mm / frame²).
- :func:`frechet_distance` — between two sets of feature vectors (classifier LSTM features).
- :func:`confusion_matrix`, :func:`accuracy`.
- :func:`geometric_median` — per vertex and frame, the point that minimises the mean Euclidean
  distance to a set of animations (what a face-blind constant guess should be under specificity,
  as the class mean is under squared error).
"""
from __future__ import annotations

import numpy as np
import torch

from ..errors import AnimateMeError

MM = 1000.0  # metres -> millimetres

__all__ = [
    "MM",
    "per_frame_error",
    "per_vertex_error",
    "diversity",
    "mean_acceleration",
    "frechet_distance",
    "confusion_matrix",
    "accuracy",
    "mean_std",
    "geometric_median",
]


def _as_samples(x, name: str) -> torch.Tensor:
    """float32 torch view [S,K,N,3] (the metrics run in torch: float32 element-wise work, float64 sums)."""
    a = torch.as_tensor(np.asarray(x, dtype=np.float32))
    if a.dim() == 3:
        a = a[None]
    if a.dim() != 4 or a.shape[-1] != 3:
        raise AnimateMeError(f"{name}: expected [S,K,N,3] or [K,N,3], found shape {list(np.shape(x))}")
    return a


def _gt(ground_truth, g: torch.Tensor) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(ground_truth, dtype=np.float32))
    if tuple(t.shape) != tuple(g.shape[1:]):
        raise AnimateMeError(f"ground_truth: expected shape {list(g.shape[1:])}, found {list(t.shape)}")
    return t


def _dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Euclidean distance over the last axis (xyz)."""
    return torch.linalg.vector_norm(a - b, dim=-1)


def per_frame_error(generated, ground_truth) -> np.ndarray:
    """Mean Euclidean vertex distance per frame, in mm.

    generated: [S,K,N,3] or [K,N,3] metres; ground_truth: [K,N,3] metres.
    Returns float64 [S,K] (mm): ``mean_n || g[s,k,n] - gt[k,n] ||``.
    """
    g = _as_samples(generated, "generated")
    t = _gt(ground_truth, g)
    return _dist(g, t[None]).double().mean(-1).numpy() * MM


def per_vertex_error(generated, ground_truth, frame: int = -1) -> np.ndarray:
    """Per-vertex Euclidean distance at one frame (default the last), mm, averaged over samples.

    generated: [S,K,N,3] or [K,N,3]; ground_truth: [K,N,3]. Returns float64 [N] (mm).
    """
    g = _as_samples(generated, "generated")
    t = _gt(ground_truth, g)
    return _dist(g[:, frame], t[None, frame]).double().mean(0).numpy() * MM


def diversity(samples, max_pairs: int | None = 128, seed: int = 0) -> float:
    """Mean pairwise distance between samples of one subject + expression, mm.

    samples: [S,K,N,3] metres. For each pair (i < j) the mean over frames and vertices of the
    Euclidean vertex distance; averaged over the S(S-1)/2 pairs — or, when there are more than
    ``max_pairs``, over ``max_pairs`` distinct pairs drawn with a fixed ``seed`` (an unbiased
    estimate; S=50 has 1225 pairs). 0 for S < 2.
    """
    a = _as_samples(samples, "samples")
    s = a.shape[0]
    if s < 2:
        return 0.0
    ii, jj = np.triu_indices(s, k=1)
    if max_pairs is not None and ii.size > max_pairs:
        pick = np.sort(np.random.default_rng(seed).choice(ii.size, size=int(max_pairs), replace=False))
        ii, jj = ii[pick], jj[pick]
    total = 0.0
    for i in np.unique(ii):
        js = torch.as_tensor(jj[ii == i])
        total += float(_dist(a[js], a[int(i)][None]).double().mean(dim=(1, 2)).sum())
    return total / ii.size * MM


def mean_acceleration(animations) -> float:
    """Temporal smoothness: mean vertex acceleration magnitude, mm / frame².

    animations: [S,K,N,3] or [K,N,3] metres (K >= 3). ``mean || x[k+1] - 2 x[k] + x[k-1] ||``
    over samples, interior frames and vertices. Compare against the ground truth's value.
    """
    a = _as_samples(animations, "animations")
    if a.shape[1] < 3:
        return 0.0
    acc = a[:, 2:] - 2.0 * a[:, 1:-1] + a[:, :-2]
    return float(torch.linalg.vector_norm(acc, dim=-1).double().mean()) * MM


def frechet_distance(features_a, features_b) -> float:
    """Fréchet distance between Gaussians fitted to two feature sets.

    features_a: [n_a, D], features_b: [n_b, D] (n >= 2 each). Returns
    ``|mu_a - mu_b|² + tr(C_a + C_b - 2 (C_a C_b)^{1/2})`` (units of the features, squared).
    The matrix square root's trace is taken from the eigenvalues of C_a^{1/2} C_b C_a^{1/2}
    (symmetric PSD), so singular covariances (fewer samples than dimensions) are fine.
    """
    a = np.asarray(features_a, dtype=np.float64)
    b = np.asarray(features_b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise AnimateMeError(f"features: expected [n,D] and [m,D], found {list(a.shape)} and {list(b.shape)}")
    if a.shape[0] < 2 or b.shape[0] < 2:
        raise AnimateMeError(f"features: expected at least 2 rows each, found {a.shape[0]} and {b.shape[0]}")
    mu_a, mu_b = a.mean(0), b.mean(0)
    ca = np.atleast_2d(np.cov(a, rowvar=False))
    cb = np.atleast_2d(np.cov(b, rowvar=False))
    # tr (C_a C_b)^{1/2} = sum sqrt(eig(C_a^{1/2} C_b C_a^{1/2})): symmetric PSD, stable when singular
    w, v = np.linalg.eigh(ca)
    sa = (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T
    ev = np.linalg.eigvalsh(sa @ cb @ sa)
    tr_covmean = float(np.sqrt(np.clip(ev, 0.0, None)).sum())
    fd = float(((mu_a - mu_b) ** 2).sum() + np.trace(ca) + np.trace(cb) - 2.0 * tr_covmean)
    return max(fd, 0.0)


def confusion_matrix(true_labels, predicted, num_classes: int) -> np.ndarray:
    """Counts int64 [C,C]: rows = target class, columns = predicted class."""
    t = np.asarray(true_labels, dtype=np.int64).reshape(-1)
    p = np.asarray(predicted, dtype=np.int64).reshape(-1)
    if t.shape != p.shape:
        raise AnimateMeError(f"predicted: expected {t.shape[0]} labels, found {p.shape[0]}")
    cm = np.zeros((num_classes, num_classes), dtype=np.int64)
    np.add.at(cm, (t, p), 1)
    return cm


def accuracy(true_labels, predicted) -> float:
    """Fraction correct, in percent."""
    t = np.asarray(true_labels).reshape(-1)
    p = np.asarray(predicted).reshape(-1)
    if t.size == 0:
        return float("nan")
    return float((t == p).mean() * 100.0)


def mean_std(values) -> tuple[float, float]:
    """(mean, population std) of a 1-D set of numbers; (nan, nan) when empty."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std())


def geometric_median(animations, iters: int = 200, tol: float = 1e-10) -> np.ndarray:
    """Per point the geometric median of ``animations`` float [M,...,3] over its first axis: the
    ``y`` that minimises the mean Euclidean distance ``mean_m |x_m - y|`` (Weiszfeld's iteration
    from the mean, every point at once, float64; a point that lands on a sample is kept there
    when that sample is the minimiser, i.e. when the other samples' unit pull is at most 1).
    Returns float32 [...,3]. For M <= 2 any point between the samples is a minimiser; the mean
    is returned."""
    x = np.asarray(animations, dtype=np.float64)
    if x.ndim < 2 or x.shape[-1] != 3 or x.shape[0] == 0:
        raise AnimateMeError(f"animations: expected [M,...,3] with M >= 1, found shape {list(x.shape)}")
    y = x.mean(0)
    if x.shape[0] <= 2:
        return y.astype(np.float32)
    scale = max(float(np.abs(x).max()), 1e-30)
    for _ in range(int(iters)):
        d = np.linalg.norm(x - y[None], axis=-1)                 # [M,...]
        on = d <= 1e-12 * scale
        w = np.where(on, 0.0, 1.0 / np.maximum(d, 1e-300))
        wsum = w.sum(0)
        t = (w[..., None] * x).sum(0) / np.maximum(wsum, 1e-300)[..., None]
        # Vardi & Zhang: at a sample point, move only if the pull of the others exceeds 1
        if on.any():
            r = np.linalg.norm((w[..., None] * (x - y[None])).sum(0), axis=-1)
            eta = on.sum(0)
            lam = np.where(eta > 0, np.minimum(1.0, eta / np.maximum(r, 1e-300)), 0.0)
            t = (1.0 - lam)[..., None] * t + lam[..., None] * y
        step = float(np.abs(t - y).max())
        y = t
        if step <= tol * scale:
            break
    return y.astype(np.float32)
