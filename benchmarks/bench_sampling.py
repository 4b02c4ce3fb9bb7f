"""Benchmark: samplers x steps on the shipped model, measured in one run.

For K = 40 frames of the ~5,000-vertex synthetic face it prints one table row per sampler spec:
the sequential network calls, the frame-evaluations (batch x calls), the seconds per animation
(median over the items), the specificity (mm, mean vertex distance to the held-out animation
itself: its own neutral, progression and extremeness) and the **paired specificity ratio** to the
reference (default: the paper's DDPM-1000 consistent sampler), i.e. mean specificity of the spec /
mean specificity of the reference on the same held-out animations with the same noise keys
(seed 1000 + item, sample s), and with ``--samples 2`` or more the diversity (mm between two
samples of one condition: a sampler that collapses towards the mean gains specificity and loses
diversity). Then the fastest spec whose specificity is within ``--tolerance`` (default 5%, either
way) of the reference's and, when measured, its diversity within ``--diversity-tolerance`` (10%).

Specs: ``NAME[-STEPS][@BRANCH_STEP]``: ``consistent`` (DDPM, all T steps), ``ddim-25``,
``dpm++2m-15``, ``unipc-10``, ``independent``, ``shared``; ``@400`` sets t_s (default T, as
`animateme generate`). ``--grid ddim,dpm++2m,unipc --steps 10,15,25`` adds every
sampler x steps pair.

    python benchmarks/bench_sampling.py --data data/prepared.npz [--ckpt CKPT] [--items 2] [--samples 1]
        [--reference consistent] [--samplers SPEC,...] [--grid ddim,dpm++2m,unipc] [--steps 10,15,25]
        [--frames-every F] [--threads N] [--json out.json]

The data comes from `animateme data synth` + `animateme data prepare` (the held-out split of the
shipped model's training data). The reference costs T network calls per animation (about a minute
per animation with 2 threads on a 2-core machine); a handful of items gives a noisy ratio (one
sample per animation differs from the ground truth by about as much as two samples differ from
each other), so use --items 12 or more before changing a default on its evidence.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from animateme.threads import early_configure  # noqa: E402

early_configure(sys.argv[1:])  # OpenMP's thread count and wait policy, before torch is imported

import numpy as np  # noqa: E402
import torch  # noqa: E402

from animateme.data.prepare import PreparedDataset  # noqa: E402
from animateme.diffusion import SamplerStats  # noqa: E402
from animateme.diffusion.settings import SamplingSettings  # noqa: E402
from animateme.generation import load_checkpoint  # noqa: E402
from animateme.pipelines import GeometryPipeline  # noqa: E402
from animateme.threads import set_threads  # noqa: E402


def parse_sampler(spec: str) -> tuple[str, int | None, int | None]:
    """'ddim-50' -> (ddim, 50, None); 'dpm++2m-15@400' -> (dpm++2m, 15, 400); 'consistent' -> (consistent, None, None)."""
    spec, _, ts = spec.partition("@")
    branch = int(ts) if ts else None
    name, _, n = spec.rpartition("-") if spec[-1:].isdigit() and "-" in spec else (spec, "", "")
    return name, (int(n) if n else None), branch


def pick_items(ds: PreparedDataset, n: int) -> list[int]:
    """Held-out animations spread over the classes: one per class, round-robin over test subjects."""
    test = np.asarray(ds.test_indices)
    order = sorted(test, key=lambda a: (ds.label[a], ds.subject[a]))
    items = []
    for c in range(len(ds.classes)):
        cand = [a for a in order if ds.label[a] == c]
        if cand:
            items.append(int(cand[len(items) % len(cand)]))
    while len(items) < n and len(items) < len(test):  # more items than classes: the rest in order
        items += [int(a) for a in order if int(a) not in items][: n - len(items)]
    return items[:n]


def measure(model, ds, items, signals, spec: str, samples: int, every: int, time_full: bool) -> dict:
    """Specificity on frames [::every] of each item (the same frames for every spec), and the
    seconds of one full K-frame animation: timed on the first item's full run (``time_full``) or,
    when only the frame subset is run (the expensive reference), scaled by K / len(subset)."""
    name, steps, branch = parse_sampler(spec)
    settings = SamplingSettings(name, steps, branch, temperature=1.0)   # the learned distribution, as DDPM-1000 samples it
    pipe = GeometryPipeline.from_checkpoint(model)
    K = ds.deformations.shape[1]
    frames = np.arange(0, K, every)
    errs, times, divs = [], [], []
    for j, a in enumerate(items):
        st = SamplerStats()
        t0 = time.perf_counter()
        d = pipe(ds.neutral[a], signals[a][frames], samples=samples, seed=1000 + j, settings=settings, stats=st)
        times.append((time.perf_counter() - t0) / samples * K / len(frames))
        errs.append(float(np.linalg.norm(d - ds.deformations[a][frames][None], axis=-1).mean() * 1000.0))
        if samples > 1:  # diversity: mean distance between two samples of the same condition
            divs += [float(np.linalg.norm(d[p] - d[q], axis=-1).mean() * 1000.0)
                     for p in range(samples) for q in range(p + 1, samples)]
    calls = st.network_calls
    extrapolated = every > 1 and not time_full
    if every > 1 and time_full:
        full = SamplerStats()
        t0 = time.perf_counter()
        pipe(ds.neutral[items[0]], signals[items[0]], samples=1, seed=1000, settings=settings, stats=full)
        times = [time.perf_counter() - t0]
        fe = full.frame_evaluations
    else:
        fe = st.frame_evaluations // samples * K // len(frames)
    return {"network_calls": calls, "frame_evaluations": int(fe), "seconds": float(np.median(times)),
            "seconds_extrapolated": extrapolated, "specificity_mm": float(np.mean(errs)), "per_item_mm": errs,
            "diversity_mm": float(np.mean(divs)) if divs else None,
            "items": len(items), "samples": samples, "frames": frames.tolist()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--ckpt", default=None, help="default: the shipped model")
    ap.add_argument("--items", type=int, default=2, help="held-out animations")
    ap.add_argument("--samples", type=int, default=1, help="samples per animation (batched)")
    ap.add_argument("--reference", default="consistent", help="the spec every ratio is paired against")
    ap.add_argument("--samplers", default="", help="more specs, comma-separated")
    ap.add_argument("--grid", default="ddim,dpm++2m,unipc", help="samplers crossed with --steps")
    ap.add_argument("--steps", default="10,15,25")
    ap.add_argument("--tolerance", type=float, default=0.05, help="|paired specificity ratio - 1| allowed")
    ap.add_argument("--diversity-tolerance", type=float, default=0.10,
                    help="|diversity ratio - 1| allowed (with --samples >= 2)")
    ap.add_argument("--frames-every", type=int, default=1,
                    help="specificity on frames 0, F, 2F, ... only (a consistent-noise frame depends only on the "
                         "shared noise, frame 0 and its own signal, so a subset samples those frames exactly as "
                         "the full run does); the reference is then timed on the subset and scaled to K frames")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--reuse", default=None,
                    help="a previous run's --json: take its rows (e.g. the expensive reference) instead of "
                         "measuring them again, when its items, samples and frames match")
    args = ap.parse_args(argv)
    set_threads(args.threads)

    ds = PreparedDataset.load(args.data)
    model = load_checkpoint(args.ckpt)
    items = pick_items(ds, args.items)
    signals = ds.expression_signal("global")
    specs = [args.reference]
    for g in [g.strip() for g in args.grid.split(",") if g.strip()]:
        specs += [f"{g}-{int(n)}" for n in args.steps.split(",") if n.strip()]
    specs += [s.strip() for s in args.samplers.split(",") if s.strip()]
    specs = list(dict.fromkeys(specs))
    K, N = ds.deformations.shape[1:3]
    print(f"model: {model.path or 'shipped'}; K={K}, N={N}, {torch.get_num_threads()} thread(s); {len(items)} held-out "
          f"animation(s) x {args.samples} sample(s), specificity on {len(range(0, K, args.frames_every))} frames each; "
          f"reference {args.reference}")
    rows = {}
    if args.reuse:
        old = json.loads(Path(args.reuse).read_text())
        for spec, r in old["rows"].items():
            if spec in specs and old["items"] == items and r["samples"] == args.samples and \
                    r["frames"] == list(range(0, K, args.frames_every)):
                rows[spec] = r
                print(f"  reused {spec} from {args.reuse}", file=sys.stderr)
    for spec in specs:
        if spec in rows:
            continue
        rows[spec] = measure(model, ds, items, signals, spec, args.samples, args.frames_every,
                             time_full=spec != args.reference or args.frames_every == 1)
        print(f"  measured {spec}", file=sys.stderr, flush=True)
    per_call = [r["seconds"] / r["network_calls"] for r in rows.values() if not r["seconds_extrapolated"]]
    ref = rows[args.reference]
    if ref["seconds_extrapolated"] and per_call:  # calls x the median full-K seconds per call of the others
        ref["seconds"] = ref["network_calls"] * float(np.median(per_call))
    head = (f"{'sampler':<16} {'calls':>6} {'frame-evals':>11} {'s / animation':>14} {'specificity mm':>14} "
            f"{'ratio to ref':>12} {'diversity mm':>12}")
    print(head)
    print("-" * len(head))
    for spec, r in rows.items():
        r["ratio"] = r["specificity_mm"] / ref["specificity_mm"]
        r["speedup"] = ref["seconds"] / r["seconds"]
        div = f"{r['diversity_mm']:>12.4f}" if r["diversity_mm"] is not None else f"{'-':>12}"
        print(f"{spec:<16} {r['network_calls']:>6} {r['frame_evaluations']:>11} {r['seconds']:>13.2f}"
              f"{'*' if r['seconds_extrapolated'] else ' '} {r['specificity_mm']:>14.4f} {r['ratio']:>12.3f} {div}")
    if ref["seconds_extrapolated"]:
        print(f"* {ref['network_calls']} calls x the median seconds per call of the other rows' full {K}-frame runs")
    # "within x% of the reference": both ways (a sampler that pulls samples towards the mean beats
    # the reference's specificity by losing diversity), and the diversity too when measured
    def close(r) -> bool:
        ok = abs(r["ratio"] - 1.0) <= args.tolerance
        if r["diversity_mm"] is not None and ref["diversity_mm"]:
            ok = ok and abs(r["diversity_mm"] / ref["diversity_mm"] - 1.0) <= args.diversity_tolerance
        return ok

    keep = [s for s in rows if close(rows[s])]
    fastest = min(keep, key=lambda s: rows[s]["seconds"])
    r = rows[fastest]
    div = "" if r["diversity_mm"] is None else f", diversity {r['diversity_mm'] / ref['diversity_mm']:.3f}x"
    print(f"fastest within {args.tolerance:.0%} of {args.reference}'s specificity"
          f"{'' if ref['diversity_mm'] is None else f' and {args.diversity_tolerance:.0%} of its diversity'} "
          f"(paired, {len(items)} item(s)): {fastest}, {r['seconds']:.2f} s per {K}-frame animation "
          f"({r['speedup']:.0f}x faster, specificity ratio {r['ratio']:.3f}{div}) on {torch.get_num_threads()} "
          f"thread(s) (target <= 1.0 s on the idle 2-core machine)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"items": items, "threads": torch.get_num_threads(), "rows": rows}, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
