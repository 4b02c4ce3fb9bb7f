"""Synthetic CoMA-like 4D face dataset (the embedded default data of animateme).

* :func:`make_face_template` — the procedural face mesh (see :mod:`.synthetic_face`).
* :func:`sample_identities` — subjects with varied shape and expression style from a seed.
* :func:`synthesize_sequence` — one capture-like sequence (see :mod:`.synthetic_expressions`).
* :func:`synthesize_dataset` — CoMA layout ``<root>/<subject>/<expression>/<expression>.<frame:06d>.ply``
  (binary PLY, frames numbered from 000001) plus ``meta.json``.
* :func:`builtin_neutral` — a neutral face from a held-out identity stream (for the demo).

All positions are metres: +x the subject's left, +y up, +z toward the viewer.
"""
from __future__ import annotations

import os
import shutil
import string
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..errors import AnimateMeError
from ..utils import write_json_atomic
from .synthetic_expressions import (
    EXPRESSION_AUS,
    EXPRESSIONS,
    ExpressionModel,
    ExpressionStyle,
    random_style,
)
from .synthetic_expressions import synthesize_sequence as _synthesize_sequence
from .synthetic_face import FaceShape, FaceTemplate, evaluate_surface, make_face_template, random_shape
from .synthetic_styles import (
    VARIATIONS,
    SubjectVariation,
    anatomy_gains,
    normal_rotations,
    random_variation,
    warped_fields,
    widen_shape,
)

__all__ = [
    "EXPRESSIONS", "FaceShape", "FaceTemplate", "ExpressionStyle", "Identity", "make_face_template",
    "sample_identities", "identity_neutral", "synthesize_sequence", "synthesize_dataset",
    "builtin_neutral", "SynthConfig",
]

FORMAT_NAME = "animateme.synthetic"
FORMAT_VERSION = 2   # 2: the "varied" performance variation (config.variation)
_STREAM_DATASET = 0   # identities of synthesize_dataset
_STREAM_HELDOUT = 7   # identities of builtin_neutral (never in a generated dataset)


@dataclass
class Identity:
    """A synthetic subject: ``name``, shape parameters and expression style."""

    name: str
    index: int
    shape: FaceShape
    style: ExpressionStyle
    variation: SubjectVariation | None = None   # None = the "easy" dataset

    @property
    def scale(self) -> float:
        """Size factor of the subject relative to the template (for expression magnitudes)."""
        return 0.5 * (self.shape.width + self.shape.height)

    def to_dict(self) -> dict:
        d = {"name": self.name, "index": self.index, "shape": self.shape.to_dict(),
             "style": self.style.to_dict()}
        if self.variation is not None:
            d["variation"] = self.variation.to_dict()
        return d


@dataclass
class SynthConfig:
    """Settings of :func:`synthesize_dataset` (saved into ``meta.json``)."""

    subjects: int = 12
    seed: int = 0
    vertices: int = 5000
    head_motion: bool = True
    expressions: tuple[str, ...] = tuple(EXPRESSIONS)
    noise_mm: float = 0.1
    frames: int | None = None
    rot_deg: float = 1.0
    trans_mm: float = 3.0
    variation: str = "varied"

    def validate(self) -> None:
        def bad(name, expected):
            raise AnimateMeError(f"{name}: expected {expected}, found {getattr(self, name)!r}")

        if not isinstance(self.subjects, (int, np.integer)) or self.subjects < 1:
            bad("subjects", "an integer >= 1")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            bad("seed", "an integer >= 0")
        if not isinstance(self.vertices, (int, np.integer)) or not 150 <= self.vertices <= 200000:
            bad("vertices", "an integer in [150, 200000]")
        unknown = [e for e in self.expressions if e not in EXPRESSION_AUS]
        if unknown or not self.expressions:
            raise AnimateMeError(f"expressions: expected names from {', '.join(EXPRESSIONS)}, "
                                 f"found {', '.join(map(str, unknown)) or 'none'}")
        if self.variation not in VARIATIONS:
            bad("variation", " or ".join(VARIATIONS))
        if not (0.0 <= float(self.noise_mm) <= 5.0):
            bad("noise_mm", "a number in [0, 5]")
        if self.frames is not None and not (isinstance(self.frames, (int, np.integer)) and 8 <= self.frames <= 2000):
            bad("frames", "None or an integer in [8, 2000]")

    def to_dict(self) -> dict:
        return {"subjects": int(self.subjects), "seed": int(self.seed), "vertices": int(self.vertices),
                "head_motion": bool(self.head_motion), "expressions": list(self.expressions),
                "noise_mm": float(self.noise_mm), "frames": self.frames,
                "rot_deg": float(self.rot_deg), "trans_mm": float(self.trans_mm),
                "variation": self.variation}


# ----------------------------------------------------------------------------- identities
def _identity(seed: int, stream: int, i: int, variation: str = "varied") -> Identity:
    rng = np.random.default_rng([int(seed), int(stream), int(i)])
    letters = "".join(rng.choice(list(string.ascii_uppercase), 2))
    shape = random_shape(rng)
    style = random_style(rng)
    prefix = "Synth" if stream == _STREAM_DATASET else "Heldout"
    var = None
    if variation == "varied":   # its own stream: the easy identities stay bit-for-bit the same
        vrng = np.random.default_rng([int(seed), int(stream), int(i), 2])
        shape = widen_shape(shape)
        style.extremeness = float(vrng.uniform(0.35, 1.0))
        var = random_variation(vrng)
    elif variation != "easy":
        raise AnimateMeError(f"variation: expected {' or '.join(VARIATIONS)}, found {variation!r}")
    return Identity(name=f"{prefix}_{i:03d}_{letters}", index=int(i), shape=shape, style=style, variation=var)


def sample_identities(n: int, seed: int = 0, variation: str = "varied") -> list[Identity]:
    """``n`` subjects from ``seed``; subject i is the same whatever ``n`` (prefix-stable).
    ``variation``: "varied" (default) or "easy" (see :mod:`.synthetic_styles`)."""
    n = int(n)
    if n < 1:
        raise AnimateMeError(f"subjects: expected an integer >= 1, found {n}")
    return [_identity(seed, _STREAM_DATASET, i, variation) for i in range(n)]


def identity_clones(identity: Identity, n: int, seed: int = 777) -> list[Identity]:
    """``n`` subjects with ``identity``'s exact face (shape, hence neutral, anatomy-linked gains and
    surface normals) and everything the generator draws independently of the face redrawn: the
    expression style, the extremeness, the per-subject variation and (through a new index) every
    performance. Their mean animation per expression is E[deformation | neutral, expression], the
    best any model can predict from the neutral (``benchmarks/bench_oracle.py``)."""
    out = []
    for c in range(int(n)):
        rng = np.random.default_rng([int(seed), int(identity.index), c])
        style = random_style(rng)
        var = None
        if identity.variation is not None:
            style.extremeness = float(rng.uniform(0.35, 1.0))
            var = random_variation(rng)
        out.append(Identity(name=f"Clone_{identity.index:03d}_{c:03d}", index=100000 + 1000 * int(identity.index) + c,
                            shape=identity.shape, style=style, variation=var))
    return out


def _varied_context(template: FaceTemplate, identity: Identity, neutral: np.ndarray) -> dict | None:
    """What the "varied" performances of ``identity`` need (None for an easy identity)."""
    if identity.variation is None:
        return None
    model = _model(template)
    fields = warped_fields(template, identity.variation.warp)
    ref = evaluate_surface(template.uv, FaceShape())
    return {"variation": identity.variation, "anatomy": anatomy_gains(identity.shape),
            "stack": np.stack([fields[k] for k in model.names]),
            "rotations": normal_rotations(template, ref, neutral)}


def identity_neutral(template: FaceTemplate, identity: Identity) -> np.ndarray:
    """The subject's neutral face float32 [N,3] (metres) on ``template``'s topology."""
    return evaluate_surface(template.uv, identity.shape).astype(np.float32)


_MODELS: dict[int, ExpressionModel] = {}


def _model(template: FaceTemplate) -> ExpressionModel:
    key = id(template)
    m = _MODELS.get(key)
    if m is None or m.tpl is not template:
        m = ExpressionModel(template)
        _MODELS[key] = m
    return m


def synthesize_sequence(identity: Identity, expression: str, *, template: FaceTemplate | None = None,
                        seed: int = 0, vertices: int = 5000, head_motion: bool = True,
                        noise_mm: float = 0.1, extremeness: float | None = None,
                        frames: int | None = None, rot_deg: float = 1.0, trans_mm: float = 3.0,
                        neutral: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """One capture-like sequence of ``expression`` performed by ``identity``.

    Returns (frames float32 [T,N,3] metres, info dict with frames, apex_frame (0-based),
    apex_start/apex_end (0-based), extremeness). Deterministic for (seed, identity, expression).
    """
    if expression not in EXPRESSION_AUS:
        raise AnimateMeError(f"expression: expected one of {', '.join(EXPRESSIONS)}, found {expression!r}")
    template = template or make_face_template(vertices)
    if neutral is None:
        neutral = identity_neutral(template, identity)
    rng = np.random.default_rng([int(seed), 1, int(identity.index), EXPRESSIONS.index(expression)])
    return _synthesize_sequence(_model(template), neutral, expression, identity.style, rng,
                                scale=identity.scale, extremeness=extremeness, n_frames=frames,
                                head_motion_on=head_motion, noise_mm=noise_mm, rot_deg=rot_deg,
                                trans_mm=trans_mm, varied=_varied_context(template, identity, neutral))


# ----------------------------------------------------------------------------- dataset
def synthesize_dataset(out_dir: str | os.PathLike, subjects: int = 12, seed: int = 0,
                       vertices: int = 5000, head_motion: bool = True,
                       expressions: Sequence[str] | None = None, noise_mm: float = 0.1,
                       frames: int | None = None, rot_deg: float = 1.0, trans_mm: float = 3.0,
                       progress: Callable[[int, int, str], None] | None = None,
                       variation: str = "varied", identities: Sequence[Identity] | None = None) -> dict:
    """Write a synthetic CoMA-layout dataset (of ``subjects`` identities from ``seed``, or of the
    given ``identities``, e.g. :func:`identity_clones`).

    Layout: ``<out_dir>/<subject>/<expression>/<expression>.<frame:06d>.ply`` (binary PLY,
    metres, frames from 000001) and ``<out_dir>/meta.json`` (format, seed, config, landmarks,
    subjects with their shape/style, and per sequence: frames, apex_frame / apex_start /
    apex_end as 1-based file frame numbers, extremeness).

    Each expression directory is written under a temporary name and renamed into place, so an
    interrupted run never leaves a half-written sequence under its final name; existing
    sequence directories of the same names are replaced.

    Returns the meta dict (plus ``time_s``).
    """
    cfg = SynthConfig(subjects=subjects, seed=seed, vertices=vertices, head_motion=head_motion,
                      expressions=tuple(expressions) if expressions is not None else tuple(EXPRESSIONS),
                      noise_mm=noise_mm, frames=frames, rot_deg=rot_deg, trans_mm=trans_mm,
                      variation=variation)
    cfg.validate()
    t0 = time.perf_counter()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise AnimateMeError(f"{out}: expected a directory for the dataset, found a file")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AnimateMeError(f"{out}: expected a writable directory, found {exc.strerror or exc}") from None
    tpl = make_face_template(cfg.vertices)
    model = _model(tpl)
    from ..mesh.io import write_mesh

    ids = list(identities) if identities is not None else sample_identities(cfg.subjects, cfg.seed, cfg.variation)
    seq_meta = []
    total = len(ids) * len(cfg.expressions)
    done = 0
    n_files = 0
    for ident in ids:
        neutral = identity_neutral(tpl, ident)
        varied = _varied_context(tpl, ident, neutral)
        for expr in cfg.expressions:
            rng = np.random.default_rng([int(cfg.seed), 1, int(ident.index), EXPRESSIONS.index(expr)])
            x, info = _synthesize_sequence(model, neutral, expr, ident.style, rng, scale=ident.scale,
                                           n_frames=cfg.frames, head_motion_on=cfg.head_motion,
                                           noise_mm=cfg.noise_mm, rot_deg=cfg.rot_deg,
                                           trans_mm=cfg.trans_mm, varied=varied)
            final = out / ident.name / expr
            tmp = out / ident.name / f".{expr}.partial"
            if tmp.exists():
                shutil.rmtree(tmp)
            tmp.mkdir(parents=True)
            for k in range(x.shape[0]):
                write_mesh(tmp / f"{expr}.{k + 1:06d}.ply", x[k], tpl.faces)
            if final.exists():
                shutil.rmtree(final)
            os.replace(tmp, final)
            n_files += x.shape[0]
            meta = {"subject": ident.name, "expression": expr, "frames": int(x.shape[0]),
                    "apex_frame": int(info["apex_frame"]) + 1,
                    "apex_start": int(info["apex_start"]) + 1, "apex_end": int(info["apex_end"]) + 1,
                    "neutral_end": int(info["neutral_end"]) + 1,
                    "extremeness": round(float(info["extremeness"]), 6)}
            for key in ("head_rotation_deg_max", "head_translation_mm_max"):
                if key in info:
                    meta[key] = round(float(info[key]), 4)
            for key in ("lean", "lean_weight", "secondary"):
                if key in info:
                    meta[key] = info[key]
            seq_meta.append(meta)
            done += 1
            if progress:
                progress(done, total, f"{ident.name}/{expr}")
    meta = {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "seed": int(cfg.seed), "config": cfg.to_dict(),
        "units": "m", "axes": "+x subject's left, +y up, +z toward the viewer",
        "vertices": int(tpl.n_vertices), "faces": int(tpl.faces.shape[0]),
        "landmarks": tpl.landmarks.tolist(),
        "mouth_slit": {"upper": tpl.slit_upper.tolist(), "lower": tpl.slit_lower.tolist(),
                       "corners": tpl.mouth_corners.tolist()},
        "expressions": list(cfg.expressions), "subjects": [i.to_dict() for i in ids],
        "sequences": seq_meta, "files": n_files,
    }
    meta["time_s"] = round(time.perf_counter() - t0, 3)
    write_json_atomic(out / "meta.json", meta)
    return meta


def builtin_neutral(subject: int = 0, seed: int = 0, vertices: int = 5000,
                    variation: str = "varied") -> tuple[np.ndarray, np.ndarray]:
    """A neutral synthetic face from a held-out identity stream (never part of a dataset made
    by :func:`synthesize_dataset`). Deterministic.

    Returns (vertices float32 [N,3] metres, faces int64 [F,3]).
    """
    if int(subject) < 0:
        raise AnimateMeError(f"subject: expected an integer >= 0, found {subject}")
    tpl = make_face_template(vertices)
    ident = _identity(seed, _STREAM_HELDOUT, int(subject), variation)
    return identity_neutral(tpl, ident), tpl.faces.copy()
