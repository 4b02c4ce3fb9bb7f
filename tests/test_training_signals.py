"""Training signals carried by checkpoints: `generate --progression training`, `--intensity
training` and `--vary` (takes that differ in timing and amplitude as training performances do)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from animateme.checkpoint import export_model, load_model, read_checkpoint, save_checkpoint
from animateme.cli import main
from animateme.diffusion.schedule import ScheduleConfig
from animateme.errors import AnimateMeError
from animateme.expression import TrainingSignals, intensity_text
from animateme.generation import generate, load_checkpoint
from animateme.nn import DenoiserConfig
from animateme.train import TrainConfig, train

from _nn_fixtures import tiny_dataset

SMALL = DenoiserConfig(channels=(8, 16, 16), identity_dim=8, identity_channels=(8, 8), time_dim=16,
                       index_embedding_dim=4)


def _bank() -> TrainingSignals:
    """Two classes; class 0 has three performances with known timing and amplitude, class 1 one."""
    u = np.linspace(0.0, 1.0, 5)
    prog = np.stack([u, u ** 2, np.sqrt(u), u]).astype(np.float32)
    return TrainingSignals([0, 0, 0, 1], prog, [1.0, 0.5, 0.75, 0.8])


def test_mean_signal_is_the_class_mean_performance():
    b = _bank()
    u = np.linspace(0.0, 1.0, 5)
    assert np.allclose(b.mean_progression(0), (u + u ** 2 + np.sqrt(u)) / 3, atol=1e-6)
    assert b.mean_intensity(0) == pytest.approx(0.75) and b.mean_intensity(1) == pytest.approx(0.8)
    sig = b.mean_signal(np.array([1.0, 0.0], np.float32), 5)
    assert np.allclose(sig[:, 0], 0.75 * b.mean_progression(0), atol=1e-6) and not sig[:, 1].any()
    # a given progression and intensity replace the means; a mix weights each class's own mean
    sig = b.mean_signal(np.array([0.5, 1.0], np.float32), 5, progression=u.astype(np.float32), intensity=0.4)
    assert np.allclose(sig[:, 0], 0.5 * 0.4 * u) and np.allclose(sig[:, 1], 0.4 * u)
    # resampled to another number of frames, still from 0 to the class's mean apex
    p9 = b.mean_progression(0, 9)
    assert p9.shape == (9,) and p9[0] == 0.0 and p9[-1] == pytest.approx(1.0)
    assert np.allclose(p9[::2], b.mean_progression(0), atol=1e-6)
    # local scaling: every performance reaches 1 at its apex, so the amplitude is 1
    loc = TrainingSignals(b.label, b.progression, b.extremeness, "local")
    assert loc.mean_intensity(0) == 1.0
    with pytest.raises(AnimateMeError, match="no training animation of class 1"):
        TrainingSignals([0], b.progression[:1], [1.0]).mean_progression(1)
    with pytest.raises(AnimateMeError, match="scaling"):
        TrainingSignals([0], b.progression[:1], [1.0], "both")


def test_full_spread_takes_are_training_performances():
    b = _bank()
    w = np.array([1.0, 0.0], np.float32)
    sig = b.take_signals(w, 3, 0, 1.0)
    assert sig.shape == (3, 5, 2) and not sig[..., 1].any()
    train = b.progression[:3] * b.extremeness[:3, None]
    # each take is exactly one training performance of the class (its timing and amplitude),
    # three takes of three performances: every one once (drawn without replacement)
    match = [int(np.argmin(np.abs(train - s[:, 0]).max(1))) for s in sig]
    assert sorted(match) == [0, 1, 2]
    assert all(np.allclose(sig[i, :, 0], train[m], atol=1e-6) for i, m in enumerate(match))
    # more takes than performances: with replacement, each still a training performance
    many = b.take_signals(w, 7, 1, 1.0)
    assert all(np.abs(train - s[:, 0]).max(1).min() < 1e-6 for s in many)
    # the same seed gives the same takes, and take s the same draw whatever the number of takes
    assert np.array_equal(b.take_signals(w, 3, 0, 1.0), sig)
    assert np.array_equal(b.take_signals(w, 2, 0, 1.0), sig[:2])
    assert np.array_equal(many[:3], b.take_signals(w, 3, 1, 1.0))
    assert sorted(int(np.argmin(np.abs(train - s[:, 0]).max(1))) for s in many[:6]) == [0, 0, 1, 1, 2, 2]


def test_spread_interpolates_between_the_mean_and_the_performance():
    b = _bank()
    w = np.array([1.0, 0.0], np.float32)
    full = b.take_signals(w, 3, 5, 1.0)[..., 0]
    none = b.take_signals(w, 3, 5, 0.0)[..., 0]
    half = b.take_signals(w, 3, 5, 0.5)[..., 0]
    mean = b.mean_signal(w, 5)[:, 0]
    assert np.allclose(none, mean[None], atol=1e-6)
    # progression and amplitude are each halfway: p = (p_j + mean p) / 2, a = (a_j + mean a) / 2
    u = np.linspace(0.0, 1.0, 5)
    curves = np.stack([u, u ** 2, np.sqrt(u)])
    for take, f in zip(half, full):
        j = int(np.argmin(np.abs(b.progression[:3] * b.extremeness[:3, None] - f).max(1)))
        p = 0.5 * (curves[j] + curves.mean(0))
        a = 0.5 * (b.extremeness[j] + 0.75)
        assert np.allclose(take, p * a, atol=1e-6)
    # around a requested progression and intensity: the deviation is added to them
    lin = np.linspace(0, 1, 5).astype(np.float32)
    req = b.take_signals(w, 3, 5, 1.0, progression=lin, intensity=0.6)[..., 0]
    for take, f in zip(req, full):
        j = int(np.argmin(np.abs(b.progression[:3] * b.extremeness[:3, None] - f).max(1)))
        p = np.clip(lin + curves[j] - curves.mean(0), 0, 1)
        assert np.allclose(take, p * np.clip(0.6 * b.extremeness[j] / 0.75, 0, 1), atol=1e-6)
    # never above the most extreme training amplitude, nor outside [0, 1] in progression
    hot = b.take_signals(w, 3, 5, 1.0, intensity=1.0)
    assert hot.max() <= 1.0 + 1e-6 and hot.min() >= 0.0
    assert hot[..., 0].max(1).max() == pytest.approx(1.0)   # the 1.0 performance scaled 1.33x, clipped


@pytest.fixture(scope="module")
def varied(tmp_path_factory):
    """A tiny run whose training performances differ in timing and extremeness."""
    ds = tiny_dataset(n=12, subjects=4, classes=3, frames=8)
    u = np.linspace(0.0, 1.0, 8)
    for a in range(len(ds.label)):
        ds.progression[a] = u ** (0.5 + 0.25 * (a % 4))
        ds.extremeness[a] = 0.4 + 0.15 * (a % 5)
    run = tmp_path_factory.mktemp("sig")
    cfg = TrainConfig(steps=10, batch_size=8, log_every=5, checkpoint_every=0, warmup_steps=2, seed=0, threads=1,
                      model=SMALL, schedule=ScheduleConfig(num_steps=50))
    ckpt = train(ds, run, cfg)
    return ds, ckpt


def test_checkpoints_carry_the_training_signals(varied, tmp_path):
    ds, ckpt = varied
    tr = np.asarray(ds.train_indices)
    for path in (ckpt, export_model(ckpt, tmp_path / "model.pt")):
        bank = load_model(path).training_signals
        assert bank is not None and bank.scaling == "global"
        assert np.array_equal(bank.label, ds.label[tr])              # training animations only
        assert np.array_equal(bank.progression, ds.progression[tr])
        assert np.array_equal(bank.extremeness, ds.extremeness[tr])
    assert not np.isin(np.asarray(ds.test_indices), tr).any()


def test_generate_with_the_training_signals(varied, tmp_path):
    ds, ckpt = varied
    model = load_checkpoint(ckpt)
    bank = model.training_signals
    neu = ds.neutral[int(ds.test_indices[0])]
    kw = dict(frames=8, sampler="ddim", steps=4, checkpoint=model)
    c = ds.classes.index("cheeks_in")
    tr = np.asarray(ds.train_indices)
    own = tr[ds.label[tr] == c]
    # the class's mean training performance: mean curve, mean extremeness
    res = generate(neu, "cheeks_in", "training", progression="training", samples=2, **kw)
    assert res.signal.shape == (8, 3) and np.array_equal(res.signal, bank.mean_signal(np.eye(3)[c], 8))
    assert np.allclose(res.signal[:, c], ds.progression[own].mean(0) * ds.extremeness[own].mean(), atol=1e-6)
    assert res.metadata["intensity"] == "training" and res.metadata["vary"] == 0.0
    assert res.metadata["training_intensity"]["cheeks_in"] == pytest.approx(float(ds.extremeness[own].mean()))
    assert "training intensity (cheeks_in 0." in intensity_text(res.metadata)
    # vary 1: every take one training performance of the class, its timing and amplitude
    out = tmp_path / "v"
    v = generate(neu, "cheeks_in", "training", progression="training", vary=1.0, samples=3, seed=4, out=out,
                 formats="npz", **kw)
    assert v.signal.shape == (3, 8, 3)
    perf = ds.progression[own] * ds.extremeness[own, None]
    assert all(np.abs(perf - s[:, c]).max(1).min() < 1e-6 for s in v.signal)
    assert len({tuple(np.round(s[:, c], 5)) for s in v.signal}) == 3
    with np.load(out / "animation.npz") as z:
        assert z["signal"].shape == (3, 8, 3) and json.loads(str(z["metadata"]))["vary"] == 1.0
    # the same seed draws the same takes, another seed other ones
    again = generate(neu, "cheeks_in", "training", progression="training", vary=1.0, samples=3, seed=4, **kw)
    other = generate(neu, "cheeks_in", "training", progression="training", vary=1.0, samples=3, seed=5, **kw)
    assert np.array_equal(again.signal, v.signal) and np.array_equal(again.animations, v.animations)
    assert not np.array_equal(other.signal, v.signal)
    # take s is the same whatever the number of takes (its signal and its noise)
    two = generate(neu, "cheeks_in", "training", progression="training", vary=1.0, samples=2, seed=4, **kw)
    assert np.array_equal(two.signal, v.signal[:2]) and np.allclose(two.animations, v.animations[:2], atol=1e-6)
    # vary 0 with the user's own progression and intensity is the plain signal
    plain = generate(neu, "cheeks_in", 0.7, vary=0.0, **kw)
    assert np.allclose(plain.signal[:, c], np.linspace(0, 1, 8) * 0.7, atol=1e-6)


def test_old_checkpoints_and_bad_requests_fail_in_one_line(varied, tmp_path, capsys):
    ds, ckpt = varied
    d = read_checkpoint(ckpt)
    for k in [k for k in d if k.startswith("signals/")]:
        d.pop(k)
    d.pop("digest", None)
    old = tmp_path / "old.pt"
    save_checkpoint(old, d)
    model = load_checkpoint(old)
    assert model.training_signals is None
    neu = ds.neutral[0]
    kw = dict(frames=8, sampler="ddim", steps=2, checkpoint=model)
    for bad in (dict(vary=0.5), dict(progression="training"), dict(intensity="training")):
        with pytest.raises(AnimateMeError, match="carries its training signals") as e:
            generate(neu, "cheeks_in", **kw, **bad)
        assert "\n" not in str(e.value)
    assert generate(neu, "cheeks_in", 0.5, **kw).signal.shape == (8, 3)   # explicit signals still work
    with pytest.raises(AnimateMeError, match="vary"):
        generate(neu, "cheeks_in", vary=1.5, checkpoint=load_checkpoint(ckpt), frames=8)
    with pytest.raises(AnimateMeError, match="intensity"):
        generate(neu, "cheeks_in", "typical", checkpoint=load_checkpoint(ckpt), frames=8)
    with pytest.raises(AnimateMeError, match="drop --vary"):
        generate(neu, timeline="0:neutral, 4:cheeks_in", vary=0.5, checkpoint=load_checkpoint(ckpt))
    out = tmp_path / "never"
    for args, words in ((["-i", "strong"], ["--intensity", "'training'"]), (["--vary", "2"], ["vary", "[0, 1]"]),
                        (["--ckpt", str(old), "--vary", "1"], ["old.pt", "training signals"])):
        with pytest.raises(SystemExit) as e:
            main(["generate", "--out", str(out), "--ckpt", str(ckpt), "-e", "cheeks_in", "-k", "8"] + args)
        err = capsys.readouterr().err.strip()
        assert e.value.code != 0 and len(err.splitlines()) == 1 and all(w in err for w in words), err
    assert not out.exists()


def test_the_shipped_model_carries_its_training_signals():
    model = load_checkpoint()
    bank = model.training_signals
    info = json.loads(read_checkpoint(model.path)["data_info"])
    assert bank is not None and bank.label.shape == (info["train_animations"],) == (108,)
    assert bank.progression.shape == (108, info["num_frames"])
    assert np.bincount(bank.label, minlength=len(model.classes)).tolist() == [9] * 12   # 9 training subjects
    # extremeness normalised over the training animations: 1 for the most extreme of each class
    for c in range(len(model.classes)):
        assert bank.extremeness[bank.label == c].max() == pytest.approx(1.0)
        assert 0.3 < bank.mean_intensity(c) < 0.95
    assert np.allclose(bank.progression[:, 0], 0.0) and np.allclose(bank.progression.max(1), 1.0)
    assert torch.is_tensor(read_checkpoint(model.path)["signals/progression"])


def test_the_varied_takes_row_of_evaluate(varied, tmp_path):
    from animateme.evaluate.methods import ours_method
    from animateme.evaluate.run import training_mean_signal

    ds, ckpt = varied
    model = load_checkpoint(ckpt)
    m = ours_method(model, "ours-varied", ds.classes, sampler="ddim", steps=3, vary=0.5)
    assert m.name == "Ours (varied takes)" and m.intensity == "training-mean" and m.stochastic
    assert "varied by 0.5" in m.notes
    prog, ext = training_mean_signal(ds)
    a = int(ds.test_indices[0])
    lab = int(ds.label[a])
    got = m.fn(ds.neutral[a], lab, prog[lab], float(ext[lab]), 3, 11)
    want = generate(ds.neutral[a], ds.classes[lab], float(ext[lab]), frames=8, progression=prog[lab], samples=3,
                    seed=11, sampler="ddim", steps=3, vary=0.5, checkpoint=model, temperature=1.0)
    assert np.array_equal(got, want.deformations)          # evaluate scores the learned distribution (T = 1)
    flat = ours_method(model, "ours-mean-signal", ds.classes, sampler="ddim", steps=3)
    assert not np.array_equal(flat.fn(ds.neutral[a], lab, prog[lab], float(ext[lab]), 3, 11), got)
    d = read_checkpoint(ckpt)
    for k in [k for k in d if k.startswith("signals/")]:
        d.pop(k)
    d.pop("digest", None)
    save_checkpoint(tmp_path / "old.pt", d)
    with pytest.raises(AnimateMeError, match="old.pt: ours-varied expects a model that carries its training"):
        ours_method(str(tmp_path / "old.pt"), "ours-varied", ds.classes)


def test_titles_name_the_training_intensity_and_the_variation():
    from animateme.export.viewer import _describe

    a = np.zeros((2, 3, 4, 3), np.float32)
    meta = {"expression": {"high_smile": 1.0}, "intensity": "training", "training_intensity": {"high_smile": 0.62},
            "vary": 0.5, "fps": 24, "seed": 3}
    assert intensity_text(meta) == "training intensity (high_smile 0.62), takes varied 0.5"
    assert intensity_text({"intensity": 0.8, "vary": 0.0}) == "intensity 0.8"
    assert intensity_text({"intensity": 1}) == "intensity 1"        # older metadata: no "vary"
    text = _describe(meta, {"animations": a, "textured": None})
    assert "training intensity (high_smile 0.62), takes varied 0.5, 3 frames at 24 fps, 2 samples" in text
