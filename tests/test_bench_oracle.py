"""benchmarks/bench_oracle.py: the oracle given the face, and the bound it extrapolates."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_oracle as bo  # noqa: E402


def test_extrapolate_recovers_the_intercept():
    m = [4, 8, 16]
    assert bo.extrapolate(m, [0.5 + 0.8 / k for k in m]) == pytest.approx(0.5, abs=1e-12)
    assert bo.extrapolate([2, 4], [1.0, 1.0]) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        bo.extrapolate([4, 4], [1.0, 2.0])


def test_group_estimates_split_the_samples_into_disjoint_groups():
    x = np.random.default_rng(0).normal(size=(8, 3, 5, 3))
    est = bo.group_estimates(x, lambda s: s.mean(0))
    assert sorted(est) == [2, 4, 8] and [len(est[m]) for m in (8, 4, 2)] == [1, 2, 4]
    assert np.allclose(np.mean(est[2], axis=0), est[8][0]) and np.allclose(est[4][1], x[4:].mean(0))
    err = bo.group_errors(est, np.zeros((3, 5, 3)))
    assert err[8] < err[2]                      # the mean of 8 draws is nearer their centre
    assert err["inf"] == pytest.approx(bo.extrapolate([2, 4, 8], [err[2], err[4], err[8]]))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from animateme.data import synthetic as S
    from animateme.data.prepare import PrepareConfig, prepare_path

    root = tmp_path_factory.mktemp("oracle")
    S.synthesize_dataset(root / "synth", subjects=4, vertices=300, expressions=["high_smile"], frames=30)
    prepare_path(root / "synth", root / "p.npz", PrepareConfig(frames=12, test_subjects=("Synth_001_XL",)))
    return root


def test_oracle_rows_on_a_tiny_synthetic_set(tiny, capsys):
    from animateme.data.prepare import PreparedDataset

    out = tiny / "o.json"
    assert bo.main(["--synth", str(tiny / "synth"), "--data", str(tiny / "p.npz"), "--clones", "4",
                    "--population", "4", "--vertex-fraction", "0.5", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    rows = res["rows"]
    assert res["animations"] == 1 and res["subjects"] == ["Synth_001_XL"]
    assert rows["self"]["mm"] == pytest.approx(0.0, abs=1e-6)        # the clones' preparation matches
    ds = PreparedDataset.load(tiny / "p.npz")
    nv = ds.deformations.shape[2]
    keep = np.sort(np.random.default_rng(0).choice(nv, int(round(0.5 * nv)), replace=False))
    assert res["vertices_scored"] == len(keep) < nv
    te = np.asarray(ds.is_test)
    mean = ds.deformations[~te].mean(0)[:, keep]
    want = np.linalg.norm(mean - ds.deformations[te][0][:, keep], axis=-1).mean() * 1e3
    assert rows["mean"]["mm"] == pytest.approx(want, rel=1e-5)      # mean interpolation, scored as the report does
    assert rows["mean"]["mm"] > 0.1
    per = res["per_animation"]
    for k in ("oracle_median", "oracle_median_half", "oracle_median_quarter", "pop_median", "pop_median_inf"):
        assert np.isfinite(per[k]).all() and per[k][0] > 0
    assert per["oracle_median_inf"][0] == pytest.approx(
        bo.extrapolate([1, 2, 4], [per["oracle_median_quarter"][0], per["oracle_median_half"][0],
                                   per["oracle_median"][0]]))
    assert "the bound" in capsys.readouterr().out


def test_too_few_clones_is_refused(tiny, capsys):
    with pytest.raises(SystemExit) as e:
        bo.main(["--synth", str(tiny / "synth"), "--data", str(tiny / "p.npz"), "--clones", "2"])
    assert e.value.code != 0 and "--clones" in capsys.readouterr().err
