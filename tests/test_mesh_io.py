"""animateme.mesh.io: PLY/OBJ reading and writing, triangulation, validation errors."""
from __future__ import annotations

import struct

import numpy as np
import pytest
import trimesh

from animateme.errors import AnimateMeError
from animateme.mesh import read_mesh, read_ply_vertices, validate_mesh, write_mesh


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.08)
    rng = np.random.default_rng(0)
    v = (m.vertices + rng.normal(scale=1e-3, size=m.vertices.shape)).astype(np.float32)
    return v, np.asarray(m.faces, dtype=np.int64)


def _write_binary_ply(path, verts, polys, *, endian="<", vtype="d", extra_vertex=True,
                      count_type="B", index_type="i", list_name="vertex_indices", face_extra=False):
    """Hand-made binary PLY with unusual properties (doubles, normals, colours, int counts)."""
    names = {"B": "uchar", "i": "int", "I": "uint", "d": "double", "f": "float"}
    fmt = "binary_little_endian" if endian == "<" else "binary_big_endian"
    head = ["ply", f"format {fmt} 1.0", "comment hand made", f"element vertex {len(verts)}"]
    head += [f"property {names[vtype]} {c}" for c in "xyz"]
    if extra_vertex:
        head += ["property float nx", "property float ny", "property float nz", "property uchar red"]
    head += [f"element face {len(polys)}", f"property list {names[count_type]} {names[index_type]} {list_name}"]
    if face_extra:
        head += ["property int flags"]
    head += ["end_header"]
    out = bytearray(("\n".join(head) + "\n").encode())
    for v in verts:
        out += struct.pack(endian + vtype * 3, *map(float, v))
        if extra_vertex:
            out += struct.pack(endian + "fffB", 0.0, 0.0, 1.0, 200)
    for p in polys:
        out += struct.pack(endian + count_type + index_type * len(p), len(p), *p)
        if face_extra:
            out += struct.pack(endian + "i", 7)
    path.write_bytes(bytes(out))


def test_binary_ply_round_trip_is_bit_exact(tmp_path):
    v, f = _sphere()
    p = tmp_path / "m.ply"
    write_mesh(p, v, f)
    v2, f2 = read_mesh(p)
    assert v2.dtype == np.float32 and f2.dtype == np.int64
    assert v2.tobytes() == v.tobytes()
    assert np.array_equal(f2, f)
    assert np.array_equal(read_ply_vertices(p, expected_n=len(v)), v)
    # interoperability: trimesh reads our file with identical vertex order
    tm = trimesh.load(p, process=False)
    assert np.array_equal(np.asarray(tm.vertices, np.float32), v)
    assert np.array_equal(tm.faces, f)


def test_ascii_ply_round_trip_float32_precision(tmp_path):
    v, f = _sphere()
    p = tmp_path / "m_ascii.ply"
    write_mesh(p, v, f, binary=False)
    assert b"format ascii" in p.read_bytes()[:100]
    v2, f2 = read_mesh(p)
    assert np.max(np.abs(v2 - v)) <= np.finfo(np.float32).eps * np.abs(v).max()
    assert np.array_equal(f2, f)
    assert np.array_equal(read_ply_vertices(p), v2)


def test_obj_round_trip_and_obj_syntax(tmp_path):
    v, f = _sphere()
    p = tmp_path / "m.obj"
    write_mesh(p, v, f)
    v2, f2 = read_mesh(p)
    assert np.array_equal(v2, v) and np.array_equal(f2, f)
    # slashes, negative indices, a quad and comments
    q = tmp_path / "q.obj"
    q.write_text(
        "# quad\nv 0 0 0\nv 1 0 0\nvn 0 0 1\nv 1 1 0\nv 0 1 0\nvt 0 0\n"
        "f 1/1/1 2/1/1 3/1/1 4/1/1\nf -4 -2 -1\n"
    )
    v3, f3 = read_mesh(q)
    assert v3.shape == (4, 3)
    assert f3.tolist() == [[0, 1, 2], [0, 2, 3], [0, 2, 3]]


@pytest.mark.parametrize("endian", ["<", ">"])
def test_binary_ply_unusual_properties_and_polygons(tmp_path, endian):
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0.5, 0], [0.5, 2, 0.1]], float) * 0.01
    polys = [[0, 1, 2, 3], [1, 4, 2], [3, 2, 4, 5, 0]]
    p = tmp_path / "odd.ply"
    _write_binary_ply(p, verts, polys, endian=endian, count_type="i", index_type="I",
                      list_name="vertex_index", face_extra=True)
    v, f = read_mesh(p)
    assert np.array_equal(v, verts.astype(np.float32))
    assert f.tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 2], [3, 2, 4], [3, 4, 5], [3, 5, 0]]
    assert np.array_equal(read_ply_vertices(p, expected_n=6), verts.astype(np.float32))


def test_binary_ply_uniform_quads_fast_path(tmp_path):
    verts = np.random.default_rng(1).random((9, 3))
    quads = [[0, 1, 4, 3], [1, 2, 5, 4], [3, 4, 7, 6], [4, 5, 8, 7]]
    p = tmp_path / "quads.ply"
    _write_binary_ply(p, verts, quads, vtype="f", extra_vertex=False)
    v, f = read_mesh(p)
    assert np.allclose(v, verts, atol=1e-7)
    assert f.shape == (8, 3)
    assert f[:2].tolist() == [[0, 1, 4], [0, 4, 3]]


def test_ascii_ply_quads_and_mixed_polygons(tmp_path):
    p = tmp_path / "mixed.ply"
    p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
        "property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 2 0\n4 0 1 2 3\n3 2 4 3\n"
    )
    v, f = read_mesh(p)
    assert v.shape == (5, 3)
    assert f.tolist() == [[0, 1, 2], [0, 2, 3], [2, 4, 3]]


def test_trimesh_written_ply_is_read(tmp_path):
    m = trimesh.creation.box()
    p = tmp_path / "box.ply"
    m.export(p)
    v, f = read_mesh(p)
    assert np.allclose(v, m.vertices) and np.array_equal(f, m.faces)


# ------------------------------------------------------------------ errors
def _ply_text(vert_lines, face_lines):
    return (
        f"ply\nformat ascii 1.0\nelement vertex {len(vert_lines)}\nproperty float x\nproperty float y\n"
        f"property float z\nelement face {len(face_lines)}\nproperty list uchar int vertex_indices\n"
        "end_header\n" + "".join(s + "\n" for s in vert_lines + face_lines)
    )


def test_missing_file_error(tmp_path):
    p = tmp_path / "nope.ply"
    with pytest.raises(AnimateMeError, match=r"nope\.ply: expected a mesh file, found no such file"):
        read_mesh(p)
    with pytest.raises(AnimateMeError, match="no such file"):
        read_ply_vertices(p)


def test_unknown_suffix_and_bad_header(tmp_path):
    with pytest.raises(AnimateMeError, match=r"expected a \.ply or \.obj"):
        read_mesh(tmp_path / "m.stl")
    p = tmp_path / "bad.ply"
    p.write_bytes(b"hello world")
    with pytest.raises(AnimateMeError, match=r"bad\.ply: expected a PLY file starting with 'ply'"):
        read_mesh(p)


def test_no_faces_error(tmp_path):
    p = tmp_path / "pts.ply"
    p.write_text(_ply_text(["0 0 0", "1 0 0", "0 1 0"], []))
    with pytest.raises(AnimateMeError, match=r"pts\.ply: expected at least one face, found none"):
        read_mesh(p)
    assert read_ply_vertices(p).shape == (3, 3)  # a point cloud is fine for the vertex fast path


def test_non_finite_error(tmp_path):
    p = tmp_path / "nan.ply"
    p.write_text(_ply_text(["0 0 0", "nan 0 0", "0 1 0"], ["3 0 1 2"]))
    with pytest.raises(AnimateMeError, match=r"nan\.ply: expected finite vertex coordinates, found 1 .*vertex 1"):
        read_mesh(p)
    with pytest.raises(AnimateMeError, match="finite"):
        read_ply_vertices(p)


def test_index_out_of_range_error(tmp_path):
    p = tmp_path / "oob.ply"
    p.write_text(_ply_text(["0 0 0", "1 0 0", "0 1 0"], ["3 0 1 3"]))
    with pytest.raises(AnimateMeError, match=r"oob\.ply: expected face indices in \[0, 2\], found indices in \[0, 3\]"):
        read_mesh(p)


def test_truncated_binary_error(tmp_path):
    v, f = _sphere()
    p = tmp_path / "cut.ply"
    write_mesh(p, v, f)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 3])
    with pytest.raises(AnimateMeError, match=r"cut\.ply: expected .* found a truncated file"):
        read_mesh(p)


def test_validate_against_template(tmp_path):
    v, f = _sphere()
    validate_mesh(v, f, source="ok", template_faces=f, n_vertices=len(v))
    with pytest.raises(AnimateMeError, match=rf"s1: expected {len(v)} vertices \(the template's\), found {len(v) - 1}"):
        validate_mesh(v[:-1], f[f.max(axis=1) < len(v) - 1], source="s1", n_vertices=len(v))
    f2 = f.copy()
    f2[5] = f2[5][::-1]
    with pytest.raises(AnimateMeError, match=r"s2: expected the template's faces, found 1 different faces \(first: face 5\)"):
        validate_mesh(v, f2, source="s2", template_faces=f)
    with pytest.raises(AnimateMeError, match=rf"s3: expected the template's {len(f)} faces, found {len(f) - 1} faces"):
        validate_mesh(v, f[:-1], source="s3", template_faces=f)
    p = tmp_path / "short.ply"
    write_mesh(p, v, f)
    with pytest.raises(AnimateMeError, match=rf"short\.ply: expected {len(v) + 1} vertices"):
        read_ply_vertices(p, expected_n=len(v) + 1)


def test_write_is_atomic_and_validates(tmp_path):
    v, f = _sphere()
    p = tmp_path / "sub" / "out.ply"
    write_mesh(p, v, f)
    before = p.read_bytes()
    bad = v.copy()
    bad[0, 0] = np.inf
    with pytest.raises(AnimateMeError, match="finite"):
        write_mesh(p, bad, f)
    assert p.read_bytes() == before
    assert [x.name for x in p.parent.iterdir()] == ["out.ply"]  # no temp files left behind


def test_crlf_header_ascii_ply(tmp_path):
    p = tmp_path / "crlf.ply"
    p.write_bytes(_ply_text(["0 0 0", "1 0 0", "0 1 0"], ["3 0 1 2"]).replace("\n", "\r\n").encode())
    v, f = read_mesh(p)
    assert v.shape == (3, 3) and f.tolist() == [[0, 1, 2]]


def test_writer_checks_of_faces_and_frames():
    """mesh.io.check_face_array / check_frame_array: the one check every writer uses."""
    from animateme.mesh.io import check_face_array, check_frame_array

    f = check_face_array(np.array([[0, 1, 2], [2, 1, 3]], np.int32), 4)
    assert f.dtype == np.int64 and f.tolist() == [[0, 1, 2], [2, 1, 3]]
    assert check_face_array(np.zeros((0, 3), np.int64)).shape == (0, 3)
    with pytest.raises(AnimateMeError, match=r"faces: expected int \[F,3\] with F>0"):
        check_face_array(np.zeros((0, 3), np.int64), nonempty=True)
    with pytest.raises(AnimateMeError, match=r"mesh faces: expected int \[F,3\], found float64"):
        check_face_array(np.zeros((2, 3)), source="mesh faces")
    with pytest.raises(AnimateMeError, match=r"expected vertex indices in \[0, 3\), found \[0, 3\]"):
        check_face_array([[0, 1, 3]], 3)
    assert check_frame_array(np.zeros((5, 3))).shape == (1, 5, 3)
    with pytest.raises(AnimateMeError, match=r"frames: expected float \[K,N,3\] with K>0, N>0"):
        check_frame_array(np.zeros((2, 0, 3)), nonempty_vertices=True)
