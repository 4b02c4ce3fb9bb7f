"""Interactive 3D viewer of a generate / demo output folder: one self-contained ``viewer.html``.

Made with k3d (a maintained WebGL plotting library; its standalone snapshot embeds its own
three.js-based client, so the page works offline, from ``file://``, with nothing fetched). The
page shows, per sample side by side:

- the animated face (drag to orbit, scroll to zoom; K3D panel > Controls: "Play loop", the time
  slider to scrub, fps), and below it the per-vertex displacement from the neutral in mm as an
  animated heat map with a colour bar;
- the neutral and the apex as extra objects (K3D panel > Objects: switch them on, the animated
  face off, to compare);
- with a textured animation in the folder (``animation_textured.glb``), the textured face too
  (each frame's texture sampled at the vertices, the mouth interior included);
- the expression (or timeline) and the settings from ``metadata.json`` in a text box.

Data: ``animation.npz`` (preferred) or the ``animation.glb`` files, and ``metadata.json``. Key k
sits at time k / fps (the animation's fps), so the page plays at the MP4's speed.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import AnimateMeError
from ..expression import intensity_text
from ..utils import write_text_atomic

__all__ = ["load_output", "build_viewer", "view_folder", "VIEWER_NAME"]

VIEWER_NAME = "viewer.html"
SKIN = 0xCDAD99
BACKGROUND = 0xFFFFFF


def _read_meta(folder: Path) -> dict:
    p = folder / "metadata.json"
    if not p.is_file():
        return {}
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise AnimateMeError(f"{p}: expected JSON metadata, found unreadable data ({exc})") from None


def load_output(folder) -> dict:
    """The animations of a generate output folder: dict(animations float32 [S,K,N,3], faces,
    metadata, textured (None or dict(frames [K,N',3], faces, uv, textures [K,H,W,3])))."""
    from .gltf import read_glb_morph_targets, read_textured_glb

    folder = Path(folder)
    if not folder.is_dir():
        raise AnimateMeError(f"{folder}: expected an output folder of `animateme generate`, found "
                             f"{'a file' if folder.exists() else 'nothing'}")
    meta = _read_meta(folder)
    anims = faces = None
    npz = folder / "animation.npz"
    if npz.is_file():
        try:
            with np.load(npz, allow_pickle=False) as z:
                anims, faces = z["animations"].astype(np.float32), z["faces"].astype(np.int64)
                if not meta and "metadata" in z:
                    meta = json.loads(str(z["metadata"]))
        except (OSError, KeyError, ValueError) as exc:
            raise AnimateMeError(f"{npz}: expected animateme's animation.npz, found unreadable data ({exc})") from None
    elif (folder / "animation.glb").is_file():
        glbs = [folder / "animation.glb"] + sorted(folder.glob("sample_*/animation.glb"))
        frames = []
        for g in glbs:
            _, targets, faces, _ = read_glb_morph_targets(g)
            frames.append(targets)
        if len({f.shape for f in frames}) != 1:
            raise AnimateMeError(f"{folder}: expected the samples' GLBs to have one shape, found "
                                 f"{sorted({f.shape for f in frames})}")
        anims = np.stack(frames).astype(np.float32)
    textured = None
    tglb = folder / "animation_textured.glb"
    if not tglb.is_file():
        tglb = next(iter(sorted(folder.glob("animation_textured_*.glb"))), None)
    if tglb is not None and tglb.is_file():
        textured = read_textured_glb(tglb)
    if anims is None and textured is None:
        raise AnimateMeError(f"{folder}: expected animation.npz, animation.glb or animation_textured.glb "
                             "(an output folder of `animateme generate`), found none")
    return {"animations": anims, "faces": faces, "metadata": meta, "textured": textured}


def _describe(meta: dict, data: dict) -> str:
    """The text box: what was generated and how (HTML)."""
    import html

    lines = []
    if meta.get("timeline"):
        keys = ", ".join(f"{k}:" + ("+".join(f"{c}={w:g}" for c, w in e.items()) or "neutral")
                         for k, e in meta["timeline"])
        lines.append(f"<b>timeline</b> {html.escape(keys)}")
    elif meta.get("expression"):
        lines.append("<b>" + html.escape("+".join(f"{c}={w:g}" for c, w in meta["expression"].items())) + "</b>")
    a = data["animations"] if data["animations"] is not None else data["textured"]["frames"][None]
    S, K = a.shape[:2]
    fps = float(meta.get("fps", 24))
    parts = [intensity_text(meta) if "intensity" in meta else None,
             f"{K} frames at {fps:g} fps", f"{S} sample{'s' if S > 1 else ''}",
             f"{meta.get('sampler')}" + (f"-{meta.get('steps')}" if meta.get("sampler") == "ddim" else "")
             if meta.get("sampler") else None,
             f"seed {meta['seed']}" if "seed" in meta else None,
             f"temperature {meta['temperature']:g}" if "temperature" in meta else None,
             f"neutral {meta['neutral']}" if "neutral" in meta else None]
    lines.append(html.escape(", ".join(p for p in parts if p)))
    lines.append("drag: orbit, scroll: zoom; K3D panel &gt; Controls: Play loop / time slider; "
                 "Objects: neutral, apex. Bottom row: displacement from neutral (mm).")
    return "<br>".join(lines)


GRID = 2.0 ** -17   # vertex positions rounded to ~7.6 micrometres: zlib then packs them ~2x tighter


def _frames_dict(frames: np.ndarray, fps: float) -> dict:
    q = (np.rint(np.asarray(frames, np.float64) / GRID) * GRID).astype(np.float32)
    return {f"{k / fps:.6f}": np.ascontiguousarray(fr) for k, fr in enumerate(q)}


def _vertex_colours(frames, uv, textures) -> dict:
    """Per frame, each vertex's texture colour (bilinear at its uv), packed 0xRRGGBB uint32."""
    from .render import sample_texture

    out = []
    for tex in textures:
        rgb = sample_texture(np.asarray(tex, np.float64) / 255.0, np.asarray(uv, np.float64))
        c = np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint32)
        out.append((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2])
    return out


def build_viewer(folder, out=None, *, autoplay: bool = True, height: int = 720) -> Path:
    """Write the viewer page of output ``folder`` (default ``folder/viewer.html``); returns its path."""
    import k3d

    folder = Path(folder)
    data = load_output(folder)
    meta = data["metadata"]
    fps = float(meta.get("fps", 24)) or 24.0
    anims, faces = data["animations"], data["faces"]
    ref = anims[0, 0] if anims is not None else data["textured"]["frames"][0]
    lo, hi = ref.min(0), ref.max(0)
    w, h = float(hi[0] - lo[0]), float(hi[1] - lo[1])
    dx, dy = 1.15 * w, -1.12 * h
    plot = k3d.plot(grid_visible=False, axes_helper=0, background_color=BACKGROUND, camera_auto_fit=False,
                    menu_visibility=True, fps=fps, height=height, lighting=1.2, name="animateme viewer")
    col = 0
    heat_ids = []
    centre = (lo + hi) / 2
    if anims is not None:
        S = anims.shape[0]
        disp = np.linalg.norm(anims - anims[:, :1], axis=-1) * 1000.0        # mm [S,K,N]
        vmax = float(max(disp.max(), 1e-3))
        apex = disp.mean(axis=2).argmax(axis=1)
        tri = faces.astype(np.uint32)
        for s in range(S):
            off = np.array([col * dx, 0.0, 0.0], np.float32)
            plot += k3d.mesh(_frames_dict(anims[s] + off, fps), tri, color=SKIN, flat_shading=False, side="double",
                             name=f"sample {s}: animation")
            plot += k3d.mesh(_frames_dict(anims[s, :1] + off, fps)["0.000000"], tri, color=SKIN, flat_shading=False, visible=False,
                             name=f"sample {s}: neutral")
            plot += k3d.mesh(_frames_dict(anims[s, apex[s]][None] + off, fps)["0.000000"], tri, color=SKIN, flat_shading=False, visible=False,
                             name=f"sample {s}: apex (frame {int(apex[s])})")
            heat = k3d.mesh(_frames_dict(anims[s] + off + np.array([0, dy, 0], np.float32), fps), tri,
                            attribute={f"{k / fps:.6f}": (np.rint(disp[s, k] * 64) / 64).astype(np.float32)
                                       for k in range(anims.shape[1])},
                            color_map=k3d.colormaps.matplotlib_color_maps.Inferno, color_range=[0.0, vmax],
                            flat_shading=False, name=f"sample {s}: displacement (mm)")
            plot += heat
            heat_ids.append(heat.id)
            col += 1
    tx = data["textured"]
    if tx is not None:
        off = np.array([col * dx, 0.0, 0.0], np.float32)
        colours = _vertex_colours(tx["frames"], tx["uv"], tx["textures"])
        plot += k3d.mesh(_frames_dict(tx["frames"] + off, fps), tx["faces"].astype(np.uint32), flat_shading=False,
                         colors={f"{k / fps:.6f}": c for k, c in enumerate(colours)}, name="textured animation")
        col += 1
    if heat_ids:
        plot.colorbar_object_id = heat_ids[0]
    plot += k3d.text2d(_describe(meta, data), position=(0.01, 0.01), reference_point="lt", is_html=True,
                       color=0x222222, size=0.8, label_box=True, name="settings")
    # front view (+z towards the viewer, +y up) of the whole grid
    rows = 2 if anims is not None else 1
    cx = centre[0] + (col - 1) * dx / 2
    cy = centre[1] + (rows - 1) * dy / 2
    span = max(col * dx, rows * abs(dy))
    plot.camera = [float(cx), float(cy), float(centre[2] + 1.25 * span),
                   float(cx), float(cy), float(centre[2]), 0.0, 1.0, 0.0]
    plot.snapshot_type = "full"
    js = ("window.animatemeViewer = K3DInstance; "
          + ("K3DInstance.startAutoPlay(); " if autoplay else "")
          + "window.animatemeViewerReady = true;")
    # zlib level 6, not 9: half the build time for a 0.5 % larger page (docs/NOTES.md, "Viewer page")
    page = plot.get_snapshot(compression_level=6, additional_js_code=js)
    page = page.replace("<title>K3D snapshot viewer", f"<title>animateme viewer: {folder.name}", 1)
    path = Path(out) if out is not None else folder / VIEWER_NAME
    write_text_atomic(path, page)
    return path


def view_folder(folder, *, out=None, rebuild: bool = False) -> Path:
    """The page to open for ``folder``: a generate output folder's ``viewer.html`` (built when
    missing, older than the data, or ``rebuild``), or for a demo folder (``index.html`` above
    output folders) its index, after building every sub-folder's viewer."""
    folder = Path(folder)
    if not folder.is_dir():
        raise AnimateMeError(f"{folder}: expected an output folder of `animateme generate` or `animateme demo`, "
                             f"found {'a file' if folder.exists() else 'nothing'}")
    data_files = [folder / n for n in ("animation.npz", "animation.glb", "animation_textured.glb", "metadata.json")]
    if not any(p.is_file() for p in data_files[:3]) and not list(folder.glob("animation_textured_*.glb")):
        subs = [d for d in sorted(folder.iterdir()) if d.is_dir() and
                any((d / n).is_file() for n in ("animation.npz", "animation.glb", "animation_textured.glb"))]
        if subs and (folder / "index.html").is_file():
            for d in subs:
                view_folder(d, rebuild=rebuild)
            return folder / "index.html"
    page = Path(out) if out is not None else folder / VIEWER_NAME
    newest = max((p.stat().st_mtime for p in data_files if p.is_file()), default=0.0)
    if rebuild or out is not None or not page.is_file() or page.stat().st_mtime < newest:
        build_viewer(folder, page)
    return page
