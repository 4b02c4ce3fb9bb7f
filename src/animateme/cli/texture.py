"""CLI commands of the textured extension: `animateme synth-texture`, `animateme train-texture`,
`animateme generate-texture`. Parsing only; the logic is in :mod:`animateme.texture`."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..threads import THREADS_HELP
from .generate import echo_files
from .progress import progress_reporter


def register(app: typer.Typer) -> None:
    """Attach the texture commands to the main app."""

    @app.command("synth-texture")
    def synth_texture_cmd(
        data: Path = typer.Argument(..., help="CoMA-layout dataset root (e.g. from `animateme data synth`)."),
        size: int = typer.Option(128, "--size", help="Texture size in pixels (128; 256 an option)."),
        seed: int = typer.Option(0, "--seed", help="Appearance seed (skin tones etc. per subject)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Rewrite existing textures."),
    ) -> None:
        """Add procedural textures (a PNG beside every frame's PLY) to a synthetic dataset."""
        from ..texture.synth import synthesize_texture_dataset

        meta = synthesize_texture_dataset(data, size=size, seed=seed, overwrite=overwrite)
        typer.echo(f"{meta['files_written']} textures ({size}x{size}, {len(meta['subjects'])} subjects, "
                   f"uv {meta['uv_method']}) in {meta['time_s']:.1f} s -> {data}")

    @app.command("train-texture")
    def train_texture_cmd(
        data: Path = typer.Option(..., "--data", help="CoMA-layout dataset root with a texture per frame."),
        out: Path = typer.Option(..., "--out", help="Run folder (autoencoder.pt, texture.pt, train_log.json)."),
        config: Optional[Path] = typer.Option(None, "--config",
                                              help="TOML file of TextureTrainConfig keys (flags override)."),
        steps: Optional[int] = typer.Option(None, "--steps", help="LDM steps (and autoencoder steps unless --ae-steps)."),
        ae_steps: Optional[int] = typer.Option(None, "--ae-steps", help="Autoencoder steps."),
        stage: str = typer.Option("all", "--stage", help="all | ae | ldm (ldm reuses OUT/autoencoder.pt)."),
        size: Optional[int] = typer.Option(None, "--size", help="Texture size (default 128; 256 an option)."),
        frames: Optional[int] = typer.Option(None, "--frames", help="Frames per prepared animation K (default 40)."),
        batch_size: Optional[int] = typer.Option(None, "--batch-size", help="LDM frames per step."),
        lr: Optional[float] = typer.Option(None, "--lr", help="LDM learning rate."),
        textures: Optional[Path] = typer.Option(None, "--textures",
                                                help="Texture root <subject>/<expression>/ (default: beside the PLYs)."),
        test_subjects: Optional[str] = typer.Option(None, "--test-subjects", help="Comma-separated held-out subjects."),
        residual: Optional[bool] = typer.Option(None, "--residual/--no-residual",
                                                help="Diffuse latent residuals z_k - z_0 (default) or latents z_k."),
        checkpoint_every: Optional[int] = typer.Option(None, "--checkpoint-every",
                                                       help="Save the training state every N steps (ae_state.pt; "
                                                       "ldm_state.pt + texture.pt)."),
        resume: bool = typer.Option(False, "--resume", help="Continue an interrupted run: the autoencoder "
                                    "from OUT/ae_state.pt, or reuse OUT/autoencoder.pt and continue the LDM from "
                                    "OUT/ldm_state.pt (same settings)."),
        device: Optional[str] = typer.Option(None, "--device", help="cpu | cuda (default: cuda when present)."),
        threads: Optional[int] = typer.Option(None, "--threads", help=THREADS_HELP),
        seed: Optional[int] = typer.Option(None, "--seed"),
        quiet: bool = typer.Option(False, "--quiet", help="No progress lines."),
    ) -> None:
        """Train the texture model: the autoencoder on all textures, then the LDM one frame at a time."""
        from ..texture.train import TextureTrainConfig, train_texture
        from ..threads import set_threads

        set_threads(threads)
        kw = dict(size=size, frames=frames, residual=residual, device=device, seed=seed,
                  test_subjects=test_subjects, checkpoint_every=checkpoint_every, ldm_batch=batch_size,
                  ldm_lr=lr)
        if steps is not None:
            kw["ldm_steps"] = steps
            kw["ae_steps"] = steps
        if ae_steps is not None:
            kw["ae_steps"] = ae_steps
        kw = {k: v for k, v in kw.items() if v is not None}
        cfg = TextureTrainConfig.from_toml(config, kw) if config else TextureTrainConfig(**kw)

        def progress(name, i, n, row):
            if not quiet:
                loss = row.get("loss", row.get("l1"))
                typer.echo(f"[{name}] {i}/{n} loss {loss:.4f} ({row['time_s']:.0f} s)")

        from ..training import TrainingInterrupted

        try:
            s = train_texture(data, out, cfg, stage=stage, texture_root=textures, progress=progress, resume=resume)
        except TrainingInterrupted as stop:
            typer.echo(f"interrupted at step {stop.step}; saved {stop.checkpoint} (continue with --resume)", err=True)
            raise typer.Exit(130)
        typer.echo(f"trained on {s['data']['train']} animations ({s['data']['test']} held out) in "
                   f"{s['total_s']:.0f} s -> {s.get('checkpoint') or s.get('autoencoder')}")

    @app.command("export-texture")
    def export_texture_cmd(
        checkpoint: Path = typer.Argument(..., help="Texture checkpoint (OUT/texture.pt of train-texture)."),
        out: Path = typer.Argument(..., help="Texture model file to write (.pt)."),
        full: bool = typer.Option(False, "--float32", help="Keep float32 weights (default: float16, half the size)."),
    ) -> None:
        """Write a texture model for shipping (float16 weights; loaded back as float32)."""
        from ..texture.ldm import export_texture_model

        p = export_texture_model(checkpoint, out, half=not full)
        typer.echo(f"{p} ({p.stat().st_size / 1e6:.1f} MB)")

    @app.command("generate-texture")
    def generate_texture_cmd(
        ckpt: Optional[Path] = typer.Option(None, "--ckpt", help="Texture checkpoint (OUT/texture.pt of "
                                            "train-texture; default: the shipped texture model)."),
        animation: Optional[Path] = typer.Option(None, "--animation",
                                                 help="animation.npz of `animateme generate` (default: generate one)."),
        neutral_texture: Optional[Path] = typer.Option(None, "--neutral-texture",
                                                       help="Neutral texture image (default: procedural)."),
        skin: int = typer.Option(0, "--skin", help="Skin seed of the procedural neutral texture."),
        expression: str = typer.Option("high_smile", "--expression", "-e", help="When generating the geometry."),
        intensity: float = typer.Option(1.0, "--intensity", "-i"),
        frames: int = typer.Option(40, "--frames", "-k"),
        geometry_ckpt: Optional[Path] = typer.Option(None, "--geometry-ckpt", help="Geometry model (default: shipped)."),
        sampler: str = typer.Option("consistent", help="consistent | ddim | dpm++2m | dpm++2m-sde | unipc | "
                                                        "independent | shared."),
        steps: Optional[int] = typer.Option(None, help="Network calls of ddim / dpm++2m(-sde) / unipc."),
        branch_step: Optional[int] = typer.Option(None, help="Texture branch step t_s of consistent noise sampling "
                                                             "(default 0.8 T: 800 of the shipped model's 1000)."),
        geometry_branch_step: Optional[int] = typer.Option(
            None, help="Geometry branch step (when generating it; default: the model's T, see animateme.generation.DEFAULT_BRANCH_STEP)."),
        seed: int = typer.Option(0, help="Noise seed."),
        anchor: bool = typer.Option(True, "--anchor/--no-anchor",
                                    help="The neutral anchor: every frame is the neutral texture plus its change "
                                         "from the take's own neutral frame (default; see README)."),
        out: Path = typer.Option(Path("out_textured"), "--out", "-o"),
        size: int = typer.Option(256, "--render-size", help="Preview video size."),
        no_video: bool = typer.Option(False, "--no-video"),
        device: Optional[str] = typer.Option(None, help="cpu | cuda."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty --out folder whole."),
        threads: Optional[int] = typer.Option(None, "--threads", help=THREADS_HELP),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars / lines."),
    ) -> None:
        """Textures for a geometry animation: textured OBJ+MTL+PNG per frame, GLB, MP4."""
        from ..generation import texture_animation
        from ..threads import set_threads

        set_threads(threads)
        formats = ["obj", "glb", "png"] + ([] if no_video else ["mp4"])
        with progress_reporter(quiet) as report:
            res = texture_animation(animation, neutral_texture=str(neutral_texture) if neutral_texture else skin,
                                    checkpoint=ckpt, geometry_checkpoint=geometry_ckpt, expression=expression,
                                    intensity=intensity, frames=frames, geometry_branch_step=geometry_branch_step,
                                    sampler=sampler, steps=steps, branch_step=branch_step, seed=seed, device=device,
                                    out=out, formats=formats, render_size=size, overwrite=overwrite, progress=report,
                                    anchor=anchor)
        m = res.metadata
        typer.echo(f"{m['samples']} textured animation(s) of {m['frames']} frames ({m['texture_size']}px), "
                   f"{m['sampler']} sampler, {m['network_calls']} network calls, {m['sampling_seconds']:.1f} s -> {out}")
        echo_files(res.files)
