"""Write an animation as one mesh file per frame (frame_000.ply, ...), via animateme.mesh.io."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import AnimateMeError
from ..mesh.io import check_face_array, check_frame_array

__all__ = ["write_sequence", "write_textured_obj", "write_textured_sequence"]


def write_sequence(out_dir, frames, faces, fmt: str = "ply", prefix: str = "frame",
                   binary: bool = True) -> list[Path]:
    """Write frames [K,N,3] (metres) with shared faces [F,3] as ``out_dir/{prefix}_{k:03d}.{fmt}``
    (fmt "ply" or "obj"; each file written atomically by animateme.mesh.io.write_mesh).
    Returns the K paths in frame order."""
    from ..mesh.io import write_mesh

    fmt = str(fmt).lower().lstrip(".")
    if fmt not in ("ply", "obj"):
        raise AnimateMeError(f"fmt: expected 'ply' or 'obj', found {fmt!r}")
    fr = check_frame_array(frames)
    f = check_face_array(faces)
    if not prefix or any(c in str(prefix) for c in "/\\\0"):
        raise AnimateMeError(f"prefix: expected a file-name prefix, found {prefix!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    width = max(3, len(str(fr.shape[0] - 1)))
    paths = []
    for k in range(fr.shape[0]):
        p = out / f"{prefix}_{k:0{width}d}.{fmt}"
        write_mesh(p, fr[k].astype(np.float32), f.astype(np.int64), binary=binary)
        paths.append(p)
    return paths


# ----------------------------------------------------------------------------- textured OBJ
def _png_bytes(image) -> bytes:
    import io

    from PIL import Image

    a = np.asarray(image)
    if a.ndim != 3 or a.shape[-1] != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise AnimateMeError(f"texture: expected an image [H,W,3], found shape {list(a.shape)}")
    if a.dtype != np.uint8:
        a = np.clip(np.rint(a * 255.0 if a.max(initial=0) <= 1.0 else a), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def write_textured_obj(path, vertices, faces, uv, texture, normals: bool = True,
                       material: str = "skin") -> tuple[Path, Path, Path]:
    """Write a textured mesh as ``path`` (.obj) + ``<stem>.mtl`` + ``<stem>.png`` side by side.

    vertices float [N,3] (metres); faces int [F,3]; uv float [N,2] in [0,1] (v up, the OBJ
    convention); texture uint8 [H,W,3] (or float in [0,1]). The OBJ has ``v``/``vt`` (and smooth
    ``vn`` with ``normals``) lines and ``f v/vt[/vn]`` faces referencing ``map_Kd <stem>.png``.
    Each file is written atomically. Returns (obj, mtl, png) paths.
    """
    from ..utils import write_bytes_atomic, write_text_atomic

    path = Path(path)
    if path.suffix.lower() != ".obj":
        raise AnimateMeError(f"{path}: expected a .obj suffix, found {path.suffix or 'none'!r}")
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or not np.all(np.isfinite(v)):
        raise AnimateMeError(f"vertices: expected finite float [N,3], found shape {list(v.shape)}")
    f = check_face_array(faces, len(v))
    t = np.asarray(uv, dtype=np.float64)
    if t.shape != (len(v), 2) or not np.all(np.isfinite(t)):
        raise AnimateMeError(f"uv: expected finite float [{len(v)},2], found shape {list(t.shape)}")
    if not material or any(c.isspace() for c in material):
        raise AnimateMeError(f"material: expected a name without spaces, found {material!r}")
    png = _png_bytes(texture)
    stem = path.stem
    mtl_path, png_path = path.with_suffix(".mtl"), path.with_suffix(".png")
    lines = [f"# animateme textured mesh: {len(v)} vertices, {len(f)} faces", f"mtllib {mtl_path.name}",
             f"o {stem}"]
    lines += [f"v {a:.7g} {b:.7g} {c:.7g}" for a, b, c in v]
    lines += [f"vt {a:.6f} {b:.6f}" for a, b in t]
    fi = f.astype(np.int64) + 1
    if normals:
        from .render import unit_vertex_normals

        lines += [f"vn {a:.5f} {b:.5f} {c:.5f}" for a, b, c in unit_vertex_normals(v, f.astype(np.int64))]
        lines += [f"usemtl {material}", "s 1"]
        lines += [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in fi]
    else:
        lines += [f"usemtl {material}", "s 1"]
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in fi]
    mtl = "\n".join(["# animateme material", f"newmtl {material}", "Ka 1.000 1.000 1.000",
                     "Kd 1.000 1.000 1.000", "Ks 0.050 0.050 0.050", "Ns 20", "d 1.0", "illum 2",
                     f"map_Kd {png_path.name}", ""])
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(png_path, png)
    write_text_atomic(mtl_path, mtl)
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path, mtl_path, png_path


def write_textured_sequence(out_dir, frames, faces, uv, textures, prefix: str = "frame",
                            normals: bool = True) -> list[Path]:
    """Per frame a textured OBJ + MTL + PNG: ``out_dir/{prefix}_{k:03d}.obj|.mtl|.png``.

    frames float [K,N,3]; faces int [F,3]; uv float [N,2]; textures uint8 [K,H,W,3] (or one
    [H,W,3] for all frames). Returns the K OBJ paths in frame order."""
    fr = check_frame_array(frames)
    tex = np.asarray(textures)
    if tex.ndim == 3:
        tex = np.broadcast_to(tex, (fr.shape[0],) + tex.shape)
    if tex.ndim != 4 or tex.shape[0] != fr.shape[0]:
        raise AnimateMeError(f"textures: expected [K,H,W,3] with K={fr.shape[0]}, found shape {list(np.shape(textures))}")
    if not prefix or any(c in str(prefix) for c in "/\\\0") or any(c.isspace() for c in str(prefix)):
        raise AnimateMeError(f"prefix: expected a file-name prefix without spaces, found {prefix!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    width = max(3, len(str(fr.shape[0] - 1)))
    paths = []
    for k in range(fr.shape[0]):
        p, _, _ = write_textured_obj(out / f"{prefix}_{k:0{width}d}.obj", fr[k], faces, uv, tex[k], normals=normals)
        paths.append(p)
    return paths
