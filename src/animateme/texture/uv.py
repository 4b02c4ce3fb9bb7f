"""UV parameterisation of a face mesh, the mouth-interior fill, and rasterisation into UV space.

Conventions
-----------
``uv`` float32 [N,2] in [0,1]: u grows to the viewer's right (+x), v grows UP (+y), as in OBJ.
Texel (row i, column j) of an image [H,W,3] covers u in [j/W, (j+1)/W), v in [1-(i+1)/H, 1-i/H)
(row 0 is the TOP of the image). glTF's TEXCOORD_0 is (u, 1 - v).

Layout (:class:`UVLayout`):

- the face occupies the top of the square, the 2-D reference coordinates scaled uniformly
  (aspect kept, so a texel is square on the face) into u in [margin, 1-margin],
  v in [band, 1-margin];
- the **mouth slit** (upper and lower lip edges that coincide at rest: duplicated vertices) has
  zero area in UV. When the mouth opens the mesh has a hole there; :meth:`UVLayout.augment`
  closes it with a **mouth-interior fill**: ``fill_rows + 1`` rows of new vertices interpolated
  from the upper lip edge (row 0) to the lower lip edge (row R), pushed back (-z) in proportion
  to the opening, whose UVs map onto the **atlas** rectangle in the free band below the chin.
  The texture's atlas holds the teeth and the dark oral cavity, so a textured render shows them
  as the mouth opens. At rest the fill has zero area (all rows coincide) and is invisible.

Two ways to build a layout (:func:`layout_for_mesh` picks automatically):

- ``"synthetic"``: the synthetic face template's own surface parameters (u = arc length around
  the head, v = height; :mod:`animateme.data.synthetic_face`), exact and low-distortion, with
  its known mouth slit;
- ``"planar"``: planar projection of the reference neutral's (x, y) -- fine for a front-of-head
  height field; the slit is detected as boundary vertices that coincide at rest.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import AnimateMeError
from ..mesh.io import check_face_array

__all__ = ["UVLayout", "UVRaster", "layout_for_mesh", "synthetic_layout", "planar_layout",
           "texel_centers"]

ATLAS = (0.22, 0.03, 0.78, 0.18)   # mouth-interior atlas rectangle (u0, v0, u1, v1) in UV
FACE_BAND = 0.205                  # the face starts above this v (the atlas lives below)
MARGIN = 0.03
FILL_ROWS = 4
FILL_DEPTH = 0.45                  # push-back of the fill's middle row, as a fraction of the gap


@dataclass
class UVLayout:
    """A UV layout of one mesh topology.

    uv float32 [N,2] in [0,1]; faces int64 [F,3]; coords float32 [N,2]: the reference 2-D
    coordinates (metres) the layout was made from (the synthetic face's feature (x, y), or the
    reference neutral's (x, y)); upper_chain / lower_chain int64 [L]: the lip edges around the
    mouth slit from the right corner (-x) to the left corner (+x); both start and end at the
    shared corners (empty arrays: no slit, no fill); atlas (u0, v0, u1, v1); fill_rows R;
    method "synthetic" | "planar".
    """

    uv: np.ndarray
    faces: np.ndarray
    coords: np.ndarray
    upper_chain: np.ndarray
    lower_chain: np.ndarray
    atlas: tuple = ATLAS
    fill_rows: int = FILL_ROWS
    method: str = "planar"
    meta: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ sizes
    @property
    def n_vertices(self) -> int:
        return int(self.uv.shape[0])

    @property
    def has_mouth(self) -> bool:
        return len(self.upper_chain) >= 3

    @property
    def n_fill_vertices(self) -> int:
        return (self.fill_rows + 1) * len(self.upper_chain) if self.has_mouth else 0

    # ------------------------------------------------------------------ the mouth fill
    def fill_uv(self) -> np.ndarray:
        """float32 [M,2]: atlas UVs of the fill vertices (row-major: row r, column i)."""
        if not self.has_mouth:
            return np.zeros((0, 2), np.float32)
        u0, v0, u1, v1 = self.atlas
        L, R = len(self.upper_chain), self.fill_rows
        a = np.linspace(0.0, 1.0, L)
        t = np.linspace(0.0, 1.0, R + 1)
        uu = u0 + (u1 - u0) * a[None, :].repeat(R + 1, 0)
        vv = v1 - (v1 - v0) * t[:, None].repeat(L, 1)
        return np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float32)

    def fill_faces(self) -> np.ndarray:
        """int64 [G,3]: fill triangles, indices into the augmented vertex array (offset N),
        counter-clockwise seen from +z (front-facing). Degenerate corner triangles are kept
        (zero area, harmless)."""
        if not self.has_mouth:
            return np.zeros((0, 3), np.int64)
        L, R, n = len(self.upper_chain), self.fill_rows, self.n_vertices
        idx = n + np.arange((R + 1) * L).reshape(R + 1, L)
        a, b = idx[:-1, :-1], idx[:-1, 1:]       # row r (upper), columns i, i+1
        d, c = idx[1:, :-1], idx[1:, 1:]         # row r+1 (lower)
        # rows go down (-y) and columns right (+x): (a, d, c) and (a, c, b) are CCW from +z
        t1 = np.stack([a, d, c], -1).reshape(-1, 3)
        t2 = np.stack([a, c, b], -1).reshape(-1, 3)
        return np.concatenate([t1, t2], 0).astype(np.int64)

    def fill_positions(self, vertices: np.ndarray) -> np.ndarray:
        """Fill vertex positions [..., M, 3] of ``vertices`` [..., N, 3] (metres): rows
        interpolated from the upper to the lower lip edge, the inner rows pushed back (-z) by
        ``FILL_DEPTH`` x the local gap (a cavity); zero area when the lips touch."""
        v = np.asarray(vertices)
        if not self.has_mouth:
            return np.zeros(v.shape[:-2] + (0, 3), v.dtype)
        up = v[..., self.upper_chain, :]
        lo = v[..., self.lower_chain, :]
        t = np.linspace(0.0, 1.0, self.fill_rows + 1)
        shape = (1,) * (v.ndim - 2) + (len(t), 1, 1)
        t = t.reshape(shape)
        rows = (1.0 - t) * up[..., None, :, :] + t * lo[..., None, :, :]   # [..., R+1, L, 3]
        gap = np.linalg.norm(up - lo, axis=-1)[..., None, :]               # [..., 1, L]
        push = FILL_DEPTH * gap * np.sin(np.pi * t[..., 0])
        rows = rows.copy()
        rows[..., 2] -= push
        return rows.reshape(v.shape[:-2] + (-1, 3)).astype(v.dtype, copy=False)

    def augment(self, vertices: np.ndarray):
        """The textured mesh: (vertices [..., N+M, 3], faces int64 [F+G, 3], uv float32 [N+M, 2])
        for ``vertices`` [..., N, 3] of this topology (mesh + mouth-interior fill)."""
        v = np.asarray(vertices)
        self.check_vertices(v)
        fv = self.fill_positions(v)
        verts = np.concatenate([v, fv], axis=-2)
        faces = np.concatenate([self.faces, self.fill_faces()], 0)
        uv = np.concatenate([self.uv, self.fill_uv()], 0)
        return verts, faces, uv

    def all_faces(self) -> np.ndarray:
        return np.concatenate([self.faces, self.fill_faces()], 0)

    def all_uv(self) -> np.ndarray:
        return np.concatenate([self.uv, self.fill_uv()], 0)

    # ------------------------------------------------------------------ checks / io
    def check_vertices(self, vertices: np.ndarray, source: str = "vertices") -> None:
        v = np.asarray(vertices)
        if v.ndim < 2 or v.shape[-1] != 3 or v.shape[-2] != self.n_vertices:
            raise AnimateMeError(f"{source}: expected [..., {self.n_vertices}, 3] (the texture "
                                 f"layout's topology), found shape {list(v.shape)}")

    def check_faces(self, faces: np.ndarray, source: str = "faces") -> None:
        f = np.asarray(faces)
        if f.shape != self.faces.shape or not np.array_equal(f, self.faces):
            raise AnimateMeError(f"{source}: expected the texture model's topology "
                                 f"({self.faces.shape[0]} faces), found {f.shape[0] if f.ndim else 0} "
                                 "faces that differ")

    def to_arrays(self, prefix: str = "uv/") -> dict:
        return {
            f"{prefix}uv": self.uv.astype(np.float32), f"{prefix}faces": self.faces.astype(np.int64),
            f"{prefix}coords": self.coords.astype(np.float32),
            f"{prefix}upper_chain": self.upper_chain.astype(np.int64),
            f"{prefix}lower_chain": self.lower_chain.astype(np.int64),
            f"{prefix}atlas": np.asarray(self.atlas, np.float64),
            f"{prefix}fill_rows": np.asarray(self.fill_rows, np.int64),
            f"{prefix}method": np.asarray(self.method),
        }

    @classmethod
    def from_arrays(cls, d, prefix: str = "uv/") -> "UVLayout":
        try:
            return cls(uv=np.asarray(d[f"{prefix}uv"], np.float32),
                       faces=np.asarray(d[f"{prefix}faces"], np.int64),
                       coords=np.asarray(d[f"{prefix}coords"], np.float32),
                       upper_chain=np.asarray(d[f"{prefix}upper_chain"], np.int64),
                       lower_chain=np.asarray(d[f"{prefix}lower_chain"], np.int64),
                       atlas=tuple(float(a) for a in np.asarray(d[f"{prefix}atlas"]).reshape(4)),
                       fill_rows=int(np.asarray(d[f"{prefix}fill_rows"]).reshape(-1)[0]),
                       method=str(np.asarray(d[f"{prefix}method"]).reshape(-1)[0]))
        except KeyError as exc:
            raise AnimateMeError(f"uv layout: expected array {exc.args[0]!r}, found none") from None

    def to_torch(self, prefix: str = "uv/") -> dict:
        """The layout as tensors (for checkpoints loadable with ``weights_only=True``)."""
        import torch

        out = {}
        for k, v in self.to_arrays(prefix).items():
            if v.dtype.kind == "U":
                continue
            out[k] = torch.from_numpy(np.ascontiguousarray(v))
        return out

    @classmethod
    def from_torch(cls, d, method: str = "planar", prefix: str = "uv/") -> "UVLayout":
        arrays = {k: (v.numpy() if hasattr(v, "numpy") else v) for k, v in d.items() if k.startswith(prefix)}
        arrays[f"{prefix}method"] = np.asarray(method)
        return cls.from_arrays(arrays, prefix)


# ----------------------------------------------------------------------------- building layouts
def _normalise(coords2: np.ndarray) -> np.ndarray:
    """Uniformly scale 2-D coordinates [N,2] into u in [MARGIN, 1-MARGIN], v in [FACE_BAND,
    1-MARGIN] (aspect kept; centred in u, top-aligned in v)."""
    c = np.asarray(coords2, np.float64)
    lo, hi = c.min(0), c.max(0)
    span = np.maximum(hi - lo, 1e-12)
    s = min((1.0 - 2 * MARGIN) / span[0], (1.0 - MARGIN - FACE_BAND - 0.01) / span[1])
    u = 0.5 + (c[:, 0] - 0.5 * (lo[0] + hi[0])) * s
    v = (1.0 - MARGIN) - (hi[1] - c[:, 1]) * s
    return np.stack([u, v], 1).astype(np.float32)


def synthetic_layout(template) -> UVLayout:
    """The layout of a :class:`animateme.data.synthetic_face.FaceTemplate` from its surface
    parameters (u, v) (metres); its mouth slit gives the fill chains."""
    uv = _normalise(np.asarray(template.uv, np.float64))
    cr, cl = (int(c) for c in template.mouth_corners)
    su = np.asarray(template.slit_upper, np.int64)
    sl = np.asarray(template.slit_lower, np.int64)
    coords = np.asarray(template.coords, np.float64)
    order = np.argsort(coords[su, 0], kind="stable")
    upper = np.concatenate([[cr], su[order], [cl]]).astype(np.int64)
    lower = np.concatenate([[cr], sl[order], [cl]]).astype(np.int64)
    return UVLayout(uv=uv, faces=np.asarray(template.faces, np.int64), coords=coords.astype(np.float32),
                    upper_chain=upper, lower_chain=lower, method="synthetic")


def _boundary_vertices(faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Boundary edges int64 [E,2] and a bool [N] mask of boundary vertices."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], 0)
    key = np.sort(e, 1)
    uniq, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    bd = uniq[cnt == 1]
    mask = np.zeros(n, bool)
    mask[bd.ravel()] = True
    return bd, mask


def _detect_slit(vertices: np.ndarray, faces: np.ndarray):
    """Upper/lower lip-edge chains of a slit made of duplicated boundary vertices (coincident at
    rest), or two empty arrays."""
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, np.float64)
    n = len(v)
    bd_edges, bmask = _boundary_vertices(faces, n)
    bidx = np.flatnonzero(bmask)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(bidx) < 2:
        return empty
    tree = cKDTree(v[bidx])
    scale = float(np.linalg.norm(v.max(0) - v.min(0)))
    pairs = tree.query_pairs(r=1e-7 * max(scale, 1e-9), output_type="ndarray")
    if len(pairs) < 2:
        return empty
    a, b = bidx[pairs[:, 0]], bidx[pairs[:, 1]]
    # which of a pair is the upper lip: its incident faces lie above it (centroid y)
    cent_y = v[faces].mean(1)[:, 1]
    fy_sum = np.bincount(faces.ravel(), weights=np.repeat(cent_y, 3), minlength=n)
    fy_cnt = np.bincount(faces.ravel(), minlength=n)
    mean_fy = fy_sum / np.maximum(fy_cnt, 1)
    a_up = mean_fy[a] >= mean_fy[b]
    upper = np.where(a_up, a, b)
    lower = np.where(a_up, b, a)
    order = np.argsort(v[upper, 0], kind="stable")
    upper, lower = upper[order], lower[order]
    # corners: boundary neighbours of the chain ends that are not duplicated
    dup = set(upper.tolist()) | set(lower.tolist())
    nbr: dict[int, set] = {}
    for p, q in bd_edges.tolist():
        nbr.setdefault(p, set()).add(q)
        nbr.setdefault(q, set()).add(p)

    def corner(end_u, end_l):
        cand = (nbr.get(int(end_u), set()) & nbr.get(int(end_l), set())) - dup
        return int(next(iter(cand))) if len(cand) == 1 else None

    cr, cl = corner(upper[0], lower[0]), corner(upper[-1], lower[-1])
    if cr is None or cl is None:
        return empty
    return (np.concatenate([[cr], upper, [cl]]).astype(np.int64),
            np.concatenate([[cr], lower, [cl]]).astype(np.int64))


def planar_layout(vertices: np.ndarray, faces: np.ndarray) -> UVLayout:
    """Planar projection of the reference ``vertices`` [N,3] (x right, y up) into UV; the mouth
    slit (if any) is detected as coincident boundary vertices."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    uv = _normalise(v[:, :2])
    up, lo = _detect_slit(v, f)
    return UVLayout(uv=uv, faces=f, coords=v[:, :2].astype(np.float32), upper_chain=up,
                    lower_chain=lo, method="planar")


def layout_for_mesh(vertices: np.ndarray, faces: np.ndarray, method: str = "auto") -> UVLayout:
    """A UV layout for the topology of ``vertices`` [N,3] / ``faces`` [F,3].

    ``method="auto"``: the synthetic face's parameterisation when the topology is the synthetic
    template's (same vertex count and identical faces), else a planar projection.
    """
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise AnimateMeError(f"vertices: expected float [N,3], found shape {list(v.shape)}")
    check_face_array(f, len(v), nonempty=True)
    if method not in ("auto", "synthetic", "planar"):
        raise AnimateMeError(f"uv method: expected auto, synthetic or planar, found {method!r}")
    if method in ("auto", "synthetic"):
        tpl = _matching_template(len(v), f)
        if tpl is not None:
            return synthetic_layout(tpl)
        if method == "synthetic":
            raise AnimateMeError(f"faces: expected the synthetic face topology, found a mesh of "
                                 f"{len(v)} vertices that does not match it")
    return planar_layout(v, f.astype(np.int64))


def _matching_template(n: int, faces: np.ndarray):
    if not 150 <= n <= 200000:
        return None
    try:
        from ..data.synthetic_face import make_face_template

        tpl = make_face_template(n)
    except Exception:  # noqa: BLE001 - any failure just means "not the synthetic face"
        return None
    if tpl.n_vertices == n and tpl.faces.shape == faces.shape and np.array_equal(tpl.faces, faces):
        return tpl
    return None


# ----------------------------------------------------------------------------- rasterising in UV
def texel_centers(size: int) -> np.ndarray:
    """UV of the texel centres, float64 [H,W,2] (row 0 at the top: v = 1 - (i + 0.5)/H)."""
    s = int(size)
    j = (np.arange(s) + 0.5) / s
    u, vv = np.meshgrid(j, 1.0 - j)
    return np.stack([u, vv], -1)


class UVRaster:
    """Per-texel triangle and barycentric weights of a layout (mesh + mouth fill) at one size.

    face_id int64 [H*W] (index into ``layout.all_faces()``; texels outside every triangle take
    their nearest covered texel's triangle and its clamped barycentrics, so values extend into the
    gutters without seams); bary float64 [H*W,3]; covered bool [H,W]; region int8 [H,W]
    (1 face, 2 mouth fill, 0 gutter nearest to the face, 3 gutter nearest to the fill).
    """

    def __init__(self, layout: UVLayout, size: int = 128):
        from ..export.render import _rasterize
        from scipy.ndimage import distance_transform_edt

        s = int(size)
        if not 8 <= s <= 4096:
            raise AnimateMeError(f"texture size: expected 8..4096 pixels, found {size}")
        self.layout = layout
        self.size = s
        faces = layout.all_faces()
        uv = layout.all_uv().astype(np.float64)
        px = uv[:, 0] * s
        py = (1.0 - uv[:, 1]) * s
        ids = _rasterize(px, py, np.zeros(len(uv)), faces, s, s, cull=False)
        covered = ids >= 0
        if not covered.any():
            raise AnimateMeError("uv layout: expected triangles covering some texels, found none")
        if (~covered).any():
            _, (ii, jj) = distance_transform_edt(~covered.reshape(s, s), return_indices=True)
            src = (ii * s + jj).ravel()
        else:
            src = np.arange(s * s)
        fid = ids[src]
        cx = (np.arange(s * s) % s) + 0.5
        cy = (np.arange(s * s) // s) + 0.5
        a, b, c = faces[fid, 0], faces[fid, 1], faces[fid, 2]
        e1x, e1y = px[b] - px[a], py[b] - py[a]
        e2x, e2y = px[c] - px[a], py[c] - py[a]
        det = e1x * e2y - e2x * e1y
        det = np.where(np.abs(det) < 1e-18, 1e-18, det)
        dx, dy = cx - px[a], cy - py[a]
        l1 = (dx * e2y - e2x * dy) / det
        l2 = (e1x * dy - dx * e1y) / det
        bary = np.stack([1.0 - l1 - l2, l1, l2], 1)
        bary = np.clip(bary, 0.0, None)
        bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
        self.face_id = fid
        self.bary = bary
        self.covered = covered.reshape(s, s)
        is_fill = fid >= len(layout.faces)
        region = np.where(is_fill, 2, 1).astype(np.int8)
        region[~covered] = np.where(is_fill[~covered], 3, 0)
        self.region = region.reshape(s, s)
        self._faces = faces

    @property
    def face_mask(self) -> np.ndarray:
        """bool [H,W]: texels on the face surface (not the fill, not gutter)."""
        return self.region == 1

    @property
    def fill_mask(self) -> np.ndarray:
        """bool [H,W]: texels of the mouth-interior atlas covered by the fill."""
        return self.region == 2

    def interpolate(self, values: np.ndarray) -> np.ndarray:
        """Per-vertex ``values`` [V,C] or [B,V,C] (V = N or N + M fill vertices; fill values for
        V = N are taken from the lip edges) -> per-texel float [B,H,W,C] (or [H,W,C])."""
        x = np.asarray(values, np.float64)
        single = x.ndim == 2
        if single:
            x = x[None]
        n, nall = self.layout.n_vertices, self.layout.n_vertices + self.layout.n_fill_vertices
        if x.shape[1] == n and nall > n:
            up = x[:, self.layout.upper_chain]
            lo = x[:, self.layout.lower_chain]
            t = np.linspace(0, 1, self.layout.fill_rows + 1)[None, :, None, None]
            fill = ((1 - t) * up[:, None] + t * lo[:, None]).reshape(x.shape[0], -1, x.shape[-1])
            x = np.concatenate([x, fill], 1)
        if x.shape[1] != nall:
            raise AnimateMeError(f"values: expected per-vertex values for {n} or {nall} vertices, "
                                 f"found {x.shape[1]}")
        f = self._faces[self.face_id]                       # [HW,3]
        out = np.einsum("hk,bhkc->bhc", self.bary, x[:, f])
        out = out.reshape(x.shape[0], self.size, self.size, x.shape[-1])
        return out[0] if single else out
