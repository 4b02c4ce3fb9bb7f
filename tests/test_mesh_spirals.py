"""animateme.mesh.spirals: SpiralNet++-style spirals."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from animateme.errors import AnimateMeError
from animateme.mesh import compute_spirals
from _nn_fixtures import open_grid


grid = open_grid


def _neighbours(faces, n):
    nb = [set() for _ in range(n)]
    for a, b, c in faces.tolist():
        nb[a] |= {b, c}
        nb[b] |= {a, c}
        nb[c] |= {a, b}
    return nb


def _directed_edges(faces):
    return {(a, b) for f in faces.tolist() for a, b in zip(f, f[1:] + f[:1])}


def _boundary(faces, n):
    e = _directed_edges(faces)
    out = np.zeros(n, bool)
    for a, b in e:
        if (b, a) not in e:
            out[[a, b]] = True
    return out


@pytest.mark.parametrize("mesh", ["sphere", "grid"])
def test_spiral_shape_start_and_rings(mesh):
    if mesh == "sphere":
        m = trimesh.creation.icosphere(subdivisions=3)
        v, f = np.asarray(m.vertices), np.asarray(m.faces)
    else:
        v, f = grid()
    n = len(v)
    s = compute_spirals(f, n, length=9, vertices=v)
    assert s.shape == (n, 9) and s.dtype == np.int64
    assert np.array_equal(s[:, 0], np.arange(n))
    assert s.min() >= 0 and s.max() < n
    # no repeated vertex inside a spiral (meshes have far more than 9 vertices)
    assert all(len(set(row)) == 9 for row in s.tolist())
    nb = _neighbours(f, n)
    boundary = _boundary(f, n)
    oriented = {tuple(r) for a, b, c in f.tolist() for r in ((a, b, c), (b, c, a), (c, a, b))}
    checked = 0
    for i in np.flatnonzero(~boundary):
        k = len(nb[i])
        ring = s[i, 1:1 + k].tolist() if k <= 8 else s[i, 1:].tolist()
        assert set(ring) <= nb[i]
        if k <= 8:
            assert set(ring) == nb[i]
            # consistent orientation: consecutive ring entries span a face (i, r_j, r_{j+1})
            for a, b in zip(ring, ring[1:] + ring[:1]):
                assert (i, a, b) in oriented
        checked += 1
    assert checked > 0.5 * n
    # boundary vertices are completed by further rings: entries beyond ring 1 are 2 hops away
    for i in np.flatnonzero(boundary):
        k = len(nb[i])
        assert set(s[i, 1:1 + k].tolist()) == nb[i]
        two = set().union(*(nb[j] for j in nb[i]))
        assert set(s[i, 1 + k:].tolist()) <= (two | set().union(*(nb[j] for j in two)))


def test_dilation_takes_every_other_entry():
    v, f = grid()
    s1 = compute_spirals(f, len(v), length=18, vertices=v)
    s2 = compute_spirals(f, len(v), length=9, dilation=2, vertices=v)
    assert np.array_equal(s2, s1[:, ::2])


def test_length_per_call_and_long_spirals():
    v, f = grid()
    s = compute_spirals(f, len(v), length=25, vertices=v)
    assert s.shape == (len(v), 25)
    assert all(len(set(row)) == 25 for row in s.tolist())


def test_tiny_and_degenerate_meshes_never_give_minus_one():
    # a single triangle: every spiral must be filled (cycling) with valid indices
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    s = compute_spirals(np.array([[0, 1, 2]]), 3, length=9, vertices=v)
    assert s.shape == (3, 9) and s.min() >= 0 and s.max() <= 2
    assert np.array_equal(s[:, 0], [0, 1, 2])
    assert sorted(set(s[0].tolist())) == [0, 1, 2]
    # an unreferenced vertex gets a nearest-neighbour spiral
    m = trimesh.creation.icosphere(subdivisions=1)
    vv = np.vstack([m.vertices, [[1.05, 0.0, 0.0]]])
    s = compute_spirals(m.faces, len(vv), length=5, vertices=vv)
    lone = len(vv) - 1
    d = np.linalg.norm(m.vertices - vv[lone], axis=1)
    assert s[lone, 0] == lone
    assert set(s[lone, 1:].tolist()) == set(np.argsort(d)[:4].tolist())
    # no faces at all, no positions: spirals still valid
    s = compute_spirals(np.zeros((0, 3), np.int64), 4, length=3)
    assert np.array_equal(s[:, 0], np.arange(4)) and s.min() >= 0


def test_bad_arguments():
    v, f = grid(4, 4)
    with pytest.raises(AnimateMeError, match="spiral_length: expected an integer >= 1, found 0"):
        compute_spirals(f, len(v), length=0)
    with pytest.raises(AnimateMeError, match="faces: expected indices in"):
        compute_spirals(f, 5, length=9)


def test_spirals_fast_for_5k_vertices():
    import time

    v, f = grid(71, 71)
    t = time.perf_counter()
    s = compute_spirals(f, len(v), length=9, vertices=v)
    assert time.perf_counter() - t < 1.0
    assert s.shape == (5041, 9)
