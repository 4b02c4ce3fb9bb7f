"""Benchmark: the branch step t_s of consistent noise sampling vs expression fidelity, in one run.

For every held-out animation picked (every ``--every``-th), draw ``--samples`` animations at each
branch step with DDIM (the held-out animation's own neutral, progression and extremeness as
intensity; the same seeds for every t_s, so the comparison is paired) and print per t_s and
temperature: specificity (mm), the specificity of the sample mean, the apex magnitude relative to
the ground truth's, and the mean vertex acceleration.

    python benchmarks/bench_branch_step.py --data data/prepared.npz [--ckpt CKPT]
        [--branch-steps 900,950,1000] [--temperatures 1,0] [--every 3] [--samples 4] [--steps 25]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from animateme.evaluate import metrics as M
from animateme.data.prepare import PreparedDataset
from animateme.generation import load_checkpoint, sample_deformations


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--ckpt", default=None, help="checkpoint (default: the shipped model)")
    ap.add_argument("--branch-steps", default="900,950,1000")
    ap.add_argument("--temperatures", default="1,0")
    ap.add_argument("--every", type=int, default=3, help="use every n-th held-out animation")
    ap.add_argument("--split", choices=("test", "train"), default="test",
                    help="animations to compare with (train: does the model reproduce its training data?)")
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--steps", type=int, default=25, help="DDIM steps")
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    data = PreparedDataset.load(args.data)
    model = load_checkpoint(args.ckpt, None)
    bss = [int(b) for b in args.branch_steps.split(",")]
    taus = [float(t) for t in args.temperatures.split(",")]
    pool = data.test_indices if args.split == "test" else data.train_indices
    items = [int(a) for a in pool[:: args.every]]
    acc: dict = {}
    t0 = time.perf_counter()
    for a in items:
        gt = data.deformations[a]
        sig = data.signal_for(int(data.label[a]), data.progression[a], float(data.extremeness[a]))
        amp_gt = np.linalg.norm(gt[-1], axis=-1).mean()
        for bs in bss:
            for tau in taus:
                d = sample_deformations(model, data.neutral[a], sig, samples=args.samples if tau > 0 else 1, seed=a,
                                        branch_step=bs, sampler="ddim", steps=args.steps, temperature=tau)
                r = acc.setdefault((bs, tau), {"spec": [], "mean": [], "amp": [], "acc": []})
                r["spec"].append(M.per_frame_error(d, gt).mean())
                r["mean"].append(M.per_frame_error(d.mean(0), gt).mean())
                r["amp"].append(np.linalg.norm(d[:, -1], axis=-1).mean() / amp_gt)
                r["acc"].append(M.mean_acceleration(d))
    gacc = M.mean_acceleration(data.deformations[items])
    print(f"{len(items)} {'held-out' if args.split == 'test' else 'training'} animations, DDIM-{args.steps}, {args.samples} samples, "
          f"{time.perf_counter() - t0:.0f} s; ground-truth acceleration {gacc:.4f} mm/frame^2")
    for (bs, tau), r in sorted(acc.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        print(f"t_s {bs:4d} temperature {tau:g}: specificity {np.mean(r['spec']):.3f} mm, sample mean "
              f"{np.mean(r['mean']):.3f} mm, apex magnitude / GT {np.mean(r['amp']):.3f}, "
              f"acceleration {np.mean(r['acc']):.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
