"""Textured extension (paper §4.2), the models: autoencoder training, LDM sampling through the
geometry's sampler, checkpoints (weights_only), textured outputs, training end to end. Tiny sizes."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from _texture_fixtures import open_mouth as _open_mouth, raise_brows as _raise_brows, tiny_texture_model  # noqa: E402,E501
from animateme.errors import AnimateMeError  # noqa: E402
from animateme.texture.metrics import texture_metrics  # noqa: E402
from animateme.texture.synth import TextureSynthesizer, sample_skin  # noqa: E402

# one torch thread for this module only (the conftest fixture restores it afterwards)
pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------- models
def _tiny_model(layout, classes=("eyebrow", "mouth_open"), size=32, residual=True, seed=0):
    return tiny_texture_model(layout, classes, size=size, residual=residual, seed=seed)


@pytest.fixture(scope="module")
def textures32(tpl, layout):
    s = TextureSynthesizer(layout, 32)
    out = []
    for i in range(6):
        skin = sample_skin(i)
        frames = np.stack([tpl.vertices, _open_mouth(tpl, 0.006 * (i % 3)), _raise_brows(tpl, 0.003 * (i % 2))])
        out.append(s.synthesize(frames, tpl.vertices, skin))
    return np.concatenate(out)


def test_autoencoder_round_trip_after_brief_training(textures32):
    from animateme.texture.autoencoder import AEConfig, train_autoencoder

    cfg = AEConfig(size=32, block_out_channels=(16, 16), norm_num_groups=8, steps=120, batch_size=4, lr=4e-3)
    ae, log = train_autoencoder(textures32, cfg, seed=0, log_every=50)
    assert log[-1]["l1"] < log[0]["l1"] * 0.6
    rec = ae.decode_latents(ae.encode_images(textures32))
    m = texture_metrics(rec, textures32)
    # the mean image (the best constant) as the reference a trained autoencoder must beat
    mean_img = np.repeat(textures32.mean(0, keepdims=True), len(textures32), 0)
    base = texture_metrics(mean_img, textures32)["psnr"]
    assert m["psnr"] > 23.5 and m["psnr"] > base + 2.0
    z = ae.encode_images(textures32)
    assert z.shape == (len(textures32), 4, 16, 16)
    assert 0.7 < float(z.std()) < 1.3                  # latent_scale normalises the latents


def test_texture_sampler_is_the_geometry_sampler(layout, tpl):
    from animateme.diffusion.samplers import sample
    from animateme.texture.generate import sample_textures

    model = _tiny_model(layout)
    nt = TextureSynthesizer(layout, 32).synthesize(tpl.vertices[None], tpl.vertices, sample_skin(1))[0]
    K = 4
    sig = np.zeros((K, 2), np.float32)
    sig[:, 0] = 0.7                                       # identical conditions on every frame
    imgs, lat = sample_textures(model, nt, sig, sampler="ddim", steps=6, seed=3, branch_step=20,
                                return_latents=True)
    assert imgs.shape == (1, K, 32, 32, 3)
    # consistent noise: identical conditions -> identical frames
    assert all(np.array_equal(imgs[0, 0], imgs[0, k]) for k in range(1, K))
    # the same numbers come straight out of animateme.diffusion.samplers.sample
    den = model.denoiser
    with torch.no_grad():
        z0 = model.autoencoder.encode_images(nt[None])
        cond = {"signal": torch.as_tensor(sig)[None], "label": torch.tensor([[[1.0, 0.0]]]),
                "neutral": z0[:, None]}
        y = sample(lambda x, t, c: den.eps(x, t, c["signal"], c["label"], c["neutral"], schedule=model.schedule),
                   cond, tuple(z0.shape[1:]),
                   schedule=model.schedule, sampler="ddim", steps=6, seed=3, branch_step=20)
        z = den.from_target(y[0], z0.expand(K, -1, -1, -1))
    assert torch.allclose(z, lat[0], atol=1e-5)
    # independent noise per frame breaks that; the consistent 1000-step DDPM sampler also holds
    ind = sample_textures(model, nt, sig, sampler="independent", seed=3, branch_step=20)
    assert not np.array_equal(ind[0, 0], ind[0, 1])
    con = sample_textures(model, nt, sig, sampler="consistent", branch_step=20, seed=3)
    assert all(np.array_equal(con[0, 0], con[0, k]) for k in range(1, K))
    # a sample's result does not depend on the other samples in the batch (keyed noise)
    two = sample_textures(model, np.stack([nt, nt[::-1]]), np.stack([sig, sig * 0.5]), sampler="ddim", steps=6,
                          seed=3, branch_step=20)
    assert np.abs(two[0].astype(int) - imgs[0].astype(int)).max() <= 1


def test_checkpoint_round_trip_weights_only(tmp_path, layout, tpl):
    from animateme.texture.generate import sample_textures
    from animateme.texture.ldm import load_texture_model, save_texture_checkpoint

    model = _tiny_model(layout, residual=False, seed=1)
    model.denoiser.target_scale.fill_(1.7)
    p = save_texture_checkpoint(tmp_path / "t.pt", model.autoencoder, model.denoiser, layout, model.classes,
                                model.schedule, {"size": 32}, {"note": "test"})
    raw = torch.load(p, weights_only=True)
    assert raw["format"] == "animateme.texture" and json.loads(raw["classes"]) == model.classes

    def leaves(o):
        if isinstance(o, dict):
            for v in o.values():
                yield from leaves(v)
        else:
            yield o
    assert all(isinstance(x, (torch.Tensor, str, int)) for x in leaves(raw))
    back = load_texture_model(p)
    assert back.ldm_config == model.ldm_config and back.layout.method == "synthetic"
    assert float(back.denoiser.target_scale) == pytest.approx(1.7)
    nt = np.full((32, 32, 3), 128, np.uint8)
    sig = np.linspace(0, 1, 3)[:, None] * np.array([[0.0, 1.0]], np.float32)
    a = sample_textures(model, nt, sig, sampler="ddim", steps=4, seed=0, branch_step=20)
    b = sample_textures(back, nt, sig, sampler="ddim", steps=4, seed=0, branch_step=20)
    assert np.array_equal(a, b)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(AnimateMeError):
        load_texture_model(tmp_path / "bad.pt")


def test_texture_configs_saved_with_the_old_names_load_the_same_model(tmp_path, layout):
    """ldm_config / train configs written before one name per quantity (#14) say eps_skip and
    carry the schedule (num_train_steps, beta_start, beta_end): eps_skip is read as prior_skip (a
    False is not lost to the defaults), the schedule keys are the schedule's (ScheduleConfig), not
    the model config's, so the denoiser built from them computes the same eps."""
    from animateme.diffusion.schedule import ScheduleConfig
    from animateme.texture.ldm import LDMConfig, TextureDenoiser
    from animateme.texture.train import TextureTrainConfig

    model = _tiny_model(layout, seed=2)
    cfg = model.ldm_config
    old = {("eps_skip" if k == "prior_skip" else k): v for k, v in cfg.to_dict().items()}
    old.update(eps_skip=False, num_train_steps=50, beta_start=1e-4, beta_end=0.02)
    back = LDMConfig.from_dict(old)
    assert back.prior_skip is False and not hasattr(back, "num_steps") and not hasattr(back, "beta_start")
    assert ScheduleConfig.split_model_config(old)[1] == ScheduleConfig(num_steps=50)
    a, b = TextureDenoiser(back).eval(), TextureDenoiser(LDMConfig.from_dict({**cfg.to_dict(), "prior_skip": False}))
    b.load_state_dict(model.denoiser.state_dict())
    a.load_state_dict(model.denoiser.state_dict())
    g = torch.Generator().manual_seed(0)
    c, h = cfg.latent_channels, cfg.latent_size
    x, z0 = torch.randn(2, c, h, h, generator=g), torch.randn(2, c, h, h, generator=g)
    t, sig, lab = torch.tensor([3, 40]), torch.rand(2, 2, generator=g), torch.eye(2)
    with torch.no_grad():
        ea, eb = a.eps(x, t, sig, lab, z0, schedule=model.schedule), b.eval()(x, t, sig, lab, z0)
        skip = model.denoiser.eps(x, t, sig, lab, z0, schedule=model.schedule)  # prior_skip=True
    torch.testing.assert_close(ea, eb, rtol=0, atol=0)
    # the prior skip adds exactly sqrt(1 - ab_t) x_t of the model's schedule
    want = (1 - model.schedule.alpha_bar[t]).sqrt().float().view(-1, 1, 1, 1) * x
    torch.testing.assert_close(skip - ea, want, rtol=1e-5, atol=1e-6)
    tc = TextureTrainConfig.from_dict({"eps_skip": False, "size": 16})
    assert tc.prior_skip is False and tc.ldm_config(2, 4).prior_skip is False
    (tmp_path / "t.toml").write_text("eps_skip = false\n")
    assert TextureTrainConfig.from_toml(tmp_path / "t.toml").prior_skip is False


def test_generate_textured_writes_obj_glb_mp4(tmp_path, layout, tpl):
    from animateme.export.gltf import read_textured_glb
    from animateme.texture.generate import generate_textured

    model = _tiny_model(layout)
    anim = np.stack([tpl.vertices, _open_mouth(tpl, 0.005), _open_mouth(tpl, 0.01)])
    res = generate_textured(anim, tpl.faces, neutral_texture=2, checkpoint=model, expression="mouth_open",
                            sampler="consistent", branch_step=10, out=tmp_path, formats=("obj", "glb", "mp4"),
                            render_size=64)
    assert res.textures.shape == (1, 3, 32, 32, 3)
    assert len(res.files["obj"]) == 3
    obj = (tmp_path / res.files["obj"][0]).read_text().splitlines()
    nv = tpl.n_vertices + layout.n_fill_vertices
    assert sum(line.startswith("v ") for line in obj) == nv
    assert sum(line.startswith("vt ") for line in obj) == nv
    assert obj[1] == "mtllib frame_000.mtl"
    assert "map_Kd frame_000.png" in (tmp_path / "textured" / "frame_000.mtl").read_text()
    assert (tmp_path / "textured" / "frame_000.png").stat().st_size > 100
    g = read_textured_glb(tmp_path / "animation_textured.glb")
    v_aug, f_aug, uv_aug = layout.augment(anim)
    assert np.allclose(g["frames"], v_aug, atol=1e-6) and np.array_equal(g["faces"], f_aug)
    assert np.allclose(g["uv"], uv_aug, atol=1e-6) and np.array_equal(g["textures"], res.textures[0])
    assert g["times"] == pytest.approx([0.0, 1 / 24, 2 / 24])   # 24 fps by default (Blender's)
    assert (tmp_path / "preview_textured.mp4").stat().st_size > 500
    with pytest.raises(AnimateMeError, match="texture layout"):
        generate_textured(anim[:, :10], tpl.faces, checkpoint=model)


def test_train_texture_cli_end_to_end(tmp_path):
    import typer
    from typer.testing import CliRunner

    from animateme.cli.texture import register
    from animateme.data.synthetic import synthesize_dataset
    from animateme.texture.ldm import load_texture_model

    synthesize_dataset(tmp_path / "ds", subjects=2, vertices=300, expressions=["eyebrow", "mouth_open"],
                       frames=20, head_motion=False)
    app = typer.Typer()
    register(app)
    r = CliRunner().invoke(app, ["synth-texture", str(tmp_path / "ds"), "--size", "32"])
    assert r.exit_code == 0, r.output
    pngs = sorted((tmp_path / "ds").glob("*/eyebrow/*.png"))
    assert len(pngs) == 40
    from animateme.texture.train import TextureTrainConfig, train_texture

    cfg = TextureTrainConfig(size=32, frames=6, ae_steps=3, ldm_steps=3, ae_channels=(8, 16), unet_channels=(16, 16),
                             attention=(False, True), ae_batch=2, ldm_batch=4, n_tokens=2, cross_attention_dim=16,
                             log_every=1)
    s = train_texture(tmp_path / "ds", tmp_path / "run", cfg)
    assert s["data"]["train"] == 2 and s["data"]["test"] == 2
    m = load_texture_model(tmp_path / "run" / "texture.pt")
    assert m.classes == ["eyebrow", "mouth_open"] and m.size == 32
    log = json.loads((tmp_path / "run" / "train_log.json").read_text())
    assert [r["stage"] for r in log["log"]].count("ldm") == 3
    # generate-texture from an animation.npz (the geometry generator's output format)
    from animateme.data.coma import read_dataset

    raw = read_dataset(tmp_path / "ds")
    frames = raw.sequences[0].frames[:5]
    sig = np.linspace(0, 1, 5)[:, None] * np.array([[1.0, 0.0]], np.float32)
    np.savez(tmp_path / "animation.npz", animations=frames[None], faces=raw.faces, signal=sig,
             metadata=np.array(json.dumps({"classes": ["eyebrow", "mouth_open"]})))
    r = CliRunner().invoke(app, ["generate-texture", "--ckpt", str(tmp_path / "run" / "texture.pt"),
                                 "--animation", str(tmp_path / "animation.npz"), "--sampler", "ddim",
                                 "--steps", "3", "--no-video", "--out", str(tmp_path / "gen")])
    assert r.exit_code == 0, r.output
    assert len(list((tmp_path / "gen" / "textured").glob("*.obj"))) == 5
    assert (tmp_path / "gen" / "animation_textured.glb").exists()
    # missing textures are a one-line user error naming the file
    next((tmp_path / "ds").glob("*/mouth_open/*.000003.png")).unlink()
    with pytest.raises(AnimateMeError, match="000003.png"):
        train_texture(tmp_path / "ds", tmp_path / "run2", cfg)


def test_ldm_resumes_mid_log_window_after_a_hard_kill(tmp_path):
    """A run killed right after a periodic state (a step between two log rows) resumes to the
    same EMA weights and log rows (the state holds the log's running window and both RNGs)."""
    from animateme.diffusion.schedule import DiffusionSchedule
    from animateme.texture.train import TextureTrainConfig, train_denoiser

    cfg = TextureTrainConfig(size=16, frames=3, ldm_steps=6, ldm_batch=2, ldm_warmup=2, unet_channels=(16, 16),
                             attention=(False, True), n_tokens=2, cross_attention_dim=16, log_every=2,
                             checkpoint_every=3)
    rng = np.random.default_rng(0)
    lat = torch.from_numpy(rng.standard_normal((3, 3, 4, 4, 4)).astype(np.float32))
    sig = np.abs(rng.standard_normal((3, 3, 2))).astype(np.float32)
    args = (lat, sig, np.eye(2, dtype=np.float32)[[0, 1, 0]], np.array([0, 1]), cfg, 2)
    kw = dict(schedule=DiffusionSchedule(num_steps=50), state_path=tmp_path / "s.pt")
    ema_a, log_a = train_denoiser(*args, **kw)

    class Killed(Exception):
        pass

    def kill(ema, step):
        raise Killed

    with pytest.raises(Killed):
        train_denoiser(*args, on_checkpoint=kill, **kw)
    assert torch.load(tmp_path / "s.pt", weights_only=True)["step"] == 3
    ema_b, log_b = train_denoiser(*args, resume=True, **kw)
    assert [(r["step"], r["loss"], r["lr"]) for r in log_b] == [(r["step"], r["loss"], r["lr"]) for r in log_a]
    assert [r["step"] for r in log_a] == [2, 4, 6]
    sa, sb = ema_a.state_dict(), ema_b.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
