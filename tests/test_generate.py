"""animateme.generate / `animateme generate`: outputs, reproducibility, consistency, bad input."""
from __future__ import annotations

import json

import imageio.v3 as iio
import numpy as np
import pytest

from animateme.cli import main
from animateme.diffusion.schedule import ScheduleConfig
from animateme.errors import AnimateMeError
from animateme.export.gltf import read_glb_morph_targets
from animateme.generation import generate, load_checkpoint, parse_expression, progression_curve
from animateme.mesh.io import write_mesh
from animateme.nn import DenoiserConfig
from animateme.train import TrainConfig, train

from _nn_fixtures import tiny_dataset

SMALL = DenoiserConfig(channels=(8, 16, 16), identity_dim=8, identity_channels=(8, 8), time_dim=16,
                       index_embedding_dim=4)
SCHEDULE = ScheduleConfig(num_steps=50)  # a 50-step schedule: full chains stay fast


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    ds = tiny_dataset(n=12, subjects=3, classes=3, frames=8)
    run = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(steps=40, batch_size=8, log_every=10, checkpoint_every=0, warmup_steps=5, seed=0,
                      threads=1, model=SMALL, schedule=SCHEDULE)
    ckpt = train(ds, run, cfg)
    return ds, ckpt, load_checkpoint(ckpt)


def _neutral(ds):
    return ds.neutral[int(ds.test_indices[0])]


def test_generate_writes_every_output(trained, tmp_path):
    ds, ckpt, model = trained
    out = tmp_path / "out"
    res = generate(_neutral(ds), "cheeks_in", 0.8, frames=6, samples=2, sampler="ddim", steps=10,
                   checkpoint=model, out=out, render_size=64)
    N = ds.template.vertices.shape[0]
    assert res.animations.shape == (2, 6, N, 3) and res.animations.dtype == np.float32
    assert np.allclose(res.animations - res.neutral[None, None], res.deformations, atol=1e-6)
    # the expression signal: one-hot(class) * progression * intensity
    c = ds.classes.index("cheeks_in")
    assert np.allclose(res.signal[:, c], np.linspace(0, 1, 6) * 0.8, atol=1e-6)
    assert np.count_nonzero(res.signal.sum(0)) == 1
    with np.load(out / "animation.npz", allow_pickle=False) as z:
        assert z["animations"].shape == (2, 6, N, 3)
        meta = json.loads(str(z["metadata"]))
    assert meta["sampler"] == "ddim" and meta["intensity"] == 0.8 and meta["expression"] == {"cheeks_in": 1.0}
    assert len(list((out / "sample_000").glob("frame_*.ply"))) == 6
    assert len(list((out / "sample_001").glob("frame_*.ply"))) == 6
    base, targets, faces, times = read_glb_morph_targets(out / "animation.glb")
    assert targets.shape == (6, N, 3) and np.allclose(targets, res.animations[0], atol=1e-6)
    video = iio.imread(out / "preview.mp4")
    assert video.shape[0] == 6 and video.shape[2] > video.shape[1]  # two samples side by side
    gif = iio.imread(out / "preview.gif", index=None)  # (pillow merges identical consecutive frames)
    assert 1 <= gif.shape[0] <= 6 and abs(gif.shape[2] - video.shape[2]) <= 1
    assert (out / "preview.gif").stat().st_size > 0
    assert not any(p.name.startswith(".staging") for p in out.iterdir())


def test_seeds_reproduce_and_differ(trained):
    ds, _, model = trained
    kw = dict(frames=5, sampler="ddim", steps=8, checkpoint=model)
    a = generate(_neutral(ds), "bareteeth", seed=1, **kw).animations
    b = generate(_neutral(ds), "bareteeth", seed=1, **kw).animations
    c = generate(_neutral(ds), "bareteeth", seed=2, **kw).animations
    assert np.array_equal(a, b)
    assert np.abs(a - c).max() > 1e-5


def test_temperature_trades_diversity_for_the_average_take(trained):
    ds, _, model = trained
    kw = dict(frames=4, samples=3, sampler="ddim", steps=8, checkpoint=model, seed=3)
    hot = generate(_neutral(ds), "bareteeth", **kw)             # deterministic DDIM's default: 1.5
    warm = generate(_neutral(ds), "bareteeth", temperature=1.0, **kw)
    cool = generate(_neutral(ds), "bareteeth", temperature=0.3, **kw)
    cold = generate(_neutral(ds), "bareteeth", temperature=0.0, **kw)
    spread = [float(np.abs(r.deformations - r.deformations.mean(0)).mean()) for r in (hot, warm, cool, cold)]
    # tau 0: one deterministic take (up to float summation order across batch rows)
    assert spread[0] > 1.2 * spread[1] and spread[1] > spread[2] > 1e-3 * spread[1] and spread[3] < 1e-6 * spread[1]
    assert hot.metadata["temperature"] == 1.5 and warm.metadata["temperature"] == 1.0
    assert cold.metadata["temperature"] == 0.0
    hot_again = generate(_neutral(ds), "bareteeth", temperature=1.5, **kw)
    np.testing.assert_array_equal(hot.deformations, hot_again.deformations)
    # the stochastic samplers default to 1 (they draw fresh noise every step), so does DDIM with eta > 0
    assert generate(_neutral(ds), "bareteeth", **{**kw, "sampler": "dpm++2m-sde"}).metadata["temperature"] == 1.0
    assert generate(_neutral(ds), "bareteeth", eta=0.5, **kw).metadata["temperature"] == 1.0
    with pytest.raises(AnimateMeError, match="temperature"):
        generate(_neutral(ds), "bareteeth", temperature=3.0, **kw)


def test_default_branch_step_is_T_every_frame_from_the_shared_noise(trained):
    ds, _, model = trained
    kw = dict(frames=5, sampler="ddim", steps=10, checkpoint=model, seed=4, temperature=1.0)
    res = generate(_neutral(ds), "bareteeth", **kw)
    T = model.schedule.num_steps
    assert res.metadata["branch_step"] == T
    assert res.metadata["frame_evaluations"] == 5 * 10  # no shared trunk: K chains of 10 steps
    # the apex frame of the animation equals a one-frame animation with the apex's signal
    alone = generate(_neutral(ds), "bareteeth", frames=2, progression=np.array([1.0, 1.0]), sampler="ddim",
                     steps=10, checkpoint=model, seed=4, temperature=1.0)
    assert np.abs(alone.deformations[0, 1] - res.deformations[0, -1]).max() <= 1e-5 * (
        np.abs(res.deformations[0, -1]).max() + 1e-9)
    assert T == 50
    trunk = generate(_neutral(ds), "bareteeth", branch_step=T // 2, **kw)
    assert trunk.metadata["frame_evaluations"] == 10 + 5 * 4  # frame 0 alone until t < T / 2
    with pytest.raises(AnimateMeError, match="branch-step"):
        generate(_neutral(ds), "bareteeth", branch_step=T + 1, **kw)


def test_consistent_sampler_identical_conditions_identical_frames(trained):
    ds, _, model = trained
    # intensity 0: every frame gets the same (zero) expression signal (the raw output: anchored,
    # every frame would be exactly the neutral)
    T = model.schedule.num_steps  # 50
    res = generate(_neutral(ds), "bareteeth", 0.0, frames=4, checkpoint=model, branch_step=T // 5,
                   sampler="consistent", anchor=False)
    anchored = generate(_neutral(ds), "bareteeth", 0.0, frames=4, checkpoint=model, branch_step=T // 5,
                        sampler="consistent")
    assert np.abs(anchored.deformations).max() <= 1e-4 * np.abs(res.deformations).max()
    d = res.deformations[0]
    scale = np.abs(d).max() + 1e-9
    for k in range(1, 4):
        assert np.abs(d[k] - d[0]).max() <= 1e-4 * scale
    ind = generate(_neutral(ds), "bareteeth", 0.0, frames=4, checkpoint=model, sampler="independent")
    assert np.abs(ind.deformations[0, 1] - ind.deformations[0, 0]).max() > 10 * np.abs(d[1] - d[0]).max()
    assert res.metadata["network_calls"] == T + T // 5  # frame 0's chain, then the branched frames batched
    assert res.metadata["frame_evaluations"] == T + T // 5 * 3


def test_expression_mix_and_progression_parsing(tmp_path):
    classes = ["bareteeth", "eyebrow", "high_smile"]
    assert np.allclose(parse_expression("high_smile=0.8,eyebrow=0.4", classes), [0, 0.4, 0.8])
    with pytest.raises(AnimateMeError, match="valid: bareteeth, eyebrow, high_smile"):
        parse_expression("grin", classes)
    p = progression_curve("ease-in-out", 5)
    assert p[0] == 0 and p[-1] == 1 and np.all(np.diff(p) >= 0) and abs(p[2] - 0.5) < 1e-6
    f = tmp_path / "p.txt"
    f.write_text("0\n0.5\n1\n")
    assert np.allclose(progression_curve(str(f), 5), [0, 0.25, 0.5, 0.75, 1])
    f.write_text("0\n2\n")
    with pytest.raises(AnimateMeError, match="in \\[0, 1\\]"):
        progression_curve(str(f), 5)


def _cli_error(args, capsys):
    with pytest.raises(SystemExit) as e:
        main(args)
    err = capsys.readouterr().err.strip()
    assert e.value.code != 0
    return err


def test_cli_bad_inputs(trained, tmp_path, capsys):
    ds, ckpt, _ = trained
    good = tmp_path / "neutral.ply"
    write_mesh(good, _neutral(ds), ds.template.faces)
    out = tmp_path / "never"
    base = ["generate", str(good), "--ckpt", str(ckpt), "--out", str(out), "--sampler", "ddim", "--steps", "2"]
    err = _cli_error(base + ["-e", "grin"], capsys)
    assert "unknown 'grin'" in err and "cheeks_in" in err and len(err.splitlines()) == 1
    assert "intensity" in _cli_error(base + ["-i", "1.5"], capsys)
    assert "frames" in _cli_error(base + ["-k", "1"], capsys)
    assert "temperature" in _cli_error(base + ["--temperature", "-1"], capsys)
    wrong = tmp_path / "wrong.ply"
    write_mesh(wrong, _neutral(ds)[:-3], ds.template.faces[:10])
    assert "wrong.ply" in _cli_error(["generate", str(wrong)] + base[2:], capsys)
    nanp = tmp_path / "nan.ply"
    write_mesh(nanp, _neutral(ds), ds.template.faces, binary=False)
    lines = nanp.read_text().splitlines()
    first_vertex = lines.index("end_header") + 1
    lines[first_vertex + 3] = "0.1 nan 0.2"
    nanp.write_text("\n".join(lines) + "\n")
    err = _cli_error(["generate", str(nanp)] + base[2:], capsys)
    assert "nan.ply" in err and ("NaN" in err or "finite" in err)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    assert "junk.pt" in _cli_error(["generate", str(good), "--ckpt", str(junk), "--out", str(out)], capsys)
    assert not out.exists()


def test_top_level_api_works_twice_in_one_process(trained):
    """``animateme.generate`` stays the function after the first call (no submodule of that name
    shadows it), and a second call gives the same animation for the same seed."""
    import animateme

    ds, ckpt, model = trained
    first = animateme.generate(_neutral(ds), "cheeks_in", 0.5, frames=4, samples=1, sampler="ddim", steps=5,
                               checkpoint=model, seed=3)
    assert callable(animateme.generate)
    second = animateme.generate(_neutral(ds), "cheeks_in", 0.5, frames=4, samples=1, sampler="ddim", steps=5,
                                checkpoint=model, seed=3)
    assert np.array_equal(first.animations, second.animations)
    assert first.animations.shape[:2] == (1, 4)


@pytest.mark.parametrize("sampler", ["ddim", "dpm++2m-sde", "consistent"])
def test_sampling_with_the_prepared_neutral_equals_the_plain_passes(trained, sampler):
    """sample_deformations (the GeometryPipeline) computes the neutral's share of each pass once
    per sample; a network without that hook is called on the neutral at every step: the same
    animation."""
    import torch

    from animateme.generation import sample_deformations
    from animateme.pipelines import GeometryPipeline

    ds, _, m = trained

    class Plain(torch.nn.Module):  # the same network without Denoiser.prepare_neutral
        def __init__(self, net):
            super().__init__()
            self.net = net

        def eps(self, *args, **kw):
            return self.net.eps(*args, **kw)

    neu = _neutral(ds)
    sig = np.zeros((4, len(m.classes)), np.float32)
    sig[:, 0] = np.linspace(0, 1, 4)
    kw = dict(samples=2, seed=3, sampler=sampler, branch_step=m.schedule.num_steps // 2,
              steps=None if sampler == "consistent" else 6,  # consistent: the full 50-step chain
              anchor=False)  # the passes themselves (the anchor's subtraction would cancel most of them)
    a = sample_deformations(m, neu.astype(np.float32), sig, **kw)
    b = sample_deformations(GeometryPipeline(Plain(m.model), m.schedule, m.normalisation),
                            neu.astype(np.float32), sig, **kw)
    assert np.abs(a).max() > 1e-4
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-6 * np.abs(a).max() + 1e-9)


def test_the_cli_defaults_to_ddim_10_at_temperature_1_5(trained, tmp_path, capsys):
    """`generate` without --sampler / --temperature: deterministic DDIM, 10 network calls, the
    takes at temperature 1.5 (what session 23 measured); the same as the Python API's default."""
    ds, ckpt, model = trained
    neu = tmp_path / "n.ply"
    write_mesh(neu, _neutral(ds), ds.template.faces)
    base = ["generate", str(neu), "--ckpt", str(ckpt), "-e", "cheeks_in", "--frames", "4", "--samples", "2",
            "--formats", "npz", "--threads", "1", "--quiet"]
    for args, want in (([], ("ddim", 1.5, 10)), (["-t", "1"], ("ddim", 1.0, 10)),
                       (["--sampler", "dpm++2m-sde"], ("dpm++2m-sde", 1.0, 10))):
        out = tmp_path / f"o{len(args)}{want[0]}"
        with pytest.raises(SystemExit) as ok:
            main(base + ["--out", str(out)] + args)
        assert ok.value.code in (0, None)
        meta = json.loads((out / "metadata.json").read_text())
        assert (meta["sampler"], meta["temperature"], meta["network_calls"]) == want
        assert f"temperature {want[1]:g}" in capsys.readouterr().out
    api = generate(_neutral(ds), "cheeks_in", frames=4, samples=2, checkpoint=model)
    cli = np.load(tmp_path / "o0ddim" / "animation.npz")
    np.testing.assert_allclose(cli["deformations"], api.deformations, atol=1e-6)
    assert api.metadata["temperature"] == 1.5


def test_the_strip_title_names_the_sampler_and_its_temperature():
    from animateme.generation import _strip_title

    meta = {"expression": {"high_smile": 1.0}, "intensity": 1.0, "frames": 40, "fps": 24, "sampler": "ddim",
            "temperature": 1.5, "seed": 0}
    title = _strip_title(meta)
    assert "high_smile=1" in title and "ddim sampler at temperature 1.5, seed 0" in title
    meta.pop("temperature")                     # an older animation.npz's metadata
    assert "ddim sampler, seed 0" in _strip_title(meta)
