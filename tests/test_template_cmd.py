"""`animateme template`: the model's neutral face as a mesh that round-trips through other tools."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from animateme.cli import main
from animateme.errors import AnimateMeError
from animateme.generation import generate, load_checkpoint, write_template
from animateme.mesh.io import read_mesh


@pytest.fixture(scope="module")
def shipped():
    return load_checkpoint(None)


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_template_round_trips_through_trimesh_without_processing(shipped, tmp_path, suffix):
    out = tmp_path / f"neutral{suffix}"
    info = write_template(out, checkpoint=None)
    tpl = shipped.template
    assert info == {"path": str(out), "vertices": len(tpl.vertices), "faces": len(tpl.faces), "source": "template"}
    v, f = read_mesh(out)
    assert np.allclose(v, tpl.vertices, atol=1e-6) and np.array_equal(f, tpl.faces)
    # what a user does: load, edit (sculpt), save with trimesh keeping the topology
    m = trimesh.load(out, process=False)
    assert np.array_equal(np.asarray(m.faces), tpl.faces)
    m.vertices = np.asarray(m.vertices) + np.array([0.0, 0.0, 0.002]) * (np.asarray(m.vertices)[:, 1:2] > 0.05)
    edited = tmp_path / f"edited{suffix}"
    m.export(edited)
    v2, f2 = read_mesh(edited)
    assert np.array_equal(f2, tpl.faces) and np.allclose(v2, m.vertices, atol=1e-6)
    res = generate(str(edited), "high_smile", frames=3, sampler="ddim", steps=2, checkpoint=shipped)
    assert np.allclose(res.neutral, v2, atol=1e-6)


def test_merging_duplicates_breaks_the_topology_and_is_refused(shipped, tmp_path):
    """trimesh's default process=True merges the mouth-slit vertices of a subject's neutral, where
    they coincide at rest (README warns): refused."""
    out = write_template(tmp_path / "n.ply", builtin=1)["path"]
    merged = trimesh.load(out)   # process=True
    assert len(merged.vertices) < len(shipped.template.vertices)
    bad = tmp_path / "merged.ply"
    merged.export(bad)
    with pytest.raises(AnimateMeError, match="merged.ply"):
        generate(str(bad), "high_smile", frames=2, sampler="ddim", steps=1, checkpoint=shipped)


def test_template_builtin_subject_and_cli(shipped, tmp_path, capsys):
    from animateme.data.synthetic import builtin_neutral

    with pytest.raises(SystemExit) as e:
        main(["template", "--out", str(tmp_path / "s2.ply"), "--builtin", "2"])
    assert e.value.code == 0 and "5000 vertices" in capsys.readouterr().out
    v, f = read_mesh(tmp_path / "s2.ply")
    ref, _ = builtin_neutral(subject=2, vertices=len(v))
    assert np.allclose(v, ref, atol=1e-6) and not np.allclose(v, shipped.template.vertices, atol=1e-4)
    with pytest.raises(SystemExit) as e:
        main(["template", "--out", str(tmp_path / "n.stl")])
    assert e.value.code == 2 and "--out" in capsys.readouterr().err
