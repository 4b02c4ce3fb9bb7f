"""Benchmark: subject-level cross-validation of issue #13's generalisation numbers.

One held-out split has three subjects, and subjects differ far more than animations do: on the
default data the most restrained subject performs at about half its class means and the most
expressive one at nearly twice them. So which three subjects are held out moves every ratio to
mean interpolation. A calm held-out draw rewards a calm model (and the shrunk class mean), an
expressive one punishes it. Intervals over the 36 animations of one split do not show this,
since the animations of one subject are not independent draws.

This script pools ``bench_generalisation.py --json`` outputs of models trained on folds that
hold out disjoint subjects (e.g. 4 folds of 3 subjects: every subject held out once). It prints
the pooled rows with two bootstrap 95% intervals, over animations and over subjects (a cluster
bootstrap), then every fold's and every subject's ratios, and issue #13's targets against the
subject-level intervals:

    for f in A B C D; do
        animateme data prepare data/synth --out fold$f.npz --test-subjects ...   # 3 subjects each
        animateme train --data fold$f.npz --out runs/fold$f --steps 8000 --threads 1
        python benchmarks/bench_generalisation.py --data fold$f.npz --ckpt runs/fold$f/checkpoint.pt \\
            --json cv_$f.json
    done
    python benchmarks/bench_crossval.py cv_A.json cv_B.json cv_C.json cv_D.json [--json pooled.json]

Two configurations scored on the same held-out animations (e.g. an option against the default,
each retrained on every fold) are compared pair by pair with ``--against``: every model row of
the folds given first divided by the same row of the ``--against`` folds, the paired ratio of
means with its cluster-bootstrap interval over subjects, so "the option widens the takes by 14%
[9%, 21%]" comes with its own interval rather than from two intervals that overlap:

    python benchmarks/bench_crossval.py jit_A.json jit_B.json ... --against cv_A.json cv_B.json ...

The held-out / training ratio compares two sets of animations, and with a few subjects a fold
which (subject, expression) pairs each set draws moves it more than any model does: the class
average's own leave-one-out ratio, which should be about 1 for a fit that sees no identity, came
out at 1.25 on the session-20 folds. ``--plan-matched`` and ``--matched`` measure it on the same
performances instead: every held-out animation of every fold is scored once more, as a training
row, by another fold's model, which trained on it (docs/NOTES.md, session 21):

    python benchmarks/bench_crossval.py cv_A.json ... cv_D.json --plan-matched plan.json
    for f in A B C D; do
        python benchmarks/bench_generalisation.py --data fold$f.npz --ckpt runs/fold$f/checkpoint.pt \
            --training-pairs plan.json --splits training --json m_$f.json
    done
    python benchmarks/bench_crossval.py cv_A.json ... cv_D.json --matched m_A.json ... m_D.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_generalisation import LABELS, RATIOS, fold_key, ratio_ci, summarise  # noqa: E402

HELD, TRAIN = "held-out subjects", "training subjects"


class CrossValError(Exception):
    pass


def load_folds(paths) -> list[dict]:
    folds = []
    for p in paths:
        try:
            d = json.loads(Path(p).read_text())
        except (OSError, ValueError) as e:
            raise CrossValError(f"{p}: expected a bench_generalisation.py --json output ({e})") from None
        for split in (HELD, TRAIN):
            if split not in d or "subjects" not in d[split] or "rows" not in d[split]:
                raise CrossValError(f"{p}: expected a bench_generalisation.py --json output with per-animation "
                                    f"rows and subjects under {split!r} (rerun it with this version)")
        d["path"] = str(p)
        folds.append(d)
    if len(folds) < 2:
        raise CrossValError("expected at least two fold JSONs")
    seen: dict[str, str] = {}
    for d in folds:
        for s in sorted(set(d[HELD]["subjects"])):
            if s in seen:
                raise CrossValError(f"{d['path']}: subject {s} is also held out in {seen[s]} (folds must hold out "
                                    "disjoint subjects)")
            seen[s] = d["path"]
    settings = {(d.get("samples"), d.get("sampler"), d.get("anchor"), d.get("vary")) for d in folds}
    if len(settings) > 1:
        raise CrossValError(f"folds were scored with different settings (samples, sampler, anchor, vary): {sorted(map(str, settings))}")
    return folds


def matched_plan(folds: list[dict]) -> dict:
    """Which fold scores which held-out animation as a training row, for the matched gap: every
    (subject, expression) pair that a fold held out goes to another fold (where that subject is a
    training subject), its j-th pair to the (j mod (F - 1))-th of the other folds counted on from
    it, so with equal folds each fold scores as many as it held out, a few of every other fold's
    subjects. Pooled over the folds the training rows are then the
    held-out rows' own performances, each seen by a model that trained on it: the ratio compares
    a model on what it trained on with a model on what it never saw, and not one set of subjects
    and expressions with another."""
    if any("expressions" not in d[HELD] for d in folds):
        raise CrossValError("--plan-matched: expected folds scored since session 20 (their JSONs name the "
                            "expressions scored)")
    keys = [fold_key(d[HELD]["subjects"]) for d in folds]
    plan: dict[str, list] = {k: [] for k in keys}
    for f, d in enumerate(folds):
        for j, (s, e) in enumerate(zip(d[HELD]["subjects"], d[HELD]["expressions"])):
            g = (f + 1 + j % (len(folds) - 1)) % len(folds)
            plan[keys[g]].append([str(s), str(e)])
    return {"folds": plan, "from": [d["path"] for d in folds]}


def load_matched(paths, folds: list[dict]) -> list[dict]:
    """The training-row JSONs of a matched plan (``bench_generalisation.py --training-pairs plan.json
    --splits training``), one per fold, scored with the folds' settings."""
    out, keys = [], {fold_key(d[HELD]["subjects"]) for d in folds}
    ref = {k: folds[0].get(k) for k in ("samples", "sampler", "anchor")}
    for p in paths:
        try:
            d = json.loads(Path(p).read_text())
        except (OSError, ValueError) as e:
            raise CrossValError(f"--matched {p}: expected a bench_generalisation.py --json output ({e})") from None
        t = d.get(TRAIN)
        if not isinstance(t, dict) or not all(k in t for k in ("rows", "subjects", "expressions")) \
                or d.get("training_subjects") != "matched" or "held_out" not in d:
            raise CrossValError(f"--matched {p}: expected the training rows of a matched plan "
                                "(bench_generalisation.py --training-pairs PLAN --splits training)")
        if fold_key(d["held_out"]) not in keys:
            raise CrossValError(f"--matched {p}: its model held out {fold_key(d['held_out'])}, which is no "
                                "fold's held-out set")
        got = {k: d.get(k) for k in ref}
        if got != ref or ("seed" in d and any("seed" in f and f["seed"] != d["seed"] for f in folds)):
            raise CrossValError(f"--matched {p}: scored with other settings ({got}) than the folds ({ref})")
        d["path"] = str(p)
        out.append(d)
    return out


def matched_gap(folds: list[dict], matched: list[dict]) -> dict:
    """Held-out / training on the same performances: every pooled held-out animation against the
    same subject's same expression scored as a training row by another fold's model (which trained
    on it), the paired ratio of means with its interval over subjects (a cluster bootstrap)."""
    rows, subjects = pool(folds, HELD)
    pairs = [(s, e) for d in folds for s, e in zip(d[HELD]["subjects"], d[HELD]["expressions"])]
    seen: dict = {}
    for m in matched:
        held = set(m["held_out"])
        t = m[TRAIN]
        for i, pair in enumerate(zip(t["subjects"], t["expressions"])):
            if pair[0] in held:
                raise CrossValError(f"--matched {m['path']}: {pair[0]} was held out by its model")
            if pair in seen:
                raise CrossValError(f"--matched: {pair[0]} performing {pair[1]} is scored twice "
                                    f"({seen[pair][0]['path']}, {m['path']})")
            seen[pair] = (m, i)
    missing = [p for p in pairs if p not in seen]
    if missing:
        raise CrossValError(f"--matched: {len(missing)} held-out animations have no training row, e.g. "
                            f"{missing[0][0]} performing {missing[0][1]} (score every fold of the plan)")
    out = {"n": len(pairs), "n_subjects": len(set(subjects))}
    for k in ("tm_t0", "tm_t1", "tm_mean", "own_mean", "mean", "mean_in"):
        if k in rows and all(k in m[TRAIN]["rows"] for m in matched):
            train = [seen[p][0][TRAIN]["rows"][k][seen[p][1]] for p in pairs]
            out[k] = ratio_ci(rows[k], train, subjects)
    return out


def pool(folds: list[dict], split: str) -> tuple[dict, list[str]]:
    keys = [k for k in folds[0][split]["rows"] if all(k in d[split]["rows"] for d in folds)]
    rows = {k: [v for d in folds for v in d[split]["rows"][k]] for k in keys}
    subjects = [s for d in folds for s in d[split]["subjects"]]
    return rows, subjects


def _fmt(r) -> str:
    return f"×{r[0]:.3f} [{r[1]:.3f}, {r[2]:.3f}]" if r else "–"


def crossval(folds: list[dict]) -> dict:
    rows, subjects = pool(folds, HELD)
    s = summarise(rows, subjects)
    trows, tsubj = pool(folds, TRAIN)
    t = summarise(trows, tsubj)
    per_subject = {}
    for name in dict.fromkeys(subjects):
        idx = [i for i, x in enumerate(subjects) if x == name]
        sub = {k: [rows[k][i] for i in idx] for k in rows}
        per_subject[name] = {"n": len(idx), "mean_interp_mm": float(np.mean(sub["mean"])),
                             **{f"{k}/mean": float(np.mean(sub[k]) / np.mean(sub[ref])) for k, ref in RATIOS.items()
                                if k in sub}}
    per_fold = []
    for d in folds:
        fs = d[HELD]["summary"]
        per_fold.append({"path": d["path"], "subjects": sorted(set(d[HELD]["subjects"])),
                         "mean_interp_mm": fs["mean"][0],
                         **{f"{k}/mean": fs[f"{k}/mean"][0] for k in ("shrunk", "tm_t1", "tm_mean", "tm_t0")},
                         "gap_t0": fs["tm_t0"][0] / d[TRAIN]["summary"]["tm_t0"][0]})
    gap = {"ours_t0": s["tm_t0"][0] / t["tm_t0"][0], "ours_t1": s["tm_t1"][0] / t["tm_t1"][0],
           "ours_mean": s["tm_mean"][0] / t["tm_mean"][0], "mean_interp": s["mean"][0] / t["mean"][0]}
    if "mean_in" in s and "mean_in" in t:   # folds scored since session 14
        gap["mean_interp_in_sample"] = s["mean_in"][0] / t["mean_in"][0]
    # which subjects the training rows pooled (bench_generalisation --training-subjects "first" scores the
    # same few low-numbered subjects in every fold; "all" spreads them over every subject)
    training_rows = {name: tsubj.count(name) for name in sorted(set(tsubj))}
    return {"folds": [d["path"] for d in folds], "settings": {k: folds[0].get(k) for k in ("samples", "sampler", "anchor", "vary")},
            "held-out": s, "training": t, "per_fold": per_fold, "per_subject": per_subject, "gap": gap,
            "training_rows": training_rows,
            "training_subjects": sorted({str(d.get("training_subjects", "first")) for d in folds}),
            "items": sorted({str(d.get("items", "stride")) for d in folds}),
            "expressions": {split: _expressions(folds, split) for split in (HELD, TRAIN)}}


def _expressions(folds: list[dict], split: str) -> dict | None:
    """How often each expression was scored in ``split``, pooled (None for folds scored before
    session 20, whose JSONs do not name them)."""
    if not all("expressions" in d[split] for d in folds):
        return None
    names = [e for d in folds for e in d[split]["expressions"]]
    return {e: names.count(e) for e in sorted(set(names))}


COMPARED = {"tm_t1": "τ = 1", "tm_mean": "mean of the takes", "tm_t0": "τ = 0", "own_t1": "own signal, τ = 1",
            "own_mean": "own signal, mean of the takes", "div": "diversity (mm)", "apex_t0": "apex, τ = 0",
            "apex_t1": "apex, τ = 1", "tm_mean_rms": "RMS, mean of the takes", "tm_t0_rms": "RMS, τ = 0",
            "ts_t1": "varied takes, τ = 1", "ts_mean": "varied takes, mean", "ts_div": "varied takes, diversity"}


def _by_subjects(folds: list[dict]) -> dict:
    return {tuple(sorted(set(d[HELD]["subjects"]))): d for d in folds}


def compare(folds: list[dict], base: list[dict]) -> dict:
    """Row by row, ``folds`` / ``base`` on the same held-out animations: the paired ratio of means
    over all pooled animations with its interval over subjects (a cluster bootstrap)."""
    fa, fb = _by_subjects(folds), _by_subjects(base)
    if set(fa) != set(fb):
        raise CrossValError("--against: the two sets of folds hold out different subjects "
                            f"({sorted(map(','.join, fa))} against {sorted(map(','.join, fb))})")
    order = sorted(fa)
    for key in order:
        a, b = fa[key][HELD], fb[key][HELD]
        same = a["subjects"] == b["subjects"] and np.allclose(a["rows"]["mean"], b["rows"]["mean"], rtol=1e-6)
        if "items" in a and "items" in b:
            same = same and a["items"] == b["items"]
        if not same:
            raise CrossValError(f"--against: {fb[key]['path']} scored other held-out animations than "
                                f"{fa[key]['path']} (rerun both with the same --max-items and data)")
    rows, subjects = pool([fa[k] for k in order], HELD)
    brows, _ = pool([fb[k] for k in order], HELD)
    out = {}
    for k in COMPARED:
        if k in rows and k in brows and np.mean(brows[k]) > 0:
            out[k] = ratio_ci(rows[k], brows[k], subjects)
    if all(k in r for r in (rows, brows) for k in ("div", "gt_spread")):
        out["div/gt_spread"] = (float(np.mean(rows["div"]) / np.mean(rows["gt_spread"])),
                                float(np.mean(brows["div"]) / np.mean(brows["gt_spread"])))
    return {"against": [fb[k]["path"] for k in order], "n": len(subjects), "n_subjects": len(set(subjects)),
            "ratios": out}


def compare_report(cmp: dict) -> str:
    out = [f"\nagainst {', '.join(cmp['against'])}: these folds / those, paired on the same {cmp['n']} held-out "
           f"animations, interval over {cmp['n_subjects']} subjects"]
    for k, r in cmp["ratios"].items():
        if k in COMPARED:
            out.append(f"  {COMPARED[k]:32s} {_fmt(r)}")
    if "div/gt_spread" in cmp["ratios"]:
        a, b = cmp["ratios"]["div/gt_spread"]
        out.append(f"  {'diversity / spread':32s} {a:.3f} against {b:.3f}")
    return "\n".join(out)


def report(res: dict) -> str:
    s, out = res["held-out"], []
    st = res["settings"]
    out.append(f"{len(res['folds'])} folds, {s['n']} held-out animations of {s['n_subjects']} subjects "
               f"({st['samples']} takes, {st['sampler']}, anchor {st['anchor']})")
    out.append("pooled held-out rows: mm [over animations]; ratio to mean interpolation, paired: "
               "[over animations] [over subjects]")
    for k, label in LABELS.items():
        if k not in s:
            continue
        m, lo, hi = s[k]
        r, rs = s.get(f"{k}/mean"), s.get(f"{k}/mean@subjects")
        tail = f"   {_fmt(r)}  subjects [{rs[1]:.3f}, {rs[2]:.3f}]" if r else ""
        out.append(f"  {label:52s} {m:.3f} [{lo:.3f}, {hi:.3f}]{tail}")
    for key, label in (("div", "diversity / ground-truth spread"), ("ts_div", "… of the varied takes (--vary)")):
        if f"{key}/gt_spread" in s:
            d, ds = s[f"{key}/gt_spread"], s.get(f"{key}/gt_spread@subjects")
            out.append(f"  {label:52s} {_fmt(d)[1:]}  subjects [{ds[1]:.3f}, {ds[2]:.3f}]")
    out.append("\nper fold (held-out): mean interp mm | shrunk | τ = 1 | mean of takes | τ = 0 | held-out/training τ = 0")
    for f in res["per_fold"]:
        out.append(f"  {','.join(f['subjects'])}: {f['mean_interp_mm']:.3f} | ×{f['shrunk/mean']:.3f} | "
                   f"×{f['tm_t1/mean']:.3f} | ×{f['tm_mean/mean']:.3f} | ×{f['tm_t0/mean']:.3f} | {f['gap_t0']:.3f}")
    out.append("\nper held-out subject: mean interp mm | shrunk | median | τ = 1 | mean of takes | τ = 0")
    for name, p in res["per_subject"].items():
        out.append(f"  {name}: {p['mean_interp_mm']:.3f} | ×{p['shrunk/mean']:.3f} | ×{p['median/mean']:.3f} | "
                   f"×{p['tm_t1/mean']:.3f} | ×{p['tm_mean/mean']:.3f} | ×{p['tm_t0/mean']:.3f}")
    g = res["gap"]
    out.append(f"\nheld-out / training subjects (pooled): Ours τ = 0 {g['ours_t0']:.3f}, τ = 1 {g['ours_t1']:.3f}, "
               f"mean of takes {g['ours_mean']:.3f}; mean interpolation {g['mean_interp']:.3f} (leave-one-out)"
               + (f", {g['mean_interp_in_sample']:.3f} (in-sample, as a face-blind model fits its training set)"
                  if "mean_interp_in_sample" in g else ""))
    for split, ex in res["expressions"].items():
        if ex:
            out.append(f"  {split}: {len(ex)} expressions scored, {min(ex.values())}–{max(ex.values())} animations each "
                       f"(--items {'/'.join(res['items'])})")
    tr = res["training_rows"]
    out.append(f"  training rows: {sum(tr.values())} animations of {len(tr)} subjects, most {max(tr.values())} of one "
               f"(--training-subjects {'/'.join(res['training_subjects'])}; 'all' spreads them over every subject)")
    tm, t1, dv = s["tm_mean/mean@subjects"], s["tm_t1/mean@subjects"], s["div/gt_spread@subjects"]
    verdict = lambda ok, unsure: "met" if ok else ("not established" if unsure else "not met")  # noqa: E731
    mg = res.get("matched_gap")
    if mg:
        out.append(f"\nheld-out / training on the same {mg['n']} performances ({mg['n_subjects']} subjects; each "
                   "training row scored by a fold that trained on it), paired, interval over subjects:")
        names = {"tm_t0": "Ours, τ = 0", "tm_t1": "Ours, τ = 1", "tm_mean": "Ours, mean of takes",
                 "own_mean": "Ours (own signal), mean of takes", "mean": "mean interpolation, leave-one-out",
                 "mean_in": "mean interpolation, in-sample"}
        for k, label in names.items():
            if k in mg:
                out.append(f"  {label:36s} {_fmt(mg[k])}")
    out.append("\nissue #13's targets, against the intervals over subjects:")
    out.append(f"  sample mean <= 0.90 x mean interpolation: ×{tm[0]:.3f} [{tm[1]:.3f}, {tm[2]:.3f}] -> "
               f"{verdict(tm[2] <= 0.90, tm[1] <= 0.90)}")
    out.append(f"  τ = 1 <= 1.2 x mean interpolation: ×{t1[0]:.3f} [{t1[1]:.3f}, {t1[2]:.3f}] -> "
               f"{verdict(t1[2] <= 1.2, t1[1] <= 1.2)}")
    out.append(f"  held-out / training <= 1.15 (τ = 0): {g['ours_t0']:.3f} -> {'met' if g['ours_t0'] <= 1.15 else 'not met'}"
               + (" (other subjects and expressions in each split)" if mg else ""))
    if mg and "tm_t0" in mg:
        r = mg["tm_t0"]
        out.append(f"  … on the same performances (matched, τ = 0): ×{r[0]:.3f} [{r[1]:.3f}, {r[2]:.3f}] -> "
                   f"{verdict(r[2] <= 1.15, r[1] <= 1.15)}")
    out.append(f"  diversity >= 0.5 x the spread: ×{dv[0]:.3f} [{dv[1]:.3f}, {dv[2]:.3f}] -> "
               f"{verdict(dv[1] >= 0.5, dv[2] >= 0.5)}")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folds", nargs="+", help="bench_generalisation.py --json outputs, one per fold")
    ap.add_argument("--against", nargs="+", default=None, metavar="FOLD_JSON",
                    help="another configuration's fold JSONs on the same animations: paired ratios of every row")
    ap.add_argument("--plan-matched", default=None, metavar="PLAN_JSON",
                    help="write which fold scores which held-out animation as a training row (for "
                         "bench_generalisation.py --training-pairs) and stop")
    ap.add_argument("--matched", nargs="+", default=None, metavar="TRAINING_JSON",
                    help="the training rows scored on that plan, one JSON per fold: the held-out / training "
                         "gap on the same performances, with its interval over subjects")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    try:
        folds = load_folds(a.folds)
        if a.plan_matched:
            from animateme.utils import write_json_atomic

            plan = matched_plan(folds)
            write_json_atomic(a.plan_matched, plan)
            print(f"{a.plan_matched}: " + "; ".join(f"{k}: {len(v)} training rows" for k, v in plan["folds"].items()))
            return 0
        base = load_folds(a.against) if a.against else None
        res = crossval(folds)
        if base is not None:
            res["compare"] = compare(folds, base)
        if a.matched:
            res["matched_gap"] = matched_gap(folds, load_matched(a.matched, folds))
    except CrossValError as e:
        print(f"bench_crossval: {e}", file=sys.stderr)
        return 2
    print(report(res))
    if "compare" in res:
        print(compare_report(res["compare"]))
    if a.json:
        from animateme.utils import write_json_atomic

        write_json_atomic(a.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
