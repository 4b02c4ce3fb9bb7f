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
                   schedule=lm.schedule, seed=3, sampler="ddim", steps=5, branch_step=40)
    np.testing.assert_allclose(d, lm.denormalise(x).numpy(), rtol=1e-4, atol=1e-7)
    # the samples depend on the seed and on the schedule the pipeline holds
    assert not np.allclose(pipe(neu, r.signal, samples=2, seed=4, settings=settings), d)
    from animateme.diffusion.schedule import DiffusionSchedule

    other = GeometryPipeline(pipe.model, DiffusionSchedule(num_steps=40, beta_end=0.03), pipe.normalisation)
    assert not np.allclose(other(neu, r.signal, samples=2, seed=3, settings=settings), d)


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
    st = SamplingSettings("ddim", steps=4)
    a = pipe(nt, sig, seed=2, settings=st)
    assert a.shape == (1, 3, model.size, model.size, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, sample_textures(model, nt, sig, seed=2, sampler="ddim", steps=4))
    np.testing.assert_array_equal(a, sample_textures(pipe, nt, sig, seed=2, settings=st))
    assert not np.array_equal(a, pipe(nt, sig, seed=3, settings=st))
    anim = np.repeat(tpl.vertices[None, None], 3, 1).astype(np.float32)
    res = generate_textured(anim, tpl.faces, nt, checkpoint=model, signal=sig, seed=2, sampler="ddim", steps=4)
    np.testing.assert_array_equal(res.textures, a)             # generate_textured composes it
    assert res.metadata["branch_step"] == 40                   # 0.8 T of its own 50-step schedule
