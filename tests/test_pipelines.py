"""The geometry and texture pipelines (model + schedule (+ normalisation) -> samples): loaded from a
checkpoint they give the samples of the loose functions and of `animateme.generate`, and the
sampling loop written out by hand with the samplers."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from animateme.diffusion.samplers import sample
from animateme.diffusion.schedule import ScheduleConfig
from animateme.diffusion.settings import SamplingSettings
from animateme.nn import DenoiserConfig
from animateme.pipelines import GeometryPipeline
from animateme.texture.pipeline import TexturePipeline

from _nn_fixtures import tiny_dataset

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def trained(tmp_path_factory, one_thread):
    from animateme.train import TrainConfig, train

    ds = tiny_dataset(n=12, subjects=3, classes=3, frames=5)
    cfg = TrainConfig(steps=6, batch_size=8, log_every=3, checkpoint_every=0, warmup_steps=2, seed=0, threads=1,
                      model=DenoiserConfig(channels=(8, 16, 16), identity_encoder=True, neutral_input=True,
                                           identity_dim=8, identity_channels=(8, 8), time_dim=16,
                                           index_embedding_dim=4),
                      schedule=ScheduleConfig(num_steps=40))
    return ds, train(ds, tmp_path_factory.mktemp("run"), cfg, progress=False)


def test_geometry_pipeline_from_a_checkpoint_samples_what_generate_and_the_hand_written_loop_do(trained):
    from animateme.checkpoint import load_model
    from animateme.generation import generate, sample_deformations

    ds, ckpt = trained
    pipe = GeometryPipeline.from_checkpoint(ckpt)
    assert pipe.num_steps == 40 and pipe.classes == list(ds.classes)
    neu = ds.neutral[int(ds.test_indices[0])]
    r = generate(neu, f"{ds.classes[1]}=0.7,{ds.classes[2]}=0.3", 0.8, frames=4, samples=2, seed=3,
                 sampler="ddim", steps=5, checkpoint=str(ckpt))
    settings = SamplingSettings("ddim", steps=5)
    assert pipe.resolve(settings).temperature == 1.5 == r.metadata["temperature"]  # deterministic DDIM's default, both ways
    d = pipe(neu, r.signal, samples=2, seed=3, settings=settings)
    assert d.shape == (2, 4, ds.num_vertices, 3) and d.dtype == np.float32
    np.testing.assert_array_equal(d, r.deformations)          # generate() composes this pipeline
    lm = load_model(ckpt)
    np.testing.assert_array_equal(sample_deformations(lm, neu, r.signal, samples=2, seed=3, settings=settings), d)
    # the loop by hand: the samplers on the network's eps (no neutral preparation), in network units
    nn_ = lm.normalise_neutral(neu)
    cond = {"signal": torch.as_tensor(r.signal).expand(2, -1, -1), "neutral": nn_.expand(2, 1, -1, -1)}
    with torch.no_grad():
        x = sample(lambda x, t, c: lm.eps(x, t, c["signal"], c["neutral"]), cond, tuple(nn_.shape),
                   schedule=lm.schedule, seed=3, sampler="ddim", steps=5, branch_step=40, temperature=1.5)
    raw = lm.denormalise(x).numpy()
    np.testing.assert_allclose(pipe(neu, r.signal, samples=2, seed=3, settings=settings.replace(anchor=False)),
                               raw, rtol=1e-4, atol=1e-7)
    # the neutral anchor: the signal starts at the neutral, so each take's frame 0 is subtracted
    np.testing.assert_allclose(d, raw - raw[:, :1], rtol=1e-4, atol=1e-7)
    # the samples depend on the seed and on the schedule the pipeline holds
    assert not np.allclose(pipe(neu, r.signal, samples=2, seed=4, settings=settings), d)
    from animateme.diffusion.schedule import DiffusionSchedule

    other = GeometryPipeline(pipe.model, DiffusionSchedule(num_steps=40, beta_end=0.03), pipe.normalisation)
    assert not np.allclose(other(neu, r.signal, samples=2, seed=3, settings=settings), d)


@pytest.mark.parametrize("sampler,steps,branch", [("ddim", 5, None), ("dpm++2m-sde", 4, None),
                                                   ("consistent", None, 12), ("unipc", 4, 20)])
def test_the_neutral_anchor_subtracts_each_takes_own_neutral_output(trained, sampler, steps, branch):
    ds, ckpt = trained
    pipe = GeometryPipeline.from_checkpoint(ckpt)
    neu = ds.neutral[int(ds.test_indices[0])]
    st = SamplingSettings(sampler, steps=steps, branch_step=branch)
    prog = np.array([0.0, 0.3, 0.7, 1.0], np.float32)
    sig = (prog[:, None] * np.array([[0.0, 0.8, 0.3]])).astype(np.float32)   # starts at the neutral
    raw = pipe(neu, sig, samples=3, seed=5, settings=st.replace(anchor=False))
    d = pipe(neu, sig, samples=3, seed=5, settings=st)
    assert float(np.abs(raw[:, 0]).max()) > 1e-5          # the raw take does not start at the neutral
    assert np.array_equal(d[:, 0], np.zeros_like(d[:, 0]))  # the anchored one does, exactly
    np.testing.assert_allclose(d, raw - raw[:, :1], rtol=1e-5, atol=1e-8)
    # a signal that does not start at the neutral: one extra neutral frame, sampled with the same
    # noise (appended last), is the anchor; the K frames are the raw ones of that longer signal
    sig2 = (np.array([0.5, 0.7, 1.0], np.float32)[:, None] * np.array([[0.0, 0.8, 0.3]])).astype(np.float32)
    d2 = pipe(neu, sig2, samples=2, seed=6, settings=st)
    ext = np.concatenate([sig2, np.zeros((1, 3), np.float32)])
    raw2 = pipe(neu, ext, samples=2, seed=6, settings=st.replace(anchor=False))
    assert d2.shape == (2, 3, ds.num_vertices, 3)
    np.testing.assert_allclose(d2, raw2[:, :-1] - raw2[:, -1:], rtol=1e-5, atol=1e-8)
    assert float(np.abs(d2[:, 0]).max()) > 0   # frame 0 is not the neutral here, so not zeroed
    # one neutral per sample and per-sample signals: each take anchored on its own
    many = pipe(np.stack([neu, neu]), np.stack([sig, sig]), samples=2, seed=5, settings=st)
    np.testing.assert_allclose(many, d[:2], rtol=1e-5, atol=1e-8)


def test_the_independent_sampler_is_not_anchored(trained):
    ds, ckpt = trained
    pipe = GeometryPipeline.from_checkpoint(ckpt)
    sig = (np.linspace(0, 1, 3, dtype=np.float32)[:, None] * np.array([[0.0, 0.8, 0.3]])).astype(np.float32)
    st = SamplingSettings("independent")
    assert not st.anchored and st.anchor and SamplingSettings("ddim").anchored
    a = pipe(ds.neutral[0], sig, seed=1, settings=st)
    np.testing.assert_array_equal(a, pipe(ds.neutral[0], sig, seed=1, settings=st.replace(anchor=False)))
    assert float(np.abs(a[:, 0]).max()) > 1e-5   # its frames' noises differ, so frame 0 is no anchor


def test_the_shipped_model_starts_at_the_neutral_only_when_anchored():
    """The shipped model's raw frame 0 is a visible offset (about 0.25 mm on the varied default's
    held-out faces); the anchor removes it from every frame of the take."""
    from animateme.generation import generate

    a = generate(None, "high_smile", 1.0, frames=6, samples=2, seed=0, sampler="ddim", steps=6)
    r = generate(None, "high_smile", 1.0, frames=6, samples=2, seed=0, sampler="ddim", steps=6, anchor=False)
    off = np.linalg.norm(r.deformations[:, 0], axis=-1).mean() * 1e3
    assert off > 0.05, off                                    # mm
    assert np.array_equal(a.animations[:, 0], np.repeat(a.neutral[None], 2, 0))
    np.testing.assert_allclose(a.deformations, r.deformations - r.deformations[:, :1], atol=1e-7)
    assert a.metadata["anchor"] is True and r.metadata["anchor"] is False


def test_geometry_pipeline_checks_settings_against_its_schedule(trained):
    from animateme.errors import AnimateMeError

    ds, ckpt = trained
    pipe = GeometryPipeline.from_checkpoint(ckpt)
    assert pipe.resolve().branch_step == 40                                   # None = T
    assert GeometryPipeline(pipe.model, pipe.schedule, pipe.normalisation,
                            default_branch_step=16).resolve().branch_step == 16
    with pytest.raises(AnimateMeError, match="branch-step"):
        pipe(ds.neutral[0], np.zeros((3, 3), np.float32), settings=SamplingSettings(branch_step=41))


def test_the_shipped_geometry_pipeline():
    pipe = GeometryPipeline.from_checkpoint(None)
    assert pipe.num_steps == 1000 and len(pipe.classes) == 12 and pipe.template is not None


def test_texture_pipeline_from_a_checkpoint_samples_what_sample_textures_does(tmp_path, layout, tpl):
    from _texture_fixtures import save_tiny_texture_model, tiny_texture_model

    from animateme.texture.generate import generate_textured, sample_textures
    from animateme.texture.synth import neutral_texture

    model = tiny_texture_model(layout, num_steps=50)
    path = save_tiny_texture_model(tmp_path / "t.pt", model)
    pipe = TexturePipeline.from_checkpoint(path)
    assert (pipe.num_steps, pipe.default_branch_step, pipe.size, pipe.classes) == (50, 40, model.size, model.classes)
    nt = neutral_texture(tpl.vertices, tpl.faces, skin=1, size=model.size, layout=layout)
    sig = (np.linspace(0, 1, 3)[:, None] * np.array([[0.2, 0.9]])).astype(np.float32)
    st = SamplingSettings("ddim", steps=4)                   # textures resolve it at 1 (geometry's DDIM: 1.5)
    assert pipe.resolve(st).temperature == 1.0
    a = pipe(nt, sig, seed=2, settings=st)
    assert a.shape == (1, 3, model.size, model.size, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, sample_textures(model, nt, sig, seed=2, sampler="ddim", steps=4))
    np.testing.assert_array_equal(a, sample_textures(pipe, nt, sig, seed=2, settings=st))
    assert not np.array_equal(a, pipe(nt, sig, seed=3, settings=st))
    anim = np.repeat(tpl.vertices[None, None], 3, 1).astype(np.float32)
    res = generate_textured(anim, tpl.faces, nt, checkpoint=model, signal=sig, seed=2, sampler="ddim", steps=4)
    np.testing.assert_array_equal(res.textures, a)             # generate_textured composes it
    assert res.metadata["branch_step"] == 40                   # 0.8 T of its own 50-step schedule


def test_the_texture_anchor_returns_the_neutral_texture_plus_each_frames_change(tmp_path, layout, tpl):
    """Anchored texture frames = the given neutral texture + (decoded frame - decoded neutral frame
    of the same take), in float before rounding: frame 0 is the neutral texture itself."""
    from _texture_fixtures import tiny_texture_model

    from animateme.texture.autoencoder import images_to_tensor, tensor_to_images
    from animateme.texture.synth import neutral_texture

    model = tiny_texture_model(layout, num_steps=50)
    pipe = TexturePipeline.from_model(model)
    nt = neutral_texture(tpl.vertices, tpl.faces, skin=1, size=model.size, layout=layout)
    sig = (np.linspace(0, 1, 3)[:, None] * np.array([[0.2, 0.9]])).astype(np.float32)
    st = SamplingSettings("ddim", steps=4)
    a = pipe(nt, sig, seed=2, settings=st, samples=2)
    raw, lat = pipe(nt, sig, seed=2, settings=st.replace(anchor=False), samples=2, return_latents=True)
    assert np.array_equal(a[:, 0], np.repeat(nt[None], 2, 0))
    assert np.abs(raw[:, 0].astype(int) - nt).max() > 0          # the raw frame 0 is not the neutral
    with torch.inference_mode():
        x = model.autoencoder.decode(lat.reshape(-1, *lat.shape[2:]).to(pipe.device)).float().reshape(2, 3, 3, *nt.shape[:2])
        want = tensor_to_images((x - x[:, :1] + images_to_tensor(nt)[:, None]).reshape(6, 3, *nt.shape[:2]))
    d = np.abs(a.reshape(want.shape).astype(int) - want)
    assert d.max() <= 1 and (d > 0).mean() < 1e-3                # float rounding of the decoder only
    # a signal that does not start at the neutral gets one extra neutral frame as its anchor
    sig2 = sig[1:]
    b = pipe(nt, sig2, seed=2, settings=st)
    _, lat2 = pipe(nt, np.concatenate([sig2, np.zeros_like(sig2[:1])]), seed=2, settings=st.replace(anchor=False),
                   return_latents=True)
    with torch.inference_mode():
        x = model.autoencoder.decode(lat2[0].to(pipe.device)).float()
        want = tensor_to_images(x[:-1] - x[-1:] + images_to_tensor(nt))
    assert b.shape == (1, 2, model.size, model.size, 3)
    assert np.abs(b[0].astype(int) - want).max() <= 1
    np.testing.assert_array_equal(pipe(nt, sig, seed=2, settings=SamplingSettings("independent")),
                                  pipe(nt, sig, seed=2, settings=SamplingSettings("independent", anchor=False)))


def test_style_codes_give_each_take_its_own_code(tmp_path_factory, one_thread):
    """A model with learned style codes: each take draws one code (from the Gaussian fitted to the
    codes, keyed by its sample id, so batching does not change it), the same for all its frames;
    temperature 0 gives the codes' mean; a signal without a code is conditioned on that mean."""
    from animateme.checkpoint import load_model
    from animateme.train import TrainConfig, train

    ds = tiny_dataset(n=12, subjects=3, classes=3, frames=5)
    cfg = TrainConfig(steps=4, batch_size=8, log_every=2, checkpoint_every=0, warmup_steps=1, seed=0, threads=1,
                      model=DenoiserConfig(channels=(8, 16, 16), time_dim=16, index_embedding_dim=4, style_dim=2),
                      schedule=ScheduleConfig(num_steps=40))
    ckpt = train(ds, tmp_path_factory.mktemp("style"), cfg, progress=False)
    lm = load_model(ckpt)
    net = lm.model
    with torch.no_grad():      # spread the codes so that they matter at this size
        net.style_codes.mul_(30.0)
    mu, chol = net.style_distribution()
    z = net.style_codes.detach()
    assert torch.allclose(mu, z.mean(0), atol=1e-5)
    assert torch.allclose(chol @ chol.T, torch.cov(z.T), atol=1e-4)
    a = net.draw_styles([0, 1, 2, 3], seed=5)
    assert torch.equal(net.draw_styles([2], seed=5)[0], a[2]) and not torch.equal(a[0], a[1])
    assert not torch.equal(net.draw_styles([0], seed=6)[0], a[0])
    assert torch.allclose(net.draw_styles([0, 1], seed=5, temperature=0.0), mu.expand(2, -1))
    many = net.draw_styles(range(4000), seed=1)
    assert torch.allclose(many.mean(0), mu, atol=0.1 * float(chol.diag().max()))
    sig = torch.rand(2, 3)
    assert torch.allclose(net.with_style(sig), torch.cat([sig, mu.expand(2, -1)], 1), atol=1e-6)
    with pytest.raises(ValueError, match="columns"):
        net.with_style(torch.rand(2, 4))
    pipe = GeometryPipeline(net, lm.schedule, lm.normalisation, classes=lm.classes, template=lm.template)
    neu = ds.neutral[int(ds.test_indices[0])]
    signal = np.zeros((4, 3), np.float32)
    signal[:, 1] = np.linspace(0, 1, 4)
    st = SamplingSettings("ddim", steps=5)
    d = pipe(neu, signal, samples=3, seed=2, settings=st)
    one = pipe(neu, signal, samples=1, seed=2, settings=st, sample_ids=[2])
    np.testing.assert_allclose(one[0], d[2], rtol=1e-4, atol=1e-7)        # take 2 keeps its code alone
    # the codes change the takes: the same noise (ddim, temperature 1) under the codes' mean differs
    with torch.no_grad():
        saved = net.style_codes.clone()
        net.style_codes.copy_(saved.mean(0, keepdim=True).expand_as(saved) + 1e-3 * torch.randn_like(saved))
    flat = pipe(neu, signal, samples=3, seed=2, settings=st)
    with torch.no_grad():
        net.style_codes.copy_(saved)
    assert np.abs(flat - d).max() > 1e-3 * np.abs(d).max()
