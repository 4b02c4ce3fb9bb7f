"""benchmarks/bench_real_takes.py: real performances as takes, brought to the signal a model is given."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_real_takes as rt  # noqa: E402


def timed_dataset(seed=0):
    """tiny_dataset with every performance e_a * P_a(k) * mode_c: its own amplitude and timing, one
    spatial pattern per class, so only timing and amplitude tell two performances apart."""
    from _nn_fixtures import tiny_dataset

    ds = tiny_dataset(n=8, subjects=5, classes=2, frames=10, seed=seed)
    rng = np.random.default_rng(seed)
    k = ds.progression.shape[1]
    u = np.linspace(0.0, 1.0, k)
    apex = ds.deformations[:, -1] / np.linalg.norm(ds.deformations[:, -1], axis=-1).max(axis=1)[:, None, None]
    modes = {c: apex[ds.label == c][0] for c in range(2)}
    for a in range(len(ds.label)):
        p = u ** rng.uniform(0.6, 1.8)                       # own onset speed, monotone, 0 -> 1
        e = rng.uniform(0.4, 1.0)
        ds.progression[a] = p
        ds.extremeness[a] = e
        ds.deformations[a] = (0.003 * e * p[:, None, None] * modes[int(ds.label[a])][None]).astype(np.float32)
    return ds


def test_retime_reads_a_performance_at_the_target_progression():
    k = 9
    own = np.linspace(0, 1, k) ** 2
    d = (own[:, None, None] * np.ones((1, 4, 3))).astype(np.float32)      # deformation = own progression
    target = np.linspace(0, 1, k)
    out = rt.retime(d, own, target)
    assert out[:, 0, 0] == pytest.approx(target, abs=0.02)                 # linear between frames
    assert rt.retime(d, own, own)[:, 0, 0] == pytest.approx(own, abs=1e-6)


def test_real_takes_differ_only_by_what_the_signal_does_not_pin():
    ds = timed_dataset()
    for c in range(2):
        tr = ds.train_indices[ds.label[ds.train_indices] == c]
        raw = rt.real_takes(ds, c, vary=1.0)
        assert np.array_equal(raw, ds.deformations[tr])                    # --vary 1: the performances
        pinned = rt.real_takes(ds, c, vary=0.0)
        spread = np.abs(pinned - pinned.mean(0)).max()
        assert spread < 0.03 * np.abs(raw - raw.mean(0)).max()             # same timing and amplitude
        half = rt.real_takes(ds, c, vary=0.5)
        d_half = np.linalg.norm(half - half.mean(0), axis=-1).mean()
        d_raw = np.linalg.norm(raw - raw.mean(0), axis=-1).mean()
        assert 0.2 * d_raw < d_half < 0.8 * d_raw
    rows = rt.score(ds, ds.test_indices, vary=0.0)
    assert max(rows["div"]) < 0.03 * max(rows["mean"])
    rows1 = rt.score(ds, ds.test_indices, vary=1.0)
    assert rows1["take_mean"] == pytest.approx(rows1["mean"], rel=1e-5)     # their mean is the class mean
    assert min(rows1["div"]) > 0.2 * min(rows1["mean"])


def test_cli_pools_folds_and_refuses_a_subject_held_out_twice(tmp_path, capsys):
    ds = timed_dataset(seed=1)
    p1 = tmp_path / "a.npz"
    ds.save(p1)
    ds2 = timed_dataset(seed=2)
    ds2.is_test = ds2.subject == 0                                         # another subject held out
    p2 = tmp_path / "b.npz"
    ds2.save(p2)
    out = tmp_path / "r.json"
    assert rt.main(["--data", str(p1), "--data", str(p2), "--vary", "1", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "4 animations of 2 subjects" in text and "×1.000 [1.000, 1.000]" in text
    res = json.loads(out.read_text())
    assert res["summary"]["n_subjects"] == 2 and len(res["rows"]["take"]) == 4
    assert res["summary"]["take_mean/mean"][0] == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(SystemExit):
        rt.main(["--data", str(p1), "--data", str(p1)])
    assert "held out by an earlier fold" in capsys.readouterr().err
    ds3 = timed_dataset(seed=3)
    ds3.is_test = (ds3.subject == 4) | (ds3.label == 1)                   # class 1: no training animation
    p3 = tmp_path / "c.npz"
    ds3.save(p3)
    with pytest.raises(SystemExit):
        rt.main(["--data", str(p3)])
    assert "expected training animations of every held-out class, but class 'cheeks_in'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        rt.main(["--data", str(p1), "--vary", "2"])
    assert "--vary: expected a spread in [0, 1], found 2.0" in capsys.readouterr().err


def test_max_items_picks_the_animations_bench_generalisation_scores(tmp_path):
    """--max-items spreads the picked animations over expressions, as bench_generalisation.py does;
    the old stride picked the same expression from every subject here."""
    from bench_generalisation import pick_items

    ds = timed_dataset(seed=3)
    ds.is_test = ds.subject <= 1                                           # two subjects held out
    test = np.asarray(ds.test_indices)
    order = np.lexsort((ds.label[test], ds.subject[test]))
    assert np.array_equal(order, np.arange(len(test)))                     # subject by subject, expression by expression
    p = tmp_path / "two.npz"
    ds.save(p)
    for how, classes in (("balanced", 2), ("stride", 1)):
        out = tmp_path / f"{how}.json"
        assert rt.main(["--data", str(p), "--max-items", "2", "--items", how, "--json", str(out)]) == 0
        picked = json.loads(out.read_text())["items"][str(p)]
        assert picked == [int(a) for a in pick_items(ds, test, 2, how)]
        assert len(picked) == 2 and len({int(ds.label[a]) for a in picked}) == classes
