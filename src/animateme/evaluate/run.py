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
- seconds per generated animation.
"""
from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np

from ..errors import AnimateMeError
from . import metrics as M
from .data import EvalData, as_eval_data
from .methods import Method

__all__ = ["run_evaluation", "heatmap_items"]

PAPER_COMA = {  # Table 1 of the paper (CoMA): accuracy %, specificity mm
    "GT": (77.77, 0.0), "MO3DGAN": (67.22, 2.18), "LSTM": (45.12, 3.2), "Ours-Extreme": (75.94, 1.78),
    "Ours-Local": (72.88, 1.74), "Ours-Varying": (78.90, 1.61),
}


def heatmap_items(data: EvalData, test: np.ndarray, count: int = 3) -> list[int]:
    """Up to ``count`` test animations of distinct classes (first of each class, in class order)."""
    out, seen = [], set()
    for a in sorted(test.tolist(), key=lambda i: (data.label[i], i)):
        if data.label[a] not in seen:
            out.append(int(a)); seen.add(int(data.label[a]))
        if len(out) >= count:
            break
    return out


def _row(name, key, accuracy, confusion, spec, pf_curve, best, div, accel, accel_gt, fd, seconds, n_anim,
         samples, stochastic, intensity, sampler, notes):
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
    max_items: evaluate only the first that many test animations (quick runs).
    Returns (results, arrays): ``results`` is JSON-ready (``rows`` in order GT, methods...);
    ``arrays`` holds figure data: per key ``final_vertex_mm`` [N] (mean over test items),
    ``examples_mm`` [E,N] for ``heatmap_items``, plus ``example_items`` and ``example_meshes`` [E,N,3].
    """
    data = as_eval_data(data)
    test = data.test_indices
    if max_items is not None:
        test = test[: int(max_items)]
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

    gt_all = data.deformations[test]
    gt_pred, gt_feat = classifier.predict(gt_all)
    gt_accel = M.mean_acceleration(gt_all)
    rows = [_row("GT", "gt", M.accuracy(data.label[test], gt_pred),
                 M.confusion_matrix(data.label[test], gt_pred, c),
                 (0.0, 0.0), np.zeros(k), (0.0, 0.0), 0.0, gt_accel, gt_accel, 0.0, 0.0, test.size, 1, False,
                 "—", "—", "held-out ground truth (its specificity against itself is 0 by definition)")]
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
        for j, a in enumerate(test):
            a = int(a)
            intensity = float(data.extremeness[a]) if m.intensity == "varying" else 1.0
            t0 = time.perf_counter()
            gen = m.fn(data.neutral[a], int(data.label[a]), data.progression[a], intensity, s, seed + a)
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
        rows.append(_row(m.name, m.key, M.accuracy(targets_a, preds_a), M.confusion_matrix(targets_a, preds_a, c),
                         M.mean_std(spec), pf_sum / n_anim, M.mean_std(best),
                         float(np.mean(divs)) if divs else 0.0, accel_sum / n_anim, gt_accel, fd,
                         seconds / n_anim, n_anim, s, m.stochastic, m.intensity, m.sampler, m.notes))
        rows[-1]["specificity_of_sample_mean_mm"] = dict(zip(("mean", "std"), M.mean_std(of_mean)))
        arrays["final_vertex_mm"][m.key] = fv_sum / test.size
        arrays["examples_mm"][m.key] = np.stack([ex[a] for a in examples])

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
        "rows": rows,
        "skipped": [],
        "paper_coma": {k_: {"accuracy": v[0], "specificity_mm": v[1]} for k_, v in PAPER_COMA.items()},
    }
    return results, arrays
