"""`animateme view`: the k3d viewer page of an output folder, checked in a real headless browser."""
from __future__ import annotations

import numpy as np
import pytest

from animateme.cli import main
from animateme.errors import AnimateMeError
from animateme.export.viewer import build_viewer, load_output, view_folder
from animateme.generation import generate, load_checkpoint

from _browser import headless_chromium


@pytest.fixture(scope="module")
def output(tmp_path_factory):
    """A 2-sample timeline animation of the shipped model (npz only)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("gen") / "smile"
    res = generate(None, timeline="0:neutral, 5:high_smile, 7:high_smile, 11:neutral", samples=2, sampler="ddim",
                   steps=6, checkpoint=load_checkpoint(None), out=out, formats="npz,glb", fps=24)
    torch.set_num_threads(n)
    return out, res


def _skin(img):
    """Mask of skin-shaded pixels (the viewer's face colour under its lights)."""
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 60) & (r - b > 18) & (r >= g) & (g >= b) & ~((r > 245) & (g > 245) & (b > 245))


def test_viewer_shows_the_face_and_plays_in_headless_chromium(output):
    make, why = headless_chromium()
    if make is None:
        pytest.skip(why)
    out, res = output
    page = build_viewer(out)
    browser = make(width=1000, height=700)
    try:
        browser.goto(page.resolve().as_uri(), ready="window.animatemeViewerReady === true")
        frames = {}
        for k in (0, 5):
            browser.eval(f"window.animatemeViewer.stopAutoPlay(); window.animatemeViewer.setTime({k / 24}); 1")
            browser.settle()
            frames[k] = browser.screenshot()
    finally:
        browser.close()
    a, b = frames[0], frames[5]
    skin = _skin(a)
    ys, xs = np.nonzero(skin)
    # the two animated faces fill a good part of the canvas, in its upper half (the heat maps below)
    assert skin.mean() > 0.02, skin.mean()
    assert ys.mean() < a.shape[0] * 0.55
    # the heat map row below holds the colour map's dark end (the still forehead)
    dark = (a.sum(-1) < 60)[int(ys.max()):]
    assert dark.mean() > 0.005
    # frame 5 (the smile's apex) differs from frame 0 (neutral) where the face is
    y0, y1, x0, x1 = ys.min(), ys.max(), xs.min(), xs.max()
    diff = np.abs(a[y0:y1, x0:x1].astype(int) - b[y0:y1, x0:x1].astype(int)).sum(-1)
    assert (diff > 40).mean() > 0.01, (diff > 40).mean()
    # offline: the page asked only for itself and inline data
    assert all(u.split(":", 1)[0] in ("file", "data", "blob", "about") for u in browser.requests), browser.requests
    assert not browser.errors, browser.errors[:3]


def test_viewer_reads_npz_glb_and_textured_outputs(output, tmp_path, tpl, layout):
    from animateme.export.gltf import write_animated_glb, write_textured_glb

    out, res = output
    d = load_output(out)
    assert np.array_equal(d["animations"], res.animations) and d["metadata"]["fps"] == 24
    # GLB-only folder (e.g. --formats glb): the samples' GLBs
    g = tmp_path / "glb"
    (g / "sample_001").mkdir(parents=True)
    write_animated_glb(g / "animation.glb", res.animations[0], res.faces)
    write_animated_glb(g / "sample_001" / "animation.glb", res.animations[1], res.faces)
    d = load_output(g)
    assert d["animations"].shape == res.animations.shape and np.abs(d["animations"] - res.animations).max() < 1e-6
    # a textured animation alone
    t = tmp_path / "tex"
    t.mkdir()
    verts, faces, uv = layout.augment(np.stack([tpl.vertices, tpl.vertices]).astype(np.float32))
    tex = np.zeros((2, 8, 8, 3), np.uint8)
    tex[1] = 200
    write_textured_glb(t / "animation_textured.glb", verts, faces, uv, tex, fps=24)
    page = build_viewer(t)
    html = page.read_text()
    assert page.name == "viewer.html" and "animatemeViewerReady" in html and len(html) > 1_000_000
    with pytest.raises(AnimateMeError, match="expected animation.npz, animation.glb"):
        build_viewer(tmp_path / "tex" / "..")


def test_view_cli_builds_once_and_demo_folders_open_their_index(output, tmp_path, capsys):
    out, _ = output
    page = view_folder(out, rebuild=True)
    stamp = page.stat().st_mtime_ns
    assert view_folder(out) == page and page.stat().st_mtime_ns == stamp     # up to date: kept
    with pytest.raises(SystemExit) as e:
        main(["view", str(out), "--no-open"])
    assert e.value.code == 0 and str(page) in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["view", str(tmp_path / "missing"), "--no-open"])
    assert e.value.code == 2 and "missing" in capsys.readouterr().err
    # a demo folder: every animation's viewer is built, and its index is the page to open
    import shutil

    demo = tmp_path / "demo"
    (demo / "smile").mkdir(parents=True)
    for name in ("animation.npz", "metadata.json"):
        shutil.copy(out / name, demo / "smile" / name)
    (demo / "index.html").write_text("<!DOCTYPE html><title>demo</title>")
    assert view_folder(demo) == demo / "index.html" and (demo / "smile" / "viewer.html").stat().st_size > 1e6
