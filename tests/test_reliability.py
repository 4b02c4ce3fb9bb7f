"""Bad inputs and faults a user can hit (issue 16): each gives exit status 2 and one line on stderr
naming the file or flag and what was expected, before any long work, with nothing left behind.
Every case tried is listed in docs/BAD_INPUTS.md."""
from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from animateme.cli import main
from animateme.errors import AnimateMeError
from animateme.generation import generate, load_checkpoint
from animateme.mesh.io import write_mesh
from animateme.train import TrainConfig, TrainingInterrupted, train
from animateme.utils import load_torch_safe, save_torch_atomic

from _nn_fixtures import tiny_dataset
from test_generate import SMALL

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def env(tmp_path_factory, one_thread):
    """A tiny trained run, its prepared data on disk and a neutral PLY of the test subject."""
    root = tmp_path_factory.mktemp("rel")
    ds = tiny_dataset(n=12, subjects=3, classes=3, frames=8)
    data = ds.save(root / "prepared.npz")
    cfg = TrainConfig(steps=20, batch_size=8, log_every=10, checkpoint_every=0, warmup_steps=5, seed=0,
                      threads=1, model=SMALL)
    ckpt = train(ds, root / "run", cfg, progress=False)
    neutral = ds.neutral[int(ds.test_indices[0])]
    ply = root / "neutral.ply"
    write_mesh(ply, neutral, ds.template.faces)
    return {"root": root, "ds": ds, "data": data, "ckpt": ckpt, "neutral": neutral, "ply": ply,
            "faces": np.asarray(ds.template.faces), "model": load_checkpoint(ckpt)}


def run(argv, capsys):
    """(exit status, stdout, stderr) of the CLI."""
    try:
        main([str(a) for a in argv])
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line(code, err, *needles):
    assert code == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def snapshot(folder: Path) -> dict:
    """Every file under ``folder`` (hidden ones too) -> its bytes."""
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def gen_args(env, out, *extra, neutral=None):
    return ["generate", neutral or env["ply"], "--ckpt", env["ckpt"], "-e", "bareteeth", "--frames", "3",
            "--sampler", "ddim", "--steps", "2", "--no-video", "--out", out, *extra]


def _dead_pid() -> int:
    pid = 4_000_000
    while True:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return pid
        except PermissionError:
            pass
        pid -= 1


# ----------------------------------------------------------------------------- generate: table
def test_generate_bad_inputs_table(env, tmp_path, capsys):
    mm = tmp_path / "neutral_mm.ply"
    write_mesh(mm, env["neutral"] * 1000.0, env["faces"])
    merged = tmp_path / "merged.ply"  # a tool merged duplicate vertices: fewer vertices
    v = env["neutral"][:-5]
    f = env["faces"][(env["faces"] < len(v)).all(1)]
    write_mesh(merged, v, f)
    other_faces = tmp_path / "other_faces.ply"
    ff = env["faces"].copy()
    ff[:10] = ff[10:20]
    write_mesh(other_faces, env["neutral"], ff)
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    corrupt = tmp_path / "corrupt.pt"
    _flip_tensor_bytes(env["ckpt"], corrupt)
    nan_ckpt = tmp_path / "nan.pt"
    d = torch.load(env["ckpt"], weights_only=True)
    k = next(k for k, v in d["ema"].items() if v.is_floating_point() and v.numel() > 4)
    d["ema"][k] = d["ema"][k].clone().fill_(float("nan"))
    save_torch_atomic(nan_ckpt, d)  # a valid digest: the weights themselves are NaN
    bogus_dev = "cuda:99" if torch.cuda.is_available() else "cuda"
    old_ckpt = tmp_path / "before_signals.pt"   # a checkpoint written before they carried training signals
    d = torch.load(env["ckpt"], weights_only=True)
    for key in [key for key in d if key.startswith("signals/")] + ["digest"]:
        d.pop(key)
    save_torch_atomic(old_ckpt, d)
    out = tmp_path / "o"
    cases = [
        (gen_args(env, out, neutral=mm), [str(mm), "it looks like millimetres: pass --units mm"]),
        (gen_args(env, out, "--units", "mm", neutral=env["ply"]), ["it looks like metres: pass --units m"]),
        (gen_args(env, out, "--units", "inch"), ["--units: expected one of m, cm, mm"]),
        (gen_args(env, out, "--eta", "100"), ["eta: expected a finite number in [0, 1], found 100"]),
        (gen_args(env, out, "--eta", "nan"), ["eta: expected", "nan"]),
        (gen_args(env, out, "--eta", "inf"), ["eta: expected", "inf"]),
        (gen_args(env, out, "--intensity", "nan"), ["intensity: expected"]),
        (gen_args(env, out, "--temperature", "nan"), ["temperature: expected a value in [0, 2]"]),
        (gen_args(env, out, "--samples", "0"), ["samples: expected an integer in [1, 10000], found 0"]),
        (gen_args(env, out, "--seed", "-1"), ["seed: expected an integer"]),
        (gen_args(env, out, "-e", "bareteeth=0,eyebrow=0"), ["expression: expected at least one weight above 0"]),
        (gen_args(env, out, "-e", "bareteeth="), ["expression: expected a weight after 'bareteeth='"]),
        (gen_args(env, out, "-e", "bareteeth,eyebrow=0.5,bareteeth=1"), ["expression: expected each class once",
                                                                        "'bareteeth' twice"]),
        (gen_args(env, out, "--device", "gpu0"), ["--device: expected a device such as cpu", "'gpu0'"]),
        (gen_args(env, out, "--device", bogus_dev), ["--device: expected an available device (cpu", bogus_dev]),
        (gen_args(env, a_file), [f"--out {a_file}: expected a folder, found a file"]),
        (gen_args(env, a_file / "sub" / "o"), [f"that {a_file} is a file"]),
        (gen_args(env, out, neutral=merged), ["fewer", "merged duplicate vertices"]),
        (gen_args(env, out, neutral=other_faces), ["triangles", "are not the template's"]),
        (["generate", env["ply"], "--ckpt", corrupt, "--out", out], [str(corrupt), "stored digest", "corrupted"]),
        (["generate", env["ply"], "--ckpt", nan_ckpt, "--out", out], [str(nan_ckpt), "finite weights"]),
        (gen_args(env, out, "--intensity", "strong"), ["--intensity: expected a number in [0, 1] or 'training'",
                                                       "'strong'"]),
        (gen_args(env, out, "--vary", "2"), ["vary: expected a finite number in [0, 1], found 2"]),
        (gen_args(env, out, "--vary", "nan"), ["vary: expected", "nan"]),
        (["generate", env["ply"], "--ckpt", old_ckpt, "--vary", "0.5", "--out", out],
         [str(old_ckpt), "vary: expected a model that carries its training signals"]),
    ]
    before = snapshot(a_file.parent)
    for argv, needles in cases:
        code, _, err = run(argv, capsys)
        assert_one_line(code, err, *needles)
        assert not out.exists(), argv  # nothing written
    assert snapshot(a_file.parent) == before  # no temporaries or staging folders either
    assert len(cases) == 25


def _flip_tensor_bytes(src: Path, dst: Path, n: int = 64) -> None:
    """Copy a torch checkpoint, flipping ``n`` bytes in the middle of its largest tensor's data."""
    shutil.copy(src, dst)
    with zipfile.ZipFile(dst) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    raw = bytearray(dst.read_bytes())
    name_len, extra_len = np.frombuffer(bytes(raw[info.header_offset + 26: info.header_offset + 30]), "<u2")
    start = info.header_offset + 30 + int(name_len) + int(extra_len) + info.file_size // 2 - n // 2
    for i in range(start, start + n):
        raw[i] ^= 0xFF
    dst.write_bytes(bytes(raw))


def test_corrupted_checkpoint_is_refused_and_shipped_models_carry_a_digest(env, tmp_path):
    bad = tmp_path / "flipped.pt"
    _flip_tensor_bytes(env["ckpt"], bad)
    raw = torch.load(bad, weights_only=True)  # torch itself loads it without complaint...
    assert "digest" in raw
    with pytest.raises(AnimateMeError, match="stored digest"):  # ...we do not
        load_checkpoint(bad)
    from animateme.generation import shipped_checkpoint
    from animateme.texture.ldm import shipped_texture_checkpoint

    for p in (shipped_checkpoint(), shipped_texture_checkpoint()):
        d = load_torch_safe(p, "a shipped model")
        assert str(d["digest"]).startswith("sha256:") and len(d["digest"]) == 7 + 64
    # a file written before digests existed (no "digest" entry) still loads
    legacy = tmp_path / "legacy.pt"
    d = torch.load(env["ckpt"], weights_only=True)
    d.pop("digest")
    torch.save(d, legacy)
    assert load_checkpoint(legacy).step == env["model"].step


# ----------------------------------------------------------------------------- units and pose
def test_units_and_rigid_pose_of_the_neutral(env):
    m, neu = env["model"], env["neutral"]
    kw = dict(frames=4, sampler="ddim", steps=4, checkpoint=m, seed=3)
    ref = generate(neu, "eyebrow", **kw)
    mm = generate(neu * 1000.0, "eyebrow", units="mm", **kw)
    assert mm.metadata["input_units"] == "mm" and mm.metadata["units"] == "metres"
    assert np.abs(mm.animations - ref.animations).max() < 1e-6
    with pytest.raises(AnimateMeError, match="pass --units mm"):
        generate(neu * 1000.0, "eyebrow", **kw)
    # shifted: the model sees a centred neutral, so the deformations are the same
    shifted = generate(neu + np.array([0.4, -0.3, 0.2], np.float32), "eyebrow", **kw)
    assert np.abs(shifted.deformations - ref.deformations).max() < 1e-6
    # rotated 30 / 60 degrees: aligned to the template for sampling and the deformations rotated
    # back, so the animation is the same one turned with the neutral (equivariant)
    def rot_y(deg):
        th = np.radians(deg)
        return np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])

    r30 = generate((neu @ rot_y(30).T).astype(np.float32), "eyebrow", **kw)
    r60 = generate((neu @ rot_y(60).T).astype(np.float32), "eyebrow", **kw)
    for r, deg in ((r30, 30), (r60, 60)):
        assert r.metadata["alignment"]["aligned"] and abs(r.metadata["alignment"]["rotation_deg"] - deg) < 1.5
    scale = np.abs(r30.deformations).max()
    assert np.abs(r60.deformations - r30.deformations @ rot_y(30).T).max() < 1e-4 * scale
    assert np.abs(r60.animations[0] - (neu @ rot_y(60).T)[None] - r60.deformations[0]).max() < 1e-6
    assert not ref.metadata["alignment"]["aligned"] and ref.metadata["alignment"]["rotation_deg"] < 5


def test_same_triangles_with_rotated_corners_are_accepted(env, tmp_path, capsys):
    f = np.roll(env["faces"], 1, axis=1)[::-1]  # every triangle's corners rotated, order reversed
    p = tmp_path / "rolled.ply"
    write_mesh(p, env["neutral"], f)
    code, out, err = run(gen_args(env, tmp_path / "o", neutral=p), capsys)
    assert code == 0, err
    assert (tmp_path / "o" / "animation.npz").is_file()


# ----------------------------------------------------------------------------- outputs
def test_rerun_into_a_used_folder_refuses_or_replaces_it_whole(env, tmp_path, capsys):
    out = tmp_path / "o"
    code, _, err = run(gen_args(env, out, "--samples", "3"), capsys)
    assert code == 0, err
    assert (out / "sample_002").is_dir()
    old = snapshot(out)
    code, _, err = run(gen_args(env, out, "-e", "eyebrow"), capsys)
    assert_one_line(code, err, f"--out {out}: expected a new or empty folder", "--overwrite")
    assert snapshot(out) == old
    code, _, err = run(gen_args(env, out, "-e", "eyebrow", "--overwrite"), capsys)
    assert code == 0, err
    assert not (out / "sample_001").exists() and not (out / "sample_002").exists()
    assert sorted(p.name for p in out.iterdir()) == ["animation.glb", "animation.npz", "metadata.json", "sample_000"]
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["samples"] == 1 and meta["expression"] == {"eyebrow": 1.0}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folders left
    # an empty folder is fine without --overwrite
    (tmp_path / "empty").mkdir()
    assert run(gen_args(env, tmp_path / "empty"), capsys)[0] == 0
    # --overwrite never replaces the working folder or one of its parents
    cwd = os.getcwd()
    try:
        os.chdir(out)
        code, _, err = run(gen_args(env, ".", "--overwrite"), capsys)
    finally:
        os.chdir(cwd)
    assert_one_line(code, err, "the working, home or root folder")


def test_metadata_json_is_strict(env, tmp_path):
    res = generate(env["neutral"], "eyebrow", frames=3, sampler="ddim", steps=2, checkpoint=env["model"],
                   out=tmp_path / "o", formats=("npz",))
    res.metadata["bad"] = float("nan")
    from animateme.generation import write_outputs

    write_outputs(res, tmp_path / "o2", formats=("npz",))

    def reject(c):
        raise ValueError(c)

    meta = json.loads((tmp_path / "o2" / "metadata.json").read_text(), parse_constant=reject)
    assert meta["bad"] is None and meta["eta"] == 0.0
    with np.load(tmp_path / "o2" / "animation.npz") as z:
        assert json.loads(str(z["metadata"]), parse_constant=reject)["bad"] is None


def test_disk_full_mid_write_leaves_nothing_and_names_the_folder(env, tmp_path, monkeypatch):
    import animateme.export.gltf as gltf

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(gltf, "write_animated_glb", full)
    out = tmp_path / "o"
    kw = dict(frames=3, sampler="ddim", steps=2, checkpoint=env["model"], formats=("ply", "npz", "glb"))
    with pytest.raises(AnimateMeError, match=rf"^{out}: cannot write the outputs \(No space left on device\)$"):
        generate(env["neutral"], "eyebrow", out=out, **kw)
    assert list(tmp_path.iterdir()) == []
    # with --overwrite the previous outputs survive a failed run untouched
    monkeypatch.undo()
    generate(env["neutral"], "eyebrow", out=out, **kw)
    old = snapshot(out)
    monkeypatch.setattr(gltf, "write_animated_glb", full)
    with pytest.raises(AnimateMeError, match="No space left"):
        generate(env["neutral"], "bareteeth", out=out, overwrite=True, **kw)
    assert snapshot(out) == old and [p.name for p in tmp_path.iterdir()] == ["o"]


def test_no_write_permission_is_one_line_before_sampling(env, tmp_path):
    """Without root's DAC override (setpriv drops it), a read-only parent folder is refused at once."""
    base = tmp_path / "ro"
    base.mkdir()
    base.chmod(0o555)
    try:
        cmd = ["setpriv", "--bounding-set", "-dac_override,-dac_read_search", sys.executable, "-m", "animateme",
               "generate", "--frames", "3", "--out", str(base / "out")]
        if os.geteuid() != 0:
            cmd = cmd[4:]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                           env={**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"})
    finally:
        base.chmod(0o755)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == f"error: --out {base / 'out'}: cannot write in {base} (Permission denied)"
    assert list(base.iterdir()) == []


def test_stale_staging_and_temp_files_of_killed_runs_are_removed(env, tmp_path, capsys):
    pid = _dead_pid()
    stale_stage = tmp_path / f".o.staging-{pid}-abc123"
    stale_stage.mkdir()
    (stale_stage / "animation.npz").write_bytes(b"x" * 1000)
    fresh = tmp_path / f".o.staging-{pid}-fresh1"  # too recent: maybe a writer we cannot see; kept
    fresh.mkdir()
    os.utime(stale_stage, (1e9, 1e9))
    alive = tmp_path / f".o.staging-{os.getpid()}-zzz"  # this process's own: kept
    alive.mkdir()
    code, _, err = run(gen_args(env, tmp_path / "o"), capsys)
    assert code == 0, err
    assert not stale_stage.exists() and alive.exists() and fresh.exists()
    # a training run removes the checkpoint temporaries a SIGKILL left in its folder
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    tmp = run_dir / f".checkpoint.{pid}.k2j4h5g6.tmp.pt"
    tmp.write_bytes(b"y" * 4096)
    os.utime(tmp, (1e9, 1e9))
    cfg = TrainConfig(steps=2, batch_size=4, log_every=1, checkpoint_every=0, warmup_steps=1, threads=1, model=SMALL)
    train(env["ds"], run_dir, cfg, progress=False)
    assert not tmp.exists() and (run_dir / "checkpoint.pt").is_file()
    assert not [p for p in run_dir.iterdir() if p.name.startswith(".")]


# ----------------------------------------------------------------------------- other commands
def test_train_bad_inputs_table(env, tmp_path, capsys):
    data, a_file = env["data"], tmp_path / "a_file"
    a_file.write_text("x")
    bad_cfg = tmp_path / "bad.toml"
    bad_cfg.write_text('steps = "many"\n')
    nan_cfg = tmp_path / "nan.toml"
    nan_cfg.write_text("lr = nan\n")
    model_cfg = tmp_path / "model.toml"
    model_cfg.write_text("[model]\ntime_dim = 1.5\n")
    out = tmp_path / "run"
    bogus_dev = "cuda:99" if torch.cuda.is_available() else "cuda"
    base = ["train", "--data", data, "--steps", "2", "--quiet"]
    cases = [
        (base + ["--out", out, "--threads", "-1"], ["--threads: expected an integer >= 1", "-1"]),
        (base + ["--out", out, "--config", bad_cfg], [str(bad_cfg), "steps: expected an integer, found 'many'"]),
        (base + ["--out", out, "--config", nan_cfg], [str(nan_cfg), "lr: expected a number, found nan"]),
        (base + ["--out", out, "--config", model_cfg], [str(model_cfg), "time_dim: expected an integer, found 1.5"]),
        (base + ["--out", out, "--lr", "nan"], ["train config.lr: expected a number, found nan"]),
        (base + ["--out", out, "--device", "tpu"], ["--device: expected a device such as cpu", "'tpu'"]),
        (base + ["--out", out, "--device", bogus_dev], ["--device: expected an available device"]),
        (base + ["--out", a_file], [f"--out {a_file}: expected a folder, found a file"]),
        (base + ["--out", out, "--export", tmp_path], [f"--export {tmp_path}: expected a file path, found a folder"]),
        (["export-model", env["ckpt"], tmp_path], [f"OUT {tmp_path}: expected a file path, found a folder"]),
    ]
    for argv, needles in cases:
        code, _, err = run(argv, capsys)
        assert_one_line(code, err, *needles)
        assert not out.exists(), argv


def test_train_resume_on_another_dataset_names_the_difference(env, tmp_path, capsys):
    run_dir = tmp_path / "run"
    cfg = TrainConfig(steps=2, batch_size=4, log_every=1, checkpoint_every=0, warmup_steps=1, threads=1, model=SMALL)
    train(env["ds"], run_dir, cfg, progress=False)
    before = snapshot(run_dir)
    other = tiny_dataset(n=12, subjects=3, classes=3, frames=8)
    other.classes = ["happy", "cheeks_in", "eyebrow"]
    p = other.save(tmp_path / "other.npz")
    code, _, err = run(["train", "--data", p, "--out", run_dir, "--resume", "--steps", "4", "--quiet"], capsys)
    assert_one_line(code, err, f"{run_dir / 'checkpoint.pt'}: expected the run's expression classes",
                    "missing bareteeth, new happy")
    bigger = tiny_dataset(n=14, subjects=3, classes=3, frames=8).save(tmp_path / "bigger.npz")
    code, _, err = run(["train", "--data", bigger, "--out", run_dir, "--resume", "--steps", "4", "--quiet"], capsys)
    assert_one_line(code, err, str(run_dir / "checkpoint.pt"), "expected")
    assert snapshot(run_dir) == before


def test_double_ctrl_c_says_what_was_saved(env, tmp_path, capsys):
    def cb(info):
        if info["step"] == 3:
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)

    cfg = TrainConfig(steps=50, batch_size=4, log_every=100, checkpoint_every=2, warmup_steps=1, threads=1,
                      model=SMALL)
    with pytest.raises(KeyboardInterrupt) as e:
        train(env["ds"], tmp_path / "run", cfg, progress=False, callback=cb)
    assert not isinstance(e.value, TrainingInterrupted)  # the second Ctrl-C stops without saving
    err = capsys.readouterr().err
    assert "Ctrl-C again to stop at once" in err
    assert f"second Ctrl-C: stopping at once without saving; {tmp_path / 'run' / 'checkpoint.pt'} holds step 2" in err
    assert int(torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["step"]) == 2


def test_evaluate_opens_every_input_before_training_the_classifier(env, tmp_path, capsys):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    out = tmp_path / "report"
    base = ["evaluate", "--data", env["data"], "--out", out, "--classifier-steps", "100000", "--samples", "1"]
    cases = [
        (base + ["--ckpt", tmp_path / "missing.pt"], [str(tmp_path / "missing.pt"), "no such file"]),
        (base + ["--local-ckpt", garbage, "--methods", "ours-local"], [str(garbage), "unreadable"]),
        (base + ["--baseline-ckpt", f"lstm={garbage}", "--methods", "lstm"], [str(garbage)]),
        (base + ["--baseline-ckpt", f"lstm={garbage}", "--methods", "mean"], ["--baseline-ckpt lstm",
                                                                             "missing from mean"]),
        (base + ["--classifier", garbage], [str(garbage)]),
        (base + ["--device", "gpu"], ["--device: expected a device such as cpu"]),
        (base + ["--threads", "-1"], ["--threads: expected an integer >= 1"]),
        (base + ["--max-items", "0"], ["--max-items: expected >= 1"]),
    ]
    for argv, needles in cases:
        code, _, err = run(argv, capsys)  # a 100000-step classifier would take minutes: it never starts
        assert_one_line(code, err, *needles)
        assert not (out / "classifier.pt").exists()
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    code, _, err = run(["evaluate", "--data", env["data"], "--out", a_file / "report"], capsys)
    assert_one_line(code, err, f"--out {a_file / 'report'}: expected a folder path, found that {a_file} is a file")
    code, _, err = run(["data", "prepare", tmp_path, "--out", tmp_path], capsys)
    assert_one_line(code, err, f"--out {tmp_path}: expected a file path, found a folder")


def test_landmarks_and_side_inputs_table(env, tmp_path, capsys):
    obj = tmp_path / "obj.npy"
    np.save(obj, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    flt = tmp_path / "float.npy"
    np.save(flt, np.array([1.5, 2.0]))
    txt = tmp_path / "lm.txt"
    txt.write_text("1 2 three\n")
    js = tmp_path / "meta.json"
    js.write_text('{"landmarks": [1, 2,')
    neg = tmp_path / "neg.txt"
    neg.write_text("3 -1\n")
    npz = tmp_path / "animation.npz"
    np.savez(npz, animations=np.zeros((1, 3, 50, 3), np.float32), faces=np.zeros((10, 3), np.int64))
    trunc = tmp_path / "truncated.npz"
    trunc.write_bytes(npz.read_bytes()[: npz.stat().st_size // 2])
    ae_run = tmp_path / "tex_run"
    ae_run.mkdir()
    (ae_run / "autoencoder.pt").write_bytes(b"PK\x03\x04 broken")
    ae_run2 = tmp_path / "tex_run2"  # a readable file whose weights do not fit its config
    save_torch_atomic(ae_run2 / "autoencoder.pt", {"format": "animateme.texture_ae", "version": 1,
                                                  "ae_config": json.dumps({"size": 64}), "ae": {"w": torch.zeros(2)}})
    bl = ["baseline", "train", "mo3dgan", "--data", tmp_path / "missing.npz", "--out", tmp_path / "b"]
    cases = [
        (bl + ["--landmarks", obj], [str(obj), "unreadable"]),
        (bl + ["--landmarks", flt], [str(flt), "expected integer vertex indices"]),
        (bl + ["--landmarks", txt], [str(txt), "unreadable", "three"]),
        (bl + ["--landmarks", js], [str(js), "unreadable"]),
        (bl + ["--landmarks", neg], [str(neg), "index >= 0"]),
        (bl + ["--landmarks", "1,x"], ["--landmarks: expected"]),
        (bl + ["--threads", "-1"], ["--threads"]),
        (bl + ["--device", "cuda:x"], ["--device"]),
        (["generate-texture", "--animation", trunc, "--out", tmp_path / "t"], [str(trunc), "unreadable"]),
        (["generate-texture", "--animation", npz, "--out", tmp_path / "t", "--device", "nope"], ["--device"]),
        (["train-texture", "--data", tmp_path / "nodata", "--out", ae_run, "--resume"],
         [str(ae_run / "autoencoder.pt"), "expected a texture checkpoint", "truncated or damaged zip archive"]),
        (["train-texture", "--data", tmp_path / "nodata", "--out", ae_run2, "--resume", "--size", "64"],
         [str(ae_run2 / "autoencoder.pt"), "expected an autoencoder whose weights match its stored config"]),
        (["train-texture", "--data", tmp_path / "nodata", "--out", ae_run, "--threads", "-1"], ["--threads"]),
        (["train-texture", "--data", tmp_path / "nodata", "--out", ae_run, "--device", "cuda:abc"], ["--device"]),
        (["demo", "--out", tmp_path / "d", "--texture-ckpt", tmp_path / "missing_tex.pt"],
         [str(tmp_path / "missing_tex.pt"), "no such file"]),
    ]
    for argv, needles in cases:
        code, _, err = run(argv, capsys)
        assert_one_line(code, err, *needles)
    for leftover in ("b", "t", "d"):
        assert not (tmp_path / leftover).exists()
    assert sorted(p.name for p in ae_run.iterdir()) == ["autoencoder.pt"]


def test_prepare_frame_gaps_use_frame_numbers_as_time(tmp_path, capsys):
    from animateme.data.coma import read_dataset
    from animateme.data.prepare import PrepareConfig, prepare_dataset
    from animateme.data.synthetic import synthesize_dataset

    root = tmp_path / "synth"
    synthesize_dataset(root, subjects=2, seed=1, vertices=300, expressions=["high_smile"], frames=30,
                       variation="easy")
    # evenly spaced resampling: the time axis alone decides where the K frames fall
    cfg = PrepareConfig(frames=12, test_subjects=None, test_fraction=0.5, resample="linear", neutral_hold=0.0)
    full = prepare_dataset(read_dataset(root, cache=False), cfg)
    seq_dir = sorted(p for p in root.iterdir() if p.is_dir())[0] / "high_smile"
    files = sorted(seq_dir.glob("*.ply"))
    for f in files[7:12]:  # frames 8-12 missing
        f.unlink()
    name = f"{seq_dir.parent.name}/high_smile"
    with pytest.warns(UserWarning, match=rf"{name}: frame numbers jump from 7 to 13 \(5 frame\(s\) missing\)"):
        gap = prepare_dataset(read_dataset(root, cache=False), cfg)
    assert gap.stats["frame_gaps"][0]["missing"] == 5
    i = full.names.index(name)
    # filled on the frame-number time axis, the prepared animation matches the full capture's
    # (closer than the frames concatenated across the gap, which moved the apex)
    from animateme.data.prepare import prepare_sequence

    raw = read_dataset(root, cache=False)
    seq = next(q for q in raw.sequences if f"{q.subject}/{q.expression}" == name)
    naive = prepare_sequence(seq.frames, cfg, name)  # the frames as if consecutive
    scale = np.abs(full.deformations[i]).max()
    err_gap = np.abs(gap.deformations[i] - full.deformations[i]).max()
    err_naive = np.abs(naive.deformations - full.deformations[i]).max()
    assert gap.apex_frame[i] == full.apex_frame[i] == 12 and naive.apex_frame == 7  # measured: 12, 12, 7
    assert err_gap < 0.2 * scale and err_naive > 2.5 * err_gap  # measured: 0.145 vs 0.503 of the apex
    code, out, err = run(["data", "prepare", root, "--out", tmp_path / "p.npz", "--frames", "12",
                          "--on-degenerate", "error", "--quiet"], capsys)
    assert_one_line(code, err, name, "frame numbers jump from 7 to 13", "--on-degenerate error")
    assert not (tmp_path / "p.npz").exists()
    code, out, err = run(["data", "prepare", root, "--out", tmp_path / "p.npz", "--frames", "12"], capsys)
    assert code == 0 and "frame numbers jump from 7 to 13" in out
    mm = tmp_path / "mm"
    shutil.copytree(root, mm)
    for p in mm.rglob("*.ply"):
        from animateme.mesh.io import read_mesh

        v, f = read_mesh(p)
        write_mesh(p, v * 1000.0, f)
    code, out, err = run(["data", "prepare", mm, "--out", tmp_path / "m.npz", "--quiet"], capsys)
    assert_one_line(code, err, "expected face meshes about 0.05-1.5 m across", "pass --units mm")
    assert not (tmp_path / "m.npz").exists()


def test_full_disk_during_a_checkpoint_write_is_named_and_leaves_nothing(env, tmp_path, monkeypatch, capsys):
    """torch's zip writer reports a full disk as 'unexpected pos ...': the line says what happened."""
    import shutil as _shutil
    from collections import namedtuple

    def failing_save(obj, f, *a, **k):
        Path(f).write_bytes(b"partial")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 128 vs 0")

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(torch, "save", failing_save)
    monkeypatch.setattr(_shutil, "disk_usage", lambda p: usage(300 * 1024, 300 * 1024, 0))
    code, _, err = run(["export-model", env["ckpt"], tmp_path / "m.pt"], capsys)
    assert_one_line(code, err, f"{tmp_path / 'm.pt'}: cannot write (No space left on device: 0 KB free)")
    assert list(tmp_path.iterdir()) == []


def test_flags_typer_cannot_parse_are_one_line(capsys, tmp_path):
    """Usage errors of the argument parser itself (a non-number, an unknown flag, a missing required
    option) read like every other bad input: one line, exit 2, the command named."""
    cases = [
        (["generate", "--frames", "x", "--out", tmp_path / "o"], ["animateme generate", "'--frames'"]),
        (["generate", "--bogus"], ["No such option: --bogus"]),
        (["train"], ["animateme train", "Missing option '--data'"]),
        (["data", "prepare", tmp_path, "--frames", "1.5"], ["'--frames'"]),
    ]
    for argv, needles in cases:
        code, _, err = run(argv, capsys)
        assert_one_line(code, err, *needles)
    assert not (tmp_path / "o").exists()
    code, out, _ = run(["--help"], capsys)
    assert code == 0 and "generate" in out
