"""Benchmark: how much can any model learn from the neutral face, and how low can any prediction go?
(issue #13)

A model that animates an unseen face has two things to go on: the expression (class, progression,
intensity) and the neutral mesh. Per-class mean interpolation uses the first alone. To beat it
on average, a model must predict from the neutral how this face performs. This benchmark measures
the ceiling of that on a synthetic dataset, where the generator is known:

for every held-out subject it synthesises ``--clones`` subjects with the same face (shape, hence
neutral, anatomy-linked gains and surface normals) and everything the generator draws
independently of the face redrawn (style, extremeness, per-subject variation, performances;
:func:`animateme.data.synthetic.identity_clones`), prepares them exactly as the dataset was
prepared, and scores against the real held-out animations:

- **oracle mean**: the clones' mean per expression, E[deformation | neutral, expression], the best
  prediction in *squared* error that any model can make from what it is given;
- **oracle median**: per frame and vertex the clones' *geometric median*. Specificity is a mean of
  per-(frame, vertex) Euclidean distances and a prediction is free at every point, so the
  conditional geometric median is exactly the prediction with the lowest expected specificity
  given the face and the expression: the **Bayes bound** of this metric for any model, sampler or
  post-processing that reads the neutral (the training-mean signal is a function of the class). A
  median of m clones only estimates it, and its excess error shrinks about as 1/m, so the clones
  are also split into 2 and 4 disjoint groups, and ``a + b / m`` fitted through the three sizes
  per animation gives the **extrapolated bound** (m -> infinity);
- with ``--population P``, the same two rows for P fresh subjects (new faces, everything redrawn):
  the face-blind mean and median, the best any guess that ignores the face can do, also
  extrapolated;
- the fold's own face-blind rows: mean interpolation, the training animations' geometric median and
  0.75 x each of mean interpolation and the oracle mean (the calm guesses the metric rewards).

The held-out subject itself is synthesised and prepared beside its clones, and its distance to its
own animation in ``--data`` is printed (the preparation's share, ideally 0.000 mm). Ratios are to
mean interpolation, paired, with bootstrap 95% intervals over animations and over subjects (a
cluster bootstrap). ``--data`` takes several preparations of the same ``--synth`` folder (the folds
of a cross-validation, each with its own held-out subjects): every fold's held-out animations are
scored against that fold's mean interpolation, pooled.

- oracle ratio well below 1: the neutral carries how the face moves; a model can beat the mean;
- oracle ratio about 1: it carries nothing usable; the sample mean of a well-calibrated model can
  only tie with mean interpolation, its temperature-1 takes are about sqrt(2) times worse (a take
  and the held-out animation are two independent draws), and a score below the mean's comes from
  the metric rewarding a calmer guess (the median and shrunk rows);
- the extrapolated oracle median is the floor for every row of ``bench_generalisation.py``: a
  target below it cannot be met on this data by any model.

    python benchmarks/bench_oracle.py --synth data/synth --data data/prepared.npz [fold2.npz ...]
        [--clones 16] [--population 0] [--work /tmp/oracle] [--threads 1] [--json out.json]

``--synth`` is the folder `animateme data synth` wrote (its meta.json gives the seed, size and
variation), ``--data`` the `animateme data prepare` output(s) of it (their held-out splits and
preparation settings are reused). Clones are synthesised and prepared one held-out subject at a
time (memory: about clones x 12 expressions x the prepared animation size, plus the raw frames).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from bench_generalisation import spec_mm  # noqa: E402  the same specificity as the model's rows

MEDIAN_ITERS, MEDIAN_TOL = 60, 1e-6     # Weiszfeld: converged to well under 0.001 mm here
SHRINK = 0.75


def extrapolate(sizes, errors) -> float:
    """The intercept ``a`` of the least-squares fit ``error = a + b / m`` through (m, error) pairs:
    the error an estimate from infinitely many samples would have."""
    m = np.asarray(sizes, dtype=np.float64)
    e = np.asarray(errors, dtype=np.float64)
    if m.size < 2 or len(np.unique(m)) < 2:
        raise ValueError("extrapolate: expected at least two different sizes")
    a, _b = np.linalg.lstsq(np.stack([np.ones_like(m), 1.0 / m], 1), e, rcond=None)[0]
    return float(a)


def group_estimates(samples: np.ndarray, reduce) -> dict:
    """``reduce`` (mean or geometric median) of all samples, of each of 2 disjoint halves and of each
    of 4 disjoint quarters: {group size m: [estimates]}."""
    n = len(samples)
    return {n // g: [reduce(samples[i * (n // g):(i + 1) * (n // g)]) for i in range(g)]
            for g in (1, 2, 4) if n // g >= 1}


def group_errors(estimates: dict, gt: np.ndarray) -> dict:
    """Error (mm) against ``gt`` of :func:`group_estimates`, averaged per group size: {m: error},
    with ``inf``, the error extrapolated to infinitely many samples (:func:`extrapolate`)."""
    out = {m: float(np.mean([spec_mm(e, gt) for e in est])) for m, est in estimates.items()}
    out["inf"] = extrapolate(list(out), list(out.values())) if len(out) >= 2 else float("nan")
    return out


def _synth_prepare(work: Path, identities, meta: dict, pcfg):
    """Synthesise ``identities`` as ``meta``'s dataset was synthesised, prepare them with ``pcfg``:
    (deformations [A,K,N,3], label [A], subject name per animation); the raw frames are deleted."""
    from animateme.data import synthetic as S
    from animateme.data.prepare import prepare_path
    cfg = meta["config"]
    S.synthesize_dataset(work / "synth", subjects=len(identities), seed=int(meta["seed"]),
                         vertices=int(cfg["vertices"]), head_motion=bool(cfg["head_motion"]),
                         expressions=cfg["expressions"], noise_mm=float(cfg["noise_mm"]), frames=cfg["frames"],
                         rot_deg=float(cfg["rot_deg"]), trans_mm=float(cfg["trans_mm"]),
                         variation=cfg["variation"], identities=identities)
    cl = prepare_path(work / "synth", work / "prepared.npz", pcfg, cache=False)
    shutil.rmtree(work / "synth", ignore_errors=True)
    for leftover in ("prepared.npz", "prepared.npz.json"):
        (work / leftover).unlink(missing_ok=True)
    names = [cl.subjects[s] for s in np.asarray(cl.subject)]
    return np.asarray(cl.deformations), np.asarray(cl.label), names, list(cl.classes)


def population_identities(meta: dict, n: int):
    """``n`` fresh subjects (new faces, everything redrawn), indexed apart from the dataset's and the
    clones' so no performance shares their random draws."""
    from animateme.data import synthetic as S
    fresh = S.sample_identities(n, seed=int(meta["seed"]) + 7919, variation=meta["config"]["variation"])
    return [S.Identity(name=f"Pop_{i:03d}", index=900000 + i, shape=p.shape, style=p.style, variation=p.variation)
            for i, p in enumerate(fresh)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--synth", required=True, help="the `animateme data synth` folder")
    ap.add_argument("--data", required=True, nargs="+", help="its `animateme data prepare` output(s) (.npz)")
    ap.add_argument("--clones", type=int, default=16)
    ap.add_argument("--population", type=int, default=0, help="fresh subjects for the face-blind bound (0: off)")
    ap.add_argument("--vertex-fraction", type=float, default=1.0,
                    help="score every row on the same random fraction of the vertices (an unbiased estimate of "
                         "each row's mean over all of them, for speed at full size; default: all)")
    ap.add_argument("--work", default=None, help="folder for the clones (default: a temporary one)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    if a.clones < 4:
        ap.error("--clones: expected at least 4 (the bound is extrapolated from 1, 2 and 4 groups)")
    if not 0.0 < a.vertex_fraction <= 1.0:
        ap.error(f"--vertex-fraction: expected a number in (0, 1], found {a.vertex_fraction}")
    import torch

    torch.set_num_threads(max(1, a.threads))
    from animateme.data import synthetic as S
    from animateme.data.prepare import PreparedDataset
    from animateme.evaluate.metrics import geometric_median
    from animateme.evaluate.run import bootstrap_ci, paired_ratio

    def gmed(x):
        return geometric_median(x, iters=MEDIAN_ITERS, tol=MEDIAN_TOL)

    def mean(x):
        return x.mean(0)

    meta = json.loads((Path(a.synth) / "meta.json").read_text("utf-8"))
    folds = [PreparedDataset.load(p) for p in a.data]
    # the clones are prepared as the dataset was, with no held-out split of their own
    pcfg = dataclasses.replace(folds[0].config, test_subjects=None)
    for p, ds in zip(a.data[1:], folds[1:]):
        if dataclasses.replace(ds.config, test_subjects=None) != pcfg:
            ap.error(f"--data {p}: prepared with other settings than {a.data[0]} (only the held-out split may differ)")
    by_name = {s["name"]: s["index"] for s in meta["subjects"]}
    nv = folds[0].deformations.shape[2]
    keep = np.arange(nv) if a.vertex_fraction >= 1.0 else np.sort(
        np.random.default_rng(0).choice(nv, max(1, int(round(a.vertex_fraction * nv))), replace=False))
    work_root = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="animateme-oracle-"))
    t0 = time.perf_counter()

    pop = None
    if a.population:
        pD, plab, _, pcls = _synth_prepare(work_root / "population", population_identities(meta, a.population),
                                           meta, pcfg)
        pD = pD[:, :, keep]
        assert pcls == list(folds[0].classes)
        pop = {c: group_estimates(pD[plab == c], gmed) for c in range(len(pcls))}
        pop_mean = {c: pD[plab == c].mean(0) for c in range(len(pcls))}
        del pD
        print(f"population: {a.population} fresh subjects synthesised and prepared "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)

    keys = ["mean", "median", "shrunk", "oracle", "oracle_shrunk", "self",
            "oracle_median", "oracle_median_half", "oracle_median_quarter", "oracle_median_inf",
            "oracle_mean_inf"]
    if pop is not None:
        keys += ["pop_mean", "pop_median", "pop_median_inf"]
    rows = {k: [] for k in keys}
    groups, items = [], []      # per scored animation: its subject, and (fold, animation index in --data)
    done = {}
    for f, ds in enumerate(folds):
        D, lab, te, sub = (np.asarray(ds.deformations)[:, :, keep], np.asarray(ds.label), np.asarray(ds.is_test),
                           np.asarray(ds.subject))
        tr_means = {c: D[(~te) & (lab == c)].mean(0) for c in range(ds.num_classes)}
        tr_meds = {c: gmed(D[(~te) & (lab == c)]) for c in range(ds.num_classes)}
        for s in sorted({int(x) for x in sub[te]}):
            name = ds.subjects[s]
            if name not in done:
                ident = S._identity(int(meta["seed"]), S._STREAM_DATASET, int(by_name[name]),
                                    meta["config"]["variation"])
                assert ident.name == name, (ident.name, name)
                ts = time.perf_counter()
                cD, clab, cname, ccls = _synth_prepare(work_root / name, S.identity_clones(ident, a.clones) + [ident],
                                                       meta, pcfg)
                assert ccls == list(ds.classes)
                done[name] = (cD[:, :, keep], clab, cname)
                print(f"fold {f + 1}: {name}: {a.clones} clones synthesised and prepared "
                      f"({time.perf_counter() - ts:.0f} s)", flush=True)
            cD, clab, cname = done[name]
            for i in np.where(te & (sub == s))[0]:
                gt, c = D[i], int(lab[i])
                clones = cD[[b for b in range(len(clab)) if clab[b] == c and cname[b].startswith("Clone_")]]
                own = [b for b in range(len(clab)) if clab[b] == c and cname[b] == name]
                rows["self"].append(spec_mm(cD[own[0]], gt) if own else float("nan"))
                rows["mean"].append(spec_mm(tr_means[c], gt))
                rows["median"].append(spec_mm(tr_meds[c], gt))
                rows["shrunk"].append(spec_mm(SHRINK * tr_means[c], gt))
                om = mean(clones)
                rows["oracle"].append(spec_mm(om, gt))
                rows["oracle_shrunk"].append(spec_mm(SHRINK * om, gt))
                rows["oracle_mean_inf"].append(group_errors(group_estimates(clones, mean), gt)["inf"])
                g = group_errors(group_estimates(clones, gmed), gt)
                sizes = sorted(k for k in g if k != "inf")
                rows["oracle_median"].append(g[sizes[-1]])
                rows["oracle_median_half"].append(g[sizes[-2]])
                rows["oracle_median_quarter"].append(g[sizes[0]])
                rows["oracle_median_inf"].append(g["inf"])
                if pop is not None:
                    pg = group_errors(pop[c], gt)
                    rows["pop_mean"].append(spec_mm(pop_mean[c], gt))
                    rows["pop_median"].append(pg[max(k for k in pg if k != "inf")])
                    rows["pop_median_inf"].append(pg["inf"])
                groups.append(name)
                items.append([f, int(i)])
    print(f"{len(groups)} held-out animations of {len(done)} subjects in {len(folds)} fold(s), {a.clones} clones "
          f"each, scored on {len(keep)} of {nv} vertices ({time.perf_counter() - t0:.0f} s)")
    n = a.clones
    labels = {"mean": "per-class mean interpolation", "median": "median interpolation (training)",
              "shrunk": f"{SHRINK} x mean interpolation", "oracle": f"oracle mean ({n} clones)",
              "oracle_shrunk": f"{SHRINK} x oracle mean", "self": "the subject re-prepared with its clones",
              "oracle_mean_inf": "oracle mean, extrapolated",
              "oracle_median": f"oracle median ({n} clones)",
              "oracle_median_half": f"oracle median ({n // 2} clones)",
              "oracle_median_quarter": f"oracle median ({n // 4} clones)",
              "oracle_median_inf": "oracle median, extrapolated: the bound",
              "pop_mean": f"face-blind mean ({a.population} subjects)",
              "pop_median": f"face-blind median ({a.population} subjects)",
              "pop_median_inf": "face-blind median, extrapolated"}
    ref = rows["mean"]
    out = {"animations": len(groups), "subjects": sorted(set(groups)), "clones": n, "population": a.population,
           "vertices_scored": int(len(keep)), "vertices": int(nv),
           "rows": {}, "per_animation": {k: v for k, v in rows.items()}, "groups": groups,
           "items": items}
    print(f"  {'row':<44} {'mm [95%]':>22}   {'x mean interpolation [over animations] [over subjects]'}")
    for k, v in rows.items():
        lo, hi = bootstrap_ci(v) or (float("nan"), float("nan"))   # None for a single animation
        r = paired_ratio(v, ref)
        rs = paired_ratio(v, ref, groups=groups)
        out["rows"][k] = {"mm": float(np.mean(v)), "ci95": [lo, hi], "ratio": r, "ratio_subjects": rs}
        rr = "" if k == "mean" or r is None else (
            f"  ×{r['ratio']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]"
            + (f" [{rs['ci95'][0]:.3f}, {rs['ci95'][1]:.3f}]" if rs else ""))
        print(f"  {labels[k]:<44} {np.mean(v):.3f} [{lo:.3f}, {hi:.3f}] mm{rr}")
    if a.json:
        tmp = Path(str(a.json) + ".tmp")
        tmp.write_text(json.dumps(out, indent=1))
        tmp.replace(a.json)
    if not a.work:
        shutil.rmtree(work_root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
