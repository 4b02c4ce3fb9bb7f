"""benchmarks/bench_crossval.py: pooling per-fold bench_generalisation JSONs, intervals over subjects."""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_crossval as cv  # noqa: E402
import bench_generalisation as bg  # noqa: E402

KEYS = ("mean", "shrunk", "tm_t1", "tm_mean", "tm_t0", "own_t1", "own_mean", "div", "gt_spread", "apex_t0",
        "apex_t1", "median", "mean_rms", "median_rms", "tm_mean_rms", "tm_t0_rms")


def fold(subjects, scale, n_per=6, seed=0, t0=0.8):
    """A fake bench_generalisation JSON: mean interpolation scores ``scale`` mm on every animation of a
    subject; Ours' mean of takes 0.8x, its τ = 0 take ``t0``x, everything else 1x."""
    rng = np.random.default_rng(seed)
    out = {"samples": 4, "sampler": "ddim-25, t_s = T", "anchor": True}
    for split, subj in (("held-out subjects", subjects), ("training subjects", [f"T{s}" for s in subjects])):
        names = [s for s in subj for _ in range(n_per)]
        base = np.array([scale[s] for s in subj for _ in range(n_per)]) * (1 + 0.01 * rng.standard_normal(len(names)))
        rows = {k: list(base) for k in KEYS}
        rows["tm_mean"] = list(0.8 * base)
        rows["tm_t0"] = list(t0 * base if split.startswith("held") else 0.8 * base)
        rows["div"] = list(0.6 * base)
        out[split] = {"rows": rows, "subjects": names, "summary": bg.summarise(rows, names)}
    return out


def test_crossval_pools_folds_with_intervals_over_subjects(tmp_path, capsys):
    scale = {"a": 0.4, "b": 0.6, "c": 0.8, "d": 1.2}
    paths = []
    for i, subj in enumerate((["a", "b"], ["c", "d"])):
        p = tmp_path / f"cv_{i}.json"
        p.write_text(json.dumps(fold(subj, {**scale, **{f"T{k}": v for k, v in scale.items()}}, seed=i,
                                     t0=0.8 if i == 0 else 1.2)))
        paths.append(str(p))
    out_json = tmp_path / "pooled.json"
    assert cv.main(paths + ["--json", str(out_json)]) == 0
    text = capsys.readouterr().out
    res = json.loads(out_json.read_text())
    s = res["held-out"]
    assert s["n"] == 24 and s["n_subjects"] == 4
    assert s["tm_mean/mean"][0] == pytest.approx(0.8, abs=1e-9)           # 0.8x on every animation
    assert s["tm_mean/mean@subjects"][1:] == pytest.approx([0.8, 0.8], abs=1e-9)
    assert s["div/gt_spread"][0] == pytest.approx(0.6, abs=1e-9)
    # τ = 0 is 0.8x on fold 0's subjects and 1.2x on fold 1's: pooled in between, and the interval
    # over 4 subjects is far wider than the one over 24 animations
    r, rs = s["tm_t0/mean"], s["tm_t0/mean@subjects"]
    assert 0.9 < r[0] < 1.15 and (rs[2] - rs[1]) > 2 * (r[2] - r[1])
    assert res["per_subject"]["a"]["tm_t0/mean"] == pytest.approx(0.8, abs=1e-9)
    assert res["per_subject"]["d"]["tm_t0/mean"] == pytest.approx(1.2, abs=1e-9)
    assert [f["tm_t0/mean"] for f in res["per_fold"]] == pytest.approx([0.8, 1.2], abs=1e-9)
    assert res["gap"]["mean_interp"] == pytest.approx(1.0, abs=0.02)
    assert res["training_rows"] == {"Ta": 6, "Tb": 6, "Tc": 6, "Td": 6}    # whose training rows were pooled
    assert "training rows: 24 animations of 4 subjects, most 6 of one" in text
    assert "sample mean <= 0.90 x mean interpolation: ×0.800 [0.800, 0.800] -> met" in text
    assert "diversity >= 0.5 x the spread: ×0.600" in text and "-> met" in text
    # folds scored before session 20 do not name their expressions; newer ones are counted
    assert res["expressions"] == {"held-out subjects": None, "training subjects": None} and res["items"] == ["stride"]
    for i, p in enumerate(paths):
        d = json.loads(Path(p).read_text())
        d["items"] = "balanced"
        for split in ("held-out subjects", "training subjects"):
            d[split]["expressions"] = [("smile", "brows", "open")[(j + i) % 3] for j in range(12)]
        Path(p).write_text(json.dumps(d))
    assert cv.main(paths + ["--json", str(out_json)]) == 0
    text = capsys.readouterr().out
    res = json.loads(out_json.read_text())
    assert res["expressions"]["held-out subjects"] == {"brows": 8, "open": 8, "smile": 8} and res["items"] == ["balanced"]
    assert "held-out subjects: 3 expressions scored, 8–8 animations each (--items balanced)" in text


def test_crossval_rejects_overlapping_or_old_folds(tmp_path, capsys):
    scale = {"a": 0.5, "b": 0.7, "Ta": 0.5, "Tb": 0.7}
    p1, p2, p3 = tmp_path / "1.json", tmp_path / "2.json", tmp_path / "3.json"
    p1.write_text(json.dumps(fold(["a", "b"], scale)))
    p2.write_text(json.dumps(fold(["b"], scale)))
    old = fold(["a"], scale)
    del old["held-out subjects"]["subjects"]
    p3.write_text(json.dumps(old))
    assert cv.main([str(p1), str(p2)]) == 2
    err = capsys.readouterr().err
    assert "subject b is also held out" in err and err.count("\n") == 1
    assert cv.main([str(p1), str(p3)]) == 2
    assert "rerun it with this version" in capsys.readouterr().err
    assert cv.main([str(p1)]) == 2
    assert "at least two" in capsys.readouterr().err
    varied = fold(["c"], {**scale, "c": 0.6, "Tc": 0.6})
    varied["vary"] = 0.5       # its varied-takes rows were drawn with another spread
    p4 = tmp_path / "4.json"
    p4.write_text(json.dumps(varied))
    assert cv.main([str(p1), str(p4)]) == 2
    assert "different settings (samples, sampler, anchor, vary)" in capsys.readouterr().err


def test_in_sample_class_mean_row_and_its_gap(tmp_path, capsys):
    """``mean_in`` is the class mean of every training animation: on a training animation exactly
    (n - 1) / n of the leave-one-out error, on a held-out one the same as mean interpolation; the
    pooled gap is reported beside the leave-one-out one."""
    from _nn_fixtures import tiny_dataset

    ds = tiny_dataset(n=8, subjects=4, classes=2, frames=6, seed=3)   # 3 training animations a class
    means, medians = bg.class_means(ds)
    n = 3
    for a in range(len(ds.label)):
        r = bg.class_mean_rows(ds, a, means, medians)
        if ds.is_test[a]:
            assert r["mean_in"] == pytest.approx(r["mean"], rel=1e-6)
        else:
            assert r["mean"] > 0 and r["mean_in"] == pytest.approx((n - 1) / n * r["mean"], rel=1e-5)
    scale = {"a": 0.5, "b": 0.7, "c": 0.9, "d": 1.1}
    paths = []
    for i, subj in enumerate((["a", "b"], ["c", "d"])):
        f = fold(subj, {**scale, **{f"T{k}": v for k, v in scale.items()}}, seed=i)
        for split, factor in (("held-out subjects", 1.0), ("training subjects", 0.8)):
            rows = f[split]["rows"]
            rows["mean_in"] = [factor * v for v in rows["mean"]]
            f[split]["summary"] = bg.summarise(rows, f[split]["subjects"])
        p = tmp_path / f"cv_{i}.json"
        p.write_text(json.dumps(f))
        paths.append(str(p))
    assert cv.main(paths) == 0
    text = capsys.readouterr().out
    m = re.search(r"mean interpolation ([0-9.]+) \(leave-one-out\), ([0-9.]+) \(in-sample", text)
    assert m and float(m.group(2)) == pytest.approx(float(m.group(1)) / 0.8, abs=2e-3)


def test_against_pairs_two_configurations_on_the_same_animations(tmp_path, capsys):
    """``--against``: every model row of one configuration over the same row of another, paired on
    the same held-out animations (folds matched by their held-out subjects, in any order), with an
    interval over subjects; folds that scored other animations are refused in one line."""
    scale = {"a": 0.4, "b": 0.6, "c": 0.8, "d": 1.2}
    full = {**scale, **{f"T{k}": v for k, v in scale.items()}}
    base, var = [], []
    for i, subj in enumerate((["a", "b"], ["c", "d"])):
        f = fold(subj, full, seed=i)
        p = tmp_path / f"base_{i}.json"
        p.write_text(json.dumps(f))
        base.append(str(p))
        g = json.loads(json.dumps(f))
        rows = g["held-out subjects"]["rows"]
        rows["div"] = [1.25 * v for v in rows["div"]]                      # 25% wider takes everywhere
        # the variant's τ = 1 take: 10% worse on fold 0's subjects, 10% better on fold 1's
        rows["tm_t1"] = [(1.1 if i == 0 else 0.9) * v for v in rows["tm_t1"]]
        g["held-out subjects"]["summary"] = bg.summarise(rows, g["held-out subjects"]["subjects"])
        p = tmp_path / f"var_{i}.json"
        p.write_text(json.dumps(g))
        var.append(str(p))
    out_json = tmp_path / "cmp.json"
    assert cv.main(var + ["--against", base[1], base[0], "--json", str(out_json)]) == 0
    text = capsys.readouterr().out
    r = json.loads(out_json.read_text())["compare"]["ratios"]
    assert r["div"] == pytest.approx([1.25, 1.25, 1.25], abs=1e-9)
    assert r["tm_mean"] == pytest.approx([1.0, 1.0, 1.0], abs=1e-9)
    lo, hi = r["tm_t1"][1:]
    assert lo < 0.95 and hi > 1.05 and 0.9 < r["tm_t1"][0] < 1.1     # a tie over subjects, not a gain
    assert r["div/gt_spread"] == pytest.approx([0.75, 0.6], abs=1e-9)
    assert "diversity (mm)                   ×1.250 [1.250, 1.250]" in text
    assert "diversity / spread               0.750 against 0.600" in text
    other = json.loads(Path(base[0]).read_text())
    other["held-out subjects"]["rows"]["mean"] = [1.5 * v for v in other["held-out subjects"]["rows"]["mean"]]
    p = tmp_path / "other.json"
    p.write_text(json.dumps(other))
    assert cv.main(var + ["--against", str(p), base[1]]) == 2
    err = capsys.readouterr().err
    assert "scored other held-out animations" in err and err.count("\n") == 1
    assert cv.main(var + ["--against", base[0], str(tmp_path / "3.json")]) == 2
    assert "expected a bench_generalisation.py --json output" in capsys.readouterr().err
    lone = fold(["a", "c"], full)
    q = tmp_path / "lone.json"
    q.write_text(json.dumps(lone))
    r2 = fold(["b", "d"], full, seed=1)
    q2 = tmp_path / "lone2.json"
    q2.write_text(json.dumps(r2))
    assert cv.main(var + ["--against", str(q), str(q2)]) == 2
    assert "hold out different subjects" in capsys.readouterr().err


def test_pick_training_items_first_or_all_subjects():
    """"first": every animation of the first N training subjects (the external protocol); "all":
    every training animation, so a --max-items stride reaches every training subject."""
    from _nn_fixtures import tiny_dataset

    ds = tiny_dataset(n=12, subjects=6, classes=2, frames=6)
    tr = np.asarray(ds.train_indices)
    train_subj = sorted({int(ds.subject[a]) for a in tr})
    assert len(train_subj) >= 3
    first = bg.pick_training_items(ds, 2)
    assert sorted({int(ds.subject[a]) for a in first}) == train_subj[:2]
    assert set(first) == {a for a in tr if int(ds.subject[a]) in train_subj[:2]}
    everything = bg.pick_training_items(ds, 2, "all")
    assert list(everything) == list(tr)
    strided = everything[:: max(1, len(everything) // len(train_subj))][: len(train_subj)]
    assert len({int(ds.subject[a]) for a in strided}) > 2       # more subjects than "first" holds
    with pytest.raises(ValueError, match="first.*all"):
        bg.pick_training_items(ds, 2, "some")


def test_pick_items_balanced_or_the_old_stride():
    """--items balanced (the default) scores every expression when --max-items allows; "stride"
    reproduces sessions <= 19's every-k-th pick; without --max-items every item is scored."""
    from _nn_fixtures import tiny_dataset

    ds = tiny_dataset(n=12, subjects=6, classes=3, frames=6)
    every = np.arange(len(ds.label))
    order = every[np.lexsort((ds.label, ds.subject))]                  # subject by subject, as prepared
    n_cls = len(set(ds.label.tolist()))
    assert n_cls == 3 and len(order) == 18
    k = n_cls
    bal = bg.pick_items(ds, order, k, "balanced")
    assert sorted(int(ds.label[a]) for a in bal) == list(range(n_cls))
    assert len({int(ds.subject[a]) for a in bal}) == k
    old = bg.pick_items(ds, order, k, "stride")
    assert list(old) == list(order[:: max(1, len(order) // k)][:k])
    assert len({int(ds.label[a]) for a in old}) == 1                    # every 6th of 6 x 3: one expression
    assert list(bg.pick_items(ds, order, None)) == list(order)
    with pytest.raises(ValueError, match="balanced.*stride"):
        bg.pick_items(ds, order, k, "every")


def _named_folds(n_folds=4, subj_per=2, expressions=("smile", "brows", "open")):
    """Fake fold JSONs holding out disjoint subjects, each subject performing every expression once;
    mean interpolation scores a subject-and-expression-dependent number, τ = 0 0.9x of it."""
    folds, scale = [], {}
    for f in range(n_folds):
        subj = [f"s{f}{i}" for i in range(subj_per)]
        names = [s for s in subj for _ in expressions]
        exprs = [e for _ in subj for e in expressions]
        base = np.array([0.3 + 0.2 * f + 0.1 * i + 0.05 * j for i in range(subj_per) for j in range(len(expressions))])
        scale.update({(s, e): v for s, e, v in zip(names, exprs, base)})
        rows = {k: list(base) for k in KEYS}
        rows["tm_t0"] = list(0.9 * base)
        d = {"samples": 4, "sampler": "ddim-25, t_s = T", "anchor": True, "seed": 0, "items": "balanced",
             "path": f"fold{f}.json"}
        # the unmatched training rows: other subjects' easy animations
        d["held-out subjects"] = {"rows": rows, "subjects": names, "expressions": exprs,
                                  "summary": bg.summarise(rows, names)}
        trows = {k: list(0.5 * base) for k in KEYS}
        d["training subjects"] = {"rows": trows, "subjects": [f"T{s}" for s in names], "expressions": exprs,
                                  "summary": bg.summarise(trows, names)}
        folds.append(d)
    return folds, scale


def test_matched_plan_scores_every_held_out_animation_once_elsewhere():
    """--plan-matched: every held-out (subject, expression) pair goes to exactly one other fold,
    and with equal folds every fold scores as many as it held out, from every other fold."""
    folds, _ = _named_folds(4, 2)
    plan = cv.matched_plan(folds)["folds"]
    keys = [bg.fold_key(d["held-out subjects"]["subjects"]) for d in folds]
    assert list(plan) == keys and [len(plan[k]) for k in keys] == [6, 6, 6, 6]
    held = [(s, e) for d in folds for s, e in zip(d["held-out subjects"]["subjects"],
                                                 d["held-out subjects"]["expressions"])]
    assigned = [tuple(p) for k in keys for p in plan[k]]
    assert sorted(assigned) == sorted(held)                      # each exactly once
    for f, k in enumerate(keys):
        own = set(folds[f]["held-out subjects"]["subjects"])
        assert not any(s in own for s, _ in plan[k])             # never scored by the fold that held it out
        sources = {next(g for g, d in enumerate(folds) if s in d["held-out subjects"]["subjects"]) for s, _ in plan[k]}
        assert sources == set(range(4)) - {f}                    # a few of every other fold's
    old = [dict(d, **{"held-out subjects": {k: v for k, v in d["held-out subjects"].items() if k != "expressions"}})
           for d in folds]
    with pytest.raises(cv.CrossValError, match="name the expressions"):
        cv.matched_plan(old)


def _matched_jsons(folds, plan, tmp_path, factor=1.25, swap=False):
    """Training-row JSONs on ``plan``: every pair's τ = 0 row is its held-out value / ``factor``,
    mean interpolation the same as held out."""
    held = {}
    for d in folds:
        h = d["held-out subjects"]
        for i, (s, e) in enumerate(zip(h["subjects"], h["expressions"])):
            held[(s, e)] = {k: h["rows"][k][i] for k in h["rows"]}
    paths = []
    for d in folds:
        key = bg.fold_key(d["held-out subjects"]["subjects"])
        pairs = [tuple(p) for p in plan[key]]
        rows = {k: [held[p][k] for p in pairs] for k in KEYS}
        rows["tm_t0"] = [held[p]["tm_t0"] / factor for p in pairs]
        if swap:
            rows["tm_t0"] = rows["tm_t0"][::-1]
        out = {"samples": 4, "sampler": "ddim-25, t_s = T", "anchor": True, "seed": 0, "training_subjects": "matched",
               "held_out": sorted(set(d["held-out subjects"]["subjects"])),
               "training subjects": {"rows": rows, "subjects": [p[0] for p in pairs],
                                     "expressions": [p[1] for p in pairs]}}
        p = tmp_path / f"m_{key}.json"
        p.write_text(json.dumps(out))
        paths.append(str(p))
    return paths


def test_matched_gap_pairs_each_held_out_animation_with_itself_in_training(tmp_path, capsys):
    """--matched: the held-out / training ratio on the same performances, paired, with its interval
    over subjects; the unmatched ratio of the same folds compares other animations (here 2x easier
    ones) and is far off; a pair scored by a model that held it out, or left unscored, is refused."""
    folds, _ = _named_folds(4, 2)
    fold_paths = []
    for d in folds:
        p = tmp_path / d["path"]
        p.write_text(json.dumps({k: v for k, v in d.items() if k != "path"}))
        fold_paths.append(str(p))
    plan_path = tmp_path / "plan.json"
    assert cv.main(fold_paths + ["--plan-matched", str(plan_path)]) == 0
    assert "6 training rows" in capsys.readouterr().out
    plan = json.loads(plan_path.read_text())["folds"]
    m = _matched_jsons(folds, plan, tmp_path)
    out = tmp_path / "pooled.json"
    assert cv.main(fold_paths + ["--matched", *m, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    res = json.loads(out.read_text())
    g = res["matched_gap"]
    assert g["n"] == 24 and g["n_subjects"] == 8
    assert g["tm_t0"] == pytest.approx([1.25, 1.25, 1.25], abs=1e-9)       # paired: every resample the same
    assert g["mean"] == pytest.approx([1.0, 1.0, 1.0], abs=1e-9)
    assert res["gap"]["ours_t0"] == pytest.approx(0.9 / 0.5, abs=1e-9)        # the unmatched rows: other animations
    assert "on the same performances (matched, τ = 0): ×1.250 [1.250, 1.250] -> not met" in text
    # pairs mixed up within a fold: the ratio of means stays, the paired interval does not
    swapped = _matched_jsons(folds, plan, tmp_path, swap=True)
    assert cv.main(fold_paths + ["--matched", *swapped, "--json", str(out)]) == 0
    capsys.readouterr()
    lo, hi = json.loads(out.read_text())["matched_gap"]["tm_t0"][1:]
    assert hi - lo > 0.05
    fine = _matched_jsons(folds, plan, tmp_path, factor=1.0)
    assert cv.main(fold_paths + ["--matched", *fine]) == 0
    assert "(matched, τ = 0): ×1.000 [1.000, 1.000] -> met" in capsys.readouterr().out
    assert cv.main(fold_paths + ["--matched", *m[:3]]) == 2                  # one fold's rows missing
    err = capsys.readouterr().err
    assert "have no training row" in err and err.count("\n") == 1
    bad = json.loads(Path(m[0]).read_text())
    bad["held_out"] = sorted(set(bad["training subjects"]["subjects"][:1]) | set(folds[0]["held-out subjects"]["subjects"]))
    Path(m[0]).write_text(json.dumps(bad))
    assert cv.main(fold_paths + ["--matched", *m]) == 2
    assert "which is no fold's held-out set" in capsys.readouterr().err
    bad["held_out"] = sorted(set(folds[1]["held-out subjects"]["subjects"]))   # its rows include fold 1's subjects
    Path(m[0]).write_text(json.dumps(bad))
    assert cv.main(fold_paths + ["--matched", *m]) == 2
    assert "was held out by its model" in capsys.readouterr().err
    other = json.loads(Path(m[1]).read_text())
    other["samples"] = 2
    Path(m[1]).write_text(json.dumps(other))
    assert cv.main(fold_paths + ["--matched", m[1]]) == 2
    assert "other settings" in capsys.readouterr().err


def test_matched_training_items_reads_the_plan_for_this_fold():
    from _nn_fixtures import tiny_dataset

    ds = tiny_dataset(n=12, subjects=4, classes=3, frames=6)             # S3 held out
    assert bg.held_out_subjects(ds) == ["S3"]
    plan = {"folds": {"S3": [["S1", "eyebrow"], ["S0", "bareteeth"]], "S0": [["S3", "cheeks_in"]]}}
    got = bg.matched_training_items(ds, plan)
    assert [(ds.subjects[int(ds.subject[a])], ds.classes[int(ds.label[a])]) for a in got] == \
        [("S1", "eyebrow"), ("S0", "bareteeth")]
    assert not ds.is_test[got].any()
    with pytest.raises(ValueError, match="entry for the held-out subjects S3"):
        bg.matched_training_items(ds, {"folds": {"S0": []}}, "plan.json")
    with pytest.raises(ValueError, match="S3 performing cheeks_in is not a training animation"):
        bg.matched_training_items(ds, {"folds": {"S3": [["S3", "cheeks_in"]]}})
    with pytest.raises(ValueError, match=r"\[subject, expression\] pairs"):
        bg.matched_training_items(ds, {"folds": {"S3": ["S1"]}})


@pytest.fixture(scope="module")
def tiny_fold(tmp_path_factory):
    """A 4-subject tiny dataset (S3 held out) saved as a file, and a 10-step model trained on it."""
    from _nn_fixtures import tiny_dataset
    from animateme.diffusion.schedule import ScheduleConfig
    from animateme.nn import DenoiserConfig
    from animateme.train import TrainConfig, train

    tmp = tmp_path_factory.mktemp("fold")
    ds = tiny_dataset(n=12, subjects=4, classes=3, frames=6)
    data = tmp / "d.npz"
    ds.save(data)
    cfg = TrainConfig(steps=10, batch_size=8, log_every=5, checkpoint_every=0, warmup_steps=2, seed=0, threads=1,
                      model=DenoiserConfig(channels=(8, 8, 8), time_dim=16, index_embedding_dim=4),
                      schedule=ScheduleConfig(num_steps=20))
    return data, train(ds, tmp / "run", cfg)


def test_generalisation_scores_a_plan_s_training_rows_only(tmp_path, tiny_fold):
    """bench_generalisation.py --training-pairs PLAN --splits training: exactly the plan's pairs as
    training rows, no held-out rows, the fold named in the JSON; a plan without this fold, or
    --splits training without a plan, is refused before any scoring."""
    data, ckpt = tiny_fold
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"folds": {"S3": [["S2", "eyebrow"], ["S0", "bareteeth"]]}}))
    out = tmp_path / "m.json"
    assert bg.main(["--data", str(data), "--ckpt", str(ckpt), "--samples", "2", "--steps", "3",
                    "--training-pairs", str(plan), "--splits", "training", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert "held-out subjects" not in res and res["training_subjects"] == "matched" and res["held_out"] == ["S3"]
    t = res["training subjects"]
    assert list(zip(t["subjects"], t["expressions"])) == [("S2", "eyebrow"), ("S0", "bareteeth")]
    assert len(t["rows"]["tm_t0"]) == 2 and all(v > 0 for v in t["rows"]["tm_t0"])
    plan.write_text(json.dumps({"folds": {"S1": []}}))
    with pytest.raises(SystemExit) as e:
        bg.main(["--data", str(data), "--ckpt", str(ckpt), "--training-pairs", str(plan), "--splits", "training"])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        bg.main(["--data", str(data), "--ckpt", str(ckpt), "--splits", "training"])


def test_extend_adds_only_the_varied_takes_to_an_earlier_run(tmp_path, tiny_fold, capsys):
    """--extend JSON --vary V: the earlier run's rows kept bit for bit, the varied takes' rows the
    same as a run that scores everything with --vary V; --splits held-out keeps its training rows
    as they were; other settings, no --vary, or another data file are refused in one line."""
    data, ckpt = tiny_fold
    base = ["--data", str(data), "--ckpt", str(ckpt), "--samples", "2", "--steps", "3", "--max-items", "2",
            "--training-subjects", "all"]
    j0, j1, j2 = tmp_path / "plain.json", tmp_path / "full.json", tmp_path / "ext.json"
    assert bg.main(base + ["--json", str(j0)]) == 0
    assert bg.main(base + ["--vary", "0.5", "--json", str(j1)]) == 0
    assert bg.main(base + ["--vary", "0.5", "--extend", str(j0), "--splits", "held-out", "--json", str(j2)]) == 0
    capsys.readouterr()
    plain, full, ext = (json.loads(p.read_text()) for p in (j0, j1, j2))
    h = "held-out subjects"
    assert ext["vary"] == 0.5 and ext["extended_from"] == str(j0) and ext[h]["items"] == plain[h]["items"]
    for k, v in plain[h]["rows"].items():
        assert ext[h]["rows"][k] == v                                   # kept as they were
    for k in ("ts_t1", "ts_mean", "ts_div"):
        assert ext[h]["rows"][k] == pytest.approx(full[h]["rows"][k], rel=1e-6) and min(ext[h]["rows"][k]) > 0
    assert ext["training subjects"] == plain["training subjects"]      # not re-scored
    assert "ts_div/gt_spread" in ext[h]["summary"]
    for extra, msg in ((["--extend", str(j0)], "expected --vary SPREAD too"),
                       (["--vary", "0.5", "--extend", str(j1)], "has varied takes already"),
                       (["--vary", "0.5", "--extend", str(j0), "--samples", "3"], "it was scored with"),
                       (["--splits", "held-out"], "expected --extend JSON too")):
        with pytest.raises(SystemExit) as e:
            bg.main(base + extra)
        assert e.value.code == 2 and msg in capsys.readouterr().err
    other = json.loads(j0.read_text())
    other[h]["rows"]["mean"] = [2 * v for v in other[h]["rows"]["mean"]]
    j3 = tmp_path / "other.json"
    j3.write_text(json.dumps(other))
    with pytest.raises(SystemExit):
        bg.main(base + ["--vary", "0.5", "--extend", str(j3)])
    assert "mean-interpolation rows differ" in capsys.readouterr().err


def test_temperature_scales_the_takes_not_the_mode_and_names_the_run(tmp_path, tiny_fold, capsys):
    """--temperature T: every take sampled at T (the τ = 1, own-signal and varied rows differ from
    a run at 1 and equal a hand-made draw at T), the τ = 0 row and the face-blind rows unchanged;
    the JSON names the temperature in its sampler, so --extend and bench_crossval keep runs at
    different temperatures apart; a temperature outside (0, 2] is refused in one line."""
    from animateme.checkpoint import load_checkpoint
    from animateme.data.prepare import PreparedDataset
    from animateme.generation import sample_deformations

    data, ckpt = tiny_fold
    base = ["--data", str(data), "--ckpt", str(ckpt), "--samples", "2", "--steps", "3", "--max-items", "2",
            "--vary", "0.5"]
    j1, j2 = tmp_path / "t1.json", tmp_path / "t2.json"
    assert bg.main(base + ["--json", str(j1)]) == 0
    assert bg.main(base + ["--temperature", "1.8", "--json", str(j2)]) == 0
    capsys.readouterr()
    r1, r2 = (json.loads(p.read_text()) for p in (j1, j2))
    assert r1["sampler"] == "ddim-3, t_s = T" and r2["sampler"] == "ddim-3, t_s = T, temperature 1.8"
    assert r1["temperature"] == 1.0 and r2["temperature"] == 1.8
    h = "held-out subjects"
    a, b = r1[h]["rows"], r2[h]["rows"]
    for k in ("mean", "median", "shrunk", "gt_spread", "tm_t0", "apex_t0"):
        assert a[k] == b[k]
    for k in ("tm_t1", "div", "own_t1", "ts_t1", "ts_div"):
        assert all(x != y for x, y in zip(a[k], b[k])), k
    assert np.mean(b["div"]) > 1.3 * np.mean(a["div"])                  # the noise is scaled by 1.8
    ds, model = PreparedDataset.load(data), load_checkpoint(ckpt)
    item = r2[h]["items"][0]
    tm = bg.training_mean_signals(ds, "global")[int(ds.label[item])]
    x = sample_deformations(model, ds.neutral[item], tm, samples=2, sampler="ddim", steps=3, seed=item,
                            branch_step=None, anchor=True, temperature=1.8)
    assert b["tm_t1"][0] == pytest.approx(float(np.mean([bg.spec_mm(s, ds.deformations[item]) for s in x])), rel=1e-6)
    with pytest.raises(SystemExit) as e:
        bg.main(base + ["--temperature", "0"])
    assert e.value.code == 2 and "--temperature" in capsys.readouterr().err
    plain = base[:-2] + ["--training-subjects", "all"]
    assert bg.main(plain + ["--json", str(tmp_path / "p.json")]) == 0
    with pytest.raises(SystemExit) as e:                                 # another temperature: another sampler
        bg.main(plain + ["--vary", "0.5", "--temperature", "1.8", "--extend", str(tmp_path / "p.json")])
    assert e.value.code == 2 and "temperature 1.8" in capsys.readouterr().err
