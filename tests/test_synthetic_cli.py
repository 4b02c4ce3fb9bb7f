"""`animateme data synth` / `animateme data preview` end to end on a tiny dataset."""
from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from animateme.cli import app, main


def test_cli_synth_preview_and_prepare_registered(tmp_path):
    runner = CliRunner()
    root = tmp_path / "ds"
    r = runner.invoke(app, ["data", "synth", "--out", str(root), "--subjects", "2", "--seed", "3",
                            "--vertices", "300", "--frames", "10", "--no-head-motion",
                            "--expressions", "mouth_open,eyebrow,high_smile"])
    assert r.exit_code == 0, r.output
    meta = json.loads((root / "meta.json").read_text())
    assert meta["seed"] == 3 and meta["config"]["head_motion"] is False
    assert meta["vertices"] == 300 and meta["files"] == 2 * 3 * 10
    subj = meta["subjects"][1]["name"]
    sheet = tmp_path / "sheet.png"
    r = runner.invoke(app, ["data", "preview", str(root), "--out", str(sheet), "--subject", subj,
                            "--size", "96"])
    assert r.exit_code == 0, r.output
    import imageio.v3 as iio

    img = iio.imread(sheet)
    assert img.ndim == 3 and img.shape[0] > 150 and img.shape[1] > 300
    assert img[..., :3].std() > 10  # not blank
    r = runner.invoke(app, ["data", "--help"])
    assert "synth" in r.output and "preview" in r.output and "prepare" in r.output


def test_cli_errors_are_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["data", "preview", str(tmp_path / "missing"), "--out", str(tmp_path / "x.png")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "missing" in err and "\n" not in err
    with pytest.raises(SystemExit) as exc:
        main(["data", "synth", "--out", str(tmp_path / "d"), "--subjects", "0"])
    assert exc.value.code == 2
