"""`animateme demo`: the first thing a new user runs.

The shipped model animates built-in synthetic subjects (never seen in training) through a handful
of expressions, two samples each, and writes every output plus an ``index.html`` that shows them.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence

from .generate import generate, load_checkpoint

DEMO_EXPRESSIONS = ("high_smile", "mouth_open", "eyebrow", "bareteeth", "mouth_side", "lips_up")
DEMO_SAMPLER = "ddim"
DEMO_STEPS = 50


def run_demo(out: str | Path = "demo_out", *, expressions: Sequence[str] = DEMO_EXPRESSIONS, samples: int = 2,
             frames: int = 40, sampler: str = DEMO_SAMPLER, steps: int | None = DEMO_STEPS, seed: int = 0,
             checkpoint=None, device: str | None = None, render_size: int = 224,
             log: Callable[[str], None] = print) -> dict:
    """Generate the demo animations under ``out``; returns a summary dict (paths, timings)."""
    from .export.html import write_index

    out = Path(out)
    t0 = time.perf_counter()
    model = load_checkpoint(checkpoint, device)
    entries, rows = [], []
    for i, expr in enumerate(expressions):
        subject = i % 2
        t1 = time.perf_counter()
        res = generate(None, expr, 1.0, frames=frames, samples=samples, seed=seed + i, sampler=sampler,
                       steps=steps if sampler == "ddim" else None, checkpoint=model, builtin_seed=subject,
                       out=out / expr, render_size=render_size)
        dt = time.perf_counter() - t1
        rows.append({"expression": expr, "subject": f"builtin:{subject}", "seconds": round(dt, 2),
                     "sampling_seconds": res.metadata["sampling_seconds"], "dir": str(out / expr)})
        entries.append({"title": f"{expr} (built-in subject {subject}, {samples} samples)",
                        "video": f"{expr}/preview.mp4", "gif": f"{expr}/preview.gif", "glb": f"{expr}/animation.glb",
                        "details": f"{sampler}{'-' + str(steps) if sampler == 'ddim' else ''}, K={frames}, "
                                   f"sampled in {res.metadata['sampling_seconds']:.1f} s"})
        log(f"  {expr:<14} {dt:6.1f} s  -> {out / expr}")
    index = write_index(out, entries, title="animateme demo: the shipped model on unseen synthetic faces")
    total = time.perf_counter() - t0
    return {"out": str(out), "index": str(index), "rows": rows, "seconds": round(total, 1),
            "sampler": sampler, "steps": steps}
