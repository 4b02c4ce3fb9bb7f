"""Performance variation of the default synthetic dataset ("varied"), the way real captures vary.

The "easy" dataset of the first rounds varied a subject's performances almost only by a global
amplitude, so every held-out animation sat close to its class mean and no method could be told
apart from another. The "varied" variation makes each subject perform each expression in their
own way:

* **Where each region moves** (per subject): the AU displacement fields are evaluated on a warped
  copy of the template's feature coordinates (the mouth region and the upper face each shifted by
  up to ~5 mm and widened or narrowed by up to ~15%).
* **How much each region moves** (per subject, and per subject × expression): log-normal per-AU
  gains (sd 0.4 per subject, 0.25 per performance), asymmetry up to ±35% (±10% more per performance).
* **Anatomy** (predictable from the neutral face): displacements follow the subject's own skin
  (every vertex's displacement is rotated from the template's surface normal to the subject's),
  and lip / corner / jaw / brow gains scale with lip thickness, mouth width, lower-face height and
  brow ridge.
* **Amplitude**: every AU 1.4× the easy set's (apex movements like CoMA's: a wide smile moves the
  corners ~1 cm, an extreme mouth opening ~3 cm at the chin).
* **Secondary movements**: one to three AUs outside the expression (gain 0.15-0.5).
* **Leaning**: 30% of performances blend in a neighbouring expression (weight 0.2-0.5).
* **Timing and apex**: per-AU onset lags up to ±6 frames, onset speed 0.55-1.8×, apex extremeness
  0.35-1.0 with ±20% per performance.

Everything is drawn from RNG streams of its own, so the "easy" variation (``variation="easy"``)
is bit-for-bit the dataset it always was.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from .synthetic_expressions import AU_NAMES, EXPRESSION_AUS, au_fields

VARIATIONS = ("varied", "easy")

#: expressions a performance may lean towards (similar muscles; CoMA's confusions)
NEIGHBOURS: dict[str, tuple[str, ...]] = {
    "bareteeth": ("lips_back", "high_smile", "lips_up"),
    "cheeks_in": ("mouth_middle", "mouth_up"),
    "eyebrow": ("mouth_extreme", "lips_up"),
    "high_smile": ("bareteeth", "lips_back"),
    "lips_back": ("bareteeth", "high_smile"),
    "lips_up": ("bareteeth", "mouth_up"),
    "mouth_down": ("mouth_open", "bareteeth"),
    "mouth_extreme": ("mouth_open", "bareteeth"),
    "mouth_middle": ("cheeks_in", "mouth_up"),
    "mouth_open": ("mouth_extreme", "mouth_down"),
    "mouth_side": ("lips_back", "mouth_middle"),
    "mouth_up": ("mouth_middle", "lips_up"),
}

LEAN_PROBABILITY = 0.3
SHAPE_SPREAD = 1.4
EXPRESSION_GAIN = 1.4  # every AU (and the jaw angle) of the varied set, relative to the easy set   # identity shape deviations from the template, relative to the easy set's

_LIP_AUS = ("upper_lip_raise", "lower_lip_depress", "lip_press", "pucker", "lips_part", "mouth_raise")
_CORNER_AUS = ("corner_pull", "lip_stretch", "corner_depress", "mouth_shift")
_BROW_AUS = ("brow_raise", "forehead_furrows")


@dataclass
class SubjectVariation:
    """Per-subject performance style of the "varied" dataset (see module doc).

    warp: (mouth dx, mouth dy, mouth x-scale, upper dx, upper dy, upper x-scale) of the feature
    coordinates the AU fields are evaluated on (m, m, factor); gains: per-AU log-normal gains
    (incl. "jaw"); asymmetry: left/right gain difference.
    """

    warp: tuple = (0.0, 0.0, 1.0, 0.0, 0.0, 1.0)
    gains: dict = field(default_factory=dict)
    asymmetry: float = 0.0

    def to_dict(self) -> dict:
        return {"warp": [round(float(w), 6) for w in self.warp],
                "gains": {k: round(float(v), 4) for k, v in self.gains.items()},
                "asymmetry": round(float(self.asymmetry), 4)}


def random_variation(rng: np.random.Generator) -> SubjectVariation:
    warp = (float(rng.uniform(-0.005, 0.005)), float(rng.uniform(-0.005, 0.005)),
            float(np.exp(rng.uniform(-0.15, 0.15))),
            float(rng.uniform(-0.004, 0.004)), float(rng.uniform(-0.005, 0.005)),
            float(np.exp(rng.uniform(-0.12, 0.12))))
    gains = {k: float(np.clip(np.exp(rng.normal(0.0, 0.4)), 0.35, 2.5)) for k in AU_NAMES + ["jaw"]}
    return SubjectVariation(warp=warp, gains=gains, asymmetry=float(rng.uniform(-0.35, 0.35)))


def widen_shape(shape):
    """The identity's shape with its deviations from the template scaled by SHAPE_SPREAD (held-out
    identities differ from training ones as much as real faces do)."""
    from .synthetic_face import FaceShape

    s = copy.deepcopy(shape)
    ref = FaceShape()
    for name, v in vars(s).items():
        if name == "field":
            s.field = np.asarray(v, float).copy()
            if s.field.size:
                s.field[:, 3:] *= SHAPE_SPREAD
            continue
        setattr(s, name, float(getattr(ref, name) + SHAPE_SPREAD * (v - getattr(ref, name))))
    return s


def anatomy_gains(shape) -> dict:
    """AU gains that follow the face's anatomy (predictable from the neutral)."""
    g = {}
    lip = (0.5 * (shape.lip_upper + shape.lip_lower)) ** 0.6
    for k in _LIP_AUS:
        g[k] = lip
    for k in _CORNER_AUS:
        g[k] = shape.mouth_width ** 1.5
    for k in _BROW_AUS:
        g[k] = shape.brow_ridge ** 0.35
    g["jaw"] = shape.lower_face ** 1.5
    g["cheek_raise"] = shape.cheekbones ** 0.4
    g["cheek_suck"] = shape.cheeks ** 0.4
    return g


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for c in range(3):
        np.add.at(n, f[:, c], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def normal_rotations(tpl, template_neutral: np.ndarray, neutral: np.ndarray) -> np.ndarray:
    """Per-vertex rotations float64 [N,3,3] taking the template's surface normal to the subject's
    (Rodrigues; the lower-lip copies take their upper original's, so closed lips stay closed)."""
    a = _vertex_normals(np.asarray(template_neutral, float), tpl.faces)
    b = _vertex_normals(np.asarray(neutral, float), tpl.faces)
    a[tpl.slit_lower] = a[tpl.slit_upper]
    b[tpl.slit_lower] = b[tpl.slit_upper]
    v = np.cross(a, b)
    c = np.sum(a * b, axis=1)
    vx = np.zeros((len(a), 3, 3))
    vx[:, 0, 1], vx[:, 0, 2], vx[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    vx[:, 1, 0], vx[:, 2, 0], vx[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    k = (1.0 / np.maximum(1.0 + c, 1e-6))[:, None, None]
    return np.eye(3)[None] + vx + k * (vx @ vx)


def warped_fields(tpl, warp) -> dict[str, np.ndarray]:
    """AU fields evaluated on the template's feature coordinates warped by ``warp`` (see
    :class:`SubjectVariation`): the mouth region and the upper face move their own way."""
    from .synthetic_face import MOUTH_Y, _smoothstep

    mdx, mdy, msx, udx, udy, usx = warp
    X, Y = tpl.coords[:, 0], tpl.coords[:, 1]
    upper = _smoothstep(MOUTH_Y + 0.02, MOUTH_Y + 0.05, Y)   # 0 around the mouth, 1 on the upper face
    dx = (1 - upper) * mdx + upper * udx
    dy = (1 - upper) * mdy + upper * udy
    sx = (1 - upper) * msx + upper * usx
    t = copy.copy(tpl)
    t.coords = np.stack([(X - dx) / sx, Y - dy], axis=1)
    t.lip_side = tpl.lip_side
    return au_fields(t)


def performance_spec(expression: str, variation: SubjectVariation, anatomy: dict,
                     rng: np.random.Generator) -> tuple[dict, dict]:
    """The AU recipe of one performance: {AU: (gain, curve, k)} (the expression's, scaled by the
    subject's and this performance's gains, plus a leaning neighbour and secondary movements)
    and an info dict (lean, lean_weight, secondary)."""
    spec: dict[str, tuple[float, str, float]] = {}

    def add(name, gain, kind, k):
        if name in spec:
            g0, kind0, k0 = spec[name]
            spec[name] = (g0 + gain, kind0, k0)
        else:
            spec[name] = (gain, kind, k)

    perf = {k: float(np.clip(np.exp(rng.normal(0.0, 0.25)), 0.5, 2.0)) for k in AU_NAMES + ["jaw"]}
    lean = None
    lean_w = 0.0
    if rng.uniform() < LEAN_PROBABILITY:
        choices = NEIGHBOURS[expression]
        lean = choices[int(rng.integers(len(choices)))]
        lean_w = float(rng.uniform(0.2, 0.5))
    for name, (gain, kind, k) in EXPRESSION_AUS[expression].items():
        add(name, gain * (1.0 - 0.5 * lean_w), kind, k)
    if lean is not None:
        for name, (gain, kind, k) in EXPRESSION_AUS[lean].items():
            add(name, gain * lean_w, kind, k)
    others = [a for a in AU_NAMES if a not in spec and a != "forehead_furrows"]
    n_sec = int(rng.integers(1, 4))
    secondary = [others[i] for i in rng.choice(len(others), n_sec, replace=False)]
    for name in secondary:
        add(name, float(rng.uniform(0.15, 0.5)), "tanh", 1.5)
    spec = {name: (EXPRESSION_GAIN * g * variation.gains.get(name, 1.0) * perf[name] * anatomy.get(name, 1.0),
                   kind, k)
            for name, (g, kind, k) in spec.items()}
    return spec, {"lean": lean, "lean_weight": round(lean_w, 4), "secondary": secondary}
