"""CLI command: `animateme template` (the model's neutral face as a mesh file to edit)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    """Attach `template` to the main app."""

    @app.command("template")
    def template_cmd(
        out: Path = typer.Option(Path("neutral.ply"), "--out", "-o", help="Output mesh (.ply or .obj)."),
        builtin: Optional[int] = typer.Option(None, "--builtin",
                                              help="Write built-in synthetic subject N instead of the template."),
        ckpt: Optional[Path] = typer.Option(None, "--ckpt", help="Checkpoint (default: the shipped model)."),
        ascii_ply: bool = typer.Option(False, "--ascii", help="ASCII PLY instead of binary."),
    ) -> None:
        """Write the model's neutral face in its topology and vertex order: edit it (keeping the
        topology; never merge vertices), then `animateme generate YOUR.ply`."""
        from ..generation import write_template

        info = write_template(out, builtin=builtin, checkpoint=str(ckpt) if ckpt else None, binary=not ascii_ply)
        typer.echo(f"{info['path']}: {info['vertices']} vertices, {info['faces']} faces ({info['source']}). "
                   "Keep the vertex order and the duplicated mouth-slit vertices (no merging), then "
                   f"`animateme generate {info['path']}`.")
