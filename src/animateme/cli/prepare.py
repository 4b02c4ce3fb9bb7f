"""CLI command `animateme data prepare` (registered onto the `data` sub-app by cli/data.py): parses the
flags, calls :func:`animateme.data.prepare.prepare_folder` and prints its summary."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..errors import AnimateMeError


def register_data(data_app: typer.Typer) -> None:
    """Attach `prepare` to the `data` sub-app."""

    @data_app.command("prepare")
    def prepare(
        data_root: Path = typer.Argument(..., help="CoMA-layout dataset directory "
                                                   "(subject/expression/*.ply)."),
        out: Path = typer.Option(Path("prepared.npz"), "--out", "-o",
                                 help="Output .npz (config + stats also written to <out>.json)."),
        frames: int = typer.Option(40, "--frames", help="Frames K per prepared animation."),
        align: bool = typer.Option(True, "--align/--no-align",
                                   help="Rigidly align each frame to the neutral (default on)."),
        test_subjects: Optional[str] = typer.Option(
            None, "--test-subjects", help="Comma-separated held-out subject names."),
        test_fraction: Optional[float] = typer.Option(
            None, "--test-fraction", help="Fraction of subjects held out (default 0.25)."),
        seed: int = typer.Option(0, "--seed", help="Seed of the random subject split."),
        units: str = typer.Option("m", "--units", help="Units of the source meshes (m, mm...)."),
        spiral_length: int = typer.Option(9, "--spiral-length", help="Spiral length."),
        smoothing_sigma: float = typer.Option(
            2.0, "--smoothing-sigma", help="Gaussian smoothing (frames) of the magnitude curve."),
        on_degenerate: str = typer.Option(
            "skip", "--on-degenerate", help="'skip' (warn) or 'error' for sequences without a "
                                            "neutral->apex rise."),
        resample: str = typer.Option("distinct", "--resample",
                                     help="'distinct' (the paper's: keep the most distinct frames / insert where "
                                          "frames differ most) or 'linear' (K frames evenly spaced in time)."),
        neutral_hold: float = typer.Option(0.05, "--neutral-hold",
                                           help="The neutral is the mean of the leading frames with progression "
                                                "below this (0 = frame 0 alone)."),
        extremeness: str = typer.Option("vertices", "--extremeness",
                                        help="'vertices' (apex mean displacement over every vertex) or "
                                             "'landmarks' (over --landmarks, the paper's)."),
        landmarks: Optional[str] = typer.Option(None, "--landmarks",
                                                help="Landmark vertex indices for --extremeness landmarks: .npy, "
                                                     ".txt, a JSON with 'landmarks' or a comma list (default: "
                                                     "DATA_ROOT/meta.json, which `data synth` writes)."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars / lines."),
    ) -> None:
        """Align, cut neutral->apex, resample to K frames, label and split a 4D dataset."""
        from rich.console import Console
        from rich.table import Table

        from ..data.prepare import PrepareConfig

        if test_subjects is not None and test_fraction is not None:
            raise AnimateMeError("--test-subjects/--test-fraction: expected one of them, found both")
        names = None
        if test_subjects is not None:
            names = [s.strip() for s in test_subjects.split(",") if s.strip()]
        lm = None
        if landmarks is not None and extremeness != "landmarks":
            raise AnimateMeError(f"--landmarks: expected only with --extremeness landmarks, found --extremeness "
                                 f"{extremeness}")
        if extremeness == "landmarks":
            from ..data.landmarks import dataset_landmarks

            lm = dataset_landmarks(data_root, landmarks)
        config = PrepareConfig(
            frames=frames, align=align, test_subjects=names,
            test_fraction=0.25 if test_fraction is None else test_fraction, seed=seed,
            units=units, spiral_length=spiral_length, smoothing_sigma=smoothing_sigma,
            on_degenerate=on_degenerate, resample=resample, neutral_hold=neutral_hold,
            extremeness=extremeness, landmarks=lm)
        from ..utils import check_number, check_output_location

        check_output_location(out, "--out", folder=False)
        check_number(smoothing_sigma, "--smoothing-sigma", 0.0, 1000.0)
        if test_fraction is not None:
            check_number(test_fraction, "--test-fraction", 0.0, 1.0)
        from ..data.prepare import prepare_folder
        from .progress import progress_reporter

        console = Console()
        with progress_reporter(quiet) as report:
            res = prepare_folder(data_root, out, config, progress=report, warn=False)  # skipped ones listed below
        ds = res.dataset
        st = ds.stats
        rig = st["rigid"]
        table = Table(title=f"prepared {out}", show_header=False, box=None)
        table.add_row("animations", f"{ds.num_animations} ({st['train_animations']} train / "
                                    f"{st['test_animations']} test), {ds.num_frames} frames, "
                                    f"{ds.num_vertices} vertices, {ds.num_classes} expressions")
        table.add_row("train subjects", f"{len(st['train_subjects'])}: "
                                        f"{', '.join(st['train_subjects'])}")
        table.add_row("test subjects", f"{len(st['test_subjects'])}: "
                                       f"{', '.join(st['test_subjects'])}")
        if rig["aligned"]:
            table.add_row("rigid motion removed",
                          f"rotation mean {rig['rotation_deg_mean']:.3f} deg, max "
                          f"{rig['rotation_deg_max']:.3f} deg; translation mean "
                          f"{rig['translation_mm_mean']:.3f} mm, max "
                          f"{rig['translation_mm_max']:.3f} mm")
        else:
            table.add_row("rigid motion removed", "none (--no-align)")
        table.add_row("apex frame", f"min {st['apex_frame']['min']}, mean "
                                    f"{st['apex_frame']['mean']:.1f}, max "
                                    f"{st['apex_frame']['max']} (source length mean "
                                    f"{st['source_frames']['mean']:.1f})")
        table.add_row("template levels", " -> ".join(str(n) for n in st["template"]["levels"]))
        table.add_row("time", f"{res.total_s:.2f} s (read {res.read_s:.2f} s, prepare {res.prepare_s:.2f} s, "
                              f"save {res.save_s:.2f} s)")
        console.print(table)
        for s in st["skipped"]:
            console.print(f"[yellow]warning:[/yellow] skipped {s['reason']}", highlight=False)
        for g in st.get("frame_gaps", []):
            console.print(f"[yellow]warning:[/yellow] {g['reason']}", highlight=False)
