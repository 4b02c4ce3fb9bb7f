"""Reading / writing CoMA-layout datasets (animateme.data.coma)."""
from __future__ import annotations

import os

import numpy as np
import pytest

from animateme.data import coma
from animateme.data import synthetic as S
from animateme.data.coma import RawSequence, read_dataset, write_dataset
from animateme.errors import AnimateMeError
from animateme.mesh.io import write_mesh


@pytest.fixture(scope="module")
def face():
    t = S.make_face_template(300)
    return t.vertices, t.faces


def _seq(face, t, seed):
    v, _ = face
    rng = np.random.default_rng(seed)
    return (v[None] + rng.normal(0, 1e-3, (t,) + v.shape)).astype(np.float32)


def _tiny(tmp_path, face):
    """Two subjects x two expressions, 3-12 frames, frame numbers not zero-padded."""
    root = tmp_path / "data"
    _, f = face
    written = {}
    for si, subj in enumerate(["subjB", "subjA"]):
        for ei, expr in enumerate(["smile", "open"]):
            t = 3 + 4 * si + 5 * ei
            frames = _seq(face, t, 10 * si + ei)
            d = root / subj / expr
            d.mkdir(parents=True)
            for k in np.random.default_rng(si + ei).permutation(t):
                write_mesh(d / f"{expr}.{k + 1}.ply", frames[k], f)
            written[(subj, expr)] = frames
    return root, written


def test_read_returns_numerically_sorted_frames(tmp_path, face):
    root, written = _tiny(tmp_path, face)
    ds = read_dataset(root, cache=False)
    assert ds.subjects == ["subjA", "subjB"] and ds.expressions == ["open", "smile"]
    assert [(s.subject, s.expression) for s in ds.sequences] == [
        ("subjA", "open"), ("subjA", "smile"), ("subjB", "open"), ("subjB", "smile")]
    np.testing.assert_array_equal(ds.faces, face[1])
    assert ds.faces.dtype == np.int64
    for s in ds.sequences:
        assert s.frames.dtype == np.float32
        np.testing.assert_array_equal(s.frames, written[(s.subject, s.expression)])
        nums = [int(p.rsplit(".", 2)[-2]) for p in s.frame_paths]
        assert nums == list(range(1, len(nums) + 1))  # 1, 2, ..., 10, 11 (not 1, 10, 11, 2)
    assert ds.n_frames == sum(w.shape[0] for w in written.values())


def test_units_are_converted_to_metres(tmp_path, face):
    root = tmp_path / "mm"
    frames = _seq(face, 4, 0)
    write_dataset(root, [RawSequence("s", "e", frames)], face[1], units="mm")
    ds_mm = read_dataset(root, units="mm", cache=False)
    np.testing.assert_allclose(ds_mm.sequences[0].frames, frames, rtol=1e-6, atol=1e-9)
    # millimetre files read as metres (the default --units m): a 255 m "face" is refused, naming the unit
    with pytest.raises(AnimateMeError, match=r"e\.000001\.ply: expected face meshes .* found 255 m with --units m; "
                                             r"it looks like millimetres: pass --units mm"):
        read_dataset(root, units="m", cache=False)
    with pytest.raises(AnimateMeError, match="units"):
        read_dataset(root, units="inch")


def test_write_dataset_round_trip_and_layout(tmp_path, face):
    seqs = [("A", "x", _seq(face, 3, 1)), RawSequence("B", "y", _seq(face, 2, 2))]
    root = write_dataset(tmp_path / "w", seqs, face[1])
    assert sorted(p.name for p in (root / "A" / "x").iterdir()) == ["x.000001.ply", "x.000002.ply",
                                                                     "x.000003.ply"]
    ds = read_dataset(root, cache=False)
    np.testing.assert_array_equal(ds.get("A", "x").frames, seqs[0][2])
    np.testing.assert_array_equal(ds.get("B", "y").frames, seqs[1].frames)


def test_synthetic_dataset_round_trip(tmp_path):
    root = tmp_path / "syn"
    S.synthesize_dataset(root, subjects=2, seed=0, vertices=300, expressions=["eyebrow", "mouth_side"],
                         frames=10)
    ds = read_dataset(root)
    tpl = S.make_face_template(300)
    ident = S.sample_identities(2, seed=0)[1]
    x, _ = S.synthesize_sequence(ident, "mouth_side", template=tpl, seed=0, frames=10)
    np.testing.assert_array_equal(ds.get(ident.name, "mouth_side").frames, x)
    np.testing.assert_array_equal(ds.faces, tpl.faces)


# ----------------------------------------------------------------------------- errors
def test_missing_root(tmp_path):
    with pytest.raises(AnimateMeError, match="nope.*no such directory"):
        read_dataset(tmp_path / "nope")


def test_no_ply_found(tmp_path):
    (tmp_path / "empty" / "subj" / "expr").mkdir(parents=True)
    (tmp_path / "empty" / "subj" / "expr" / "notes.txt").write_text("hi")
    with pytest.raises(AnimateMeError, match="empty.*found none"):
        read_dataset(tmp_path / "empty")


def test_different_vertex_count_names_the_file(tmp_path, face):
    root, _ = _tiny(tmp_path, face)
    v, f = face
    bad = root / "subjB" / "open" / "open.2.ply"
    keep = f[(f < v.shape[0] - 5).all(axis=1)]
    write_mesh(bad, v[:-5], keep)
    with pytest.raises(AnimateMeError, match=r"open\.2\.ply: expected 300 vertices.*found 295"):
        read_dataset(root, cache=False)


def test_different_faces_names_the_file(tmp_path, face):
    root, _ = _tiny(tmp_path, face)
    v, f = face
    bad = root / "subjA" / "smile" / "smile.3.ply"
    write_mesh(bad, v, f[:, [0, 2, 1]])
    with pytest.raises(AnimateMeError, match=r"smile\.3\.ply: expected the same faces"):
        read_dataset(root, cache=False)


def test_corrupt_file_names_the_file(tmp_path, face):
    root, _ = _tiny(tmp_path, face)
    bad = root / "subjA" / "open" / "open.4.ply"
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 3])  # truncated
    with pytest.raises(AnimateMeError, match=r"open\.4\.ply"):
        read_dataset(root, cache=False)
    bad.write_bytes(b"\x00garbage, not a mesh\n" * 10)
    with pytest.raises(AnimateMeError, match=r"open\.4\.ply"):
        read_dataset(root, cache=False)


def test_file_without_frame_number(tmp_path, face):
    root, _ = _tiny(tmp_path, face)
    write_mesh(root / "subjA" / "open" / "neutral.ply", *face)
    with pytest.raises(AnimateMeError, match=r"neutral\.ply: expected a frame file"):
        read_dataset(root, cache=False)


# ----------------------------------------------------------------------------- cache
def test_cache_hit_returns_identical_arrays(tmp_path, face):
    root, written = _tiny(tmp_path, face)
    a = read_dataset(root)
    assert not a.from_cache and a.cache_path and os.path.exists(a.cache_path)
    assert os.path.dirname(a.cache_path) == str(root.resolve())
    b = read_dataset(root)
    assert b.from_cache
    np.testing.assert_array_equal(a.faces, b.faces)
    assert [(s.subject, s.expression, s.frame_paths) for s in a.sequences] == \
           [(s.subject, s.expression, s.frame_paths) for s in b.sequences]
    for sa, sb in zip(a.sequences, b.sequences):
        assert sb.frames.dtype == np.float32
        np.testing.assert_array_equal(sa.frames, sb.frames)
    # a changed file invalidates the cache
    p = root / "subjA" / "open" / "open.1.ply"
    new = _seq(face, 1, 99)[0]
    write_mesh(p, new, face[1])
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))
    c = read_dataset(root)
    assert not c.from_cache
    np.testing.assert_array_equal(c.get("subjA", "open").frames[0], new)
    # a corrupt cache file is ignored and rewritten
    with open(c.cache_path, "wb") as fh:
        fh.write(b"not an npz")
    d = read_dataset(root)
    assert not d.from_cache
    np.testing.assert_array_equal(d.get("subjA", "open").frames[0], new)
    assert read_dataset(root).from_cache


def test_read_only_root_caches_elsewhere(tmp_path, face, monkeypatch):
    root, _ = _tiny(tmp_path, face)
    cache_dir = tmp_path / "user_cache"
    monkeypatch.setenv("ANIMATEME_CACHE_DIR", str(cache_dir))
    real = coma._writable_dir
    monkeypatch.setattr(coma, "_writable_dir",
                        lambda d: False if os.path.realpath(d) == os.path.realpath(root) else real(d))
    a = read_dataset(root)
    assert a.cache_path and a.cache_path.startswith(str(cache_dir))
    assert not (root / coma.CACHE_NAME).exists()
    b = read_dataset(root)
    assert b.from_cache
    np.testing.assert_array_equal(a.sequences[0].frames, b.sequences[0].frames)
