"""The package dependency rule (docs/ARCHITECTURE.md "Layers") and the linter, checked on every run.

Every import inside ``animateme`` (top level or inside a function) goes from a unit to a unit of
a lower layer, or of the same layer only where listed in SAME_LAYER_ALLOWED (no cycle between
packages: the generation <-> texture one went with the expression signal's own module, #14).
"""
from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "src" / "animateme"

LAYERS = [
    {"errors"},
    {"utils", "threads", "expression", "optim", "training"},
    {"mesh", "diffusion"},
    {"nn"},
    {"export", "checkpoint"},
    {"data", "pipelines"},
    {"train"},
    {"texture"},
    {"generation"},
    {"evaluate", "demo"},
    {"cli", "__main__", "__init__"},
]
LAYER = {u: i for i, units in enumerate(LAYERS) for u in units}
SAME_LAYER_ALLOWED = {("cli", "__init__"), ("__main__", "cli"), ("evaluate", "demo")}


def imports() -> dict[str, set[str]]:
    """unit -> the units it imports (unit = first component under animateme/)."""
    out: dict[str, set[str]] = {}
    for f in PKG.rglob("*.py"):
        rel = f.relative_to(PKG)
        unit = rel.parts[0][:-3] if len(rel.parts) == 1 else rel.parts[0]
        pkg = list(rel.parts[:-1])
        for node in ast.walk(ast.parse(f.read_text("utf-8"))):
            targets = []
            if isinstance(node, ast.ImportFrom):
                if node.level == 0:
                    if node.module and node.module.split(".")[0] == "animateme":
                        parts = node.module.split(".")[1:]
                        targets.append(parts[0] if parts else None)
                else:
                    base = pkg[: len(pkg) - (node.level - 1)]
                    full = base + [m for m in (node.module or "").split(".") if m]
                    targets += [full[0]] if full else [a.name for a in node.names]
            elif isinstance(node, ast.Import):
                targets += [a.name.split(".")[1] for a in node.names
                            if a.name.startswith("animateme.") and len(a.name.split(".")) > 1]
            for t in targets:
                if t and t != unit:
                    out.setdefault(unit, set()).add(t)
    return out


def test_every_unit_has_a_layer():
    units = {p.stem if p.is_file() else p.name for p in PKG.iterdir()
             if (p.suffix == ".py") or (p.is_dir() and (p / "__init__.py").exists())}
    assert units - set(LAYER) == set(), "add new modules/packages to LAYERS (and docs/ARCHITECTURE.md)"


def test_imports_only_go_down_the_layers():
    bad = []
    for unit, targets in imports().items():
        for t in targets:
            if t not in LAYER:
                continue  # a name imported from the package root
            if LAYER[t] > LAYER[unit] or (LAYER[t] == LAYER[unit] and (unit, t) not in SAME_LAYER_ALLOWED):
                bad.append(f"{unit} -> {t}")
    assert not bad, f"imports against the layer rule: {sorted(bad)}"


def test_the_rule_catches_an_upward_import(tmp_path, monkeypatch):
    """The checker itself: a module of a low layer importing the CLI is reported."""
    fake = tmp_path / "animateme"
    shutil.copytree(PKG, fake, ignore=shutil.ignore_patterns("assets", "__pycache__"))
    (fake / "mesh" / "_upward.py").write_text("from ..cli import main\n")
    monkeypatch.setattr(sys.modules[__name__], "PKG", fake)
    with pytest.raises(AssertionError, match="mesh -> cli"):
        test_imports_only_go_down_the_layers()


def test_ruff_lint_is_clean():
    ruff = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    if not Path(ruff).exists():
        pytest.skip("ruff is not installed (it is in the project's [test] extra)")
    res = subprocess.run([ruff, "check", "--select", "F,E9", "--output-format", "concise", "src", "tests", "benchmarks"],
                         cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


def test_the_documented_layers_are_the_checked_ones():
    """docs/ARCHITECTURE.md's layer table lists exactly LAYERS, layer by layer."""
    import re

    text = (ROOT / "docs" / "ARCHITECTURE.md").read_text("utf-8")
    rows = re.findall(r"^\| (\d+) \| ([^|]+) \|", text, flags=re.M)
    documented = {int(n): set(re.findall(r"`([A-Za-z_]+)`", units)) for n, units in rows}
    assert documented == dict(enumerate(LAYERS)), documented
