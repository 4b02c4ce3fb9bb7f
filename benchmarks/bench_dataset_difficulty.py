"""Benchmark: can the built-in benchmark tell methods apart? (issue #13 targets)

On a prepared dataset's held-out subjects it prints, with bootstrap 95% intervals over animations:

- the ground-truth accuracy of the project's PCA+LSTM classifier (target 75-95%: the classes
  are separable but performances lean and overlap, as in real captures);
- per-class mean interpolation's specificity, and its leave-one-out value on training subjects;
- with ``--floor MM`` (from ``bench_noise_floor.py``), its ratio to the noise floor (target >= 3).

    python benchmarks/bench_dataset_difficulty.py --data data/prepared.npz [--floor 0.203]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from animateme.data.prepare import PreparedDataset
from animateme.evaluate.classifier import ClassifierConfig, train_classifier
from animateme.evaluate.run import bootstrap_ci


def boot(v):
    """(mean, 95% interval) with the evaluation report's bootstrap."""
    lo, hi = bootstrap_ci(v)
    return float(np.mean(v)), lo, hi


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--floor", type=float, default=None, help="noise floor (mm) from bench_noise_floor.py")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    ds = PreparedDataset.load(args.data)
    te, tr = ds.test_indices, ds.train_indices
    d = ds.deformations

    def spec(a, b):
        return float(np.linalg.norm(a - b, axis=-1).mean() * 1e3)

    means = {c: d[tr[ds.label[tr] == c]].mean(0) for c in range(ds.num_classes)}
    held = [spec(means[int(ds.label[a])], d[a]) for a in te]
    loo = []
    for a in tr:
        same = tr[(ds.label[tr] == ds.label[a]) & (tr != a)]
        loo.append(spec(d[same].mean(0), d[a]))
    m, lo, hi = boot(held)
    print(f"mean interpolation, held-out subjects: {m:.3f} mm [{lo:.3f}, {hi:.3f}] ({len(te)} animations)")
    m2, lo2, hi2 = boot(loo)
    print(f"mean interpolation, training subjects (leave-one-out): {m2:.3f} mm [{lo2:.3f}, {hi2:.3f}]")
    if args.floor:
        print(f"mean interpolation / noise floor: {m / args.floor:.2f} (target >= 3)")
    t0 = time.perf_counter()
    clf = train_classifier(d, ds.label, tr, ds.classes, ClassifierConfig(seed=0))
    pred, _ = clf.predict(d[te])
    ok = (pred == ds.label[te]).astype(float) * 100
    a, alo, ahi = boot(ok)
    print(f"ground-truth accuracy of the classifier on held-out subjects: {a:.1f}% [{alo:.1f}, {ahi:.1f}] "
          f"(target 75-95%; classifier trained in {time.perf_counter() - t0:.0f} s)")
    for c in range(ds.num_classes):
        rows = te[ds.label[te] == c]
        wrong = [ds.classes[p] for p, r in zip(pred, te) if r in rows and p != c]
        if wrong:
            print(f"  {ds.classes[c]} taken for {', '.join(wrong)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
