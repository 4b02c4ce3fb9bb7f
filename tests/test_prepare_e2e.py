"""End to end: synthesise a tiny dataset -> read -> prepare (API and CLI) -> load."""
from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from animateme.cli import app
from animateme.data.coma import read_dataset
from animateme.data.prepare import PrepareConfig, PreparedDataset, prepare_dataset
from animateme.data.synthetic import synthesize_dataset

EXPRS = ["eyebrow", "high_smile", "mouth_open"]


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    meta = synthesize_dataset(root, subjects=3, seed=1, vertices=400, expressions=EXPRS, frames=40)
    return root, meta


def test_synthetic_read_prepare_load(synth, tmp_path):
    root, meta = synth
    raw = read_dataset(root)
    ds = prepare_dataset(raw, PrepareConfig(frames=20, seed=0))
    assert ds.num_animations == 9 and ds.num_frames == 20 and ds.classes == EXPRS
    assert ds.num_vertices == meta["vertices"]
    assert len(ds.test_subjects) == 1 and len(ds.train_subjects) == 2      # 0.25 of 3 -> 1
    assert set(ds.test_subjects).isdisjoint(ds.train_subjects)
    # apex near the synthetic ground truth (1-based file numbers in meta.json)
    truth = {(s["subject"], s["expression"]): s for s in meta["sequences"]}
    for name, apex in zip(ds.names, ds.apex_frame):
        t = truth[tuple(name.split("/"))]
        assert t["apex_start"] - 6 <= apex + 1 <= t["apex_end"], name
    # rigid head motion was removed: reported rotation is of the size the synthesiser applied
    rig = ds.stats["rigid"]
    applied = max(s["head_rotation_deg_max"] for s in meta["sequences"])
    assert 0.2 < rig["rotation_deg_max"] <= applied + 0.3
    for c in range(3):
        assert ds.extremeness[ds.label == c].max() == 1.0
    p = ds.progression
    assert np.all(p[:, 0] == 0) and np.all(p[:, -1] == 1) and np.all(np.diff(p, axis=1) >= 0)

    path = ds.save(tmp_path / "prepared.npz")
    back = PreparedDataset.load(path)
    assert np.array_equal(back.deformations, ds.deformations)
    assert back.names == ds.names and back.template == ds.template
    sig = back.expression_signal("global")
    assert sig.shape == (9, 20, 3) and sig.max() == 1.0


def test_prepare_folder_reads_prepares_and_saves(synth, tmp_path):
    """The library call behind `data prepare`: the same dataset as read + prepare, saved, with
    its progress stages and timings."""
    root, _ = synth
    cfg = PrepareConfig(frames=12, seed=0)
    seen = []
    from animateme.data.prepare import prepare_folder

    res = prepare_folder(root, tmp_path / "f.npz", cfg, progress=lambda st, i, n: seen.append((st, i, n)))
    ref = prepare_dataset(read_dataset(root), cfg)
    assert res.path == tmp_path / "f.npz" and res.path.is_file()
    back = PreparedDataset.load(res.path)
    assert np.array_equal(back.deformations, ref.deformations) and np.array_equal(res.dataset.label, ref.label)
    assert {st for st, _, _ in seen} <= {"reading sequences", "preparing sequences"}   # a cached read: none
    assert ("preparing sequences", 9, 9) in seen
    assert res.total_s == pytest.approx(res.read_s + res.prepare_s + res.save_s) and min(
        res.read_s, res.prepare_s, res.save_s) >= 0


def test_cli_prepare(synth, tmp_path):
    root, meta = synth
    names = [s["name"] for s in meta["subjects"]]
    out = tmp_path / "p.npz"
    runner = CliRunner()
    res = runner.invoke(app, ["data", "prepare", str(root), "--out", str(out), "--frames", "12",
                              "--test-subjects", names[2]])
    assert res.exit_code == 0, res.output
    for word in ("animations", "train subjects", "test subjects", "rigid motion removed",
                 "rotation mean", "time"):
        assert word in res.output
    ds = PreparedDataset.load(out)
    assert ds.test_subjects == [names[2]] and ds.num_frames == 12 and ds.config.align
    side = json.loads((tmp_path / "p.npz.json").read_text())
    assert side["stats"]["test_subjects"] == [names[2]]

    res = runner.invoke(app, ["data", "prepare", str(root), "--out", str(tmp_path / "n.npz"),
                              "--no-align", "--test-fraction", "0.34", "--seed", "2"])
    assert res.exit_code == 0, res.output
    assert "none (--no-align)" in res.output
    raw_ds = PreparedDataset.load(tmp_path / "n.npz")
    assert not raw_ds.config.align and raw_ds.stats["rigid"]["rotation_deg_max"] == 0.0
    # without alignment the head motion (mm) stays in the deformations: even the 10 % least
    # displaced vertices move at the apex; aligned, they stay at the noise level (0.15 mm)
    def p10_mm(d):
        return np.percentile(np.linalg.norm(d.deformations[:, -1], axis=-1), 10, axis=1).mean() * 1e3

    assert p10_mm(ds) < 0.5 and p10_mm(raw_ds) > 1.0

    res = runner.invoke(app, ["data", "prepare", str(root), "--out", str(tmp_path / "x.npz"),
                              "--test-subjects", names[0], "--test-fraction", "0.3"])
    assert res.exit_code != 0 and isinstance(res.exception, Exception)
    assert "found both" in str(res.exception)


def test_cli_prepare_extremeness_from_landmarks(synth, tmp_path, capsys):
    """--extremeness landmarks: the apex displacement of the 68 landmarks (from the dataset's
    meta.json) normalised per class over the training animations, as the paper's supplementary."""
    root, meta = synth
    runner = CliRunner()
    res = runner.invoke(app, ["data", "prepare", str(root), "--out", str(tmp_path / "v.npz"), "--frames", "12"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["data", "prepare", str(root), "--out", str(tmp_path / "l.npz"), "--frames", "12",
                              "--extremeness", "landmarks"])
    assert res.exit_code == 0, res.output
    v, lm_ds = PreparedDataset.load(tmp_path / "v.npz"), PreparedDataset.load(tmp_path / "l.npz")
    np.testing.assert_array_equal(v.deformations, lm_ds.deformations)  # only the extremeness changes
    lm = np.asarray(meta["landmarks"])
    assert lm_ds.config.extremeness == "landmarks" and lm_ds.config.landmarks == lm.tolist()
    mag = np.linalg.norm(lm_ds.deformations[:, -1, lm].astype(np.float64), axis=-1).mean(1)
    train = ~np.asarray(lm_ds.is_test)
    for c in range(lm_ds.num_classes):
        sel = np.asarray(lm_ds.label) == c
        want = np.minimum(mag[sel] / mag[sel & train].max(), 1.0)  # held-out ones capped at 1
        np.testing.assert_allclose(lm_ds.extremeness[sel], want, rtol=1e-5)
    assert np.abs(lm_ds.extremeness - v.extremeness).max() > 1e-3
    # an explicit list works; a bad one and a missing source are one-line errors
    res = runner.invoke(app, ["data", "prepare", str(root), "--out", str(tmp_path / "e.npz"), "--frames", "12",
                              "--extremeness", "landmarks", "--landmarks", "0,1,2"])
    assert res.exit_code == 0, res.output
    from animateme.cli import main

    def fails(args, words):
        with pytest.raises(SystemExit) as e:
            main(["data", "prepare", *args, "--quiet"])
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.startswith("error:") and len(err.strip().splitlines()) == 1, err
        assert all(w in err for w in words), err

    fails([str(root), "--out", str(tmp_path / "f.npz"), "--extremeness", "landmarks", "--landmarks", "0,999999"],
          ["landmarks", "999999"])
    assert not (tmp_path / "f.npz").exists()
    bare = tmp_path / "bare"
    bare.mkdir()
    fails([str(bare), "--out", str(tmp_path / "g.npz"), "--extremeness", "landmarks"], ["meta.json"])
    fails([str(root), "--out", str(tmp_path / "h.npz"), "--landmarks", "0,1"], ["--extremeness landmarks"])
    fails([str(root), "--out", str(tmp_path / "i.npz"), "--extremeness", "apex"], ["extremeness"])
