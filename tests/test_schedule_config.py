"""The noise schedule has its own config (issue #14): model configs carry none, model constructors
take none, and checkpoints written before (the shipped models among them) load into it unchanged."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from animateme.diffusion.schedule import DiffusionSchedule, ScheduleConfig
from animateme.nn import Denoiser, DenoiserConfig, TimeEmbedding, build_denoiser

from _nn_fixtures import tiny_template

pytestmark = pytest.mark.usefixtures("one_thread")

SCHEDULE_KEYS = {"diffusion_steps", "num_train_steps", "num_steps", "beta_start", "beta_end"}


def test_model_configs_carry_no_schedule():
    from animateme.texture.ldm import LDMConfig

    for cls in (DenoiserConfig, LDMConfig):
        assert not SCHEDULE_KEYS & {f.name for f in dataclasses.fields(cls)}, cls
    with pytest.raises(TypeError):
        DenoiserConfig(diffusion_steps=50)
    # a user's config (not a saved one) naming a schedule key in the model config is an error ...
    from animateme.errors import AnimateMeError

    with pytest.raises(AnimateMeError, match="diffusion_steps"):
        DenoiserConfig.from_dict({"diffusion_steps": 50})
    # ... a saved one drops it (the loader reads it into the ScheduleConfig)
    assert DenoiserConfig.from_dict({"diffusion_steps": 50, "channels": [4, 8]}, saved=True).channels == (4, 8)


def test_schedule_config_reads_the_old_names():
    rest, sc = ScheduleConfig.split_model_config({"channels": [4], "diffusion_steps": 50, "beta_start": 2e-4,
                                                  "beta_end": 0.03})
    assert rest == {"channels": [4]} and sc == ScheduleConfig(num_steps=50, beta_start=2e-4, beta_end=0.03)
    assert ScheduleConfig.split_model_config({"num_train_steps": 60})[1].num_steps == 60
    assert ScheduleConfig.split_model_config({"channels": [4]}) == ({"channels": [4]}, None)
    with pytest.raises(ValueError, match="unknown"):
        ScheduleConfig.from_dict({"num_steps": 10, "betas": 3})
    s = DiffusionSchedule.from_config(ScheduleConfig(num_steps=50))
    assert s.num_steps == 50 and s.to_dict() == ScheduleConfig(num_steps=50).to_dict()


def test_the_denoiser_is_built_without_a_schedule():
    """``Denoiser(template, config)`` holds no schedule (no betas, no prior coefficients): the same
    network gives the prior term of whichever schedule its caller passes; the luo / learned time
    embeddings, which embed the schedule, need one (build_denoiser) and say so."""
    tpl = tiny_template()
    cfg = DenoiserConfig(channels=(8, 16, 16), signal_dim=3, time_dim=16, index_embedding_dim=4)
    torch.manual_seed(0)
    m = Denoiser(tpl, cfg).eval()
    names = {n for n, _ in m.named_buffers()} | set(m.state_dict())
    assert not any("prior" in n or "beta" in n for n in names), names
    # build_denoiser draws the same weights in the same order (its time embedding first)
    torch.manual_seed(0)
    b = build_denoiser(tpl, cfg, DiffusionSchedule(num_steps=50)).eval()
    for (k, v), (k2, v2) in zip(m.state_dict().items(), b.state_dict().items()):
        assert k == k2 and torch.equal(v, v2), k
    n = m.level_sizes[0]
    g = torch.Generator().manual_seed(1)
    x, s = torch.randn(2, n, 3, generator=g), torch.rand(2, 3, generator=g)
    t = torch.tensor([3, 40])
    with torch.no_grad():
        raw = m(x, t, s)
        for steps in (50, 1000):
            sched = DiffusionSchedule(num_steps=steps)
            want = raw + (1 - sched.alpha_bar[t]).sqrt().float().view(-1, 1, 1) * x
            torch.testing.assert_close(m.eps(x, t, s, schedule=sched), want, rtol=0, atol=0)
    for kind in ("luo", "learned"):
        with pytest.raises(ValueError, match="schedule"):
            Denoiser(tpl, dataclasses.replace(cfg, time_embedding=kind))
    learned = build_denoiser(tpl, dataclasses.replace(cfg, time_embedding="learned"), DiffusionSchedule(num_steps=50))
    assert learned.time_embed.table.weight.shape == (50, 16)
    luo = TimeEmbedding("luo", 16, DiffusionSchedule(num_steps=50, beta_end=0.05))
    torch.testing.assert_close(luo(torch.tensor([49]))[0, 0], torch.tensor(0.05))


def test_the_texture_denoiser_is_built_without_a_schedule(layout):
    from _texture_fixtures import tiny_texture_model

    model = tiny_texture_model(layout, num_steps=50)
    den = model.denoiser
    assert not any("sqrt" in n or "alpha" in n for n, _ in den.named_buffers())
    c, h = model.ldm_config.latent_channels, model.ldm_config.latent_size
    g = torch.Generator().manual_seed(0)
    x, z0 = torch.randn(2, c, h, h, generator=g), torch.randn(2, c, h, h, generator=g)
    t, sig, lab = torch.tensor([3, 49]), torch.rand(2, 2, generator=g), torch.eye(2)
    with torch.no_grad():
        raw = den(x, t, sig, lab, z0)
        for steps in (50, 1000):
            sched = DiffusionSchedule(num_steps=steps)
            want = raw + (1 - sched.alpha_bar[t]).sqrt().float().view(-1, 1, 1, 1) * x
            torch.testing.assert_close(den.eps(x, t, sig, lab, z0, schedule=sched), want, rtol=0, atol=0)


# eps of the shipped models at fixed inputs (sum, sum of |.|, two entries); the geometry values
# re-recorded when the shipped model was retrained (session 6), the texture ones with the code
# before the schedule moved out of the model configs
SHIPPED_GEOMETRY_EPS = [-788.943376535608, 51338.98276571062, -2.4515445232391357, 0.6329618692398071]
SHIPPED_TEXTURE_EPS = [-4.900988307083026, 1867.068324453896, 1.0062851905822754, -1.2673991918563843]


def _geometry_eps(lm):
    n = lm.num_vertices
    g = torch.Generator().manual_seed(0)
    x, nu = torch.randn(3, n, 3, generator=g), torch.randn(n, 3, generator=g) * 0.01
    t, s = torch.tensor([0, 400, 999]), torch.rand(3, 12, generator=g)
    return lm.eps_fn(x, t, s, lm.normalise_neutral(nu))


def test_a_geometry_checkpoint_with_the_schedule_in_its_model_config_loads_the_same(tmp_path):
    """Files written before the schedule had its own config carry T and the betas in their model
    config (``diffusion_steps``, ``beta_*``) and no ``schedule_config``: the shipped model rewritten
    that way loads into the same schedule, a model config with none of them, and the same eps."""
    from animateme.checkpoint import checkpoint_schedule_config, read_checkpoint, save_checkpoint
    from animateme.generation import load_checkpoint, shipped_checkpoint

    d = read_checkpoint(shipped_checkpoint())
    sc = checkpoint_schedule_config(d)
    assert sc == ScheduleConfig(num_steps=1000, beta_start=1e-4, beta_end=0.02)
    old = {k: v for k, v in d.items() if k not in ("schedule_config", "digest")}
    mc = json.loads(d["model_config"])
    mc.update(diffusion_steps=sc.num_steps, beta_start=sc.beta_start, beta_end=sc.beta_end)
    old["model_config"] = json.dumps(mc)
    p = save_checkpoint(tmp_path / "old_layout.pt", old)
    assert "schedule_config" not in read_checkpoint(p)
    lm_old, lm_new = load_checkpoint(p), load_checkpoint(None)
    for lm in (lm_old, lm_new):
        assert not SCHEDULE_KEYS & set(lm.config.to_dict()) and lm.schedule.num_steps == 1000
    torch.testing.assert_close(_geometry_eps(lm_old), _geometry_eps(lm_new), rtol=0, atol=0)


def test_the_shipped_models_give_the_recorded_noise_predictions(tmp_path):
    """The shipped geometry and texture models predict the recorded eps at fixed inputs, and the
    texture file rewritten the way files were written before the schedule had its own config (its
    T and betas inside ``ldm_config``, as the session-2 shipped model had them) loads into the
    same model, the same eps bit for bit."""
    from animateme.generation import load_checkpoint
    from animateme.texture.ldm import load_texture_model, shipped_texture_checkpoint
    from animateme.utils import save_torch_atomic

    lm = load_checkpoint(None)
    e = _geometry_eps(lm)
    got = [float(e.double().sum()), float(e.double().abs().sum()), float(e[0, 0, 0]), float(e[2, -1, 2])]
    np.testing.assert_allclose(got, SHIPPED_GEOMETRY_EPS, rtol=1e-5)

    # the texture inputs continue the geometry's draws (as when they were recorded)
    n = lm.num_vertices
    g = torch.Generator().manual_seed(0)
    torch.randn(3, n, 3, generator=g), torch.randn(n, 3, generator=g), torch.rand(3, 12, generator=g)
    td = torch.load(shipped_texture_checkpoint(), weights_only=True)
    sched = json.loads(td["schedule"])
    old_cfg = dict(json.loads(td["ldm_config"]), num_train_steps=sched["num_steps"],
                   beta_start=sched["beta_start"], beta_end=sched["beta_end"])
    save_torch_atomic(tmp_path / "old.pt", dict(td, ldm_config=json.dumps(old_cfg)))
    m = load_texture_model(None)
    m_old = load_texture_model(str(tmp_path / "old.pt"))
    for mm in (m, m_old):
        assert not SCHEDULE_KEYS & set(mm.ldm_config.to_dict()) and mm.schedule.num_steps == 1000
    c, h = m.ldm_config.latent_channels, m.ldm_config.latent_size
    x, z0 = torch.randn(2, c, h, h, generator=g), torch.randn(2, c, h, h, generator=g)
    t, sig, lab = torch.tensor([10, 990]), torch.rand(2, 12, generator=g), torch.eye(12)[[3, 5]]
    with torch.no_grad():
        e = m.denoiser.eps(x, t, sig, lab, z0, schedule=m.schedule)
        assert torch.equal(e, m_old.denoiser.eps(x, t, sig, lab, z0, schedule=m_old.schedule))
    got = [float(e.double().sum()), float(e.double().abs().sum()), float(e[0, 0, 0, 0]), float(e[1, -1, -1, -1])]
    np.testing.assert_allclose(got, SHIPPED_TEXTURE_EPS, rtol=1e-5)


def test_a_texture_checkpoint_whose_ldm_config_disagrees_with_its_schedule_is_refused(tmp_path, layout):
    from _texture_fixtures import save_tiny_texture_model, tiny_texture_model

    from animateme.errors import AnimateMeError
    from animateme.texture.ldm import load_texture_model
    from animateme.utils import save_torch_atomic

    p = save_tiny_texture_model(tmp_path / "t.pt", tiny_texture_model(layout, num_steps=50))
    d = torch.load(p, weights_only=True)
    d.pop("digest")
    ok = dict(d, ldm_config=json.dumps({**json.loads(d["ldm_config"]), "num_train_steps": 50}))
    save_torch_atomic(tmp_path / "ok.pt", ok)
    assert load_texture_model(tmp_path / "ok.pt").schedule.num_steps == 50
    bad = dict(d, ldm_config=json.dumps({**json.loads(d["ldm_config"]), "num_train_steps": 1000}))
    save_torch_atomic(tmp_path / "bad.pt", bad)
    with pytest.raises(AnimateMeError, match="schedule"):
        load_texture_model(tmp_path / "bad.pt")


def test_train_configs_take_the_schedule_table_and_read_the_old_model_keys(tmp_path):
    from animateme.train import TrainConfig

    (tmp_path / "new.toml").write_text("[model]\nchannels = [4, 8, 8]\n[schedule]\nnum_steps = 50\n")
    (tmp_path / "old.toml").write_text("[model]\nchannels = [4, 8, 8]\ndiffusion_steps = 50\nbeta_end = 0.03\n")
    new = TrainConfig.from_toml(tmp_path / "new.toml")
    old = TrainConfig.from_toml(tmp_path / "old.toml")
    assert new.schedule == ScheduleConfig(num_steps=50) and new.model.channels == (4, 8, 8)
    assert old.schedule == ScheduleConfig(num_steps=50, beta_end=0.03) and old.model == new.model
    assert TrainConfig.from_dict(new.to_dict()) == new
    assert new.replace(schedule={"num_steps": 80}).schedule.num_steps == 80
    from animateme.errors import AnimateMeError

    with pytest.raises(AnimateMeError, match="schedule"):
        TrainConfig(schedule=ScheduleConfig(num_steps=1)).validate()
