"""Neutral mesh + expression + intensity -> 4D animation, with the trained denoiser and a sampler.

The Python API does everything the CLI does: ``animateme.generate(...)`` parses the expression and
progression, samples with consistent noise (by default), and optionally writes every output
(per-frame meshes, ``animation.npz``, ``animation.glb``, ``preview.mp4``/``.gif``). With
``texture=True`` it also samples the texture animation (the shipped or a given texture model, the
same sampler and condition) and writes the textured outputs (``textured/frame_XXX.obj|.mtl|.png``,
``animation_textured.glb``, ``preview_textured.mp4``; see :mod:`animateme.texture.generate`).
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch

from .diffusion.samplers import DEFAULT_STEPS, FEW_STEP_SAMPLERS, SAMPLERS, SamplerStats, sample
from .errors import AnimateMeError
from .utils import staged_dir

PROGRESSIONS = ("linear", "ease-in-out")
SHIPPED_MODEL = "animateme_synthetic.pt"
# The paper branches at t_s = 400. Our deformations are normalised to unit variance, so at
# t = 400 x_t still holds sqrt(alpha_bar_400) ~ 0.44 of frame 0's (neutral) deformation and the
# branched frames barely leave it (held-out apex magnitude ~15% of the ground truth's with the
# first shipped model). Even a short shared trunk costs expression: on 12 held-out animations
# (DDIM-25, intensity = the animation's own extremeness) t_s = 900 / 950 / 1000 gave apex
# magnitudes 0.79 / 0.82 / 0.87 of the ground truth's and specificity 0.377 / 0.355 / 0.330 mm
# (temperature 0: 0.307 / 0.282 / 0.251 mm). So by default every frame branches from the shared
# initial noise (t_s = T): one noise draw (and one z_t sequence) for all frames, each frame
# denoised under its own signal, at K*T frame-evaluations (13% more than t_s = 900 with DDIM-25).
# `--branch-step 400` gives the paper's setting. None = the model's T.
DEFAULT_BRANCH_STEP = None


@dataclass
class GenerationResult:
    """What :func:`generate` returns.

    animations:   float32 [S, K, N, 3] vertex positions, metres (neutral + deformation).
    deformations: float32 [S, K, N, 3] d_i = x_i - x_0, metres.
    neutral:      float32 [N, 3]; faces: int64 [F, 3].
    signal:       float32 [K, M] the expression signal e_i given to every sample.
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

def shipped_checkpoint() -> Path:
    """Path of the model shipped with the package (trained on the built-in synthetic faces)."""
    p = Path(str(resources.files("animateme") / "assets" / SHIPPED_MODEL))
    if not p.exists():
        raise AnimateMeError(f"{p}: the shipped model is missing from this installation; pass --ckpt")
    return p


def parse_expression(spec: str | Mapping[str, float], classes: Sequence[str]) -> np.ndarray:
    """'high_smile' or 'high_smile=0.8,eyebrow=0.4' (or a dict) -> class weights float32 [M]."""
    classes = list(classes)
    if isinstance(spec, str):
        items: dict[str, float] = {}
        for part in [p.strip() for p in spec.split(",") if p.strip()]:
            name, _, w = part.partition("=")
            try:
                items[name.strip()] = float(w) if w else 1.0
            except ValueError:
                raise AnimateMeError(f"expression: weight of {name!r} must be a number, found {w!r}") from None
    else:
        items = {str(k): float(v) for k, v in dict(spec).items()}
    if not items:
        raise AnimateMeError(f"expression: expected one of {', '.join(classes)}, found nothing")
    weights = np.zeros(len(classes), np.float32)
    for name, w in items.items():
        if name not in classes:
            raise AnimateMeError(f"expression: unknown {name!r}; valid: {', '.join(classes)}")
        if not (0.0 <= w <= 1.0) or not np.isfinite(w):
            raise AnimateMeError(f"expression: weight of {name!r} must be in [0, 1], found {w}")
        weights[classes.index(name)] = w
    return weights


def progression_curve(spec: str | os.PathLike | Sequence[float] | np.ndarray, frames: int) -> np.ndarray:
    """The progression p_i in [0, 1] of K frames, float32 [K].

    'linear' (p = i / (K-1)), 'ease-in-out' (smoothstep), a text/CSV/.npy file of values, or an
    array. Values of another length are resampled linearly to K frames.
    """
    if isinstance(spec, str) and spec in PROGRESSIONS:
        u = np.linspace(0.0, 1.0, frames)
        p = u if spec == "linear" else u * u * (3.0 - 2.0 * u)
        return p.astype(np.float32)
    if isinstance(spec, (str, os.PathLike)):
        path = Path(spec)
        if not path.exists():
            raise AnimateMeError(f"progression: expected {', '.join(PROGRESSIONS)} or a file, found {str(spec)!r}")
        try:
            values = np.load(path, allow_pickle=False) if path.suffix == ".npy" else \
                np.loadtxt(path, delimiter="," if path.suffix == ".csv" else None, dtype=np.float64)
        except Exception as exc:  # noqa: BLE001
            raise AnimateMeError(f"{path}: cannot read progression values ({exc})") from None
        source = str(path)
    else:
        values, source = spec, "progression"
    values = np.asarray(values, np.float64).reshape(-1)
    if values.size < 2 or not np.all(np.isfinite(values)):
        raise AnimateMeError(f"{source}: expected at least 2 finite progression values, found {values.size}")
    if values.min() < 0 or values.max() > 1:
        raise AnimateMeError(f"{source}: progression values must be in [0, 1], found [{values.min():.3g}, {values.max():.3g}]")
    if values.size != frames:
        values = np.interp(np.linspace(0, 1, frames), np.linspace(0, 1, values.size), values)
    return values.astype(np.float32)


def expression_signal(weights: np.ndarray, progression: np.ndarray, intensity: float) -> np.ndarray:
    """e_i = weights (the one-hot class, or a mix) * p_i * intensity: float32 [K, M]."""
    return (progression[:, None] * weights[None, :] * float(intensity)).astype(np.float32)


def check_neutral(vertices: np.ndarray, faces: np.ndarray | None, template, source: str) -> np.ndarray:
    """Validate a neutral mesh against the model's template; returns float32 [N, 3]."""
    v = np.asarray(vertices)
    n = template.vertices.shape[0]
    if v.ndim != 2 or v.shape[1] != 3:
        raise AnimateMeError(f"{source}: expected vertices [N, 3], found shape {tuple(v.shape)}")
    if v.shape[0] != n:
        raise AnimateMeError(f"{source}: expected {n} vertices (the model's topology), found {v.shape[0]}")
    if not np.all(np.isfinite(v)):
        raise AnimateMeError(f"{source}: vertex coordinates contain NaN or infinity")
    if faces is not None:
        f = np.asarray(faces, np.int64)
        if f.shape != template.faces.shape or not np.array_equal(f, template.faces):
            raise AnimateMeError(f"{source}: faces differ from the model's template ({f.shape[0]} vs {template.faces.shape[0]} faces)")
    return v.astype(np.float32)


def load_neutral(neutral, template, *, subject: str | None = None, data=None, builtin_seed: int = 0):
    """Resolve the neutral mesh: a path (PLY/OBJ), an array [N,3], ``subject`` of a prepared
    dataset, or None for a built-in synthetic subject (``builtin_seed`` picks which)."""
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
        return check_neutral(v, f, template, str(neutral)), str(neutral)
    return check_neutral(neutral, None, template, "neutral"), "array"


def load_checkpoint(checkpoint=None, device=None):
    """A LoadedModel from a path (default: the shipped model) or pass one through."""
    from .checkpoint import load_model

    if checkpoint is None:
        checkpoint = shipped_checkpoint()
    if isinstance(checkpoint, (str, os.PathLike)):
        return load_model(checkpoint, device=device)
    return checkpoint


# ----------------------------------------------------------------------------- sampling

def check_temperature(temperature: float, flag: str = "temperature") -> float:
    """A sampling temperature in [0, 2] as float, else a one-line user error naming ``flag``."""
    t = float(temperature)
    if not 0.0 <= t <= 2.0:
        raise AnimateMeError(f"{flag}: expected a value in [0, 2], found {temperature:g}")
    return t


def resolve_branch_step(model, branch_step: int | None) -> int:
    """The branch step t_s to use: ``None`` = the model's T (every frame from the shared initial noise)."""
    T = model.schedule.num_steps
    if branch_step is None:
        return T
    if not 0 <= int(branch_step) <= T:
        raise AnimateMeError(f"branch-step: expected 0..{T}, found {branch_step}")
    return int(branch_step)


def sample_deformations(model, neutral: np.ndarray, signal: np.ndarray, *, samples: int = 1, seed: int = 0,
                        sampler: str = "consistent", steps: int | None = None,
                        branch_step: int | None = DEFAULT_BRANCH_STEP, eta: float = 0.0, temperature: float = 1.0,
                        sample_ids=None, max_batch: int = 256, stats: SamplerStats | None = None,
                        progress=None) -> np.ndarray:
    """Batched sampling: deformations float32 [S, K, N, 3] metres.

    ``neutral`` is [N, 3] (shared) or [S, N, 3] (one per sample); ``signal`` is [K, M] (shared) or
    [S, K, M]. Sample s uses noise key ``sample_ids[s]`` (default s) of ``seed``. ``progress``:
    the sampler's ``progress(network calls done, total)`` callback.
    """
    if sampler not in SAMPLERS:
        raise AnimateMeError(f"sampler: expected one of {', '.join(SAMPLERS)}, found {sampler!r}")
    dev = model.device
    neu = model.normalise_neutral(np.asarray(neutral, np.float32)).to(dev)
    sig = torch.as_tensor(np.asarray(signal, np.float32), device=dev)
    if neu.dim() == 2:
        neu = neu.expand(samples, *neu.shape)
    if sig.dim() == 2:
        sig = sig.expand(samples, *sig.shape)
    cond = {"signal": sig.contiguous(), "neutral": neu[:, None].contiguous()}
    frame_shape = tuple(neu.shape[1:])
    T = model.schedule.num_steps
    branch_step = resolve_branch_step(model, branch_step)
    if steps is not None and sampler not in FEW_STEP_SAMPLERS and steps != T:
        raise AnimateMeError(f"steps: the {sampler} sampler runs all {T} steps; use --sampler ddim for fewer")
    if steps is not None and not 1 <= steps <= T:
        raise AnimateMeError(f"steps: expected 1..{T}, found {steps}")
    temperature = check_temperature(temperature)
    with torch.inference_mode():
        net = getattr(model, "model", None)
        if hasattr(net, "prepare_neutral"):
            # the neutral's share of every pass (identity code, its input-conv response) once per
            # sample instead of at every step for every frame: the same eps to float rounding
            shared = np.asarray(neutral).ndim == 2  # one neutral for all samples: prepare it once
            prep = net.prepare_neutral(neu[:1] if shared else neu)
            keys = sorted(prep)
            cond = {"signal": cond["signal"],
                    **{k: (v.expand(samples, *v.shape[1:]) if shared else v)[:, None] for k, v in prep.items()}}

            def eps_fn(x, t, c):
                return net(x, t, c["signal"], prepared={k: c[k] for k in keys})
        else:
            def eps_fn(x, t, c):
                return model.eps(x, t, c["signal"], c["neutral"])

        x = sample(eps_fn, cond, frame_shape, schedule=model.schedule, sampler=sampler, seed=seed,
                   branch_step=branch_step, steps=steps, eta=eta, temperature=temperature,
                   sample_ids=sample_ids, device=dev,
                   max_batch=max_batch, stats=stats, progress=progress)
        d = model.denormalise(x)
    return d.float().cpu().numpy()


def generate(neutral=None, expression: str | Mapping[str, float] | None = None, intensity: float = 1.0, *,
             frames: int = 40, progression="linear", samples: int = 1, seed: int = 0,
             sampler: str = "consistent", steps: int | None = None, branch_step: int | None = DEFAULT_BRANCH_STEP,
             eta: float = 0.0, temperature: float = 1.0, checkpoint=None, subject: str | None = None, data=None, builtin_seed: int = 0,
             device: str | None = None, out: str | os.PathLike | None = None,
             formats: Sequence[str] = ("ply", "npz", "glb", "mp4", "gif"), render_size: int = 256,
             fps: int = 25, texture: bool = False, texture_checkpoint=None, neutral_texture=None,
             texture_branch_step: int | None = None, progress=None) -> GenerationResult:
    """Animate a neutral face performing an expression.

    Args:
        neutral: PLY/OBJ path or float [N, 3] array of the model's topology; None = built-in face.
        expression: a class name or a weighted mix 'high_smile=0.8,eyebrow=0.4' (default: high_smile,
            or the model's first class if it has none of that name).
        intensity: global scaling in [0, 1].
        frames: K, 2..1000.
        progression: 'linear', 'ease-in-out', a file of values or an array.
        samples: S different animations (different noise draws).
        sampler: consistent (default) | independent | shared | ddim; ``steps`` for ddim.
        branch_step: t_s, the final steps over which frames 1..K-1 branch from frame 0 (default
            None = T: every frame starts from the shared initial noise; see ``DEFAULT_BRANCH_STEP``).
        temperature: scale of every noise draw (1 = the learned distribution; lower = less
            diverse takes closer to the model's average animation; 0 = one deterministic take).
        out: if given, write the outputs there (formats from ply|obj, npz, glb, mp4, gif).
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
        progress: ``progress(stage, done, total)``, called for the stages "sampling" (network
            calls), "texture sampling" and "writing outputs" (e.g. the CLI's progress bars).
    """
    if not isinstance(frames, (int, np.integer)) or not 2 <= frames <= 1000:
        raise AnimateMeError(f"frames: expected an integer in 2..1000, found {frames}")
    if not (0.0 <= float(intensity) <= 1.0):
        raise AnimateMeError(f"intensity: expected a value in [0, 1], found {intensity}")
    if samples < 1:
        raise AnimateMeError(f"samples: expected >= 1, found {samples}")
    bad = set(formats) - {"ply", "obj", "npz", "glb", "mp4", "gif"}
    if bad:
        raise AnimateMeError(f"formats: unknown {', '.join(sorted(bad))}")
    model = load_checkpoint(checkpoint, device)
    branch_step = resolve_branch_step(model, branch_step)
    if expression is None:
        expression = "high_smile" if "high_smile" in model.classes else model.classes[0]
    weights = parse_expression(expression, model.classes)
    prog = progression_curve(progression, frames)
    neu, neutral_source = load_neutral(neutral, model.template, subject=subject, data=data,
                                       builtin_seed=builtin_seed)
    signal = expression_signal(weights, prog, intensity)
    tex = _prepare_texture(texture_checkpoint, neutral_texture, neu, model, device) if texture else None
    stats = SamplerStats()
    t0 = time.perf_counter()
    d = sample_deformations(model, neu, signal, samples=samples, seed=seed, sampler=sampler, steps=steps,
                            branch_step=branch_step, eta=eta, temperature=temperature, stats=stats,
                            progress=_stage(progress, "sampling"))
    elapsed = time.perf_counter() - t0
    anims = (neu[None, None] + d).astype(np.float32)
    metadata = {
        "expression": {c: float(w) for c, w in zip(model.classes, weights) if w > 0},
        "intensity": float(intensity), "frames": int(frames),
        "progression": progression if isinstance(progression, str) else "array",
        "samples": int(samples), "seed": int(seed), "sampler": sampler,
        "steps": (steps or DEFAULT_STEPS[sampler]) if sampler in FEW_STEP_SAMPLERS else model.schedule.num_steps,
        "branch_step": int(branch_step), "eta": float(eta), "temperature": float(temperature),
        "neutral": neutral_source,
        "checkpoint": str(checkpoint) if isinstance(checkpoint, (str, os.PathLike)) else
        (SHIPPED_MODEL if checkpoint is None else "object"),
        "classes": list(model.classes), "units": "metres",
        "sampling_seconds": round(elapsed, 3), **stats.to_dict(),
    }
    res = GenerationResult(anims, d, neu, np.asarray(model.template.faces, np.int64), signal, metadata)
    if tex is not None:
        from .texture.generate import default_texture_branch_step, generate_textured

        tm, nt_img, nt_source, tex_ckpt = tex
        res.texture = generate_textured(res, neutral_texture=nt_img, checkpoint=tm, seed=seed, sampler=sampler,
                                        steps=steps, eta=eta, branch_step=default_texture_branch_step(tm)
                                        if texture_branch_step is None else int(texture_branch_step),
                                        progress=_stage(progress, "texture sampling"))
        res.texture.metadata.update(neutral_texture=nt_source, checkpoint=tex_ckpt)
        metadata["texture"] = {k: res.texture.metadata[k] for k in (
            "checkpoint", "texture_size", "sampler", "steps", "branch_step", "neutral_texture",
            "sampling_seconds", "network_calls") if k in res.texture.metadata}
    if out is not None:
        if progress:
            progress("writing outputs", 0, 1)
        res.files = write_outputs(res, out, formats=formats, render_size=render_size, fps=fps)
        if res.texture is not None:
            from .texture.generate import write_textured_outputs

            tf = [f for f, g in (("obj", "ply"), ("obj", "obj"), ("glb", "glb"), ("mp4", "mp4")) if g in formats]
            written = write_textured_outputs(res.texture, out, layout=tex[0].layout, formats=tuple(dict.fromkeys(tf)),
                                             render_size=render_size, fps=fps)
            res.files.update({f"textured_{k}": v for k, v in written.items()})
        if progress:
            progress("writing outputs", 1, 1)
    return res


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
                  formats: Sequence[str] = ("ply", "npz", "glb", "mp4", "gif"), render_size: int = 256,
                  fps: int = 25, labels: Sequence[str] | None = None) -> dict:
    """Write a result under ``out``. Everything is made in a staging folder first and moved in at
    the end, so a failure leaves nothing half-written. Returns paths by kind (relative to out)."""
    files: dict[str, list[str]] = {}
    with staged_dir(out) as stage:
        S, K = res.animations.shape[:2]
        mesh_fmt = "obj" if "obj" in formats else ("ply" if "ply" in formats else None)
        if mesh_fmt:
            from .export.meshes import write_sequence

            for s in range(S):
                paths = write_sequence(stage / f"sample_{s:03d}", res.animations[s], res.faces, fmt=mesh_fmt)
                files.setdefault(mesh_fmt, []).extend(str(Path(p).relative_to(stage)) for p in paths)
        if "npz" in formats:
            from .utils import save_npz_atomic

            save_npz_atomic(stage / "animation.npz", animations=res.animations, deformations=res.deformations,
                            neutral=res.neutral, faces=res.faces, signal=res.signal,
                            metadata=np.array(json.dumps(res.metadata)))
            (stage / "metadata.json").write_text(json.dumps(res.metadata, indent=2) + "\n")
            files["npz"] = ["animation.npz"]
            files["metadata"] = ["metadata.json"]
        if "glb" in formats:
            from .export.gltf import write_animated_glb

            write_animated_glb(stage / "animation.glb", res.animations[0], res.faces, fps=fps)
            files["glb"] = ["animation.glb"]
            for s in range(1, S):
                rel = f"sample_{s:03d}/animation.glb"
                (stage / rel).parent.mkdir(parents=True, exist_ok=True)
                write_animated_glb(stage / rel, res.animations[s], res.faces, fps=fps)
                files["glb"].append(rel)
        if "mp4" in formats or "gif" in formats:
            video = render_preview(res.animations, res.faces, size=render_size, labels=labels)
            from .export.render import write_video

            for ext in ("mp4", "gif"):
                if ext in formats:
                    write_video(stage / f"preview.{ext}", video, fps=fps if ext == "mp4" else min(fps, 20))
                    files[ext] = [f"preview.{ext}"]
    return files


def render_preview(animations: np.ndarray, faces: np.ndarray, *, size: int = 256,
                   labels: Sequence[str] | None = None) -> np.ndarray:
    """Shaded frames from one fixed front camera, samples side by side: uint8 [K, H, W*S, 3]."""
    from .export.render import camera_for, render_meshes, tile

    S, K = animations.shape[:2]
    cam = camera_for(animations[0, 0])
    imgs = render_meshes(animations.reshape(S * K, *animations.shape[2:]), faces, size=size, camera=cam)
    imgs = imgs.reshape(S, K, *imgs.shape[1:])
    if S == 1 and not labels:
        return imgs[0]
    return np.stack([tile(imgs[:, k], cols=S, labels=labels) for k in range(K)])
