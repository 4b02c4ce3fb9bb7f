"""`animateme demo`: the first thing a new user runs.

The shipped model animates built-in synthetic subjects (never seen in training) through a handful
of expressions, two samples each, one expression timeline (rise, hold, change, return), plus one
textured animation (the shipped texture model on the same geometry sampler), and writes what its
``index.html`` shows: per animation an MP4 (448 px, anti-aliased, with controls), the PNG strip
(neutral / mid / apex / displacement heat map), the GLB, and the interactive 3D viewer
(``viewer.html``, k3d, offline); the page embeds the timeline's viewer and links the others.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence

from .diffusion.samplers import DEFAULT_SAMPLER, FEW_STEP_SAMPLERS
from .generation import generate, load_checkpoint

DEMO_EXPRESSIONS = ("high_smile", "mouth_open", "eyebrow", "bareteeth", "mouth_side", "lips_up")
DEMO_SAMPLER = DEFAULT_SAMPLER   # ddim-10 at its temperature 1.5 (animateme generate's default)
DEMO_STEPS = 10
# the textured animation: expression, built-in subject, skin seed of its procedural neutral texture;
# DDIM steps of its geometry and texture sampling (25 keeps the geometry's held-out specificity,
# README "Sampler cost", and halves the texture LDM's time)
DEMO_TEXTURED = ("high_smile", 0, 0)
DEMO_TEXTURED_STEPS = 25
# the timeline: smile, hold, open the mouth, back to neutral (71 frames at 24 fps: 2.96 s)
DEMO_TIMELINE = "0:neutral, 15:high_smile=1, 35:high_smile=1, 50:mouth_open=0.8, 70:neutral"
# what the page shows (metadata.json is always written); `animateme generate` writes more by default
DEMO_FORMATS = ("glb", "mp4", "png")


def run_demo(out: str | Path = "demo_out", *, expressions: Sequence[str] = DEMO_EXPRESSIONS, samples: int = 2,
             frames: int = 40, sampler: str = DEMO_SAMPLER, steps: int | None = DEMO_STEPS, seed: int = 0,
             checkpoint=None, device: str | None = None, render_size: int = 448, texture: bool = True,
             texture_checkpoint=None, timeline: str | None = DEMO_TIMELINE, formats=DEMO_FORMATS,
             viewer: bool = True, log: Callable[[str], None] = print, overwrite: bool = False,
             progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Generate the demo animations under ``out``; returns a summary dict (paths, timings).

    ``texture``: add one textured animation (:data:`DEMO_TEXTURED`, one sample, DDIM with at most
    :data:`DEMO_TEXTURED_STEPS` steps for geometry and texture) with the texture
    model ``texture_checkpoint`` (default: the shipped one). With a custom geometry ``checkpoint``
    whose topology the texture model does not share it is skipped (the summary says why); an
    explicit ``texture_checkpoint`` that cannot be used is an error. ``out`` must be new or empty
    unless ``overwrite`` (then it is replaced whole once the demo has finished).
    ``timeline``: add one timeline animation (None: none). ``formats``: per animation (see
    :func:`animateme.generate`). ``viewer``: write each animation's ``viewer.html``.
    ``progress(stage, done, total)``: the stage "demo" (animations done) and each animation's
    stages (see :func:`animateme.generation.generate`)."""
    from .generation import check_formats
    from .utils import check_output_dir, output_dir

    formats = check_formats(formats)
    npz_for_viewer = viewer and "npz" not in formats and "glb" not in formats
    gen_formats = formats + (("npz",) if npz_for_viewer else ())

    final = Path(out)
    check_output_dir(final, overwrite=overwrite)
    t0 = time.perf_counter()
    model = load_checkpoint(checkpoint, device)
    if texture and texture_checkpoint is not None and isinstance(texture_checkpoint, (str, Path)):
        from .texture.ldm import load_texture_model

        # an explicit texture model is opened before the geometry animations (a bad one fails at once)
        texture_checkpoint = load_texture_model(texture_checkpoint, device=model.device)
    with output_dir(final, overwrite=overwrite) as stage:
        summary = _run_demo(stage, final, model, expressions, samples, frames, sampler, steps, seed, checkpoint,
                            render_size, texture, texture_checkpoint, log, timeline, formats, gen_formats,
                            npz_for_viewer, viewer, progress)
    summary["index"] = str(final / Path(summary["index"]).name)
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    return summary


def _run_demo(out: Path, final: Path, model, expressions, samples, frames, sampler, steps, seed, checkpoint,
              render_size, texture, texture_checkpoint, log, timeline, formats, gen_formats, npz_for_viewer,
              viewer, progress) -> dict:
    from .export.html import write_index

    t0 = time.perf_counter()
    entries, rows = [], []
    n_items = len(expressions) + (1 if texture else 0) + (1 if timeline else 0)
    if progress:
        progress("demo", 0, n_items)
    for i, expr in enumerate(expressions):
        subject = i % 2
        t1 = time.perf_counter()
        res = generate(None, expr, 1.0, frames=frames, samples=samples, seed=seed + i, sampler=sampler,
                       steps=steps if sampler in FEW_STEP_SAMPLERS else None, checkpoint=model,
                       builtin_seed=subject, out=out / expr, render_size=render_size, formats=gen_formats,
                       progress=progress)
        entries.append(_entry(out, expr, f"{expr} (built-in subject {subject}, {samples} samples)",
                              f"{sampler}{'-' + str(steps) if sampler in FEW_STEP_SAMPLERS else ''} at temperature "
                              f"{res.metadata['temperature']:g}, K={frames}, "
                              f"sampled in {res.metadata['sampling_seconds']:.1f} s", res.files, viewer))
        dt = time.perf_counter() - t1
        rows.append({"expression": expr, "subject": f"builtin:{subject}", "seconds": round(dt, 2),
                     "sampling_seconds": res.metadata["sampling_seconds"], "dir": str(final / expr)})
        log(f"  {expr:<14} {dt:6.1f} s  -> {final / expr}")
        if progress:
            progress("demo", i + 1, n_items)
    timeline_entry = None
    if timeline:
        t1 = time.perf_counter()
        res = generate(None, timeline=timeline, samples=samples, seed=seed, sampler=sampler,
                       steps=steps if sampler in FEW_STEP_SAMPLERS else None, checkpoint=model, builtin_seed=0,
                       out=out / "timeline", render_size=render_size, formats=gen_formats, progress=progress)
        timeline_entry = _entry(out, "timeline", f"timeline: {timeline} (built-in subject 0, {samples} samples)",
                                f"one animation of {res.metadata['frames']} frames: the signal blends smoothly "
                                f"between the keys; consistent noise for every frame; sampled in "
                                f"{res.metadata['sampling_seconds']:.1f} s", res.files, viewer)
        entries.insert(0, timeline_entry)
        dt = time.perf_counter() - t1
        rows.append({"expression": "timeline", "timeline": timeline, "subject": "builtin:0", "seconds": round(dt, 2),
                     "sampling_seconds": res.metadata["sampling_seconds"], "dir": str(final / "timeline")})
        log(f"  {'timeline':<14} {dt:6.1f} s  -> {final / 'timeline'}")
        if progress:
            progress("demo", len(expressions) + 1, n_items)
    skipped = None
    if texture:
        from .errors import AnimateMeError

        expr, subject, skin = DEMO_TEXTURED
        name = f"{expr}_textured"
        t1 = time.perf_counter()
        tsteps = min(int(steps or DEMO_TEXTURED_STEPS), DEMO_TEXTURED_STEPS) if sampler in FEW_STEP_SAMPLERS else None
        try:
            res = generate(None, expr, 1.0, frames=frames, samples=1, seed=seed, sampler=sampler,
                           steps=tsteps, checkpoint=model, builtin_seed=subject,
                           out=out / name, render_size=render_size, formats=("glb", "mp4", "png"),
                           texture=True, texture_checkpoint=texture_checkpoint, neutral_texture=skin,
                           progress=progress)
        except AnimateMeError as exc:
            if texture_checkpoint is not None or checkpoint is None:
                raise          # an explicit texture model must work; the shipped models must work together
            skipped = str(exc)
            log(f"  textured demo skipped: {exc}")
        else:
            dt = time.perf_counter() - t1
            tm = res.metadata["texture"]
            rows.append({"expression": expr, "subject": f"builtin:{subject}", "seconds": round(dt, 2),
                         "sampling_seconds": res.metadata["sampling_seconds"], "dir": str(final / name),
                         "texture_sampling_seconds": tm["sampling_seconds"], "textured": True})
            e = _entry(out, name, f"{expr}, textured (built-in subject {subject}, skin {skin}, 1 sample)",
                       f"{sampler}{'-' + str(tsteps) if sampler in FEW_STEP_SAMPLERS else ''} geometry + "
                       f"texture model ({tm['texture_size']}px UV, t_s={tm['branch_step']}), "
                       f"K={frames}, textures sampled in {tm['sampling_seconds']:.1f} s "
                       "(`animateme generate --texture` also writes textured OBJ+MTL+PNG per frame)",
                       res.files, viewer)
            e.update(video=f"{name}/preview_textured.mp4", glb=f"{name}/animation_textured.glb")
            entries.append(e)
            log(f"  {name:<14} {dt:6.1f} s  -> {final / name}")
        if progress:
            progress("demo", n_items, n_items)
    embed = None
    if viewer and entries:
        first = timeline_entry or entries[0]
        embed = first.get("links", {}).get("3D viewer")
    index = write_index(out, entries, title="animateme demo: the shipped model on unseen synthetic faces",
                        subtitle="Each card: the MP4 preview (play / pause / scrub), the strip (neutral, mid, apex, "
                                 "displacement in mm) and its interactive 3D viewer (orbit, zoom, play, scrub; "
                                 "works offline). `animateme view demo_out/<name>` opens one.",
                        embed=embed, embed_title=(timeline_entry or {}).get("title"))
    if npz_for_viewer:   # the viewer's data, not shown by the page
        for d in [r["dir"] for r in rows]:
            p = out / Path(d).name / "animation.npz"   # still in the staging folder
            if p.exists():
                p.unlink()
    total = time.perf_counter() - t0
    return {"out": str(final), "index": str(index), "rows": rows, "seconds": round(total, 1),
            "sampler": sampler, "steps": steps, "texture_skipped": skipped}


def _entry(out: Path, name: str, title: str, details: str, files: dict, viewer: bool) -> dict:
    """An index card for the output folder ``out/name`` (and its viewer page, when asked)."""
    e: dict = {"title": title, "details": details}
    if "mp4" in files:
        e["video"] = f"{name}/{files['mp4'][0]}"
    if "gif" in files:
        e["gif"] = f"{name}/{files['gif'][0]}"
    if "glb" in files:
        e["glb"] = f"{name}/{files['glb'][0]}"
    if "png" in files:
        e["strip"] = f"{name}/{files['png'][0]}"
    if viewer:
        from .export.viewer import build_viewer

        page = build_viewer(out / name)
        e["links"] = {"3D viewer": f"{name}/{page.name}"}
    return e
