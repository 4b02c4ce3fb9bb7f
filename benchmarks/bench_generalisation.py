"""Benchmark: does a model generalise to unseen faces better than a per-class average? (issue #13)

On the held-out subjects of a prepared dataset, and on the same number of *training* subjects,
compare a checkpoint with per-class mean interpolation, using only what a user has:

- **Ours (training-mean signal)**: per class the training animations' mean progression curve and
  mean extremeness (nothing from the held-out animation), ``--samples`` takes at temperature 1,
  the specificity of their mean, and one take at temperature 0;
- **Ours (own signal)**: the held-out animation's own progression and extremeness (Ours-Varying);
- with ``--vary SPREAD``, **Ours (varied takes)**: every take its own signal as ``generate --vary``
  draws it, the training-mean signal plus SPREAD x a random training performance's deviation from
  it (``--sampled-signal`` = ``--vary 1``: that performance's own progression and extremeness), so
  the takes vary in timing and amplitude as real performances do (the training-mean signal pins
  both);
- **mean interpolation**: the per-class mean training deformation curve;
- **diversity** (mean pairwise distance between the takes) against the ground truth's spread
  around its class mean (the mean interpolation's error on the same animations);
- **shrunk mean interpolation**: the class mean times the factor alpha (0.3-1.0) that scores best
  on the training subjects (leave-one-out). Specificity is a mean *Euclidean* distance, which an
  under-expressed prediction can win when performances spread widely (on the default data 0.6x
  the class mean scores 20% better than the mean itself), so a model must also beat this row, and
  the apex magnitude ratio (generated / ground truth at the last frame) shows under-expression;
- **median interpolation**: per class, frame and vertex the *geometric median* of the training
  deformations, the face-blind constant that the mean Euclidean distance rewards (as the class
  mean is the one squared error rewards): how much of a row's gain over the class mean a guess
  with no model at all gets from the metric;
- **RMS** (root-mean-square vertex distance, mm) of the class mean, the sample mean and the
  τ = 0 take: in squared error the class mean is the best face-blind guess, so a sample mean
  that beats it in specificity but not in RMS gains from calmness, not from knowing more.

Every number is the report's specificity (mean vertex distance over frames and vertices, mm)
with a bootstrap 95% interval over animations; ratios to mean interpolation are paired (same
animations, the interval from the same resamples), and each ratio also gets its interval over
*subjects* (a cluster bootstrap). With three held-out subjects that one is wide, and it should
be: subjects differ far more than animations (on the default data one performs at 0.53x its
class means, another at 1.83x), so which three are held out moves every ratio. The JSON keeps
every animation's numbers and subject; ``benchmarks/bench_crossval.py`` pools the JSONs of
models trained with each subject held out once (subject-level cross-validation).
``benchmarks/bench_real_takes.py`` scores the same animations with the training performances
themselves as takes, brought to the same signal: what a sampler whose takes spread as much as
real performances would score, the reference for the diversity and temperature-1 rows.

    python benchmarks/bench_generalisation.py --data data/prepared.npz --ckpt runs/x/checkpoint.pt \\
        [--samples 4] [--sampler ddim --steps 25 | --sampler dpm++2m-sde --steps 10] [--max-items 36] \\
        [--no-anchor] [--training-subjects first|all] [--items balanced|stride] [--json out.json]

``--training-pairs PLAN --splits training`` scores only the training rows a matched plan assigns to
this fold (``bench_crossval.py --plan-matched``): other folds' held-out animations, seen here in
training, for the held-out / training gap on the same performances.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch

from animateme.data.prepare import PreparedDataset
from animateme.expression import TrainingSignals, dataset_signal
from animateme.evaluate.metrics import diversity, geometric_median
from animateme.evaluate.run import balanced_items, bootstrap_ci, paired_ratio, training_mean_signal
from animateme.generation import load_checkpoint, sample_deformations


def spec_mm(gen: np.ndarray, gt: np.ndarray) -> float:
    """Mean vertex distance (mm) of [K,N,3] or [S,K,N,3] (mean over samples) to ``gt`` [K,N,3]."""
    return float(np.linalg.norm(gen - gt, axis=-1).mean() * 1e3)


def rms_mm(gen: np.ndarray, gt: np.ndarray) -> float:
    """Root-mean-square vertex distance (mm) of [K,N,3] to ``gt`` [K,N,3]."""
    return float(np.sqrt(np.mean(np.sum((gen - gt) ** 2, axis=-1))) * 1e3)


def bootstrap(values) -> tuple[float, float, float]:
    """(mean, 95% interval) over animations, the evaluation report's resampling."""
    lo, hi = bootstrap_ci(values)
    return float(np.mean(values)), lo, hi


def ratio_ci(num, den, groups=None) -> tuple[float, float, float]:
    """Paired ratio of means and its interval, as the report's (over ``groups`` when given)."""
    r = paired_ratio(num, den, groups=groups)
    return r["ratio"], r["ci95"][0], r["ci95"][1]


def training_mean_signals(ds: PreparedDataset, scaling: str = "global") -> np.ndarray:
    """Per class the signal of the training animations' mean progression and mean extremeness
    (the report's "training-mean" row): float32 [C,K,M]."""
    prog, ext = training_mean_signal(ds)
    if scaling != "global":
        ext = np.ones_like(ext)
    c = ds.num_classes
    return np.stack([dataset_signal([k], prog[k][None], [ext[k]], c, "global")[0] for k in range(c)])


def fit_shrinkage(ds: PreparedDataset, grid=np.round(np.arange(0.3, 1.001, 0.05), 2)) -> float:
    """The factor alpha for which alpha x (leave-one-out class mean) scores best on the training
    animations (no held-out data is used)."""
    tr = ds.train_indices
    err = np.zeros(len(grid))
    for a in tr:
        others = tr[(ds.label[tr] == ds.label[a]) & (tr != a)]
        m = ds.deformations[others].mean(0)
        gt = ds.deformations[a]
        err += [spec_mm(g * m, gt) for g in grid]
    return float(grid[int(np.argmin(err))])


def pick_training_items(ds: PreparedDataset, n_subjects: int, which: str = "first") -> np.ndarray:
    """The training animations scored beside the held-out ones: ``which`` = "first" takes every
    animation of the first ``n_subjects`` training subjects (as many subjects as are held out: the
    external evaluation's protocol); "all" takes every training animation, so ``--max-items``
    strides over all training subjects. Pooled over cross-validation folds, "first" scores the same
    few low-numbered subjects in every fold (4 of 12 on the 12-subject folds) while the held-out
    rows cover every subject once, so the held-out / training gap then also compares *subjects*;
    "all" spreads the training rows over every subject (docs/NOTES.md, session 19)."""
    tr = np.asarray(ds.train_indices, dtype=np.int64)
    if which == "all":
        return tr
    if which != "first":
        raise ValueError(f"training subjects: expected 'first' or 'all', found {which!r}")
    subj = sorted({int(ds.subject[a]) for a in tr})[:n_subjects]
    return np.asarray([a for a in tr if int(ds.subject[a]) in subj], dtype=np.int64)


def fold_key(subjects) -> str:
    """A fold's name in a matched plan: its held-out subjects, sorted, comma-joined."""
    return ",".join(sorted(set(map(str, subjects))))


def held_out_subjects(ds: PreparedDataset) -> list[str]:
    return sorted({str(ds.subjects[int(ds.subject[a])]) for a in ds.test_indices})


def matched_training_items(ds: PreparedDataset, plan: dict, source: str = "plan") -> np.ndarray:
    """The training animations that a matched plan (``bench_crossval.py --plan-matched``) assigns
    to this fold: (subject, expression) pairs that another fold held out, each scored here, where
    that subject is a training subject, so that pooled over the folds the training rows are the
    held-out rows' own performances, seen in training (docs/NOTES.md, session 21). Raises
    ValueError naming ``source`` when the plan has no entry for this fold's held-out subjects, or
    names a pair that is not one of its training animations."""
    key = fold_key(held_out_subjects(ds))
    folds = plan.get("folds") if isinstance(plan, dict) else None
    if not isinstance(folds, dict) or key not in folds:
        known = "; ".join(sorted(folds)) if isinstance(folds, dict) else "none"
        raise ValueError(f"{source}: expected an entry for the held-out subjects {key} (the plan has: {known})")
    tr = np.asarray(ds.train_indices, dtype=np.int64)
    where = {(str(ds.subjects[int(ds.subject[a])]), str(ds.classes[int(ds.label[a])])): int(a) for a in tr}
    out = []
    for pair in folds[key]:
        if not (isinstance(pair, (list, tuple)) and len(pair) == 2):
            raise ValueError(f"{source}: expected [subject, expression] pairs, found {pair!r}")
        s, e = map(str, pair)
        if (s, e) not in where:
            raise ValueError(f"{source}: {s} performing {e} is not a training animation of this data "
                             f"(its held-out subjects are {key})")
        out.append(where[(s, e)])
    return np.asarray(out, dtype=np.int64)


def pick_items(ds: PreparedDataset, items, max_items: int | None, how: str = "balanced") -> np.ndarray:
    """The animations scored of ``items``: all of them without ``max_items``; else ``max_items``
    of them, "balanced" over expressions, then subjects (:func:`animateme.evaluate.run.balanced_items`),
    or "stride": every k-th in index order, k = len(items) // max_items, as sessions <= 19 did.
    Ordered subject by subject, expression by expression, the stride picks the same few
    expressions from every subject whenever it divides their number: on 36 held-out animations
    of 3 subjects x 12 expressions, ``--max-items 12`` scored bareteeth, high_smile, mouth_down and
    mouth_open only (docs/NOTES.md, session 20)."""
    items = np.asarray(items, dtype=np.int64)
    if how not in ("balanced", "stride"):
        raise ValueError(f"items: expected 'balanced' or 'stride', found {how!r}")
    if not max_items:
        return items
    if how == "stride":
        step = max(1, len(items) // max_items)
        return items[::step][:max_items]
    return balanced_items(items, ds.label, ds.subject, max_items)


def class_means(ds) -> tuple[np.ndarray, np.ndarray]:
    """Per class the mean and the per-point geometric median of the training animations [C,K,N,3]."""
    tr = ds.train_indices
    means = np.stack([ds.deformations[tr[ds.label[tr] == c]].mean(0) for c in range(ds.num_classes)])
    medians = np.stack([geometric_median(ds.deformations[tr[ds.label[tr] == c]]) for c in range(ds.num_classes)])
    return means, medians


def class_mean_rows(ds, a: int, means, medians) -> dict:
    """The face-blind rows of animation ``a`` (mm): mean interpolation (leave-one-out on a training
    animation), its in-sample twin ``mean_in`` (the class mean of every training animation), the
    shrunk and median rows, their RMS errors and the ground truth's spread around its class mean.

    ``mean_in`` is the in-sample fit that a face-blind model (the default, which sees no identity)
    also makes of its training set. On a training animation its error is exactly (n - 1) / n times
    the leave-one-out one (n training animations of the class: x - mean_in = (n - 1) / n (x -
    mean_loo) at every point), so its held-out / training gap is the leave-one-out gap x n / (n - 1)."""
    gt = ds.deformations[a]
    lab = int(ds.label[a])
    mean, median = means[lab], medians[lab]
    if not ds.is_test[a]:
        tr = ds.train_indices
        others = tr[(ds.label[tr] == lab) & (tr != a)]
        mean = ds.deformations[others].mean(0)
        median = geometric_median(ds.deformations[others])
    return {"mean": spec_mm(mean, gt), "mean_in": spec_mm(means[lab], gt), "median": spec_mm(median, gt),
            "mean_rms": rms_mm(mean, gt), "median_rms": rms_mm(median, gt), "shrunk": spec_mm(ALPHA[0] * mean, gt),
            "gt_spread": spec_mm(mean, gt)}


def evaluate_items(model, ds, items, means, medians, tm_signal, samples, steps, seed, scaling, sampler="ddim",
                   anchor=True, vary=None, varied_only=False, temperature=1.0) -> dict:
    """Every row for ``items``; on a training animation the class mean leaves that animation out
    (leave-one-out), so mean interpolation is not scored on its own input (``class_mean_rows``).
    ``varied_only``: the face-blind rows and the varied takes' (``vary``) only, for ``--extend``.
    ``temperature``: every take's (the "τ = 1" rows', the own-signal and varied takes'); the
    τ = 0 row stays at 0."""
    own = ds.expression_signal(scaling)
    model_rows = () if varied_only else ("tm_t1", "tm_mean", "tm_t0", "own_t1", "own_mean", "div", "apex_t0",
                                         "apex_t1", "tm_mean_rms", "tm_t0_rms")
    rows = {k: [] for k in ("mean", "mean_in", "shrunk", "gt_spread", "median", "mean_rms", "median_rms",
                            *model_rows)}
    if vary is not None:
        rows.update({k: [] for k in ("ts_t1", "ts_mean", "ts_div")})
    tr = ds.train_indices
    for j, a in enumerate(items):
        a = int(a)
        gt = ds.deformations[a]
        lab = int(ds.label[a])
        for k, v in class_mean_rows(ds, a, means, medians).items():
            rows[k].append(v)
        gt_apex = float(np.linalg.norm(gt[-1], axis=-1).mean())
        neu = ds.neutral[a]
        kw = dict(sampler=sampler, steps=steps, seed=seed + a, branch_step=None, anchor=anchor)
        if not varied_only:
            _model_rows(rows, model, neu, gt, gt_apex, tm_signal[lab], own[a], samples, kw, temperature)
        if vary is not None:
            # every take its own signal, as `generate --vary` draws it: the class's mean training
            # performance plus `vary` x a random training performance's deviation from it (1: that
            # performance's own progression and extremeness), so the takes vary in timing and
            # amplitude as real performances do; a training item is left out of its own pool
            bank = TrainingSignals.from_dataset(ds, tr[tr != a], scaling)
            weights = np.eye(ds.num_classes, dtype=np.float32)[lab]
            sig = bank.take_signals(weights, samples, seed + 7919 * a, vary)
            xt = sample_deformations(model, neu, sig, samples=samples, temperature=temperature, **kw)
            rows["ts_t1"].append(float(np.mean([spec_mm(s, gt) for s in xt])))
            rows["ts_mean"].append(spec_mm(xt.mean(0), gt))
            rows["ts_div"].append(diversity(xt))
    return rows


def _model_rows(rows, model, neu, gt, gt_apex, tm_signal, own_signal, samples, kw, temperature=1.0) -> None:
    """The training-mean-signal and own-signal rows of one animation, appended to ``rows`` (the
    takes at ``temperature``, the τ = 0 take at 0)."""
    x = sample_deformations(model, neu, tm_signal, samples=samples, temperature=temperature, **kw)
    rows["tm_t1"].append(float(np.mean([spec_mm(s, gt) for s in x])))
    rows["tm_mean"].append(spec_mm(x.mean(0), gt))
    rows["tm_mean_rms"].append(rms_mm(x.mean(0), gt))
    rows["div"].append(diversity(x))
    x0 = sample_deformations(model, neu, tm_signal, samples=1, temperature=0.0, **kw)
    rows["tm_t0"].append(spec_mm(x0[0], gt))
    rows["tm_t0_rms"].append(rms_mm(x0[0], gt))
    rows["apex_t0"].append(float(np.linalg.norm(x0[0, -1], axis=-1).mean()) / max(gt_apex, 1e-12))
    rows["apex_t1"].append(float(np.linalg.norm(x[:, -1], axis=-1).mean()) / max(gt_apex, 1e-12))
    xo = sample_deformations(model, neu, own_signal, samples=samples, temperature=temperature, **kw)
    rows["own_t1"].append(float(np.mean([spec_mm(s, gt) for s in xo])))
    rows["own_mean"].append(spec_mm(xo.mean(0), gt))


RATIOS = {**{k: "mean" for k in ("shrunk", "median", "tm_t1", "tm_mean", "tm_t0", "own_t1", "own_mean", "ts_t1",
                                  "ts_mean")},
          **{k: "mean_rms" for k in ("median_rms", "tm_mean_rms", "tm_t0_rms")}}


def summarise(rows: dict, groups=None) -> dict:
    """Means with bootstrap intervals over animations, paired ratios to mean interpolation; with
    ``groups`` (the subject of each animation) also the ratios' intervals over *subjects*
    (``"<key>/mean@subjects"``, a cluster bootstrap): the animations of one subject are not
    independent, and the subject is the unit a model has to generalise to."""
    out = {k: bootstrap(v) for k, v in rows.items()}
    ratios = {k: ref for k, ref in RATIOS.items() if k in rows}
    divs = [d for d in ("div", "ts_div") if d in rows]
    for k, ref in ratios.items():
        out[f"{k}/mean"] = ratio_ci(rows[k], rows[ref])
    for k in ("tm_t1", "tm_mean", "tm_t0"):
        if k in rows:
            out[f"{k}/shrunk"] = ratio_ci(rows[k], rows["shrunk"])
    for d in divs:
        out[f"{d}/gt_spread"] = ratio_ci(rows[d], rows["gt_spread"])
    if groups is not None and len(set(groups)) >= 2:
        for k, ref in ratios.items():
            out[f"{k}/mean@subjects"] = ratio_ci(rows[k], rows[ref], groups)
        for d in divs:
            out[f"{d}/gt_spread@subjects"] = ratio_ci(rows[d], rows["gt_spread"], groups)
    out["n"] = len(rows["mean"])
    out["n_subjects"] = len(set(groups)) if groups is not None else None
    return out


ALPHA = [1.0]   # the shrinkage of the "shrunk" row, fitted in main()

LABELS = {"mean": "per-class mean interpolation (leave-one-out on training subjects)",
          "mean_in": "per-class mean interpolation, in-sample (the training mean)",
          "shrunk": "shrunk mean interpolation (alpha fitted on training subjects)",
          "median": "median interpolation (per-point geometric median of the training animations)", "tm_t1": "Ours (training-mean signal), τ = 1",
          "tm_mean": "Ours (training-mean signal), mean of the takes", "tm_t0": "Ours (training-mean signal), τ = 0",
          "own_t1": "Ours (own signal = Ours-Varying), τ = 1", "own_mean": "Ours (own signal), mean of the takes",
          "div": "diversity (mean pairwise distance of the takes)",
          "gt_spread": "ground truth's spread around its class mean",
          "apex_t0": "apex magnitude / ground truth, τ = 0 (ratio, not mm)",
          "apex_t1": "apex magnitude / ground truth, τ = 1 (ratio, not mm)",
          "mean_rms": "RMS: per-class mean interpolation", "median_rms": "RMS: median interpolation",
          "tm_mean_rms": "RMS: Ours (training-mean signal), mean of the takes",
          "tm_t0_rms": "RMS: Ours (training-mean signal), τ = 0",
          "ts_t1": "Ours (varied takes, --vary), τ = 1", "ts_mean": "Ours (varied takes), mean of the takes",
          "ts_div": "diversity of the varied takes"}


def _sampler_name(args) -> str:
    """How a run's JSON names its sampler (compared by ``--extend`` and ``bench_crossval.py``; a
    temperature other than 1 is part of it)."""
    temp = "" if args.temperature == 1.0 else f", temperature {args.temperature:g}"
    return f"{args.sampler}-{args.steps}, t_s = T{temp}"


def _load_extended(ap, args) -> dict:
    """The earlier run that ``--extend`` adds the varied takes to, checked against this run's
    settings (one line and exit 2 on a mismatch, before any scoring)."""
    if args.vary is None:
        ap.error("--extend: expected --vary SPREAD too (the varied takes are what it adds)")
    if args.training_pairs:
        ap.error("--extend: expected no --training-pairs (it keeps the earlier run's animations)")
    try:
        old = json.loads(open(args.extend).read())
    except (OSError, ValueError) as e:
        ap.error(f"--extend {args.extend}: expected a bench_generalisation.py --json output ({e})")
    splits = ("held-out subjects", "training subjects")
    if not isinstance(old, dict) or not all(isinstance(old.get(k), dict) and "rows" in old[k] and "items" in old[k]
                                            and "subjects" in old[k] for k in splits):
        ap.error(f"--extend {args.extend}: expected a bench_generalisation.py --json output with both splits' "
                 "rows, animations and subjects")
    if old.get("vary") is not None:
        ap.error(f"--extend {args.extend}: it has varied takes already (--vary {old['vary']})")
    mine = {"samples": args.samples, "sampler": _sampler_name(args), "anchor": not args.no_anchor}
    theirs = {k: old.get(k) for k in mine}
    if mine != theirs or old.get("seed", args.seed) != args.seed:
        ap.error(f"--extend {args.extend}: it was scored with {theirs} (seed {old.get('seed', '?')}), this run "
                 f"with {mine} (seed {args.seed})")
    return old


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--sampler", default="ddim",
                    help="ddim (the external evaluation's, with --steps 25) or any of animateme's samplers, "
                         "e.g. dpm++2m-sde (generate's default, with --steps 10); t_s = T")
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--no-anchor", action="store_true",
                    help="the raw sampler output, without the neutral anchor (the sessions 4-9 numbers)")
    ap.add_argument("--max-items", type=int, default=None, help="at most this many animations per split")
    ap.add_argument("--vary", type=float, default=None, metavar="SPREAD",
                    help="also score takes varied as `generate --vary SPREAD` varies them (the training-mean "
                         "signal plus SPREAD x a random training performance's deviation from it; 1 = that "
                         "performance's own progression and extremeness)")
    ap.add_argument("--sampled-signal", action="store_true", help="the same as --vary 1")
    ap.add_argument("--training-subjects", choices=("first", "all"), default="first",
                    help="which training animations are scored: those of the first N training subjects (N = "
                         "the number held out, the external evaluation's protocol; the default) or all, with "
                         "--max-items striding over every training subject")
    ap.add_argument("--items", choices=("balanced", "stride"), default="balanced",
                    help="how --max-items picks the animations of each split: spread over expressions, then "
                         "subjects (the default since session 20), or every k-th in index order (sessions <= 19; "
                         "on 3 subjects x 12 expressions every third is 4 expressions, the same for every subject)")
    ap.add_argument("--training-pairs", default=None, metavar="PLAN_JSON",
                    help="score as training rows exactly the (subject, expression) pairs that this plan "
                         "(bench_crossval.py --plan-matched) assigns to this fold: the other folds' held-out "
                         "animations, seen here in training (the matched held-out / training gap)")
    ap.add_argument("--splits", choices=("both", "held-out", "training"), default="both",
                    help="score both splits (the default), only the held-out rows (with --extend) or only the "
                         "training rows (with --training-pairs, beside held-out rows already scored)")
    ap.add_argument("--extend", default=None, metavar="JSON",
                    help="keep every row of this earlier --json run (the same checkpoint, data and settings) and "
                         "score only the varied takes of --vary beside them, on the same animations")
    ap.add_argument("--temperature", type=float, default=1.0,
                    help="the takes' sampling temperature (`generate --temperature`; the τ = 1 rows, the "
                         "own-signal and varied takes; the τ = 0 row stays at 0), in (0, 2]; default 1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.sampled_signal:
        args.vary = 1.0 if args.vary is None else args.vary
    if not 0.0 < args.temperature <= 2.0:
        ap.error(f"--temperature: expected a value in (0, 2], found {args.temperature}")
    if args.vary is not None and not 0.0 <= args.vary <= 1.0:
        ap.error(f"--vary: expected a spread in [0, 1], found {args.vary}")
    if args.splits == "training" and not args.training_pairs:
        ap.error("--splits training: expected --training-pairs PLAN_JSON too (the held-out rows come from "
                 "the folds' own runs)")
    if args.splits == "held-out" and not args.extend:
        ap.error("--splits held-out: expected --extend JSON too (its training rows are kept)")
    plan = None
    if args.training_pairs:
        try:
            plan = json.loads(open(args.training_pairs).read())
        except (OSError, ValueError) as e:
            ap.error(f"--training-pairs {args.training_pairs}: expected a bench_crossval.py --plan-matched JSON ({e})")
    old = _load_extended(ap, args) if args.extend else None
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    ds = PreparedDataset.load(args.data)
    if plan is not None:
        try:
            matched = matched_training_items(ds, plan, f"--training-pairs {args.training_pairs}")
        except ValueError as e:
            ap.error(str(e))
    model = load_checkpoint(args.ckpt)
    scaling = getattr(model, "train_config", {}).get("scaling", "global") if isinstance(
        getattr(model, "train_config", None), dict) else "global"
    means, medians = class_means(ds)
    tm = training_mean_signals(ds, scaling)
    ALPHA[0] = fit_shrinkage(ds)
    print(f"shrinkage of the class mean fitted on the training subjects (leave-one-out): alpha = {ALPHA[0]:.2f}")
    if args.temperature != 1.0:
        print(f"every take at temperature {args.temperature:g} (the rows named τ = 1 below; τ = 0 stays 0)")
    held_out = held_out_subjects(ds)
    splits = {"held-out subjects": np.asarray(ds.test_indices), "training subjects": pick_training_items(ds, len(held_out), args.training_subjects)}
    if plan is not None:
        splits["training subjects"] = matched
    for name in list(splits):
        if old is not None:                                   # the earlier run's animations, as they were
            splits[name] = np.asarray(old[name]["items"], dtype=np.int64)
        elif not (plan is not None and name == "training subjects"):   # a plan's pairs are scored as given
            splits[name] = pick_items(ds, splits[name], args.max_items, args.items)
    if args.splits != "both":
        del splits["held-out subjects" if args.splits == "training" else "training subjects"]
    result = {"data": args.data, "ckpt": args.ckpt, "samples": args.samples, "sampler": _sampler_name(args),
              "anchor": not args.no_anchor, "vary": args.vary, "seed": args.seed, "temperature": args.temperature,
              "training_subjects": "matched" if plan is not None else args.training_subjects,
              "items": args.items, "held_out": held_out}
    if old is not None:
        result = {**old, "vary": args.vary, "seed": args.seed, "held_out": held_out, "extended_from": args.extend}
    for name, items in splits.items():
        subjects = [str(ds.subjects[int(ds.subject[a])]) for a in items if 0 <= a < len(ds.label)]
        if old is not None and (len(items) == 0 or subjects != old[name]["subjects"]):
            ap.error(f"--extend {args.extend}: its {name} animations are not this data's (expected the --data it scored)")
        rows = evaluate_items(model, ds, items, means, medians, tm, args.samples, args.steps, args.seed, scaling,
                              args.sampler, anchor=not args.no_anchor, vary=args.vary, varied_only=old is not None,
                              temperature=args.temperature)
        if old is not None:
            if not np.allclose(rows["mean"], old[name]["rows"]["mean"], rtol=1e-5, atol=1e-6):
                ap.error(f"--extend {args.extend}: its mean-interpolation rows differ from this data's (expected "
                         "the --data it scored)")
            rows = {**old[name]["rows"], **{k: v for k, v in rows.items() if k.startswith("ts_")}}
        result[name] = {"summary": summarise(rows, subjects), "rows": rows, "items": [int(a) for a in items],
                        "subjects": subjects, "expressions": [str(ds.classes[int(ds.label[a])]) for a in items]}
        s = result[name]["summary"]
        print(f"\n{name} ({s['n']} animations of {s['n_subjects']} subjects and "
              f"{len(set(result[name]['expressions']))} expressions; mm, bootstrap 95% interval; ratio to "
              "mean interpolation, paired, its interval over animations and (in brackets) over subjects)")
        for k, label in LABELS.items():
            if k not in s:
                continue
            m, lo, hi = s[k]
            r = s.get(f"{k}/mean")
            rtxt = f"   ×{r[0]:.3f} [{r[1]:.3f}, {r[2]:.3f}]" if r else ""
            r3 = s.get(f"{k}/mean@subjects")
            rtxt += f" (subjects [{r3[1]:.3f}, {r3[2]:.3f}])" if r3 else ""
            r2 = s.get(f"{k}/shrunk")
            rtxt += f"   vs shrunk ×{r2[0]:.3f} [{r2[1]:.3f}, {r2[2]:.3f}]" if r2 else ""
            print(f"  {label:52s} {m:.3f} [{lo:.3f}, {hi:.3f}]{rtxt}")
        for d, label in (("div", "diversity / ground-truth spread"), ("ts_div", "… of the varied takes")):
            if f"{d}/gt_spread" not in s:
                continue
            r, r3 = s[f"{d}/gt_spread"], s.get(f"{d}/gt_spread@subjects")
            print(f"  {label:52s} {r[0]:.3f} [{r[1]:.3f}, {r[2]:.3f}]"
                  + (f" (subjects [{r3[1]:.3f}, {r3[2]:.3f}])" if r3 else ""))
    if "held-out subjects" in result and "training subjects" in result:
        _print_gap(result)
    print(f"time {time.perf_counter() - t0:.0f} s")
    if args.json:
        from animateme.utils import write_json_atomic

        write_json_atomic(args.json, result)
    return 0


def _print_gap(result: dict) -> None:
    """The held-out / training-subject ratios of a run that scored both splits, into ``result["gap"]``."""
    h, t = result["held-out subjects"]["summary"], result["training subjects"]["summary"]
    gap = h["tm_t0"][0] / t["tm_t0"][0]
    gap_mean = h["mean"][0] / t["mean"][0]
    gap_in = h["mean_in"][0] / t["mean_in"][0]
    result["gap"] = {"ours_t0": gap, "mean_interp": gap_mean, "mean_interp_in_sample": gap_in}
    print(f"\nheld-out / training-subject specificity: Ours (training-mean, τ = 0) {gap:.3f}; mean interpolation "
          f"{gap_mean:.3f} (leave-one-out on training subjects), {gap_in:.3f} (in-sample, as a face-blind model "
          "fits its training set)")


if __name__ == "__main__":
    sys.exit(main())
