"""Mesh file I/O: PLY (ASCII, binary little/big endian) and OBJ, plus validation.

The PLY reader is a small numpy parser (``np.frombuffer`` on the binary body), fast enough to read
whole datasets frame by frame (docs/NOTES.md "Mesh core"). Vertex order is kept exactly; polygons
with more than 3 corners are fan-triangulated ``(p0, p_i, p_{i+1})`` in file order.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from animateme.errors import AnimateMeError
from animateme.utils import atomic_path

_PLY_TYPES = {
    "char": "i1", "int8": "i1",
    "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4",
    "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}
_FACE_LIST_NAMES = ("vertex_indices", "vertex_index")


# ---------------------------------------------------------------------------- validation
def check_face_array(faces, n_vertices: int | None = None, *, source: str = "faces",
                     nonempty: bool = False) -> np.ndarray:
    """Integer triangle faces [F, 3] (F > 0 with ``nonempty``) indexing ``n_vertices`` vertices
    (unchecked when None) as int64, else one AnimateMeError naming ``source``. The writers' check
    (``validate_mesh`` is the readers' fuller one)."""
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or (nonempty and f.shape[0] == 0) or not np.issubdtype(f.dtype, np.integer):
        raise AnimateMeError(f"{source}: expected int [F,3]{' with F>0' if nonempty else ''}, found {f.dtype} "
                             f"shape {list(f.shape)}")
    if n_vertices is not None and f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise AnimateMeError(f"{source}: expected vertex indices in [0, {n_vertices}), found [{f.min()}, {f.max()}]")
    return f.astype(np.int64, copy=False)


def check_frame_array(frames, *, source: str = "frames", nonempty_vertices: bool = False) -> np.ndarray:
    """Frames [K, N, 3] (one [N, 3] frame becomes K = 1) with K > 0 (and N > 0 with
    ``nonempty_vertices``), else one AnimateMeError naming ``source``; returned as an array."""
    fr = np.asarray(frames)
    if fr.ndim == 2:
        fr = fr[None]
    if fr.ndim != 3 or fr.shape[-1] != 3 or fr.shape[0] == 0 or (nonempty_vertices and fr.shape[1] == 0):
        raise AnimateMeError(f"{source}: expected float [K,N,3] with K>0{', N>0' if nonempty_vertices else ''}, "
                             f"found shape {list(np.shape(frames))}")
    return fr


def validate_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    source: str = "mesh",
    template_faces: np.ndarray | None = None,
    n_vertices: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Check a mesh; raise a one-line AnimateMeError naming ``source`` on the first problem.

    Args:
        vertices: float [N, 3] (metres).
        faces: int [F, 3].
        source: file or field name used in messages.
        template_faces: if given, faces must equal these exactly (same topology).
        n_vertices: if given, N must equal it.

    Returns:
        (vertices float32 [N, 3], faces int64 [F, 3]).
    """
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise AnimateMeError(f"{source}: expected vertices of shape [N, 3], found {list(v.shape)}")
    if not np.issubdtype(v.dtype, np.number):
        raise AnimateMeError(f"{source}: expected numeric vertex coordinates, found dtype {v.dtype}")
    n = v.shape[0]
    if n_vertices is not None and n != int(n_vertices):
        raise AnimateMeError(f"{source}: expected {int(n_vertices)} vertices (the template's), found {n}")
    if f.size == 0:
        raise AnimateMeError(f"{source}: expected at least one face, found none")
    if f.ndim != 2 or f.shape[1] != 3:
        raise AnimateMeError(f"{source}: expected triangle faces of shape [F, 3], found {list(f.shape)}")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.issubdtype(f.dtype, np.floating) or not np.all(np.mod(f, 1) == 0):
            raise AnimateMeError(f"{source}: expected integer face indices, found dtype {f.dtype}")
    v32 = np.ascontiguousarray(v, dtype=np.float32)
    finite = np.isfinite(v32)
    if not finite.all():
        bad = np.flatnonzero(~finite.all(axis=1))
        raise AnimateMeError(
            f"{source}: expected finite vertex coordinates, found {len(bad)} vertices with NaN/inf "
            f"(first: vertex {int(bad[0])})"
        )
    f64 = np.ascontiguousarray(f, dtype=np.int64)
    lo, hi = int(f64.min()), int(f64.max())
    if lo < 0 or hi >= n:
        raise AnimateMeError(
            f"{source}: expected face indices in [0, {n - 1}], found indices in [{lo}, {hi}]"
        )
    if template_faces is not None:
        tf = np.asarray(template_faces, dtype=np.int64).reshape(-1, 3)
        if tf.shape != f64.shape:
            raise AnimateMeError(
                f"{source}: expected the template's {tf.shape[0]} faces, found {f64.shape[0]} faces"
            )
        diff = np.flatnonzero((tf != f64).any(axis=1))
        if diff.size:
            raise AnimateMeError(
                f"{source}: expected the template's faces, found {diff.size} different faces "
                f"(first: face {int(diff[0])})"
            )
    return v32, f64


# ---------------------------------------------------------------------------- public API
def read_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY or OBJ mesh.

    Returns:
        (vertices float32 [N, 3] in file units, faces int64 [F, 3]); polygons fan-triangulated.
    Raises:
        AnimateMeError on missing/unreadable/malformed files, no faces, non-finite coordinates
        or out-of-range face indices.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".ply", ".obj"):
        raise AnimateMeError(f"{path}: expected a .ply or .obj mesh file, found suffix '{path.suffix}'")
    data = _read_bytes(path)
    if suffix == ".ply":
        vertices, faces = _parse_ply(data, path, need_faces=True)
    else:
        vertices, faces = _parse_obj(data, path)
    return validate_mesh(vertices, faces, source=str(path))


def read_ply_vertices(path: str | os.PathLike, expected_n: int | None = None) -> np.ndarray:
    """Fast path: only the vertex positions of a PLY file, float32 [N, 3].

    For binary files only the header and the vertex block are read from disk.
    Raises AnimateMeError when missing/malformed, non-finite, or N != ``expected_n``.
    """
    path = Path(path)
    with _mesh_file_errors(path), open(path, "rb") as fh:
        head = fh.read(4096)
        end = head.find(b"end_header")
        while end < 0:
            more = fh.read(65536)
            if not more:
                break
            head += more
            end = head.find(b"end_header")
        if end < 0:
            raise AnimateMeError(f"{path}: expected a PLY header ending in 'end_header', found none")
        fmt, elements, body_start = _parse_ply_header(head, path)
        if fmt == "ascii":
            rest = fh.read()
            verts, _ = _parse_ply(head + rest, path, need_faces=False)
        else:
            offset = body_start
            verts = None
            for name, count, props in elements:
                if any(p[1] == "list" for p in props):
                    break  # variable-size element before the vertices: full parse
                dt = _element_dtype(props, fmt)
                if name == "vertex":
                    fh.seek(offset)
                    nbytes = dt.itemsize * count
                    buf = fh.read(nbytes)
                    if len(buf) < nbytes:
                        raise AnimateMeError(
                            f"{path}: expected {count} vertices ({nbytes} bytes), found a truncated file"
                        )
                    verts = _xyz(np.frombuffer(buf, dtype=dt, count=count), path)
                    break
                offset += dt.itemsize * count
            if verts is None:
                fh.seek(0)
                verts, _ = _parse_ply(fh.read(), path, need_faces=False)
    if expected_n is not None and verts.shape[0] != int(expected_n):
        raise AnimateMeError(f"{path}: expected {int(expected_n)} vertices (the template's), found {verts.shape[0]}")
    if not np.isfinite(verts).all():
        bad = np.flatnonzero(~np.isfinite(verts).all(axis=1))
        raise AnimateMeError(
            f"{path}: expected finite vertex coordinates, found {len(bad)} vertices with NaN/inf "
            f"(first: vertex {int(bad[0])})"
        )
    return verts


def write_mesh(
    path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, binary: bool = True
) -> None:
    """Write a mesh atomically; format by suffix (.ply binary little-endian float32 or ASCII; .obj).

    Args:
        vertices: float [N, 3]; faces: int [F, 3].
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".ply", ".obj"):
        raise AnimateMeError(f"{path}: expected a .ply or .obj output path, found suffix '{path.suffix}'")
    v, f = validate_mesh(vertices, faces, source=str(path))
    if suffix == ".ply":
        payload = _ply_bytes(v, f, binary)
    else:
        payload = _obj_bytes(v, f)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(payload)


# ---------------------------------------------------------------------------- PLY parsing
@contextlib.contextmanager
def _mesh_file_errors(path: Path):
    """Turn the OS errors of opening/reading ``path`` into one-line AnimateMeErrors."""
    try:
        yield
    except FileNotFoundError:
        raise AnimateMeError(f"{path}: expected a mesh file, found no such file") from None
    except IsADirectoryError:
        raise AnimateMeError(f"{path}: expected a mesh file, found a directory") from None
    except PermissionError:
        raise AnimateMeError(f"{path}: expected a readable mesh file, found permission denied") from None
    except OSError as exc:
        raise AnimateMeError(f"{path}: expected a readable mesh file, found {exc.strerror or exc}") from None


def _read_bytes(path: Path) -> bytes:
    with _mesh_file_errors(path):
        return path.read_bytes()


def _parse_ply_header(data: bytes, path: Path):
    """Returns (format, elements [(name, count, props)], body offset). props entries are
    (name, dtype_str) or (name, 'list', count_dtype_str, item_dtype_str)."""
    if not data.startswith(b"ply"):
        raise AnimateMeError(f"{path}: expected a PLY file starting with 'ply', found {data[:8]!r}")
    end = data.find(b"end_header")
    if end < 0:
        raise AnimateMeError(f"{path}: expected a PLY header ending in 'end_header', found none")
    nl = data.find(b"\n", end)
    body = len(data) if nl < 0 else nl + 1
    try:
        lines = data[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise AnimateMeError(f"{path}: expected an ASCII PLY header, found non-ASCII bytes") from None
    fmt = None
    elements: list = []
    for raw in lines[1:]:
        tok = raw.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        key = tok[0]
        try:
            if key == "format":
                fmt = {"ascii": "ascii", "binary_little_endian": "<", "binary_big_endian": ">"}[tok[1]]
            elif key == "element":
                elements.append((tok[1], int(tok[2]), []))
            elif key == "property":
                if not elements:
                    raise ValueError("property before element")
                if tok[1] == "list":
                    elements[-1][2].append((tok[4], "list", _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
                else:
                    elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise ValueError(f"unknown keyword {key!r}")
        except (KeyError, IndexError, ValueError) as exc:
            raise AnimateMeError(f"{path}: expected a valid PLY header line, found {raw.strip()!r} ({exc})") from None
    if fmt is None:
        raise AnimateMeError(f"{path}: expected a PLY 'format' line, found none")
    return fmt, elements, body


def _element_dtype(props, fmt: str) -> np.dtype:
    bo = "<" if fmt == "ascii" else fmt
    return np.dtype([(f"p{i}_{p[0]}", bo + p[1]) for i, p in enumerate(props)])


def _xyz(arr: np.ndarray, path: Path) -> np.ndarray:
    names = {n.split("_", 1)[1]: n for n in arr.dtype.names}
    try:
        cols = [arr[names[c]] for c in ("x", "y", "z")]
    except KeyError:
        raise AnimateMeError(f"{path}: expected vertex properties x, y, z, found {sorted(names)}") from None
    out = np.empty((arr.shape[0], 3), dtype=np.float32)
    for i, c in enumerate(cols):
        out[:, i] = c
    return out


def _parse_ply(data: bytes, path: Path, need_faces: bool):
    fmt, elements, body = _parse_ply_header(data, path)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise AnimateMeError(f"{path}: expected a PLY 'vertex' element, found elements {names}")
    if fmt == "ascii":
        return _parse_ply_ascii(data[body:], elements, path, need_faces)
    return _parse_ply_binary(data, body, fmt, elements, path, need_faces)


def _face_list_index(props, path: Path) -> int:
    for i, p in enumerate(props):
        if p[1] == "list" and p[0] in _FACE_LIST_NAMES:
            return i
    for i, p in enumerate(props):
        if p[1] == "list":
            return i
    raise AnimateMeError(f"{path}: expected a face list property 'vertex_indices', found {[p[0] for p in props]}")


def _parse_ply_binary(data: bytes, offset: int, fmt: str, elements, path: Path, need_faces: bool):
    verts = None
    faces = None
    total = len(data)
    for name, count, props in elements:
        if verts is not None and (faces is not None or not need_faces):
            break
        has_list = any(p[1] == "list" for p in props)
        if not has_list:
            dt = _element_dtype(props, fmt)
            nbytes = dt.itemsize * count
            if offset + nbytes > total:
                raise AnimateMeError(
                    f"{path}: expected {count} '{name}' records ({nbytes} bytes), found a truncated file"
                )
            if name == "vertex":
                verts = _xyz(np.frombuffer(data, dtype=dt, count=count, offset=offset), path)
            offset += nbytes
            continue
        polys, offset = _read_list_element(data, offset, fmt, count, props, path, name)
        if name == "face":
            faces = polys
    if verts is None:
        raise AnimateMeError(f"{path}: expected a PLY 'vertex' element, found none readable")
    if faces is None:
        faces = np.zeros((0, 3), dtype=np.int64)
    return verts, faces


def _read_list_element(data: bytes, offset: int, fmt: str, count: int, props, path: Path, name: str):
    """Binary element with list properties. Returns (triangles int64 [F, 3] of its face list, new
    offset). Fast path: every record has the same list lengths (np.frombuffer)."""
    li = _face_list_index(props, path) if name == "face" else next(i for i, p in enumerate(props) if p[1] == "list")
    total = len(data)
    if count == 0:
        return np.zeros((0, 3), dtype=np.int64), offset
    # peek the list lengths of the first record
    fields = []
    pos = offset
    lengths = []
    for i, p in enumerate(props):
        if p[1] == "list":
            cdt = np.dtype(fmt + p[2])
            if pos + cdt.itemsize > total:
                raise AnimateMeError(f"{path}: expected {count} '{name}' records, found a truncated file")
            k = int(np.frombuffer(data, dtype=cdt, count=1, offset=pos)[0])
            lengths.append(k)
            idt = np.dtype(fmt + p[3])
            fields.append((f"c{i}", cdt))
            fields.append((f"l{i}", idt, (k,)) if k > 0 else (f"l{i}", idt, (0,)))
            pos += cdt.itemsize + k * idt.itemsize
        else:
            dt = np.dtype(fmt + p[1])
            fields.append((f"s{i}", dt))
            pos += dt.itemsize
    rec = np.dtype(fields)
    if offset + rec.itemsize * count <= total:
        arr = np.frombuffer(data, dtype=rec, count=count, offset=offset)
        list_ids = [i for i, p in enumerate(props) if p[1] == "list"]
        uniform = all(bool(np.all(arr[f"c{i}"] == k)) for i, k in zip(list_ids, lengths))
        if uniform:
            polys = arr[f"l{li}"].astype(np.int64, copy=False)
            return _triangulate_uniform(polys, path), offset + rec.itemsize * count
    # slow path: variable-length records
    polys_list = []
    pos = offset
    for _ in range(count):
        for i, p in enumerate(props):
            if p[1] == "list":
                cdt = np.dtype(fmt + p[2])
                idt = np.dtype(fmt + p[3])
                if pos + cdt.itemsize > total:
                    raise AnimateMeError(f"{path}: expected {count} '{name}' records, found a truncated file")
                k = int(np.frombuffer(data, dtype=cdt, count=1, offset=pos)[0])
                pos += cdt.itemsize
                if pos + k * idt.itemsize > total:
                    raise AnimateMeError(f"{path}: expected {count} '{name}' records, found a truncated file")
                if i == li:
                    polys_list.append(np.frombuffer(data, dtype=idt, count=k, offset=pos).astype(np.int64).tolist())
                pos += k * idt.itemsize
            else:
                pos += np.dtype(p[1]).itemsize
    return _triangulate_lists(polys_list, path), pos


def _parse_ply_ascii(body: bytes, elements, path: Path, need_faces: bool):
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise AnimateMeError(f"{path}: expected ASCII PLY data, found non-ASCII bytes") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    pos = 0
    verts = None
    faces = None
    for name, count, props in elements:
        if verts is not None and (faces is not None or not need_faces):
            break
        chunk = lines[pos:pos + count]
        if len(chunk) < count:
            raise AnimateMeError(f"{path}: expected {count} '{name}' lines, found {len(chunk)}")
        pos += count
        has_list = any(p[1] == "list" for p in props)
        if name == "vertex":
            if has_list:
                raise AnimateMeError(f"{path}: expected scalar vertex properties, found a list property")
            pnames = [p[0] for p in props]
            try:
                vals = np.asarray(" ".join(chunk).split(), dtype=np.float64)
                vals = vals.reshape(count, len(props))
            except ValueError:
                raise AnimateMeError(
                    f"{path}: expected {count} vertex lines of {len(props)} numbers, found malformed data"
                ) from None
            try:
                idx = [pnames.index(c) for c in ("x", "y", "z")]
            except ValueError:
                raise AnimateMeError(f"{path}: expected vertex properties x, y, z, found {pnames}") from None
            verts = vals[:, idx].astype(np.float32)
        elif name == "face":
            li = _face_list_index(props, path)
            only_list = len(props) == 1
            try:
                if only_list and count:
                    toks = " ".join(chunk).split()
                    k = int(toks[0])
                    arr = np.asarray(toks, dtype=np.int64)
                    if arr.size == count * (k + 1):
                        arr = arr.reshape(count, k + 1)
                        if np.all(arr[:, 0] == k):
                            faces = _triangulate_uniform(arr[:, 1:], path)
                            continue
                polys = []
                for ln in chunk:
                    t = ln.split()
                    j = 0
                    for i, p in enumerate(props):
                        if p[1] == "list":
                            k = int(t[j])
                            if i == li:
                                polys.append([int(x) for x in t[j + 1:j + 1 + k]])
                                if len(polys[-1]) != k:
                                    raise ValueError("short face line")
                            j += 1 + k
                        else:
                            j += 1
                faces = _triangulate_lists(polys, path)
            except (ValueError, IndexError):
                raise AnimateMeError(f"{path}: expected {count} face lines of integer indices, found malformed data") from None
    if verts is None:
        raise AnimateMeError(f"{path}: expected a PLY 'vertex' element, found none readable")
    if faces is None:
        faces = np.zeros((0, 3), dtype=np.int64)
    return verts, faces


# ---------------------------------------------------------------------------- triangulation
def _triangulate_uniform(polys: np.ndarray, path: Path) -> np.ndarray:
    """polys int [F, k] -> fan triangles int64 [F*(k-2), 3] (each polygon's triangles together)."""
    polys = np.asarray(polys, dtype=np.int64)
    k = polys.shape[1] if polys.ndim == 2 else 0
    if polys.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if k < 3:
        raise AnimateMeError(f"{path}: expected faces with at least 3 vertices, found faces with {k}")
    if k == 3:
        return np.ascontiguousarray(polys)
    i = np.arange(1, k - 1)
    tris = np.stack(
        [np.repeat(polys[:, :1], k - 2, axis=1), polys[:, i], polys[:, i + 1]], axis=2
    )  # [F, k-2, 3]
    return tris.reshape(-1, 3)


def _triangulate_lists(polys: list[list[int]], path: Path) -> np.ndarray:
    out: list[list[int]] = []
    for p in polys:
        if len(p) < 3:
            raise AnimateMeError(f"{path}: expected faces with at least 3 vertices, found a face with {len(p)}")
        p0 = p[0]
        for j in range(1, len(p) - 1):
            out.append([p0, p[j], p[j + 1]])
    if not out:
        return np.zeros((0, 3), dtype=np.int64)
    return np.asarray(out, dtype=np.int64)


# ---------------------------------------------------------------------------- OBJ
def _parse_obj(data: bytes, path: Path):
    try:
        text = data.decode("utf-8", errors="replace")
    except Exception:  # pragma: no cover
        raise AnimateMeError(f"{path}: expected a text OBJ file, found undecodable bytes") from None
    vals: list[str] = []
    polys: list[list[int]] = []
    nv = 0
    for lineno, ln in enumerate(text.splitlines(), start=1):
        if ln.startswith("v "):
            t = ln.split()
            if len(t) < 4:
                raise AnimateMeError(f"{path}: line {lineno}: expected 'v x y z', found {ln.strip()!r}")
            vals.extend(t[1:4])
            nv += 1
        elif ln.startswith("f "):
            t = ln.split()[1:]
            try:
                idx = [int(s.split("/", 1)[0]) for s in t]
            except ValueError:
                raise AnimateMeError(f"{path}: line {lineno}: expected 'f i j k' indices, found {ln.strip()!r}") from None
            poly = []
            for i in idx:
                if i > 0:
                    poly.append(i - 1)
                elif i < 0:
                    poly.append(nv + i)
                else:
                    raise AnimateMeError(f"{path}: line {lineno}: expected 1-based face indices, found 0")
            polys.append(poly)
    try:
        verts = np.asarray(vals, dtype=np.float64).reshape(-1, 3).astype(np.float32)
    except ValueError:
        raise AnimateMeError(f"{path}: expected numeric 'v' coordinates, found malformed data") from None
    return verts, _triangulate_lists(polys, path)


# ---------------------------------------------------------------------------- writers
def _ply_bytes(v: np.ndarray, f: np.ndarray, binary: bool) -> bytes:
    n, m = v.shape[0], f.shape[0]
    header = (
        "ply\n"
        f"format {'binary_little_endian' if binary else 'ascii'} 1.0\n"
        "comment written by animateme\n"
        f"element vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\n"
        f"element face {m}\n"
        "property list uchar int vertex_indices\n"
        "end_header\n"
    ).encode("ascii")
    if binary:
        fr = np.empty(m, dtype=[("n", "u1"), ("i", "<i4", (3,))])
        fr["n"] = 3
        fr["i"] = f
        return header + np.ascontiguousarray(v, dtype="<f4").tobytes() + fr.tobytes()
    # %.9g round-trips float32 exactly
    vt = "\n".join(f"{a:.9g} {b:.9g} {c:.9g}" for a, b, c in v.astype(np.float32).astype(np.float64).tolist())
    ft = "\n".join(f"3 {a} {b} {c}" for a, b, c in f.tolist())
    return header + (vt + "\n" + ft + ("\n" if m else "")).encode("ascii")


def _obj_bytes(v: np.ndarray, f: np.ndarray) -> bytes:
    vt = "\n".join(f"v {a:.9g} {b:.9g} {c:.9g}" for a, b, c in v.astype(np.float64).tolist())
    ft = "\n".join(f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f.tolist())
    return ("# written by animateme\n" + vt + "\n" + ft + "\n").encode("ascii")
