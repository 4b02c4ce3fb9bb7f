"""Benchmark: samplers on the shipped model, measured in one run.

For K = 40 frames of the ~5,000-vertex synthetic face it prints, per sampler, the sequential
network calls, the frame-evaluations (batch x steps), the wall time of one animation, and the
specificity (mm) against held-out ground truth (the held-out animation's own neutral,
progression and extremeness; the same items and seeds for every sampler, so the comparison is
paired). Then the ratios the issue asks for:

- consistent vs batched independent wall time (target >= 2.2x faster),
- ddim-50 vs consistent wall time (target >= 10x faster) with specificity within 10%,
- the fastest sampler that keeps the specificity within 10%: one animation in < 2 s.

    python benchmarks/bench_sampling.py --data data/prepared.npz [--ckpt CKPT] [--items 4]
        [--samplers independent,consistent,ddim-100,ddim-50,ddim-25] [--threads 2]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from animateme.data.prepare import PreparedDataset
from animateme.diffusion import SamplerStats
from animateme.generation import load_checkpoint, sample_deformations


def parse_sampler(spec: str) -> tuple[str, int | None, int | None]:
    """'ddim-50' -> (ddim, 50, None); 'consistent@400' -> (consistent, None, 400)."""
    spec, _, ts = spec.partition("@")
    branch = int(ts) if ts else None
    if spec.startswith("ddim"):
        _, _, n = spec.partition("-")
        return "ddim", int(n or 50), branch
    return spec, None, branch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--ckpt", default=None, help="default: the shipped model")
    ap.add_argument("--items", type=int, default=4, help="held-out animations for specificity")
    ap.add_argument("--samplers", default="independent,consistent,consistent@400,ddim-100,ddim-50,ddim-25,ddim-50@400",
                    help="NAME[-STEPS][@BRANCH_STEP]; the default branch step is generate's (900)")
    ap.add_argument("--spec-samplers", default=None,
                    help="samplers whose specificity is measured on all items (default: all); others on 1 item")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    ds = PreparedDataset.load(args.data)
    model = load_checkpoint(args.ckpt)
    test = np.asarray(ds.test_indices)
    # spread the items over classes: one per class, round-robin over test subjects
    order = sorted(test, key=lambda a: (ds.label[a], ds.subject[a]))
    items = []
    for c in range(len(ds.classes)):
        cand = [a for a in order if ds.label[a] == c]
        if cand:
            items.append(cand[len(items) % len(cand)])
    items = items[: args.items]
    signals = ds.expression_signal("global")
    samplers = [s.strip() for s in args.samplers.split(",") if s.strip()]
    spec_set = set(samplers if args.spec_samplers is None else args.spec_samplers.split(","))
    K = ds.deformations.shape[1]
    print(f"model: {model.path or 'shipped'}; K={K}, N={ds.deformations.shape[2]}, threads {torch.get_num_threads()}, "
          f"{len(items)} held-out items")
    rows = {}
    for spec in samplers:
        name, steps, branch = parse_sampler(spec)
        kw = {} if branch is None else {"branch_step": branch}
        errs, times = [], []
        use = items if spec in spec_set else items[:1]
        for j, a in enumerate(use):
            st = SamplerStats()
            t0 = time.perf_counter()
            d = sample_deformations(model, ds.neutral[a], signals[a], samples=1, seed=1000 + j, sampler=name,
                                    steps=steps, stats=st, **kw)
            times.append(time.perf_counter() - t0)
            err = np.linalg.norm(d[0] - ds.deformations[a], axis=-1).mean() * 1000.0
            errs.append(float(err))
        rows[spec] = {"network_calls": st.network_calls, "frame_evaluations": st.frame_evaluations,
                      "seconds": float(np.median(times)), "specificity_mm": float(np.mean(errs)),
                      "items": len(use), "specificity_per_item_mm": errs, "branch_step": branch}
        r = rows[spec]
        print(f"{spec:<12} calls {r['network_calls']:>6}  frame-evals {r['frame_evaluations']:>6}  "
              f"time {r['seconds']:8.2f} s  specificity {r['specificity_mm']:.3f} mm ({r['items']} items)")

    def ratio(a, b):
        return rows[a]["seconds"] / rows[b]["seconds"] if a in rows and b in rows else float("nan")

    def paired(a, b):
        """specificity of a / b on the items both measured (the first item is always shared)."""
        ea, eb = rows[a]["specificity_per_item_mm"], rows[b]["specificity_per_item_mm"]
        m = min(len(ea), len(eb))
        return float(np.mean(ea[:m]) / np.mean(eb[:m])), m

    # compare every sampler with the consistent sampler at the same branch step
    for ref in [s for s in rows if s.startswith("consistent")]:
        rb = rows[ref]["branch_step"]
        tag = f"t_s = {rb if rb is not None else 'default'}"
        if "independent" in rows:
            print(f"[{tag}] {ref}: {ratio('independent', ref):.2f}x faster than batched independent "
                  f"({rows['independent']['frame_evaluations'] / rows[ref]['frame_evaluations']:.2f}x fewer "
                  "frame-evaluations; target >= 2.2x at the paper's t_s = 400)")
        same = [s for s in rows if s.startswith("ddim") and rows[s]["branch_step"] == rb]
        for spec in same:
            rel, m = paired(spec, ref)
            print(f"[{tag}] {spec}: {ratio(ref, spec):.1f}x faster than {ref}, specificity {rel:.3f}x of its "
                  f"(paired on {m} item{'s' if m > 1 else ''}; target >= 10x at ddim-50, within 1.10x)")
        keep = [s for s in same + [ref] if paired(s, ref)[0] <= 1.10]
        fastest = min(keep, key=lambda s: rows[s]["seconds"])
        print(f"[{tag}] fastest sampler within 10% of {ref}'s specificity: {fastest}, "
              f"{rows[fastest]['seconds']:.2f} s per {K}-frame animation on {torch.get_num_threads()} thread(s) "
              "(target < 2 s on 2 cores)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
