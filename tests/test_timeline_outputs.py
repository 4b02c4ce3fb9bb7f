"""Expression timelines, --formats / --fps / GIF timing / strip.png / quantised GLB of `generate`."""
from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from animateme.cli import main
from animateme.errors import AnimateMeError
from animateme.export.gltf import read_glb_morph_targets
from animateme.export.render import gif_timing
from animateme.generation import generate, load_checkpoint, parse_timeline, timeline_signal

CLASSES = ["bareteeth", "high_smile", "mouth_open"]
SPEC = "0:neutral, 15:high_smile=1, 35:high_smile=1, 50:mouth_open=0.8, 70:neutral"


def _smooth(u):
    return u * u * (3 - 2 * u)


def test_timeline_signal_rises_holds_changes_and_returns():
    keys = parse_timeline(SPEC, CLASSES)
    assert [k for k, _ in keys] == [0, 15, 35, 50, 70]
    sig = timeline_signal(keys, 1.0)
    assert sig.shape == (71, 3) and sig.dtype == np.float32
    s, m = CLASSES.index("high_smile"), CLASSES.index("mouth_open")
    assert np.all(sig[0] == 0) and np.all(sig[70] == 0)
    assert np.allclose(sig[15:36, s], 1) and np.allclose(sig[15:36, m], 0)       # the hold
    assert sig[50, m] == pytest.approx(0.8) and sig[50, s] == 0
    u = np.arange(16) / 15
    assert np.allclose(sig[:16, s], _smooth(u), atol=1e-6)                       # the rise
    # smile -> mouth_open: a weighted sum of the two one-hot classes
    v = (np.arange(35, 51) - 35) / 15
    assert np.allclose(sig[35:51, s], 1 - _smooth(v), atol=1e-6)
    assert np.allclose(sig[35:51, m], 0.8 * _smooth(v), atol=1e-6)
    assert np.all(sig[:, CLASSES.index("bareteeth")] == 0)
    # smooth: zero speed at every key, at most 1.5 x the key difference / gap per frame
    step = np.abs(np.diff(sig, axis=0))
    assert step.max() <= 1.5 / 15 + 1e-6
    for k in (15, 35, 50):
        assert step[k - 1].max() < 0.015 and step[k].max() < 0.015   # 3/15² - 2/15³
    # intensity scales the whole signal
    assert np.allclose(timeline_signal(keys, 0.5), 0.5 * sig)


def test_timeline_from_a_string_a_file_a_json_file_and_a_list(tmp_path):
    ref = timeline_signal(parse_timeline(SPEC, CLASSES))
    text = tmp_path / "keys.txt"
    text.write_text("# a smile, then the mouth opens\n0: neutral\n15: high_smile=1\n35: high_smile\n"
                    "50: mouth_open=0.8\n70: neutral\n")
    js = tmp_path / "keys.json"
    js.write_text(json.dumps([[0, "neutral"], [15, {"high_smile": 1}], [35, "high_smile"],
                              [50, {"mouth_open": 0.8}], [70, "neutral"]]))
    lst = [(0, "neutral"), (15, "high_smile=1"), (35, {"high_smile": 1.0}), (50, "mouth_open=0.8"), (70, "neutral")]
    for spec in (str(text), text, str(js), lst):
        assert np.array_equal(timeline_signal(parse_timeline(spec, CLASSES)), ref)
    # a mix at one key: ',' continues it (as --expression) and '+' too
    a = parse_timeline("0:neutral, 10:high_smile=0.6,mouth_open=0.3, 20:neutral", CLASSES)
    b = parse_timeline("0:neutral, 10:high_smile=0.6+mouth_open=0.3, 20:neutral", CLASSES)
    assert np.allclose(a[1][1], [0, 0.6, 0.3]) and np.allclose(b[1][1], a[1][1])


@pytest.mark.parametrize("spec, match", [
    ("5:neutral, 10:high_smile", "first key at frame 0"),
    ("0:neutral, 10:high_smile, 10:neutral", "strictly increasing"),
    ("0:neutral, 10:grin", r"key 1 \(frame 10\).*unknown 'grin'"),
    ("0:neutral, x:high_smile", "frame must be an integer"),
    ("0:neutral", "at least 2 keys"),
    ("high_smile", "or a file"),
    ("0:neutral, 2000:high_smile", "at most 1000 frames"),
])
def test_timeline_errors_name_the_problem(spec, match):
    with pytest.raises(AnimateMeError, match=match):
        parse_timeline(spec, CLASSES)


@pytest.fixture(scope="module")
def shipped():
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield load_checkpoint(None)
    torch.set_num_threads(n)


def _largest_step(deformations):
    """Per consecutive pair of frames, the largest vertex displacement (metres)."""
    return np.linalg.norm(np.diff(deformations, axis=0), axis=-1).max(axis=1)


def test_timeline_animation_is_smooth_and_consistent(shipped):
    """The shipped model on a timeline: consecutive frames never jump more than the largest step
    of single-expression animations with the same transition length; held keys stay put."""
    kw = dict(sampler="ddim", steps=10, checkpoint=shipped, seed=0)
    res = generate(None, timeline="0:neutral, 6:high_smile=1, 9:high_smile=1, 15:mouth_open=0.8, 21:neutral", **kw)
    assert res.animations.shape[:2] == (1, 22) and res.metadata["progression"] == "timeline"
    assert res.metadata["timeline"][2] == [9, {"high_smile": 1.0}]
    c = shipped.classes
    assert np.allclose(res.signal[6:10, c.index("high_smile")], 1) and res.signal[15, c.index("mouth_open")] == \
        pytest.approx(0.8)
    smile = generate(None, "high_smile", frames=7, progression="ease-in-out", **kw)
    mouth = generate(None, "mouth_open", 0.8, frames=7, progression="ease-in-out", **kw)
    s_max, m_max = _largest_step(smile.deformations[0]).max(), _largest_step(mouth.deformations[0]).max()
    reference = max(s_max, m_max)
    steps = _largest_step(res.deformations[0])
    # the rise (0..6) and the return (15..21) are single-expression transitions of the same length;
    # the change of expression (9..15) undoes one while doing the other, so at most the sum
    assert max(steps[:9].max(), steps[15:].max()) <= reference + 1e-6, (steps * 1e3).round(2)
    assert steps[9:15].max() <= s_max + m_max + 1e-6, (steps * 1e3).round(2)
    # the hold (frames 6..9): the same signal and the same noise give the same face
    assert steps[6:9].max() < 1e-3 * reference
    # the rise is the single-expression animation's, and the end returns to the start
    assert np.abs(res.deformations[0, :7] - smile.deformations[0]).max() < 1e-5
    assert np.abs(res.deformations[0, -1] - res.deformations[0, 0]).max() < 1e-5
    # the smile moves the face (a timeline is not a still)
    assert np.linalg.norm(res.deformations[0, 7], axis=-1).max() > 2e-3


def test_timeline_conflicts_are_errors(shipped):
    with pytest.raises(AnimateMeError, match="not both"):
        generate(None, "high_smile", timeline=SPEC, checkpoint=shipped)
    with pytest.raises(AnimateMeError, match="the timeline has 71 frames"):
        generate(None, timeline=SPEC, frames=40, checkpoint=shipped)


def test_gif_timing_matches_the_mp4():
    for fps, frames in ((24, 40), (25, 40), (30, 71), (12, 9)):
        step, delays = gif_timing(frames, fps)
        assert step == 1 and len(delays) == frames
        assert abs(sum(delays) / 100 - frames / fps) <= 0.01
        assert max(delays) - min(delays) <= 1
    step, delays = gif_timing(40, 120)       # under 2 cs a frame: keep every 3rd frame
    assert step == 3 and min(delays) >= 2 and abs(sum(delays) / 100 - 40 / 120) <= 0.01


def test_formats_fps_strip_and_quantized_glb(shipped, tmp_path):
    out = tmp_path / "o"
    res = generate(None, "high_smile", frames=6, sampler="ddim", steps=4, checkpoint=shipped, out=out,
                   formats="glb,gif,png", fps=24, quantize=True, render_size=96)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["animation.glb", "metadata.json", "preview.gif", "strip.png"]
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["fps"] == 24 and meta["formats"] == ["glb", "gif", "png"] and meta["quantized_glb"]
    _, targets, _, times = read_glb_morph_targets(out / "animation.glb")
    assert np.allclose(times, np.arange(6) / 24) and np.abs(targets - res.animations[0]).max() < 5e-6
    import pygltflib

    g = pygltflib.GLTF2().load_binary(str(out / "animation.glb"))
    assert g.extras["fps"] == 24 and g.extensionsRequired == ["KHR_mesh_quantization"]
    with Image.open(out / "preview.gif") as im:
        total = 0
        for i in range(im.n_frames):
            im.seek(i)
            total += im.info["duration"]
    assert abs(total / 1000 - 6 / 24) <= 0.01 and meta["gif"]["seconds"] == pytest.approx(total / 1000)
    strip = np.asarray(Image.open(out / "strip.png").convert("RGB"))
    assert strip.shape[1] > 4 * 96 and strip.shape[0] > 96
    assert meta["strip"]["apex"] == [5] and 0 < meta["strip"]["mid"][0] < 5 and meta["strip"]["vmax_mm"] > 1
    # the colour bar (right of the four panels) holds the colour map's dark and bright ends
    bar = strip[:, 4 * 96 + 5 * 4:].reshape(-1, 3).astype(int)
    assert (bar.sum(1) < 60).any() and ((bar[:, 0] > 200) & (bar[:, 2] < 120)).any()
    with pytest.raises(AnimateMeError, match="formats: expected a comma-separated list"):
        generate(None, "high_smile", frames=3, checkpoint=shipped, out=tmp_path / "x", formats="glb,webm")
    assert not (tmp_path / "x").exists()


def test_cli_formats_and_fps(shipped, tmp_path, capsys):
    out = tmp_path / "c"
    with pytest.raises(SystemExit) as e:
        main(["generate", "--timeline", "0:neutral, 3:high_smile, 5:neutral", "--sampler", "ddim", "--steps", "3",
              "--formats", "npz,glb", "--fps", "30", "--out", str(out)])
    assert e.value.code == 0
    assert "6 frames" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["animation.glb", "animation.npz", "metadata.json"]
    _, _, _, times = read_glb_morph_targets(out / "animation.glb")
    assert np.allclose(times, np.arange(6) / 30)
    with pytest.raises(SystemExit) as e:
        main(["generate", "--formats", "glb,mov", "--out", str(tmp_path / "n")])
    assert e.value.code == 2 and "--formats" in capsys.readouterr().err
