"""Procedural albedo textures of the synthetic faces, with expression-dependent appearance.

Per subject (:class:`SkinParams`, drawn from a seed): skin tone (light to dark, pink to olive),
low-frequency mottling and pores, cheek/nose flush, eyebrows (hair-like streaks), closed eyelids
with a lash line, lips (vermilion with a cupid's bow), freckles, moles and small blemishes, a
hairline, optional stubble.

Per frame, appearance follows the frame's geometry relative to the subject's neutral:

- **strain**: every frame and the neutral are Laplacian-smoothed (the same operator; it removes
  capture noise), then each triangle's 2x2 metric tensor in UV space gives the stretch along u
  and v relative to the neutral; compressions ``cu = max(0, 1 - s_u)`` / ``cv = max(0, 1 - s_v)``
  are averaged onto vertices, rasterised into UV and blurred. Wrinkles appear where the skin is
  compressed: horizontal forehead lines (cv on the forehead: brows raised), vertical glabella
  lines (cu between the brows), bunny lines on the nose (cv), vertical lip lines (cu on the lips,
  pucker), a deepening nasolabial fold and crow's feet / lower-lid lines driven by the cheek's
  compression (smiling raises the cheeks);
- **mouth**: the opening (distance between the upper and lower lip edges per slit column) darkens
  the inner lip band, and the mouth-interior atlas (see :mod:`animateme.texture.uv`) shows the
  upper and lower teeth and the dark oral cavity; the wider the opening, the smaller the part of
  it the teeth cover and the darker the cavity.

Everything is evaluated analytically at texel centres (feature coordinates in metres), so the
same subject looks the same at 128 or 256 pixels (up to detail).
"""
from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import AnimateMeError
from .uv import UVLayout, UVRaster, layout_for_mesh, texel_centers

__all__ = ["SkinParams", "sample_skin", "skin_for_subject", "TextureSynthesizer", "synthesize_textures",
           "neutral_texture", "write_texture_sequence", "read_texture_sequence", "texture_path_for",
           "synthesize_texture_dataset", "read_texture_dataset", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

# feature positions of the synthetic face template (metres; see animateme.data.synthetic_face)
MOUTH_Y = -0.034
EYE_X, EYE_Y = 0.0315, 0.028
BROW_Y = 0.046
OPEN_FULL = 0.015          # lip-edge gap (m) at which the mouth counts as fully open


# ----------------------------------------------------------------------------- subject skin
_TONES = np.array([[0.95, 0.80, 0.70], [0.89, 0.70, 0.57], [0.76, 0.56, 0.42],
                   [0.57, 0.39, 0.27], [0.37, 0.24, 0.16]])
_HAIR = np.array([[0.09, 0.06, 0.05], [0.22, 0.14, 0.08], [0.40, 0.27, 0.15],
                  [0.62, 0.45, 0.26], [0.45, 0.20, 0.10], [0.55, 0.53, 0.50]])


@dataclass
class SkinParams:
    """One subject's appearance. tone 0 (light) .. 1 (dark); warmth -1 (pink) .. 1 (olive);
    redness, freckles, stubble in [0,1]; moles count; brow darkness/thickness scale;
    hair RGB in [0,1]; lip_tint -1 (pale) .. 1 (red); seed for the subject's noise and spots."""

    tone: float = 0.3
    warmth: float = 0.0
    redness: float = 0.4
    freckles: float = 0.2
    moles: int = 3
    brow_darkness: float = 0.8
    brow_thickness: float = 1.0
    hair: tuple = (0.22, 0.14, 0.08)
    lip_tint: float = 0.0
    stubble: float = 0.0
    seed: int = 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hair"] = [float(h) for h in self.hair]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SkinParams":
        known = set(cls.__dataclass_fields__)
        kw = {k: v for k, v in d.items() if k in known}
        if "hair" in kw:
            kw["hair"] = tuple(float(h) for h in kw["hair"])
        return cls(**kw)

    def base_color(self) -> np.ndarray:
        t = float(np.clip(self.tone, 0, 1)) * (len(_TONES) - 1)
        i = min(int(t), len(_TONES) - 2)
        c = _TONES[i] * (1 - (t - i)) + _TONES[i + 1] * (t - i)
        w = float(np.clip(self.warmth, -1, 1))
        c = c + w * np.array([-0.01, 0.025, -0.035]) + (-w if w < 0 else 0) * np.array([0.02, -0.01, 0.015])
        return np.clip(c, 0.02, 1.0)


def sample_skin(rng: np.random.Generator | int) -> SkinParams:
    """A random subject appearance (``rng`` a Generator or an int seed)."""
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(int(rng))
    tone = float(np.clip(rng.beta(1.6, 2.0), 0, 1))
    hair = _HAIR[rng.integers(len(_HAIR))] * rng.uniform(0.85, 1.15)
    if tone > 0.6:
        hair = _HAIR[0] * rng.uniform(0.8, 1.2)
    freck = float(rng.uniform(0.3, 1.0) if rng.random() < 0.35 * (1.2 - tone) else rng.uniform(0, 0.15))
    return SkinParams(
        tone=tone, warmth=float(rng.uniform(-0.8, 0.8)), redness=float(rng.uniform(0.1, 0.8)),
        freckles=freck, moles=int(rng.integers(0, 7)), brow_darkness=float(rng.uniform(0.55, 1.0)),
        brow_thickness=float(rng.uniform(0.75, 1.3)), hair=tuple(float(h) for h in np.clip(hair, 0, 1)),
        lip_tint=float(rng.uniform(-0.6, 0.9)),
        stubble=float(rng.uniform(0.2, 0.8) if rng.random() < 0.3 else 0.0),
        seed=int(rng.integers(0, 2 ** 31 - 1)))


def skin_for_subject(name: str, seed: int = 0) -> SkinParams:
    """The deterministic appearance of subject ``name`` (a hash of the name and ``seed``)."""
    h = int.from_bytes(hashlib.sha256(f"{seed}:{name}".encode()).digest()[:8], "little")
    return sample_skin(np.random.default_rng(h))


# ----------------------------------------------------------------------------- small helpers
def _sig(t):
    return 0.5 * (1.0 + np.tanh(0.5 * t))


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _bump(x, y, cx, cy, sx, sy):
    return np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


def _value_noise(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, cell: float,
                 ax: float = 1.0) -> np.ndarray:
    """Smooth noise in [-1, 1] of feature coordinates (metres) with feature size ``cell``
    (``ax`` stretches it along x)."""
    from scipy.ndimage import map_coordinates

    cx, cy = cell * ax, cell
    n = int(np.ceil(0.34 / min(cx, cy))) + 4
    nx, ny = int(np.ceil(0.34 / cx)) + 4, int(np.ceil(0.34 / cy)) + 4
    del n
    grid = rng.uniform(-1, 1, (ny, nx))
    gx = (x + 0.17) / cx + 1.5
    gy = (y + 0.17) / cy + 1.5
    v = map_coordinates(grid, [gy.ravel(), gx.ravel()], order=3, mode="nearest").reshape(x.shape)
    return np.clip(v / 0.6, -1, 1)


def _line(d, width):
    """A soft line profile of distance ``d`` with half-width ``width``."""
    return np.exp(-0.5 * (d / width) ** 2)


def _periodic_lines(coord, spacing, width):
    """Lines every ``spacing`` along ``coord``: a profile in [0,1] (1 on a line)."""
    ph = coord / spacing
    d = (ph - np.round(ph)) * spacing
    return _line(d, width)


# ----------------------------------------------------------------------------- the synthesiser
class TextureSynthesizer:
    """Albedo textures [H,W,3] of one mesh topology (a :class:`UVLayout`) at one size.

    Use :meth:`synthesize` (frames [T,N,3] + neutral [N,3] + :class:`SkinParams` -> uint8
    [T,H,W,3]); :meth:`albedo` is the neutral albedo (float32 [H,W,3] in [0,1]).
    """

    def __init__(self, layout: UVLayout, size: int = 128, smooth_iterations: int = 8,
                 blur_mm: float = 2.5):
        self.layout = layout
        self.size = int(size)
        self.raster = UVRaster(layout, self.size)
        r = self.raster
        xy = r.interpolate(np.asarray(layout.coords, np.float64))       # [H,W,2]
        self.X, self.Y = xy[..., 0], xy[..., 1]
        self.face = r.region <= 1                                        # face + its gutter
        self.fill = ~self.face
        uvc = texel_centers(self.size)
        u0, v0, u1, v1 = layout.atlas
        self.atlas_a = np.clip((uvc[..., 0] - u0) / (u1 - u0), 0, 1)     # 0 right corner .. 1 left
        self.atlas_t = np.clip((v1 - uvc[..., 1]) / (v1 - v0), 0, 1)     # 0 upper lip .. 1 lower lip
        # metres per texel on the face (median over face triangles)
        uv = layout.uv.astype(np.float64)
        f = layout.faces
        c2 = np.asarray(layout.coords, np.float64)
        duv = np.linalg.norm(uv[f[:, 1]] - uv[f[:, 0]], axis=1)
        dxy = np.linalg.norm(c2[f[:, 1]] - c2[f[:, 0]], axis=1)
        ok = duv > 1e-9
        self.m_per_texel = float(np.median(dxy[ok] / duv[ok])) / self.size if ok.any() else 1e-3
        self.smooth_iterations = int(smooth_iterations)
        self.blur_px = max(0.5, blur_mm * 1e-3 / self.m_per_texel)
        self._prepare_strain()
        self._static_patterns()
        self._albedo_cache: dict = {}

    # ------------------------------------------------------------------ strain machinery
    def _prepare_strain(self):
        import scipy.sparse as sp

        lay = self.layout
        n = lay.n_vertices
        f = lay.faces
        uv = lay.uv.astype(np.float64)
        e2 = np.stack([uv[f[:, 1]] - uv[f[:, 0]], uv[f[:, 2]] - uv[f[:, 0]]], -1)   # [F,2,2]
        det = np.linalg.det(e2)
        good = np.abs(det) > 1e-14
        e2[~good] = np.eye(2)
        self._inv_e2 = np.linalg.inv(e2)
        self._good = good
        self._faces = f
        # face -> vertex averaging (area weights in UV)
        area = 0.5 * np.abs(det) * good
        rows = f.ravel()
        cols = np.repeat(np.arange(len(f)), 3)
        w = np.repeat(area, 3)
        m = sp.csr_matrix((w, (rows, cols)), shape=(n, len(f)))
        s = np.asarray(m.sum(1)).ravel()
        self._f2v = sp.diags(1.0 / np.maximum(s, 1e-30)) @ m
        # uniform Laplacian smoothing operator (edges of the mesh; the slit stays open)
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 0)
        a = sp.csr_matrix((np.ones(len(e) * 2), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                          shape=(n, n))
        a.data[:] = 1.0
        deg = np.asarray(a.sum(1)).ravel()
        self._avg = sp.diags(1.0 / np.maximum(deg, 1)) @ a

    def _smooth(self, x: np.ndarray) -> np.ndarray:
        """Laplacian smoothing of positions [N,3] (lambda 0.5, ``smooth_iterations`` times)."""
        y = x
        for _ in range(self.smooth_iterations):
            y = 0.5 * y + 0.5 * (self._avg @ y)
        return y

    def _metric(self, x: np.ndarray) -> np.ndarray:
        f = self._faces
        e3 = np.stack([x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]], -1)      # [F,3,2]
        j = e3 @ self._inv_e2
        return np.einsum("fki,fkj->fij", j, j)

    def strain_maps(self, frames: np.ndarray, neutral: np.ndarray) -> dict:
        """Compression maps float32 [T,H,W] ``cu`` / ``cv`` (relative shortening along u / v,
        >= 0) of ``frames`` [T,N,3] relative to ``neutral`` [N,3], blurred in UV."""
        from scipy.ndimage import gaussian_filter

        g0 = self._metric(self._smooth(np.asarray(neutral, np.float64)))
        out_u, out_v = [], []
        for x in np.asarray(frames, np.float64):
            g = self._metric(self._smooth(x))
            su = np.sqrt(np.maximum(g[:, 0, 0], 1e-30) / np.maximum(g0[:, 0, 0], 1e-30))
            sv = np.sqrt(np.maximum(g[:, 1, 1], 1e-30) / np.maximum(g0[:, 1, 1], 1e-30))
            cu = np.where(self._good, np.clip(1.0 - su, 0.0, 1.0), 0.0)
            cv = np.where(self._good, np.clip(1.0 - sv, 0.0, 1.0), 0.0)
            vals = self._f2v @ np.stack([cu, cv], 1)                     # [N,2]
            img = self.raster.interpolate(vals)                          # [H,W,2]
            out_u.append(gaussian_filter(img[..., 0], self.blur_px, mode="nearest"))
            out_v.append(gaussian_filter(img[..., 1], self.blur_px, mode="nearest"))
        return {"cu": np.asarray(out_u, np.float32), "cv": np.asarray(out_v, np.float32)}

    def mouth_opening(self, frames: np.ndarray, neutral: np.ndarray | None = None) -> np.ndarray:
        """Openness float32 [T,L] in [0,1] per slit column (lip-edge gap / 15 mm, minus the
        neutral's gap)."""
        lay = self.layout
        fr = np.asarray(frames, np.float64)
        if not lay.has_mouth:
            return np.zeros((len(fr), 0), np.float32)
        gap = np.linalg.norm(fr[:, lay.upper_chain] - fr[:, lay.lower_chain], axis=-1)
        if neutral is not None:
            n = np.asarray(neutral, np.float64)
            gap = gap - np.linalg.norm(n[lay.upper_chain] - n[lay.lower_chain], axis=-1)[None]
        return np.clip(gap / OPEN_FULL, 0.0, 1.0).astype(np.float32)

    # ------------------------------------------------------------------ static geometry masks
    def _static_patterns(self):
        X, Y = self.X, self.Y
        ax = np.abs(X)
        dy = Y - MOUTH_Y
        px = self.m_per_texel
        lw = max(0.45e-3, 0.55 * px)          # line half-width: at least ~half a texel
        # lips (vermilion): upper above the slit, lower below
        env_u = np.clip(1.0 - (X / 0.0262) ** 2, 0.0, None) ** 0.5
        env_l = np.clip(1.0 - (X / 0.0240) ** 2, 0.0, None) ** 0.6
        bow = 0.0013 * np.exp(-0.5 * ((ax - 0.0052) / 0.0028) ** 2) - 0.0007 * np.exp(-0.5 * (X / 0.0022) ** 2)
        h_u = (0.0068 + bow) * env_u
        h_l = 0.0088 * env_l
        soft = max(0.45e-3, 0.5 * px)
        up_lip = _sig((h_u - dy) / soft) * _sig(dy / 1e-4) * (h_u > 1e-4)
        lo_lip = _sig((h_l + dy) / soft) * _sig(-dy / 1e-4) * (h_l > 1e-4)
        self.lips = np.clip(up_lip + lo_lip, 0, 1) * self.face
        self.lower_lip = lo_lip * self.face
        self.lip_inner = _line(dy, max(1.1e-3, px)) * np.clip(1.0 - (X / 0.026) ** 2, 0, 1) * self.face
        self.lip_lines = _periodic_lines(X + 0.0003 * np.sin(Y * 900.0), 0.0023, lw) * self.lips
        # eyes: closed lids, lash line, crease
        dxe = ax - EYE_X
        lid = np.clip(1.0 - ((dxe / 0.0140) ** 2 + ((Y - EYE_Y) / 0.0105) ** 2), 0.0, 1.0)
        self.lid = lid ** 0.7 * self.face
        lid_y = EYE_Y - 0.0018 + 0.0045 * (dxe / 0.0130) ** 2
        win = np.exp(-0.5 * (dxe / 0.0105) ** 4)
        self.lash = _line(Y - lid_y, max(0.55e-3, 0.6 * px)) * win * self.face
        crease_y = EYE_Y + 0.0072 - 0.002 * (dxe / 0.013) ** 2
        self.crease = _line(Y - crease_y, max(0.6e-3, 0.6 * px)) * np.exp(-0.5 * (dxe / 0.011) ** 4) * self.face
        # brows
        brow_c = BROW_Y + 0.0012 - 0.008 * ((ax - 0.028) / 0.030) ** 2
        self._brow_dist = Y - brow_c
        self._brow_ax = ax
        # hairline (top of the face) and sides
        top = 0.095 - 0.030 * (ax / 0.116) ** 2.5
        self.hair = _smoothstep(top - 0.010, top - 0.001, Y) * self.face
        side = _smoothstep(0.098, 0.108, ax) * _smoothstep(-0.01, 0.02, Y)
        self.hair = np.maximum(self.hair, side * self.face)
        # beard area (stubble): below the nose and along the jaw, not on the lips
        beard = _sig((-0.014 - Y) / 0.002) * _sig(((-0.018 + 0.35 * np.maximum(ax - 0.028, 0)) - Y) / 0.003 + 2.5 * (ax < 0.028))
        beard = np.maximum(beard, _sig((-0.030 - Y) / 0.003))
        self.beard = beard * (1 - self.lips) * (1 - _line(dy, 0.002) * (ax < 0.028)) * self.face
        # flush
        self.cheek = (_bump(ax, Y, 0.040, -0.006, 0.016, 0.014) + 0.6 * _bump(X, Y, 0.0, -0.004, 0.008, 0.006)) * self.face
        # ---- wrinkle patterns (fixed per topology; amounts come from the strain)
        fh_y = Y - 0.056 + 0.0012 * np.sin(X * 95.0) + 0.0018 * (X / 0.05) ** 2
        fh_mask = _smoothstep(0.050, 0.058, Y) * (1 - _smoothstep(0.080, 0.088, Y)) * np.exp(-0.5 * (X / 0.040) ** 4)
        self.p_forehead = _periodic_lines(fh_y, 0.0095, lw * 1.2) * fh_mask * self.face
        gl_mask = _bump(X, Y, 0.0, 0.041, 0.009, 0.006)
        self.p_glabella = (_line(ax - 0.0040, lw) + 0.7 * _line(ax - 0.0075, lw)) * gl_mask * self.face
        nb_mask = _bump(ax, Y, 0.0075, 0.017, 0.005, 0.006)
        self.p_bunny = _periodic_lines(Y - 0.3 * ax, 0.0032, lw) * nb_mask * self.face
        # crow's feet: rays from the outer eye corner, outward
        cx0, cy0 = EYE_X + 0.0150, EYE_Y + 0.0005
        ang = np.arctan2(Y - cy0, ax - cx0)
        rad = np.hypot(ax - cx0, Y - cy0)
        rays = _line(np.sin(ang * 9.0 + 0.35) * rad, lw)
        self.p_crow = rays * _smoothstep(0.002, 0.006, rad) * (1 - _smoothstep(0.012, 0.019, rad)) \
            * (np.abs(ang) < 1.05) * self.face
        # lower-lid lines under the eye
        ll_mask = _bump(ax, Y, EYE_X + 0.004, EYE_Y - 0.0125, 0.011, 0.0035)
        self.p_lowerlid = _periodic_lines(Y - EYE_Y + 0.010 - 0.0035 * ((ax - EYE_X) / 0.012) ** 2, 0.0026, lw) \
            * ll_mask * self.face
        # nasolabial fold: a line from the side of the nose to beyond the mouth corner
        p0, p1 = np.array([0.0185, -0.007]), np.array([0.0315, -0.041])
        d = p1 - p0
        ln = np.hypot(*d)
        tt = ((ax - p0[0]) * d[0] + (Y - p0[1]) * d[1]) / ln ** 2
        tc = np.clip(tt, 0, 1)
        dist = np.hypot(ax - (p0[0] + tc * d[0]), Y - (p0[1] + tc * d[1]))
        seg_w = _smoothstep(-0.1, 0.08, tt) * (1 - _smoothstep(0.9, 1.15, tt))
        self.p_nasolabial = _line(dist, max(0.7e-3, 0.7 * px)) * seg_w * self.face
        self.nasolabial_side = _line(dist - 0.0035, 0.0025) * seg_w * self.face
        # driver regions (weights [H,W]) for wrinkle amounts taken from nearby strain
        self.w_cheek = _bump(ax, Y, 0.033, -0.016, 0.010, 0.010) * self.face

    # ------------------------------------------------------------------ neutral albedo
    def albedo(self, skin: SkinParams) -> np.ndarray:
        """The neutral albedo float32 [H,W,3] in [0,1] of ``skin``."""
        key = json.dumps(skin.to_dict(), sort_keys=True)
        if key in self._albedo_cache:
            return self._albedo_cache[key]
        rng = np.random.default_rng(int(skin.seed))
        X, Y = self.X, self.Y
        base = skin.base_color()
        img = np.ones(X.shape + (3,)) * base
        # low-frequency mottling and pores
        m1 = _value_noise(rng, X, Y, 0.018)
        m2 = _value_noise(rng, X, Y, 0.006)
        pores = _value_noise(rng, X, Y, max(0.0012, self.m_per_texel))
        img *= (1.0 + 0.035 * m1 + 0.02 * m2 + 0.018 * pores)[..., None]
        # flush: cheeks and nose more red
        red = skin.redness * self.cheek
        img *= 1.0 + red[..., None] * np.array([0.03, -0.06, -0.05])
        # eyelids: slightly darker, purplish; crease shadow; lash line
        img *= 1.0 - self.lid[..., None] * np.array([0.07, 0.10, 0.06])
        img *= 1.0 - 0.18 * self.crease[..., None]
        lash_col = np.asarray(skin.hair) * 0.5
        a = np.clip(0.9 * self.lash, 0, 1)[..., None]
        img = img * (1 - a) + lash_col * a
        # lips
        lip_col = base * np.array([0.88, 0.64, 0.66]) * (1.0 + 0.10 * skin.lip_tint * np.array([0.5, -0.6, -0.4]))
        lip_col = np.clip(lip_col, 0, 1)
        lip_var = 1.0 + 0.05 * self.lower_lip - 0.05 * self.lip_lines
        img = img * (1 - self.lips[..., None]) + (lip_col * lip_var[..., None]) * self.lips[..., None]
        # freckles, moles, blemishes (gaussian spots in feature space)
        spots = np.zeros(X.shape)
        reds = np.zeros(X.shape)
        nf = int(round(260 * skin.freckles))
        if nf:
            fx = rng.normal(0.0, 0.030, nf)
            fy = rng.normal(0.0, 0.018, nf) + rng.choice([-0.002, 0.010], nf)
            fr = rng.uniform(0.0006, 0.0012, nf)
            fa = rng.uniform(0.25, 0.6, nf)
            spots += self._splat(fx, fy, fr, fa)
        if skin.moles:
            mx = rng.uniform(-0.06, 0.06, skin.moles)
            my = rng.uniform(-0.07, 0.07, skin.moles)
            spots += self._splat(mx, my, rng.uniform(0.0010, 0.0017, skin.moles), rng.uniform(0.7, 1.0, skin.moles))
        nb = int(rng.integers(0, 6))
        if nb:
            reds += self._splat(rng.uniform(-0.05, 0.05, nb), rng.uniform(-0.06, 0.07, nb),
                                rng.uniform(0.0012, 0.002, nb), rng.uniform(0.3, 0.6, nb))
        spots = np.clip(spots, 0, 1) * (1 - self.lips) * self.face
        reds = np.clip(reds, 0, 1) * (1 - self.lips) * self.face
        img *= 1.0 - spots[..., None] * np.array([0.32, 0.42, 0.50])
        img *= 1.0 + reds[..., None] * np.array([0.02, -0.15, -0.12])
        # brows: hair-like streaks along x
        th = skin.brow_thickness
        half = (0.0028 - 0.0014 * np.clip((self._brow_ax - 0.012) / 0.042, 0, 1)) * th
        band = _sig((half - np.abs(self._brow_dist)) / 0.0005)
        span = _smoothstep(0.0065, 0.011, self._brow_ax) * (1 - _smoothstep(0.050, 0.058, self._brow_ax))
        streak = 0.5 + 0.5 * _value_noise(rng, X, Y + 0.25 * np.abs(X), 0.0009, ax=4.0)
        brow = np.clip(band * span * (0.45 + 0.55 * streak) * skin.brow_darkness, 0, 1) * self.face
        img = img * (1 - brow[..., None]) + np.asarray(skin.hair) * brow[..., None]
        # hairline and stubble
        hair = self.hair * (0.75 + 0.25 * _value_noise(rng, X, Y, 0.0015, ax=0.4))
        hair = np.clip(hair, 0, 1)
        img = img * (1 - hair[..., None]) + np.asarray(skin.hair) * hair[..., None]
        if skin.stubble > 0:
            st = np.clip(0.5 + 0.5 * _value_noise(rng, X, Y, max(0.0011, self.m_per_texel)), 0, 1)
            st = skin.stubble * self.beard * (0.35 + 0.65 * st) * 0.35
            img = img * (1 - st[..., None]) + np.asarray(skin.hair) * st[..., None]
        out = np.clip(img, 0, 1).astype(np.float32)
        self._albedo_cache[key] = out
        if len(self._albedo_cache) > 64:
            self._albedo_cache.pop(next(iter(self._albedo_cache)))
        return out

    def _splat(self, xs, ys, rs, amps) -> np.ndarray:
        out = np.zeros(self.X.shape)
        rmin = 0.6 * self.m_per_texel
        for x0, y0, r, a in zip(xs, ys, rs, amps):
            rr = max(r, rmin)
            near = (np.abs(self.X - x0) < 3 * rr) & (np.abs(self.Y - y0) < 3 * rr)
            if not near.any():
                continue
            g = np.exp(-0.5 * ((self.X[near] - x0) ** 2 + (self.Y[near] - y0) ** 2) / rr ** 2)
            out[near] += a * g * min(1.0, (r / rr) ** 2)
        return out

    # ------------------------------------------------------------------ the mouth atlas
    def _atlas(self, skin: SkinParams, openness: np.ndarray) -> np.ndarray:
        """Mouth-interior colours float [H,W,3] (only the fill region matters) for the openness
        [L] of one frame. Closed: the moist inner lip (mucosa); opening: the upper teeth (~7 mm
        below the upper lip edge), the lower teeth (~4 mm) and the dark oral cavity with the
        tongue between -- the teeth in shadow at small openings, the cavity darker the wider."""
        a, t = self.atlas_a, self.atlas_t
        L = len(openness)
        if L == 0:
            return np.zeros(a.shape + (3,))
        o = np.interp(a, np.linspace(0, 1, L), openness)             # [H,W]
        gap = np.maximum(o * OPEN_FULL, 1e-4)                          # metres
        base = skin.base_color()
        mucosa = base * np.array([0.72, 0.45, 0.47])
        cavity = np.array([0.13, 0.04, 0.05]) * (1.0 - 0.5 * o)[..., None]
        up_frac = np.clip(0.0070 / gap, 0.0, 0.42)
        lo_frac = np.clip(0.0040 / gap, 0.0, 0.22)
        mid = np.abs(a - 0.5) * 2.0                                     # 0 centre .. 1 corners
        vis = 1.0 - _smoothstep(0.55, 0.92, mid)                        # teeth fade toward corners
        edge = 0.05
        up_band = _sig((up_frac - t) / 0.02) * _sig((t - edge) / 0.015) * vis
        lo_band = _sig((t - (1 - lo_frac)) / 0.02) * _sig(((1 - edge) - t) / 0.015) * vis * 0.85
        gaps = 0.5 + 0.5 * np.cos(2 * np.pi * (a - 0.5) * 11.0)         # tooth boundaries
        lit = (0.35 + 0.65 * _smoothstep(0.002, 0.010, gap))[..., None]  # teeth in shadow when barely open
        tooth = np.array([0.90, 0.87, 0.78]) * lit * (1.0 - 0.25 * _smoothstep(0.85, 1.0, gaps)[..., None]) \
            * (1.0 - 0.35 * mid[..., None])
        img = cavity.copy()
        tongue = _bump(a, t, 0.5, 0.88, 0.22, 0.10) * _smoothstep(0.4, 0.9, o)
        img = img * (1 - tongue[..., None]) + (np.array([0.40, 0.13, 0.14]) * (1 - 0.5 * o[..., None])) * tongue[..., None]
        img = img * (1 - up_band[..., None]) + tooth * up_band[..., None]
        img = img * (1 - lo_band[..., None]) + tooth * lo_band[..., None]
        lipedge = np.clip(_sig((edge - t) / 0.01) + _sig((t - (1 - edge)) / 0.01), 0, 1)
        img = img * (1 - lipedge[..., None]) + mucosa * lipedge[..., None]
        w_open = _smoothstep(0.0, 0.2, o)[..., None]                    # fully "open" from 3 mm
        return mucosa * (1 - w_open) + img * w_open

    # ------------------------------------------------------------------ frames
    def synthesize(self, frames: np.ndarray, neutral: np.ndarray, skin: SkinParams | None = None,
                   return_float: bool = False) -> np.ndarray:
        """Textures of ``frames`` [T,N,3] (metres) of a subject with ``neutral`` [N,3] and
        appearance ``skin``: uint8 [T,H,W,3] (float32 in [0,1] with ``return_float``)."""
        fr = np.asarray(frames, np.float64)
        if fr.ndim == 2:
            fr = fr[None]
        self.layout.check_vertices(fr, "frames")
        neu = np.asarray(neutral, np.float64)
        self.layout.check_vertices(neu[None], "neutral")
        if not (np.all(np.isfinite(fr)) and np.all(np.isfinite(neu))):
            raise AnimateMeError("frames: expected finite coordinates, found NaN/inf")
        skin = skin or SkinParams()
        alb = self.albedo(skin).astype(np.float64)
        st = self.strain_maps(fr, neu)
        op = self.mouth_opening(fr, neu)
        out = np.empty((len(fr), self.size, self.size, 3), np.float32)
        for k in range(len(fr)):
            cu, cv = st["cu"][k], st["cv"][k]
            dark = np.zeros(cu.shape)
            a_fh = _smoothstep(0.02, 0.11, cv)
            a_gl = _smoothstep(0.02, 0.12, cu)
            a_nb = _smoothstep(0.02, 0.10, cv)
            a_lip = _smoothstep(0.04, 0.15, cu)
            # cheek compression (smile / raised cheeks), one scalar per side
            cheek_c = np.maximum(cu, cv) * self.w_cheek
            left = self.X >= 0
            wl, wr = (self.w_cheek * left).sum(), (self.w_cheek * ~left).sum()
            c_l = (cheek_c * left).sum() / max(wl, 1e-9)
            c_r = (cheek_c * ~left).sum() / max(wr, 1e-9)
            a_cheek = np.where(left, _smoothstep(0.015, 0.07, c_l), _smoothstep(0.015, 0.07, c_r))
            dark += 0.36 * a_fh * self.p_forehead
            dark += 0.30 * a_gl * self.p_glabella
            dark += 0.25 * a_nb * self.p_bunny
            dark += 0.22 * a_lip * self.lip_lines
            dark += 0.30 * a_cheek * self.p_crow + 0.20 * a_cheek * self.p_lowerlid
            dark += (0.08 + 0.22 * a_cheek) * self.p_nasolabial
            bright = 0.05 * a_cheek * self.nasolabial_side
            img = alb * (1.0 - np.clip(dark, 0, 0.8))[..., None] * (1.0 + bright)[..., None]
            if op.shape[1]:
                # inner lip band darkens as the mouth opens
                o_face = np.interp(np.clip((self.X + 0.0262) / 0.0524, 0, 1), np.linspace(0, 1, op.shape[1]), op[k])
                img *= (1.0 - 0.5 * o_face * self.lip_inner)[..., None]
                atlas = self._atlas(skin, op[k])
                img = np.where(self.fill[..., None], atlas, img)
            out[k] = np.clip(img, 0, 1)
        if return_float:
            return out
        return np.rint(out * 255.0).astype(np.uint8)


# ----------------------------------------------------------------------------- module API
_SYNTH_CACHE: dict = {}


def _synth_for(layout: UVLayout, size: int) -> TextureSynthesizer:
    key = (hashlib.sha1(np.ascontiguousarray(layout.faces).tobytes() + layout.uv.tobytes()).hexdigest(), int(size))
    s = _SYNTH_CACHE.get(key)
    if s is None:
        if len(_SYNTH_CACHE) >= 4:
            _SYNTH_CACHE.pop(next(iter(_SYNTH_CACHE)))
        s = TextureSynthesizer(layout, size)
        _SYNTH_CACHE[key] = s
    return s


def synthesize_textures(frames: np.ndarray, neutral: np.ndarray, faces: np.ndarray | None = None, *,
                        skin: SkinParams | int | None = None, size: int = 128,
                        layout: UVLayout | None = None) -> np.ndarray:
    """Albedo textures uint8 [T,H,W,3] of ``frames`` [T,N,3] (metres) given the subject's
    ``neutral`` [N,3]; ``faces`` [F,3] (or a ``layout``) gives the topology; ``skin`` a
    :class:`SkinParams` or an int seed."""
    if layout is None:
        if faces is None:
            raise AnimateMeError("faces: expected int [F,3] (or a UV layout), found none")
        layout = layout_for_mesh(np.asarray(neutral), np.asarray(faces))
    if not isinstance(skin, SkinParams):
        skin = sample_skin(0 if skin is None else int(skin))
    return _synth_for(layout, size).synthesize(frames, neutral, skin)


def neutral_texture(neutral: np.ndarray, faces: np.ndarray, *, skin: SkinParams | int | None = None,
                    size: int = 128, layout: UVLayout | None = None) -> np.ndarray:
    """The neutral texture uint8 [H,W,3] of a subject (``neutral`` [N,3], ``faces`` [F,3])."""
    return synthesize_textures(np.asarray(neutral)[None], neutral, faces, skin=skin, size=size,
                               layout=layout)[0]


# ----------------------------------------------------------------------------- files
_NUM = re.compile(r"(\d+)")


def _frame_number(name: str) -> int | None:
    stem = Path(name).stem
    last = stem.rsplit(".", 1)[-1]
    if last.isdigit():
        return int(last)
    runs = _NUM.findall(stem)
    return int(runs[-1]) if runs else None


def texture_path_for(mesh_path: str | os.PathLike, suffix: str = ".png") -> Path:
    """The texture beside a frame's mesh: ``.../<expr>.<frame>.ply`` -> ``.../<expr>.<frame>.png``."""
    return Path(mesh_path).with_suffix(suffix)


def write_texture_sequence(seq_dir: str | os.PathLike, expression: str, textures: np.ndarray,
                           frame_numbers=None) -> list[Path]:
    """Write uint8 ``textures`` [T,H,W,3] as ``seq_dir/<expression>.<frame:06d>.png`` (frames
    numbered from 1 unless ``frame_numbers`` [T] is given), each atomically. Returns the paths."""
    from PIL import Image

    from ..utils import atomic_path

    tex = np.asarray(textures)
    if tex.ndim != 4 or tex.shape[-1] != 3 or tex.dtype != np.uint8:
        raise AnimateMeError(f"textures: expected uint8 [T,H,W,3], found {tex.dtype} {list(tex.shape)}")
    nums = list(range(1, len(tex) + 1)) if frame_numbers is None else [int(x) for x in frame_numbers]
    if len(nums) != len(tex):
        raise AnimateMeError(f"frame_numbers: expected {len(tex)}, found {len(nums)}")
    d = Path(seq_dir)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for im, k in zip(tex, nums):
        p = d / f"{expression}.{k:06d}.png"
        with atomic_path(p) as tmp:
            Image.fromarray(im).save(tmp, format="PNG", compress_level=6)
        paths.append(p)
    return paths


def read_texture_image(path: str | os.PathLike, size: int | None = None) -> np.ndarray:
    """One texture image -> uint8 [H,W,3] (RGB; alpha dropped; resized to ``size`` if given)."""
    from PIL import Image

    p = Path(path)
    if not p.is_file():
        raise AnimateMeError(f"{p}: expected a texture image, found no such file")
    try:
        with Image.open(p) as im:
            im = im.convert("RGB")
            if size is not None and im.size != (int(size), int(size)):
                im = im.resize((int(size), int(size)), Image.BICUBIC)
            return np.asarray(im, dtype=np.uint8).copy()
    except (OSError, ValueError) as exc:
        raise AnimateMeError(f"{p}: expected a PNG/JPEG image, found unreadable data ({exc})") from None


def read_texture_sequence(seq_dir: str | os.PathLike, size: int | None = None,
                          frame_numbers=None) -> np.ndarray:
    """All texture images of one sequence folder (``*.png``/``*.jpg``, sorted by frame number
    numerically) -> uint8 [T,H,W,3]. ``frame_numbers``: only these frames, in this order (an
    error names the first missing one). ``size``: resize every image to size x size."""
    d = Path(seq_dir)
    if not d.is_dir():
        raise AnimateMeError(f"{d}: expected a folder of texture images, found no such folder")
    files = {}
    for p in d.iterdir():
        if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."):
            k = _frame_number(p.name)
            if k is not None:
                files.setdefault(k, p)
    if not files:
        raise AnimateMeError(f"{d}: expected texture images <name>.<frame>.png, found none")
    keys = sorted(files) if frame_numbers is None else [int(k) for k in frame_numbers]
    out = []
    first_shape = None
    for k in keys:
        if k not in files:
            raise AnimateMeError(f"{d}: expected a texture for frame {k}, found none")
        im = read_texture_image(files[k], size)
        if first_shape is None:
            first_shape = im.shape
        elif im.shape != first_shape:
            raise AnimateMeError(f"{files[k]}: expected {first_shape[1]}x{first_shape[0]} like the "
                                 f"first frame, found {im.shape[1]}x{im.shape[0]}")
        out.append(im)
    return np.stack(out)


def synthesize_texture_dataset(root: str | os.PathLike, size: int = 128, seed: int = 0,
                               overwrite: bool = False,
                               progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Add procedural textures to a CoMA-layout dataset: one PNG beside every frame's PLY
    (``<root>/<subject>/<expression>/<expression>.<frame>.png``), each subject with its own
    :class:`SkinParams` (from its name and ``seed``), the frame's appearance following its
    geometry relative to the sequence's first frame. Writes ``<root>/textures.json``.
    Sequences whose PNGs all exist are skipped unless ``overwrite``. Returns the meta dict."""
    import time

    from ..data.coma import read_dataset
    from ..utils import write_json_atomic

    t0 = time.perf_counter()
    root = Path(root)
    raw = read_dataset(root)
    if not raw.sequences:
        raise AnimateMeError(f"{root}: expected sequences, found none")
    n0 = raw.sequences[0].frames[0]
    layout = layout_for_mesh(n0, raw.faces)
    synth = _synth_for(layout, size)
    skins = {}
    written = 0
    for i, seq in enumerate(raw.sequences):
        skin = skins.get(seq.subject) or skin_for_subject(seq.subject, seed)
        skins[seq.subject] = skin
        paths = [texture_path_for(root / p) for p in (seq.frame_paths or [])]
        if not paths:
            raise AnimateMeError(f"{seq.subject}/{seq.expression}: expected frame files, found none")
        if not overwrite and all(p.exists() for p in paths):
            if progress:
                progress(i + 1, len(raw.sequences), f"{seq.subject}/{seq.expression} (kept)")
            continue
        tex = synth.synthesize(seq.frames, seq.frames[0], skin)
        from PIL import Image

        from ..utils import atomic_path

        for im, p in zip(tex, paths):
            with atomic_path(p) as tmp:
                Image.fromarray(im).save(tmp, format="PNG", compress_level=6)
        written += len(paths)
        if progress:
            progress(i + 1, len(raw.sequences), f"{seq.subject}/{seq.expression}")
    meta = {"format": "animateme.textures", "version": 1, "size": int(size), "seed": int(seed),
            "uv_method": layout.method, "files_written": written,
            "subjects": {k: v.to_dict() for k, v in skins.items()},
            "time_s": round(time.perf_counter() - t0, 3)}
    write_json_atomic(root / "textures.json", meta)
    return meta


def read_texture_dataset(root: str | os.PathLike, raw=None, size: int | None = None,
                         texture_root: str | os.PathLike | None = None):
    """Textures of every sequence of a CoMA-layout dataset: a list (in ``raw.sequences`` order)
    of uint8 [T,H,W,3], frame t being the texture of the sequence's frame t. Textures are looked
    up beside each PLY (``<expr>.<frame>.png``), or, with ``texture_root``, in
    ``<texture_root>/<subject>/<expression>/`` (one image per frame, same frame numbers).
    Raises AnimateMeError naming the first missing image."""
    from ..data.coma import read_dataset

    root = Path(root)
    raw = raw if raw is not None else read_dataset(root)
    out = []
    for seq in raw.sequences:
        nums = [_frame_number(Path(p).name) for p in (seq.frame_paths or [])]
        if texture_root is None:
            files = [texture_path_for(root / p) for p in seq.frame_paths or []]
            alt = [texture_path_for(root / p, ".jpg") for p in seq.frame_paths or []]
            files = [f if f.exists() or not a.exists() else a for f, a in zip(files, alt)]
            missing = [f for f in files if not f.exists()]
            if missing:
                raise AnimateMeError(f"{missing[0]}: expected a texture beside the frame's mesh, found none "
                                     "(run `animateme synth-texture` for synthetic data)")
            ims = [read_texture_image(f, size) for f in files]
            shapes = {im.shape for im in ims}
            if len(shapes) != 1:
                raise AnimateMeError(f"{files[0].parent}: expected textures of one size, found {sorted(shapes)}")
            out.append(np.stack(ims))
        else:
            out.append(read_texture_sequence(Path(texture_root) / seq.subject / seq.expression, size,
                                             frame_numbers=nums))
    return out
