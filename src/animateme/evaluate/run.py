"""The evaluation protocol (paper §4.1.3 and beyond) over any set of :class:`Method`.

For every test animation a (a test subject performing one expression) each method generates S
animations (``samples`` for stochastic methods, 1 for deterministic ones) from the test subject's
neutral, the expression label and the held-out animation's progression curve (intensity 1, or the
held-out animation's own extremeness for "varying"). Then:

- accuracy (%) + confusion matrix of the expression classifier on all generated animations
  (target = the requested label); the "GT" row classifies the held-out ground truth;
- specificity: per generated animation the mean (over frames and vertices) Euclidean distance to
  the ground truth, mm; mean ± std over all generated animations; also the per-frame curve, the
  best-of-S mean and the final-frame per-vertex error (heat maps);
- diversity: mean pairwise distance between the S samples of one item, mm (stochastic only);
- smoothness: mean vertex acceleration (mm/frame²) and its ratio to the ground truth's;
- Fréchet distance between the classifier's LSTM features of generated and held-out animations;
- seconds per generated animation;
- bootstrap 95% intervals over test animations for every specificity and accuracy, and paired
  ratios to per-class mean interpolation (same animations, same resamples), so a tie reads as a
  tie; the ground truth's spread around its class's training mean, beside each row's diversity.
"""
from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np

from ..errors import AnimateMeError
from . import metrics as M
from ..data.prepare import PreparedDataset, as_dataset
from ..expression import TrainingSignals
from .methods import Method

__all__ = ["run_evaluation", "heatmap_items", "balanced_items"]

PAPER_COMA = {  # Table 1 of the paper (CoMA): accuracy %, specificity mm
    "GT": (77.77, 0.0), "MO3DGAN": (67.22, 2.18), "LSTM": (45.12, 3.2), "Ours-Extreme": (75.94, 1.78),
    "Ours-Local": (72.88, 1.74), "Ours-Varying": (78.90, 1.61),
}


def balanced_items(items, labels, subjects, n: int | None) -> np.ndarray:
    """``n`` of ``items`` (animation indices) spread as evenly as they allow over expressions
    first, then subjects: each pick is the earliest remaining item whose expression, then whose
    subject, has been picked least so far. Returned in their original order; all of them when
    ``n`` is None or at least their number. ``labels`` / ``subjects``: per animation (indexed by
    the items).

    A plain stride over items ordered subject by subject, expression by expression picks the same
    expressions from every subject whenever the stride divides the number of expressions: every
    third of 3 subjects x 12 expressions is 4 expressions 4 times (docs/NOTES.md, session 20). Here
    12 of them are all 12 expressions once, 4 per subject."""
    items = np.asarray(items, dtype=np.int64)
    if n is None or int(n) >= items.size:
        return items
    if int(n) < 1:
        raise AnimateMeError(f"n: expected >= 1 items, found {n}")
    lab = np.asarray(labels)[items]
    sub = np.asarray(subjects)[items]
    by_class: dict = {}
    by_subject: dict = {}
    free = np.ones(items.size, dtype=bool)
    for _ in range(int(n)):
        cand = np.flatnonzero(free)
        key = [(by_class.get(lab[i], 0), by_subject.get(sub[i], 0), i) for i in cand]
        i = min(key)[2]
        free[i] = False
        by_class[lab[i]] = by_class.get(lab[i], 0) + 1
        by_subject[sub[i]] = by_subject.get(sub[i], 0) + 1
    return items[~free]


def heatmap_items(data: PreparedDataset, test: np.ndarray, count: int = 3) -> list[int]:
    """Up to ``count`` test animations of distinct classes (first of each class, in class order)."""
    out, seen = [], set()
    for a in sorted(test.tolist(), key=lambda i: (data.label[i], i)):
        if data.label[a] not in seen:
            out.append(int(a)); seen.add(int(data.label[a]))
        if len(out) >= count:
            break
    return out


BOOTSTRAP = 2000


def _resample(size: int, n: int, seed: int, groups=None) -> np.ndarray | None:
    """``n`` bootstrap resamples as a weight matrix float64 [n, size] (item i weighs as often as
    it was drawn), or None for fewer than 2 items or groups. With ``groups`` (one label per item)
    whole groups are drawn with replacement (a cluster bootstrap: every item of a drawn group, as
    often as the group was drawn), so items that are not independent (the animations of one
    subject) do not narrow the interval; without, every item is its own group."""
    if groups is None:
        gid = np.arange(size)
    else:
        g = np.asarray(groups)
        if g.shape != (size,):
            raise ValueError(f"groups: expected one label per item ({size}), found shape {list(g.shape)}")
        gid = np.unique(g, return_inverse=True)[1].reshape(-1)
    ng = int(gid.max()) + 1 if size else 0
    if size < 2 or ng < 2:
        return None
    counts = np.zeros((n, ng))
    np.add.at(counts, (np.arange(n)[:, None], np.random.default_rng(seed).integers(0, ng, size=(n, ng))), 1.0)
    return counts[:, gid]


def bootstrap_ci(values, n: int = BOOTSTRAP, seed: int = 0, groups=None) -> list[float] | None:
    """95% percentile interval of the mean of ``values`` over ``n`` resamples (None for < 2 items,
    or < 2 groups). ``groups``: resample whole groups (e.g. subjects) instead of items."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    w = _resample(v.size, n, seed, groups)
    if w is None:
        return None
    m = (w @ v) / w.sum(1)
    return [float(np.percentile(m, 2.5)), float(np.percentile(m, 97.5))]


def paired_ratio(num, den, n: int = BOOTSTRAP, seed: int = 0, groups=None) -> dict | None:
    """mean(num) / mean(den) over the same items, with its paired bootstrap 95% interval
    (``groups``: a cluster bootstrap over them, see :func:`bootstrap_ci`)."""
    a, b = np.asarray(num, float), np.asarray(den, float)
    if a.size != b.size or a.size < 2 or b.mean() <= 0:
        return None
    w = _resample(a.size, n, seed, groups)
    if w is None:
        return None
    r = (w @ a) / np.maximum(w @ b, 1e-12)
    return {"ratio": float(a.mean() / b.mean()), "ci95": [float(np.percentile(r, 2.5)), float(np.percentile(r, 97.5))]}


def _subject_intervals(data: PreparedDataset, test: np.ndarray, rows: list, per_item: dict) -> dict | None:
    """The paired ratios to mean interpolation with their intervals over held-out *subjects* (a
    cluster bootstrap: a subject's animations are not independent draws, and subjects differ far
    more than animations do) and per subject; None without mean interpolation or with < 2 subjects."""
    if "mean" not in per_item:
        return None
    groups = [data.subjects[int(data.subject[a])] for a in test]
    names = list(dict.fromkeys(groups))
    if len(names) < 2:
        return None
    ref = np.asarray(per_item["mean"]["specificity"], float)
    g = np.asarray(groups)
    out = {"subjects": names, "mean_interpolation_mm": {s: float(ref[g == s].mean()) for s in names}, "rows": {}}
    for r in rows[1:]:
        key = r["key"]
        if key not in per_item or key == "mean":
            continue
        spec = np.asarray(per_item[key]["specificity"], float)
        smean = np.asarray(per_item[key]["sample_mean"], float)
        out["rows"][key] = {
            "name": r["name"],
            "specificity_over_mean_interpolation": paired_ratio(spec, ref, groups=groups),
            "sample_mean_over_mean_interpolation": paired_ratio(smean, ref, groups=groups),
            "per_subject": {s: float(spec[g == s].mean() / max(ref[g == s].mean(), 1e-12)) for s in names}}
    return out


def training_mean_signal(data: PreparedDataset) -> tuple[np.ndarray, np.ndarray]:
    """Per class the training animations' mean progression float32 [C,K] and mean extremeness [C]."""
    bank = TrainingSignals.from_dataset(data)
    c, k = data.num_classes, data.num_frames
    prog = np.tile(np.linspace(0.0, 1.0, k, dtype=np.float32), (c, 1))   # classes without training animations
    ext = np.ones(c, np.float32)
    for i in np.unique(bank.label):
        prog[i] = bank.mean_progression(i)
        ext[i] = bank.mean_intensity(i)
    return prog, ext


def _row(*, name: str, key: str, accuracy: float, confusion: np.ndarray, spec: tuple, pf_curve, best: tuple,
         div: float, accel: float, accel_gt: float, fd, seconds: float, n_anim: int, samples: int,
         stochastic: bool, intensity, sampler, notes: str) -> dict:
    """One report row (keywords only: 18 quantities). spec / best: (mean, std) in mm; pf_curve [K] mm;
    accel / accel_gt: mean vertex acceleration of the method / the ground truth (mm/frame^2)."""
    return {
        "key": key, "name": name, "status": "ok",
        "accuracy": accuracy,
        "specificity_mm": {"mean": spec[0], "std": spec[1]},
        "specificity_best_of_samples_mm": {"mean": best[0], "std": best[1]},
        "per_frame_mm": [float(v) for v in pf_curve],
        "diversity_mm": div,
        "acceleration_mm": accel,
        "acceleration_ratio": (accel / accel_gt) if accel_gt > 0 else None,
        "fd": fd,
        "seconds_per_animation": seconds,
        "animations": int(n_anim),
        "samples_per_item": int(samples),
        "stochastic": bool(stochastic),
        "intensity": intensity,
        "sampler": sampler,
        "notes": notes,
        "confusion": confusion.tolist(),
    }


def run_evaluation(data, methods: Sequence[Method], classifier, samples: int = 50, seed: int = 0,
                   progress: Callable[[str, int, int], None] | None = None, max_items: int | None = None,
                   num_heatmaps: int = 3) -> tuple[dict, dict]:
    """Evaluate ``methods`` on the test animations of ``data``.

    classifier: an :class:`~animateme.evaluate.classifier.ExpressionClassifier` (``predict``).
    max_items: evaluate only that many test animations (quick runs), spread over expressions and
        subjects (:func:`balanced_items`).
    Returns (results, arrays): ``results`` is JSON-ready (``rows`` in order GT, methods...);
    ``arrays`` holds figure data: per key ``final_vertex_mm`` [N] (mean over test items),
    ``examples_mm`` [E,N] for ``heatmap_items``, plus ``example_items`` and ``example_meshes`` [E,N,3].
    """
    data = as_dataset(data)
    test = data.test_indices
    if max_items is not None:
        test = balanced_items(test, data.label, data.subject, int(max_items))
    if test.size == 0:
        raise AnimateMeError("data.test_indices: expected held-out animations, found none")
    c = data.num_classes
    if classifier.num_classes != c:
        raise AnimateMeError(f"classifier: expected {c} classes, found {classifier.num_classes}")
    k, n = data.num_frames, data.num_vertices
    examples = heatmap_items(data, test, num_heatmaps)
    arrays: dict = {"example_items": examples,
                    "example_meshes": np.stack([data.neutral[a] + data.deformations[a, -1] for a in examples]),
                    "final_vertex_mm": {}, "examples_mm": {}, "example_labels": [data.classes[data.label[a]] for a in examples]}

    tm_prog, tm_ext = training_mean_signal(data)
    from .baselines.mean import fit_mean

    class_mean = fit_mean(data).means   # [C,K,N,3], what mean interpolation generates
    gt_spread = [float(M.per_frame_error(class_mean[data.label[a]], data.deformations[a]).mean()) for a in test]
    per_item: dict[str, dict[str, list]] = {}

    gt_all = data.deformations[test]
    gt_pred, gt_feat = classifier.predict(gt_all)
    gt_accel = M.mean_acceleration(gt_all)
    rows = [_row(name="GT", key="gt", accuracy=M.accuracy(data.label[test], gt_pred),
                 confusion=M.confusion_matrix(data.label[test], gt_pred, c),
                 spec=(0.0, 0.0), pf_curve=np.zeros(k), best=(0.0, 0.0), div=0.0, accel=gt_accel, accel_gt=gt_accel,
                 fd=0.0, seconds=0.0, n_anim=test.size, samples=1, stochastic=False, intensity="—", sampler="—",
                 notes="held-out ground truth (its specificity against itself is 0 by definition)")]
    rows[0]["specificity_mm"] = dict(zip(("mean", "std"), M.mean_std(
        [M.per_frame_error(data.deformations[a], data.deformations[a]).mean() for a in test])))
    arrays["final_vertex_mm"]["gt"] = np.zeros(n)

    train_feat = classifier.predict(data.deformations[data.train_indices])[1] if data.train_indices.size >= 2 else None

    for m in methods:
        s = int(samples) if m.stochastic else 1
        spec, best, divs, preds, targets, feats, of_mean = [], [], [], [], [], [], []
        pf_sum = np.zeros(k)
        accel_sum, n_anim, seconds = 0.0, 0, 0.0
        fv_sum = np.zeros(n)
        ex = {}
        item_spec, item_ok = [], []
        for j, a in enumerate(test):
            a = int(a)
            intensity = float(data.extremeness[a]) if m.intensity == "varying" else 1.0
            prog = data.progression[a]
            if m.intensity == "training-mean":
                prog, intensity = tm_prog[data.label[a]], float(tm_ext[data.label[a]])
            t0 = time.perf_counter()
            gen = m.fn(data.neutral[a], int(data.label[a]), prog, intensity, s, seed + a)
            seconds += time.perf_counter() - t0
            gen = np.asarray(gen, dtype=np.float32)
            if gen.ndim == 3:
                gen = gen[None]
            if gen.ndim != 4 or gen.shape[1:] != (k, n, 3) or gen.shape[0] < 1:
                raise AnimateMeError(f"method {m.key}: expected deformations [S,{k},{n},3], found {list(gen.shape)}")
            if not np.isfinite(gen).all():
                raise AnimateMeError(f"method {m.key}: expected finite deformations, found NaN/inf for test item {a}")
            gt = data.deformations[a]
            pf = M.per_frame_error(gen, gt)  # [S,K]
            per_anim = pf.mean(1)
            spec.extend(per_anim.tolist()); best.append(float(per_anim.min()))
            of_mean.append(float(M.per_frame_error(gen.mean(0), gt).mean()))
            pf_sum += pf.sum(0)
            if gen.shape[0] > 1:
                divs.append(M.diversity(gen))
            accel_sum += M.mean_acceleration(gen) * gen.shape[0]
            p, f = classifier.predict(gen)
            preds.append(p); feats.append(f); targets.append(np.full(gen.shape[0], data.label[a]))
            item_spec.append(float(per_anim.mean()))
            item_ok.append(float((p == data.label[a]).mean() * 100))
            fv = M.per_vertex_error(gen, gt, -1)
            fv_sum += fv
            if a in examples:
                ex[a] = fv
            n_anim += gen.shape[0]
            if progress:
                progress(m.name, j + 1, int(test.size))
        preds_a, targets_a, feats_a = np.concatenate(preds), np.concatenate(targets), np.concatenate(feats)
        try:
            fd = M.frechet_distance(feats_a, gt_feat)
        except AnimateMeError:
            fd = None
        rows.append(_row(name=m.name, key=m.key, accuracy=M.accuracy(targets_a, preds_a),
                         confusion=M.confusion_matrix(targets_a, preds_a, c), spec=M.mean_std(spec),
                         pf_curve=pf_sum / n_anim, best=M.mean_std(best),
                         div=float(np.mean(divs)) if divs else 0.0, accel=accel_sum / n_anim, accel_gt=gt_accel,
                         fd=fd, seconds=seconds / n_anim, n_anim=n_anim, samples=s, stochastic=m.stochastic,
                         intensity=m.intensity, sampler=m.sampler, notes=m.notes))
        rows[-1]["specificity_of_sample_mean_mm"] = dict(zip(("mean", "std"), M.mean_std(of_mean)))
        rows[-1]["specificity_mm"]["ci95"] = bootstrap_ci(item_spec)
        rows[-1]["specificity_of_sample_mean_mm"]["ci95"] = bootstrap_ci(of_mean)
        rows[-1]["accuracy_ci95"] = bootstrap_ci(item_ok)
        rows[-1]["diversity_over_gt_spread"] = (float(np.mean(divs)) / float(np.mean(gt_spread))
                                                if divs and np.mean(gt_spread) > 0 else None)
        per_item[m.key] = {"specificity": item_spec, "sample_mean": of_mean}
        arrays["final_vertex_mm"][m.key] = fv_sum / test.size
        arrays["examples_mm"][m.key] = np.stack([ex[a] for a in examples])

    gt_ok = (gt_pred == data.label[test]).astype(float) * 100
    rows[0]["accuracy_ci95"] = bootstrap_ci(gt_ok)
    if "mean" in per_item:
        ref = per_item["mean"]["specificity"]
        for r in rows[1:]:
            if r["key"] in per_item and r["key"] != "mean":
                r["specificity_over_mean_interpolation"] = paired_ratio(per_item[r["key"]]["specificity"], ref)
                r["sample_mean_over_mean_interpolation"] = paired_ratio(per_item[r["key"]]["sample_mean"], ref)
    by_subject = _subject_intervals(data, test, rows, per_item)

    fd_floor = None
    if train_feat is not None and test.size >= 2:
        try:
            fd_floor = M.frechet_distance(train_feat, gt_feat)
        except AnimateMeError:
            fd_floor = None
    results = {
        "format": "animateme.evaluation/1",
        "dataset": {"classes": data.classes, "frames": k, "vertices": n, "train_animations": int(data.train_indices.size),
                    "test_animations": int(test.size), "test_subjects": sorted({data.subjects[data.subject[a]] for a in test})},
        "samples": int(samples), "seed": int(seed),
        "fd_train_vs_test": fd_floor,
        "gt_spread_mm": {"mean": float(np.mean(gt_spread)), "ci95": bootstrap_ci(gt_spread),
                         "what": "the held-out animations' distance to their class's training mean (mm)"},
        "per_item_specificity_mm": {key: v["specificity"] for key, v in per_item.items()},
        "over_subjects": by_subject,
        "rows": rows,
        "skipped": [],
        "paper_coma": {k_: {"accuracy": v[0], "specificity_mm": v[1]} for k_, v in PAPER_COMA.items()},
    }
    return results, arrays
