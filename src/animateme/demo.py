"""`animateme demo`: the first thing a new user runs.

The shipped model animates built-in synthetic subjects (never seen in training) through a handful
of expressions, two samples each, plus one textured animation (the shipped texture model on the
same geometry sampler), and writes every output plus an ``index.html`` that shows them.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence

from .diffusion.samplers import FEW_STEP_SAMPLERS
from .generation import generate, load_checkpoint

DEMO_EXPRESSIONS = ("high_smile", "mouth_open", "eyebrow", "bareteeth", "mouth_side", "lips_up")
DEMO_SAMPLER = "ddim"
DEMO_STEPS = 50
# the textured animation: expression, built-in subject, skin seed of its procedural neutral texture;
# DDIM steps of its geometry and texture sampling (25 keeps the geometry's held-out specificity,
# README "Sampler cost", and halves the texture LDM's time)
DEMO_TEXTURED = ("high_smile", 0, 0)
DEMO_TEXTURED_STEPS = 25


def run_demo(out: str | Path = "demo_out", *, expressions: Sequence[str] = DEMO_EXPRESSIONS, samples: int = 2,
             frames: int = 40, sampler: str = DEMO_SAMPLER, steps: int | None = DEMO_STEPS, seed: int = 0,
             checkpoint=None, device: str | None = None, render_size: int = 224, texture: bool = True,
             texture_checkpoint=None, log: Callable[[str], None] = print,
             progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Generate the demo animations under ``out``; returns a summary dict (paths, timings).

    ``texture``: add one textured animation (:data:`DEMO_TEXTURED`, one sample, DDIM with at most
    :data:`DEMO_TEXTURED_STEPS` steps for geometry and texture) with the texture
    model ``texture_checkpoint`` (default: the shipped one). With a custom geometry ``checkpoint``
    whose topology the texture model does not share it is skipped (the summary says why).
    ``progress(stage, done, total)``: the stage "demo" (animations done) and each animation's
    stages (see :func:`animateme.generation.generate`)."""
    from .export.html import write_index

    out = Path(out)
    t0 = time.perf_counter()
    model = load_checkpoint(checkpoint, device)
    entries, rows = [], []
    n_items = len(expressions) + (1 if texture else 0)
    if progress:
        progress("demo", 0, n_items)
    for i, expr in enumerate(expressions):
        subject = i % 2
        t1 = time.perf_counter()
        res = generate(None, expr, 1.0, frames=frames, samples=samples, seed=seed + i, sampler=sampler,
                       steps=steps if sampler in FEW_STEP_SAMPLERS else None, checkpoint=model, builtin_seed=subject,
                       out=out / expr, render_size=render_size, progress=progress)
        dt = time.perf_counter() - t1
        rows.append({"expression": expr, "subject": f"builtin:{subject}", "seconds": round(dt, 2),
                     "sampling_seconds": res.metadata["sampling_seconds"], "dir": str(out / expr)})
        entries.append({"title": f"{expr} (built-in subject {subject}, {samples} samples)",
                        "video": f"{expr}/preview.mp4", "gif": f"{expr}/preview.gif", "glb": f"{expr}/animation.glb",
                        "details": f"{sampler}{'-' + str(steps) if sampler in FEW_STEP_SAMPLERS else ''}, K={frames}, "
                                   f"sampled in {res.metadata['sampling_seconds']:.1f} s"})
        log(f"  {expr:<14} {dt:6.1f} s  -> {out / expr}")
        if progress:
            progress("demo", i + 1, n_items)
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
                           out=out / name, render_size=render_size, formats=("ply", "glb", "mp4"),
                           texture=True, texture_checkpoint=texture_checkpoint, neutral_texture=skin,
                           progress=progress)
        except AnimateMeError as exc:
            if checkpoint is None and texture_checkpoint is None:
                raise                                   # the shipped models must work together
            skipped = str(exc)
            log(f"  textured demo skipped: {exc}")
        else:
            dt = time.perf_counter() - t1
            tm = res.metadata["texture"]
            rows.append({"expression": expr, "subject": f"builtin:{subject}", "seconds": round(dt, 2),
                         "sampling_seconds": res.metadata["sampling_seconds"], "dir": str(out / name),
                         "texture_sampling_seconds": tm["sampling_seconds"], "textured": True})
            entries.append({"title": f"{expr}, textured (built-in subject {subject}, skin {skin}, 1 sample)",
                            "video": f"{name}/preview_textured.mp4", "glb": f"{name}/animation_textured.glb",
                            "details": f"{sampler}{'-' + str(tsteps) if sampler in FEW_STEP_SAMPLERS else ''} geometry + "
                                       f"texture model ({tm['texture_size']}px UV, t_s={tm['branch_step']}), "
                                       f"K={frames}, textures sampled in {tm['sampling_seconds']:.1f} s; "
                                       f"textured OBJ+MTL+PNG per frame in {name}/textured/"})
            log(f"  {name:<14} {dt:6.1f} s  -> {out / name}")
        if progress:
            progress("demo", n_items, n_items)
    index = write_index(out, entries, title="animateme demo: the shipped model on unseen synthetic faces")
    total = time.perf_counter() - t0
    return {"out": str(out), "index": str(index), "rows": rows, "seconds": round(total, 1),
            "sampler": sampler, "steps": steps, "texture_skipped": skipped}
