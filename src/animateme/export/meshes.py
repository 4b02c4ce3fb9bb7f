"""Write an animation as one mesh file per frame (frame_000.ply, ...), via animateme.mesh.io."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import AnimateMeError

__all__ = ["write_sequence"]


def write_sequence(out_dir, frames, faces, fmt: str = "ply", prefix: str = "frame",
                   binary: bool = True) -> list[Path]:
    """Write frames [K,N,3] (metres) with shared faces [F,3] as ``out_dir/{prefix}_{k:03d}.{fmt}``
    (fmt "ply" or "obj"; each file written atomically by animateme.mesh.io.write_mesh).
    Returns the K paths in frame order."""
    from ..mesh.io import write_mesh

    fmt = str(fmt).lower().lstrip(".")
    if fmt not in ("ply", "obj"):
        raise AnimateMeError(f"fmt: expected 'ply' or 'obj', found {fmt!r}")
    fr = np.asarray(frames)
    if fr.ndim == 2:
        fr = fr[None]
    if fr.ndim != 3 or fr.shape[-1] != 3 or fr.shape[0] == 0:
        raise AnimateMeError(f"frames: expected float [K,N,3] with K>0, found shape {list(np.shape(frames))}")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise AnimateMeError(f"faces: expected int [F,3], found {f.dtype} shape {list(f.shape)}")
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
