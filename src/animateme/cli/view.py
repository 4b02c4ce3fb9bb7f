"""CLI command: `animateme view OUT` (the interactive 3D viewer of an output folder)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    """Attach `view` to the main app."""

    @app.command("view")
    def view_cmd(
        folder: Path = typer.Argument(..., help="Output folder of `animateme generate` (or `animateme demo`)."),
        out: Optional[Path] = typer.Option(None, "--out", "-o", help="Write the page here (default FOLDER/viewer.html)."),
        open_browser: bool = typer.Option(True, "--open/--no-open", help="Open the page in the default browser."),
        rebuild: bool = typer.Option(False, "--rebuild", help="Rebuild the page even if it is up to date."),
    ) -> None:
        """Interactive 3D viewer: orbit / zoom, play / scrub, samples side by side, neutral / apex /
        displacement heat map, textured animations; one self-contained HTML page (works offline)."""
        from ..export.viewer import view_folder

        page = view_folder(folder, out=out, rebuild=rebuild)
        typer.echo(f"viewer: {page}")
        if open_browser:
            import webbrowser

            if not webbrowser.open(page.resolve().as_uri()):
                typer.echo("  (no browser found here: open that file in one)")
