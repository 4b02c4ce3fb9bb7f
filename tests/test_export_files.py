"""Export files: animated GLB round trip (+ optional Khronos validator), per-frame meshes, HTML."""
from __future__ import annotations


import numpy as np
import pytest
import trimesh

from animateme.errors import AnimateMeError
from animateme.export.gltf import decode_accessor, read_glb_morph_targets, write_animated_glb
from animateme.export.html import write_index


@pytest.fixture(scope="module")
def anim():
    m = trimesh.creation.icosphere(subdivisions=2)  # 162 vertices, 320 faces
    v = (np.asarray(m.vertices) * 0.1).astype(np.float32)
    f = np.asarray(m.faces, dtype=np.int64)
    rng = np.random.default_rng(0)
    k = 7
    t = np.linspace(0, 1, k, dtype=np.float32)[:, None, None]
    frames = v[None] + t * rng.normal(0, 0.005, size=v.shape).astype(np.float32)
    frames[:, :, 1] += 0.01 * t[:, :, 0]
    return frames.astype(np.float32), f


def _load(path):
    import pygltflib

    g = pygltflib.GLTF2().load_binary(str(path))
    return g, g.binary_blob()


def test_glb_round_trip(tmp_path, anim):
    frames, f = anim
    k, n, _ = frames.shape
    p = write_animated_glb(tmp_path / "anim.glb", frames, f, fps=20)
    base, targets, faces, times = read_glb_morph_targets(p)
    assert base.shape == (n, 3) and targets.shape == (k, n, 3) and faces.shape == f.shape
    np.testing.assert_array_equal(base, frames[0])
    np.testing.assert_allclose(targets, frames, rtol=0, atol=1e-7)  # float32 precision (~0.1 µm)
    np.testing.assert_array_equal(faces, f)
    assert times.shape == (k,)
    np.testing.assert_allclose(times, np.arange(k) / 20, atol=1e-7)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["anim.glb"]


def test_glb_structure_min_max_alignment(tmp_path, anim):
    frames, f = anim
    k, n, _ = frames.shape
    p = write_animated_glb(tmp_path / "anim.glb", frames, f, fps=25, interpolation="STEP")
    g, blob = _load(p)
    assert g.asset.version == "2.0" and len(g.meshes) == 1 and len(g.animations) == 1
    assert len(blob) % 4 == 0 and g.buffers[0].byteLength == len(blob)
    for bv in g.bufferViews:
        assert bv.byteOffset % 4 == 0 and bv.byteOffset + bv.byteLength <= len(blob)
    prim = g.meshes[0].primitives[0]
    assert len(prim.targets) == k and g.meshes[0].weights == [0.0] * k
    assert g.meshes[0].extras["targetNames"][:2] == ["frame_000", "frame_001"]
    # every POSITION accessor (base and targets) has exact min/max; counts are N
    pos_acc = [prim.attributes.POSITION] + [t["POSITION"] for t in prim.targets]
    for a in pos_acc:
        acc = g.accessors[a]
        data = decode_accessor(g, blob, a)
        assert acc.count == n and acc.type == "VEC3"
        assert acc.min == [float(x) for x in data.min(0)] and acc.max == [float(x) for x in data.max(0)]
    np.testing.assert_allclose(decode_accessor(g, blob, prim.targets[3]["POSITION"]), frames[3] - frames[0],
                               atol=1e-7)
    assert g.accessors[prim.indices].count == 3 * len(f)
    assert g.accessors[prim.attributes.NORMAL].count == n
    # animation: weights channel, K key times, K x K one-hot outputs
    an = g.animations[0]
    assert an.channels[0].target.path == "weights" and an.channels[0].target.node == 0
    s = an.samplers[an.channels[0].sampler]
    assert s.interpolation == "STEP"
    t_acc = g.accessors[s.input]
    assert t_acc.count == k and t_acc.min == [0.0] and abs(t_acc.max[0] - (k - 1) / 25) < 1e-6
    w = decode_accessor(g, blob, s.output)
    np.testing.assert_array_equal(w.reshape(k, k), np.eye(k, dtype=np.float32))


def test_glb_custom_base_and_no_normals(tmp_path, anim):
    frames, f = anim
    neutral = frames[0] - np.float32(0.002)
    p = write_animated_glb(tmp_path / "b.glb", frames, f, base=neutral, normals=False)
    base, targets, _, _ = read_glb_morph_targets(p)
    np.testing.assert_array_equal(base, neutral)
    np.testing.assert_allclose(targets, frames, atol=1e-7)
    g, _ = _load(p)
    assert g.meshes[0].primitives[0].attributes.NORMAL is None


def test_glb_errors(tmp_path, anim):
    frames, f = anim
    bad = frames.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(AnimateMeError, match="frames"):
        write_animated_glb(tmp_path / "x.glb", bad, f)
    with pytest.raises(AnimateMeError, match="faces"):
        write_animated_glb(tmp_path / "x.glb", frames, f + 1000)
    with pytest.raises(AnimateMeError, match="base"):
        write_animated_glb(tmp_path / "x.glb", frames, f, base=frames[0, :10])
    (tmp_path / "junk.glb").write_bytes(b"not a glb")
    with pytest.raises(AnimateMeError):
        read_glb_morph_targets(tmp_path / "junk.glb")
    assert not (tmp_path / "x.glb").exists()


def _textured_frames(tpl, layout):
    """Rest (the mouth-fill on zero-area triangles), half-open and open mouth, mouth-filled."""
    from _texture_fixtures import open_mouth

    frames = np.stack([tpl.vertices.astype(np.float32), open_mouth(tpl, 0.006), open_mouth(tpl, 0.012)])
    return layout.augment(frames)


def test_every_glb_kind_passes_the_khronos_validator(tmp_path, anim, tpl, layout):
    """The Khronos glTF validator (npm gltf-validator, installed into .cache/npm when npm is
    there) reports 0 errors and 0 warnings on every kind of GLB animateme writes."""
    from _gltf_validator import khronos_validator

    from animateme.export.gltf import write_textured_glb

    validate, why = khronos_validator()
    if validate is None:
        pytest.skip(why)
    frames, f = anim
    verts, faces, uv = _textured_frames(tpl, layout)
    assert np.linalg.norm(np.cross(*(verts[0][faces[-1, 1:]] - verts[0][faces[-1, 0]])), axis=-1) == 0
    tex = np.random.default_rng(0).integers(0, 255, (3, 16, 16, 3), dtype=np.uint8)
    paths = [write_animated_glb(tmp_path / "morph.glb", frames, f),
             write_animated_glb(tmp_path / "morph_q.glb", frames, f, quantize=True),
             write_animated_glb(tmp_path / "face.glb", verts[:, :tpl.vertices.shape[0]], tpl.faces),
             write_animated_glb(tmp_path / "face_q.glb", verts[:, :tpl.vertices.shape[0]], tpl.faces, quantize=True),
             write_textured_glb(tmp_path / "textured.glb", verts, faces, uv, tex),
             write_textured_glb(tmp_path / "textured_q.glb", verts, faces, uv, tex, quantize=True)]
    report = validate(*paths)
    for p in paths:
        issues = report[str(p)]
        assert (p.name, issues["numErrors"], issues["numWarnings"]) == (p.name, 0, 0), issues["messages"][:5]


def test_quantized_glb_is_half_the_size_and_decodes_within_microns(tmp_path, tpl, layout):
    from animateme.export.gltf import read_textured_glb, write_textured_glb

    from _texture_fixtures import open_mouth

    verts, faces, uv = _textured_frames(tpl, layout)
    n = tpl.vertices.shape[0]
    clip = np.stack([open_mouth(tpl, a) for a in np.linspace(0, 0.012, 16)])   # 16 frames
    a = write_animated_glb(tmp_path / "f.glb", clip, tpl.faces, fps=24)
    b = write_animated_glb(tmp_path / "q.glb", clip, tpl.faces, fps=24, quantize=True)
    ratio = b.stat().st_size / a.stat().st_size
    assert 0.45 < ratio < 0.56, ratio   # 12 of 24 bytes per vertex and frame, plus the shared base
    _, fq, _, _ = read_glb_morph_targets(b)
    assert np.abs(fq - clip).max() < 5e-6
    a = write_animated_glb(tmp_path / "f.glb", verts[:, :n], tpl.faces, fps=24)
    b = write_animated_glb(tmp_path / "q.glb", verts[:, :n], tpl.faces, fps=24, quantize=True)
    _, fa, _, ta = read_glb_morph_targets(a)
    _, fq, faces_q, tq = read_glb_morph_targets(b)
    assert np.array_equal(faces_q, tpl.faces) and np.allclose(tq, ta)
    assert np.abs(fq - verts[:, :n]).max() < 5e-6 and np.abs(fa - verts[:, :n]).max() < 1e-7
    tex = np.zeros((3, 8, 8, 3), np.uint8)
    d = read_textured_glb(write_textured_glb(tmp_path / "tq.glb", verts, faces, uv, tex, quantize=True))
    assert np.abs(d["frames"] - verts).max() < 5e-6 and np.abs(d["uv"] - uv).max() < 2e-5


def test_glb_normals_are_unit_even_on_zero_area_mouth_fill(tmp_path, tpl, layout):
    """The mouth fill at rest sits on zero-area triangles: its normals still have unit length
    (glTF NORMAL and OBJ vn), taken from the lips around it."""
    from animateme.export.gltf import write_textured_glb
    from animateme.export.meshes import write_textured_obj

    verts, faces, uv = _textured_frames(tpl, layout)
    g, blob = _load(write_textured_glb(tmp_path / "t.glb", verts, faces, uv, np.zeros((8, 8, 3), np.uint8)))
    for m in g.meshes:
        nrm = decode_accessor(g, blob, m.primitives[0].attributes.NORMAL)
        assert np.abs(np.linalg.norm(nrm, axis=1) - 1).max() < 1e-5
    obj, _, _ = write_textured_obj(tmp_path / "t.obj", verts[0], faces, uv, np.zeros((8, 8, 3), np.uint8))
    vn = np.array([[float(x) for x in ln.split()[1:]] for ln in obj.read_text().splitlines() if ln.startswith("vn ")])
    assert len(vn) == len(verts[0]) and np.abs(np.linalg.norm(vn, axis=1) - 1).max() < 1e-4
    # the fill vertices face forward like the lips they sit between (not +z by default alone)
    fill = vn[tpl.vertices.shape[0]:]
    assert (fill[:, 2] > 0.5).all()


def test_write_sequence_ply_and_obj(tmp_path, anim):
    from animateme.export.meshes import write_sequence
    from animateme.mesh import io

    frames, f = anim
    paths = write_sequence(tmp_path / "ply", frames[:3], f)
    assert [x.name for x in paths] == ["frame_000.ply", "frame_001.ply", "frame_002.ply"]
    for k, p in enumerate(paths):
        v, faces = io.read_mesh(p)
        np.testing.assert_array_equal(v, frames[k])
        np.testing.assert_array_equal(faces, f)
    objs = write_sequence(tmp_path / "obj", frames[:2], f, fmt="obj", prefix="smile")
    assert [x.name for x in objs] == ["smile_000.obj", "smile_001.obj"]
    v, faces = io.read_mesh(objs[1])
    np.testing.assert_allclose(v, frames[1], atol=1e-6)
    np.testing.assert_array_equal(faces, f)
    with pytest.raises(AnimateMeError, match="fmt"):
        write_sequence(tmp_path, frames, f, fmt="stl")


def test_write_index_references_files(tmp_path):
    (tmp_path / "a.mp4").write_bytes(b"x")
    entries = [
        {"title": "high_smile <s0>", "video": "a.mp4", "gif": "a.gif", "glb": "a.glb",
         "details": {"intensity": 0.75, "seed": 3}},
        {"title": "gif only", "video": tmp_path / "b.gif", "details": "frames: 40"},
    ]
    p = write_index(tmp_path, entries, title="AnimateMe demo & results")
    assert p == tmp_path / "index.html"
    s = p.read_text()
    assert s.startswith("<!DOCTYPE html>")
    assert '<video controls autoplay loop muted playsinline preload="auto" src="a.mp4"><img src="a.gif"' in s
    assert 'href="a.glb" download' in s and '<img src="b.gif"' in s
    assert "high_smile &lt;s0&gt;" in s and "AnimateMe demo &amp; results" in s
    assert "<td>0.75</td>" in s and "frames: 40" in s
    assert "http://" not in s and "https://" not in s  # no network assets
    with pytest.raises(AnimateMeError, match="entries"):
        write_index(tmp_path, [{"title": "x", "vidoe": "a.mp4"}])
