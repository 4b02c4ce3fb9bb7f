"""animateme.mesh.template / hierarchy: D/U matrices, spirals per level, hashing, persistence."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from animateme.errors import AnimateMeError
from animateme.mesh import Template, topology_hash
from _nn_fixtures import open_grid


grid = open_grid


def _boundary(faces, n):
    """bool [n]: vertices on an edge used by one face only."""
    e = {(a, b) for t in faces.tolist() for a, b in zip(t, t[1:] + t[:1])}
    out = np.zeros(n, bool)
    for a, b in e:
        if (b, a) not in e:
            out[[a, b]] = True
    return out


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.075)  # face-sized: 0.15 m wide
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)


@pytest.fixture(scope="module")
def sphere_template(sphere):
    return Template.build(*sphere)


def test_levels_and_shapes(sphere_template, sphere):
    t = sphere_template
    v, f = sphere
    assert t.num_levels == 5
    sizes = t.level_sizes
    assert sizes[0] == len(v) == 642
    for a, b in zip(sizes, sizes[1:]):
        assert abs(b - int(np.ceil(a / 4))) <= 1
    assert len(t.down) == len(t.up) == 4 and len(t.spirals) == 5
    for li in range(4):
        assert t.down[li].shape == (sizes[li + 1], sizes[li])
        assert t.up[li].shape == (sizes[li], sizes[li + 1])
        assert isinstance(t.down[li], sp.csr_matrix) and t.down[li].dtype == np.float32
        assert isinstance(t.up[li], sp.csr_matrix) and t.up[li].dtype == np.float32
    for li, s in enumerate(t.spirals):
        assert s.shape == (sizes[li], 9) and s.dtype == np.int64
        assert np.array_equal(s[:, 0], np.arange(sizes[li]))
        assert s.min() >= 0 and s.max() < sizes[li]
    for lf, n in zip(t.level_faces, sizes):
        assert lf.dtype == np.int64 and lf.ndim == 2 and lf.shape[1] == 3
        if lf.size:
            assert lf.max() < n
    assert t.vertices.dtype == np.float32 and t.faces.dtype == np.int64
    assert t.topology_hash == topology_hash(f, len(v))


def test_down_is_a_selection_of_fine_vertices(sphere_template):
    t = sphere_template
    for li, d in enumerate(t.down):
        dense = d.toarray()
        assert np.all((dense == 0) | (dense == 1))
        assert np.all(dense.sum(axis=1) == 1)
        cols = d.indices
        assert len(np.unique(cols)) == len(cols)  # distinct fine vertices
        assert np.array_equal(t.level_vertices[li + 1], t.level_vertices[li][cols])


def test_up_rows_are_convex_weights(sphere_template):
    for d, u in zip(sphere_template.down, sphere_template.up):
        assert u.data.min() >= 0.0
        assert np.allclose(np.asarray(u.sum(axis=1)).ravel(), 1.0, atol=1e-6)
        assert np.diff(u.indptr).max() <= 3
        # the kept vertices are reproduced exactly
        assert np.allclose((d @ u).toarray(), np.eye(d.shape[0]), atol=1e-6)


def test_reconstruction_error_small_on_smooth_surface(sphere_template):
    err = sphere_template.reconstruction_error()
    assert len(err) == 4
    # level 0 of a 642-vertex sphere of radius 75 mm: chord error of a coarse triangle ~ 1-2 mm
    assert err[0]["mean_mm"] < 3.0 and err[0]["max_mm"] < 8.0
    assert all(e["max_mm"] >= e["mean_mm"] >= 0 for e in err)
    # a planar mesh: interior vertices are reproduced exactly by barycentric up-sampling; only
    # a few boundary vertices (where the coarse boundary cuts a corner) are off
    v, f = grid(40, 40)
    v[:, 2] = 0.0
    t = Template.build(v, f, factors=(4,))
    e = np.linalg.norm(t.up[0] @ (t.down[0] @ v) - v, axis=1) * 1000.0
    interior = ~_boundary(f, len(v))
    assert e[interior].max() < 1e-3
    assert (e > 1e-3).sum() <= 0.02 * len(v)
    assert t.reconstruction_error()[0]["mean_mm"] < 0.05


def test_grid_with_boundary_builds(tmp_path):
    v, f = grid(30, 25)
    t = Template.build(v, f, factors=(4, 4, 4), spiral_length=[9, 9, 7, 5], dilation=[1, 2, 1, 1])
    assert [s.shape[1] for s in t.spirals] == [9, 9, 7, 5]
    assert t.level_sizes[0] == 750
    assert t.config["dilation"] == [1, 2, 1, 1]
    err = t.reconstruction_error()
    assert err[0]["mean_mm"] < 1.0


def test_bad_config_errors(sphere):
    with pytest.raises(AnimateMeError, match="spiral_length: expected one value or 5 values"):
        Template.build(*sphere, spiral_length=[9, 9])
    with pytest.raises(AnimateMeError, match=r"factors\[0\]: expected a number >= 1"):
        Template.build(*sphere, factors=(0.5,))
    with pytest.raises(AnimateMeError, match="template: expected face indices"):
        Template.build(sphere[0][:10], sphere[1])


def test_unreferenced_vertex_is_tolerated():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.075)
    v = np.vstack([m.vertices, [[0.0, 0.0, 0.08]]]).astype(np.float32)
    t = Template.build(v, m.faces, factors=(4, 4))
    lone = len(v) - 1
    assert t.spirals[0][lone, 0] == lone and t.spirals[0].min() >= 0
    assert lone not in t.down[0].indices
    u = t.up[0]
    assert np.isclose(u[lone].sum(), 1.0)


def test_hash_depends_on_faces_and_count(sphere):
    v, f = sphere
    h = topology_hash(f, len(v))
    assert len(h) == 16 and int(h, 16) >= 0
    assert h == topology_hash(f.astype(np.int32), len(v))
    f2 = f.copy()
    f2[0] = f2[0][[1, 2, 0]]
    assert topology_hash(f2, len(v)) != h
    assert topology_hash(f, len(v) + 1) != h


def test_save_load_round_trip(sphere_template, tmp_path):
    p = tmp_path / "t.npz"
    sphere_template.save(p)
    with np.load(p, allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)
    t2 = Template.load(p)
    assert t2 == sphere_template
    assert t2.config == sphere_template.config
    for a, b in zip(t2.up, sphere_template.up):
        assert isinstance(a, sp.csr_matrix) and np.array_equal(a.toarray(), b.toarray())


def test_to_from_arrays_with_prefix_and_torch(sphere_template):
    import torch

    d = sphere_template.to_arrays(prefix="model/template/")
    assert all(k.startswith("model/template/") for k in d)
    assert all(isinstance(a, np.ndarray) and a.dtype.kind in "fiu" for a in d.values())
    assert Template.from_arrays(d, prefix="model/template/") == sphere_template
    td = {k: torch.from_numpy(np.array(a)) for k, a in d.items()}
    assert Template.from_arrays(td, prefix="model/template/") == sphere_template
    with pytest.raises(AnimateMeError, match="template/num_levels: expected a template array"):
        Template.from_arrays(d, prefix="template/")


def test_load_errors(tmp_path, sphere_template):
    with pytest.raises(AnimateMeError, match=r"missing\.npz: expected a template \.npz file, found no such file"):
        Template.load(tmp_path / "missing.npz")
    d = sphere_template.to_arrays()
    d["template/faces"] = d["template/faces"][:-1]
    p = tmp_path / "tampered.npz"
    np.savez(p, **d)
    with pytest.raises(AnimateMeError, match=r"tampered\.npz: template/topology_hash: expected"):
        Template.load(p)


def test_cached_reuses_only_matching(tmp_path, sphere):
    v, f = sphere
    t1 = Template.cached(v, f, tmp_path)
    files = sorted(tmp_path.glob("*.npz"))
    assert len(files) == 1 and t1.topology_hash in files[0].name
    mtime = files[0].stat().st_mtime_ns
    t2 = Template.cached(v, f, tmp_path)
    assert t2 == t1 and files[0].stat().st_mtime_ns == mtime
    t3 = Template.cached(v, f, tmp_path, spiral_length=7)
    assert t3.spirals[0].shape[1] == 7
    assert len(list(tmp_path.glob("*.npz"))) == 2


def test_from_npzfile_and_corrupt_files(tmp_path, sphere_template):
    p = tmp_path / "embedded.npz"
    arrays = sphere_template.to_arrays(prefix="template/")
    np.savez(p, other=np.arange(3), **arrays)
    with np.load(p, allow_pickle=False) as z:
        assert Template.from_arrays(z, prefix="template/") == sphere_template
    bad = tmp_path / "garbage.npz"
    bad.write_bytes(b"not a zip file at all")
    with pytest.raises(AnimateMeError, match=r"garbage\.npz: expected a template \.npz file, found unreadable"):
        Template.load(bad)
    arrays = dict(arrays)
    arrays["template/level1/spirals"] = arrays["template/level1/spirals"] + 10_000
    np.savez(tmp_path / "badspiral.npz", **arrays)
    with pytest.raises(AnimateMeError, match=r"template/level1/spirals: expected indices in"):
        Template.load(tmp_path / "badspiral.npz")
    # a corrupt cache file is rebuilt rather than trusted
    v, f = sphere_template.vertices, sphere_template.faces
    t = Template.cached(v, f, tmp_path / "cache")
    cache_file = next((tmp_path / "cache").glob("*.npz"))
    cache_file.write_bytes(b"junk")
    assert Template.cached(v, f, tmp_path / "cache") == t


def test_tiny_mesh_hierarchy_is_robust():
    m = trimesh.creation.icosphere(subdivisions=0, radius=0.05)  # 12 vertices
    t = Template.build(m.vertices, m.faces)
    assert t.num_levels == 5
    sizes = t.level_sizes
    assert sizes[0] == 12 and all(n >= 3 for n in sizes) and sizes == sorted(sizes, reverse=True)
    for li, (d, u) in enumerate(zip(t.down, t.up)):
        assert np.all(np.asarray(d.sum(axis=1)).ravel() == 1)
        assert np.allclose(np.asarray(u.sum(axis=1)).ravel(), 1.0, atol=1e-6)
    for li, s in enumerate(t.spirals):
        assert s.shape == (sizes[li], 9) and s.min() >= 0 and s.max() < sizes[li]


def test_build_is_deterministic(sphere, sphere_template):
    assert Template.build(*sphere) == sphere_template


def test_a_mesh_the_decimator_collapses_away_still_gets_a_level():
    # the 4th level of a 300-vertex synthetic face: fast_simplification collapses all 5 vertices
    # away when asked for 2 (``animateme data prepare`` on a 300-vertex face used to fail there)
    from animateme.mesh.hierarchy import build_hierarchy, decimate

    v = np.array([[-0.01019, -0.10056, 0.0766], [-0.01159, -0.08837, 0.08266], [0.01355, 0.07635, 0.06985],
                  [-0.05691, 0.07718, 0.03864], [0.02809, 0.09258, 0.05145]], np.float32)
    f = np.array([[3, 0, 1], [0, 2, 1], [1, 4, 3], [1, 0, 4]])
    keep, cf, assign = decimate(v, f, 2)
    assert len(keep) == 3 and len(set(keep.tolist())) == 3          # decimate's floor of 3 vertices
    assert cf.shape == (0, 3) and assign.min() >= 0 and np.array_equal(assign[keep], np.arange(3))
    lv, lf, down, up = build_hierarchy(v, f, (4,))
    assert [len(x) for x in lv] == [5, 3]
    assert np.allclose(np.asarray(up[0].sum(axis=1)).ravel(), 1.0)
    assert np.array_equal(np.asarray(down[0].sum(axis=1)).ravel(), np.ones(3))
    x = np.random.default_rng(0).normal(size=(3, 2)).astype(np.float32)
    assert np.allclose(up[0] @ x, x[assign])                          # nearest kept vertex
