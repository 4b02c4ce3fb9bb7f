"""The procedural synthetic face: a fixed-topology triangle mesh of the front of a head.

Geometry (metres, +x to the subject's left = the viewer's right, +y up, +z toward the viewer,
origin near the centre of the head):

* The surface is a grid over a parameter domain (u, v): u is an arc-length-like horizontal
  coordinate around the head (angle theta = u / R_THETA around the vertical axis), v is the
  height. A superellipse head section ``A(v) x B(v)`` gives the base; facial features (forehead,
  brow ridges, eye sockets with closed eyelids, nose, cheeks, cheekbones, nasolabial folds,
  lips, mouth slit, mentolabial sulcus, chin, jaw) are smooth scalar offsets along the base
  normal, so the mesh is a manifold disc whatever the shape parameters.
* The mask of grid cells kept is the face outline: hairline at the top, the front of the ears at
  the sides, the jaw line at the bottom.
* The mouth slit is the grid row v = MOUTH_Y between the two mouth corners: its interior
  vertices are duplicated; faces above the slit use the originals (upper lip), faces below use
  the copies (lower lip, appended at the end of the vertex array), so the mouth can open.
  The two corners are shared.

Identities (:func:`sample_identities`) change the shape parameters (face width/height, lower
face height, jaw width, chin, nose, cheekbones, cheeks, lips, mouth width, brows, eyes,
forehead) and add a smooth random displacement field; topology never changes.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from ..errors import AnimateMeError

# ----------------------------------------------------------------------------- layout constants
R_THETA = 0.085        # u (m) -> angle theta = u / R_THETA
MOUTH_Y = -0.034       # height of the mouth slit (m)
MOUTH_CORNER_X = 0.0245  # |x| of the mouth corners on the template (m)
V_TOP = 0.095          # hairline at the midline (m)
V_CHIN = -0.094        # bottom of the chin (m)
U_SIDE = 0.116         # half-width of the domain in u (m): the front of the ears
U_JAW = 0.108          # |u| where the jaw line meets the side
V_JAW_SIDE = -0.040    # height of the jaw angle
SUPER_N = 2.3          # superellipse exponent of the head section (2 = ellipse; larger = flatter front)


@dataclass
class FaceShape:
    """Identity shape parameters. Scales are dimensionless (1 = template), offsets in metres.

    ``field`` is a smooth random displacement field: float [K, 5] rows (cx, cy, sigma, amp_sym,
    amp_asym) of Gaussian bumps along the surface normal (metres).
    """

    width: float = 1.0
    height: float = 1.0
    depth: float = 1.0
    lower_face: float = 1.0
    jaw_width: float = 1.0
    chin_protrusion: float = 0.0
    chin_height: float = 0.0
    nose_protrusion: float = 1.0
    nose_width: float = 1.0
    nose_length: float = 1.0
    nose_tip_y: float = 0.0
    cheekbones: float = 1.0
    cheeks: float = 1.0
    lip_upper: float = 1.0
    lip_lower: float = 1.0
    mouth_width: float = 1.0
    brow_ridge: float = 1.0
    brow_y: float = 0.0
    eye_depth: float = 1.0
    eye_spacing: float = 0.0
    forehead_slope: float = 1.0
    field: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "field"}
        d = {k: float(v) for k, v in d.items()}
        d["field"] = np.asarray(self.field, dtype=float).round(6).tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FaceShape":
        known = {f.name for f in fields(cls)}
        kw = {k: v for k, v in d.items() if k in known}
        if "field" in kw:
            kw["field"] = np.asarray(kw["field"], dtype=float).reshape(-1, 5)
        return cls(**kw)


@dataclass
class FaceTemplate:
    """The synthetic face mesh (the mean identity) and everything expressions need.

    vertices float32 [N,3] (m); faces int64 [F,3] (CCW seen from the front, normals toward +z);
    uv float64 [N,2] parameter coordinates (u, v) of every vertex (a lower-lip copy has the same
    (u, v) as its upper original); coords float64 [N,2] template feature coordinates (x, y) (m);
    landmarks int64 [68] iBUG-ordered vertex indices; slit_upper / slit_lower int64 [K]
    (original / duplicated vertex of each interior slit point, left to right); mouth_corners
    int64 [2] (right = -x, left = +x); lip_side int8 [N] (+1 upper slit original, -1 lower copy,
    0 elsewhere); regions dict name -> float32 [N] weights in [0,1]; grid_step (m).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    coords: np.ndarray
    landmarks: np.ndarray
    slit_upper: np.ndarray
    slit_lower: np.ndarray
    mouth_corners: np.ndarray
    lip_side: np.ndarray
    regions: dict
    grid_step: float

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])


# ----------------------------------------------------------------------------- small helpers
def _bump(x, y, cx, cy, sx, sy):
    return np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


def _sig(t):
    return 0.5 * (1.0 + np.tanh(0.5 * t))


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _interp(y, knots, values):
    """Smooth (monotone cubic) interpolation of a profile over height."""
    from scipy.interpolate import PchipInterpolator

    return PchipInterpolator(np.asarray(knots, float), np.asarray(values, float), extrapolate=True)(y)


def _seg_dist(x, y, p0, p1):
    """Signed distance to the segment p0->p1 (positive to the right of the direction) and the
    position t in [0,1] along it."""
    p0 = np.asarray(p0, float)
    d = np.asarray(p1, float) - p0
    ln = np.hypot(*d)
    t = ((x - p0[0]) * d[0] + (y - p0[1]) * d[1]) / ln ** 2
    tc = np.clip(t, 0.0, 1.0)
    px, py = p0[0] + tc * d[0], p0[1] + tc * d[1]
    side = np.sign((x - p0[0]) * d[1] - (y - p0[1]) * d[0])
    return side * np.hypot(x - px, y - py), t


# ----------------------------------------------------------------------------- domain and mask
def _v_jaw(u):
    """Bottom boundary (jaw line) of the domain as a function of u."""
    a = np.clip(np.abs(u) / U_JAW, 0.0, 1.0)
    return V_CHIN + (V_JAW_SIDE - V_CHIN) * a ** 2.1


def _v_top(u):
    a = np.abs(u) / U_SIDE
    return V_TOP - 0.030 * a ** 2.5


def _u_side(v):
    """Side boundary: the front of the ears; narrower at the temples."""
    return U_SIDE - 0.012 * _smoothstep(0.045, V_TOP, v)


def _inside(u, v):
    return (v <= _v_top(u)) & (np.abs(u) <= _u_side(v)) & (v >= _v_jaw(u) - 1e-9) & (v >= V_CHIN - 1e-9)


def _grid(h):
    """Grid columns/rows for spacing h; the mouth row sits exactly at v = MOUTH_Y."""
    ni = int(np.ceil(U_SIDE / h)) + 1
    iu = np.arange(-ni, ni + 1)
    j_lo = -int(np.ceil((MOUTH_Y - V_CHIN) / h)) - 1
    j_hi = int(np.ceil((V_TOP - MOUTH_Y) / h)) + 1
    jv = np.arange(j_lo, j_hi + 1)
    return iu, jv


def _cells(h):
    """Boolean cell mask [rows-1, cols-1] (cell (j, i) spans columns i..i+1, rows j..j+1)."""
    iu, jv = _grid(h)
    U, V = np.meshgrid((iu[:-1] + 0.5) * h, MOUTH_Y + (jv[:-1] + 0.5) * h)
    cells = _inside(U, V)  # cells whose centre is inside; the outline is snapped later
    # repair pinch points: two cells meeting only at a corner -> add a cell joining them
    for _ in range(20):
        a, b, c, d = cells[:-1, :-1], cells[:-1, 1:], cells[1:, :-1], cells[1:, 1:]
        pinch1 = a & d & ~b & ~c
        pinch2 = b & c & ~a & ~d
        if not (pinch1.any() or pinch2.any()):
            break
        cells[:-1, 1:] |= pinch1
        cells[:-1, :-1] |= pinch2
    return iu, jv, cells


def _count_vertices(h):
    iu, jv, cells = _cells(h)
    used = np.zeros((len(jv), len(iu)), bool)
    used[:-1, :-1] |= cells
    used[:-1, 1:] |= cells
    used[1:, :-1] |= cells
    used[1:, 1:] |= cells
    i_c = _corner_column(h)
    return int(used.sum()) + max(2 * i_c - 1, 0)


def _corner_column(h):
    a_m = float(_head_section(np.array([MOUTH_Y]), FaceShape())[0][0])
    u_c = R_THETA * np.arcsin(min((MOUTH_CORNER_X / a_m) ** (SUPER_N / 2.0), 1.0))
    return max(int(round(u_c / h)), 2)


def _spacing_for(n_vertices: int) -> float:
    lo, hi = 0.0005, 0.05
    for _ in range(50):
        mid = np.sqrt(lo * hi)
        if _count_vertices(mid) > n_vertices:
            lo = mid
        else:
            hi = mid
    return float(hi if abs(_count_vertices(hi) - n_vertices) <= abs(_count_vertices(lo) - n_vertices) else lo)


def build_topology(n_vertices: int = 5000):
    """Grid, faces and slit for about ``n_vertices`` vertices.

    Returns dict(uv float64 [N,2], faces int64 [F,3], slit_upper, slit_lower, mouth_corners,
    lip_side int8 [N], h float).
    """
    n_vertices = int(n_vertices)
    if n_vertices < 150:
        raise AnimateMeError(f"vertices: expected at least 150, found {n_vertices}")
    if n_vertices > 200000:
        raise AnimateMeError(f"vertices: expected at most 200000, found {n_vertices}")
    h = _spacing_for(n_vertices)
    iu, jv, cells = _cells(h)
    rows, cols = len(jv), len(iu)
    used = np.zeros((rows, cols), bool)
    used[:-1, :-1] |= cells
    used[:-1, 1:] |= cells
    used[1:, :-1] |= cells
    used[1:, 1:] |= cells
    index = -np.ones((rows, cols), np.int64)
    index[used] = np.arange(int(used.sum()))
    J, I = np.nonzero(used)
    uv = np.stack([iu[I] * h, MOUTH_Y + jv[J] * h], axis=1)

    # mouth slit: row with jv == 0, interior columns |i| < i_c
    j0 = int(np.flatnonzero(jv == 0)[0])
    i_c = _corner_column(h)
    slit_cols = [int(np.flatnonzero(iu == i)[0]) for i in range(-i_c + 1, i_c)]
    n0 = uv.shape[0]
    slit_upper = np.array([index[j0, c] for c in slit_cols], np.int64)
    if (slit_upper < 0).any():
        raise AnimateMeError("vertices: the mouth slit fell outside the face mask (internal error)")
    slit_lower = np.arange(n0, n0 + len(slit_cols), dtype=np.int64)
    lower_index = index.copy()
    for c, k in zip(slit_cols, slit_lower):
        lower_index[j0, c] = k
    uv = np.concatenate([uv, uv[slit_upper]], axis=0)
    corners = np.array([index[j0, int(np.flatnonzero(iu == -i_c)[0])],
                        index[j0, int(np.flatnonzero(iu == i_c)[0])]], np.int64)

    faces = []
    cj, ci = np.nonzero(cells)
    for j, i in zip(cj.tolist(), ci.tolist()):
        # cells whose top edge lies on the slit row (below the mouth) use the lower copies
        idx = lower_index if j + 1 == j0 else index
        a, b = idx[j, i], idx[j, i + 1]
        c, d = idx[j + 1, i + 1], idx[j + 1, i]
        if iu[i] >= 0:  # mirror-symmetric diagonals
            faces.append((a, b, c))
            faces.append((a, c, d))
        else:
            faces.append((a, b, d))
            faces.append((b, c, d))
    faces = np.asarray(faces, np.int64)
    uv = _smooth_outer_boundary(uv, faces, h)
    lip_side = np.zeros(uv.shape[0], np.int8)
    lip_side[slit_upper] = 1
    lip_side[slit_lower] = -1
    return dict(uv=uv, faces=faces, slit_upper=slit_upper, slit_lower=slit_lower,
                mouth_corners=corners, lip_side=lip_side, h=h)


def _smooth_outer_boundary(uv: np.ndarray, faces: np.ndarray, h: float, iters: int = 30) -> np.ndarray:
    """Round off the grid's staircase outline: Laplacian smoothing (in parameter space) of the
    outer boundary loop, then a lighter relaxation of the ring inside it. Keeps every triangle's
    orientation (a step is undone where it would flip one)."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    ue, cnt = np.unique(e, axis=0, return_counts=True)
    be = ue[cnt == 1]
    nbr: dict[int, list[int]] = {}
    for a, b in be.tolist():
        nbr.setdefault(a, []).append(b)
        nbr.setdefault(b, []).append(a)
    # walk the loops; the outer one is the longest
    seen, loops = set(), []
    for start in nbr:
        if start in seen:
            continue
        loop, prev, cur = [start], -1, start
        seen.add(start)
        while True:
            nxt = [q for q in nbr[cur] if q != prev]
            if not nxt or nxt[0] == start:
                break
            prev, cur = cur, nxt[0]
            if cur in seen:
                break
            seen.add(cur)
            loop.append(cur)
        loops.append(loop)
    outer = np.asarray(max(loops, key=len), np.int64)
    out = uv.copy()

    def areas(p):
        a, b, c = p[faces[:, 0]], p[faces[:, 1]], p[faces[:, 2]]
        return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])

    min_area = 0.15 * h * h
    for _ in range(iters):  # noqa: B007
        prev_p, next_p = out[np.roll(outer, 1)], out[np.roll(outer, -1)]
        cand = out.copy()
        cand[outer] = 0.5 * out[outer] + 0.25 * (prev_p + next_p)
        ar = areas(cand)
        if (ar < min_area).any():
            bad_f = np.flatnonzero(ar < min_area)
            bad_v = np.intersect1d(np.unique(faces[bad_f]), outer)
            cand[bad_v] = out[bad_v]
        out = cand
    # snap the jaw part of the outline onto the analytic jaw curve (closest point), so the
    # jaw-underside roll-off (a function of the distance to that curve) is smooth along it
    uu = np.linspace(-U_JAW, U_JAW, 4001)
    curve = np.stack([uu, _v_jaw(uu)], axis=1)
    jaw_part = outer[(out[outer, 1] < V_JAW_SIDE - 0.3 * h) & (np.abs(out[outer, 0]) < U_JAW - 0.5 * h)]
    if jaw_part.size:
        d2 = ((out[jaw_part, None, :] - curve[None]) ** 2).sum(-1)
        cand = out.copy()
        cand[jaw_part] = curve[np.argmin(d2, axis=1)]
        ar = areas(cand)
        bad_f = np.flatnonzero(ar < 0.03 * h * h)
        if bad_f.size:
            bad_v = np.intersect1d(np.unique(faces[bad_f]), jaw_part)
            cand[bad_v] = out[bad_v]
        out = cand
    # relax the first interior ring toward the mean of its neighbours
    on_outer = np.zeros(len(uv), bool)
    on_outer[outer] = True
    ring = np.unique(faces[on_outer[faces].any(axis=1)])
    ring = ring[~on_outer[ring]]
    adj_sum = np.zeros_like(out)
    adj_cnt = np.zeros(len(out))
    for i, j in ((0, 1), (1, 2), (2, 0), (1, 0), (2, 1), (0, 2)):
        np.add.at(adj_sum, faces[:, i], out[faces[:, j]])
        np.add.at(adj_cnt, faces[:, i], 1)
    for _ in range(2):
        adj_sum[:] = 0
        for i, j in ((0, 1), (1, 2), (2, 0), (1, 0), (2, 1), (0, 2)):
            np.add.at(adj_sum, faces[:, i], out[faces[:, j]])
        cand = out.copy()
        cand[ring] = 0.5 * out[ring] + 0.5 * adj_sum[ring] / adj_cnt[ring, None]
        if (areas(cand) > 0.1 * h * h).all():
            out = cand
    return out


# ----------------------------------------------------------------------------- the surface
def _head_section(v, shape: FaceShape):
    """Half-width A(v), depth B(v) and forward offset zc(v) of the base head section (m)."""
    A = _interp(v, [-0.10, -0.07, -0.04, -0.01, 0.02, 0.05, 0.08, 0.11],
                [0.060, 0.064, 0.0690, 0.0735, 0.0745, 0.0725, 0.069, 0.063])
    jaw = _sig((MOUTH_Y + 0.012 - v) / 0.010)
    A = A * (1.0 + (shape.jaw_width - 1.0) * jaw)
    B = np.full_like(v, 0.082)
    zc = -0.024 * shape.forehead_slope * np.clip((v - 0.045) / 0.05, 0.0, None) ** 2
    return A, B, zc


def _base(u, v, shape: FaceShape):
    A, B, zc = _head_section(v, shape)
    th = u / R_THETA
    e = 2.0 / SUPER_N
    s, c = np.sin(th), np.cos(th)
    x = A * np.sign(s) * np.abs(s) ** e
    z = B * np.abs(c) ** e + zc
    return np.stack([x, v, z], axis=-1)


def _base_normal(u, v, shape: FaceShape):
    eps = 1e-5
    pu = (_base(u + eps, v, shape) - _base(u - eps, v, shape)) / (2 * eps)
    pv = (_base(u, v + eps, shape) - _base(u, v - eps, shape)) / (2 * eps)
    n = np.cross(pu, pv)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _features(x, y, u, v, shape: FaceShape):
    """Scalar offset (m) along the base normal at feature coordinates (x, y)."""
    ax = np.abs(x)
    f = np.zeros_like(x)

    # --- forehead, brow ridges, temples
    by = 0.046 + shape.brow_y
    ridge_y = by - 0.008 * ((ax - 0.028) / 0.030) ** 2
    f += 0.0042 * shape.brow_ridge * np.exp(-0.5 * ((y - ridge_y) / 0.0065) ** 2) * _bump(ax, 0, 0.028, 0, 0.026, 1)
    f += 0.0022 * shape.brow_ridge * _bump(x, y, 0.0, by - 0.004, 0.011, 0.008)  # glabella
    f += 0.0025 * _bump(ax, y, 0.026, 0.074, 0.020, 0.016)  # frontal eminences
    f -= 0.0045 * _bump(ax, y, 0.063, 0.045, 0.011, 0.020)  # temple hollows

    # --- eyes: socket + closed eyelid dome + lid line
    ex = 0.0315 + shape.eye_spacing
    ey = 0.028 + 0.5 * shape.brow_y
    dxe = ax - ex
    f -= 0.0115 * shape.eye_depth * _bump(dxe, y, -0.001, ey + 0.0025, 0.0160, 0.0115)
    r2 = (dxe / 0.0145) ** 2 + ((y - ey) / 0.0110) ** 2
    f += 0.0068 * np.clip(1.0 - r2, 0.0, None) ** 1.6  # eyelids over the eyeball
    lid_y = ey - 0.0022 + 0.0040 * (dxe / 0.0130) ** 2
    win = np.exp(-0.5 * (dxe / 0.0085) ** 4)
    f -= 0.0017 * np.exp(-0.5 * ((y - lid_y) / 0.0017) ** 2) * win  # closed-lid line
    crease_y = ey + 0.0072 - 0.002 * (dxe / 0.013) ** 2
    f -= 0.0006 * np.exp(-0.5 * ((y - crease_y) / 0.0016) ** 2) * np.exp(-0.5 * (dxe / 0.011) ** 4)
    f += 0.0012 * _bump(dxe, y, 0.0, ey - 0.013, 0.012, 0.004)  # lower-lid / infraorbital roll

    # --- nose
    y_n = 0.031 + 0.5 * shape.brow_y                   # nasion
    y_t = -0.003 + shape.nose_tip_y                    # tip
    y_t = y_n - (y_n - y_t) * shape.nose_length
    t = np.clip((y_n - y) / (y_n - y_t), 0.0, 1.15)
    prot = (0.0035 + 0.0175 * t ** 1.15) * shape.nose_protrusion
    s_top = _sig((y_n + 0.004 - y) / 0.0035)
    s_bot = _sig((y - (y_t - 0.0068)) / 0.0019)
    w = (0.0046 + 0.0036 * np.clip(t, 0, 1) ** 1.3) * shape.nose_width
    f += prot * s_top * s_bot * np.exp(-0.5 * (x / w) ** 2)
    f += 0.0045 * shape.nose_protrusion * _bump(x, y, 0.0, y_t, 0.0062 * shape.nose_width, 0.0052) * s_bot
    ala_x = 0.0142 * shape.nose_width
    f += 0.0050 * _bump(ax, y, ala_x, y_t - 0.0065, 0.0050, 0.0045)  # alae
    f -= 0.0012 * np.exp(-0.5 * ((np.hypot((ax - ala_x) / 1.15, y - (y_t - 0.0065)) - 0.0070) / 0.0016) ** 2) \
        * _sig((ax - ala_x + 0.001) / 0.002)  # alar crease
    f += 0.0020 * _bump(x, y, 0.0, y_t - 0.0095, 0.0035, 0.0030)  # columella base

    # --- cheeks, cheekbones, nasolabial folds, jaw
    f += 0.0042 * shape.cheekbones * _bump(ax, y, 0.049, 0.009, 0.015, 0.011)
    f += 0.0055 * shape.cheeks * _bump(ax, y, 0.036, -0.012, 0.016, 0.017)
    d, tt = _seg_dist(ax, y, (0.0185, y_t - 0.004), (0.0305, MOUTH_Y - 0.007))
    seg_w = _smoothstep(-0.15, 0.05, tt) * (1 - _smoothstep(0.95, 1.2, tt))
    f -= 0.0016 * np.exp(-0.5 * (d / 0.0024) ** 2) * seg_w        # fold groove
    f += 0.0016 * np.exp(-0.5 * ((d + 0.0045) / 0.0040) ** 2) * seg_w  # cheek side of the fold
    f += 0.0020 * _bump(ax, y, 0.060, -0.056, 0.011, 0.013)       # jaw angle (gonion)

    # --- mouth
    f += 0.0095 * _bump(x, y, 0.0, MOUTH_Y - 0.001, 0.030, 0.026)   # dental arch / muzzle
    env_u = np.clip(1.0 - (x / 0.0262) ** 2, 0.0, None) ** 0.8
    env_l = np.clip(1.0 - (x / 0.0240) ** 2, 0.0, None) ** 0.8
    bow = 0.0011 * (1.0 - np.exp(-0.5 * (x / 0.004) ** 2)) * np.exp(-0.5 * (x / 0.012) ** 2)
    tu, tl = 0.4 + 0.6 * env_u, 0.4 + 0.6 * env_l  # lips thin toward the corners
    f += 0.0044 * shape.lip_upper * np.exp(-0.5 * ((y - (MOUTH_Y + 0.0046 * tu + bow)) / (0.0032 * tu)) ** 2) * env_u
    f += 0.0050 * shape.lip_lower * np.exp(-0.5 * ((y - (MOUTH_Y - 0.0058 * tl)) / (0.0042 * tl)) ** 2) * env_l
    f -= 0.0021 * np.exp(-0.5 * ((y - MOUTH_Y) / 0.0016) ** 2) * np.clip(1.0 - (x / 0.027) ** 2, 0.0, None) ** 0.5
    f -= 0.0016 * _bump(ax, y, MOUTH_CORNER_X + 0.001, MOUTH_Y, 0.0035, 0.0035)  # mouth corners
    ph_win = _sig((y - (MOUTH_Y + 0.0085)) / 0.0015) * _sig(((y_t - 0.011) - y) / 0.0015)
    f -= 0.0009 * np.exp(-0.5 * (x / 0.0028) ** 2) * ph_win       # philtrum groove
    f += 0.0005 * np.exp(-0.5 * ((ax - 0.0050) / 0.0018) ** 2) * ph_win  # philtral columns
    f -= 0.0026 * np.exp(-0.5 * ((y - (MOUTH_Y - 0.0168)) / 0.0036) ** 2) * np.exp(-0.5 * (x / 0.019) ** 2)
    chin_y = -0.071 + shape.chin_height
    f += (0.0055 + shape.chin_protrusion) * _bump(x, y, 0.0, chin_y, 0.0155, 0.0115)

    # --- round off the edges: the jaw underside and the hairline/temples
    dj = np.maximum(v - _v_jaw(u), 0.0)
    f -= 0.007 * np.exp(-dj / 0.012)
    ds = np.maximum(_u_side(v) - np.abs(u), 0.0)
    f -= 0.004 * np.exp(-ds / 0.008)

    # --- identity's smooth random field
    fld = np.asarray(shape.field, float).reshape(-1, 5)
    for cx, cy, sg, a_sym, a_asym in fld:
        g1 = _bump(x, y, cx, cy, sg, sg)
        g2 = _bump(x, y, -cx, cy, sg, sg)
        f += a_sym * (g1 + g2) + a_asym * (g1 - g2)
    return f


def evaluate_surface(uv: np.ndarray, shape: FaceShape | None = None) -> np.ndarray:
    """Positions float64 [N,3] (m) of the parameter points ``uv`` [N,2] for ``shape``."""
    shape = shape or FaceShape()
    u, v = uv[:, 0].astype(float), uv[:, 1].astype(float)
    base = _base(u, v, shape)
    n = _base_normal(u, v, shape)
    x, y = base[:, 0], base[:, 1]
    off = _features(x, y, u, v, shape)
    p = base + off[:, None] * n
    # global identity warps: mouth width, width, lower-face height, height, depth
    mw = 1.0 + (shape.mouth_width - 1.0) * np.exp(-0.5 * ((p[:, 1] - MOUTH_Y) / 0.014) ** 2) \
        * np.exp(-0.5 * (p[:, 0] / 0.035) ** 2)
    p[:, 0] *= mw * shape.width
    y_ref = -0.006
    below = p[:, 1] < y_ref
    p[below, 1] = y_ref + (p[below, 1] - y_ref) * shape.lower_face
    p[:, 1] *= shape.height
    p[:, 2] *= shape.depth
    return p


def feature_coords(uv: np.ndarray) -> np.ndarray:
    """Template feature coordinates (x, y) float64 [N,2] (m) of parameter points."""
    return _base(uv[:, 0], uv[:, 1], FaceShape())[:, :2].copy()


# ----------------------------------------------------------------------------- landmarks
def _landmarks(topo: dict, coords: np.ndarray) -> np.ndarray:
    """68 iBUG-ordered vertex indices (image-left = subject's right = -x)."""
    uv = topo["uv"]
    h = topo["h"]
    lip_side = topo["lip_side"]
    n = uv.shape[0]
    regular = np.flatnonzero(lip_side >= 0)

    def nearest(px, py, pool=regular):
        d = (coords[pool, 0] - px) ** 2 + (coords[pool, 1] - py) ** 2
        return int(pool[np.argmin(d)])

    out: list[int] = []
    # jaw 0..16: along the domain's side and jaw boundary, one grid row inside
    us = np.linspace(-1.0, 1.0, 400)
    pts = []
    for a in us:
        uu = a * (U_JAW + 0.004)
        vv = _v_jaw(uu) + 1.2 * h
        if abs(uu) > U_JAW - 0.002:
            vv = max(vv, V_JAW_SIDE)
        pts.append((uu, vv))
    side_top = 0.004
    side = [(-(U_SIDE - 1.2 * h), vv) for vv in np.linspace(side_top, V_JAW_SIDE + 1.2 * h, 40)]
    chain = side + pts + [((U_SIDE - 1.2 * h), vv) for vv in np.linspace(V_JAW_SIDE + 1.2 * h, side_top, 40)]
    chain = np.asarray(chain)
    seg = np.r_[0.0, np.cumsum(np.hypot(*np.diff(chain, axis=0).T))]
    for s in np.linspace(0, seg[-1], 17):
        uu, vv = chain[np.searchsorted(seg, s).clip(0, len(chain) - 1)]
        d = (uv[regular, 0] - uu) ** 2 + (uv[regular, 1] - vv) ** 2
        out.append(int(regular[np.argmin(d)]))
    # brows 17..26 (right brow outer->inner, left brow inner->outer)
    bx = [0.052, 0.042, 0.031, 0.020, 0.010]
    for xx in bx:
        out.append(nearest(-xx, 0.044 - 0.008 * ((xx - 0.028) / 0.030) ** 2))
    for xx in bx[::-1]:
        out.append(nearest(xx, 0.044 - 0.008 * ((xx - 0.028) / 0.030) ** 2))
    # nose bridge 27..30, base 31..35
    for yy in (0.031, 0.020, 0.009, -0.002):
        out.append(nearest(0.0, yy))
    for xx in (-0.011, -0.0055, 0.0, 0.0055, 0.011):
        out.append(nearest(xx, -0.013))
    # eyes 36..47
    ex, ey = 0.0315, 0.028

    def eye(sign):
        o, i = sign * (ex + 0.0135), sign * (ex - 0.0135)
        up = [sign * (ex + 0.005), sign * (ex - 0.005)]
        return o, i, up

    o, i_, up = eye(-1)
    out += [nearest(o, ey + 0.001), nearest(up[0], ey + 0.003), nearest(up[1], ey + 0.003),
            nearest(i_, ey + 0.001), nearest(up[1], ey - 0.004), nearest(up[0], ey - 0.004)]
    o, i_, up = eye(1)
    out += [nearest(i_, ey + 0.001), nearest(up[1], ey + 0.003), nearest(up[0], ey + 0.003),
            nearest(o, ey + 0.001), nearest(up[0], ey - 0.004), nearest(up[1], ey - 0.004)]
    # outer lips 48..59
    cr, cl = topo["mouth_corners"]
    cx = MOUTH_CORNER_X
    ring = np.flatnonzero(lip_side == 0)
    out.append(nearest(-cx - 0.003, MOUTH_Y, ring))
    for xx in (-0.016, -0.007, 0.0, 0.007, 0.016):
        out.append(nearest(xx, MOUTH_Y + 0.0085 + (0.001 if abs(xx) > 0.004 else 0.0), ring))
    out.append(nearest(cx + 0.003, MOUTH_Y, ring))
    for xx in (0.014, 0.007, 0.0, -0.007, -0.014):
        out.append(nearest(xx, MOUTH_Y - 0.0105, ring))
    # inner lips 60..67: corners, upper slit originals, lower slit copies
    su, sl = topo["slit_upper"], topo["slit_lower"]
    k = len(su)
    pick = [int(round(q)) for q in np.linspace(0, k - 1, 5)[1:4]]
    out.append(int(cr))
    out += [int(su[p]) for p in pick]
    out.append(int(cl))
    out += [int(sl[p]) for p in pick[::-1]]
    lm = np.asarray(out, np.int64)
    assert lm.shape == (68,) and lm.max() < n
    return lm


# ----------------------------------------------------------------------------- regions
def _regions(coords: np.ndarray, lip_side: np.ndarray) -> dict:
    x, y = coords[:, 0], coords[:, 1]
    ax = np.abs(x)
    dy = y - MOUTH_Y + 1e-4 * lip_side
    reg = {
        "forehead": _sig((y - 0.052) / 0.006),
        "brows": _bump(ax, y, 0.030, 0.044, 0.018, 0.008),
        "eyes": _bump(ax, y, 0.0315, 0.028, 0.013, 0.009),
        "nose": _bump(x, y, 0.0, 0.012, 0.016, 0.022),
        "cheeks": _bump(ax, y, 0.040, -0.008, 0.018, 0.020),
        "mouth": _bump(x, dy, 0.0, 0.0, 0.028, 0.014),
        "upper_lip": _bump(x, dy, 0.0, 0.0045, 0.024, 0.0045) * (dy > 0),
        "lower_lip": _bump(x, dy, 0.0, -0.0055, 0.022, 0.0055) * (dy < 0),
        "chin": _bump(x, y, 0.0, -0.072, 0.020, 0.016),
        "jaw": _sig(-(dy + 0.004) / 0.004),
    }
    return {k: np.clip(v, 0, 1).astype(np.float32) for k, v in reg.items()}


# ----------------------------------------------------------------------------- public API
_TEMPLATE_CACHE: dict[int, FaceTemplate] = {}


def make_face_template(n_vertices: int = 5000) -> FaceTemplate:
    """The synthetic face (mean identity) with about ``n_vertices`` vertices.

    Returns a :class:`FaceTemplate` (vertices float32 [N,3] metres, faces int64 [F,3], 68
    landmarks, region weights, mouth slit). Deterministic; cached per ``n_vertices``.
    """
    n_vertices = int(n_vertices)
    if n_vertices in _TEMPLATE_CACHE:
        return _TEMPLATE_CACHE[n_vertices]
    topo = build_topology(n_vertices)
    uv = topo["uv"]
    verts = evaluate_surface(uv).astype(np.float32)
    coords = feature_coords(uv)
    tpl = FaceTemplate(
        vertices=verts, faces=topo["faces"], uv=uv, coords=coords,
        landmarks=_landmarks(topo, coords), slit_upper=topo["slit_upper"],
        slit_lower=topo["slit_lower"], mouth_corners=topo["mouth_corners"],
        lip_side=topo["lip_side"], regions=_regions(coords, topo["lip_side"]),
        grid_step=float(topo["h"]),
    )
    _TEMPLATE_CACHE[n_vertices] = tpl
    return tpl


def random_shape(rng: np.random.Generator) -> FaceShape:
    """One identity's shape parameters drawn from realistic ranges."""
    def tn(mean, sd, lo, hi):
        return float(np.clip(rng.normal(mean, sd), lo, hi))

    k = 14
    field = np.stack([
        rng.uniform(0.0, 0.07, k),                 # cx (mirrored for the symmetric part)
        rng.uniform(-0.085, 0.085, k),             # cy
        rng.uniform(0.012, 0.032, k),              # sigma
        rng.normal(0.0, 0.0011, k),                # symmetric amplitude
        rng.normal(0.0, 0.0003, k),                # asymmetric amplitude
    ], axis=1)
    return FaceShape(
        width=tn(1.0, 0.045, 0.9, 1.1), height=tn(1.0, 0.04, 0.92, 1.08),
        depth=tn(1.0, 0.03, 0.94, 1.06), lower_face=tn(1.0, 0.05, 0.9, 1.1),
        jaw_width=tn(1.0, 0.05, 0.9, 1.1), chin_protrusion=tn(0.0, 0.0018, -0.0035, 0.0035),
        chin_height=tn(0.0, 0.002, -0.004, 0.004),
        nose_protrusion=tn(1.0, 0.12, 0.78, 1.25), nose_width=tn(1.0, 0.10, 0.82, 1.22),
        nose_length=tn(1.0, 0.06, 0.88, 1.12), nose_tip_y=tn(0.0, 0.0015, -0.003, 0.003),
        cheekbones=tn(1.0, 0.25, 0.5, 1.5), cheeks=tn(1.0, 0.25, 0.5, 1.5),
        lip_upper=tn(1.0, 0.18, 0.65, 1.35), lip_lower=tn(1.0, 0.18, 0.65, 1.35),
        mouth_width=tn(1.0, 0.06, 0.88, 1.12), brow_ridge=tn(1.0, 0.25, 0.5, 1.5),
        brow_y=tn(0.0, 0.0015, -0.003, 0.003), eye_depth=tn(1.0, 0.1, 0.8, 1.2),
        eye_spacing=tn(0.0, 0.0015, -0.003, 0.003), forehead_slope=tn(1.0, 0.25, 0.5, 1.5),
        field=field,
    )
