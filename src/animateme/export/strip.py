"""One PNG per animation that shows the expression at a glance: neutral, mid, apex, and a heat map
of the per-vertex displacement at the apex (millimetres, with a colour bar), one row per sample.

The apex is the frame whose mean per-vertex displacement from the neutral is largest (for a
neutral -> apex animation, the last frame; for a timeline, its strongest key); "mid" is the frame
before the apex whose mean displacement is closest to half the apex's. Every panel of one strip
shares one camera, and every row shares one colour scale (0 .. the largest displacement).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import AnimateMeError
from ..utils import atomic_path

__all__ = ["key_frames", "render_strip", "write_strip"]

HEAT_CMAP = "inferno"


def key_frames(deformations: np.ndarray) -> tuple[int, int]:
    """(mid, apex) frame indices of one animation's deformations [K,N,3] (see the module doc)."""
    d = np.asarray(deformations, np.float64)
    if d.ndim != 3 or d.shape[-1] != 3 or d.shape[0] < 1:
        raise AnimateMeError(f"deformations: expected [K,N,3], found shape {list(d.shape)}")
    mag = np.linalg.norm(d, axis=-1).mean(axis=1)
    apex = int(np.argmax(mag))
    mid = int(np.argmin(np.abs(mag[:apex + 1] - mag[apex] / 2)))
    return mid, apex


def _colour_bar(height: int, vmax_mm: float, cmap: str, font_px: int) -> np.ndarray:
    """A vertical colour bar (bottom 0 mm, top ``vmax_mm``) with tick labels, uint8 [H, W, 3]."""
    from PIL import Image, ImageDraw

    from .render import _font, colormap_values

    bar_w, margin = max(12, height // 24), max(8, font_px)
    font = _font(font_px)
    ticks = np.linspace(0.0, vmax_mm, 5)
    labels = [f"{t:.1f}" if vmax_mm >= 2 else f"{t:.2f}" for t in ticks]
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    text_w = int(max(probe.textlength(s, font=font) for s in labels + ["mm"])) + 6
    W = margin + bar_w + 4 + text_w
    im = Image.new("RGB", (W, height), (255, 255, 255))
    top, bottom = margin + font_px + 4, height - margin
    span = max(1, bottom - top)
    colours = colormap_values(np.linspace(1.0, 0.0, span), 0.0, 1.0, cmap=cmap)
    bar = np.repeat(np.rint(colours * 255).astype(np.uint8)[:, None], bar_w, axis=1)
    im.paste(Image.fromarray(bar), (margin, top))
    draw = ImageDraw.Draw(im)
    draw.rectangle([margin - 1, top - 1, margin + bar_w, bottom], outline=(60, 60, 60))
    draw.text((margin, margin - 2), "mm", fill=(20, 20, 20), font=font)
    for t, s in zip(ticks, labels):
        y = bottom - (t / vmax_mm if vmax_mm > 0 else 0) * span
        draw.line([margin + bar_w, y, margin + bar_w + 3, y], fill=(60, 60, 60))
        draw.text((margin + bar_w + 6, y - font_px / 2 - 1), s, fill=(20, 20, 20), font=font)
    return np.asarray(im).copy()


def render_strip(animations: np.ndarray, faces: np.ndarray, *, size: int = 448, supersample: int = 2,
                 labels: Sequence[str] | None = None, title: str | None = None,
                 cmap: str = HEAT_CMAP) -> tuple[np.ndarray, dict]:
    """The strip image uint8 [H, W, 3] of animations float [S,K,N,3] (metres; frame 0 neutral)
    and what it shows: dict(mid, apex (per sample), vmax_mm)."""
    from .render import _font, camera_for, colormap_values, render_meshes, tile

    a = np.asarray(animations, np.float32)
    if a.ndim == 3:
        a = a[None]
    if a.ndim != 4 or a.shape[-1] != 3 or a.shape[1] < 1:
        raise AnimateMeError(f"animations: expected [S,K,N,3], found shape {list(np.shape(animations))}")
    S = a.shape[0]
    d = a - a[:, :1]
    picks = [key_frames(d[s]) for s in range(S)]
    disp_mm = np.stack([np.linalg.norm(d[s, apex], axis=-1) * 1000.0 for s, (_, apex) in enumerate(picks)])
    vmax = float(disp_mm.max()) if disp_mm.size and disp_mm.max() > 0 else 1.0
    cam = camera_for(a[0, 0])
    panels, names = [], []
    for s, (mid, apex) in enumerate(picks):
        meshes = np.stack([a[s, 0], a[s, mid], a[s, apex]])
        panels.extend(render_meshes(meshes, faces, size=size, camera=cam, supersample=supersample))
        heat = colormap_values(disp_mm[s], 0.0, vmax, cmap=cmap)
        panels.extend(render_meshes(a[s, apex], faces, size=size, camera=cam, supersample=supersample,
                                    vertex_colors=heat))
        who = f"{labels[s]}: " if labels else (f"sample {s}: " if S > 1 else "")
        names += [f"{who}neutral", f"mid (frame {mid})", f"apex (frame {apex})",
                  f"displacement at apex, max {disp_mm[s].max():.1f} mm"]
    grid = tile(np.stack(panels), cols=4, labels=names)
    font_px = max(10, min(18, size // 28))
    bar = _colour_bar(grid.shape[0], vmax, cmap, font_px)
    img = np.concatenate([grid, bar], axis=1)
    if title:
        from PIL import Image, ImageDraw

        head = Image.new("RGB", (img.shape[1], font_px + 12), (255, 255, 255))
        ImageDraw.Draw(head).text((6, 5), title, fill=(20, 20, 20), font=_font(font_px))
        img = np.concatenate([np.asarray(head), img], axis=0)
    return img, {"mid": [m for m, _ in picks], "apex": [x for _, x in picks], "vmax_mm": round(vmax, 4)}


def write_strip(path, animations, faces, **kw) -> dict:
    """Render :func:`render_strip` to ``path`` (.png, written atomically); returns what it shows."""
    from PIL import Image

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise AnimateMeError(f"{path}: expected a .png suffix, found {path.suffix or 'none'!r}")
    img, info = render_strip(animations, faces, **kw)
    with atomic_path(path) as tmp:
        Image.fromarray(img).save(tmp, format="PNG", optimize=True)
    return info
