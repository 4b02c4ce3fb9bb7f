"""Benchmark: what would a sampler score whose takes were *real* performances? (issue #13)

`bench_generalisation.py` scores a model's takes against per-class mean interpolation. This
script scores, on the same held-out animations and with the same numbers, takes that are the
training performances themselves, brought to the signal a model is given:

- **real takes at the training-mean signal** (``--vary 0``, the default): every training
  performance of the class re-timed to the class's mean progression curve and scaled to its mean
  extremeness (what the training-mean signal pins), so the takes differ only in *where and how*
  each region moves, as a model's takes given that signal can;
- with ``--vary V``: re-timed and scaled to the signal ``generate --vary V`` would give that take
  (the mean plus V x that performance's deviation from it, in timing and amplitude); ``--vary 1``
  keeps every performance as it was, so their mean is exactly the class mean.

These are the takes of a perfectly calibrated face-blind sampler (one that draws from the
training performances' own spread, not a narrower one): their diversity (mean pairwise distance)
against the ground truth's spread around its class mean is what a model's diversity would be if
its takes varied as much as real performances with the same timing and amplitude, and their
per-take error is the temperature-1 specificity that such a model would pay for it. Set beside a
model's rows (same animations, same ratios), it shows whether the model is under-dispersed and
what calibration would cost in the temperature-1 row.

Re-timing: a performance's deformation at progression value q is read off its own frames where
its (running-maximum) progression curve reaches q, interpolating linearly between frames; frames
are then scaled by target / own extremeness. Registration noise in the performances adds to
their pairwise distances (about 0.28 mm on the default data, two 0.2 mm floors); ``--smooth``
filters every animation over time with a 5-frame binomial kernel first (ground truth included).

    python benchmarks/bench_real_takes.py --data data/prepared.npz [--data FOLD2.npz ...] [--vary 0] [--smooth] \\
        [--max-items N] [--items balanced|stride] [--json out.json]
"""
from __future__ import annotations

import argparse
import itertools
import sys

import numpy as np

from animateme.data.prepare import PreparedDataset
from animateme.evaluate.run import bootstrap_ci, paired_ratio
from bench_generalisation import pick_items, spec_mm   # the same specificity and animations as the model's rows


def smooth_frames(d: np.ndarray) -> np.ndarray:
    """5-frame binomial filter over the frames of [K,N,3], ends held."""
    w = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0
    k = d.shape[0]
    pad = np.concatenate([d[:1].repeat(2, 0), d, d[-1:].repeat(2, 0)])
    return sum(w[i] * pad[i:i + k] for i in range(5)).astype(d.dtype)


def retime(d: np.ndarray, own: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``d`` [K,N,3] read where its progression ``own`` [K] reaches each value of ``target`` [K']."""
    k = own.shape[0]
    mono = np.maximum.accumulate(np.asarray(own, np.float64)) + np.arange(k) * 1e-9
    t = np.interp(np.clip(target, mono[0], mono[-1]), mono, np.arange(k, dtype=np.float64))
    i0 = np.clip(np.floor(t).astype(np.int64), 0, k - 2)
    f = (t - i0)[:, None, None]
    return (d[i0] * (1.0 - f) + d[i0 + 1] * f).astype(d.dtype)


def real_takes(ds: PreparedDataset, label: int, vary: float = 0.0, smooth: bool = False) -> np.ndarray:
    """The training performances of class ``label`` brought to the signal of ``generate --vary
    vary`` (0: the class's mean progression and extremeness), [J,K,N,3]."""
    tr = ds.train_indices
    idx = tr[ds.label[tr] == label]
    if len(idx) == 0:
        raise ValueError(f"class {ds.classes[label]!r} has no training animations")
    prog = ds.progression[idx].astype(np.float64)
    ext = ds.extremeness[idx].astype(np.float64)
    pbar, ebar = prog.mean(0), ext.mean()
    out = []
    for j, a in enumerate(idx):
        d = ds.deformations[a]
        d = smooth_frames(d) if smooth else d
        if vary == 1.0:
            out.append(d)
            continue
        target_p = np.clip(pbar + vary * (prog[j] - pbar), 0.0, 1.0)
        target_e = min(ebar * (1.0 + vary * (ext[j] / ebar - 1.0)), ext.max())
        out.append(retime(d, prog[j], target_p) * np.float32(target_e / ext[j]))
    return np.stack(out)


def score(ds: PreparedDataset, items, vary: float = 0.0, smooth: bool = False) -> dict:
    """Per held-out animation: mean interpolation's error (= the ground truth's spread around its
    class mean), the real takes' mean per-take error, the error of their mean, their diversity."""
    rows = {"mean": [], "take": [], "take_mean": [], "div": []}
    cache = {}
    for a in items:
        lab = int(ds.label[a])
        if lab not in cache:
            takes = real_takes(ds, lab, vary, smooth)   # raises for a class without training animations
            tr = ds.train_indices
            cm = ds.deformations[tr[ds.label[tr] == lab]].mean(0)
            cache[lab] = (smooth_frames(cm) if smooth else cm, takes)
        cm, takes = cache[lab]
        gt = smooth_frames(ds.deformations[a]) if smooth else ds.deformations[a]
        rows["mean"].append(spec_mm(cm, gt))
        rows["take"].append(float(np.mean([spec_mm(x, gt) for x in takes])))
        rows["take_mean"].append(spec_mm(takes.mean(0), gt))
        pairs = list(itertools.combinations(range(len(takes)), 2))
        rows["div"].append(float(np.mean([spec_mm(takes[i], takes[j]) for i, j in pairs])) if pairs else 0.0)
    return rows


def summarise(rows: dict, subjects) -> dict:
    out = {"n": len(rows["mean"]), "n_subjects": len(set(subjects))}
    for k, v in rows.items():
        out[k] = [float(np.mean(v))] + (bootstrap_ci(v) or [float("nan")] * 2)
        if k != "mean":
            for g, tag in ((None, ""), (subjects, "@subjects")):
                r = paired_ratio(v, rows["mean"], groups=g)
                out[f"{k}/mean{tag}"] = [r["ratio"], *r["ci95"]] if r else None
    return out


LABELS = {"mean": "per-class mean interpolation = ground truth's spread (mm)",
          "take": "a real take (the temperature-1 row)",
          "take_mean": "mean of the real takes",
          "div": "diversity (mean pairwise distance of the takes)"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, action="append",
                    help="a prepared dataset; give one per fold to pool subject-level cross-validation folds")
    ap.add_argument("--vary", type=float, default=0.0, metavar="V",
                    help="the takes' signal as `generate --vary V` draws it (0: the training-mean signal)")
    ap.add_argument("--smooth", action="store_true", help="filter every animation over time first")
    ap.add_argument("--max-items", type=int, default=None,
                    help="score this many held-out animations per --data, picked as bench_generalisation.py picks them")
    ap.add_argument("--items", choices=("balanced", "stride"), default="balanced",
                    help="how --max-items picks them (bench_generalisation.py's --items): balanced over expressions, "
                         "then subjects; stride: every k-th, as sessions <= 19 did (4 of the 12 expressions)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if not 0.0 <= args.vary <= 1.0:
        ap.error(f"--vary: expected a spread in [0, 1], found {args.vary}")
    rows, subjects, items_of = {}, [], {}
    for path in args.data:
        ds = PreparedDataset.load(path)
        items = np.asarray(ds.test_indices)
        if len(items) == 0:
            ap.error(f"--data: {path} has no held-out animations (prepare it with --test-subjects)")
        items = pick_items(ds, items, args.max_items, args.items)
        names = [str(ds.subjects[int(ds.subject[a])]) for a in items]
        if set(names) & set(subjects):
            ap.error(f"--data: {path} holds out {sorted(set(names) & set(subjects))[0]}, held out by an earlier "
                     "fold too (each subject once)")
        try:
            scored = score(ds, items, args.vary, args.smooth)
        except ValueError as e:
            ap.error(f"--data: {path}: expected training animations of every held-out class, but {e}")
        for k, v in scored.items():
            rows.setdefault(k, []).extend(v)
        subjects += names
        items_of[path] = [int(a) for a in items]
    s = summarise(rows, subjects)
    print(f"held-out subjects ({s['n']} animations of {s['n_subjects']} subjects), takes = every training "
          f"performance of the class at --vary {args.vary:g}{' (smoothed over time)' if args.smooth else ''}; "
          "mm [95%], ratio to mean interpolation [over animations] (over subjects)")
    for k, label in LABELS.items():
        m, lo, hi = s[k]
        r, r3 = s.get(f"{k}/mean"), s.get(f"{k}/mean@subjects")
        rtxt = f"   ×{r[0]:.3f} [{r[1]:.3f}, {r[2]:.3f}]" if r else ""
        rtxt += f" ({r3[1]:.3f}, {r3[2]:.3f})" if r3 else ""
        print(f"  {label:60s} {m:.3f} [{lo:.3f}, {hi:.3f}]{rtxt}")
    if args.json:
        from animateme.utils import write_json_atomic

        write_json_atomic(args.json, {"data": args.data, "vary": args.vary, "smooth": args.smooth,
                                      "summary": s, "rows": rows, "items": items_of,
                                      "subjects": subjects})
    return 0


if __name__ == "__main__":
    sys.exit(main())
