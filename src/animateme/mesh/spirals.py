"""SpiralNet++-style spiral sequences on a fixed-topology triangle mesh (pure numpy/scipy).

For every vertex ``v`` the spiral is ``[v, ring-1 (ordered, consistent orientation), ring-2, ...]``
truncated to ``length * dilation`` entries, then every ``dilation``-th entry is kept.

Ordering rules (deterministic, chosen once per topology):
- The 1-ring of ``v`` is walked in the orientation of the faces (counter-clockwise for
  counter-clockwise faces). Interior vertices start at their lowest-index neighbour; boundary
  vertices start at the boundary neighbour that has no predecessor (the fan's first edge).
- Ring ``k+1`` is built by visiting the ring-``k`` vertices in order; around each one the
  neighbours are walked in orientation order starting just after a neighbour that lies on ring
  ``k`` (as in SpiralNet++), appending vertices not yet in the spiral.
- Vertices whose connected component is too small (boundary corners, tiny meshes, vertices not
  referenced by any face) are completed with the Euclidean nearest vertices not yet in the
  spiral (when ``vertices`` is given), else by graph rings only and finally by cycling the
  spiral. The result never contains -1.
"""
from __future__ import annotations

import numpy as np

from animateme.errors import AnimateMeError


def ordered_one_rings(faces: np.ndarray, n_vertices: int) -> list[list[int]]:
    """Ordered 1-ring of every vertex.

    Args:
        faces: int [F, 3] triangle indices (consistently oriented).
        n_vertices: N.

    Returns:
        list of N lists of neighbour indices, in face-orientation order. Empty for vertices that
        are not referenced by any face. Non-manifold fans are walked chain after chain.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = int(n_vertices)
    if faces.size == 0:
        return [[] for _ in range(n)]
    center = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    a = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    b = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    # drop degenerate corners (a face with a repeated vertex)
    ok = (center != a) & (center != b) & (a != b)
    center, a, b = center[ok], a[ok], b[ok]
    order = np.lexsort((a, center))  # by center, then by a (determinism)
    center, a, b = center[order], a[order], b[order]
    bounds = np.searchsorted(center, np.arange(n + 1)).tolist()
    al = a.tolist()
    bl = b.tolist()
    rings: list[list[int]] = []
    for v in range(n):
        s, e = bounds[v], bounds[v + 1]
        if s == e:
            rings.append([])
            continue
        if e - s == 1:
            rings.append([al[s], bl[s]])
            continue
        aa = al[s:e]
        bb = bl[s:e]
        succ = dict(zip(aa, bb))
        preds = set(bb)
        heads = [x for x in aa if x not in preds]  # sorted already (lexsort by a)
        start = heads[0] if heads else aa[0]
        ring: list = []
        seen: set = set()

        def follow(x):  # append x and its successors until the chain ends or closes
            ring.append(x)
            seen.add(x)
            while (y := succ.get(x)) is not None and y not in seen:
                ring.append(y)
                seen.add(y)
                x = y

        follow(start)
        if len(seen) < len(preds.union(aa)):
            # non-manifold / multiple fans: walk the remaining chains deterministically
            while True:
                rest = [x for x in aa if x not in seen]
                if not rest:
                    rest_b = [x for x in bb if x not in seen]
                    for x in sorted(set(rest_b)):
                        ring.append(x)
                        seen.add(x)
                    break
                rest_heads = [x for x in rest if not any(succ.get(p) == x for p in aa if p not in seen)]
                follow(rest_heads[0] if rest_heads else rest[0])
        rings.append(ring)
    return rings


def compute_spirals(
    faces: np.ndarray,
    n_vertices: int,
    length: int = 9,
    dilation: int = 1,
    vertices: np.ndarray | None = None,
    rings: list[list[int]] | None = None,
) -> np.ndarray:
    """Spiral indices for every vertex.

    Args:
        faces: int [F, 3] triangles (may be empty: every spiral is then nearest-neighbour).
        n_vertices: N.
        length: L, spiral length including the centre vertex (>= 1).
        dilation: keep every ``dilation``-th entry of a spiral of ``L * dilation`` entries.
        vertices: optional float [N, 3] positions (metres), used to complete spirals that the
            mesh graph cannot fill (Euclidean nearest vertices).
        rings: optional precomputed :func:`ordered_one_rings`.

    Returns:
        int64 [N, L]; row ``i`` starts with ``i``; no -1 entries.
    """
    length = int(length)
    dilation = int(dilation)
    n = int(n_vertices)
    if length < 1:
        raise AnimateMeError(f"spiral_length: expected an integer >= 1, found {length}")
    if dilation < 1:
        raise AnimateMeError(f"dilation: expected an integer >= 1, found {dilation}")
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise AnimateMeError(
            f"faces: expected indices in [0, {n - 1}], found [{int(faces.min())}, {int(faces.max())}]"
        )
    if vertices is not None:
        vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        if vertices.shape[0] != n:
            raise AnimateMeError(f"vertices: expected {n} rows, found {vertices.shape[0]}")
    if rings is None:
        rings = ordered_one_rings(faces, n)
    full = length * dilation
    out = np.empty((n, full), dtype=np.int64)
    short: list[int] = []
    short_spirals: dict[int, list[int]] = {}
    for v in range(n):
        r1 = rings[v]
        spiral = [v]
        spiral.extend(r1)
        if len(spiral) < full:
            in_spiral = set(spiral)
            last = r1
            while len(spiral) < full and last:
                last_set = set(last)
                nxt: list[int] = []
                for u in last:
                    nb = rings[u]
                    if not nb:
                        continue
                    p = -1
                    for k, w in enumerate(nb):
                        if w in last_set:
                            p = k
                            break
                    seq = nb[p + 1:] + nb[: p + 1] if p >= 0 else nb
                    for w in seq:
                        if w not in in_spiral:
                            in_spiral.add(w)
                            nxt.append(w)
                    if len(spiral) + len(nxt) >= full:
                        break
                spiral.extend(nxt)
                last = nxt
        if len(spiral) >= full:
            out[v] = spiral[:full]
        else:
            short.append(v)
            short_spirals[v] = spiral
    if short:
        _complete_short(out, short, short_spirals, full, n, vertices)
    if dilation > 1:
        out = out[:, ::dilation]
    return np.ascontiguousarray(out[:, :length])


def _complete_short(
    out: np.ndarray,
    short: list[int],
    spirals: dict[int, list[int]],
    full: int,
    n: int,
    vertices: np.ndarray | None,
) -> None:
    """Fill spirals shorter than ``full`` with Euclidean nearest vertices, then by cycling."""
    knn = None
    if vertices is not None and n > 1:
        from scipy.spatial import cKDTree

        k = min(n, 2 * full)
        tree = cKDTree(vertices)
        _, knn = tree.query(vertices[short], k=k)
        knn = np.asarray(knn, dtype=np.int64).reshape(len(short), k)
    for row, v in enumerate(short):
        spiral = list(spirals[v])
        if knn is not None:
            in_spiral = set(spiral)
            for w in knn[row].tolist():
                if len(spiral) >= full:
                    break
                if w not in in_spiral:
                    in_spiral.add(w)
                    spiral.append(w)
        out[v] = _cycled(spiral, full)  # fewer than ``full`` vertices reachable at all: cycle


def extend_spirals(spirals: np.ndarray, length: int) -> np.ndarray:
    """Longer spirals derived from existing ones alone (no faces needed, so a model rebuilt from a
    checkpoint's stored level-0 spirals gets the same indices).

    ``spirals`` int [N, L0] (row ``v`` starts with ``v``); returns int64 [N, length]. Row ``v`` is
    ``spirals[v]``, then, for each entry ``u = spirals[v][j]`` in order (j = 1, 2, ...), the entries
    of ``spirals[u]`` not yet in the row, then the same one level further out, until ``length``
    entries; the order is as consistent between vertices as the input spirals' own (centre, the
    ordered first ring, then outwards). Rows that cannot be filled (a tiny component) cycle their
    entries. ``length <= L0`` truncates.
    """
    sp = np.asarray(spirals, dtype=np.int64)
    if sp.ndim != 2 or sp.shape[1] < 1:
        raise AnimateMeError(f"spirals: expected an int array [N, L], found shape {sp.shape}")
    length = int(length)
    if length < 1:
        raise AnimateMeError(f"spiral length: expected an integer >= 1, found {length}")
    n, l0 = sp.shape
    if length <= l0:
        return np.ascontiguousarray(sp[:, :length])
    rows = sp.tolist()
    out = np.empty((n, length), dtype=np.int64)
    for v in range(n):
        seq = list(dict.fromkeys(rows[v]))
        seen = set(seq)
        frontier = seq[1:]
        while len(seq) < length and frontier:
            nxt = []
            for u in frontier:
                for w in rows[u][1:]:
                    if w not in seen:
                        seen.add(w)
                        seq.append(w)
                        nxt.append(w)
            frontier = nxt
        out[v] = _cycled(seq, length)
    return out


def _cycled(seq: list[int], length: int) -> list[int]:
    """``seq`` repeated cyclically up to ``length`` entries (truncated if longer)."""
    return [seq[i % len(seq)] for i in range(length)]
