"""The 12 CoMA expressions of the synthetic face, as time-varying deformations.

Each expression is a combination of facial "action units" (AU-like displacement fields on the
template, metres at activation 1) plus a rigid jaw rotation about a hinge near the
temporomandibular joints (behind/below the ears' front, about x), weighted smoothly over the
lower face: the lower lip (the duplicated slit vertices) follows the jaw, the upper lip does not.

Intensity is not linear: every AU has its own saturating response (tanh / power curves) and a
small time lag, the jaw rotates (a rotation, not a translation), and forehead furrows appear
only at high intensity. Per-subject style: amplitude ("extremeness"), mild left/right
asymmetry, per-AU gains and timing.

Sequences follow CoMA captures: neutral hold -> smooth onset of varying speed -> apex hold ->
release toward neutral (60-140 frames), small spatially-correlated vertex noise (~0.1 mm std,
like registration noise) and optional slight rigid
head motion (about a degree, a few mm).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .synthetic_face import MOUTH_CORNER_X, MOUTH_Y, FaceShape, FaceTemplate, _bump, _sig, _smoothstep

EXPRESSIONS = [
    "bareteeth", "cheeks_in", "eyebrow", "high_smile", "lips_back", "lips_up",
    "mouth_down", "mouth_extreme", "mouth_middle", "mouth_open", "mouth_side", "mouth_up",
]

# (gain, curve, curve parameter) per AU; "jaw" is the jaw rotation in degrees.
# curves: "tanh" k -> tanh(k s)/tanh(k) (saturating); "pow" p -> s**p (late onset).
EXPRESSION_AUS: dict[str, dict[str, tuple[float, str, float]]] = {
    "bareteeth": {"upper_lip_raise": (1.0, "tanh", 2.0), "lower_lip_depress": (1.0, "tanh", 2.0),
                  "lip_stretch": (0.75, "tanh", 1.5), "corner_pull": (0.2, "tanh", 1.5),
                  "nose_wrinkle": (0.6, "pow", 1.5), "jaw": (2.0, "pow", 1.3)},
    "cheeks_in": {"cheek_suck": (1.0, "tanh", 1.5), "pucker": (0.4, "tanh", 2.0),
                  "jaw": (1.2, "pow", 1.5)},
    "eyebrow": {"brow_raise": (1.0, "tanh", 1.8), "forehead_furrows": (1.0, "pow", 2.0)},
    "high_smile": {"corner_pull": (1.0, "tanh", 1.6), "cheek_raise": (1.0, "pow", 1.5),
                   "lips_part": (0.9, "pow", 1.8), "upper_lip_raise": (0.3, "tanh", 1.5),
                   "jaw": (2.5, "pow", 2.0)},
    "lips_back": {"lip_stretch": (1.0, "tanh", 2.0), "lip_press": (1.0, "tanh", 2.0),
                  "corner_pull": (0.15, "tanh", 1.5)},
    "lips_up": {"upper_lip_raise": (1.0, "tanh", 1.5), "nose_wrinkle": (1.0, "tanh", 1.5),
                "cheek_raise": (0.35, "pow", 1.5), "mouth_raise": (0.25, "tanh", 1.5)},
    "mouth_down": {"corner_depress": (1.0, "tanh", 1.5), "lower_lip_depress": (0.6, "tanh", 2.0),
                   "jaw": (1.5, "pow", 1.5)},
    "mouth_extreme": {"lip_stretch": (0.7, "tanh", 1.5), "upper_lip_raise": (0.6, "tanh", 1.5),
                      "brow_raise": (0.35, "tanh", 1.5), "lower_lip_depress": (0.3, "tanh", 1.5),
                      "jaw": (11.0, "tanh", 1.0)},
    "mouth_middle": {"pucker": (1.0, "tanh", 1.8), "mouth_raise": (0.2, "tanh", 1.5)},
    "mouth_open": {"lips_part": (0.4, "tanh", 1.5), "lower_lip_depress": (0.2, "tanh", 1.5),
                   "jaw": (7.0, "tanh", 0.8)},
    "mouth_side": {"mouth_shift": (1.0, "tanh", 1.5), "jaw_shift": (0.5, "tanh", 1.5)},
    "mouth_up": {"mouth_raise": (1.0, "tanh", 1.6), "pucker": (0.25, "tanh", 1.5)},
}

AU_NAMES = [
    "corner_pull", "cheek_raise", "upper_lip_raise", "lower_lip_depress", "corner_depress",
    "lip_stretch", "lip_press", "pucker", "mouth_raise", "cheek_suck", "brow_raise",
    "forehead_furrows", "mouth_shift", "jaw_shift", "lips_part", "nose_wrinkle",
]

HINGE_YZ = (-0.008, -0.012)  # jaw hinge (y, z) on the template (m), axis along x


# ----------------------------------------------------------------------------- spatial fields
def lower_weight(tpl: FaceTemplate) -> np.ndarray:
    """Smooth weight float64 [N] of following the jaw / lower lip.

    1 below the mouth, 0 above; discontinuous only across the mouth slit, where the lower-lip
    copies get 0.5 + 0.5 c(x) and the upper originals 0.5 - 0.5 c(x) with c(x) = sqrt(1 -
    (x / x_corner)^2): the mouth opens as an oval that closes at the corners. Beyond the corners
    the weight is continuous and blends over the cheeks (rising toward the hinge).
    """
    X, Y = tpl.coords[:, 0], tpl.coords[:, 1]
    ax = np.abs(X)
    xc = MOUTH_CORNER_X
    yc = MOUTH_Y + 0.22 * np.maximum(ax - xc, 0.0)
    dy = Y - yc
    c = np.sqrt(np.clip(1.0 - (ax / xc) ** 2, 0.0, 1.0))
    lam = 0.0035 + 0.011 * _smoothstep(xc - 0.004, xc + 0.03, ax)
    edge = 0.5 - 0.5 * c
    above = dy > 0
    above = np.where(tpl.lip_side == 1, True, np.where(tpl.lip_side == -1, False, above))
    w = np.where(above, edge * np.exp(-np.abs(dy) / lam), 1.0 - edge * np.exp(-np.abs(dy) / lam))
    # far up the cheeks and at the top of the face nothing follows the jaw
    w *= 1.0 - _smoothstep(-0.02, 0.01, Y)
    return w


def _tangent_x(tpl: FaceTemplate) -> np.ndarray:
    """Unit tangent of the smooth base head surface along the horizontal direction, [N,3]."""
    from .synthetic_face import _base

    du = 1e-4
    u, v = tpl.uv[:, 0], tpl.uv[:, 1]
    t = _base(u + du, v, FaceShape()) - _base(u - du, v, FaceShape())
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def au_fields(tpl: FaceTemplate) -> dict[str, np.ndarray]:
    """AU displacement fields float64 [N,3] (m at activation 1) on ``tpl``."""
    X, Y = tpl.coords[:, 0], tpl.coords[:, 1]
    ax = np.abs(X)
    sx = np.tanh(X / 0.004)
    dy = Y - MOUTH_Y
    lo = lower_weight(tpl)
    up = 1.0 - lo
    xc = MOUTH_CORNER_X
    lips = np.exp(-0.5 * (X / 0.025) ** 4) * np.exp(-0.5 * (dy / 0.009) ** 2)
    corner = np.exp(-0.5 * (((ax - xc) / 0.013) ** 2 + (dy / 0.011) ** 2))
    corner_w = np.exp(-0.5 * (((ax - xc) / 0.012) ** 2 + (dy / 0.0095) ** 2))
    zeros = np.zeros_like(X)

    def vec(w, dx, dy_, dz):
        return np.stack([w * dx, w * dy_, w * dz], axis=1)

    f: dict[str, np.ndarray] = {}
    # AU12 lip corner puller: corners out, up and back
    f["corner_pull"] = np.stack([corner * sx * 0.0055, corner * 0.0075, corner * -0.0040], axis=1)
    # AU6 cheek raiser: cheek bulges up/forward, lower lids rise
    ck = _bump(ax, Y, 0.036, -0.004, 0.015, 0.014)
    lid = _bump(ax, Y, 0.0315, 0.018, 0.012, 0.0045)
    f["cheek_raise"] = np.stack([ck * sx * 0.001, ck * 0.0035 + lid * 0.0018, ck * 0.0038 + lid * 0.0008], axis=1)
    # AU10 upper lip raiser (upper lip and philtrum, decaying toward the nose)
    ul = up * np.exp(-0.5 * (X / 0.019) ** 4) * np.exp(-0.5 * (np.maximum(dy, 0.0) / 0.013) ** 2) \
        * _sig((dy + 0.004) / 0.002)
    f["upper_lip_raise"] = vec(ul, 0.0, 0.0055, 0.0012)
    # AU16 lower lip depressor
    ll = lo * np.exp(-0.5 * (X / 0.018) ** 4) * np.exp(-0.5 * (np.minimum(dy, 0.0) / 0.009) ** 2) \
        * _sig((0.004 - dy) / 0.002)
    f["lower_lip_depress"] = vec(ll, 0.0, -0.0055, 0.0015)
    # AU15 lip corner depressor
    f["corner_depress"] = np.stack([corner_w * sx * 0.0012, corner_w * -0.0068, corner_w * -0.0010], axis=1)
    # AU20 lip stretcher
    f["lip_stretch"] = np.stack([corner * sx * 0.0075, corner * -0.0006, corner * -0.0032 - lips * 0.0008], axis=1)
    # AU24 lip presser / retraction (lips pressed back against the teeth)
    f["lip_press"] = vec(lips, 0.0, 0.0, -0.0032)
    # AU18/22 pucker: lips forward, corners toward the middle, a small round opening
    pk = np.exp(-0.5 * (X / 0.030) ** 4) * np.exp(-0.5 * (dy / 0.010) ** 2)
    f["pucker"] = np.stack([-0.26 * X * pk, (up - lo) * lips * 0.0010,
                            pk * 0.0080 * (1.0 - 0.35 * (X / 0.025) ** 2).clip(0, 1)], axis=1)
    # AU17 chin raiser + lips pushed up together (continuous across the slit: no opening)
    mr = np.exp(-0.5 * (X / 0.026) ** 2) * np.exp(-0.5 * ((Y - (MOUTH_Y - 0.012)) / 0.019) ** 2)
    chin = _bump(X, Y, 0.0, -0.066, 0.014, 0.010)
    f["mouth_raise"] = np.stack([zeros, mr * 0.0065 + chin * 0.001, mr * 0.0012 + chin * 0.0022], axis=1)
    # buccinator suck: cheeks in and back
    cs = _bump(ax, Y, 0.040, -0.026, 0.012, 0.013)
    f["cheek_suck"] = np.stack([-sx * cs * 0.0035, cs * 0.0004, cs * -0.0065], axis=1)
    # AU1+2 brow raiser: brows and forehead up (decaying toward the hairline), lids stretch
    bw = _sig((Y - 0.031) / 0.0035) * (1.0 - 0.65 * _smoothstep(0.05, 0.095, Y)) \
        * np.exp(-0.5 * (ax / 0.058) ** 4)
    brows = _bump(ax, Y, 0.030, 0.045, 0.02, 0.008)
    f["brow_raise"] = np.stack([sx * brows * 0.0006, bw * 0.0085, brows * 0.0009], axis=1)
    # horizontal forehead furrows (shown only at high intensity through a "pow" curve)
    fw = _smoothstep(0.054, 0.062, Y) * (1.0 - _smoothstep(0.080, 0.090, Y)) * np.exp(-0.5 * (X / 0.035) ** 4)
    f["forehead_furrows"] = vec(fw * np.sin(2 * np.pi * (Y - 0.056) / 0.0095), 0.0, 0.0, 0.0006)
    # mouth shifted sideways, sliding along the surface (toward +x, the subject's left)
    ms = np.exp(-0.5 * (X / 0.032) ** 2) * np.exp(-0.5 * (dy / 0.017) ** 2)
    tx = _tangent_x(tpl)
    f["mouth_shift"] = tx * (ms * 0.0105)[:, None] + vec(ms, 0.0, 0.0007, 0.0)
    jl = lo * (1.0 - _smoothstep(0.03, 0.09, ax))
    f["jaw_shift"] = tx * (jl * 0.0030)[:, None]
    # AU25 lips part
    f["lips_part"] = np.stack([zeros, lips * (up * 0.0025 - lo * 0.0030), zeros], axis=1)
    # AU9 nose wrinkler: alae and the sides of the nose up
    nw = _bump(ax, Y, 0.013, -0.008, 0.009, 0.008) + 0.6 * _bump(ax, Y, 0.009, 0.012, 0.006, 0.010)
    f["nose_wrinkle"] = vec(nw, 0.0, 0.0022, 0.0004)
    return f


# ----------------------------------------------------------------------------- style / timing
@dataclass
class ExpressionStyle:
    """Per-subject expression style.

    extremeness: base amplitude in [0.6, 1.0]; asymmetry: left/right gain difference
    (+ = the subject's left side stronger); au_gain: per-AU gain multipliers; speed: onset
    speed factor (>1 faster); jaw_lag: frames the jaw lags behind the lips.
    """

    extremeness: float = 1.0
    asymmetry: float = 0.0
    au_gain: dict = field(default_factory=dict)
    speed: float = 1.0
    jaw_lag: float = 0.0

    def to_dict(self) -> dict:
        return {"extremeness": float(self.extremeness), "asymmetry": float(self.asymmetry),
                "au_gain": {k: float(v) for k, v in self.au_gain.items()},
                "speed": float(self.speed), "jaw_lag": float(self.jaw_lag)}

    @classmethod
    def from_dict(cls, d: dict) -> "ExpressionStyle":
        return cls(extremeness=float(d.get("extremeness", 1.0)), asymmetry=float(d.get("asymmetry", 0.0)),
                   au_gain=dict(d.get("au_gain", {})), speed=float(d.get("speed", 1.0)),
                   jaw_lag=float(d.get("jaw_lag", 0.0)))


def random_style(rng: np.random.Generator) -> ExpressionStyle:
    return ExpressionStyle(
        extremeness=float(rng.uniform(0.6, 1.0)),
        asymmetry=float(rng.uniform(-0.12, 0.12)),
        au_gain={k: float(np.clip(rng.normal(1.0, 0.08), 0.8, 1.2)) for k in AU_NAMES + ["jaw"]},
        speed=float(np.exp(rng.uniform(np.log(0.7), np.log(1.4)))),
        jaw_lag=float(rng.uniform(0.0, 3.0)),
    )


def _curve(s, kind: str, k: float):
    s = np.clip(s, 0.0, 1.2)
    if kind == "tanh":
        return np.tanh(k * s) / np.tanh(k)
    if kind == "pow":
        return np.sign(s) * np.abs(s) ** k
    return s


def intensity_profile(rng: np.random.Generator, extremeness: float, speed: float = 1.0,
                      n_frames: int | None = None) -> tuple[np.ndarray, dict]:
    """CoMA-like intensity s(t) float64 [T]: neutral hold, onset, apex hold, release.

    Returns (s, info) with info: frames, neutral_end, apex_start, apex_end, release_end (0-based
    frame indices), apex_frame (0-based argmax), extremeness.
    """
    n0 = int(rng.integers(8, 21))
    d1 = int(np.clip(round(rng.integers(14, 43) / speed), 8, 55))
    ha = int(rng.integers(15, 46))
    d2 = int(rng.integers(16, 43))
    ne = int(rng.integers(6, 25))
    total = n0 + d1 + ha + d2 + ne
    target = int(n_frames) if n_frames is not None else int(np.clip(total, 60, 140))
    if n_frames is None and not 60 <= total <= 140:
        ha = max(4, ha + (target - total))
        total = n0 + d1 + ha + d2 + ne
        ne = max(2, ne + target - total)
    elif n_frames is not None:
        scale = target / total
        n0, d1, ha, d2 = (max(1, int(round(a * scale))) for a in (n0, d1, ha, d2))
        ne = max(0, target - (n0 + d1 + ha + d2))
        total = n0 + d1 + ha + d2 + ne
        if total > target:
            ha = max(1, ha - (total - target))
    T = target
    t = np.arange(T, dtype=float)
    s = np.zeros(T)
    gamma = float(rng.uniform(0.7, 1.4))
    residual = float(rng.uniform(0.0, 0.08))
    a0, a1 = n0, n0 + d1
    b0, b1 = a1 + ha, a1 + ha + d2
    on = (t >= a0) & (t < a1)
    tau = (t[on] - a0 + 1) / (d1 + 1)
    s[on] = 0.5 * (1 - np.cos(np.pi * tau ** gamma))
    ap = (t >= a1) & (t < b0)
    wob_p = float(rng.uniform(12, 30))
    s[ap] = 1.0 - 0.025 * (0.5 - 0.5 * np.cos(2 * np.pi * (t[ap] - a1) / wob_p))
    rel = (t >= b0) & (t < b1)
    tau = (t[rel] - b0 + 1) / d2
    g2 = float(rng.uniform(0.8, 1.3))
    start = s[ap][-1] if ap.any() else 1.0
    s[rel] = residual + (start - residual) * 0.5 * (1 + np.cos(np.pi * tau ** g2))
    s[t >= b1] = residual
    s *= float(extremeness)
    info = {"frames": T, "neutral_end": a0, "apex_start": a1, "apex_end": b0 - 1,
            "release_end": b1 - 1, "apex_frame": int(np.argmax(s)),
            "extremeness": float(extremeness), "residual": residual * float(extremeness)}
    return s, info


def _lagged(s: np.ndarray, lag: float) -> np.ndarray:
    t = np.arange(len(s), dtype=float)
    return np.interp(t - lag, t, s, left=s[0], right=s[-1])


def head_motion(rng: np.random.Generator, T: int, rot_deg: float = 1.0, trans_mm: float = 3.0):
    """Smooth rigid motion: rotations float64 [T,3,3] and translations [T,3] (m), identity at t=0."""
    t = np.arange(T, dtype=float) / max(T - 1, 1)

    def smooth_curve(amp):
        c = np.zeros(T)
        for _ in range(2):
            f = rng.uniform(0.3, 1.3)
            c += rng.uniform(0.3, 0.6) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
        c += rng.uniform(-0.5, 0.5) * t  # drift
        c -= c[0]
        m = np.abs(c).max()
        return c / m * amp * rng.uniform(0.4, 1.0) if m > 0 else c

    ang = np.radians(np.stack([smooth_curve(rot_deg) for _ in range(3)], axis=1))  # pitch, yaw, roll
    tr = np.stack([smooth_curve(trans_mm * 1e-3) for _ in range(3)], axis=1)
    cx, sx = np.cos(ang[:, 0]), np.sin(ang[:, 0])
    cy, sy = np.cos(ang[:, 1]), np.sin(ang[:, 1])
    cz, sz = np.cos(ang[:, 2]), np.sin(ang[:, 2])
    one, zero = np.ones(T), np.zeros(T)
    Rx = np.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], 1).reshape(T, 3, 3)
    Ry = np.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], 1).reshape(T, 3, 3)
    Rz = np.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], 1).reshape(T, 3, 3)
    return Rz @ Ry @ Rx, tr


class ExpressionModel:
    """AU fields and jaw weights of a template, reused for every subject and sequence."""

    def __init__(self, tpl: FaceTemplate):
        self.tpl = tpl
        self.fields = au_fields(tpl)
        self.names = list(self.fields)
        self.stack = np.stack([self.fields[k] for k in self.names])  # [A,N,3]
        self.jaw_w = lower_weight(tpl)
        self._smoother = None

    def smooth_noise(self, noise: np.ndarray, passes: int = 2) -> np.ndarray:
        """Spatially correlate iid vertex noise [T,N,3] over the mesh (like registration noise):
        ``passes`` of 1-ring averaging, rescaled to the input's standard deviation."""
        import scipy.sparse as sp

        if self._smoother is None:
            f = self.tpl.faces
            n = self.tpl.n_vertices
            i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
            j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
            a = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
            a.data[:] = 1.0
            deg = np.asarray(a.sum(axis=1)).ravel()
            self._smoother = (0.5 * sp.identity(n) + 0.5 * sp.diags(1.0 / np.maximum(deg, 1)) @ a).tocsr()
        T, n, _ = noise.shape
        sd = noise.std()
        y = noise.transpose(1, 0, 2).reshape(n, T * 3)
        for _ in range(passes):
            y = self._smoother @ y
        y = y.reshape(n, T, 3).transpose(1, 0, 2)
        return y * (sd / max(y.std(), 1e-12))

    def deform(self, neutral: np.ndarray, expression: str, s: np.ndarray, style: ExpressionStyle,
               scale: float = 1.0, lags: dict | None = None, aus: dict | None = None,
               stack: np.ndarray | None = None, rotations: np.ndarray | None = None,
               asymmetry: float | None = None) -> np.ndarray:
        """Frames float64 [T,N,3]: ``neutral`` [N,3] deformed by ``expression`` at intensities
        ``s`` [T] (before head motion and noise).

        The "varied" dataset passes its own AU recipe ``aus`` ({AU: (gain, curve, k)}), the
        subject's AU fields ``stack`` [A,N,3], per-vertex ``rotations`` [N,3,3] (template normal ->
        subject normal) and ``asymmetry`` (see :mod:`.synthetic_styles`)."""
        aus = EXPRESSION_AUS[expression] if aus is None else aus
        stack = self.stack if stack is None else stack
        lags = lags or {}
        X = self.tpl.coords[:, 0]
        asym = 1.0 + (style.asymmetry if asymmetry is None else asymmetry) * np.tanh(X / 0.02)
        acts = np.zeros((len(s), len(self.names)))
        jaw_deg = np.zeros(len(s))
        for name, (gain, kind, k) in aus.items():
            g = gain * style.au_gain.get(name, 1.0)
            if name == "jaw":
                jaw_deg = g * _curve(_lagged(s, style.jaw_lag + lags.get("jaw", 0.0)), kind, k)
                continue
            acts[:, self.names.index(name)] = g * _curve(_lagged(s, lags.get(name, 0.0)), kind, k)
        n = stack.shape[1]
        disp = (acts @ stack.reshape(len(self.names), n * 3)).reshape(len(s), n, 3)
        disp *= (scale * asym)[None, :, None]
        if rotations is not None:
            disp = np.einsum("nij,tnj->tni", rotations, disp)
        x = neutral[None].astype(np.float64) + disp
        # jaw: rotation about the hinge axis (x), lower lip and chin follow
        if np.any(jaw_deg):
            hy, hz = HINGE_YZ[0] * scale, HINGE_YZ[1] * scale
            ang = np.radians(jaw_deg)[:, None] * self.jaw_w[None, :]  # [T,N]
            c, sn = np.cos(ang), np.sin(ang)
            yy, zz = x[..., 1] - hy, x[..., 2] - hz
            x[..., 1] = hy + yy * c - zz * sn
            x[..., 2] = hz + yy * sn + zz * c
            # slight lateral deviation of the opening jaw (asymmetry)
            x[..., 0] += 0.04 * style.asymmetry * np.sin(ang) * scale
        # the lips never cross: an upper-lip slit vertex stays at or above its lower copy
        su, sl = self.tpl.slit_upper, self.tpl.slit_lower
        gap = x[:, su, 1] - x[:, sl, 1]
        bad = gap < 0
        if bad.any():
            mid = 0.5 * (x[:, su, 1] + x[:, sl, 1])
            x[:, su, 1] = np.where(bad, mid, x[:, su, 1])
            x[:, sl, 1] = np.where(bad, mid, x[:, sl, 1])
        return x


def synthesize_sequence(model: ExpressionModel, neutral: np.ndarray, expression: str,
                        style: ExpressionStyle, rng: np.random.Generator, *, scale: float = 1.0,
                        extremeness: float | None = None, n_frames: int | None = None,
                        head_motion_on: bool = True, noise_mm: float = 0.1,
                        rot_deg: float = 1.0, trans_mm: float = 3.0,
                        varied: dict | None = None) -> tuple[np.ndarray, dict]:
    """One capture-like sequence of ``expression`` for a subject.

    ``varied`` (the "varied" dataset; None = "easy"): {"variation": SubjectVariation,
    "anatomy": AU gains, "stack": the subject's AU fields [A,N,3], "rotations": [N,3,3]}.

    Args:
        model: the template's :class:`ExpressionModel`; neutral: the subject's neutral [N,3] (m);
        style: the subject's :class:`ExpressionStyle`; rng: generator for this sequence;
        scale: subject size factor; extremeness: apex amplitude (default: the style's, jittered);
        n_frames: fixed length (default 60-140 by the timing draw).
    Returns:
        (frames float32 [T,N,3] metres, info dict: frames, apex_frame (0-based), apex_start,
        apex_end, extremeness, head motion extents...).
    """
    if expression not in EXPRESSION_AUS:
        from ..errors import AnimateMeError

        raise AnimateMeError(f"expression: expected one of {', '.join(EXPRESSIONS)}, found {expression!r}")
    if varied is None:
        if extremeness is None:
            extremeness = float(np.clip(style.extremeness * rng.uniform(0.92, 1.08), 0.55, 1.0))
        s, info = intensity_profile(rng, extremeness, style.speed, n_frames)
        aus = EXPRESSION_AUS[expression]
        lags = {k: float(rng.uniform(-1.5, 1.5)) for k in aus}
        x = model.deform(neutral, expression, s, style, scale=scale, lags=lags)
    else:
        from .synthetic_styles import performance_spec

        var = varied["variation"]
        if extremeness is None:
            extremeness = float(np.clip(style.extremeness * rng.uniform(0.8, 1.2), 0.35, 1.0))
        speed = style.speed * float(np.exp(rng.uniform(-0.25, 0.25)))
        s, info = intensity_profile(rng, extremeness, speed, n_frames)
        aus, extra = performance_spec(expression, var, varied["anatomy"], rng)
        lags = {k: float(rng.uniform(-6.0, 6.0)) for k in aus}
        asym = float(np.clip(var.asymmetry + rng.uniform(-0.1, 0.1), -0.45, 0.45))
        x = model.deform(neutral, expression, s, style, scale=scale, lags=lags, aus=aus,
                         stack=varied["stack"], rotations=varied["rotations"], asymmetry=asym)
        info.update(extra)
    T = x.shape[0]
    if head_motion_on:
        R, tr = head_motion(rng, T, rot_deg, trans_mm)
        pivot = np.array([0.0, -0.09, -0.04]) * scale
        x = np.matmul(x - pivot, R.transpose(0, 2, 1)) + (pivot + tr[:, None, :])
        info["head_rotation_deg_max"] = float(np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))).max())
        info["head_translation_mm_max"] = float(np.linalg.norm(tr, axis=1).max() * 1e3)
    if noise_mm > 0:
        noise = model.smooth_noise(rng.normal(0.0, noise_mm * 1e-3, size=x.shape), passes=1)
        noise[:, model.tpl.slit_lower] = noise[:, model.tpl.slit_upper]  # closed lips stay closed
        x = x + noise
    return x.astype(np.float32), info
