"""Fast, dependency-light mesh rendering: a vectorised numpy z-buffer rasteriser.

Everything is rendered from a FIXED front camera: orthographic, looking down -z at a face whose
+z points to the viewer and +y is up. The framing (:class:`Camera`) is computed once — from the
first mesh, or passed in — so every frame of an animation and every sample side by side share the
same view. Shading: smooth per-vertex normals (interpolated per pixel), a key light plus a weak fill
light (Lambert), a little Blinn-Phong specular and ambient. Back faces are culled.

Also: :func:`colormap_values` (per-vertex heat-map colours), :func:`tile` (grid of images with
labels) and :func:`write_video` (.mp4 via imageio-ffmpeg/libx264/yuv420p, or .gif), written atomically.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.ndimage import binary_fill_holes

from ..errors import AnimateMeError
from ..mesh.io import check_face_array
from ..utils import atomic_path

__all__ = [
    "Camera",
    "camera_for",
    "render_meshes",
    "colormap_values",
    "tile",
    "write_video",
    "gif_timing",
    "DEFAULT_COLOR",
    "sample_texture",
    "unit_vertex_normals",
]

DEFAULT_COLOR = (0.8, 0.68, 0.6)
DEFAULT_HOLE_COLOR = (0.16, 0.07, 0.07)  # mouth interior

# lights in camera space (+z towards the viewer): key from upper left-front, weak fill from the right
_KEY_LIGHT = np.array([-0.35, 0.45, 1.0])
_FILL_LIGHT = np.array([0.6, -0.1, 0.8])
_AMBIENT = 0.22
_KEY = 0.70
_FILL = 0.18
_SPECULAR = 0.12
_SHININESS = 24.0

# fragments processed per rasterisation chunk (bounds memory for huge triangles)
_CHUNK_FRAGMENTS = 1 << 21
# stencil sizes (pixels per side) for triangles whose bounding box fits
_STENCILS = (4, 8, 12, 16, 24, 32)


@dataclass(frozen=True)
class Camera:
    """Orthographic front camera (looks down -z, +y up).

    ``center``: the world point (metres) mapped to the image centre. ``extent``: the length in
    metres spanned by the image's shorter side. Independent of the image size, so one camera can
    render at any resolution. Pixel mapping for an image of W x H pixels, s = min(W, H) / extent:
    ``u = W/2 + (x - cx) * s``, ``v = H/2 - (y - cy) * s``; depth = ``-(z - cz)`` (smaller is nearer).
    """

    center: tuple[float, float, float]
    extent: float

    def __post_init__(self):
        c = tuple(float(v) for v in np.asarray(self.center, dtype=np.float64).reshape(-1))
        if len(c) != 3 or not all(math.isfinite(v) for v in c):
            raise AnimateMeError(f"camera.center: expected 3 finite numbers, found {self.center!r}")
        e = float(self.extent)
        if not (math.isfinite(e) and e > 0):
            raise AnimateMeError(f"camera.extent: expected a positive number, found {self.extent!r}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "extent", e)

    def to_dict(self) -> dict:
        return {"center": list(self.center), "extent": self.extent}

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(center=tuple(d["center"]), extent=float(d["extent"]))


def camera_for(vertices, margin: float = 0.06) -> Camera:
    """Front camera framing ``vertices`` [N,3] (or [B,N,3]: all frames) with ``margin`` (fraction of
    the view) on every side. The view is square-fitted, so it frames the mesh at any aspect ratio."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim == 3:
        v = v.reshape(-1, 3)
    if v.ndim != 2 or v.shape[-1] != 3 or v.shape[0] == 0:
        raise AnimateMeError(f"vertices: expected [N,3] with N>0, found shape {list(np.shape(vertices))}")
    if not np.all(np.isfinite(v)):
        raise AnimateMeError("vertices: expected finite coordinates, found NaN/inf")
    lo, hi = v.min(0), v.max(0)
    center = (lo + hi) / 2
    span = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    if span <= 0:
        span = 1.0
    if not (0 <= margin < 0.5):
        raise AnimateMeError(f"margin: expected a number in [0, 0.5), found {margin}")
    extent = span / (1.0 - 2.0 * margin)
    return Camera(center=tuple(center), extent=extent)


def _size_hw(size) -> tuple[int, int]:
    if isinstance(size, (int, np.integer)):
        w = h = int(size)
    else:
        try:
            w, h = (int(s) for s in size)
        except (TypeError, ValueError):
            raise AnimateMeError(f"size: expected an int or (width, height), found {size!r}") from None
    if w < 1 or h < 1 or w * h > 1 << 26:
        raise AnimateMeError(f"size: expected 1..8192 pixels per side, found {w}x{h}")
    return h, w


def _as_color(c, name: str) -> np.ndarray:
    a = np.asarray(c, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise AnimateMeError(f"{name}: expected 3 numbers (RGB in [0,1]), found {c!r}")
    if a.max() > 1.0 + 1e-9:  # accept 0..255 too
        a = a / 255.0
    return np.clip(a, 0.0, 1.0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals [N,3] of ``vertices`` [N,3] with ``faces`` [F,3]."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = len(v)
    idx = f.reshape(-1)
    out = np.empty((n, 3))
    for c in range(3):
        out[:, c] = np.bincount(idx, weights=np.repeat(fn[:, c], 3), minlength=n)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    out /= np.where(norm > 0, norm, 1.0)
    return out


def unit_vertex_normals(vertices: np.ndarray, faces: np.ndarray, passes: int = 16) -> np.ndarray:
    """Like :func:`vertex_normals`, but every row has unit length, as glTF's NORMAL and OBJ's
    ``vn`` require: a vertex whose faces all have zero area (the mouth-interior fill at rest, a
    collapsed triangle) takes the mean normal of its face neighbours (repeated ``passes`` times
    so the fill's inner rows get their lip's), and any still without one gets +z (the front)."""
    f = np.asarray(faces, dtype=np.int64)
    out = vertex_normals(vertices, f)
    zero = np.linalg.norm(out, axis=1) < 0.5
    if not zero.any():
        return out
    n = len(out)
    # vertex adjacency through the faces (degenerate ones included): both directions of each edge
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    for _ in range(int(passes)):
        acc = np.zeros((n, 3))
        for c in range(3):
            acc[:, c] = np.bincount(a, weights=out[b, c], minlength=n)
        norm = np.linalg.norm(acc, axis=1)
        fix = zero & (norm > 1e-12)
        if not fix.any():
            break
        out[fix] = acc[fix] / norm[fix, None]
        zero &= ~fix
        if not zero.any():
            break
    out[zero] = (0.0, 0.0, 1.0)
    return out


def _rasterize(px: np.ndarray, py: np.ndarray, depth: np.ndarray, faces: np.ndarray, h: int, w: int,
               cull: bool) -> np.ndarray:
    """Z-buffer rasterisation. ``px, py`` [N] pixel coordinates (pixel i spans [i, i+1)), ``depth``
    [N] (smaller is nearer). Returns the face id per pixel [h*w] (-1 = background); ties are resolved
    deterministically."""
    f0, f1, f2 = faces[:, 0], faces[:, 1], faces[:, 2]
    x0, x1, x2 = px[f0], px[f1], px[f2]
    y0, y1, y2 = py[f0], py[f1], py[f2]
    # signed area in screen space (v grows downwards): a front face (CCW seen from +z) has area < 0
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    keep = area < 0 if cull else area != 0
    keep &= np.isfinite(area)
    # pixel-centre bounding boxes: pixel i has its centre at i + 0.5
    xmin = np.ceil(np.minimum(np.minimum(x0, x1), x2) - 0.5)
    xmax = np.floor(np.maximum(np.maximum(x0, x1), x2) - 0.5)
    ymin = np.ceil(np.minimum(np.minimum(y0, y1), y2) - 0.5)
    ymax = np.floor(np.maximum(np.maximum(y0, y1), y2) - 0.5)
    np.clip(xmin, 0, w - 1, out=xmin)
    np.clip(ymin, 0, h - 1, out=ymin)
    np.clip(xmax, -1, w - 1, out=xmax)
    np.clip(ymax, -1, h - 1, out=ymax)
    bw = xmax - xmin + 1
    bh = ymax - ymin + 1
    keep &= (bw > 0) & (bh > 0)
    tri = np.nonzero(keep)[0]

    zbuf = np.full(h * w, np.inf)
    ids = np.full(h * w, -1, dtype=np.int64)
    if len(tri) == 0:
        return ids
    bw_t = bw[tri].astype(np.int64)
    bh_t = bh[tri].astype(np.int64)
    counts = bw_t * bh_t
    # edge functions per triangle: w_i(x, y) = A_i x + B_i y + C_i, normalised by the area
    inv = 1.0 / area[tri]
    X0, X1, X2 = x0[tri], x1[tri], x2[tri]
    Y0, Y1, Y2 = y0[tri], y1[tri], y2[tri]
    A0, B0 = (Y1 - Y2) * inv, (X2 - X1) * inv
    A1, B1 = (Y2 - Y0) * inv, (X0 - X2) * inv
    C0 = (X1 * Y2 - X2 * Y1) * inv
    C1 = (X2 * Y0 - X0 * Y2) * inv
    Z0, Z1, Z2 = depth[f0[tri]], depth[f1[tri]], depth[f2[tri]]
    # depth plane: z = Z2 + w0 (Z0 - Z2) + w1 (Z1 - Z2)
    ZA = A0 * (Z0 - Z2) + A1 * (Z1 - Z2)
    ZB = B0 * (Z0 - Z2) + B1 * (Z1 - Z2)
    ZC = Z2 + C0 * (Z0 - Z2) + C1 * (Z1 - Z2)
    XM, YM = xmin[tri].astype(np.int64), ymin[tri].astype(np.int64)
    eps = -1e-7

    # Fragments (pixel, depth, face) of every triangle: small triangles (nearly all of a face mesh)
    # on dense n x n stencils over their bounding boxes (broadcast arithmetic, no gathers), the
    # few large ones in chunks with a bounded number of candidates. Same formulas as one loop.
    frag_pix, frag_z, frag_t = [], [], []
    side = np.maximum(bw_t, bh_t)
    done = np.zeros(len(tri), dtype=bool)
    for n in _STENCILS:
        sel_t = np.nonzero(~done & (side <= n))[0]
        done[sel_t] = True
        for lo in range(0, len(sel_t), max(1, _CHUNK_FRAGMENTS // (n * n))):
            t = sel_t[lo:lo + max(1, _CHUNK_FRAGMENTS // (n * n))]
            j = np.arange(n)
            gx = XM[t][:, None] + j[None, :]            # [T, n] pixel columns
            gy = YM[t][:, None] + j[None, :]            # [T, n] pixel rows
            cx, cy = gx + 0.5, gy + 0.5
            w0 = (A0[t][:, None] * cx)[:, None, :] + (B0[t][:, None] * cy)[:, :, None]
            w0 += C0[t][:, None, None]
            w1 = (A1[t][:, None] * cx)[:, None, :] + (B1[t][:, None] * cy)[:, :, None]
            w1 += C1[t][:, None, None]
            inside = (w0 >= eps) & (w1 >= eps) & (w0 + w1 <= 1.0 - eps)
            inside &= (j[None, :] < bw_t[t][:, None])[:, None, :]
            inside &= (j[None, :] < bh_t[t][:, None])[:, :, None]
            tt, yy, xx = np.nonzero(inside)
            ts = t[tt]
            ix, iy = XM[ts] + xx, YM[ts] + yy
            frag_z.append(ZA[ts] * (ix + 0.5) + ZB[ts] * (iy + 0.5) + ZC[ts])
            frag_pix.append(iy * w + ix)
            frag_t.append(ts)
    rest = np.nonzero(~done)[0]
    if len(rest):
        cum = np.cumsum(counts[rest])
        start, n_t = 0, len(rest)
        while start < n_t:
            base = cum[start - 1] if start > 0 else 0
            stop = max(int(np.searchsorted(cum, base + _CHUNK_FRAGMENTS, side="right")), start + 1)
            r = rest[start:stop]
            cnt = counts[r]
            local_t = np.repeat(np.arange(len(r)), cnt)
            k = np.arange(int(cnt.sum()), dtype=np.int64) - (np.cumsum(cnt) - cnt)[local_t]
            bwl = bw_t[r][local_t]
            iy = k // bwl
            ix = k - iy * bwl
            t = r[local_t]
            ix += XM[t]
            iy += YM[t]
            cx = ix + 0.5
            cy = iy + 0.5
            w0 = A0[t] * cx + B0[t] * cy + C0[t]
            w1 = A1[t] * cx + B1[t] * cy + C1[t]
            sel = np.nonzero((w0 >= eps) & (w1 >= eps) & (w0 + w1 <= 1.0 - eps))[0]
            ts = t[sel]
            frag_z.append(ZA[ts] * cx[sel] + ZB[ts] * cy[sel] + ZC[ts])
            frag_pix.append(iy[sel] * w + ix[sel])
            frag_t.append(ts)
            start = stop
    if not frag_pix:
        return ids
    pix, z, ts = np.concatenate(frag_pix), np.concatenate(frag_z), np.concatenate(frag_t)
    np.minimum.at(zbuf, pix, z)
    win = z <= zbuf[pix]
    # ties (equal depth): the last face in face order, deterministic whatever the processing order
    np.maximum.at(ids, pix[win], tri[ts[win]])
    return ids


def colormap_values(values, vmin: float | None = None, vmax: float | None = None,
                    cmap: str = "viridis") -> np.ndarray:
    """Map ``values`` [N] (e.g. per-vertex error in mm) to RGB float [N,3] in [0,1] with a matplotlib
    colour map; values are clipped to [vmin, vmax] (defaults: min / max of the values)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    lo = float(np.nanmin(v)) if vmin is None and v.size else float(vmin or 0.0)
    hi = float(np.nanmax(v)) if vmax is None and v.size else float(vmax if vmax is not None else 1.0)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise AnimateMeError(f"vmin/vmax: expected finite numbers, found {lo}, {hi}")
    t = (v - lo) / (hi - lo) if hi > lo else np.zeros_like(v)
    t = np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0)
    try:
        import matplotlib

        cm = matplotlib.colormaps[cmap]
    except KeyError:
        raise AnimateMeError(f"cmap: expected a matplotlib colour map name, found {cmap!r}") from None
    lut = cm(np.linspace(0.0, 1.0, 256))[:, :3]
    return lut[np.rint(t * 255).astype(np.int64)].astype(np.float32)


def render_meshes(vertices, faces, size=256, camera: Camera | None = None, color=DEFAULT_COLOR,
                  background=(1.0, 1.0, 1.0), vertex_colors=None, cull_backfaces: bool = True,
                  supersample: int = 1, uv=None, texture=None, hole_color=DEFAULT_HOLE_COLOR) -> np.ndarray:
    """Render meshes from the fixed front camera.

    vertices: float [B,N,3] (or [N,3]) in metres; faces: int [F,3] (CCW seen from outside);
    size: int or (width, height) in pixels; camera: a :class:`Camera` (default
    ``camera_for(vertices[0])``, shared by all B meshes); color: RGB of the surface;
    background: RGB; vertex_colors: float [N,3] or [B,N,3] in [0,1] replacing ``color``
    (e.g. :func:`colormap_values`); supersample: render at ``supersample`` x resolution and
    box-filter down (anti-aliasing; costs ~supersample² time);
    uv: float [N,2] texture coordinates in [0,1] (u right, v UP, the OBJ convention; image row 0
    is v = 1) and texture: an image [Ht,Wt,3] or one per mesh [B,Ht,Wt,3] (uint8, or float in
    [0,1]): the albedo is looked up per pixel (bilinear, edge-clamped) at the interpolated uv,
    replacing ``color`` / ``vertex_colors``.
    hole_color: RGB for background pixels enclosed by the surface (an open mouth, eye sockets, a
    culled back face), shown as a dark cavity instead of the background; None keeps the background.
    Returns uint8 [B,H,W,3].
    """
    v = np.asarray(vertices)
    if v.ndim == 2:
        v = v[None]
    if v.ndim != 3 or v.shape[-1] != 3 or v.shape[1] == 0:
        raise AnimateMeError(f"vertices: expected float [B,N,3], found shape {list(np.shape(vertices))}")
    if not np.issubdtype(v.dtype, np.number):
        raise AnimateMeError(f"vertices: expected numbers, found dtype {v.dtype}")
    b, n, _ = v.shape
    f = check_face_array(faces, n)
    h, w = _size_hw(size)
    ss = int(supersample)
    if ss < 1 or ss > 8:
        raise AnimateMeError(f"supersample: expected 1..8, found {supersample}")
    if camera is None:
        camera = camera_for(v[0]) if b else Camera((0.0, 0.0, 0.0), 1.0)
    elif not isinstance(camera, Camera):
        raise AnimateMeError(f"camera: expected animateme.export.render.Camera, found {type(camera).__name__}")
    base_col = _as_color(color, "color")
    bg = _as_color(background, "background")
    hole = None if hole_color is None else _as_color(hole_color, "hole_color")

    vc = None
    if vertex_colors is not None:
        vc = np.asarray(vertex_colors, dtype=np.float64)
        if vc.ndim == 2:
            vc = vc[None]
        if vc.ndim != 3 or vc.shape[1:] != (n, 3) or vc.shape[0] not in (1, b):
            raise AnimateMeError(f"vertex_colors: expected [N,3] or [B,N,3] with N={n}, B={b}, "
                                 f"found shape {list(np.shape(vertex_colors))}")
        if vc.max(initial=0) > 1.0 + 1e-6:
            vc = vc / 255.0
        vc = np.clip(vc, 0, 1)

    tex_uv, tex = _check_texture(uv, texture, n, b)

    H, W = h * ss, w * ss
    scale = min(H, W) / camera.extent
    cx, cy, cz = camera.center
    key = _KEY_LIGHT / np.linalg.norm(_KEY_LIGHT)
    fill = _FILL_LIGHT / np.linalg.norm(_FILL_LIGHT)
    half = key + np.array([0.0, 0.0, 1.0])
    half /= np.linalg.norm(half)
    bg8 = np.rint(bg * 255).astype(np.uint8)

    out = np.empty((b, h, w, 3), dtype=np.uint8)
    for i in range(b):
        vi = v[i].astype(np.float64, copy=False)
        if not np.all(np.isfinite(vi)):
            raise AnimateMeError(f"vertices[{i}]: expected finite coordinates, found NaN/inf")
        px = W / 2 + (vi[:, 0] - cx) * scale
        py = H / 2 - (vi[:, 1] - cy) * scale
        depth = -(vi[:, 2] - cz)
        ids = _rasterize(px, py, depth, f, H, W, cull_backfaces)
        img = np.empty((H * W, 3))
        img[:] = bg
        cov = np.nonzero(ids >= 0)[0]
        if len(cov):
            t = ids[cov]
            ux = (cov % W) + 0.5
            uy = (cov // W) + 0.5
            # Per face, the barycentric coordinates l1, l2 are affine in the pixel position:
            # l = c + u * ux + v * uy. So is the interpolated (unnormalised) normal, whose
            # coefficients are computed per face; per pixel only gathers and multiply-adds remain.
            a, bb, c = f[:, 0], f[:, 1], f[:, 2]
            e1x, e1y = px[bb] - px[a], py[bb] - py[a]
            e2x, e2y = px[c] - px[a], py[c] - py[a]
            det = e1x * e2y - e2x * e1y
            inv = np.zeros_like(det)
            np.divide(1.0, det, out=inv, where=det != 0)   # zero-area faces are never drawn
            l1u, l1v = e2y * inv, -e2x * inv
            l2u, l2v = -e1y * inv, e1x * inv
            l1c = -(px[a] * l1u + py[a] * l1v)
            l2c = -(px[a] * l2u + py[a] * l2v)
            vn = vertex_normals(vi, f)
            na, db, dc = vn[a], vn[bb] - vn[a], vn[c] - vn[a]
            coef = np.concatenate([na + l1c[:, None] * db + l2c[:, None] * dc,
                                   l1u[:, None] * db + l2u[:, None] * dc,
                                   l1v[:, None] * db + l2v[:, None] * dc], axis=1)[t]   # [P, 9]
            nx = coef[:, 0] + coef[:, 3] * ux + coef[:, 6] * uy
            ny = coef[:, 1] + coef[:, 4] * ux + coef[:, 7] * uy
            nz = coef[:, 2] + coef[:, 5] * ux + coef[:, 8] * uy
            rn = 1.0 / np.maximum(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
            if not cull_backfaces:  # two-sided lighting
                rn *= np.where(nz < 0, -1.0, 1.0)
            ndl = np.clip((nx * key[0] + ny * key[1] + nz * key[2]) * rn, 0, None)
            ndf = np.clip((nx * fill[0] + ny * fill[1] + nz * fill[2]) * rn, 0, None)
            ndh = np.clip((nx * half[0] + ny * half[1] + nz * half[2]) * rn, 0, None)
            diffuse = _AMBIENT + _KEY * ndl + _FILL * ndf
            spec = _SPECULAR * ndh ** _SHININESS
            if tex is not None or vc is not None:
                l1 = l1c[t] + l1u[t] * ux + l1v[t] * uy
                l2 = l2c[t] + l2u[t] * ux + l2v[t] * uy
                l0 = 1.0 - l1 - l2
                ta, tb, tc = a[t], bb[t], c[t]
            if tex is not None:
                puv = l0[:, None] * tex_uv[ta] + l1[:, None] * tex_uv[tb] + l2[:, None] * tex_uv[tc]
                albedo = sample_texture(tex[i if tex.shape[0] > 1 else 0], puv)
            elif vc is None:
                albedo = base_col[None, :]
            else:
                vci = vc[i if vc.shape[0] > 1 else 0]
                albedo = l0[:, None] * vci[ta] + l1[:, None] * vci[tb] + l2[:, None] * vci[tc]
            img[cov] = albedo * diffuse[:, None] + spec[:, None]
            if hole is not None:
                covered = np.zeros(H * W, dtype=bool)
                covered[cov] = True
                covered = covered.reshape(H, W)
                enclosed = binary_fill_holes(covered) & ~covered
                img[enclosed.reshape(-1)] = hole
        img = img.reshape(H, W, 3)
        if ss > 1:   # box filter: the sum of the ss x ss strided sub-images (faster than a 5-D mean)
            acc = np.zeros((h, w, 3))
            for dy_ in range(ss):
                for dx_ in range(ss):
                    acc += img[dy_::ss, dx_::ss]
            img = acc / (ss * ss)
        np.clip(img, 0.0, 1.0, out=img)
        out[i] = np.rint(img * 255.0).astype(np.uint8)
        if len(cov) == 0:
            out[i] = bg8
    return out


def _check_texture(uv, texture, n: int, b: int):
    """Validate the ``uv`` [N,2] / ``texture`` [Ht,Wt,3] | [B,Ht,Wt,3] pair of render_meshes;
    returns (uv float64 [N,2], texture float64 [1|B,Ht,Wt,3] in [0,1]) or (None, None)."""
    if uv is None and texture is None:
        return None, None
    if uv is None or texture is None:
        raise AnimateMeError("uv/texture: expected both (per-vertex uv [N,2] and an image), found only "
                             + ("uv" if texture is None else "texture"))
    u = np.asarray(uv, dtype=np.float64)
    if u.shape != (n, 2) or not np.all(np.isfinite(u)):
        raise AnimateMeError(f"uv: expected finite float [{n},2], found shape {list(np.shape(uv))}")
    t = np.asarray(texture)
    if t.ndim == 3:
        t = t[None]
    if t.ndim != 4 or t.shape[-1] != 3 or t.shape[0] not in (1, b) or t.shape[1] < 1 or t.shape[2] < 1:
        raise AnimateMeError(f"texture: expected an image [H,W,3] or [B,H,W,3] with B={b}, found shape "
                             f"{list(np.shape(texture))}")
    if t.dtype == np.uint8:
        t = t.astype(np.float64) / 255.0
    else:
        t = np.asarray(t, dtype=np.float64)
        if not np.all(np.isfinite(t)):
            raise AnimateMeError("texture: expected finite values, found NaN/inf")
        if t.max(initial=0) > 1.0 + 1e-6:
            t = t / 255.0
        t = np.clip(t, 0.0, 1.0)
    return u, t


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``texture`` float [Ht,Wt,C] at ``uv`` [P,2] (u right, v up; texel
    centres at ((j+0.5)/Wt, 1-(i+0.5)/Ht), clamped at the edges) -> float [P,C]."""
    th, tw = texture.shape[:2]
    x = np.clip(uv[:, 0] * tw - 0.5, 0.0, tw - 1.0)
    y = np.clip((1.0 - uv[:, 1]) * th - 0.5, 0.0, th - 1.0)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    x1 = np.minimum(x0 + 1, tw - 1)
    y1 = np.minimum(y0 + 1, th - 1)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    top = texture[y0, x0] * (1 - fx) + texture[y0, x1] * fx
    bot = texture[y1, x0] * (1 - fx) + texture[y1, x1] * fx
    return top * (1 - fy) + bot * fy


# ------------------------------------------------------------------------------------------ tiling
def _font(size_px: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size_px)
    except TypeError:  # very old pillow
        return ImageFont.load_default()


def tile(images, cols: int | None = None, labels: Sequence[str] | None = None, pad: int = 4,
         background=(1.0, 1.0, 1.0), label_color=(0.1, 0.1, 0.1)) -> np.ndarray:
    """Put S images side by side in a grid.

    images: uint8 [S,H,W,3] -> uint8 [H',W',3]; or a stack of animations uint8 [S,K,H,W,3] ->
    [K,H',W',3] (every frame tiled the same way). cols: images per row (default: all in one row
    for S <= 5, else ceil(sqrt(S))). labels: S strings drawn in a strip above each image (PIL).
    """
    a = np.asarray(images)
    if a.ndim == 5:
        frames = [tile(a[:, k], cols=cols, labels=labels, pad=pad, background=background,
                       label_color=label_color) for k in range(a.shape[1])]
        return np.stack(frames) if frames else np.zeros((0, 1, 1, 3), np.uint8)
    if a.ndim == 3 and a.shape[-1] == 3:
        a = a[None]
    if a.ndim != 4 or a.shape[-1] != 3 or a.shape[0] == 0:
        raise AnimateMeError(f"images: expected uint8 [S,H,W,3], found shape {list(a.shape)}")
    if a.dtype != np.uint8:
        a = np.clip(np.rint(a * 255.0 if a.max(initial=0) <= 1.0 else a), 0, 255).astype(np.uint8)
    s, h, w, _ = a.shape
    if labels is not None:
        labels = [str(x) for x in labels]
        if len(labels) != s:
            raise AnimateMeError(f"labels: expected {s} strings, found {len(labels)}")
    if cols is None:
        cols = s if s <= 5 else int(math.ceil(math.sqrt(s)))
    cols = max(1, min(int(cols), s))
    rows = int(math.ceil(s / cols))
    pad = max(0, int(pad))
    font_px = max(8, min(16, h // 14))
    strip = font_px + 6 if labels else 0
    cell_h, cell_w = h + strip, w
    H = rows * cell_h + (rows + 1) * pad
    W = cols * cell_w + (cols + 1) * pad
    bg8 = np.rint(_as_color(background, "background") * 255).astype(np.uint8)
    canvas = np.empty((H, W, 3), np.uint8)
    canvas[:] = bg8
    for i in range(s):
        r, c = divmod(i, cols)
        y0 = pad + r * (cell_h + pad) + strip
        x0 = pad + c * (cell_w + pad)
        canvas[y0:y0 + h, x0:x0 + w] = a[i]
    if labels:
        from PIL import Image, ImageDraw

        im = Image.fromarray(canvas)
        draw = ImageDraw.Draw(im)
        font = _font(font_px)
        col = tuple(int(x) for x in np.rint(_as_color(label_color, "label_color") * 255))
        for i, text in enumerate(labels):
            r, c = divmod(i, cols)
            y0 = pad + r * (cell_h + pad)
            x0 = pad + c * (cell_w + pad)
            # shorten until it fits the cell width
            t = text
            while t and draw.textlength(t, font=font) > w - 4:
                t = t[:-2] + "…" if len(t) > 2 else ""
            tw = draw.textlength(t, font=font)
            draw.text((x0 + (w - tw) / 2, y0 + 2), t, fill=col, font=font)
        canvas = np.asarray(im).copy()
    return canvas


# ------------------------------------------------------------------------------------------ video
def _check_frames(frames) -> np.ndarray:
    a = np.asarray(frames)
    if a.ndim == 3 and a.shape[-1] == 3:
        a = a[None]
    if a.ndim != 4 or a.shape[-1] != 3 or a.shape[0] == 0 or a.shape[1] == 0 or a.shape[2] == 0:
        raise AnimateMeError(f"frames: expected uint8 [K,H,W,3] with K>0, found shape {list(a.shape)}")
    if a.dtype != np.uint8:
        if np.issubdtype(a.dtype, np.floating) and a.max(initial=0) <= 1.0:
            a = a * 255.0
        a = np.clip(np.rint(a), 0, 255).astype(np.uint8)
    return a


GIF_MIN_DELAY_CS = 2   # browsers show GIF delays under 2/100 s as 10/100 s


def gif_timing(frames: int, fps: float) -> tuple[int, list[int]]:
    """How a GIF plays ``frames`` frames at ``fps``: (every n-th frame kept, delays of the kept
    frames in 1/100 s).

    GIF delays are whole centiseconds, so 1/fps is usually not one: frame k starts at
    round(100 k / fps) cs and lasts until the next one starts (24 fps: 4, 4, 5, 4, 4, 5, ... cs,
    averaging 100/24), so the GIF takes as long as the MP4 (to within 1 cs). Above 50 fps a frame
    would last under 2 cs, which browsers slow down to 10 cs, so every n-th frame is kept
    (n = ceil(fps / 50)) with n times the duration: same speed, fewer frames."""
    fps = float(fps)
    step = max(1, math.ceil(fps * GIF_MIN_DELAY_CS / 100.0 - 1e-9))
    kept = list(range(0, int(frames), step))
    starts = [int(round(100.0 * k / fps)) for k in kept] + [int(round(100.0 * int(frames) / fps))]
    delays = [max(GIF_MIN_DELAY_CS, b - a) for a, b in zip(starts[:-1], starts[1:])]
    return step, delays


def write_video(path, frames, fps: float = 25) -> Path:
    """Write uint8 frames [K,H,W,3] to ``path``: ``.mp4`` (libx264, yuv420p; odd sizes are padded
    to even by repeating the last row/column) or ``.gif`` (loops forever, at the same speed: see
    :func:`gif_timing`). Written atomically. Returns the path."""
    path = Path(path)
    a = _check_frames(frames)
    fps = float(fps)
    if not (math.isfinite(fps) and 0 < fps <= 240):
        raise AnimateMeError(f"fps: expected a number in (0, 240], found {fps}")
    suffix = path.suffix.lower()
    if suffix == ".mp4":
        import imageio.v2 as iio

        k, h, w, _ = a.shape
        ph, pw = h % 2, w % 2
        if ph or pw:
            a = np.pad(a, ((0, 0), (0, ph), (0, pw), (0, 0)), mode="edge")
        with atomic_path(path) as tmp:
            writer = iio.get_writer(str(tmp), format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                    pixelformat="yuv420p", macro_block_size=1, quality=None,
                                    output_params=["-crf", "20", "-preset", "veryfast",
                                                   "-movflags", "+faststart"],
                                    ffmpeg_log_level="error")
            try:
                for fr in a:
                    writer.append_data(fr)
            finally:
                writer.close()
    elif suffix == ".gif":
        from PIL import Image

        step, delays = gif_timing(len(a), fps)
        ims = [Image.fromarray(fr) for fr in a[::step]]
        duration = [10 * d for d in delays]   # ms; pillow stores ms // 10
        with atomic_path(path) as tmp:
            ims[0].save(tmp, format="GIF", save_all=True, append_images=ims[1:], duration=duration,
                        loop=0, optimize=False, disposal=1)
    else:
        raise AnimateMeError(f"{path}: expected a .mp4 or .gif suffix, found {path.suffix or 'none'!r}")
    return path
