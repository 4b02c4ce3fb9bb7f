"""animateme.train / animateme.checkpoint / `animateme train`: training, checkpoints, resume, DDP."""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import socket

import numpy as np
import pytest
import torch

from animateme.checkpoint import export_model, load_model, read_checkpoint
from animateme.errors import AnimateMeError
from animateme.nn import DenoiserConfig
from animateme.train import TrainConfig, TrainingInterrupted, learning_rate, train

from _nn_fixtures import tiny_dataset

SMALL = DenoiserConfig(channels=(8, 16, 16), identity_encoder=True, identity_dim=8, identity_channels=(8, 8), time_dim=16,
                       index_embedding_dim=4)


def _cfg(**kw):
    base = dict(steps=30, batch_size=8, log_every=1, checkpoint_every=10, warmup_steps=5, seed=3,
                threads=1, model=SMALL)
    base.update(kw)
    return TrainConfig(**base)


def _losses(run_dir):
    with open(run_dir / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [int(r["step"]) for r in rows], np.array([float(r["loss"]) for r in rows])


@pytest.fixture(scope="module")
def dataset():
    return tiny_dataset(n=12, subjects=3, classes=3, frames=8)


@pytest.fixture(scope="module")
def dataset_path(dataset, tmp_path_factory):
    p = tmp_path_factory.mktemp("data") / "prepared.npz"
    return dataset.save(p)


def test_training_reduces_loss_and_writes_run_folder(dataset, tmp_path):
    # prior_skip off: the loss then starts near E|eps|^2 = 1, so a 2.5x fall is a real bound
    cfg = _cfg(steps=150, batch_size=16, log_every=15, checkpoint_every=100, eval_every=75, lr=2e-3,
               model=DenoiserConfig(channels=(16, 32, 32), identity_dim=8, time_dim=32, prior_skip=False))
    ck = train(dataset, tmp_path, cfg, progress=False)
    assert ck == tmp_path / "checkpoint.pt" and ck.is_file()
    assert (tmp_path / "config.json").is_file()
    steps, losses = _losses(tmp_path)
    assert steps == list(range(15, 151, 15))
    assert losses[0] / losses[-1] >= 2.5, losses
    with open(tmp_path / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["step", "loss", "lr", "frames_per_s", "time", "heldout_loss"]
    held = [float(r["heldout_loss"]) for r in rows if r["heldout_loss"]]
    assert len(held) == 2 and held[1] < held[0] < 1.0
    assert float(rows[-1]["lr"]) == pytest.approx(1e-4, rel=5e-3)  # lr_final at the end (from lr 2e-3)
    assert float(rows[0]["frames_per_s"]) > 0


def test_checkpoint_contents_weights_only_and_roundtrip(dataset, tmp_path):
    ck = train(dataset, tmp_path, _cfg(steps=12), progress=False)
    d = torch.load(ck, weights_only=True)
    for key in ("model", "ema", "optimizer", "rng", "train_config", "model_config", "schedule_config", "classes",
                "norm/d_std", "norm/neutral_mean", "template/vertices", "template/level0/spirals", "template_hash"):
        assert key in d, key
    assert not [k for k in d if k.startswith("graph/")]  # the hierarchy is stored once, in template/
    assert d["step"] == 12 and d["format"] == "animateme-checkpoint"
    assert d["optimizer"]["param_groups"][0]["fused"] is True  # the trainer's Adam is the fused kernel
    lm = load_model(ck)
    assert lm.template is not None and lm.template.topology_hash == dataset.template.topology_hash
    assert lm.classes == dataset.classes and lm.step == 12
    n = dataset.num_vertices
    g = torch.Generator().manual_seed(0)
    x, nu = torch.randn(4, n, 3, generator=g), torch.randn(4, n, 3, generator=g)
    t, s = torch.tensor([0, 10, 500, 999]), torch.rand(4, 3, generator=g)
    e_ema = lm.eps_fn(x, t, s, lm.normalise_neutral(nu))
    # the EMA weights are what load_model(ema=True) uses
    from animateme.nn import Denoiser

    ref = Denoiser(dataset.template, lm.config)
    ref.load_state_dict(d["ema"])
    with torch.no_grad():
        torch.testing.assert_close(e_ema, ref.eps(x, t, s, lm.normalise_neutral(nu), schedule=lm.schedule),
                                   rtol=0, atol=0)
    e_live = load_model(ck, ema=False).eps_fn(x, t, s, lm.normalise_neutral(nu))
    assert (e_live - e_ema).abs().max() > 0
    # normalisation round trip; global -> scalar std
    dd = torch.as_tensor(dataset.deformations[0, 3])
    torch.testing.assert_close(lm.denormalise(lm.normalise(dd)), dd)
    assert torch.unique(lm.normalisation.d_std).numel() == 1
    # export: only EMA + config + normalisation + template; identical outputs; small
    p = export_model(ck, tmp_path / "model.pt")
    assert p.stat().st_size < 20e6
    e2 = torch.load(p, weights_only=True)
    assert "optimizer" not in e2 and "rng" not in e2 and e2["format"] == "animateme-model"
    lm2 = load_model(p)
    torch.testing.assert_close(lm2.eps_fn(x, t, s, lm2.normalise_neutral(nu)), e_ema, rtol=0, atol=0)
    sig = lm.signal("cheeks_in", [0.0, 0.5, 1.0], 0.8)
    assert sig.shape == (3, 3) and float(sig[2, 1]) == pytest.approx(0.8) and float(sig[:, [0, 2]].abs().sum()) == 0


def test_checkpoints_of_the_old_layout_load_the_same_model(dataset, tmp_path):
    """Files written before the schedule got its own config and the template was stored once
    (graph/ beside template/, T and betas only in model_config) load to the same network and
    schedule; a schedule_config that disagrees with the model config is one error."""
    import json

    from animateme.checkpoint import save_checkpoint, template_payload
    from animateme.diffusion.schedule import ScheduleConfig
    from animateme.nn.denoiser import Hierarchy

    ck = train(dataset, tmp_path / "run", _cfg(steps=3, schedule=ScheduleConfig(num_steps=50)), progress=False)
    d = torch.load(ck, weights_only=True)
    assert json.loads(d["schedule_config"]) == {"num_steps": 50, "beta_start": 1e-4, "beta_end": 0.02,
                                                "kind": "linear"}
    # the model config is the network's alone; the schedule is not repeated in it
    assert not {"diffusion_steps", "beta_start", "beta_end", "num_steps"} & set(json.loads(d["model_config"]))
    assert json.loads(d["train_config"])["schedule"]["num_steps"] == 50
    # the old layout: no schedule_config, T and betas in model_config (and in train_config's model)
    old = {k: v for k, v in d.items() if k not in ("schedule_config", "digest")}
    sched_keys = {"diffusion_steps": 50, "beta_start": 1e-4, "beta_end": 0.02}
    old["model_config"] = json.dumps({**json.loads(d["model_config"]), **sched_keys})
    tc = json.loads(d["train_config"])
    tc.pop("schedule")
    tc["model"].update(sched_keys)
    old["train_config"] = json.dumps(tc)
    old.update({k: torch.from_numpy(v) for k, v in Hierarchy.from_template(dataset.template)
                .to_arrays(prefix="graph/").items()})
    save_checkpoint(tmp_path / "old.pt", old)
    new, was = load_model(ck), load_model(tmp_path / "old.pt")
    assert was.schedule.num_steps == new.schedule.num_steps == 50
    torch.testing.assert_close(was.schedule.alpha_bar, new.schedule.alpha_bar, rtol=0, atol=0)
    n = dataset.num_vertices
    g = torch.Generator().manual_seed(1)
    x, nu, s = torch.randn(3, n, 3, generator=g), torch.randn(3, n, 3, generator=g), torch.rand(3, 3, generator=g)
    t = torch.tensor([0, 20, 49])
    torch.testing.assert_close(was.eps_fn(x, t, s, was.normalise_neutral(nu)),
                               new.eps_fn(x, t, s, new.normalise_neutral(nu)), rtol=0, atol=0)
    # a bare hierarchy (no mesh Template) is stored under graph/
    assert "graph/spirals/0" in template_payload(Hierarchy.from_template(dataset.template))
    # an old train_config reads back into the new TrainConfig (resume compares them)
    back = TrainConfig.from_dict(tc)
    assert back.schedule == ScheduleConfig(num_steps=50) and back.model == TrainConfig.from_dict(
        json.loads(d["train_config"])).model
    bad = dict(old, schedule_config=json.dumps({"num_steps": 60, "beta_start": 1e-4, "beta_end": 0.02}))
    save_checkpoint(tmp_path / "bad.pt", bad)
    with pytest.raises(AnimateMeError, match="schedule_config"):
        load_model(tmp_path / "bad.pt")


def test_shipped_model_keeps_its_hierarchy_in_the_template():
    """The shipped model (old layout: graph/ and template/) holds the same hierarchy twice; it loads
    from graph/ as before and its template/ alone rebuilds the same arrays."""
    from animateme.checkpoint import checkpoint_hierarchy, checkpoint_template
    from animateme.generation import shipped_checkpoint

    d = read_checkpoint(shipped_checkpoint())
    a = checkpoint_hierarchy(d).to_arrays(prefix="graph/")
    b = checkpoint_hierarchy({k: v for k, v in d.items() if not k.startswith("graph/")},
                             checkpoint_template(d)).to_arrays(prefix="graph/")
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_sigterm_then_resume_reproduces_uninterrupted_run(dataset_path, tmp_path):
    cfg = _cfg(steps=24, normalisation="per_vertex")
    a, b = tmp_path / "a", tmp_path / "b"
    train(dataset_path, a, cfg, progress=False)

    def kill_at_9(info):
        if info["step"] == 9:
            os.kill(os.getpid(), signal.SIGTERM)

    with pytest.raises(TrainingInterrupted) as stopped:
        train(dataset_path, b, cfg, progress=False, callback=kill_at_9)
    assert stopped.value.step == 9 and stopped.value.checkpoint == b / "checkpoint.pt"
    assert read_checkpoint(b / "checkpoint.pt")["step"] == 9
    assert _losses(b)[0] == list(range(1, 10))
    # a hard kill after the checkpoint leaves extra metric rows: they are dropped on resume
    with open(b / "metrics.csv", "a") as fh:
        fh.write("10,9.9,0.001,1,1,\n")
    train(dataset_path, b, cfg, resume=True, progress=False)
    sa, la = _losses(a)
    sb, lb = _losses(b)
    assert sb == sa == list(range(1, 25))
    np.testing.assert_allclose(lb, la, rtol=1e-5, atol=0)
    pa = torch.load(a / "checkpoint.pt", weights_only=True)
    pb = torch.load(b / "checkpoint.pt", weights_only=True)
    assert pb["step"] == 24
    for k in pa["ema"]:
        torch.testing.assert_close(pb["ema"][k], pa["ema"][k], rtol=1e-5, atol=1e-6)


def test_resume_refuses_a_different_model(dataset, tmp_path):
    train(dataset, tmp_path, _cfg(steps=3), progress=False)
    other = _cfg(steps=6, model=DenoiserConfig(channels=(4, 8, 8)))
    with pytest.raises(AnimateMeError, match="same model config"):
        train(dataset, tmp_path, other, resume=True, progress=False)


def test_foreign_and_unreadable_files(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(AnimateMeError, match="junk.pt: expected an animateme checkpoint"):
        load_model(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, foreign)
    with pytest.raises(AnimateMeError, match="foreign.pt: expected an animateme checkpoint.*found None"):
        load_model(foreign)
    with pytest.raises(AnimateMeError, match="missing.pt: .*no such file"):
        load_model(tmp_path / "missing.pt")


def test_lr_schedule_and_config_io(tmp_path):
    cfg = TrainConfig(steps=1000, warmup_steps=0)
    assert learning_rate(cfg, 0) == pytest.approx(1e-3)
    assert learning_rate(cfg, 1000) == pytest.approx(1e-4)
    assert 1e-4 < learning_rate(cfg, 500) < 1e-3
    ex = TrainConfig(steps=1000, warmup_steps=0, lr_schedule="exponential")
    assert learning_rate(ex, 500) == pytest.approx(np.sqrt(1e-3 * 1e-4))
    toml = tmp_path / "c.toml"
    toml.write_text('steps = 77\nbatch_size = 4\n[model]\nchannels = [4, 8, 8]\ntime_embedding = "luo"\n')
    c = TrainConfig.from_toml(toml, {"steps": 5, "seed": None})
    assert c.steps == 5 and c.batch_size == 4 and c.model.channels == (4, 8, 8) and c.model.time_embedding == "luo"
    assert TrainConfig.from_dict(c.to_dict()) == c
    toml.write_text("stepz = 3\n")
    with pytest.raises(AnimateMeError, match="stepz"):
        TrainConfig.from_toml(toml)
    with pytest.raises(AnimateMeError, match="scaling"):
        TrainConfig(scaling="weird").validate()


def test_cli_train_with_toml_and_overrides(dataset_path, tmp_path, capsys):
    from animateme.cli import main

    toml = tmp_path / "c.toml"
    toml.write_text("steps = 50\nbatch_size = 4\nlog_every = 2\nthreads = 1\n"
                    "[model]\nchannels = [4, 8, 8]\nidentity_dim = 4\ntime_dim = 8\n")
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as ok:
        main(["train", "--data", str(dataset_path), "--out", str(out), "--config", str(toml), "--steps", "4",
              "--quiet", "--time-embedding", "luo", "--export", str(tmp_path / "m.pt"),
              "--identity-dropout", "0.25", "--intensity-augment", "0.2", "--style-mix", "0.3",
              "--signal-jitter", "0.1", "--min-snr", "5", "--prediction", "v"])
    assert ok.value.code in (0, None)
    d = read_checkpoint(out / "checkpoint.pt")
    assert d["step"] == 4
    saved = json.loads((out / "config.json").read_text())
    assert saved["identity_dropout"] == 0.25 and saved["intensity_augment"] == 0.2 and saved["style_mix"] == 0.3
    assert saved["signal_jitter"] == 0.1 and saved["min_snr"] == 5.0 and saved["model"]["prediction"] == "v"
    lm = load_model(tmp_path / "m.pt")
    assert lm.config.time_embedding == "luo" and lm.config.channels == (4, 8, 8) and lm.config.prediction == "v"
    # --resume without --config reuses the run's own config.json (model [4, 8, 8]); --steps extends
    with pytest.raises(SystemExit) as ok:
        main(["train", "--data", str(dataset_path), "--out", str(out), "--resume", "--steps", "6", "--quiet"])
    assert ok.value.code in (0, None)
    d = read_checkpoint(out / "checkpoint.pt")
    assert d["step"] == 6 and '"channels": [4, 8, 8]' in d["model_config"]
    with pytest.raises(SystemExit) as e:
        main(["train", "--data", str(tmp_path / "nope.npz"), "--out", str(out)])
    assert e.value.code == 2
    assert "error:" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:   # a bad value: one line naming it, before any training
        main(["train", "--data", str(dataset_path), "--out", str(tmp_path / "bad"), "--intensity-augment", "-1"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "intensity_augment" in err and not (tmp_path / "bad" / "checkpoint.pt").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, data_path, out_dir):
    torch.set_num_threads(1)  # a forked child: no OpenMP pool inherited from the parent
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank),
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world))
    cfg = _cfg(steps=6, batch_size=8, checkpoint_every=3)

    def dump(info):
        if info["step"] == cfg.steps:
            torch.save({k: v.detach().clone() for k, v in info["model"].state_dict().items()},
                       os.path.join(out_dir, f"rank{rank}.pt"))

    train(data_path, out_dir, cfg, progress=False, callback=dump)


def test_ddp_two_processes_gloo_identical_parameters(dataset_path, tmp_path):
    import torch.multiprocessing as mp

    # fork: the workers start from this process (torch already imported) instead of two fresh interpreters
    mp.start_processes(_ddp_worker, args=(2, _free_port(), str(dataset_path), str(tmp_path)), nprocs=2, join=True,
                       start_method="fork")
    p0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    p1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    for k in p0:
        torch.testing.assert_close(p0[k], p1[k], rtol=0, atol=0)
    ck = read_checkpoint(tmp_path / "checkpoint.pt")
    assert ck["step"] == 6 and ck["world_size"] == 2 and len(ck["rng"]["ranks"]) == 2
    # the two ranks drew different frames (disjoint shards of the batch stream)
    s0, s1 = (ck["rng"]["ranks"][r]["sampler"] for r in (0, 1))
    assert not torch.equal(s0, s1)
    for k in p0:
        torch.testing.assert_close(ck["model"][k], p0[k], rtol=0, atol=0)


def test_thread_tuner_picks_the_faster_count():
    from animateme.train import _ThreadTuner

    for fast, times in ((1, {1: 1.0, 2: 5.0}), (2, {1: 1.0, 2: 0.5})):
        tuner, seq = _ThreadTuner(2, period=10), []
        for i in range(12):
            n = tuner.threads_for(i)
            seq.append(n)
            tuner.record(i, times[n])
        assert seq[:3] == [1, 1, 2] and tuner.best == fast and seq[3:11] == [fast] * 8


def _off_draws_nothing(draw):
    """Call ``draw(gen)`` (a per-frame augmentation switched off) and check that it consumed no
    randomness from ``gen``, so runs without the augmentation stay bit-identical; its result."""
    g = torch.Generator().manual_seed(0)
    state = g.get_state()
    out = draw(g)
    assert torch.equal(g.get_state(), state)
    return out


def test_identity_swap_draws_other_training_neutrals():
    import torch

    from animateme.train import swap_identities

    train_idx = torch.arange(10, 20)
    anim = train_idx[torch.randint(0, 10, (4000,), generator=torch.Generator().manual_seed(1))]
    assert _off_draws_nothing(lambda g: swap_identities(anim, train_idx, 0.0, g)) is anim
    for p in (0.5, 1.0):
        out = swap_identities(anim, train_idx, p, torch.Generator().manual_seed(0))
        assert ((out >= 10) & (out < 20)).all()         # only training animations
        changed = (out != anim).float().mean().item()
        assert abs(changed - p * 0.9) < 0.04, (p, changed)   # a draw of its own index keeps it (1/10)


def test_identity_swap_is_validated():
    import pytest

    from animateme.errors import AnimateMeError
    from animateme.train import TrainConfig

    with pytest.raises(AnimateMeError, match="identity_swap"):
        TrainConfig(identity_swap=1.5).validate()


def test_identity_keep_mask():
    from animateme.train import identity_keep

    assert _off_draws_nothing(lambda g: identity_keep(16, 0.0, g)) is None
    g = torch.Generator().manual_seed(0)
    keep = identity_keep(4000, 0.3, g)
    assert keep.shape == (4000, 1, 1) and set(keep.unique().tolist()) == {0.0, 1.0}
    assert abs(keep.mean().item() - 0.7) < 0.03
    assert identity_keep(50, 1.0, g).sum().item() == 0


def test_identity_dropout_conditions_a_share_of_frames_on_the_mean_face(dataset, tmp_path, monkeypatch):
    """Every training frame reaches the network with its own normalised neutral or, with
    probability identity_dropout, with a zero one (the mean face); without dropout never zero."""
    import animateme.train as T

    seen, real_step = [], T.optimisation_step

    def spy(net, model, opt, ema, step, x0, t, noise, signal, neutral, *a, **kw):
        seen.append(neutral.detach().clone())
        return real_step(net, model, opt, ema, step, x0, t, noise, signal, neutral, *a, **kw)

    monkeypatch.setattr(T, "optimisation_step", spy)
    fractions = []
    for p in (0.0, 0.5):
        seen.clear()
        train(dataset, tmp_path / f"p{p}", _cfg(steps=25, batch_size=16, checkpoint_every=0, identity_dropout=p),
              progress=False)
        rows = torch.cat(seen).flatten(1)
        assert rows.shape[0] == 25 * 16
        zero = (rows == 0).all(dim=1)
        assert (rows[~zero].abs().amax(dim=1) > 1e-3).all()   # the others are real faces, not scaled
        fractions.append(zero.float().mean().item())
    assert fractions[0] == 0.0
    assert 0.38 < fractions[1] < 0.62, fractions
    with pytest.raises(AnimateMeError, match="identity_dropout"):
        TrainConfig(identity_dropout=-0.1).validate()


def test_intensity_factors():
    from animateme.train import intensity_factors

    assert _off_draws_nothing(lambda g: intensity_factors(16, 0.0, g)) is None
    g = torch.Generator().manual_seed(0)
    r = intensity_factors(20000, 0.5, g)
    assert r.shape == (20000,) and (r > 0).all()
    assert abs(r.log().mean().item()) < 0.02 and abs(r.log().std().item() - 0.5) < 0.03
    assert r.max().item() <= np.exp(1.0) + 1e-6 and r.min().item() >= np.exp(-1.0) - 1e-6  # clamped at 2 sigma


def _spy_training(dataset, monkeypatch):
    """Records, per training step, the frames drawn (animation, frame) with every log-normal factor
    drawn after them as (sigma, factors), and what reached the network (x0, signal); also returns the
    raw deformations, the global signals and the training normalisation to check them against."""
    import animateme.train as T
    from animateme.checkpoint import Normalisation

    drawn, seen = [], []
    real_draw, real_factors, real_step = T.FrameSampler.draw, T.intensity_factors, T.optimisation_step

    def spy_draw(self, b, gen):
        a, k = real_draw(self, b, gen)
        drawn.append([a.clone(), k.clone()])
        return a, k

    def spy_factors(b, sigma, gen):
        q = real_factors(b, sigma, gen)
        drawn[-1].append((sigma, None if q is None else q.clone()))
        return q

    def spy_step(net, model, opt, ema, step, x0, t, noise, signal, *a, **kw):
        seen.append((x0.detach().clone(), signal.detach().clone()))
        return real_step(net, model, opt, ema, step, x0, t, noise, signal, *a, **kw)

    monkeypatch.setattr(T.FrameSampler, "draw", spy_draw)
    monkeypatch.setattr(T, "intensity_factors", spy_factors)
    monkeypatch.setattr(T, "optimisation_step", spy_step)
    defs = torch.from_numpy(np.asarray(dataset.deformations, dtype=np.float32))
    sig_all = torch.from_numpy(np.asarray(dataset.expression_signal("global"), dtype=np.float32))
    norm = Normalisation.fit(np.asarray(dataset.deformations, dtype=np.float32), np.asarray(dataset.neutral),
                             "global", indices=np.asarray(dataset.train_indices))
    return drawn, seen, defs, sig_all, norm


def test_intensity_augment_scales_each_frame_and_its_signal_together(dataset, tmp_path, monkeypatch):
    """With intensity_augment every training frame reaches the network as r * its deformation
    (normalised) with r * its expression signal, one r per frame and not all equal; with 0 as it is."""
    drawn, seen, defs, sig_all, norm = _spy_training(dataset, monkeypatch)
    for sigma in (0.0, 0.4):
        drawn.clear()
        seen.clear()
        train(dataset, tmp_path / f"s{sigma}", _cfg(steps=6, batch_size=8, checkpoint_every=0,
                                                      intensity_augment=sigma), progress=False)
        assert len(drawn) == len(seen) == 6
        for (a, k, (s_int, r), *_), (x0, sig) in zip(drawn, seen):   # the step's first factors: intensity_augment's
            scale = torch.ones(len(a)) if r is None else r
            assert s_int == sigma and (r is None) == (sigma == 0.0)
            assert torch.allclose(sig, sig_all[a, k] * scale[:, None], atol=1e-6)
            assert torch.allclose(x0, norm.normalise(defs[a, k] * scale[:, None, None]), atol=1e-5)
            if r is not None:
                assert r.std() > 0.05                    # one factor per frame
    with pytest.raises(AnimateMeError, match="intensity_augment"):
        TrainConfig(intensity_augment=-0.1).validate()
    with pytest.raises(AnimateMeError, match="intensity_augment.*local"):
        TrainConfig(intensity_augment=0.3, scaling="local").validate()


def test_training_sweeps_subnormal_weights_ema_and_adam_moments(dataset, tmp_path, monkeypatch):
    """Values below float32's normal range slow CPU arithmetic 10-100x; every
    SUBNORMAL_SWEEP_EVERY steps the trainer passes all of its float state (the weights, their EMA,
    Adam's two moments) through optim.zero_subnormals_, whose own test checks what it zeroes."""
    import animateme.train as T
    from animateme.optim import SUBNORMAL_SWEEP_EVERY, zero_subnormals_

    calls = []

    def spy(tensors):
        tensors = list(tensors)
        with torch.no_grad():                       # plant three (as bits: this thread flushes)
            tensors[0].detach().view(-1)[:3].view(torch.int32).fill_(1)
        calls.append((len(tensors), sum(t.numel() for t in tensors)))
        assert zero_subnormals_(tensors) == 3
        return 3

    monkeypatch.setattr(T, "zero_subnormals_", spy)
    steps = 2 * SUBNORMAL_SWEEP_EVERY + 5
    train(dataset, tmp_path, _cfg(steps=steps, checkpoint_every=0), progress=False)
    d = read_checkpoint(tmp_path / "checkpoint.pt")
    params = [v for v in d["model"].values() if v.is_floating_point()]
    n_par, n_val = len(params), sum(v.numel() for v in params)
    assert calls == [(4 * n_par, 4 * n_val)] * 2    # two sweeps: weights, EMA, exp_avg, exp_avg_sq


def test_preset_paper_trains_the_full_resolution_network_at_face_scale_and_samples_at_0_4_t(
        dataset, dataset_path, tmp_path, capsys):
    """`train --preset paper`: the SCN, no identity inputs, a learned timestep embedding, the
    face-scale deformation normalisation (saved); `generate --preset paper`: DDPM over all T steps
    with t_s = 0.4 T. A TOML and flags still override the preset."""
    import json

    from animateme.cli import main

    toml = tmp_path / "small.toml"
    toml.write_text("[model]\nscn_channels = [4, 8]\nscn_lengths = [9, 12]\ntime_dim = 16\n[schedule]\nnum_steps = 50\n")
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as ok:
        main(["train", "--data", str(dataset_path), "--out", str(out), "--preset", "paper", "--config", str(toml),
              "--steps", "3", "--batch-size", "4", "--threads", "1", "--quiet", "--export", str(tmp_path / "m.pt")])
    assert ok.value.code in (0, None)
    lm = load_model(tmp_path / "m.pt")
    c = lm.config
    assert (c.architecture, c.identity_encoder, c.neutral_input, c.time_embedding, c.time_dim) == \
        ("scn", False, False, "learned", 16)
    assert c.scn_channels == (4, 8) and c.scn_lengths == (9, 12)
    assert lm.normalisation.kind == "face"
    train_neutral = np.asarray(dataset.neutral)[~np.asarray(dataset.is_test)].astype(np.float64)
    train_neutral -= train_neutral.mean(axis=1, keepdims=True)
    assert float(lm.normalisation.d_std[0, 0]) == pytest.approx(float(np.sqrt(np.mean(train_neutral ** 2))), rel=1e-5)
    # a deformation of a few millimetres is a few hundredths of a unit at the face's scale
    assert float(lm.normalisation.d_std[0, 0]) > 10 * float(np.sqrt(np.mean(np.asarray(dataset.deformations) ** 2)))
    cfgj = json.loads((out / "config.json").read_text())
    assert cfgj["normalisation"] == "face" and cfgj["model"]["architecture"] == "scn"
    capsys.readouterr()
    gen = tmp_path / "gen"
    with pytest.raises(SystemExit) as ok:
        main(["generate", "--ckpt", str(tmp_path / "m.pt"), "--data", str(dataset_path), "--subject", "S0",
              "--expression", dataset.classes[0], "--frames", "3", "--preset", "paper", "--formats", "npz",
              "--threads", "1", "--quiet", "--out", str(gen)])
    assert ok.value.code in (0, None)
    meta = json.loads((gen / "metadata.json").read_text())
    # DDPM over all T = 50 steps for frame 0, then the other frames branch at t_s = 0.4 T = 20
    assert meta["sampler"] == "consistent" and meta["branch_step"] == 20 and meta["network_calls"] == 50 + 20
    with pytest.raises(SystemExit) as bad:
        main(["generate", "--ckpt", str(tmp_path / "m.pt"), "--preset", "paper", "--sampler", "ddim",
              "--out", str(tmp_path / "g2")])
    assert bad.value.code == 2 and "--preset" in capsys.readouterr().err
    with pytest.raises(SystemExit) as bad:
        main(["train", "--data", str(dataset_path), "--out", str(tmp_path / "r2"), "--preset", "quick"])
    err = capsys.readouterr().err
    assert bad.value.code == 2 and "--preset" in err and "fast" in err and "paper" in err


def test_compile_is_wanted_only_when_asked():
    from animateme.train import compile_wanted

    # the eager step (the spiral convs' own backward) measured faster than the compiled one
    assert compile_wanted("on") and not compile_wanted("off") and not compile_wanted("auto")
    with pytest.raises(AnimateMeError, match="compile"):
        TrainConfig(compile="yes").validate()


def _fake_compile(calls, fail=False):
    def compile_(net, *a, **k):
        def run(*args, **kw):
            calls.append(1)
            if fail:
                raise RuntimeError("no compiler here")
            return net(*args, **kw)
        return run
    return compile_


@pytest.mark.parametrize("fail", [False, True])
def test_compiled_training_steps_and_a_failed_compile_give_the_eager_run(dataset, tmp_path, monkeypatch, capsys, fail):
    cfg = _cfg(steps=8, checkpoint_every=0, model=DenoiserConfig(channels=(8, 8), time_dim=8, index_embedding_dim=0))
    train(dataset, tmp_path / "eager", cfg.replace(compile="off"), progress=False)
    calls = []
    monkeypatch.setattr(torch, "compile", _fake_compile(calls, fail))
    train(dataset, tmp_path / "comp", cfg.replace(compile="on", threads=0), progress=False)
    out = capsys.readouterr().out
    # threads = 0: the tuner measures 1 vs all threads on eager steps 1-3, then the compiled net runs
    assert len(calls) == (1 if fail else cfg.steps - 3)
    assert ("torch.compile failed (no compiler here)" in out) == fail
    a = read_checkpoint(tmp_path / "eager" / "checkpoint.pt")["model"]
    b = read_checkpoint(tmp_path / "comp" / "checkpoint.pt")["model"]
    # the same steps (thread counts may change float summation order on a machine with more cores)
    assert a.keys() == b.keys() and all(torch.allclose(a[k], b[k], rtol=1e-5, atol=1e-7) for k in a)


def test_style_mixer_blends_two_performances_of_a_class():
    """StyleMixer pairs a frame with another training animation of its class at the nearest
    progression, cuts the face smoothly in two, and rescales the extremeness by the blended apex."""
    from animateme.train import StyleMixer

    rng = np.random.default_rng(0)
    n, k = 60, 6
    verts = rng.standard_normal((n, 3)).astype(np.float32)
    label = np.array([0, 0, 0, 1, 1, 2, 0])  # animation 6: a test animation of class 0
    train_idx = np.arange(6)                  # class 2 has one training animation
    prog = np.sort(rng.uniform(0, 1, (7, k)), axis=1).astype(np.float32)
    prog[:, 0], prog[:, -1] = 0, 1
    apex = rng.standard_normal((7, n, 3)).astype(np.float32)
    off = StyleMixer(train_idx, label, prog, apex, verts, 0.0)
    assert _off_draws_nothing(lambda g: off.draw(torch.zeros(4, dtype=torch.long),
                                                 torch.zeros(4, dtype=torch.long), g)) is None
    mixer = StyleMixer(train_idx, label, prog, apex, verts, 0.5)
    g = torch.Generator().manual_seed(1)
    a = torch.as_tensor(rng.integers(0, 6, 4000))
    kk = torch.as_tensor(rng.integers(0, k, 4000))
    mixed, b, j, w, ratio = mixer.draw(a, kk, g)
    lone = a == 5
    assert not mixed[lone].any()                                 # no partner of its class
    frac = mixed[~lone].float().mean().item()
    assert abs(frac - 0.5) < 0.03, frac
    m = mixed
    assert (torch.as_tensor(label)[b[m]] == torch.as_tensor(label)[a[m]]).all()
    assert (b[m] != a[m]).all() and (b[m] < 6).all()             # another training animation
    assert set(b[m & (a == 0)].tolist()) == {1, 2}               # either partner of animation 0
    pt = torch.as_tensor(prog)
    best = (pt[b] - pt[a, kk][:, None]).abs().min(dim=1).values
    assert torch.allclose((pt[b, j] - pt[a, kk]).abs(), best)   # the partner's nearest frame
    assert torch.equal(w[~m], torch.ones_like(w[~m])) and torch.equal(ratio[~m], torch.ones_like(ratio[~m]))
    assert (w >= 0).all() and (w <= 1).all()
    share = w[m].mean(dim=1)
    assert share.min() > 0.15 and share.max() < 0.85             # a cut at a quantile in [0.25, 0.75]
    assert (w[m].amax(dim=1) > 0.95).all() and (w[m].amin(dim=1) < 0.05).all()   # each side one performance
    at = torch.as_tensor(apex)
    blend = w[m][..., None] * at[a[m]] + (1 - w[m][..., None]) * at[b[m]]
    want = blend.norm(dim=-1).mean(-1) / at[a[m]].norm(dim=-1).mean(-1)
    assert torch.allclose(ratio[m], want, atol=1e-5) and ratio[m].std() > 0.01


def test_style_mix_trains_on_blended_frames(dataset, tmp_path, monkeypatch):
    """With style_mix a mixed training frame reaches the network as w * its deformation + (1 - w)
    * the partner's (normalised), with its signal scaled by the blend's extremeness ratio."""
    import animateme.train as T
    from animateme.checkpoint import Normalisation

    drawn, seen = [], []
    real_draw, real_mix, real_step = T.FrameSampler.draw, T.StyleMixer.draw, T.optimisation_step

    def spy_draw(self, b, gen):
        a, k = real_draw(self, b, gen)
        drawn.append([a.clone(), k.clone(), None])
        return a, k

    def spy_mix(self, a, k, gen):
        out = real_mix(self, a, k, gen)
        drawn[-1][2] = out
        return out

    def spy_step(net, model, opt, ema, step, x0, t, noise, signal, *a, **kw):
        seen.append((x0.detach().clone(), signal.detach().clone()))
        return real_step(net, model, opt, ema, step, x0, t, noise, signal, *a, **kw)

    monkeypatch.setattr(T.FrameSampler, "draw", spy_draw)
    monkeypatch.setattr(T.StyleMixer, "draw", spy_mix)
    monkeypatch.setattr(T, "optimisation_step", spy_step)
    defs = torch.from_numpy(np.asarray(dataset.deformations, dtype=np.float32))
    sig_all = torch.from_numpy(np.asarray(dataset.expression_signal("global"), dtype=np.float32))
    norm = Normalisation.fit(np.asarray(dataset.deformations, dtype=np.float32), np.asarray(dataset.neutral),
                             "global", indices=np.asarray(dataset.train_indices))
    n_mixed = 0
    for p in (0.0, 0.6):
        drawn.clear()
        seen.clear()
        train(dataset, tmp_path / f"m{p}", _cfg(steps=5, batch_size=8, checkpoint_every=0, style_mix=p),
              progress=False)
        assert len(seen) == len(drawn) == 5
        for (a, k, mix), (x0, sig) in zip(drawn, seen):
            if p == 0:   # off: no mixer, the frames as they are
                assert mix is None and torch.allclose(x0, norm.normalise(defs[a, k]), atol=1e-5)
                continue
            mixed, b, j, w, ratio = mix
            want = w[..., None] * defs[a, k] + (1 - w[..., None]) * defs[b, j]
            assert torch.allclose(x0, norm.normalise(want), atol=1e-5)
            assert torch.allclose(sig, sig_all[a, k] * ratio[:, None], atol=1e-6)
            n_mixed += int(mixed.sum())
            # the tiny set's partner moves the same mode at its own amplitude: a real blend
            if mixed.any():
                assert not torch.allclose(want[mixed], defs[a, k][mixed], atol=1e-6)
    assert 8 < n_mixed < 40, n_mixed
    with pytest.raises(AnimateMeError, match="style_mix"):
        TrainConfig(style_mix=1.5).validate()


def test_signal_jitter_scales_the_signal_alone(dataset, tmp_path, monkeypatch):
    """With signal_jitter a training frame reaches the network with its own deformation and
    q * its expression signal, one q per frame drawn after the other augmentations; with 0 no
    factor is drawn."""
    drawn, seen, defs, sig_all, norm = _spy_training(dataset, monkeypatch)
    for sigma in (0.0, 0.5):
        drawn.clear()
        seen.clear()
        train(dataset, tmp_path / f"j{sigma}", _cfg(steps=6, batch_size=8, checkpoint_every=0,
                                                      signal_jitter=sigma), progress=False)
        assert len(drawn) == len(seen) == 6
        for (a, k, (s_int, r), (s_jit, q)), (x0, sig) in zip(drawn, seen):
            assert s_int == 0.0 and r is None and s_jit == sigma and (q is None) == (sigma == 0.0)
            scale = torch.ones(len(a)) if q is None else q
            assert torch.allclose(x0, norm.normalise(defs[a, k]), atol=1e-5)   # the deformation as it is
            assert torch.allclose(sig, sig_all[a, k] * scale[:, None], atol=1e-6)
            if q is not None:
                assert q.std() > 0.05 and q.max() <= np.exp(1.0) + 1e-6
    with pytest.raises(AnimateMeError, match="signal_jitter"):
        TrainConfig(signal_jitter=2.5).validate()
    with pytest.raises(AnimateMeError, match="signal_jitter.*local"):
        TrainConfig(signal_jitter=0.3, scaling="local").validate()


def test_loss_weighting_v_prediction_and_min_snr(dataset, tmp_path, monkeypatch):
    """The training loss is the eps MSE weighted per step by DiffusionSchedule.loss_weights: None
    (the plain MSE, the default), 1 / alpha_bar for v prediction (the v MSE), min(SNR, gamma) / SNR
    with Min-SNR; checked against a hand computation from what reached optimisation_step."""
    import animateme.train as T
    from animateme.diffusion.schedule import DiffusionSchedule

    sch = DiffusionSchedule()
    ab, snr = sch.alpha_bar, sch.alpha_bar / (1 - sch.alpha_bar)
    assert sch.loss_weights("eps", 0.0) is None
    assert torch.allclose(sch.loss_weights("v", 0.0), 1 / ab)
    w = sch.loss_weights("eps", 5.0)
    assert torch.allclose(w, torch.clamp(snr, max=5.0) / snr) and torch.equal(w, sch.loss_weights("v", 5.0))
    assert w[0] < 0.01 and w[-1] == 1.0 and (w < 1).sum() > 50     # the nearly clean steps weigh less
    with pytest.raises(ValueError, match="prediction"):
        sch.loss_weights("x0")
    calls = []
    real = T.optimisation_step

    def spy(net, model, opt, ema, step, x0, t, noise, signal, neutral, alpha_bar, grad_clip, **kw):
        a = alpha_bar[t].view(-1, 1, 1)
        with torch.no_grad():
            eps = model.add_prior(model(a.sqrt() * x0 + (1 - a).sqrt() * noise, t, signal, neutral),
                                  a.sqrt() * x0 + (1 - a).sqrt() * noise, t, kw["schedule"])
            per = (eps - noise).square().mean(dim=(1, 2))
        loss = real(net, model, opt, ema, step, x0, t, noise, signal, neutral, alpha_bar, grad_clip, **kw)
        calls.append((t.clone(), per, float(loss.detach()), kw["loss_weight"]))
        return loss

    monkeypatch.setattr(T, "optimisation_step", spy)
    for pred, gamma in (("eps", 0.0), ("v", 0.0), ("eps", 5.0)):
        calls.clear()
        train(dataset, tmp_path / f"{pred}{gamma}", _cfg(steps=3, checkpoint_every=0, min_snr=gamma,
                                                         model=dataclasses.replace(SMALL, prediction=pred)),
              progress=False)
        ref = sch.loss_weights(pred, gamma)
        for t, per, loss, lw in calls:
            assert (lw is None) == (ref is None)
            want = per.mean() if ref is None else (ref[t].float() * per).mean()
            assert loss == pytest.approx(float(want), rel=1e-4), (pred, gamma)
    with pytest.raises(AnimateMeError, match="min_snr"):
        TrainConfig(min_snr=-1.0).validate()
    with pytest.raises(AnimateMeError, match="prediction"):
        TrainConfig(model=DenoiserConfig(prediction="x0")).validate()
    with pytest.raises(AnimateMeError, match="prior_skip"):
        TrainConfig(model=DenoiserConfig(prediction="v", prior_skip=False)).validate()


def test_v_prediction_recovers_the_noise(dataset):
    """With prediction "v" the model's eps is sqrt(1 - ab) x_t + sqrt(ab) * its output, so an output
    equal to the true v = sqrt(ab) eps - sqrt(1 - ab) x0 gives back the true noise exactly, and a
    trained eps model's output is not read that way."""
    from animateme.diffusion.schedule import DiffusionSchedule
    from animateme.nn.denoiser import build_denoiser

    sch = DiffusionSchedule()
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.randn(4, 10, 3, generator=g), torch.randn(4, 10, 3, generator=g)
    t = torch.tensor([0, 300, 700, 999])
    a = sch.alpha_bar[t].float().view(-1, 1, 1)
    x_t = a.sqrt() * x0 + (1 - a).sqrt() * eps
    v = a.sqrt() * eps - (1 - a).sqrt() * x0
    assert torch.allclose(sch.v_to_eps(v, x_t, t), eps, atol=1e-5)
    assert not torch.allclose(sch.prior_skip(v, x_t, t), eps, atol=1e-2)
    tpl = dataset.template
    cfgs = {p: dataclasses.replace(SMALL, prediction=p) for p in ("eps", "v")}
    nets = {p: build_denoiser(tpl, c, sch) for p, c in cfgs.items()}
    nets["v"].load_state_dict(nets["eps"].state_dict())
    n = np.asarray(dataset.deformations).shape[2]
    xt = torch.randn(4, n, 3, generator=g)
    sig = torch.rand(4, SMALL.signal_dim, generator=g)
    with torch.no_grad():
        out = nets["eps"](xt, t, sig, None)
        assert torch.allclose(nets["eps"].eps(xt, t, sig, schedule=sch), sch.prior_skip(out, xt, t))
        assert torch.allclose(nets["v"].eps(xt, t, sig, schedule=sch), sch.v_to_eps(out, xt, t))
    with pytest.raises(ValueError, match="prediction"):
        build_denoiser(tpl, dataclasses.replace(SMALL, prediction="v", prior_skip=False), sch)


def test_style_codes_one_per_training_animation(dataset, tmp_path, monkeypatch):
    """With model.style_dim every training animation has its own learned code: each frame reaches
    the network with its animation's row of model.style_codes appended to its signal, the loss adds
    style_prior x their mean squared norm, the codes learn (and only the rows of trained animations
    move), and they are saved, exported and resumed with the model."""
    import animateme.train as T

    calls = []
    real = T.optimisation_step

    def spy(net, model, opt, ema, step, x0, t, noise, signal, *a, **kw):
        calls.append((signal.detach().clone(), None if kw.get("style") is None else kw["style"].detach().clone(),
                      kw.get("style_prior"), model.style_codes.detach().clone()))
        return real(net, model, opt, ema, step, x0, t, noise, signal, *a, **kw)

    drawn = []
    real_draw = T.FrameSampler.draw

    def spy_draw(self, b, gen):
        a, k = real_draw(self, b, gen)
        drawn.append(a.clone())
        return a, k

    monkeypatch.setattr(T, "optimisation_step", spy)
    monkeypatch.setattr(T.FrameSampler, "draw", spy_draw)
    tr = np.asarray(dataset.train_indices)
    row = {int(a): i for i, a in enumerate(tr)}
    cfg = _cfg(steps=8, checkpoint_every=4, lr=3e-3, model=dataclasses.replace(SMALL, style_dim=3), style_prior=0.5)
    ck = train(dataset, tmp_path / "s", cfg, progress=False, export=tmp_path / "s.pt")
    saved = json.loads((tmp_path / "s" / "config.json").read_text())
    assert saved["model"]["style_dim"] == 3 and saved["model"]["style_codes"] == len(tr)
    assert len(calls) == len(drawn) == 8
    for (sig, style, prior, codes), a in zip(calls, drawn):
        assert sig.shape[1] == len(dataset.classes) and prior == 0.5
        assert torch.equal(style, codes[[row[int(x)] for x in a]])     # its own animation's code
    first, last = calls[0][3], read_checkpoint(ck)["model"]["style_codes"]
    seen = sorted({row[int(x)] for a in drawn for x in a})
    moved = (last - first).abs().amax(1)
    assert (moved[seen] > 1e-4).all()
    unseen = [i for i in range(len(tr)) if i not in seen]
    assert all(moved[i] < 1e-3 for i in unseen)                           # weight decay 0: only Adam's leftovers
    lm = load_model(tmp_path / "s.pt")
    assert lm.model.style_codes.shape == (len(tr), 3) and lm.config.style_dim == 3
    # the prior term: the same step with and without it differs by exactly prior x mean |z|^2
    net = lm.model.requires_grad_(True)
    opt = torch.optim.SGD(net.parameters(), lr=0.0)
    ema = T.EMA(net, 0.0)
    from animateme.diffusion.schedule import DiffusionSchedule
    sch = DiffusionSchedule.from_config(cfg.schedule)
    g = torch.Generator().manual_seed(1)
    n = np.asarray(dataset.deformations).shape[2]
    args = (net, net, opt, ema, 0, torch.randn(2, n, 3, generator=g), torch.tensor([5, 600]),
            torch.randn(2, n, 3, generator=g), torch.rand(2, len(dataset.classes), generator=g), None,
            sch.alpha_bar.float(), 0.0)
    z = net.style_codes[:2]
    l0 = float(real(*args, schedule=sch, style=z, style_prior=0.0).detach())
    l1 = float(real(*args, schedule=sch, style=z, style_prior=2.0).detach())
    assert l1 - l0 == pytest.approx(2.0 * float(z.detach().square().sum(1).mean()), rel=1e-4)
    # resume: the codes come back with the model and training goes on
    train(dataset, tmp_path / "s", cfg.replace(steps=10), resume=True, progress=False)
    assert read_checkpoint(ck)["step"] == 10
    with pytest.raises(AnimateMeError, match="style_prior"):
        TrainConfig(style_prior=-1.0).validate()
