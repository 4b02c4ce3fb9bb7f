"""animateme.evaluate.baselines: LSTM, MO3DGAN, mean interpolation — train, generate, save/load."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from animateme.errors import AnimateMeError
from animateme.evaluate import metrics as M
from animateme.evaluate.baselines import (fit_mean, load_baseline, make_config, train_baseline, train_lstm,
                                          train_mo3dgan)
from animateme.evaluate.baselines.mo3dgan import farthest_point_sampling, select_landmarks
from animateme.data.prepare import PreparedDataset
from animateme.evaluate.toy import toy_eval_data


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def data():
    return toy_eval_data(seed=1)


def _lstm_cfg(steps, lr=3e-3):
    return make_config("lstm", steps=steps, channels=[8, 16], latent=8, hidden=32, lr=lr)


def _gan_cfg(steps):
    return make_config("mo3dgan", steps=steps, channels=(8, 16), num_landmarks=12, noise_dim=8, gen_width=32,
                       critic_width=32, critic_steps=2, s2d_latent=16, gan_batch=16)


def test_mean_is_exact_with_one_training_animation_per_class(data):
    # training = the first animation of each class; test = exact copies of them for another subject
    train = np.array([np.flatnonzero(data.label == c)[0] for c in range(3)])
    test = np.arange(3) + data.label.size
    d = PreparedDataset.from_arrays(deformations=np.concatenate([data.deformations, data.deformations[train]]),
                                    label=np.concatenate([data.label, data.label[train]]),
                                    subject=np.concatenate([data.subject, np.full(3, 99)]),
                                    neutral=np.concatenate([data.neutral, data.neutral[train] + 0.01]),
                                    progression=np.concatenate([data.progression, data.progression[train]]),
                                    extremeness=np.concatenate([data.extremeness, data.extremeness[train]]),
                                    classes=data.classes, train_indices=train, test_indices=test)
    m = fit_mean(d)
    for a in test:
        g = m.generate(d.neutral[a], d.label[a], d.progression[a], 1.0, 2, 0)
        assert g.shape == (2, d.num_frames, d.num_vertices, 3)
        assert np.all(M.per_frame_error(g, d.deformations[a]) == 0.0)
    # with several training animations it is their per-class mean
    full = fit_mean(data)
    c0 = data.train_indices[data.label[data.train_indices] == 0]
    assert np.allclose(full.means[0], data.deformations[c0].mean(0), atol=1e-7)
    assert full.counts.tolist() == [8, 8, 8]


def test_lstm_trains_generates_and_round_trips(data, tmp_path):
    model = train_lstm(data, _lstm_cfg(80, lr=5e-3))
    a = int(data.test_indices[0])
    g = model.generate(data.neutral[a], data.label[a], data.progression[a], data.extremeness[a], 3, 0)
    assert g.shape == (3, data.num_frames, data.num_vertices, 3) and g.dtype == np.float32
    assert np.array_equal(g[0], g[2])  # deterministic
    assert model.log["lstm_loss"][-1][1] < model.log["lstm_loss"][0][1]
    # it learnt something: closer to the held-out animations than no motion at all
    err = np.mean([M.per_frame_error(model.generate(data.neutral[i], data.label[i], data.progression[i],
                                                    data.extremeness[i], 1, 0), data.deformations[i]).mean()
                   for i in data.test_indices])
    still = np.mean([M.per_frame_error(np.zeros_like(data.deformations[i]), data.deformations[i]).mean()
                     for i in data.test_indices])
    assert err < 0.6 * still
    path = model.save(tmp_path / "lstm.pt")
    blob = torch.load(path, weights_only=True)
    assert blob["kind"] == "lstm" and all(isinstance(v, (torch.Tensor, str)) for v in blob.values())
    again = load_baseline(path)
    assert np.allclose(again.generate(data.neutral[a], data.label[a], data.progression[a], data.extremeness[a], 1, 0),
                       g[:1], atol=1e-6)


def test_mo3dgan_trains_and_is_stochastic(data, tmp_path):
    model = train_mo3dgan(data, _gan_cfg(25))
    assert model.landmarks.shape == (12,) and model.landmark_source == "fps"
    a = int(data.test_indices[0])
    g = model.generate(data.neutral[a], data.label[a], data.progression[a], 1.0, 4, seed=3)
    assert g.shape == (4, data.num_frames, data.num_vertices, 3) and np.isfinite(g).all()
    # different noise -> different sequences; same seed -> same sequences
    assert M.diversity(g) > 1e-3
    lm1 = model.sample_landmarks(data.label[a], 2, seed=0)
    lm2 = model.sample_landmarks(data.label[a], 2, seed=1)
    assert lm1.shape == (2, data.num_frames, 12, 3) and not np.allclose(lm1, lm2)
    assert np.array_equal(model.generate(data.neutral[a], data.label[a], data.progression[a], 1.0, 4, seed=3), g)
    path = model.save(tmp_path / "gan.pt")
    torch.load(path, weights_only=True)
    again = load_baseline(path)
    assert np.allclose(again.generate(data.neutral[a], data.label[a], data.progression[a], 1.0, 4, seed=3), g, atol=1e-6)
    assert np.array_equal(again.landmarks, model.landmarks)


def test_landmark_selection(data):
    lm, src = select_landmarks(data, 10, landmarks=[1, 5, 7])
    assert src == "user" and lm.tolist() == [1, 5, 7]
    with pytest.raises(AnimateMeError, match="landmarks"):
        select_landmarks(data, 10, landmarks=[0, 100000])
    lm, src = select_landmarks(data, 10)
    assert src == "fps" and len(set(lm.tolist())) == 10
    # picks moving vertices only (motion above the median)
    motion = np.linalg.norm(data.deformations[data.train_indices].std(axis=(0, 1)), axis=-1)
    assert np.all(motion[lm] >= np.median(motion))
    pts = np.array([[0, 0, 0], [1, 0, 0], [0.1, 0, 0], [0.5, 0, 0]], float)
    assert farthest_point_sampling(pts, 3, 0).tolist() == [0, 1, 3]


def test_train_baseline_writes_safe_checkpoints(data, tmp_path):
    for kind in ("mean", "lstm", "mo3dgan"):
        path = train_baseline(kind, data, tmp_path / kind, steps=2,
                              config=None if kind == "mean" else (_lstm_cfg(2) if kind == "lstm" else _gan_cfg(2)))
        blob = torch.load(path, weights_only=True)
        assert blob["format"] == "animateme.baseline/1" and blob["kind"] == kind
        meta = json.loads((tmp_path / kind / "baseline.json").read_text())
        assert meta["kind"] == kind and meta["classes"] == data.classes
        b = load_baseline(tmp_path / kind)  # a folder works too
        g = b.generate(data.neutral[0], 1, data.progression[0], 1.0, 2, 0)
        assert g.shape == (2, data.num_frames, data.num_vertices, 3)
    with pytest.raises(AnimateMeError, match="baseline"):
        train_baseline("vae", data, tmp_path / "x")
    with pytest.raises(AnimateMeError, match="expected a baseline checkpoint"):
        load_baseline(tmp_path / "nothing.pt")


def test_cli_baseline_train_lstm(data, tmp_path):
    from typer.testing import CliRunner

    from animateme.cli import app

    prepared = tmp_path / "toy.npz"
    data.save(prepared)
    r = CliRunner().invoke(app, ["baseline", "train", "lstm", "--data", str(prepared), "--out", str(tmp_path / "l"),
                                 "--steps", "3"])
    assert r.exit_code == 0, r.output
    b = load_baseline(tmp_path / "l" / "baseline.pt")
    assert b.kind == "lstm" and b.config.ae_steps == 3 and b.config.lstm_steps == 3


@pytest.mark.parametrize("kind,stage", [("lstm", "lstm"), ("mo3dgan", "wgan-gp")])
def test_baseline_sigterm_then_resume_reproduces_the_uninterrupted_run(data, tmp_path, kind, stage):
    """The baselines' loops run on the training toolkit: SIGTERM saves the training state
    (InterruptGuard -> TrainingInterrupted), resume continues bit for bit (weights, optimizer,
    generator), the CSV log (MetricsLog) drops rows after the resumed step, the state is removed
    at the end; checkpoint_every writes it on schedule."""
    import csv
    import os
    import signal

    from animateme.training import TrainingInterrupted

    cfg = (make_config("lstm", steps=4, channels=[8, 16], latent=8, hidden=16, lr=3e-3, ae_steps=2) if kind == "lstm"
           else make_config("mo3dgan", steps=6, channels=(8, 16), num_landmarks=8, noise_dim=4, gen_width=16,
                            critic_width=16, critic_steps=1, s2d_latent=8, gan_batch=8))
    a, b = tmp_path / "a", tmp_path / "b"
    train_baseline(kind, data, a, config=cfg, checkpoint_every=3)
    assert not (a / "baseline_state.pt").exists()              # removed once baseline.pt is written

    at = 1                                                       # progress(stage, 1, n): after the stage's step 0

    def kill(st, i, n):
        if st == stage and i == at:
            os.kill(os.getpid(), signal.SIGTERM)

    with pytest.raises(TrainingInterrupted) as stopped:
        train_baseline(kind, data, b, config=cfg, progress=kill)
    first = 2 if kind == "lstm" else 0                           # the lstm's autoencoder stage comes first
    assert stopped.value.checkpoint == b / "baseline_state.pt" and stopped.value.step == first + at
    st = torch.load(b / "baseline_state.pt", weights_only=True)
    assert st["stage"] == stage and st["step"] == at and not (b / "baseline.pt").exists()
    with open(b / "metrics.csv", "a") as fh:                    # rows of a run killed after its last state
        fh.write(f"{first + at + 1},{stage},9.9,0.001,1.0,\n")
    train_baseline(kind, data, b, config=cfg, resume=True)
    pa = torch.load(a / "baseline.pt", weights_only=True)
    pb = torch.load(b / "baseline.pt", weights_only=True)
    for k in pa:
        if k.startswith("state/"):
            assert torch.equal(pa[k], pb[k]), k
    ra, rb = (list(csv.DictReader(open(p / "metrics.csv"))) for p in (a, b))
    assert [r["step"] for r in rb] == [r["step"] for r in ra] and [r["loss"] for r in rb] == [r["loss"] for r in ra]
    assert ra[0]["stage"] == ("autoencoder" if kind == "lstm" else "wgan-gp") and float(ra[0]["lr"]) > 0
    with pytest.raises(AnimateMeError, match="baseline_state.pt: expected a .* training state to resume"):
        train_baseline(kind, data, tmp_path / "c", config=cfg, resume=True)


def test_baseline_lr_schedule_is_the_toolkits_cosine():
    """cosine_lr = optim.warmup_lr without warm-up = torch's CosineAnnealingLR (the schedule the
    baselines used before the toolkit) to 5 % of the LR."""
    from animateme.evaluate.baselines.common import cosine_lr

    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.Adam([p], lr=3e-3)
    sch = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=40, eta_min=3e-3 * 0.05)
    f = cosine_lr(3e-3, 40)
    for step in range(40):
        assert f(step) == pytest.approx(opt.param_groups[0]["lr"], rel=1e-12, abs=0)
        opt.step(); sch.step()
    assert f(40) == pytest.approx(1.5e-4) and f(0) == 3e-3


def test_baseline_run_checkpoints_on_schedule_and_sets_the_lr(tmp_path):
    from animateme.evaluate.baselines.common import BaselineRun, cosine_lr

    net = torch.nn.Linear(2, 1)
    opt = torch.optim.SGD(net.parameters(), lr=1.0)
    g = torch.Generator().manual_seed(0)
    seen = []
    run = BaselineRun("lstm", {"x": 1}, {"net": net}, g, {}, state_path=tmp_path / "s.pt",
                      metrics_path=tmp_path / "m.csv", checkpoint_every=2)
    with run:
        for step in run.stage("autoencoder", 5, [opt], lr=cosine_lr(0.1, 5)):
            seen.append((step, opt.param_groups[0]["lr"], (tmp_path / "s.pt").exists()))
            run.log(step, 1.0 / (step + 1), "ae_loss")
    assert [s[0] for s in seen] == [0, 1, 2, 3, 4]
    assert [s[1] for s in seen] == pytest.approx([cosine_lr(0.1, 5)(i) for i in range(5)])
    assert [s[2] for s in seen] == [False, False, True, True, True]      # written after steps 2 and 4
    st = torch.load(tmp_path / "s.pt", weights_only=True)
    assert st["step"] == 4 and st["stage"] == "autoencoder" and json.loads(st["log"])["ae_loss"][0] == [0, 1.0]
    # a different config is not this run's state
    with pytest.raises(AnimateMeError, match="same config"):
        BaselineRun("lstm", {"x": 2}, {"net": net}, g, {}, state_path=tmp_path / "s.pt", resume=True)


def test_cli_baseline_train_resumes_an_interrupted_run(data, tmp_path, capsys, monkeypatch):
    """Ctrl-C / SIGTERM in `baseline train` saves the state and exits 130 saying so; `--resume`
    continues it (the same weights as one uninterrupted run); --resume without a state is one line
    naming the file."""
    import os
    import signal

    from animateme.cli import main
    from animateme.evaluate.baselines.common import BaselineRun

    prepared = tmp_path / "toy.npz"
    data.save(prepared)
    base = ["baseline", "train", "mo3dgan", "--data", str(prepared), "--steps", "4", "--quiet"]
    with pytest.raises(SystemExit) as e:
        main(base + ["--out", str(tmp_path / "x"), "--resume"])
    assert e.value.code == 2 and "baseline_state.pt: expected a mo3dgan training state" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(base + ["--out", str(tmp_path / "a")])
    assert e.value.code in (0, None)
    log = BaselineRun.log

    def log_then_kill(self, step, *a, **kw):
        log(self, step, *a, **kw)
        if self._stage == "wgan-gp" and step == 0:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(BaselineRun, "log", log_then_kill)
    with pytest.raises(SystemExit) as e:
        main(base + ["--out", str(tmp_path / "b")])
    err = capsys.readouterr().err
    assert e.value.code == 130 and f"interrupted at step 1; saved {tmp_path / 'b' / 'baseline_state.pt'}" in err
    monkeypatch.setattr(BaselineRun, "log", log)
    with pytest.raises(SystemExit) as e:
        main(base + ["--out", str(tmp_path / "b"), "--resume"])
    assert e.value.code in (0, None) and not (tmp_path / "b" / "baseline_state.pt").exists()
    pa = torch.load(tmp_path / "a" / "baseline.pt", weights_only=True)
    pb = torch.load(tmp_path / "b" / "baseline.pt", weights_only=True)
    assert all(torch.equal(pa[k], pb[k]) for k in pa if k.startswith("state/"))
