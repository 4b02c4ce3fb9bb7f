"""Golden outputs: same seeds -> the same animations, textures and report numbers (issue #14).

Recorded on the code before the architecture moves (tests/golden/golden.npz); every later commit
must reproduce them up to float summation order. The tiny models are trained for a few steps here,
so the training loops (LR schedules, EMAs, signals) are covered as well as sampling.

Regenerate (only after an intended change of behaviour, and say so in the commit message):

    ANIMATEME_REGEN_GOLDEN=1 OMP_NUM_THREADS=1 python -m pytest tests/test_golden.py -q

The test itself never writes the file unless that variable is set, so a real change fails here.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from _nn_fixtures import tiny_dataset

GOLDEN = Path(__file__).parent / "golden" / "golden.npz"
REGEN = os.environ.get("ANIMATEME_REGEN_GOLDEN") == "1"

pytestmark = pytest.mark.usefixtures("one_thread")


def _zero_gradient_numel(imgs: np.ndarray, cfg) -> np.ndarray:
    """Per autoencoder parameter, its size if its gradient is zero by construction, else 0.

    A conv bias that feeds a GroupNorm of one channel per group, or an attention key bias under
    the softmax, cannot change the output, so its gradient is float noise (~1e-9 here, against
    >= 1e-4 for every other bias). Adam normalises that noise into a full +-lr step, and its sign
    depends on the CPU's convolution kernels (AVX-512 and AVX2 machines differ), so the golden
    sum of such a parameter is compared within Adam's bound, every other one to float precision."""
    from animateme.texture.autoencoder import TextureAutoencoder, images_to_tensor

    torch.manual_seed(0)
    model = TextureAutoencoder(cfg)
    x = images_to_tensor(imgs[:2])
    (model.decode(model.posterior(x).mean) - x).abs().mean().backward()
    g = np.array([float(p.grad.abs().max()) for p in model.vae.parameters()])
    return np.array([p.numel() if gi < 1e-6 * g.max() else 0 for p, gi in zip(model.vae.parameters(), g)], np.int64)


def _geometry(tmp: Path) -> dict:
    from animateme.checkpoint import load_model
    from animateme.diffusion.schedule import ScheduleConfig
    from animateme.generation import generate
    from animateme.nn import DenoiserConfig
    from animateme.train import TrainConfig, learning_rate, train

    ds = tiny_dataset(n=12, subjects=3, classes=3, frames=6)
    ds.extremeness = np.linspace(0.55, 1.0, len(ds.label)).astype(np.float32)  # global != local scaling
    small = DenoiserConfig(channels=(8, 16, 16), identity_encoder=True, neutral_input=True, identity_dim=8,
                           identity_channels=(8, 8), time_dim=16, index_embedding_dim=4)
    cfg = TrainConfig(steps=12, batch_size=8, log_every=4, checkpoint_every=0, warmup_steps=3, seed=0,
                      threads=1, model=small, lr_final=2e-4, schedule=ScheduleConfig(num_steps=50))
    ckpt = train(ds, tmp / "run", cfg, progress=False)
    lm = load_model(ckpt)
    neu = ds.neutral[int(ds.test_indices[0])]
    out = {}
    # anchor=False: the sampler's raw output, as recorded (the neutral anchor, session 10, is an
    # exact subtraction on top of it, tested in test_pipelines.py)
    r = generate(neu, "cheeks_in=0.7,eyebrow=0.3", 0.8, frames=5, samples=2, seed=3, sampler="ddim", steps=6,
                 checkpoint=lm, progression="ease-in-out", anchor=False, temperature=1.0)
    out["geo_ddim"] = r.deformations
    out["geo_ddim_signal"] = r.signal
    r = generate(neu, "bareteeth", 0.9, frames=4, samples=1, seed=1, sampler="consistent", branch_step=20,
                 checkpoint=lm, anchor=False)
    out["geo_consistent"] = r.deformations
    r = generate(neu, timeline="0:neutral, 2:cheeks_in=1, 4:bareteeth=0.5+eyebrow=0.5", intensity=0.9,
                 sampler="dpm++2m", steps=5, checkpoint=lm, seed=2, temperature=0.5, anchor=False)
    out["geo_timeline"] = r.deformations
    out["geo_timeline_signal"] = r.signal
    out["lm_signal"] = np.asarray(lm.signal("eyebrow", [0.0, 0.5, 1.0], 0.7))
    out["lr_cosine"] = np.array([learning_rate(cfg, s) for s in range(cfg.steps)])
    out["prepared_signal_global"] = ds.expression_signal("global")
    out["prepared_signal_local"] = ds.expression_signal("local")
    return out


def _texture(tmp: Path, tpl, layout) -> dict:
    from _texture_fixtures import tiny_texture_model, open_mouth

    from animateme.texture.autoencoder import AEConfig, train_autoencoder
    from animateme.texture.generate import generate_textured, sample_textures
    from animateme.texture.synth import neutral_texture
    from animateme.texture.train import TextureTrainConfig, train_denoiser

    out = {}
    model = tiny_texture_model(layout, classes=("eyebrow", "mouth_open"), size=32, seed=0, num_steps=50)
    neutral_tex = neutral_texture(tpl.vertices, tpl.faces, skin=2, size=32, layout=layout)
    sig = (np.linspace(0, 1, 3)[:, None] * np.array([[0.2, 0.9]])).astype(np.float32)
    out["tex_ddim"] = sample_textures(model, neutral_tex, sig, seed=4, sampler="ddim", steps=4, branch_step=40,
                                      anchor=False)  # the raw output, as recorded (anchor: test_texture_generate)
    anim = np.stack([tpl.vertices, open_mouth(tpl, 0.006), open_mouth(tpl, 0.012)])[None].astype(np.float32)
    res = generate_textured(anim, tpl.faces, neutral_tex, checkpoint=model, expression="mouth_open", intensity=0.8,
                            seed=1, sampler="consistent", branch_step=30, anchor=False)
    out["tex_consistent"] = res.textures
    out["tex_consistent_signal"] = res.signal
    # training: the autoencoder's and the denoiser's loops (LR schedules, EMA)
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 255, (6, 16, 16, 3)).astype(np.uint8)
    ae_cfg = AEConfig(size=16, block_out_channels=(8, 8), norm_num_groups=8, steps=4, batch_size=2, warmup=2)
    ae, ae_log = train_autoencoder(imgs, ae_cfg, seed=0, log_every=1)
    out["ae_weights"] = np.array([float(p.detach().double().abs().sum()) for p in ae.parameters()])
    out["ae_free_numel"] = _zero_gradient_numel(imgs, ae_cfg)
    out["ae_loss"] = np.array([[row.get("step", 0), row.get("l1", 0.0)] for row in ae_log], np.float64)
    from animateme.diffusion.schedule import DiffusionSchedule

    tcfg = TextureTrainConfig(size=16, frames=3, ldm_steps=5, ldm_batch=4, ldm_warmup=2, unet_channels=(16, 16),
                              attention=(False, True), n_tokens=2, cross_attention_dim=16, log_every=1)
    lat = torch.from_numpy(rng.standard_normal((4, 3, 4, 4, 4)).astype(np.float32))
    tsig = np.abs(rng.standard_normal((4, 3, 2))).astype(np.float32)
    ema, log = train_denoiser(lat, tsig, np.eye(2, dtype=np.float32)[[0, 1, 0, 1]], np.array([0, 1, 2]), tcfg, 2,
                              schedule=DiffusionSchedule(num_steps=50))
    out["ldm_ema_weights"] = np.array([float(p.detach().double().abs().sum()) for p in ema.parameters()])
    out["ldm_loss_lr"] = np.array([[r["loss"], r["lr"]] for r in log], np.float64)
    return out


def _texture_data(tmp: Path) -> dict:
    from animateme.data.synthetic import synthesize_dataset
    from animateme.texture.synth import synthesize_texture_dataset
    from animateme.texture.train import TextureTrainConfig, load_texture_data

    synthesize_dataset(tmp / "ds", subjects=2, vertices=300, expressions=["eyebrow", "mouth_open"], frames=12,
                       head_motion=False)
    synthesize_texture_dataset(tmp / "ds", size=16)
    out = {}
    for scaling in ("global", "local"):
        td = load_texture_data(tmp / "ds", TextureTrainConfig(size=16, frames=4, scaling=scaling))
        out[f"texdata_signal_{scaling}"] = td.signal
    out["texdata_textures_sum"] = np.array([int(td.textures.astype(np.int64).sum())])
    return out


def _evaluation(tmp: Path) -> dict:
    from animateme.diffusion.schedule import ScheduleConfig
    from animateme.evaluate.classifier import ClassifierConfig
    from animateme.evaluate.pipeline import evaluate
    from animateme.nn.denoiser import DenoiserConfig
    from animateme.train import TrainConfig, train

    from animateme.evaluate.toy import toy_eval_data

    data = toy_eval_data(seed=0)
    cfg = TrainConfig(steps=8, batch_size=8, log_every=4, threads=1, checkpoint_every=0,
                      model=DenoiserConfig(channels=(8, 8, 8), encoder_convs=(1, 1, 1), decoder_convs=(1, 1, 1),
                                           signal_dim=3, identity_encoder=False, neutral_input=True),
                      schedule=ScheduleConfig(num_steps=50))
    ckpt = train(data, tmp / "erun", cfg, progress=False)
    res = evaluate(data, tmp / "rep", ckpt=ckpt, methods="ours-extreme,ours-varying,lstm,mean", samples=2,
                   sampler="ddim", steps=3, classifier_config=ClassifierConfig(pca_dim=8, hidden=16, fc_hidden=16,
                                                                               steps=30, seed=0),
                   train_baselines=True, baseline_steps=15, max_items=4, training_gap=False, anchor=False)
    keys = ("accuracy", "specificity_mm", "specificity_best_of_samples_mm", "specificity_of_sample_mean_mm",
            "per_frame_mm", "diversity_mm", "acceleration_mm", "fd")
    out = {}
    for row in res["rows"]:
        vals = []
        for k in keys:
            v = row.get(k)
            if isinstance(v, dict):
                v = v.get("mean")
            vals.extend(np.ravel(np.asarray(v if v is not None else np.nan, np.float64)).tolist())
        out[f"eval_{row['key']}"] = np.array(vals, np.float64)
    out["eval_rows"] = np.array(json.dumps([r["key"] for r in res["rows"]]))
    return out


@pytest.fixture(scope="module")
def outputs(tmp_path_factory, tpl, layout):
    tmp = tmp_path_factory.mktemp("golden")
    got = {}
    got.update(_geometry(tmp))
    got.update(_texture(tmp, tpl, layout))
    got.update(_texture_data(tmp))
    got.update(_evaluation(tmp))
    if REGEN:
        GOLDEN.parent.mkdir(exist_ok=True)
        np.savez_compressed(GOLDEN, **got)
    return got


def _golden() -> dict:
    if not GOLDEN.exists():
        pytest.fail(f"{GOLDEN} is missing; record it with ANIMATEME_REGEN_GOLDEN=1 (see this module's docstring)")
    with np.load(GOLDEN, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_golden_keys(outputs):
    assert sorted(outputs) == sorted(_golden())


@pytest.mark.parametrize("prefix", ["geo_", "lm_", "lr_", "prepared_", "tex_", "ae_", "ldm_", "texdata_", "eval_"])
def test_golden_values(outputs, prefix):
    gold = _golden()
    names = [k for k in gold if k.startswith(prefix)]
    assert names, prefix
    for k in names:
        g, o = gold[k], np.asarray(outputs[k])
        assert o.shape == g.shape and o.dtype == g.dtype, (k, o.shape, g.shape, o.dtype, g.dtype)
        if g.dtype == np.uint8:
            d = np.abs(o.astype(np.int16) - g.astype(np.int16))
            # uint8 rounding of float values may flip on summation order: at most 1 level, rarely
            assert d.max() <= 1 and (d > 0).mean() <= 1e-3, (k, d.max(), (d > 0).mean())
        elif g.dtype.kind in "iuSU":
            assert np.array_equal(o, g), k
        elif k == "ae_weights":
            # see _zero_gradient_numel: Adam moves each element of a zero-gradient parameter by at most
            # lr a step (the 4 steps' learning rates sum to < 4 lr), so its |sum| by < 2 x 4 lr x size
            free = np.asarray(outputs["ae_free_numel"])
            assert np.array_equal(free, gold["ae_free_numel"]) and 0 < (free > 0).sum() < free.size // 2
            np.testing.assert_allclose(o[free == 0], g[free == 0], rtol=1e-5, err_msg=k)
            assert (np.abs(o - g)[free > 0] <= 2 * 4 * 1e-3 * free[free > 0]).all(), (k, np.abs(o - g)[free > 0])
        else:
            scale = float(np.nanmax(np.abs(g))) if g.size and np.isfinite(g).any() else 1.0
            np.testing.assert_allclose(o, g, rtol=1e-5, atol=1e-6 * scale + 1e-12, equal_nan=True, err_msg=k)
