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
