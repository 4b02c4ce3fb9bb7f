"""Neural3DMM-style mesh hierarchy: quadric decimation, 0/1 down-sampling, barycentric up-sampling.

Level ``l+1`` keeps a SUBSET of the vertices of level ``l`` (the vertices that survive the
quadric edge collapses of ``fast_simplification``, at their original positions), so

- ``D_l`` [N_{l+1}, N_l] is a 0/1 selection (exactly one 1 per row), and
- ``U_l`` [N_l, N_{l+1}] holds, for every fine vertex, the barycentric weights of its closest
  point on the coarse mesh (rows sum to 1, weights >= 0). Surviving vertices get a one-hot
  row, so ``D_l @ U_l`` is the identity.
"""
from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from animateme.errors import AnimateMeError


def farthest_point_sampling(points: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """Indices int64 [count] of a farthest-point sample of points [P,3], starting at ``start``."""
    pts = np.asarray(points, dtype=np.float64)
    count = int(min(count, pts.shape[0]))
    chosen = [int(start)]
    dist = np.linalg.norm(pts - pts[start], axis=1)
    for _ in range(count - 1):
        i = int(dist.argmax())
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(pts - pts[i], axis=1))
    return np.asarray(chosen, dtype=np.int64)


def _spread_subset(v: np.ndarray, referenced: np.ndarray, n_target: int):
    """``decimate``'s fallback: ``n_target`` referenced vertices picked farthest-first, no faces,
    every vertex assigned to its nearest kept one."""
    pool = np.flatnonzero(referenced)
    keep = pool[farthest_point_sampling(v[pool], n_target)]
    assign = np.argmin(np.linalg.norm(v[:, None, :] - v[keep][None], axis=2), axis=1).astype(np.int64)
    assign[~referenced] = -1
    return keep, np.zeros((0, 3), dtype=np.int64), assign


def decimate(
    vertices: np.ndarray, faces: np.ndarray, n_target: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quadric-decimate a mesh to about ``n_target`` vertices, keeping a subset of its vertices.

    Args:
        vertices: float [N, 3] (metres).
        faces: int [F, 3].
        n_target: wanted number of coarse vertices (the collapse sequence is cut to hit it
            exactly when the decimator gets that far).

    Returns:
        (keep int64 [M] indices of the surviving fine vertices (level l+1 vertex j is fine vertex
        keep[j]), coarse_faces int64 [F', 3] indexing the coarse vertices,
        assign int64 [N] coarse vertex each fine vertex collapsed into, -1 if unreferenced).
    """
    import fast_simplification as fs

    v64 = np.ascontiguousarray(vertices, dtype=np.float64)
    f64 = np.ascontiguousarray(faces, dtype=np.int64)
    n = v64.shape[0]
    referenced = np.zeros(n, dtype=bool)
    referenced[f64.ravel()] = True
    n_ref = int(referenced.sum())
    n_target = int(max(3, min(n_target, n_ref)))
    needed = n_ref - n_target
    collapses = np.zeros((0, 2), dtype=np.int64)
    if needed > 0:
        for scale in (0.9, 0.7, 0.45, 0.2, 0.0):
            target_faces = int(len(f64) * n_target / max(n_ref, 1) * scale)
            try:
                _, _, collapses = fs.simplify(v64, f64, target_count=target_faces, return_collapses=True)
            except Exception as exc:  # pragma: no cover - library failure
                raise AnimateMeError(
                    f"template: expected a decimatable mesh ({n} vertices -> {n_target}), "
                    f"found fast_simplification error: {exc}"
                ) from exc
            collapses = np.asarray(collapses, dtype=np.int64).reshape(-1, 2)
            if len(collapses) >= needed:
                break
        collapses = collapses[:needed]
    if len(collapses) == 0:
        keep = np.flatnonzero(referenced).astype(np.int64)
        remap = np.full(n, -1, dtype=np.int64)
        remap[keep] = np.arange(len(keep))
        return keep, remap[f64], remap
    dec_points, dec_faces, mapping = fs.replay_simplification(v64, f64, collapses)
    mapping = np.asarray(mapping, dtype=np.int64)
    if not (mapping >= 0).any():
        # the decimator collapsed a tiny mesh (a few vertices) away entirely: keep n_target of
        # its vertices spread out instead, with no faces (up-sampling then takes the nearest)
        return _spread_subset(v64, referenced, n_target)
    dec_faces = np.asarray(dec_faces, dtype=np.int64).reshape(-1, 3)
    m = int(dec_points.shape[0])
    survivor = referenced.copy()
    survivor[collapses[:, 1]] = False
    # representative fine vertex of every coarse vertex: its (unique) surviving member; if a
    # coarse vertex has none or several, the member closest to the decimator's position
    keep = np.full(m, -1, dtype=np.int64)
    valid = mapping >= 0
    cand = np.flatnonzero(survivor & valid)
    counts = np.bincount(mapping[cand], minlength=m)
    uniq = cand[counts[mapping[cand]] == 1]
    keep[mapping[uniq]] = uniq
    missing = np.flatnonzero(keep < 0)
    if missing.size:
        members = np.flatnonzero(valid)
        for j in missing.tolist():
            mem = members[mapping[members] == j]
            if mem.size == 0:
                continue
            surv = mem[survivor[mem]]
            pool = surv if surv.size else mem
            d = np.linalg.norm(v64[pool] - dec_points[j], axis=1)
            keep[j] = pool[int(np.argmin(d))]
    # coarse vertices with no member at all (should not happen) are dropped
    if (keep < 0).any():
        good = keep >= 0
        new_idx = np.cumsum(good) - 1
        keep = keep[good]
        dec_faces = dec_faces[good[dec_faces].all(axis=1)]
        dec_faces = new_idx[dec_faces]
        mapping = np.where(valid & good[np.maximum(mapping, 0)], new_idx[np.maximum(mapping, 0)], -1)
    # drop degenerate / duplicate faces
    if len(dec_faces):
        nondeg = (
            (dec_faces[:, 0] != dec_faces[:, 1])
            & (dec_faces[:, 1] != dec_faces[:, 2])
            & (dec_faces[:, 0] != dec_faces[:, 2])
        )
        dec_faces = dec_faces[nondeg]
        _, first = np.unique(np.sort(dec_faces, axis=1), axis=0, return_index=True)
        dec_faces = dec_faces[np.sort(first)]
    return keep, dec_faces, mapping


def selection_matrix(keep: np.ndarray, n_fine: int) -> sp.csr_matrix:
    """0/1 down-sampling matrix D float32 [M, n_fine] with D[j, keep[j]] = 1."""
    m = len(keep)
    return sp.csr_matrix(
        (np.ones(m, dtype=np.float32), (np.arange(m), np.asarray(keep, dtype=np.int64))),
        shape=(m, int(n_fine)),
        dtype=np.float32,
    )


def upsampling_matrix(
    fine_vertices: np.ndarray,
    coarse_vertices: np.ndarray,
    coarse_faces: np.ndarray,
    keep: np.ndarray | None = None,
) -> sp.csr_matrix:
    """Barycentric up-sampling U float32 [N_fine, N_coarse].

    Each fine vertex gets the barycentric coordinates of its closest point on the coarse mesh
    (negative weights clipped, rows renormalised to sum 1). Fine vertices listed in ``keep``
    (coarse vertex j is fine vertex keep[j]) get an exact one-hot row. With no coarse faces, the
    nearest coarse vertex is used.
    """
    import trimesh

    fine = np.asarray(fine_vertices, dtype=np.float64)
    coarse = np.asarray(coarse_vertices, dtype=np.float64)
    cf = np.asarray(coarse_faces, dtype=np.int64).reshape(-1, 3)
    nf, nc = fine.shape[0], coarse.shape[0]
    rows = np.repeat(np.arange(nf), 3)
    if len(cf):
        mesh = trimesh.Trimesh(coarse, cf, process=False, validate=False)
        closest, _, tri = trimesh.proximity.closest_point(mesh, fine)
        tri = np.asarray(tri, dtype=np.int64)
        corners = coarse[cf[tri]]  # [nf, 3, 3]
        bary = _barycentric(corners, closest)
        bary = np.clip(bary, 0.0, None)
        s = bary.sum(axis=1, keepdims=True)
        bad = ~np.isfinite(s[:, 0]) | (s[:, 0] <= 1e-12)
        bary = np.where(bad[:, None], 1.0 / 3.0, bary / np.where(s > 0, s, 1.0))
        cols = cf[tri].ravel()
        vals = bary.ravel()
    else:
        from scipy.spatial import cKDTree

        _, nn = cKDTree(coarse).query(fine, k=1)
        cols = np.stack([np.asarray(nn, np.int64)] * 3, axis=1).ravel()
        vals = np.tile(np.array([1.0, 0.0, 0.0]), nf)
    if keep is not None:
        keep = np.asarray(keep, dtype=np.int64)
        is_kept = np.zeros(nf, dtype=bool)
        is_kept[keep] = True
        cols = cols.reshape(nf, 3)
        vals = vals.reshape(nf, 3)
        cols[keep] = np.arange(nc)[:, None]
        vals[keep] = np.array([1.0, 0.0, 0.0])
        cols, vals = cols.ravel(), vals.ravel()
    u = sp.csr_matrix((vals.astype(np.float32), (rows, cols)), shape=(nf, nc), dtype=np.float32)
    u.sum_duplicates()
    u.eliminate_zeros()
    u.sort_indices()
    return u


def _barycentric(tri: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Barycentric coordinates float64 [K, 3] of points p [K, 3] in triangles tri [K, 3, 3]."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    with np.errstate(divide="ignore", invalid="ignore"):
        w1 = (d11 * d20 - d01 * d21) / den
        w2 = (d00 * d21 - d01 * d20) / den
    w0 = 1.0 - w1 - w2
    out = np.stack([w0, w1, w2], axis=1)
    degenerate = ~np.isfinite(out).all(axis=1)
    if degenerate.any():  # degenerate triangle: nearest corner
        d = np.linalg.norm(tri[degenerate] - p[degenerate][:, None, :], axis=2)
        out[degenerate] = np.eye(3)[np.argmin(d, axis=1)]
    return out


def build_hierarchy(
    vertices: np.ndarray, faces: np.ndarray, factors=(4, 4, 4, 4)
) -> tuple[list[np.ndarray], list[np.ndarray], list[sp.csr_matrix], list[sp.csr_matrix]]:
    """Decimation hierarchy.

    Args:
        vertices: float [N, 3] (metres); faces: int [F, 3].
        factors: per-level vertex reduction factors (level l+1 has ceil(N_l / factor) vertices).

    Returns:
        (level_vertices float32 [N_l, 3], level_faces int64 [F_l, 3], down csr [N_{l+1}, N_l],
        up csr [N_l, N_{l+1}]), with level 0 the input mesh.
    """
    lv = [np.ascontiguousarray(vertices, dtype=np.float32)]
    lf = [np.ascontiguousarray(faces, dtype=np.int64)]
    down: list[sp.csr_matrix] = []
    up: list[sp.csr_matrix] = []
    for li, factor in enumerate(factors):
        factor = float(factor)
        if not factor >= 1.0:
            raise AnimateMeError(f"factors[{li}]: expected a number >= 1, found {factor}")
        v, f = lv[-1], lf[-1]
        n_target = int(math.ceil(v.shape[0] / factor))
        if len(f) == 0:
            keep = np.arange(min(n_target, v.shape[0]), dtype=np.int64)
            cf = np.zeros((0, 3), dtype=np.int64)
        else:
            keep, cf, _ = decimate(v, f, n_target)
        cv = v[keep]
        down.append(selection_matrix(keep, v.shape[0]))
        up.append(upsampling_matrix(v, cv, cf, keep))
        lv.append(np.ascontiguousarray(cv, dtype=np.float32))
        lf.append(np.ascontiguousarray(cf, dtype=np.int64))
    return lv, lf, down, up
