"""animateme.diffusion.settings.SamplingSettings: one validated object, one error type, the branch
step relative to the model's schedule (geometry None = T, texture None = 0.8 T)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from animateme.diffusion.settings import SamplingSettings
from animateme.errors import AnimateMeError


def test_checks_and_resolution():
    s = SamplingSettings("ddim", steps=10, eta=0.5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.steps = 3
    assert s.for_schedule(50).branch_step == 50            # None = T
    assert s.for_schedule(50, default_branch_step=40).branch_step == 40
    assert s.replace(branch_step=7).for_schedule(50).branch_step == 7
    assert s.network_steps(50) == 10 and SamplingSettings("consistent").network_steps(50) == 50
    assert SamplingSettings("dpm++2m").network_steps(1000) == 20   # the sampler's default
    kw = s.for_schedule(50).sample_kwargs()
    assert kw == {"sampler": "ddim", "steps": 10, "branch_step": 50, "eta": 0.5, "temperature": 1.0}
    assert s.anchor and s.anchored and not s.replace(anchor=False).anchored   # the pipeline's, not in kw
    for kwargs, flag in (({"sampler": "nope"}, "sampler"), ({"steps": 0}, "steps"), ({"eta": 1.5}, "eta"),
                         ({"temperature": 2.5}, "temperature"), ({"branch_step": -1}, "branch-step"),
                         ({"branch_step": 2.5}, "branch-step"), ({"anchor": "yes"}, "anchor"),
                         ({"anchor": 1}, "anchor")):
        with pytest.raises(AnimateMeError, match=flag):
            SamplingSettings(**kwargs)
    with pytest.raises(AnimateMeError, match="branch-step: expected 0..50, found 51"):
        SamplingSettings(branch_step=51).for_schedule(50)
    with pytest.raises(AnimateMeError, match="steps: expected 1..50"):
        SamplingSettings("ddim", steps=60).for_schedule(50)
    with pytest.raises(AnimateMeError, match="runs all 50 steps"):
        SamplingSettings("consistent", steps=10).for_schedule(50)
    assert SamplingSettings("consistent", steps=50).for_schedule(50).steps == 50


def test_texture_default_branch_step_follows_a_50_step_schedule(layout, tpl):
    """The texture's default t_s is 0.8 T: 40 on a 50-step model (an absolute 800 failed there)."""
    from _texture_fixtures import tiny_texture_model

    from animateme.diffusion.samplers import SamplerStats
    from animateme.texture.generate import sample_textures

    model = tiny_texture_model(layout, num_steps=50)
    nt = np.full((model.size, model.size, 3), 128, np.uint8)
    sig = np.linspace(0, 1, 3)[:, None] * np.array([[1.0, 0.0]], np.float32)
    st = SamplerStats()
    a = sample_textures(model, nt, sig, seed=2, sampler="consistent", stats=st)
    assert st.network_calls == 50 + 40 and st.frame_evaluations == 50 + 40 * 2
    b = sample_textures(model, nt, sig, seed=2, settings=SamplingSettings("consistent", branch_step=40))
    assert np.array_equal(a, b)
    with pytest.raises(AnimateMeError, match="branch-step: expected 0..50, found 800"):
        sample_textures(model, nt, sig, branch_step=800)
