"""CLI commands: ``animateme data synth | preview | prepare``. Parses arguments and calls the
Python API; no logic here."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

data_app = typer.Typer(name="data", help="Synthetic 4D face data, previews and preprocessing.",
                       no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)


@data_app.command("synth")
def synth(
    out: Path = typer.Option(..., "--out", "-o", help="Output directory (CoMA layout)."),
    subjects: int = typer.Option(12, "--subjects", help="Number of subjects."),
    seed: int = typer.Option(0, "--seed", help="Random seed (identities, timing, noise)."),
    vertices: int = typer.Option(5000, "--vertices", help="Approximate vertices of the face mesh."),
    head_motion: bool = typer.Option(True, "--head-motion/--no-head-motion",
                                     help="Slight rigid head motion (removed by `prepare`)."),
    expressions: Optional[str] = typer.Option(None, "--expressions",
                                              help="Comma-separated subset of the 12 expressions."),
    frames: Optional[int] = typer.Option(None, "--frames", help="Fixed frames per sequence "
                                                                "(default: 60-140, varying)."),
    noise_mm: float = typer.Option(0.1, "--noise-mm", help="Vertex noise (mm, std)."),
    variation: str = typer.Option("varied", "--variation",
                                  help="Performance variation: 'varied' (default; every subject performs each "
                                       "expression their own way) or 'easy' (the first rounds' near-uniform set)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar / lines."),
) -> None:
    """Write a synthetic CoMA-like dataset: <out>/<subject>/<expression>/<expression>.NNNNNN.ply."""
    from rich.console import Console

    from ..data.synthetic import synthesize_dataset
    from .progress import progress_reporter

    exprs = [e.strip() for e in expressions.split(",") if e.strip()] if expressions else None
    console = Console()
    with progress_reporter(quiet) as report:
        def progress(i, n, name):
            report("synthesising sequences", i, n)

        meta = synthesize_dataset(out, subjects=subjects, seed=seed, vertices=vertices,
                                  head_motion=head_motion, expressions=exprs, frames=frames,
                                  noise_mm=noise_mm, progress=progress, variation=variation)
    console.print(f"wrote {meta['files']} frames of {len(meta['sequences'])} sequences "
                  f"({len(meta['subjects'])} subjects x {len(meta['expressions'])} expressions, "
                  f"{meta['vertices']} vertices) to {out} in {meta['time_s']:.1f} s")


@data_app.command("preview")
def preview(
    data_root: Path = typer.Argument(..., help="CoMA-layout dataset directory."),
    out: Path = typer.Option(Path("sheet.png"), "--out", "-o", help="Output PNG."),
    subject: Optional[str] = typer.Option(None, "--subject", help="Subject name (default: first)."),
    units: str = typer.Option("m", "--units", help="Units of the meshes (m, cm, mm)."),
    size: int = typer.Option(320, "--size", help="Pixels per face render."),
) -> None:
    """Contact sheet: one subject's neutral and the apex of every expression."""
    from ..data.preview import contact_sheet_from_dir

    path = contact_sheet_from_dir(data_root, out, subject=subject, units=units, size=size)
    typer.echo(f"wrote {path}")


def register(app: typer.Typer) -> None:
    """Attach the ``data`` sub-app (synth, preview, prepare) to the main app."""
    from . import prepare as _prepare

    if getattr(_prepare, "register_data", None) is not None and not getattr(data_app, "_am_prep", False):
        _prepare.register_data(data_app)
        data_app._am_prep = True
    app.add_typer(data_app, name="data")
