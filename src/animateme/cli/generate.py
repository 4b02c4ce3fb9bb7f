"""CLI commands: `animateme generate` and `animateme demo`. Parsing only; logic in the API."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..threads import THREADS_HELP
from .progress import progress_reporter


def echo_files(files: dict) -> None:
    """Print the written outputs, one line per kind (the first path and how many more)."""
    for kind, paths in files.items():
        shown = paths[0] + (f" (+{len(paths) - 1} more)" if len(paths) > 1 else "")
        typer.echo(f"  {kind:<8} {shown}")


def register(app: typer.Typer) -> None:
    """Attach `generate` and `demo` to the main app."""

    @app.command("generate")
    def generate_cmd(
        neutral: Optional[Path] = typer.Argument(None, help="Neutral mesh (PLY/OBJ) of the model's topology; "
                                                 "omit for a built-in synthetic subject."),
        expression: Optional[str] = typer.Option(None, "--expression", "-e",
                                                 help="Expression name or a weighted mix, e.g. "
                                                      "high_smile=0.8,eyebrow=0.4 (default high_smile)."),
        intensity: str = typer.Option("1.0", "--intensity", "-i",
                                      help="Global intensity in [0, 1], or 'training': per expression the mean "
                                           "extremeness of the model's training performances (a typical "
                                           "performance; 1 = the most extreme one)."),
        frames: Optional[int] = typer.Option(None, "--frames", "-k",
                                             help="Number of frames K (2..1000; default 40, or the timeline's)."),
        progression: str = typer.Option("linear", help="linear | ease-in-out | training (per expression the mean "
                                                       "timing of the model's training performances) | FILE of "
                                                       "values in [0, 1]."),
        vary: float = typer.Option(0.0, "--vary",
                                   help="In [0, 1]: every take adds this much of a random training performance's "
                                        "deviation from its expression's mean, in timing and amplitude, so takes "
                                        "also differ in those as real performances do (0: one signal for all "
                                        "takes; 1: the training performances' full spread; see README)."),
        timeline: Optional[str] = typer.Option(None, "--timeline",
                                               help="Key frames instead of --expression, e.g. \"0:neutral, "
                                                    "15:high_smile=1, 35:high_smile=1, 50:mouth_open=0.8, "
                                                    "70:neutral\" (smooth blends between keys), or a FILE of "
                                                    "them (one per line, or a JSON list)."),
        samples: int = typer.Option(1, "--samples", "-s", help="Number of different animations."),
        seed: int = typer.Option(0, help="Noise seed (same seed -> same result)."),
        sampler: Optional[str] = typer.Option(None, help="ddim (default: 10 steps, deterministic, at temperature 1.5) | "
                                                  "dpm++2m-sde (10 steps, within 5% of the paper's sampler) | "
                                                  "consistent (the paper's DDPM-1000) | dpm++2m | unipc | "
                                                  "independent | shared."),
        steps: Optional[int] = typer.Option(None, help="Network calls of ddim or dpm++2m-sde (default 10), "
                                                       "dpm++2m or unipc (default 20)."),
        branch_step: Optional[int] = typer.Option(None, "--branch-step",
                                                  help="Branch step t_s of consistent noise sampling (default: "
                                                       "T, every frame from the shared initial noise; the "
                                                       "paper's 400 under-expresses with our normalisation; "
                                                       "see README)."),
        preset: Optional[str] = typer.Option(None, "--preset",
                                             help="paper: the paper's sampler, DDPM over all T steps with "
                                                  "consistent noise and t_s = 0.4 T (400 of 1,000); for a "
                                                  "model trained with `train --preset paper`."),
        eta: float = typer.Option(0.0, help="DDIM stochasticity (0 = deterministic)."),
        temperature: Optional[float] = typer.Option(
            None, "--temperature", "-t",
            help="Noise scale in [0, 2] (default: 1.5 with deterministic ddim, else 1). 1 = the learned "
                 "distribution, whose takes vary about half as much as real performances; 1.5 widens them to "
                 "~0.6x their spread, each take ~7% further from a real one; lower = takes closer to the "
                 "average animation; 0 = one deterministic take."),
        anchor: bool = typer.Option(True, "--anchor/--no-anchor",
                                    help="Subtract each take's own output at the neutral signal from its frames, "
                                         "so the animation starts exactly at the neutral (default; closer to "
                                         "real performances, see README)."),
        ckpt: Optional[Path] = typer.Option(None, "--ckpt", help="Checkpoint (default: the shipped model)."),
        subject: Optional[str] = typer.Option(None, help="Use this subject's neutral from --data."),
        data: Optional[Path] = typer.Option(None, help="Prepared dataset (for --subject)."),
        builtin: int = typer.Option(0, help="Which built-in synthetic subject, when no neutral is given."),
        out: Path = typer.Option(Path("out"), "--out", "-o", help="Output folder."),
        mesh_format: str = typer.Option("ply", "--format", help="Per-frame mesh format: ply | obj."),
        no_video: bool = typer.Option(False, "--no-video", help="Skip the rendered previews (MP4, GIF, strip.png)."),
        formats: Optional[str] = typer.Option(None, "--formats",
                                              help="Outputs to write, comma-separated from ply, obj, npz, glb, "
                                                   "mp4, gif, png (strip.png: neutral/mid/apex/heat map); "
                                                   "default ply,npz,glb,mp4,gif,png. metadata.json always."),
        fps: float = typer.Option(24.0, "--fps", help="Frames per second of the GLB, MP4 and GIF (24: Blender's)."),
        quantize: bool = typer.Option(False, "--quantize",
                                      help="Write the GLBs with KHR_mesh_quantization (about half the size)."),
        render_size: int = typer.Option(448, "--render-size", help="Preview size in pixels per sample."),
        device: Optional[str] = typer.Option(None, help="cpu | cuda (default: cuda when present)."),
        texture: Optional[bool] = typer.Option(None, "--texture/--no-texture",
                                               help="Also sample the texture animation and write textured "
                                                    "OBJ+MTL+PNG per frame, GLB and MP4 (default: on when "
                                                    "--texture-ckpt or --neutral-texture is given)."),
        texture_ckpt: Optional[Path] = typer.Option(None, "--texture-ckpt",
                                                    help="Texture model (default: the shipped texture model)."),
        skin: int = typer.Option(0, "--skin", help="Skin seed of the procedural neutral texture."),
        neutral_texture: Optional[Path] = typer.Option(None, "--neutral-texture",
                                                       help="Neutral UV texture image (PNG/JPEG) instead of --skin."),
        texture_branch_step: Optional[int] = typer.Option(None, "--texture-branch-step",
                                                          help="Texture branch step t_s (default 0.8 T: 800 of 1000)."),
        units: str = typer.Option("m", "--units", help="Units of the neutral mesh: m | cm | mm (outputs are "
                                  "in metres)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty --out folder whole "
                                       "(default: refuse it, so no stale files of an earlier run remain)."),
        threads: Optional[int] = typer.Option(None, "--threads", help=THREADS_HELP),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars / lines."),
    ) -> None:
        """Animate a neutral face: per-frame meshes, animation.npz, animation.glb, preview.mp4/.gif
        (and with --texture the textured OBJ/GLB/MP4)."""
        from ..errors import AnimateMeError
        from ..generation import generate
        from ..threads import set_threads

        set_threads(threads)
        from ..generation import check_formats

        if intensity.strip() == "training":
            intensity_arg = "training"
        else:
            try:
                intensity_arg = float(intensity)
            except ValueError:
                raise AnimateMeError(f"--intensity: expected a number in [0, 1] or 'training', found {intensity!r}") from None

        if preset is not None:
            from ..diffusion.settings import sampling_preset

            sampler, steps, branch_step = sampling_preset(preset, sampler, steps, branch_step)
        elif sampler is None:
            from ..diffusion.samplers import DEFAULT_SAMPLER

            sampler = DEFAULT_SAMPLER

        if mesh_format not in ("ply", "obj"):
            raise AnimateMeError(f"--format: expected ply or obj, found {mesh_format!r}")
        if formats is not None:
            kinds = check_formats(formats, "--formats")
        else:
            kinds = (mesh_format, "npz", "glb") + (() if no_video else ("mp4", "gif", "png"))
        with progress_reporter(quiet) as report:
            res = generate(str(neutral) if neutral else None, expression, intensity_arg, frames=frames,
                           progression=progression, timeline=timeline, samples=samples, seed=seed, vary=vary,
                           sampler=sampler,
                           steps=steps, fps=fps, quantize=quantize, render_size=render_size,
                           branch_step=branch_step, eta=eta, temperature=temperature, anchor=anchor,
                           checkpoint=str(ckpt) if ckpt else None,
                           subject=subject, data=str(data) if data else None, builtin_seed=builtin,
                           device=device, out=out, formats=kinds,
                           texture=bool(texture) if texture is not None else bool(texture_ckpt or neutral_texture),
                           texture_checkpoint=str(texture_ckpt) if texture_ckpt else None,
                           neutral_texture=str(neutral_texture) if neutral_texture else skin,
                           texture_branch_step=texture_branch_step, units=units, overwrite=overwrite,
                           progress=report)
        m = res.metadata
        if units != "m":
            typer.echo(f"neutral read in {units}; outputs are in metres")
        if m["alignment"]["aligned"]:
            typer.echo(f"neutral rotated {m['alignment']['rotation_deg']:.1f} deg against the model's template: "
                       "aligned for sampling, the animation rotated back onto it")
        typer.echo(f"{samples} animation(s) of {m['frames']} frames, {m['sampler']} sampler at temperature "
                   f"{m['temperature']:g}, "
                   f"{m['network_calls']} network calls, {m['sampling_seconds']:.1f} s -> {out}")
        echo_files(res.files)

    @app.command("demo")
    def demo_cmd(
        out: Path = typer.Option(Path("demo_out"), "--out", "-o", help="Output folder."),
        samples: int = typer.Option(2, help="Samples per expression."),
        sampler: str = typer.Option("ddim", help="ddim (at temperature 1.5) | dpm++2m-sde | consistent | dpm++2m | "
                                                  "unipc | independent | shared."),
        steps: int = typer.Option(10, help="Steps of ddim / dpm++2m(-sde) / unipc."),
        ckpt: Optional[Path] = typer.Option(None, "--ckpt", help="Checkpoint (default: the shipped model)."),
        device: Optional[str] = typer.Option(None, help="cpu | cuda."),
        texture: bool = typer.Option(True, "--texture/--no-texture", help="Add the textured animation."),
        texture_ckpt: Optional[Path] = typer.Option(None, "--texture-ckpt",
                                                    help="Texture model (default: the shipped texture model)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty --out folder whole."),
        threads: Optional[int] = typer.Option(None, "--threads", help=THREADS_HELP),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars / lines."),
    ) -> None:
        """Generate a handful of expressions on built-in synthetic faces with the shipped model
        (and one textured animation with the shipped texture model)."""
        from ..demo import run_demo
        from ..diffusion.samplers import FEW_STEP_SAMPLERS
        from ..threads import set_threads

        set_threads(threads)

        typer.echo(f"animateme demo: shipped model, {sampler}{'-' + str(steps) if sampler in FEW_STEP_SAMPLERS else ''} "
                   f"sampler with consistent noise, {samples} samples per expression")
        with progress_reporter(quiet) as report:
            summary = run_demo(out, samples=samples, sampler=sampler, steps=steps,
                               checkpoint=str(ckpt) if ckpt else None, device=device, texture=texture,
                               texture_checkpoint=str(texture_ckpt) if texture_ckpt else None, overwrite=overwrite,
                               progress=report)
        typer.echo(f"done in {summary['seconds']:.1f} s. Open {summary['index']} to see the previews.")
