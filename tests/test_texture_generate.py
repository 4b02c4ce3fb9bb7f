"""Textured extension, the user-facing paths: `animateme generate --texture` (API + CLI + bad
input), `export-texture` / `train-texture --config --resume`, the evaluation report's texture
section, and the shipped texture model with the demo. Tiny models except the shipped one."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from _nn_fixtures import tiny_dataset  # noqa: E402
from _texture_fixtures import save_tiny_texture_model, tiny_texture_model  # noqa: E402
from animateme.cli import main  # noqa: E402
from animateme.errors import AnimateMeError  # noqa: E402

# one torch thread for this module only (the conftest fixture restores it afterwards)
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def geo(tmp_path_factory):
    """A tiny geometry model (grid mesh) and a tiny texture model of the same topology, on disk."""
    from animateme.nn import DenoiserConfig
    from animateme.texture.uv import layout_for_mesh
    from animateme.train import TrainConfig, train

    ds = tiny_dataset(n=12, subjects=3, classes=3, frames=8)
    run = tmp_path_factory.mktemp("geo")
    cfg = TrainConfig(steps=5, batch_size=8, log_every=10, checkpoint_every=0, warmup_steps=5, seed=0, threads=1,
                      model=DenoiserConfig(channels=(8, 16, 16), identity_dim=8, identity_channels=(8, 8),
                                           time_dim=16, index_embedding_dim=4))
    ckpt = train(ds, run, cfg)
    layout = layout_for_mesh(ds.template.vertices, ds.template.faces)
    # the texture model's classes in another order than the geometry's: the signal is reordered
    tm = tiny_texture_model(layout, list(ds.classes)[::-1], size=16)
    tex = save_tiny_texture_model(run / "texture.pt", tm)
    return ds, ckpt, tm, tex


def _cli(args):
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code in (0, None)


def _cli_error(args, capsys):
    with pytest.raises(SystemExit) as e:
        main(args)
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2
    assert len(err.splitlines()) == 1, err
    return err


def test_generate_with_texture_api(geo, tmp_path):
    from animateme.generation import generate
    from animateme.texture.ldm import load_texture_model

    ds, ckpt, tm, tex = geo
    out = tmp_path / "out"
    res = generate(ds.neutral[0], ds.classes[1], 0.8, frames=4, samples=1, sampler="ddim", steps=3,
                   checkpoint=str(ckpt), out=out, render_size=48, formats=("ply", "npz", "glb", "mp4"),
                   texture=True, texture_checkpoint=str(tex), neutral_texture=3)
    tr = res.texture
    assert tr.textures.shape == (1, 4, 16, 16, 3) and tr.textures.dtype == np.uint8
    assert np.array_equal(tr.animations, res.animations)
    # the same condition: the geometry's signal in the texture model's class order
    c = ds.classes[1]
    assert np.allclose(tr.signal[:, tm.classes.index(c)], res.signal[:, ds.classes.index(c)])
    assert np.count_nonzero(tr.signal.sum(0)) == 1
    m = res.metadata["texture"]
    assert m["sampler"] == "ddim" and m["steps"] == 3 and m["neutral_texture"] == "procedural:3"
    assert m["branch_step"] == 40                       # 800 of 1000 -> 40 of the tiny 50-step schedule
    assert json.loads((out / "metadata.json").read_text())["texture"]["checkpoint"] == str(tex)
    # textured outputs beside the geometry ones
    assert res.files["textured_obj"][0] == "textured/frame_000.obj" and len(res.files["textured_obj"]) == 4
    assert "map_Kd frame_000.png" in (out / "textured" / "frame_000.mtl").read_text()
    assert (out / "textured" / "frame_003.png").stat().st_size > 50
    assert (out / "animation_textured.glb").stat().st_size > 1000
    assert (out / "preview_textured.mp4").stat().st_size > 300
    assert (out / "preview.mp4").exists() and (out / "animation.glb").exists()
    # the same seed gives the same textures; an explicit neutral texture image is used as given
    again = generate(ds.neutral[0], ds.classes[1], 0.8, frames=4, sampler="ddim", steps=3, checkpoint=str(ckpt),
                     texture=True, texture_checkpoint=load_texture_model(tex), neutral_texture=3)
    assert np.array_equal(again.texture.textures, tr.textures)
    img = np.zeros((16, 16, 3), np.uint8)
    img[:, :, 1] = 200
    g = generate(ds.neutral[0], ds.classes[1], 0.8, frames=4, sampler="ddim", steps=3, checkpoint=str(ckpt),
                 texture=True, texture_checkpoint=tm, neutral_texture=img)
    assert g.metadata["texture"]["neutral_texture"] == "array"
    # no texture unless asked
    plain = generate(ds.neutral[0], ds.classes[1], frames=4, sampler="ddim", steps=3, checkpoint=str(ckpt))
    assert plain.texture is None and "texture" not in plain.metadata


def test_generate_texture_cli_and_bad_inputs(geo, tmp_path, capsys):
    from PIL import Image

    from animateme.data.synthetic_face import make_face_template
    from animateme.mesh.io import write_mesh
    from animateme.texture.uv import layout_for_mesh

    ds, ckpt, tm, tex = geo
    neutral = tmp_path / "neutral.ply"
    write_mesh(neutral, ds.neutral[0], ds.template.faces)
    png = tmp_path / "skin.png"
    Image.fromarray(np.full((32, 32, 3), 150, np.uint8)).save(png)
    base = ["generate", str(neutral), "--ckpt", str(ckpt), "-k", "3", "--sampler", "ddim", "--steps", "2",
            "--no-video"]
    # --texture-ckpt implies --texture; a 32x32 PNG is resized to the model's 16x16
    _cli(base + ["--texture-ckpt", str(tex), "--neutral-texture", str(png), "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert "textured_obj" in out and "textured_glb" in out
    assert len(list((tmp_path / "o" / "textured").glob("frame_*.obj"))) == 3
    assert (tmp_path / "o" / "animation_textured.glb").exists()
    assert not (tmp_path / "o" / "preview_textured.mp4").exists()      # --no-video
    meta = json.loads((tmp_path / "o" / "texture_metadata.json").read_text())
    assert meta["neutral_texture"] == str(png)
    _cli(base + ["--texture-ckpt", str(tex), "--no-texture", "--out", str(tmp_path / "p")])
    assert not (tmp_path / "p" / "textured").exists()
    capsys.readouterr()
    # bad inputs: one line naming the file, nothing written
    t = base + ["--texture", "--out", str(tmp_path / "bad")]
    assert str(tmp_path / "nope.pt") in _cli_error(t + ["--texture-ckpt", str(tmp_path / "nope.pt")], capsys)
    err = _cli_error(t + ["--texture-ckpt", str(ckpt)], capsys)                  # a geometry checkpoint
    assert str(ckpt) in err and "texture" in err
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image")
    assert str(junk) in _cli_error(t + ["--texture-ckpt", str(tex), "--neutral-texture", str(junk)], capsys)
    wide = tmp_path / "wide.png"
    Image.fromarray(np.zeros((16, 32, 3), np.uint8)).save(wide)
    err = _cli_error(t + ["--texture-ckpt", str(tex), "--neutral-texture", str(wide)], capsys)
    assert str(wide) in err and "32x16" in err
    other = tmp_path / "other.pt"                                                # another topology
    face = make_face_template(300)
    save_tiny_texture_model(other, tiny_texture_model(layout_for_mesh(face.vertices, face.faces),
                                                      ds.classes, size=16))
    assert str(other) in _cli_error(t + ["--texture-ckpt", str(other)], capsys)
    assert not (tmp_path / "bad").exists()


def test_generate_texture_geometry_branch_step_follows_the_generator(geo, monkeypatch, tmp_path):
    """`generate-texture` without --animation samples the geometry at the generator's default
    branch step (the model's T: every frame from the shared noise), or at --geometry-branch-step."""
    import animateme.generation as G
    from animateme.cli import app
    from typer.testing import CliRunner

    ds, ckpt, _, _ = geo
    made = []
    real = G.generate

    def record(neutral, *args, **kwargs):  # the real geometry (of the tiny mesh's neutral), then stop
        assert neutral is None                 # before the (shipped, large) texture model
        made.append(real(ds.neutral[0], *args, **kwargs))
        raise AnimateMeError("stop")

    monkeypatch.setattr(G, "generate", record)
    base = ["generate-texture", "--geometry-ckpt", str(ckpt), "-e", ds.classes[1], "-k", "3", "--sampler", "ddim",
            "--steps", "2", "--quiet"]
    r = CliRunner().invoke(app, base + ["--out", str(tmp_path / "x")])
    assert isinstance(r.exception, AnimateMeError) and len(made) == 1
    from animateme.checkpoint import load_model

    assert made[0].metadata["branch_step"] == load_model(ckpt).schedule.num_steps and G.DEFAULT_BRANCH_STEP is None
    assert made[0].metadata["frame_evaluations"] == 3 * 2  # no shared trunk: 3 chains of 2 steps
    CliRunner().invoke(app, base + ["--geometry-branch-step", "400", "--out", str(tmp_path / "y")])
    assert len(made) == 2 and made[1].metadata["branch_step"] == 400
    assert made[1].metadata["frame_evaluations"] < 3 * 2  # frame 0 alone above t = 400


def test_export_texture_half_precision(geo, tmp_path):
    from animateme.texture.generate import sample_textures
    from animateme.texture.ldm import load_texture_model

    _, _, tm, tex = geo
    _cli(["export-texture", str(tex), str(tmp_path / "ship.pt")])
    raw = torch.load(tmp_path / "ship.pt", weights_only=True)
    assert raw["format"] == "animateme.texture"
    assert all(v.dtype == torch.float16 for v in raw["ldm"].values() if v.is_floating_point() and v.numel() > 1)
    assert raw["ldm"]["target_scale"].dtype == torch.float32
    assert (tmp_path / "ship.pt").stat().st_size < 0.7 * tex.stat().st_size
    back = load_texture_model(tmp_path / "ship.pt")
    assert next(back.denoiser.parameters()).dtype == torch.float32
    assert json.loads(raw["metadata"])["weights_dtype"] == "float16"
    nt = np.full((16, 16, 3), 128, np.uint8)
    sig = np.linspace(0, 1, 3)[:, None] * np.eye(3, dtype=np.float32)[:1]
    a = sample_textures(tm, nt, sig, sampler="ddim", steps=3, branch_step=40)
    b = sample_textures(back, nt, sig, sampler="ddim", steps=3, branch_step=40)
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 3
    with pytest.raises(AnimateMeError, match="nope.pt"):
        load_texture_model(tmp_path / "nope.pt")


def test_train_texture_config_checkpoints_and_resume(tmp_path, capsys, monkeypatch):
    """Both texture loops on the training toolkit: SIGTERM in the autoencoder, then in the LDM,
    saves the stage's state (exit 130 naming it; the LDM's also texture.pt); `--resume` continues
    each bit for bit (the same weights and metrics.csv rows as one uninterrupted run); rows of a
    run killed after its last state are dropped; the states are removed at the end."""
    import csv
    import os
    import signal

    from animateme.data.synthetic import synthesize_dataset
    from animateme.texture.ldm import load_texture_model
    from animateme.texture.synth import synthesize_texture_dataset
    from animateme.training import MetricsLog
    import animateme.texture.train as T

    synthesize_dataset(tmp_path / "ds", subjects=2, vertices=300, expressions=["eyebrow", "mouth_open"],
                       frames=12, head_motion=False)
    synthesize_texture_dataset(tmp_path / "ds", size=16)
    toml = tmp_path / "t.toml"
    toml.write_text("size = 16\nframes = 4\nae_steps = 3\nldm_steps = 6\nae_channels = [8, 16]\n"
                    "unet_channels = [16, 16]\nattention = [false, true]\nae_batch = 2\nldm_batch = 2\n"
                    "n_tokens = 2\ncross_attention_dim = 16\nlog_every = 1\ncheckpoint_every = 2\n")
    base = ["train-texture", "--data", str(tmp_path / "ds"), "--config", str(toml), "--threads", "1", "--quiet"]
    full, res = tmp_path / "full", tmp_path / "res"
    _cli(base + ["--out", str(full)])
    cfg = T.TextureTrainConfig.from_toml(toml)
    assert cfg.unet_channels == (16, 16) and T.TextureTrainConfig.from_toml(toml, {"ldm_steps": 9}).ldm_steps == 9
    assert sorted(p.name for p in full.iterdir()) == ["autoencoder.pt", "metrics.csv", "texture.pt", "train_log.json"]
    append = MetricsLog.append
    kill_at = {}

    def append_then_kill(self, row):
        append(self, row)
        if (row[1], row[0]) == kill_at.get("at"):
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(MetricsLog, "append", append_then_kill)
    for stage, step, state, extra in (("ae", 2, "ae_state.pt", []), ("ldm", 3, "ldm_state.pt", ["--resume"])):
        kill_at["at"] = (stage, step)
        with pytest.raises(SystemExit) as e:
            main(base + ["--out", str(res)] + extra)
        err = capsys.readouterr().err
        assert e.value.code == 130 and f"interrupted at step {step}; saved {res / state}" in err
        assert torch.load(res / state, weights_only=True)["step"] == step
    assert not (res / "ae_state.pt").exists()                          # removed with autoencoder.pt written
    assert load_texture_model(res / "texture.pt").metadata["ldm_step"] == 3
    with open(res / "metrics.csv", "a") as fh:                          # a row after the state: dropped
        fh.write("4,ldm,9.9,0.001,1.0,\n")
    kill_at.clear()
    _cli(base + ["--out", str(res), "--resume"])
    assert sorted(p.name for p in res.iterdir()) == sorted(p.name for p in full.iterdir())
    a, b = (torch.load(p / "texture.pt", weights_only=True) for p in (full, res))
    for part in ("ae", "ldm"):
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part]), part
    ra, rb = ([(r["step"], r["stage"], r["loss"], r["lr"], r["kl"]) for r in csv.DictReader(open(p / "metrics.csv"))]
              for p in (full, res))
    assert rb == ra and [r[:2] for r in ra] == [(str(i), "ae") for i in (1, 2, 3)] + [(str(i), "ldm")
                                                                                      for i in range(1, 7)]
    log = json.loads((res / "train_log.json").read_text())["log"]
    assert [(r["stage"], r["step"]) for r in log] == [("ae", 1), ("ae", 2), ("ae", 3)] + [("ldm", i) for i in range(1, 7)]
    # a state of another autoencoder is refused
    from animateme.texture.autoencoder import AEConfig, train_autoencoder

    imgs = np.zeros((3, 16, 16, 3), np.uint8)
    small = AEConfig(size=16, block_out_channels=(8, 8), norm_num_groups=8, steps=2, batch_size=1)
    train_autoencoder(imgs, small, state_path=tmp_path / "s.pt", checkpoint_every=1)
    with pytest.raises(AnimateMeError, match="s.pt: expected the training state of this autoencoder"):
        train_autoencoder(imgs, AEConfig(size=16, block_out_channels=(8, 8), norm_num_groups=8, steps=2, lr=1e-2,
                                         batch_size=1), state_path=tmp_path / "s.pt", resume=True)
    bad = tmp_path / "bad.toml"
    bad.write_text("size = 16\nunet_chanels = [8]\n")
    with pytest.raises(AnimateMeError, match="unet_chanels"):
        T.TextureTrainConfig.from_toml(bad)


def test_evaluation_report_texture_section(tmp_path):
    from animateme.data.coma import read_dataset
    from animateme.data.synthetic import synthesize_dataset
    from animateme.evaluate.classifier import ClassifierConfig, train_classifier
    from animateme.evaluate.toy import toy_eval_data
    from animateme.evaluate.pipeline import evaluate
    from animateme.evaluate.report import fmt_num
    from animateme.texture.synth import synthesize_texture_dataset
    from animateme.texture.uv import layout_for_mesh

    synthesize_dataset(tmp_path / "ds", subjects=2, vertices=300, expressions=["eyebrow", "mouth_open"],
                       frames=12, head_motion=False)
    synthesize_texture_dataset(tmp_path / "ds", size=16)
    raw = read_dataset(tmp_path / "ds")
    tm = tiny_texture_model(layout_for_mesh(raw.sequences[0].frames[0], raw.faces), ["eyebrow", "mouth_open"],
                            size=16)
    tm.train_config = {"frames": 5, "size": 16}
    tex = save_tiny_texture_model(tmp_path / "texture.pt", tm)
    data = toy_eval_data(seed=0)
    clf = train_classifier(data.deformations, data.label, data.train_indices, data.classes,
                           ClassifierConfig(pca_dim=8, hidden=16, fc_hidden=16, steps=20, batch_size=16, seed=0))
    with pytest.raises(AnimateMeError, match="--texture-data"):
        evaluate(data, tmp_path / "r0", methods="mean", classifier=clf, texture_ckpt=str(tex))
    with pytest.raises(AnimateMeError, match="nope.pt"):
        evaluate(data, tmp_path / "r0", methods="mean", classifier=clf, texture_ckpt=str(tmp_path / "nope.pt"),
                 texture_data=tmp_path / "ds")
    res = evaluate(data, tmp_path / "rep", methods="mean", samples=1, classifier=clf, texture_ckpt=str(tex),
                   texture_data=tmp_path / "ds", texture_samples=2, texture_steps=3)
    js = json.loads((tmp_path / "rep" / "report.json").read_text())
    tx = js["texture"]
    assert tx == json.loads(json.dumps(res["texture"]))
    assert [r["key"] for r in js["rows"]] == ["gt", "mean"]             # the geometry rows as before
    assert tx["test_animations"] == 2 and tx["samples_per_item"] == 2 and tx["frames"] == 5
    assert tx["sampler"] == "ddim" and tx["steps"] == 3 and len(tx["test_subjects"]) == 1
    assert len(tx["psnr_per_frame_db"]) == 5 and tx["flicker_gt"] > 0
    assert tx["autoencoder_ceiling"]["psnr_db"]["mean"] > 0 and tx["neutral_copy"]["flicker_ratio"] == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "## Textured faces" in md
    row = next(line for line in md.splitlines() if line.startswith("| Texture LDM |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == f"{fmt_num(tx['psnr_db']['mean'])} ± {fmt_num(tx['psnr_db']['std'])}"
    assert cells[3] == fmt_num(tx["flicker"] * 255, 3) and cells[4] == fmt_num(tx["flicker_ratio"])
    ceil = next(line for line in md.splitlines() if line.startswith("| Autoencoder reconstruction"))
    assert fmt_num(tx["autoencoder_ceiling"]["psnr_db"]["mean"]) in ceil
    per = next(line for line in md.splitlines() if line.startswith("| Texture LDM | ") and line.count("|") == 7)
    assert [c.strip() for c in per.strip("|").split("|")][1:] == [fmt_num(v, 1) for v in tx["psnr_per_frame_db"]]
    assert re.search(r"Sampler: ddim-3 with consistent noise \(t_s = \d+, neutral anchor on\)", md) and tx["anchor"] is True


# ----------------------------------------------------------------------------- the shipped model
def test_shipped_texture_model_and_textured_demo(tmp_path):
    from animateme.demo import run_demo
    from animateme.generation import load_checkpoint
    from animateme.texture.ldm import load_texture_model, shipped_texture_checkpoint

    p = shipped_texture_checkpoint()
    assert p.stat().st_size <= 8.5e6
    raw = torch.load(p, weights_only=True)
    assert raw["format"] == "animateme.texture"
    tm = load_texture_model(None)
    geo_model = load_checkpoint(None)
    assert tm.size == 64 and set(geo_model.classes) <= set(tm.classes)
    tm.layout.check_faces(np.asarray(geo_model.template.faces), "shipped geometry model")
    seen = []
    s = run_demo(tmp_path, expressions=("eyebrow",), samples=1, frames=3, steps=2, render_size=48,
                 checkpoint=geo_model, timeline="0:neutral, 2:high_smile, 3:neutral", log=lambda m: None,
                 progress=lambda *a: seen.append(a))
    assert s["texture_skipped"] is None and s["rows"][-1]["textured"]
    # progress: the demo's animations, and each one's stages (sampling restarts per animation)
    # one expression, the timeline and the textured animation
    assert seen[0] == ("demo", 0, 3) and seen[-1] == ("demo", 3, 3)
    assert [a for a in seen if a[0] == "demo"] == [("demo", i, 3) for i in range(4)]
    assert [a for a in seen if a[0] == "sampling"] == [("sampling", i, 2) for i in range(3)] * 3
    tex = [a for a in seen if a[0] == "texture sampling"]  # (t_s = 800 of the texture model: two phases)
    assert tex[0][1] == 0 and tex[-1][1] == tex[-1][2] > 0 and len(tex) == tex[-1][2] + 1
    assert seen.count(("writing outputs", 1, 1)) == 3
    d = tmp_path / "high_smile_textured"
    assert (d / "preview_textured.mp4").exists() and (d / "animation_textured.glb").exists()
    assert (d / "viewer.html").exists() and not (d / "textured").exists()   # the demo writes what it shows
    index = (tmp_path / "index.html").read_text()
    assert "high_smile_textured/preview_textured.mp4" in index and "high_smile_textured/viewer.html" in index
    # the page embeds the timeline's 3D viewer, and every card links its viewer and strip
    assert '<iframe src="timeline/viewer.html"' in index and "eyebrow/viewer.html" in index
    assert "eyebrow/strip.png" in index and (tmp_path / "eyebrow" / "strip.png").exists()
    assert sorted(p.name for p in (tmp_path / "eyebrow").iterdir()) == [
        "animation.glb", "metadata.json", "preview.mp4", "strip.png", "viewer.html"]
    assert s["rows"][1]["expression"] == "timeline" and (tmp_path / "timeline" / "viewer.html").exists()
