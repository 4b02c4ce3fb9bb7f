"""CLI command `animateme train` (and `animateme export-model`). Parses arguments and calls the API."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def _flag(flag: str, help: str):
    """An optional flag whose absence leaves the run's config value (None: not given)."""
    return typer.Option(None, flag, help=help)


def register(app: typer.Typer) -> None:
    """Attach this module's commands to the main app."""

    @app.command("train")
    def train_cmd(
        data: Path = typer.Option(..., "--data", help="Prepared dataset (.npz from `animateme data prepare`)."),
        out: Path = typer.Option(..., "--out", help="Run folder (checkpoint.pt, metrics.csv, config.json)."),
        config: Optional[Path] = typer.Option(None, "--config", help="TOML file: TrainConfig keys, [model] and [schedule] tables."),
        steps: Optional[int] = typer.Option(None, "--steps", help="Optimisation steps."),
        batch_size: Optional[int] = typer.Option(None, "--batch-size", help="Frames per step (global)."),
        lr: Optional[float] = typer.Option(None, "--lr", help="Initial learning rate."),
        lr_final: Optional[float] = typer.Option(None, "--lr-final", help="Final learning rate."),
        resume: bool = typer.Option(False, "--resume", help="Continue from OUT/checkpoint.pt (with OUT/config.json "
                                    "unless --config is given; flags override)."),
        device: Optional[str] = typer.Option(None, "--device", help="cpu, cuda, cuda:1 (default: cuda if present)."),
        scaling: Optional[str] = typer.Option(None, "--scaling", help="Expression-signal scaling: global|local."),
        normalisation: Optional[str] = typer.Option(
            None, "--normalisation", help="The deformation scale, saved with the model: global (unit variance, "
                                          "the default) | per_vertex | face (the face's size, the paper's)."),
        signal_prior: Optional[bool] = typer.Option(
            None, "--signal-prior/--no-signal-prior",
            help="Diffuse around each class's average motion per unit of signal (the training "
                 "frames' least-squares fit, saved with the model), on the residual at unit scale "
                 "(off by default)."),
        preset: Optional[str] = typer.Option(
            None, "--preset", help="paper: the paper's network (--architecture scn, no identity inputs, a learned "
                                   "128-d timestep embedding) and face-scale deformations; sample it with "
                                   "`generate --preset paper`. fast: a narrower decoder (1.13x the training "
                                   "throughput, ~2% higher held-out loss at equal steps). --config and flags "
                                   "override either."),
        architecture: Optional[str] = typer.Option(
            None, "--architecture", help="unet (multi-resolution spiral U-Net, the default) | scn (the paper's "
                                         "full-resolution network)."),
        seed: Optional[int] = typer.Option(None, "--seed"),
        checkpoint_every: Optional[int] = typer.Option(None, "--checkpoint-every"),
        log_every: Optional[int] = typer.Option(None, "--log-every"),
        eval_every: Optional[int] = typer.Option(None, "--eval-every", help="Held-out loss every N steps (0 = off)."),
        threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads, >= 1; 0 = all cores, "
                                              "re-measuring 1 vs all every 1,000 steps (the default)."),
        time_embedding: Optional[str] = typer.Option(None, "--time-embedding", help="luo|sinusoidal|learned."),
        identity_encoder: Optional[bool] = typer.Option(None, "--identity-encoder/--no-identity-encoder"),
        identity_swap: Optional[float] = _flag(
            "--identity-swap", "Probability of pairing a training frame's deformation with another "
                               "training subject's neutral (decouples identity and motion)."),
        identity_dropout: Optional[float] = _flag(
            "--identity-dropout", "Probability of conditioning a training frame on the mean face "
                                  "instead of its own (with --identity-encoder)."),
        intensity_augment: Optional[float] = _flag(
            "--intensity-augment", "Sigma of a log-normal factor scaling a training frame's deformation "
                                   "and its signal together, so every performance is also seen at "
                                   "other intensities (0 = off, the default)."),
        style_mix: Optional[float] = _flag(
            "--style-mix", "Probability that a training frame is a region-wise blend of two "
                           "performances of its class (a smooth random cut across the face; "
                           "0 = off, the default)."),
        signal_jitter: Optional[float] = _flag(
            "--signal-jitter", "Sigma of a log-normal factor scaling a training frame's expression "
                               "signal alone (conditioning augmentation: wider takes, looser "
                               "intensity control; 0 = off, the default)."),
        min_snr: Optional[float] = _flag(
            "--min-snr", "Min-SNR-gamma loss weighting: each frame's loss weighted by "
                         "min(SNR, GAMMA) / SNR, so nearly clean steps weigh less (0 = off, the "
                         "default; 5 is the paper's value)."),
        prediction: Optional[str] = _flag(
            "--prediction", "What the network predicts, saved with the model: eps (the noise, "
                            "the default) | v (v-prediction, trained on the v MSE)."),
        style_dim: Optional[int] = _flag(
            "--style-dim", "Size of a learned style code per training performance (an auto-decoder "
                           "latent beside the signal; each take draws one from the codes' Gaussian; "
                           "0 = none, the default). Saved with the model."),
        weight_decay: Optional[float] = typer.Option(None, "--weight-decay", help="Decoupled (AdamW) weight decay."),
        compile_: Optional[str] = typer.Option(
            None, "--compile", help="auto (the default: eager, measured faster) | on | off: train "
                                    "through torch.compile after a one-off compilation."),
        export: Optional[Path] = typer.Option(None, "--export", help="Also write a shipped model here at the end."),
        quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    ) -> None:
        """Train the denoiser (frame-wise DDPM). Under torchrun it runs data-parallel."""
        from ..train import TrainConfig, train

        if threads is not None and threads != 0:  # 0: TrainConfig's auto-tuned thread count
            from ..threads import check_threads

            check_threads(threads)
        over = dict(steps=steps, batch_size=batch_size, lr=lr, lr_final=lr_final, device=device,
                    scaling=scaling, normalisation=normalisation, signal_prior=signal_prior, seed=seed,
                    checkpoint_every=checkpoint_every, log_every=log_every, eval_every=eval_every,
                    threads=threads, identity_swap=identity_swap,
                    identity_dropout=identity_dropout, intensity_augment=intensity_augment, style_mix=style_mix, signal_jitter=signal_jitter, min_snr=min_snr,
                    weight_decay=weight_decay, compile=compile_)
        model = {k: v for k, v in dict(time_embedding=time_embedding, identity_encoder=identity_encoder,
                                       architecture=architecture, prediction=prediction,
                                       style_dim=style_dim).items()
                 if v is not None}
        if model:
            over["model"] = model
        cfg = TrainConfig.for_run(out, preset=preset, config=config, overrides=over, resume=resume)
        import os

        from ..train import TrainingInterrupted
        from ..utils import check_output_location

        if export is not None:  # before training (the flag's name in the message)
            check_output_location(export, "--export", folder=False)
        try:
            ckpt = train(data, out, cfg, resume=resume, progress=not quiet, export=export)
        except TrainingInterrupted:
            raise typer.Exit(130)
        if int(os.environ.get("RANK", "0")) != 0:
            return
        if export is not None:
            typer.echo(f"exported {export}")
        typer.echo(str(ckpt))

    @app.command("export-model")
    def export_cmd(
        checkpoint: Path = typer.Argument(..., help="Training checkpoint (checkpoint.pt)."),
        out: Path = typer.Argument(..., help="Shipped model file to write (.pt)."),
    ) -> None:
        """Write a shipped model (EMA weights, config, normalisation, template) from a checkpoint."""
        from ..checkpoint import export_model
        from ..utils import check_output_location

        check_output_location(out, "OUT", folder=False)
        p = export_model(checkpoint, out)
        typer.echo(f"{p} ({p.stat().st_size / 1e6:.1f} MB)")
