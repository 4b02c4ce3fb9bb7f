"""Neutral mesh + expression + intensity -> 4D animation, with the trained denoiser and a sampler.

The Python API does everything the CLI does: ``animateme.generate(...)`` parses the expression and
progression, samples with consistent noise (by default), and optionally writes every output
(per-frame meshes, ``animation.npz``, ``animation.glb``, ``preview.mp4``/``.gif``). With
``texture=True`` it also samples the texture animation (the shipped or a given texture model, the
same sampler and condition) and writes the textured outputs (``textured/frame_XXX.obj|.mtl|.png``,
``animation_textured.glb``, ``preview_textured.mp4``; see :mod:`animateme.texture.generate`).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .diffusion.samplers import DEFAULT_SAMPLER, SamplerStats
from .diffusion.settings import SamplingSettings, check_temperature  # noqa: F401  (check_temperature: re-export)
from .errors import AnimateMeError
# the expression signal lives in animateme.expression; these names stay importable from here
from .expression import (NEUTRAL, PROGRESSIONS, animation_signal, parse_expression, parse_timeline,  # noqa: F401
                         progression_curve, timeline_signal)
from .expression import intensity_text
from .expression import animation_signal as expression_signal  # noqa: F401  (the old name)
from .checkpoint import SHIPPED_MODEL, load_checkpoint, shipped_checkpoint  # noqa: F401  (also importable from here)
from .pipelines import GeometryPipeline, as_pipeline  # noqa: F401  (GeometryPipeline: also importable from here)
from .utils import dumps_json, staged_dir

# t_s = T by default (every frame from the shared initial noise, each under its own signal): with
# unit-variance deformations any shared trunk (the paper's 400, or 900) costs expression
# (docs/NOTES.md "Default branch steps").
# `--branch-step 400` gives the paper's setting. None = the model's T.
DEFAULT_BRANCH_STEP = None
# Blender's scenes run at 24 fps and its glTF importer keys frame k at k * 24 / fps: at 24 fps a
# K-frame animation lands on K whole scene frames (25 fps landed on 0..37.44 for 40 frames).
DEFAULT_FPS = 24
FORMATS = ("ply", "obj", "npz", "glb", "mp4", "gif", "png")
# png = strip.png: neutral / mid / apex / displacement heat map (animateme.export.strip)
DEFAULT_FORMATS = ("ply", "npz", "glb", "mp4", "gif", "png")
DEFAULT_RENDER_SIZE = 448
DEFAULT_SUPERSAMPLE = 2   # anti-aliasing of the previews: 2x2 samples per pixel


@dataclass
class GenerationResult:
    """What :func:`generate` returns.

    animations:   float32 [S, K, N, 3] vertex positions, metres (neutral + deformation).
    deformations: float32 [S, K, N, 3] d_i = x_i - x_0, metres.
    neutral:      float32 [N, 3]; faces: int64 [F, 3].
    signal:       float32 [K, M] the expression signal e_i given to every sample, or [S, K, M] one per
                  sample (``vary`` > 0).
    metadata:     every input and the sampler's work, JSON-serialisable (``metadata["texture"]``:
                  the texture sampling's, with ``texture=True``).
    files:        output paths by kind, when ``out`` was given (textured ones as
                  ``textured_obj`` / ``textured_glb`` / ``textured_mp4`` / ``textured_metadata``).
    texture:      the :class:`animateme.texture.generate.TexturedResult` (textures uint8
                  [S, K, H, W, 3], UVs, ...) with ``texture=True``, else None.
    """

    animations: np.ndarray
    deformations: np.ndarray
    neutral: np.ndarray
    faces: np.ndarray
    signal: np.ndarray
    metadata: dict
    files: dict = field(default_factory=dict)
    texture: object = None


# ----------------------------------------------------------------------------- inputs

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
# A neutral's size (RMS distance of its vertices from their centroid) against the template's:
# faces of one topology differ by far less than [1/3, 3] (docs/NOTES.md), so outside it the mesh
# is almost surely in other units (x1000: millimetres, x100: centimetres).
SIZE_RATIO_RANGE = (1.0 / 3.0, 3.0)
# A neutral rotated against the template by more than this is rigidly aligned for sampling (the
# model only saw neutrals in the template's orientation) and the result rotated back; below it
# the best-fit rotation is the face's own shape, not a pose (docs/NOTES.md), so it is used as given.
ALIGN_MIN_DEG = 5.0


def mesh_size(v: np.ndarray) -> float:
    """RMS distance of the vertices from their centroid (the mesh's scale, units of ``v``)."""
    v = np.asarray(v, np.float64)
    return float(np.sqrt(((v - v.mean(0)) ** 2).sum(1).mean()))


def check_units(v: np.ndarray, template, source: str, units: str = "m") -> None:
    """Refuse a neutral whose size does not fit the template's, naming the likely unit."""
    ref = mesh_size(template.vertices)
    if ref <= 0:
        return
    raw = mesh_size(v)  # in the file's own units
    r = raw * UNITS[units] / ref
    lo, hi = SIZE_RATIO_RANGE
    if lo <= r <= hi:
        return
    given = f" (read as {units}, --units {units})" if units != "m" else ""
    # the unit that brings the size closest to the template's (file values x UNITS[name] = metres)
    best = min(UNITS, key=lambda n: abs(np.log(max(UNITS[n] * raw, 1e-30) / ref)))
    names = {"m": "metres", "cm": "centimetres", "mm": "millimetres"}
    hint = ""
    if best != units and lo <= UNITS[best] * raw / ref <= hi:
        hint = f"; it looks like {names[best]}: pass --units {best}"
    raise AnimateMeError(f"{source}: expected a face of about the model template's size ({ref * 1000:.0f} mm RMS "
                         f"radius), found {r:.3g}x that{given}{hint}")


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Rotation R [3,3] and translation t [3] with ``src @ R.T + t`` ~ ``dst`` (least squares,
    Kabsch, no scaling) and the rotation angle in degrees."""
    a = np.asarray(src, np.float64)
    b = np.asarray(dst, np.float64)
    ca, cb = a.mean(0), b.mean(0)
    H = (a - ca).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = cb - ca @ R.T
    angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
    return R, t, angle


def _canonical_faces(f: np.ndarray) -> np.ndarray:
    """Each triangle's corners rotated so the smallest index comes first (orientation kept), sorted."""
    f = np.asarray(f, np.int64)
    r = np.argmin(f, axis=1)
    idx = (r[:, None] + np.arange(3)[None, :]) % 3
    c = np.take_along_axis(f, idx, axis=1)
    return c[np.lexsort(c.T[::-1])]


def check_faces(faces: np.ndarray, template, source: str) -> None:
    """Accept the template's triangles in any order and with rotated corners (the same surface);
    otherwise say how many differ."""
    f = np.asarray(faces, np.int64)
    tf = np.asarray(template.faces, np.int64)
    if f.shape == tf.shape and np.array_equal(f, tf):
        return
    if f.ndim != 2 or f.shape[1] != 3:
        raise AnimateMeError(f"{source}: expected triangle faces [F, 3], found shape {tuple(f.shape)}")
    a, b = _canonical_faces(f), _canonical_faces(tf)
    if a.shape == b.shape and np.array_equal(a, b):
        return
    flipped = _canonical_faces(f[:, ::-1])
    if flipped.shape == b.shape and np.array_equal(flipped, b):
        return  # every triangle reversed: same surface, other winding (we write the template's)
    from collections import Counter

    extra = Counter(map(tuple, a.tolist())) - Counter(map(tuple, b.tolist()))
    raise AnimateMeError(f"{source}: expected the model template's {tf.shape[0]} triangles, found {f.shape[0]} of "
                         f"which {sum(extra.values())} are not the template's (another mesh topology; "
                         "re-export with the template's vertex order and faces)")


def check_neutral(vertices: np.ndarray, faces: np.ndarray | None, template, source: str,
                  units: str = "m") -> np.ndarray:
    """Validate a neutral mesh against the model's template; returns float32 [N, 3] in metres.

    ``units``: the units of ``vertices`` (m, cm, mm). A neutral whose size does not fit the
    template's is refused with the likely unit named."""
    if units not in UNITS:
        raise AnimateMeError(f"--units: expected one of {', '.join(UNITS)}, found {units!r}")
    v = np.asarray(vertices)
    n = template.vertices.shape[0]
    if v.ndim != 2 or v.shape[1] != 3:
        raise AnimateMeError(f"{source}: expected vertices [N, 3], found shape {tuple(v.shape)}")
    if v.shape[0] != n:
        hint = ""
        if v.shape[0] < n:
            hint = (f" ({n - v.shape[0]} fewer: the tool that saved it may have merged duplicate vertices, "
                    "e.g. trimesh's default process=True; save it keeping every vertex in order)")
        raise AnimateMeError(f"{source}: expected {n} vertices (the model's topology), found {v.shape[0]}{hint}")
    if not np.all(np.isfinite(v)):
        raise AnimateMeError(f"{source}: vertex coordinates contain NaN or infinity")
    if faces is not None:
        check_faces(faces, template, source)
    check_units(v, template, source, units)
    return (np.asarray(v, np.float64) * UNITS[units]).astype(np.float32)


def load_neutral(neutral, template, *, subject: str | None = None, data=None, builtin_seed: int = 0,
                 units: str = "m"):
    """Resolve the neutral mesh: a path (PLY/OBJ), an array [N,3], ``subject`` of a prepared
    dataset, or None for a built-in synthetic subject (``builtin_seed`` picks which). ``units``:
    those of a given path or array (m, cm, mm); the result is in metres."""
    if subject is not None:
        from .data.prepare import PreparedDataset

        ds = data if not isinstance(data, (str, os.PathLike)) else PreparedDataset.load(data)
        if ds is None:
            raise AnimateMeError("subject: needs --data PREPARED to look the subject up")
        if subject not in ds.subjects:
            raise AnimateMeError(f"subject: unknown {subject!r}; valid: {', '.join(ds.subjects)}")
        a = int(np.flatnonzero(ds.subject == ds.subjects.index(subject))[0])
        return check_neutral(ds.neutral[a], ds.template.faces, template, f"subject {subject}"), f"subject:{subject}"
    if neutral is None:
        from .data.synthetic import builtin_neutral

        n = template.vertices.shape[0]
        v, f = builtin_neutral(subject=builtin_seed, vertices=n)
        if v.shape[0] != n or not np.array_equal(np.asarray(f, np.int64), template.faces):
            raise AnimateMeError(
                f"neutral: the model's topology ({n} vertices) is not the built-in synthetic face; pass a neutral mesh")
        return check_neutral(v, f, template, "built-in face"), f"builtin:{builtin_seed}"
    if isinstance(neutral, (str, os.PathLike)):
        from .mesh.io import read_mesh

        v, f = read_mesh(neutral)
        return check_neutral(v, f, template, str(neutral), units), str(neutral)
    return check_neutral(neutral, None, template, "neutral", units), "array"


def write_template(out: str | os.PathLike, *, builtin: int | None = None, checkpoint=None,
                   binary: bool = True) -> dict:
    """Write the model's neutral face (its template; or built-in synthetic subject ``builtin``) to
    ``out`` (.ply, binary by default, or .obj), in the vertex order and with the faces the model
    needs, so it can be edited in a DCC tool and given back to :func:`generate`. The mouth slit's
    upper and lower lip vertices coincide at rest: tools that merge duplicate vertices (trimesh's
    default ``process=True``, "merge by distance" in Blender, MeshLab's "merge close vertices")
    break the topology. Returns dict(path, vertices, faces, source)."""
    from .mesh.io import write_mesh

    out = Path(out)
    if out.suffix.lower() not in (".ply", ".obj"):
        raise AnimateMeError(f"--out: expected a .ply or .obj path, found {str(out)!r}")
    if builtin is not None and int(builtin) < 0:
        raise AnimateMeError(f"--builtin: expected a subject number >= 0, found {builtin}")
    model = load_checkpoint(checkpoint)
    if builtin is None:
        v, source = np.asarray(model.template.vertices, np.float32), "template"
    else:
        v, source = load_neutral(None, model.template, builtin_seed=int(builtin))
    f = np.asarray(model.template.faces, np.int64)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_mesh(out, v, f, binary=binary)
    return {"path": str(out), "vertices": int(len(v)), "faces": int(len(f)), "source": source}


# ----------------------------------------------------------------------------- sampling

def sample_deformations(model, neutral: np.ndarray, signal: np.ndarray, *, samples: int = 1, seed: int = 0,
                        sampler: str = "consistent", steps: int | None = None,
                        branch_step: int | None = DEFAULT_BRANCH_STEP, eta: float = 0.0, temperature: float = 1.0,
                        anchor: bool = True, sample_ids=None, max_batch: int = 256, stats: SamplerStats | None = None,
                        progress=None, settings: SamplingSettings | None = None) -> np.ndarray:
    """Batched sampling: deformations float32 [S, K, N, 3] metres.

    ``neutral`` is [N, 3] (shared) or [S, N, 3] (one per sample); ``signal`` is [K, M] (shared) or
    [S, K, M]. Sample s uses noise key ``sample_ids[s]`` (default s) of ``seed``. ``progress``:
    the sampler's ``progress(network calls done, total)`` callback. ``settings``: a
    :class:`SamplingSettings` instead of sampler / steps / branch_step / eta / temperature / anchor
    (the neutral anchor, see :class:`~animateme.pipelines.GeometryPipeline`).
    ``model``: a LoadedModel, a :class:`~animateme.pipelines.GeometryPipeline` or a checkpoint
    path; this is ``GeometryPipeline(...)(neutral, signal, ...)``.
    """
    if settings is None:
        settings = SamplingSettings(sampler, steps, branch_step, eta, temperature, anchor)
    return as_pipeline(model)(neutral, signal, samples=samples, seed=seed, settings=settings,
                              sample_ids=sample_ids, max_batch=max_batch, stats=stats, progress=progress)


def check_formats(formats, flag: str = "formats") -> tuple[str, ...]:
    """Output kinds as a tuple: a sequence or a comma-separated string of ply|obj|npz|glb|mp4|gif|png."""
    if isinstance(formats, str):
        formats = [f.strip().lower() for f in formats.split(",") if f.strip()]
    formats = tuple(dict.fromkeys(str(f).lower().lstrip(".") for f in formats))
    bad = [f for f in formats if f not in FORMATS]
    if bad:
        raise AnimateMeError(f"{flag}: expected a comma-separated list of {', '.join(FORMATS)}, found {', '.join(bad)}")
    if "ply" in formats and "obj" in formats:
        raise AnimateMeError(f"{flag}: expected one per-frame mesh format (ply or obj), found both")
    return formats


def check_fps(fps, flag: str = "fps") -> float:
    f = float(fps)
    if not (np.isfinite(f) and 0 < f <= 240):
        raise AnimateMeError(f"{flag}: expected frames per second in (0, 240], found {fps}")
    return f


def generate(neutral=None, expression: str | Mapping[str, float] | None = None, intensity: float | str = 1.0, *,
             frames: int | None = None, progression="linear", timeline=None, samples: int = 1, seed: int = 0,
             vary: float = 0.0,
             sampler: str = DEFAULT_SAMPLER, steps: int | None = None, branch_step: int | None = DEFAULT_BRANCH_STEP,
             eta: float = 0.0, temperature: float | None = None, anchor: bool = True, checkpoint=None,
             subject: str | None = None,
             data=None, builtin_seed: int = 0, device: str | None = None, out: str | os.PathLike | None = None,
             formats: Sequence[str] | str = DEFAULT_FORMATS, render_size: int = DEFAULT_RENDER_SIZE,
             fps: float = DEFAULT_FPS, quantize: bool = False, supersample: int = DEFAULT_SUPERSAMPLE,
             texture: bool = False, texture_checkpoint=None, neutral_texture=None,
             texture_branch_step: int | None = None, units: str = "m", overwrite: bool = False,
             progress=None) -> GenerationResult:
    """Animate a neutral face performing an expression.

    Args:
        neutral: PLY/OBJ path or float [N, 3] array of the model's topology; None = built-in face.
        expression: a class name or a weighted mix 'high_smile=0.8,eyebrow=0.4' (default: high_smile,
            or the model's first class if it has none of that name).
        intensity: global scaling in [0, 1], or ``"training"``: per class the mean extremeness of the
            model's training performances of it (a typical performance, not the most extreme one).
        frames: K, 2..1000 (default 40, or the timeline's length).
        progression: 'linear', 'ease-in-out', 'training' (per class the mean progression curve of
            the model's training performances of it), a file of values or an array.
        vary: in [0, 1]: each take adds ``vary`` x a random training performance's deviation from its
            class's mean performance, in timing (progression) and amplitude (intensity), so the
            takes also differ in those as real performances do (:meth:`TrainingSignals.take_signals`; 0 = every
            take gets the same signal, 1 = the training performances' full spread). With
            ``progression="training"`` and ``intensity="training"`` and ``vary=1`` each take
            performs one training performance's own timing and amplitude. The training signals
            are carried by checkpoints written since session 13 (the shipped model has them).
        timeline: instead of ``expression``/``progression``, key frames of one animation that
            rises, holds, changes expression and returns: ``"0:neutral, 15:high_smile=1,
            35:high_smile=1, 50:mouth_open=0.8, 70:neutral"``, a file of that (or of a JSON list),
            or a list of (frame, expression); the signal blends smoothly between keys
            (:func:`parse_timeline`, :func:`timeline_signal`), sampled with the same (consistent)
            noise for every frame.
        samples: S different animations (different noise draws).
        sampler: ddim (default: 10 steps) | dpm++2m-sde | dpm++2m | unipc (``steps`` network
            calls) | consistent (the paper's DDPM over all T steps) | independent | shared.
        branch_step: t_s, the final steps over which frames 1..K-1 branch from frame 0 (default
            None = T: every frame starts from the shared initial noise; see ``DEFAULT_BRANCH_STEP``).
        temperature: scale of every noise draw (1 = the learned distribution; lower = less
            diverse takes closer to the model's average animation; 0 = one deterministic take;
            None = :func:`~animateme.diffusion.settings.default_temperature`: 1.5 with the default
            deterministic DDIM, whose takes at 1 vary half as much as real performances, else 1);
            with a model trained with style codes (``train --style-dim``) it also scales each
            take's code's deviation from the codes' mean.
        anchor: subtract from every frame of a take its own output at the neutral signal, so the
            animation starts exactly at ``neutral`` (default; see
            :class:`animateme.pipelines.GeometryPipeline`). False gives the raw sampler output.
        out: if given, write the outputs there: ``formats`` from ply|obj (per-frame meshes), npz
            (animation.npz), glb, mp4, gif, png (strip.png: neutral / mid / apex / heat map);
            metadata.json is always written.
        render_size, supersample: preview size in pixels (448) and anti-aliasing (2 = 2x2 samples).
        fps: frames per second of the GLB, MP4 and GIF (24, Blender's default), also in metadata.
        quantize: write the GLBs with KHR_mesh_quantization (int16 positions; about half the size).
        texture: also sample the texture animation of the generated geometry, with the same
            sampler / steps / seed / eta and the same expression signal (consistent noise across
            frames), from ``neutral_texture``; with ``out``, write the textured outputs there: per
            frame OBJ+MTL+PNG (with a mesh format), ``animation_textured.glb`` (with glb),
            ``preview_textured.mp4`` (with mp4).
        texture_checkpoint: texture model path or loaded TextureModel (default: the shipped one,
            ``animateme/assets/animateme_texture.pt``).
        neutral_texture: PNG/JPEG path or uint8 [H,W,3] of the neutral face's UV texture, or None /
            an int: the procedural texture of the neutral mesh with that skin seed (None = 0).
        texture_branch_step: t_s of the texture sampling (default
            :data:`animateme.texture.generate.TEXTURE_BRANCH_STEP`, 800 of T = 1000).
        units: units of a given neutral path or array (m, cm, mm); it is converted to metres and
            every output is in metres. A neutral whose size does not fit the model's template is
            refused, naming the likely unit.
        overwrite: ``out`` may hold files (of an earlier run): it is replaced whole by this run's
            outputs. Without it a non-empty ``out`` is refused before any work.

    A neutral rotated against the model's template (by more than :data:`ALIGN_MIN_DEG`) is rigidly
    aligned to it for sampling and the deformations rotated back, so the animation sits on the
    given neutral (``metadata["alignment"]`` gives the rotation).
        progress: ``progress(stage, done, total)``, called for the stages "sampling" (network
            calls), "texture sampling" and "writing outputs" (e.g. the CLI's progress bars).
    """
    from .utils import check_number, check_output_dir, resolve_device

    if frames is not None and (isinstance(frames, bool) or not isinstance(frames, (int, np.integer))
                               or not 2 <= frames <= 1000):
        raise AnimateMeError(f"frames: expected an integer in 2..1000, found {frames}")
    if isinstance(intensity, str):
        if intensity != "training":
            raise AnimateMeError(f"intensity: expected a number in [0, 1] or 'training', found {intensity!r}")
        intensity_value = None   # per class, the model's mean training intensity
    else:
        intensity_value = intensity = check_number(intensity, "intensity", 0.0, 1.0)
    vary = check_number(vary, "vary", 0.0, 1.0)
    training_progression = isinstance(progression, str) and progression == "training"
    samples = check_number(samples, "samples", 1, 10000, integer=True)
    seed = check_number(seed, "seed", 0, None, integer=True)
    settings = SamplingSettings(sampler, steps, branch_step, eta, temperature, anchor)  # every sampling check
    render_size = check_number(render_size, "render-size", 16, 4096, integer=True)
    formats = check_formats(formats)
    fps = check_fps(fps)
    if units not in UNITS:
        raise AnimateMeError(f"--units: expected one of {', '.join(UNITS)}, found {units!r}")
    if timeline is not None and expression is not None:
        raise AnimateMeError("timeline: give an expression or a timeline, not both")
    if timeline is not None and not (isinstance(progression, str) and progression == "linear"):
        raise AnimateMeError("timeline: a timeline sets its own progression; drop --progression")
    if timeline is not None and vary > 0:
        raise AnimateMeError("vary: a timeline sets every take's signal; drop --vary")
    if timeline is not None and intensity_value is None:
        raise AnimateMeError("intensity: 'training' is per expression; a timeline takes a number in [0, 1]")
    if out is not None:  # before any long work
        check_output_dir(out, overwrite=overwrite)
    if not hasattr(checkpoint, "model"):
        resolve_device(device)
    model = load_checkpoint(checkpoint, device)
    geo = settings.for_schedule(model.schedule.num_steps)  # branch step None -> the model's T
    bank = None
    if vary > 0 or training_progression or intensity_value is None:
        bank = getattr(model, "training_signals", None)
        if bank is None:
            what = "vary" if vary > 0 else ("progression" if training_progression else "intensity")
            raise AnimateMeError(f"{what}: expected a model that carries its training signals, found "
                                 f"{_checkpoint_name(checkpoint)}, "
                                 "written before they were saved (retrain it, or give --progression and "
                                 "--intensity explicitly without --vary)")
    keys = None
    if timeline is not None:
        keys = parse_timeline(timeline, model.classes)
        if frames is not None and frames != keys[-1][0] + 1:
            raise AnimateMeError(f"frames: the timeline has {keys[-1][0] + 1} frames (0..{keys[-1][0]}), found "
                                 f"--frames {frames}; drop one")
        frames = keys[-1][0] + 1
        signal = timeline_signal(keys, intensity)
        weights = signal.max(axis=0) / max(float(intensity), 1e-12) if float(intensity) > 0 else signal.max(axis=0)
    else:
        frames = 40 if frames is None else int(frames)
        if expression is None:
            expression = "high_smile" if "high_smile" in model.classes else model.classes[0]
        weights = parse_expression(expression, model.classes)
        prog = None if training_progression else progression_curve(progression, frames)
        if vary > 0:   # one signal per take [S, K, M]
            signal = bank.take_signals(weights, samples, seed, vary,
                                       progression=prog, intensity=intensity_value, frames=frames)
        elif bank is not None:
            signal = bank.mean_signal(weights, frames, prog, intensity_value)
        else:
            signal = animation_signal(weights, prog, intensity)
    neu, neutral_source = load_neutral(neutral, model.template, subject=subject, data=data,
                                       builtin_seed=builtin_seed, units=units)
    tex = _prepare_texture(texture_checkpoint, neutral_texture, neu, model, device) if texture else None
    if tex is not None:  # the same sampler, steps and eta; its own branch step; no temperature (as before)
        from .texture.generate import default_texture_branch_step

        tex_settings = settings.replace(branch_step=texture_branch_step, temperature=1.0).for_schedule(
            tex[0].schedule.num_steps, default_texture_branch_step(tex[0]))
    R, _, angle = rigid_fit(neu, model.template.vertices)
    aligned = angle > ALIGN_MIN_DEG
    neu_model = (neu.astype(np.float64) @ R.T).astype(np.float32) if aligned else neu
    stats = SamplerStats()
    t0 = time.perf_counter()
    d = as_pipeline(model)(neu_model, signal, samples=samples, seed=seed, settings=geo, stats=stats,
                           progress=_stage(progress, "sampling"))
    elapsed = time.perf_counter() - t0
    if not np.all(np.isfinite(d)):
        raise AnimateMeError(f"{_checkpoint_name(checkpoint)}: expected a model that samples finite deformations, found NaN or infinity "
                             f"in its output (are its weights NaN? retrain or use another checkpoint)")
    if aligned:  # back into the given neutral's orientation: d_user = d_model R
        d = (d.astype(np.float64) @ R).astype(np.float32)
    anims = (neu[None, None] + d).astype(np.float32)
    metadata = {
        "expression": {c: float(w) for c, w in zip(model.classes, weights) if w > 0},
        "intensity": "training" if intensity_value is None else float(intensity), "frames": int(frames),
        **({"training_intensity": {c: round(bank.mean_intensity(i), 6) for i, c in enumerate(model.classes)
                                   if weights[i] > 0}} if intensity_value is None else {}),
        "progression": "timeline" if keys is not None else (progression if isinstance(progression, str) else "array"),
        "vary": float(vary),
        **({"timeline": [[int(k), {c: float(w) for c, w in zip(model.classes, v) if w > 0}] for k, v in keys]}
           if keys is not None else {}),
        "fps": fps, "formats": list(formats) if out is not None else [], "quantized_glb": bool(quantize),
        "samples": int(samples), "seed": int(seed), "sampler": geo.sampler,
        "steps": geo.network_steps(model.schedule.num_steps),
        "branch_step": int(geo.branch_step), "eta": float(geo.eta), "temperature": float(geo.temperature),
        "anchor": bool(geo.anchored), "neutral": neutral_source,
        "checkpoint": str(checkpoint) if isinstance(checkpoint, (str, os.PathLike)) else
        (SHIPPED_MODEL if checkpoint is None else "object"),
        "classes": list(model.classes), "units": "metres",
        **({"input_units": units} if units != "m" else {}),
        "alignment": {"rotation_deg": round(angle, 3), "aligned": bool(aligned)},
        "sampling_seconds": round(elapsed, 3), **stats.to_dict(),
    }
    res = GenerationResult(anims, d, neu, np.asarray(model.template.faces, np.int64), signal, metadata)
    if tex is not None:
        from .texture.generate import generate_textured

        tm, nt_img, nt_source, tex_ckpt = tex
        res.texture = generate_textured(res, neutral_texture=nt_img, checkpoint=tm, seed=seed, settings=tex_settings,
                                        progress=_stage(progress, "texture sampling"))
        res.texture.metadata.update(neutral_texture=nt_source, checkpoint=tex_ckpt)
        metadata["texture"] = {k: res.texture.metadata[k] for k in (
            "checkpoint", "texture_size", "sampler", "steps", "branch_step", "neutral_texture",
            "sampling_seconds", "network_calls") if k in res.texture.metadata}
    if out is not None:
        from .utils import output_dir

        if progress:
            progress("writing outputs", 0, 1)
        with output_dir(out, overwrite=overwrite) as stage:  # the folder ends up holding exactly this run's outputs
            res.files = write_outputs(res, stage, formats=formats, render_size=render_size, fps=fps,
                                      quantize=quantize, supersample=supersample)
            if res.texture is not None:
                from .texture.generate import write_textured_outputs

                tf = [f for f, g in (("obj", "ply"), ("obj", "obj"), ("glb", "glb"), ("mp4", "mp4"), ("gif", "gif"))
                      if g in formats]
                written = write_textured_outputs(res.texture, stage, layout=tex[0].layout,
                                                 formats=tuple(dict.fromkeys(tf)), render_size=render_size, fps=fps,
                                                 quantize=quantize, supersample=supersample)
                res.files.update({f"textured_{k}": v for k, v in written.items()})
        if progress:
            progress("writing outputs", 1, 1)
    return res


def _checkpoint_name(checkpoint) -> str:
    """How an error names ``generate``'s checkpoint: its path, the shipped model's name, or a
    loaded model's path."""
    if isinstance(checkpoint, (str, os.PathLike)):
        return str(checkpoint)
    return SHIPPED_MODEL if checkpoint is None else getattr(checkpoint, "path", "") or "model"


def _stage(progress, stage: str):
    """``progress(stage, done, total)`` -> the samplers' ``progress(done, total)`` (or None)."""
    if progress is None:
        return None
    return lambda done, total: progress(stage, done, total)


def _prepare_texture(checkpoint, neutral_texture, neutral: np.ndarray, model, device):
    """Load and check the texture model and the neutral texture before any sampling (bad input
    fails fast). Returns (TextureModel, neutral texture uint8 [H,W,3], its source, checkpoint name)."""
    from .texture.generate import load_neutral_texture
    from .texture.ldm import SHIPPED_TEXTURE_MODEL, TextureModel, load_texture_model
    from .utils import resolve_device

    if isinstance(checkpoint, TextureModel):
        tm, name = checkpoint, "object"
    else:
        tm = load_texture_model(checkpoint, device=resolve_device(device))
        name = str(checkpoint) if checkpoint is not None else SHIPPED_TEXTURE_MODEL
    where = name if name != "object" else "texture model"
    tm.layout.check_vertices(neutral[None, None], f"neutral mesh (for the texture model {where})")
    tm.layout.check_faces(np.asarray(model.template.faces, np.int64), f"faces (for the texture model {where})")
    missing = [c for c in model.classes if c not in tm.classes]
    if missing:
        raise AnimateMeError(f"{where}: expected the geometry model's expression classes, found it lacks "
                             f"{', '.join(missing)}")
    img, source = load_neutral_texture(neutral_texture, tm.size, neutral, np.asarray(model.template.faces), tm.layout)
    return tm, img, source, name


# ----------------------------------------------------------------------------- outputs

def write_outputs(res: GenerationResult, out: str | os.PathLike, *,
                  formats: Sequence[str] | str = DEFAULT_FORMATS, render_size: int = DEFAULT_RENDER_SIZE,
                  fps: float = DEFAULT_FPS, labels: Sequence[str] | None = None, quantize: bool = False,
                  supersample: int = DEFAULT_SUPERSAMPLE) -> dict:
    """Write a result under ``out``: ``formats`` (see :func:`generate`) and always
    ``metadata.json``. Everything is made in a staging folder first and moved in at the end, so a
    failure leaves nothing half-written. Returns paths by kind (relative to out)."""
    formats = check_formats(formats)
    fps = check_fps(fps)
    files: dict[str, list[str]] = {}
    with staged_dir(out) as stage:
        S, K = res.animations.shape[:2]
        mesh_fmt = "obj" if "obj" in formats else ("ply" if "ply" in formats else None)
        if mesh_fmt:
            from .export.meshes import write_sequence

            for s in range(S):
                paths = write_sequence(stage / f"sample_{s:03d}", res.animations[s], res.faces, fmt=mesh_fmt)
                files.setdefault(mesh_fmt, []).extend(str(Path(p).relative_to(stage)) for p in paths)
        if "glb" in formats:
            from .export.gltf import write_animated_glb

            write_animated_glb(stage / "animation.glb", res.animations[0], res.faces, fps=fps, quantize=quantize)
            files["glb"] = ["animation.glb"]
            for s in range(1, S):
                rel = f"sample_{s:03d}/animation.glb"
                (stage / rel).parent.mkdir(parents=True, exist_ok=True)
                write_animated_glb(stage / rel, res.animations[s], res.faces, fps=fps, quantize=quantize)
                files["glb"].append(rel)
        if "mp4" in formats or "gif" in formats:
            video = render_preview(res.animations, res.faces, size=render_size, labels=labels,
                                   supersample=supersample)
            from .export.render import gif_timing, write_video

            for ext in ("mp4", "gif"):
                if ext in formats:
                    write_video(stage / f"preview.{ext}", video, fps=fps)
                    files[ext] = [f"preview.{ext}"]
            if "gif" in formats:
                step, delays = gif_timing(len(video), fps)
                res.metadata["gif"] = {"frame_step": step, "delays_cs": sorted(set(delays)),
                                       "seconds": sum(delays) / 100.0, "mp4_seconds": round(len(video) / fps, 4)}
        if "png" in formats:
            from .export.strip import write_strip

            title = _strip_title(res.metadata)
            info = write_strip(stage / "strip.png", res.animations, res.faces, size=render_size,
                               supersample=supersample, labels=labels, title=title)
            res.metadata["strip"] = info
            files["png"] = ["strip.png"]
        if "npz" in formats:
            from .utils import save_npz_atomic

            save_npz_atomic(stage / "animation.npz", animations=res.animations, deformations=res.deformations,
                            neutral=res.neutral, faces=res.faces, signal=res.signal,
                            metadata=np.array(dumps_json(res.metadata)))
            files["npz"] = ["animation.npz"]
        (stage / "metadata.json").write_text(dumps_json(res.metadata, indent=2) + "\n")
        files["metadata"] = ["metadata.json"]
    return files


def read_animation(path: str | os.PathLike) -> GenerationResult:
    """Read the ``animation.npz`` that :func:`write_outputs` writes back into a GenerationResult
    (``animations`` and ``faces`` required; deformations, neutral, signal and metadata where
    present: the deformations from frame 0, the neutral frame 0, no signal, empty metadata else).
    Bad input is one AnimateMeError naming the file."""
    import json
    import zipfile

    path = Path(path)
    if not path.is_file():
        raise AnimateMeError(f"{path}: expected an animation.npz, found no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            if "animations" not in z or "faces" not in z:
                raise AnimateMeError(f"{path}: expected arrays 'animations' and 'faces', found {', '.join(z.files)}")
            anims, faces = np.asarray(z["animations"], np.float32), np.asarray(z["faces"], np.int64)
            sig = z["signal"] if "signal" in z else None
            meta = json.loads(str(z["metadata"])) if "metadata" in z else {}
            d = np.asarray(z["deformations"], np.float32) if "deformations" in z else None
            neu = np.asarray(z["neutral"], np.float32) if "neutral" in z else None
    except AnimateMeError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise AnimateMeError(f"{path}: expected an animation.npz of `animateme generate`, found "
                             f"unreadable data ({type(exc).__name__}: {str(exc)[:80]})") from None
    if not isinstance(meta, dict):
        raise AnimateMeError(f"{path}: expected its 'metadata' to be a JSON object, found {type(meta).__name__}")
    if anims.ndim == 3:
        anims = anims[None]
    if anims.ndim != 4 or anims.shape[-1] != 3:
        raise AnimateMeError(f"{path}: expected 'animations' float [S,K,N,3], found shape {list(anims.shape)}")
    neu = anims[0, 0] if neu is None else neu
    d = (anims - anims[:, :1]) if d is None else d
    return GenerationResult(anims, d, neu, faces, sig, meta)


def texture_animation(animation=None, *, neutral_texture=0, checkpoint=None, geometry_checkpoint=None,
                      expression: str = "high_smile", intensity: float = 1.0, frames: int = 40,
                      geometry_branch_step: int | None = None, sampler: str = "consistent", steps: int | None = None,
                      branch_step: int | None = None, seed: int = 0, device: str | None = None,
                      out: str | os.PathLike | None = None, formats: Sequence[str] = ("obj", "glb", "png", "mp4"),
                      render_size: int = 256, overwrite: bool = False, progress=None, anchor: bool = True):
    """``animateme generate-texture``: the textures of a geometry animation, and textured outputs.

    ``animation``: an ``animation.npz`` of :func:`generate` (read with :func:`read_animation`), a
    :class:`GenerationResult`, or None: one generated first, from a built-in subject with the
    geometry model ``geometry_checkpoint`` (None = shipped), ``expression`` / ``intensity`` /
    ``frames``, the same ``sampler`` / ``steps`` / ``seed`` and ``geometry_branch_step`` (None:
    the geometry's default, T). Then :func:`animateme.texture.generate.generate_textured` with
    ``neutral_texture`` (an image path or a skin seed), the texture model ``checkpoint`` (None =
    shipped), ``branch_step`` (None = 0.8 T), ``out`` / ``formats`` / ``render_size`` /
    ``overwrite``; ``anchor``: the neutral anchor of both (default on). ``device`` and ``out`` are
    checked before any work; ``progress(stage, done, total)``. Returns the :class:`~animateme.texture.generate.TexturedResult`."""
    from .texture.generate import generate_textured
    from .utils import check_output_dir, resolve_device

    resolve_device(device)
    if out is not None:
        check_output_dir(out, overwrite=overwrite)
    if animation is None:
        kw = {} if geometry_branch_step is None else {"branch_step": geometry_branch_step}
        geo = generate(None, expression, intensity, frames=frames, sampler=sampler, steps=steps, seed=seed,
                       checkpoint=None if geometry_checkpoint is None else str(geometry_checkpoint), device=device,
                       progress=progress, anchor=anchor, **kw)
    elif isinstance(animation, (str, os.PathLike)):
        geo = read_animation(animation)
    else:
        geo = animation
    return generate_textured(geo, neutral_texture=neutral_texture,
                             checkpoint=None if checkpoint is None else str(checkpoint), sampler=sampler,
                             steps=steps, branch_step=branch_step, seed=seed, device=device, out=out,
                             formats=formats, render_size=render_size, overwrite=overwrite, anchor=anchor,
                             progress=None if progress is None else lambda d, t: progress("texture sampling", d, t))


def _strip_title(meta: dict) -> str:
    if meta.get("timeline"):
        keys = ", ".join(f"{k}:" + ("+".join(f"{c}={w:g}" for c, w in e.items()) or "neutral")
                         for k, e in meta["timeline"])
        what = f"timeline {keys}"
    else:
        what = "+".join(f"{c}={w:g}" for c, w in (meta.get("expression") or {}).items()) or "neutral"
    return (f"{what}   {intensity_text(meta)}, {meta.get('frames')} frames at "
            f"{meta.get('fps', DEFAULT_FPS):g} fps, {meta.get('sampler')} sampler"
            + (f" at temperature {meta['temperature']:g}" if "temperature" in meta else "")
            + f", seed {meta.get('seed')}")


def render_preview(animations: np.ndarray, faces: np.ndarray, *, size: int = DEFAULT_RENDER_SIZE,
                   labels: Sequence[str] | None = None, supersample: int = DEFAULT_SUPERSAMPLE) -> np.ndarray:
    """Shaded frames from one fixed front camera, samples side by side: uint8 [K, H, W*S, 3]."""
    from .export.render import camera_for, render_meshes, tile

    S, K = animations.shape[:2]
    cam = camera_for(animations[0, 0])
    imgs = render_meshes(animations.reshape(S * K, *animations.shape[2:]), faces, size=size, camera=cam,
                         supersample=supersample)
    imgs = imgs.reshape(S, K, *imgs.shape[1:])
    if S == 1 and not labels:
        return imgs[0]
    return np.stack([tile(imgs[:, k], cols=S, labels=labels) for k in range(K)])
