"""What the CLI used to do itself now lives in the library (issue #14, "the CLI only parses"):
reading landmarks and animation.npz files, a training run's config, the sampling preset, the
dataset preparation (test_prepare_e2e.py), the texture animation of `generate-texture`."""
from __future__ import annotations

import json

import numpy as np
import pytest

from animateme.errors import AnimateMeError


def test_read_landmarks_from_every_kind_of_source(tmp_path):
    from animateme.data.landmarks import dataset_landmarks, read_landmarks

    np.save(tmp_path / "l.npy", np.array([3, 1, 4]))
    (tmp_path / "l.txt").write_text("5 9\n2,6\n")
    (tmp_path / "meta.json").write_text(json.dumps({"landmarks": [7, 8]}))
    assert read_landmarks(str(tmp_path / "l.npy")).tolist() == [3, 1, 4]
    assert read_landmarks(str(tmp_path / "l.txt")).tolist() == [5, 9, 2, 6]
    assert read_landmarks("0,10,20").dtype == np.int64
    assert dataset_landmarks(tmp_path) == [7, 8] and dataset_landmarks(tmp_path, "1,2") == [1, 2]
    with pytest.raises(AnimateMeError, match="--landmarks: expected"):
        read_landmarks("1,x")
    with pytest.raises(AnimateMeError, match="found -1"):
        read_landmarks("-1,2", flag="--lm")
    with pytest.raises(AnimateMeError, match="expected --landmarks or"):
        dataset_landmarks(tmp_path / "nowhere")


def test_read_animation_gives_back_what_generate_wrote(tmp_path):
    from animateme.generation import generate, read_animation

    r = generate(None, "high_smile", 0.8, frames=3, sampler="ddim", steps=2, out=tmp_path / "o", formats="npz")
    back = read_animation(tmp_path / "o" / "animation.npz")
    for k in ("animations", "deformations", "neutral", "faces", "signal"):
        np.testing.assert_array_equal(getattr(back, k), getattr(r, k), err_msg=k)
    assert back.metadata["sampler"] == "ddim" and back.metadata["frames"] == 3
    np.savez(tmp_path / "bare.npz", animations=r.animations[0], faces=r.faces)   # [K,N,3], nothing else
    bare = read_animation(tmp_path / "bare.npz")
    assert bare.animations.shape == r.animations.shape and bare.signal is None and bare.metadata == {}
    np.testing.assert_allclose(bare.deformations, r.animations - r.animations[:, :1])
    np.savez(tmp_path / "nofaces.npz", animations=r.animations)
    with pytest.raises(AnimateMeError, match="'animations' and 'faces'"):
        read_animation(tmp_path / "nofaces.npz")
    (tmp_path / "trunc.npz").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(AnimateMeError, match="unreadable"):
        read_animation(tmp_path / "trunc.npz")


def test_train_config_for_a_run(tmp_path):
    from animateme.train import TrainConfig

    over = {"steps": 7, "seed": None, "model": {"time_dim": 16}}
    c = TrainConfig.for_run(tmp_path, preset="paper", overrides=over)
    assert c.steps == 7 and c.seed == 0 and c.model.architecture == "scn" and c.model.time_dim == 16
    c = TrainConfig.for_run(tmp_path, preset="fast", overrides=over)
    assert (c.model.decoder_width, tuple(c.model.channels), c.model.architecture, c.model.time_dim) == (
        "next", (8, 16, 32, 96, 192), "unet", 16)
    (tmp_path / "c.toml").write_text("batch_size = 4\n[schedule]\nnum_steps = 60\n")
    c = TrainConfig.for_run(tmp_path, config=tmp_path / "c.toml", overrides=over)
    assert (c.batch_size, c.steps, c.schedule.num_steps, c.model.time_dim) == (4, 7, 60, 16)
    # resuming without --config: the run's own config.json, flags still win
    (tmp_path / "config.json").write_text(json.dumps(TrainConfig(steps=99, lr=3e-4).to_dict()))
    c = TrainConfig.for_run(tmp_path, overrides={"steps": 120}, resume=True)
    assert c.steps == 120 and c.lr == 3e-4
    assert TrainConfig.for_run(tmp_path, resume=False).lr == TrainConfig().lr
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(AnimateMeError, match="config.json"):
        TrainConfig.for_run(tmp_path, resume=True)


def test_the_paper_sampling_preset():
    from animateme.diffusion.settings import DEFAULT_SAMPLER, SamplingSettings, sampling_preset

    assert sampling_preset("paper") == ("consistent", None, "paper")
    assert sampling_preset("paper", "consistent", None, 300) == ("consistent", None, 300)
    s = SamplingSettings(*sampling_preset("paper", None)).for_schedule(50)
    assert (s.sampler, s.branch_step, s.network_steps(50), s.temperature) == ("consistent", 20, 50, 1.0)
    for other in (DEFAULT_SAMPLER, "dpm++2m-sde"):       # an explicit sampler, the default's name included
        with pytest.raises(AnimateMeError, match="--preset paper"):
            sampling_preset("paper", other)
    with pytest.raises(AnimateMeError, match="--preset paper"):
        sampling_preset("paper", steps=10)
    with pytest.raises(AnimateMeError, match="--preset: expected paper"):
        sampling_preset("fast")


def test_texture_animation_of_an_animation_file(tmp_path, tpl, layout):
    """`generate-texture`'s composition (read or generate the geometry, then texture it) as one
    library call: the textures of an animation.npz, as generate_textured gives them; --out and
    the device are checked before the file is read."""
    from _texture_fixtures import open_mouth, save_tiny_texture_model, tiny_texture_model

    from animateme.generation import read_animation, texture_animation
    from animateme.texture.generate import generate_textured

    anim = np.stack([tpl.vertices, open_mouth(tpl, 0.006), open_mouth(tpl, 0.012)])[None].astype(np.float32)
    sig = np.linspace(0, 1, 3)[:, None] * np.array([[0.0, 1.0]], np.float32)
    np.savez(tmp_path / "animation.npz", animations=anim, faces=tpl.faces, signal=sig,
             metadata=np.array(json.dumps({"classes": ["eyebrow", "mouth_open"]})))
    tex = save_tiny_texture_model(tmp_path / "texture.pt", tiny_texture_model(layout, size=16))
    kw = dict(neutral_texture=1, checkpoint=tex, sampler="ddim", steps=2, seed=3)
    res = texture_animation(tmp_path / "animation.npz", out=tmp_path / "o", formats=("png",), **kw)
    ref = generate_textured(read_animation(tmp_path / "animation.npz"), **kw)
    assert res.textures.shape == (1, 3, 16, 16, 3) and np.array_equal(res.textures, ref.textures)
    assert len(list((tmp_path / "o").rglob("*.png"))) == 3
    with pytest.raises(AnimateMeError, match="--device"):
        texture_animation(tmp_path / "missing.npz", device="nope", **kw)
    with pytest.raises(AnimateMeError, match="not empty|non-empty|--overwrite"):
        texture_animation(tmp_path / "missing.npz", out=tmp_path / "o", **kw)
