"""Contact sheets of a subject: the neutral face and the apex of every expression.

Faces are rendered by :func:`animateme.export.render.render_meshes` (shaded, fixed front
camera shared by all panels); matplotlib assembles the labelled grid. An optional second block
shows each apex's displacement magnitude from the neutral (mm) as a colour map.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import AnimateMeError
from ..utils import atomic_path


def apex_index(frames: np.ndarray) -> int:
    """Index of the frame farthest (mean vertex distance) from frame 0: ``frames`` [T,N,3]."""
    f = np.asarray(frames, dtype=np.float64)
    d = np.linalg.norm(f - f[:1], axis=2).mean(axis=1)
    return int(np.argmax(d))


def _boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Boundary loops of a triangle mesh as ordered vertex index arrays (longest first)."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    be = e[cnt[inv.ravel()] == 1]  # directed boundary edges (orientation of their face)
    nxt = {int(a): int(b) for a, b in be}
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, cur = [], start
        while cur not in seen and cur in nxt:
            seen.add(cur)
            loop.append(cur)
            cur = nxt[cur]
        if len(loop) >= 3:
            loops.append(np.asarray(loop, dtype=np.int64))
    return sorted(loops, key=len, reverse=True)


def _with_cavities(verts: np.ndarray, faces: np.ndarray, depth: float = 0.02):
    """Close every inner boundary loop (the mouth) with a dark cone pushed back by ``depth`` m,
    for display only. Returns (verts [B,N',3], faces [F',3], vertex colours [B,N',3])."""
    from ..export.render import DEFAULT_COLOR

    b, n, _ = verts.shape
    loops = _boundary_loops(faces)[1:]
    skin = np.asarray(DEFAULT_COLOR, dtype=np.float64).reshape(1, 3)
    if max(skin.max(), 0) > 1:
        skin = skin / 255.0
    new_v, new_f, new_c = [verts], [faces], [np.repeat(skin, n, 0)]
    k = n
    for loop in loops:
        m = len(loop)
        rim = verts[:, loop] - np.array([0, 0, 0.0005])
        back = verts[:, loop].mean(axis=1, keepdims=True) - np.array([0, 0, depth])
        new_v += [rim, back]
        idx = np.arange(m)
        tri = np.stack([k + idx, k + (idx + 1) % m, np.full(m, k + m)], axis=1)
        new_f += [tri, tri[:, [0, 2, 1]]]  # double-sided: visible whichever way the lips move
        new_c += [np.tile([[0.32, 0.12, 0.12]], (m, 1)), np.array([[0.08, 0.02, 0.02]])]
        k += m + 1
    cols = np.concatenate(new_c)
    return np.concatenate(new_v, axis=1), np.concatenate(new_f), np.broadcast_to(cols, (b,) + cols.shape)


def contact_sheet(neutral: np.ndarray, apexes: Sequence[np.ndarray], labels: Sequence[str],
                  faces: np.ndarray, out: str | os.PathLike, *, title: str | None = None,
                  size: int = 320, cols: int = 7, heatmap: bool = True, dpi: int = 100,
                  vmax_mm: float | None = None) -> Path:
    """Write a PNG grid: the neutral [N,3] then each apex [N,3] (metres) with ``labels``.

    With ``heatmap`` a second block colours every apex by its displacement from the neutral (mm).
    Returns the output path.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from ..export.render import camera_for, colormap_values, render_meshes

    neutral = np.asarray(neutral, dtype=np.float32)
    apexes = [np.asarray(a, dtype=np.float32) for a in apexes]
    if len(apexes) != len(labels):
        raise AnimateMeError(f"labels: expected {len(apexes)} labels, found {len(labels)}")
    verts = np.stack([neutral] + apexes)
    cam = camera_for(verts)
    cav_v, cav_f, cav_c = _with_cavities(verts, np.asarray(faces, dtype=np.int64))
    shaded = render_meshes(cav_v, cav_f, size=size, camera=cam, vertex_colors=cav_c, supersample=2)
    disp_mm = np.linalg.norm(verts - neutral[None], axis=2) * 1e3  # [1+E, N]
    panel_labels = ["neutral"] + [f"{l}\nmax {d.max():.1f} mm" for l, d in zip(labels, disp_mm[1:])]
    n = len(panel_labels)
    cols = max(1, min(cols, n))
    rows = int(np.ceil(n / cols))
    blocks = 2 if heatmap and apexes else 1
    if blocks == 2:
        vmax = float(vmax_mm) if vmax_mm else max(float(np.percentile(disp_mm[1:].max(axis=1), 90)), 1.0)
        cols_rgb = np.stack([colormap_values(d, vmin=0.0, vmax=vmax) for d in disp_mm])
        n0 = verts.shape[1]
        heat_c = np.array(cav_c)
        heat_c[:, :n0] = cols_rgb
        heat = render_meshes(cav_v, cav_f, size=size, camera=cam, vertex_colors=heat_c, supersample=2)
    h_in = size / dpi
    fig, axes = plt.subplots(rows * blocks, cols, figsize=(cols * h_in, rows * blocks * (h_in + 0.45)),
                             dpi=dpi, squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for i in range(n):
        r, c = divmod(i, cols)
        ax = axes[r, c]
        ax.imshow(shaded[i])
        ax.set_title(panel_labels[i], fontsize=9)
        if blocks == 2 and i > 0:
            ax2 = axes[rows + r, c]
            ax2.imshow(heat[i])
            ax2.set_title(f"{labels[i - 1]} |d| (mm)", fontsize=9)
    if blocks == 2:
        import matplotlib.cm as cm
        import matplotlib.colors as mcolors

        sm = cm.ScalarMappable(norm=mcolors.Normalize(0, vmax), cmap="viridis")
        ax0 = axes[rows, 0]
        cbar = fig.colorbar(sm, ax=ax0, fraction=0.8, aspect=12, location="left")
        cbar.set_label("displacement from neutral (mm)", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
        fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / (rows * blocks * (h_in + 0.45))))
    else:
        fig.tight_layout()
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=dpi, facecolor="white")
    plt.close(fig)
    return out


def contact_sheet_from_dir(root: str | os.PathLike, out: str | os.PathLike, subject: str | None = None,
                           units: str = "m", size: int = 320, heatmap: bool = True) -> Path:
    """Contact sheet of ``subject`` (default: the first) of a CoMA-layout dataset at ``root``:
    its neutral (frame 0 of the first sequence) and the apex frame (farthest from that
    sequence's first frame) of every expression, rigidly aligned to the neutral."""
    from ..mesh.io import read_mesh
    from .coma import UNITS, _scan

    root = Path(root)
    if units not in UNITS:
        raise AnimateMeError(f"units: expected one of m, cm, mm, found {units!r}")
    if not root.is_dir():
        raise AnimateMeError(f"{root}: expected a dataset directory, found no such directory")
    scan = _scan(root)
    if not scan:
        raise AnimateMeError(f"{root}: expected PLY frames under <root>/<subject>/<expression>/, found none")
    subjects = sorted({s for s, _, _ in scan})
    subject = subject or subjects[0]
    if subject not in subjects:
        raise AnimateMeError(f"--subject: expected one of {', '.join(subjects[:12])}"
                             f"{' ...' if len(subjects) > 12 else ''}, found {subject!r}")
    seqs = [(e, files) for s, e, files in scan if s == subject]
    meta_apex = _meta_apex(root)
    faces = None
    neutral = None
    apexes, labels = [], []
    for expr, files in seqs:
        frames = []
        for rel, *_ in files:
            v, f = read_mesh(root / rel)
            if faces is None:
                faces = f
            frames.append(v * UNITS[units])
        frames = np.stack(frames)
        if neutral is None:
            neutral = frames[0]
        k = meta_apex.get((subject, expr))
        if k is None or not 0 <= k < len(frames):
            aligned = np.stack([_align_to(f, frames[0]) for f in frames])
            k = apex_index(aligned)
        apex = _align_to(frames[k], frames[0])
        # express the apex relative to the common neutral (sequences may start differently)
        apexes.append(neutral + (apex - frames[0]))
        labels.append(expr)
    return contact_sheet(neutral, apexes, labels, faces, out, title=f"{subject}: neutral and apex frames",
                         size=size, heatmap=heatmap)


def _meta_apex(root: Path) -> dict:
    """{(subject, expression): 0-based apex frame} from an animateme synthetic ``meta.json``."""
    import json

    try:
        meta = json.loads((root / "meta.json").read_text())
        if meta.get("format") != "animateme.synthetic":
            return {}
        return {(s["subject"], s["expression"]): int(s["apex_frame"]) - 1 for s in meta["sequences"]}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def _align_to(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Rigid (Kabsch) alignment of ``x`` [N,3] onto ``ref`` [N,3] using the least-moving half."""
    x64, r64 = x.astype(np.float64), ref.astype(np.float64)
    w = np.ones(len(x64))
    for _ in range(2):
        mx, mr = (w[:, None] * x64).sum(0) / w.sum(), (w[:, None] * r64).sum(0) / w.sum()
        h = ((x64 - mx) * w[:, None]).T @ (r64 - mr)
        u, _, vt = np.linalg.svd(h)
        d = np.sign(np.linalg.det(vt.T @ u.T))
        rot = vt.T @ np.diag([1, 1, d]) @ u.T
        y = (x64 - mx) @ rot.T + mr
        res = np.linalg.norm(y - r64, axis=1)
        w = (res <= np.median(res)).astype(float)
    return y.astype(np.float32)
