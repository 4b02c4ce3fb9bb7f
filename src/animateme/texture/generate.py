"""Texture sequences for a geometry animation, with the same consistent noise sampler as geometry.

:func:`sample_textures` runs the :class:`~animateme.texture.pipeline.TexturePipeline` (the one
sampler shared with the geometry model, :func:`animateme.diffusion.samplers.sample`:
``consistent`` by default, ``ddim`` for speed, on the texture LDM's latents, decoded by the
autoencoder). :func:`generate_textured` pairs the textures with
a geometry animation (e.g. from :func:`animateme.generate.generate`) and writes per frame a
textured OBJ + MTL + PNG, a textured animated GLB and a textured MP4 preview.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

from ..utils import staged_dir

import numpy as np

from ..diffusion.samplers import SamplerStats
from ..diffusion.settings import SamplingSettings
from ..errors import AnimateMeError
from ..expression import animation_signal, parse_expression, progression_curve, reorder_classes
from .pipeline import (TEXTURE_BRANCH_STEP, TEXTURE_TEMPERATURE, TexturePipeline, default_texture_branch_step,  # noqa: F401
                       label_from_signal)

__all__ = ["TexturedResult", "TexturePipeline", "sample_textures", "generate_textured", "write_textured_outputs",
           "label_from_signal", "load_neutral_texture", "default_texture_branch_step", "TEXTURE_BRANCH_STEP"]

FORMATS = ("obj", "glb", "mp4", "gif", "png")


@dataclass
class TexturedResult:
    """What :func:`generate_textured` returns.

    textures uint8 [S,K,H,W,3]; animations float32 [S,K,N,3] metres; faces int64 [F,3];
    uv float32 [N,2] (v up); signal float32 [K,M] (or [S,K,M]); metadata; files by kind.
    """

    textures: np.ndarray
    animations: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    signal: np.ndarray
    metadata: dict
    files: dict = field(default_factory=dict)


def _load_model(checkpoint, device=None):
    from .ldm import TextureModel, load_texture_model

    if isinstance(checkpoint, TextureModel):
        return checkpoint
    from ..utils import resolve_device

    return load_texture_model(checkpoint, device=resolve_device(device))


def sample_textures(model, neutral_texture, signal, label=None, *, samples: int | None = None, seed: int = 0,
                    sampler: str = "consistent", steps: int | None = None,
                    branch_step: int | None = None, eta: float = 0.0, sample_ids=None, max_batch: int = 64,
                    stats: SamplerStats | None = None, return_latents: bool = False, progress=None,
                    settings: SamplingSettings | None = None, anchor: bool = True):
    """Sample texture sequences.

    Args:
        model: a :class:`animateme.texture.ldm.TextureModel`, a
            :class:`~animateme.texture.pipeline.TexturePipeline` (this is its call) or a checkpoint path.
        neutral_texture: uint8 [H,W,3] (shared) or [S,H,W,3] (one per sample), H = W = model size.
        signal: float [K,M] (shared) or [S,K,M] expression signal (one-hot x progression x
            intensity, M = len(model.classes)).
        label: class weights [M] or [S,M] (default :func:`label_from_signal`).
        samples: S (default: from the leading dims, else 1); sampler / steps / branch_step /
            eta / sample_ids: as :func:`animateme.diffusion.samplers.sample`, except that
            ``branch_step`` None is :func:`default_texture_branch_step` (0.8 T); or ``settings``, a
            :class:`~animateme.diffusion.settings.SamplingSettings` instead of the loose ones.
        anchor: the neutral anchor (:class:`~animateme.texture.pipeline.TexturePipeline`; default on).
    Returns:
        uint8 [S,K,H,W,3] (and the latents [S,K,C,h,w] with ``return_latents``).
    """
    pipe = model if isinstance(model, TexturePipeline) else TexturePipeline.from_model(_load_model(model))
    if settings is None:
        settings = SamplingSettings(sampler, steps, branch_step, eta, anchor=anchor)
    return pipe(neutral_texture, signal, label, samples=samples, seed=seed, settings=settings, sample_ids=sample_ids,
                max_batch=max_batch, stats=stats, progress=progress, return_latents=return_latents)


def load_neutral_texture(spec, size: int, neutral_vertices=None, faces=None, layout=None) -> tuple[np.ndarray, str]:
    """The neutral texture uint8 [size,size,3] from an image path / array, or None (a procedural
    texture of the neutral mesh) or an int (procedural, that skin seed). Returns (image, source)."""
    from .synth import neutral_texture, read_texture_image

    if spec is None or isinstance(spec, (int, np.integer)):
        if neutral_vertices is None:
            raise AnimateMeError("neutral texture: expected an image (or a neutral mesh to synthesise one), found none")
        seed = 0 if spec is None else int(spec)
        img = neutral_texture(neutral_vertices, faces, skin=seed, size=size, layout=layout)
        return img, f"procedural:{seed}"
    if isinstance(spec, (str, os.PathLike)):
        img = read_texture_image(spec)
        h, w = img.shape[:2]
        if h != w or h < 8:
            raise AnimateMeError(f"{spec}: expected a square UV texture image (the model's is {size}x{size}), "
                                 f"found {w}x{h}")
        return (img if h == size else read_texture_image(spec, size)), str(spec)
    a = np.asarray(spec)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise AnimateMeError(f"neutral texture: expected an image [H,W,3], found shape {list(a.shape)}")
    if a.shape[:2] != (size, size):
        from PIL import Image

        a8 = a if a.dtype == np.uint8 else np.clip(np.rint(a * 255 if a.max(initial=0) <= 1 else a), 0, 255).astype(np.uint8)
        a = np.asarray(Image.fromarray(a8).resize((size, size), Image.BICUBIC))
    if a.dtype != np.uint8:
        a = np.clip(np.rint(a * 255.0 if a.max(initial=0) <= 1.0 else a), 0, 255).astype(np.uint8)
    return a, "array"


def _signal_for(model, expression, intensity, progression, frames):
    weights = parse_expression(expression, model.classes)
    prog = progression_curve(progression, frames)
    return animation_signal(weights, prog, intensity), weights


def generate_textured(animation=None, faces=None, neutral_texture=None, *, checkpoint=None,
                      expression: str | Mapping[str, float] = "high_smile", intensity: float = 1.0,
                      progression="linear", signal=None, seed: int = 0, sampler: str = "consistent",
                      steps: int | None = None, branch_step: int | None = None, eta: float = 0.0,
                      device: str | None = None, out: str | os.PathLike | None = None,
                      formats: Sequence[str] = ("obj", "glb", "mp4"), render_size: int = 256,
                      fps: float = 24, mouth_fill: bool = True, overwrite: bool = False,
                      progress=None, settings: SamplingSettings | None = None,
                      anchor: bool = True) -> TexturedResult:
    """Textures for a geometry animation, and textured outputs.

    Args:
        animation: a :class:`animateme.generate.GenerationResult` (its animations, faces and
            expression signal are used), or vertex positions float [K,N,3] / [S,K,N,3] (metres)
            with ``faces`` and the condition from ``expression`` / ``intensity`` /
            ``progression`` (or an explicit ``signal`` [K,M] in the texture model's classes).
        neutral_texture: image path, uint8 [H,W,3] array, or None / an int: a procedural texture
            of the animation's first frame (that skin seed).
        checkpoint: texture checkpoint path (``train-texture`` writes ``<out>/texture.pt``) or a
            loaded TextureModel; None: the shipped model (``animateme/assets/animateme_texture.pt``).
        sampler: consistent (default) | ddim | independent | shared (the geometry sampler);
            ``branch_step`` t_s: None = :func:`default_texture_branch_step` (0.8 T: 800 of 1000),
            not the geometry's T. ``settings``: a :class:`SamplingSettings` instead of sampler /
            steps / branch_step / eta / anchor (the neutral anchor, default on: every frame is the
            given neutral texture plus its change from the take's own neutral frame, see
            :class:`~animateme.texture.pipeline.TexturePipeline`).
        out: write outputs there: ``obj`` (per frame textured OBJ+MTL+PNG), ``glb`` (textured
            animated flipbook), ``mp4`` / ``gif`` (textured preview), ``png`` (the textures).
        mouth_fill: close the mouth slit with the textured mouth-interior fill in the outputs.
        overwrite: ``out`` may be non-empty: it is replaced whole (else a non-empty ``out`` is refused).
        progress: the sampler's ``progress(network calls done, total)`` callback.
    """
    from ..utils import check_number, check_output_dir

    t_start = time.perf_counter()
    bad = set(formats) - set(FORMATS)
    if bad:
        raise AnimateMeError(f"formats: expected some of {', '.join(FORMATS)}, found {', '.join(sorted(bad))}")
    if settings is None:
        settings = SamplingSettings(sampler, steps, branch_step, eta, anchor=anchor)  # every sampling check
    seed = check_number(seed, "seed", 0, None, integer=True)
    render_size = check_number(render_size, "render-size", 16, 4096, integer=True)
    fps = check_number(fps, "fps", 1, 240, integer=True)
    if out is not None:
        check_output_dir(out, overwrite=overwrite)
    model = _load_model(checkpoint, device)
    settings = settings.for_schedule(model.schedule.num_steps, default_texture_branch_step(model),
                                     default_temp=TEXTURE_TEMPERATURE)
    layout = model.layout
    meta_geo: dict = {}
    if animation is None:
        raise AnimateMeError("animation: expected a GenerationResult or vertex positions [K,N,3], found none")
    if hasattr(animation, "animations") and hasattr(animation, "faces"):
        anims = np.asarray(animation.animations, np.float32)
        faces = np.asarray(animation.faces, np.int64)
        meta_geo = dict(getattr(animation, "metadata", {}) or {})
        if signal is None and getattr(animation, "signal", None) is not None:
            signal = reorder_classes(np.asarray(animation.signal, np.float32),
                                     meta_geo.get("classes", model.classes), model.classes)
    else:
        anims = np.asarray(animation, np.float32)
        if faces is None:
            raise AnimateMeError("faces: expected int [F,3] with a vertex-array animation, found none")
        faces = np.asarray(faces, np.int64)
    if anims.ndim == 3:
        anims = anims[None]
    if anims.ndim != 4 or anims.shape[-1] != 3:
        raise AnimateMeError(f"animation: expected float [K,N,3] or [S,K,N,3], found shape {list(anims.shape)}")
    if not np.all(np.isfinite(anims)):
        raise AnimateMeError("animation: expected finite coordinates, found NaN/inf")
    layout.check_vertices(anims, "animation")
    layout.check_faces(faces, "faces")
    S, K = anims.shape[:2]
    if signal is None:
        if not (0.0 <= float(intensity) <= 1.0):
            raise AnimateMeError(f"intensity: expected a value in [0, 1], found {intensity}")
        signal, _ = _signal_for(model, expression, intensity, progression, K)
    signal = np.asarray(signal, np.float32)
    if signal.shape[-2] != K:
        raise AnimateMeError(f"signal: expected {K} frames (the animation's), found {signal.shape[-2]}")
    nt, nt_source = load_neutral_texture(neutral_texture, model.size, anims[0, 0], faces, layout)
    stats = SamplerStats()
    t0 = time.perf_counter()
    textures = TexturePipeline.from_model(model)(nt, signal, samples=S, seed=seed, settings=settings, stats=stats,
                                                 progress=progress)
    elapsed = time.perf_counter() - t0
    metadata = {
        "texture_size": model.size, "frames": int(K), "samples": int(S), "seed": int(seed),
        "sampler": settings.sampler, "steps": settings.network_steps(model.schedule.num_steps),
        "branch_step": int(settings.branch_step), "eta": float(settings.eta), "anchor": bool(settings.anchored),
        "neutral_texture": nt_source,
        "checkpoint": str(checkpoint) if isinstance(checkpoint, (str, os.PathLike)) else
        ("animateme_texture.pt" if checkpoint is None else "object"),
        "classes": list(model.classes), "uv_method": layout.method, "mouth_fill": bool(mouth_fill),
        "sampling_seconds": round(elapsed, 3), **stats.to_dict(),
        "geometry": {k: meta_geo[k] for k in ("expression", "intensity", "sampler", "seed") if k in meta_geo},
    }
    res = TexturedResult(textures, anims, faces, layout.uv.copy(), signal, metadata)
    if out is not None:
        from ..utils import output_dir

        with output_dir(out, overwrite=overwrite) as stage:
            res.files = write_textured_outputs(res, stage, layout=layout, formats=formats, render_size=render_size,
                                               fps=fps, mouth_fill=mouth_fill)
    res.metadata["total_seconds"] = round(time.perf_counter() - t_start, 3)
    return res


def render_textured(animations: np.ndarray, textures: np.ndarray, layout, *, size: int = 256,
                    mouth_fill: bool = True, camera=None, supersample: int = 1) -> np.ndarray:
    """Textured renders uint8 [S,K,size,size,3] of ``animations`` [S,K,N,3] with ``textures``
    [S,K,H,W,3] from the fixed front camera (framed on sample 0's first frame)."""
    from ..export.render import camera_for, render_meshes

    anims = np.asarray(animations)
    cam = camera or camera_for(anims[0, 0])
    out = np.empty(anims.shape[:2] + (size, size, 3), np.uint8)
    for s in range(anims.shape[0]):
        if mouth_fill:
            v, f, uv = layout.augment(anims[s])
        else:
            v, f, uv = anims[s], layout.faces, layout.uv
        for k in range(anims.shape[1]):
            out[s, k] = render_meshes(v[k], f, size=size, camera=cam, uv=uv, texture=textures[s, k],
                                      supersample=supersample)[0]
    return out


def write_textured_outputs(res: TexturedResult, out, *, layout, formats=("obj", "glb", "mp4"),
                           render_size: int = 256, fps: float = 24, mouth_fill: bool = True,
                           quantize: bool = False, supersample: int = 1) -> dict:
    """Write a :class:`TexturedResult` under ``out`` (staged, then moved in): per sample
    ``textured[_<s>]/frame_XXX.obj|.mtl|.png``, ``animation_textured[_<s>].glb``,
    ``preview_textured.mp4|.gif`` (samples side by side), ``textures[_<s>]/texture_XXX.png``.
    Returns paths by kind (relative to ``out``)."""
    files: dict[str, list[str]] = {}
    with staged_dir(out) as stage:
        S, K = res.animations.shape[:2]
        sfx = (lambda s: "") if S == 1 else (lambda s: f"_{s:03d}")
        for s in range(S):
            if mouth_fill:
                verts, faces, uv = layout.augment(res.animations[s])
            else:
                verts, faces, uv = res.animations[s], res.faces, res.uv
            if "obj" in formats:
                from ..export.meshes import write_textured_sequence

                paths = write_textured_sequence(stage / f"textured{sfx(s)}", verts, faces, uv, res.textures[s])
                files.setdefault("obj", []).extend(str(Path(p).relative_to(stage)) for p in paths)
            if "glb" in formats:
                from ..export.gltf import write_textured_glb

                p = stage / f"animation_textured{sfx(s)}.glb"
                write_textured_glb(p, verts, faces, uv, res.textures[s], fps=fps, quantize=quantize)
                files.setdefault("glb", []).append(p.name)
            if "png" in formats:
                from PIL import Image

                d = stage / f"textures{sfx(s)}"
                d.mkdir(parents=True, exist_ok=True)
                for k in range(K):
                    Image.fromarray(res.textures[s, k]).save(d / f"texture_{k:03d}.png")
                    files.setdefault("png", []).append(f"textures{sfx(s)}/texture_{k:03d}.png")
        if "mp4" in formats or "gif" in formats:
            from ..export.render import tile, write_video

            frames = render_textured(res.animations, res.textures, layout, size=render_size, mouth_fill=mouth_fill,
                                     supersample=supersample)
            video = tile(frames) if S > 1 else frames[0]
            for ext in ("mp4", "gif"):
                if ext in formats:
                    write_video(stage / f"preview_textured.{ext}", video, fps=fps)
                    files[ext] = [f"preview_textured.{ext}"]
        from ..utils import dumps_json

        (stage / "texture_metadata.json").write_text(dumps_json(res.metadata, indent=2, default=str) + "\n")
        files["metadata"] = ["texture_metadata.json"]
    return files
