"""Export files: animated GLB round trip (+ optional Khronos validator), per-frame meshes, HTML."""
from __future__ import annotations

import json
import os
import shutil
import subprocess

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


def _validator_script():
    node = shutil.which("node")
    if node is None:
        return None
    r = subprocess.run([node, "-e", "require.resolve('gltf-validator')"], capture_output=True,
                       env=os.environ.copy(), timeout=30)
    return node if r.returncode == 0 else None


def test_khronos_gltf_validator_when_available(tmp_path, anim):
    """Runs the npm `gltf-validator` (set NODE_PATH to its node_modules) if it is installed."""
    node = _validator_script()
    if node is None:
        pytest.skip("node + npm gltf-validator not installed (npm i gltf-validator; set NODE_PATH)")
    frames, f = anim
    p = write_animated_glb(tmp_path / "v.glb", frames, f)
    js = ("const v=require('gltf-validator');const fs=require('fs');"
          "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])))"
          ".then(r=>{console.log(JSON.stringify(r.issues));}).catch(e=>{console.error(e);process.exit(1);});")
    r = subprocess.run([node, "-e", js, str(p)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    issues = json.loads(r.stdout)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


def test_write_sequence_ply_and_obj(tmp_path, anim):
    io = pytest.importorskip("animateme.mesh.io")
    from animateme.export.meshes import write_sequence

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
    assert '<video autoplay loop muted playsinline preload="auto" src="a.mp4"><img src="a.gif"' in s
    assert 'href="a.glb" download' in s and '<img src="b.gif"' in s
    assert "high_smile &lt;s0&gt;" in s and "AnimateMe demo &amp; results" in s
    assert "<td>0.75</td>" in s and "frames: 40" in s
    assert "http://" not in s and "https://" not in s  # no network assets
    with pytest.raises(AnimateMeError, match="entries"):
        write_index(tmp_path, [{"title": "x", "vidoe": "a.mp4"}])
