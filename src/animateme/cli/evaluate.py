"""CLI commands: `animateme evaluate` and `animateme baseline train`. Parses arguments and calls
the Python API (:mod:`animateme.evaluate`); no logic here."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from ..errors import AnimateMeError
from ..threads import THREADS_HELP
from .progress import progress_reporter


def _landmarks_arg(text: Optional[str]):
    """--landmarks -> int64 [L] (:func:`animateme.data.landmarks.read_landmarks`), or None."""
    from ..data.landmarks import read_landmarks

    return None if text is None else read_landmarks(text)


def _set_threads(threads: Optional[int]) -> None:
    from ..threads import set_threads

    set_threads(threads)


def register(app: typer.Typer) -> None:
    """Attach `evaluate` and the `baseline` sub-app to the main app."""
    baseline_app = typer.Typer(help="Train the comparison baselines (lstm, mo3dgan, mean).", no_args_is_help=True)
    app.add_typer(baseline_app, name="baseline")

    @baseline_app.command("train")
    def baseline_train(
        kind: str = typer.Argument(..., help="lstm | mo3dgan | mean"),
        data: Path = typer.Option(..., "--data", help="Prepared dataset (.npz from `animateme data prepare`)."),
        out: Path = typer.Option(..., "--out", help="Output folder (baseline.pt + baseline.json)."),
        steps: Optional[int] = typer.Option(None, "--steps", help="Optimiser steps per training stage (default 3000)."),
        seed: int = typer.Option(0, "--seed"),
        device: Optional[str] = typer.Option(None, "--device", help="cpu | cuda (default: cuda if present)."),
        threads: Optional[int] = typer.Option(None, "--threads", help=THREADS_HELP),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars / lines."),
        landmarks: Optional[str] = typer.Option(None, "--landmarks",
                                                help="mo3dgan: landmark vertex indices: .npy, .txt, a JSON with 'landmarks' (the synthetic meta.json) or a comma list."),
        checkpoint_every: int = typer.Option(0, "--checkpoint-every",
                                             help="lstm / mo3dgan: save the training state (--out/baseline_state.pt) every N "
                                                  "steps (0: only on Ctrl-C)."),
        resume: bool = typer.Option(False, "--resume", help="Continue an interrupted lstm / mo3dgan run in --out."),
    ) -> None:
        """Train a baseline on the prepared data's training split."""
        from rich.console import Console

        from ..evaluate.baselines import KINDS, train_baseline
        from ..evaluate.data import load_eval_data

        _set_threads(threads)
        kind = kind.lower()
        if kind not in KINDS:
            raise AnimateMeError(f"baseline kind: expected one of {', '.join(KINDS)}, found {kind!r}")
        if steps is not None and steps < 0:
            raise AnimateMeError(f"--steps: expected >= 0, found {steps}")
        from ..utils import check_output_location, resolve_device

        resolve_device(device)
        check_output_location(out, "--out", folder=True)
        kwargs = {}
        if landmarks is not None:
            if kind != "mo3dgan":
                raise AnimateMeError(f"--landmarks: expected only with mo3dgan, found with {kind}")
            kwargs["landmarks"] = _landmarks_arg(landmarks)
        ds = load_eval_data(data)
        from ..training import TrainingInterrupted

        try:
            with progress_reporter(quiet) as progress:
                path = train_baseline(kind, ds, out, steps=steps, seed=seed, device=device,
                                      progress=lambda st, i, t: progress(f"{kind}/{st}", i, t),
                                      checkpoint_every=checkpoint_every, resume=resume, **kwargs)
        except TrainingInterrupted as stop:
            print(f"interrupted at step {stop.step}; saved {stop.checkpoint} (continue with --resume)", file=sys.stderr)
            raise typer.Exit(130)
        Console().print(f"wrote {path}")

    @app.command("evaluate")
    def evaluate_cmd(
        data: Path = typer.Option(..., "--data", help="Prepared dataset (.npz)."),
        out: Path = typer.Option(Path("report"), "--out", help="Report folder."),
        ckpt: Optional[Path] = typer.Option(None, "--ckpt", help="AnimateMe checkpoint (global scaling)."),
        local_ckpt: Optional[Path] = typer.Option(None, "--local-ckpt",
                                                  help="Checkpoint trained with --scaling local (Ours-Local)."),
        methods: str = typer.Option("ours-extreme,ours-varying,ours-local,lstm,mo3dgan,mean", "--methods",
                                    help="Comma list of methods."),
        baseline_ckpt: Optional[str] = typer.Option(None, "--baseline-ckpt", help="KIND=PATH[,KIND=PATH] (lstm, mo3dgan, mean)."),
        samples: int = typer.Option(50, "--samples", help="Animations per test subject & expression (stochastic methods)."),
        sampler: str = typer.Option("dpm++2m-sde", "--sampler",
                                     help="dpm++2m-sde (default, 10 steps) | consistent (the paper's DDPM-1000) | "
                                          "ddim | dpm++2m | unipc | independent | shared."),
        steps: Optional[int] = typer.Option(None, "--steps", help="Network calls of ddim / dpm++2m(-sde) / unipc."),
        temperature: float = typer.Option(1.0, "--temperature",
                                          help="Sampling temperature of the Ours rows (1 = the learned distribution)."),
        extra_temperatures: Optional[str] = typer.Option(None, "--extra-temperatures",
                                                         help="Comma list: more Ours-Varying rows at these "
                                                              "temperatures, e.g. 0.5,0 (diversity vs specificity)."),
        branch_step: Optional[int] = typer.Option(None, "--branch-step",
                                                  help="Branch step t_s of the Ours rows (default: T, as generate)."),
        anchor: bool = typer.Option(True, "--anchor/--no-anchor",
                                    help="The Ours rows' neutral anchor, as generate's (default on)."),
        vary: float = typer.Option(1.0, "--vary",
                                   help="Spread of the ours-varied row's takes in [0, 1], as generate --vary "
                                        "(default 1: the training performances' own timing and amplitude)."),
        training_gap: bool = typer.Option(True, "--training-gap/--no-training-gap",
                                          help="Also score the Ours rows and mean interpolation on training subjects "
                                               "(the held-out / training gap)."),
        noise_floor: Optional[float] = typer.Option(None, "--noise-floor",
                                                    help="The data's noise floor in mm (benchmarks/bench_noise_floor.py), "
                                                         "shown beside the intervals."),
        seed: int = typer.Option(0, "--seed"),
        classifier: Optional[Path] = typer.Option(None, "--classifier", help="Reuse a saved classifier.pt."),
        classifier_steps: int = typer.Option(1500, "--classifier-steps"),
        pca_dim: int = typer.Option(64, "--pca-dim", help="Classifier PCA dimension."),
        train_baselines: bool = typer.Option(False, "--train-baselines/--no-train-baselines",
                                             help="Train missing lstm/mo3dgan baselines into OUT/baselines."),
        baseline_steps: Optional[int] = typer.Option(None, "--baseline-steps", help="Steps per stage for --train-baselines."),
        max_items: Optional[int] = typer.Option(None, "--max-items", help="Only N test animations, spread over expressions and subjects (quick runs)."),
        device: Optional[str] = typer.Option(None, "--device"),
        threads: Optional[int] = typer.Option(None, "--threads", help=THREADS_HELP),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars / lines."),
        landmarks: Optional[str] = typer.Option(None, "--landmarks",
                                                help="Landmarks for a MO3DGAN trained by --train-baselines (as in `baseline train`)."),
        texture_ckpt: Optional[str] = typer.Option(None, "--texture-ckpt",
                                                   help="Also evaluate this texture model (PATH, or 'shipped'): "
                                                        "the report's 'Textured faces' section."),
        texture_data: Optional[Path] = typer.Option(None, "--texture-data",
                                                    help="CoMA-layout folder with textures (e.g. data/synth after "
                                                         "`animateme synth-texture`), for --texture-ckpt."),
        texture_samples: int = typer.Option(1, "--texture-samples", help="Texture animations per held-out item."),
        texture_sampler: str = typer.Option("ddim", "--texture-sampler",
                                            help="Texture sampler: ddim (consistent noise, fast) | consistent | ..."),
        texture_steps: int = typer.Option(25, "--texture-steps", help="DDIM steps of the texture sampler."),
    ) -> None:
        """Evaluate AnimateMe and the baselines: accuracy, specificity, diversity, smoothness, FD, time
        (and with --texture-ckpt the texture model: PSNR, flicker)."""
        from rich.console import Console
        from rich.table import Table

        from ..evaluate.classifier import ClassifierConfig
        from ..evaluate.data import load_eval_data
        from ..evaluate.pipeline import evaluate
        from ..evaluate.report import fmt_num

        _set_threads(threads)
        try:
            taus = [float(t) for t in (extra_temperatures or "").split(",") if t.strip()]
        except ValueError:
            raise AnimateMeError(f"--extra-temperatures: expected a comma list of numbers, found {extra_temperatures!r}") from None
        from ..diffusion.settings import check_temperature

        from ..utils import check_number

        check_number(vary, "--vary", 0.0, 1.0)
        for tau in [temperature, *taus]:  # before the (slow) classifier and generation
            check_temperature(tau, "--temperature" if tau == temperature else "--extra-temperatures")
        lm = _landmarks_arg(landmarks)
        if classifier_steps < 0 or pca_dim < 1:
            raise AnimateMeError("--classifier-steps / --pca-dim: expected >= 0 / >= 1, found "
                                 f"{classifier_steps} / {pca_dim}")
        if baseline_steps is not None and baseline_steps < 0:
            raise AnimateMeError(f"--baseline-steps: expected >= 0, found {baseline_steps}")
        if texture_steps < 1:
            raise AnimateMeError(f"--texture-steps: expected >= 1, found {texture_steps}")
        ds = load_eval_data(data)
        with progress_reporter(quiet) as progress:
            res = evaluate(ds, out, ckpt=ckpt, local_ckpt=local_ckpt, methods=methods, baseline_ckpts=baseline_ckpt,
                           samples=samples, sampler=sampler, steps=steps, seed=seed, classifier=classifier,
                           classifier_config=ClassifierConfig(pca_dim=pca_dim, steps=classifier_steps, seed=seed),
                           train_baselines=train_baselines, baseline_steps=baseline_steps, max_items=max_items,
                           device=device, landmarks=lm, progress=progress,
                           texture_ckpt=texture_ckpt, texture_data=texture_data, texture_samples=texture_samples,
                           texture_sampler=texture_sampler, texture_steps=texture_steps,
                           temperature=temperature, extra_temperatures=taus, branch_step=branch_step, anchor=anchor,
                           vary=vary, training_gap=training_gap, noise_floor_mm=noise_floor)
        table = Table(title=f"{out}/report.md")
        for col in ("Method", "Accuracy (%)", "Specificity (mm)", "Diversity (mm)", "s / anim"):
            table.add_column(col)
        for r in res["rows"]:
            sp = r["specificity_mm"]
            table.add_row(r["name"], fmt_num(r["accuracy"]), f"{fmt_num(sp['mean'])} ± {fmt_num(sp['std'])}",
                          fmt_num(r["diversity_mm"]), fmt_num(r["seconds_per_animation"], 4))
        con = Console()
        con.print(table)
        for s in res["skipped"]:
            con.print(f"skipped {s['name']}: {s['reason']}")
        tx = res.get("texture")
        if tx:
            con.print(f"textures: PSNR {fmt_num(tx['psnr_db']['mean'])} ± {fmt_num(tx['psnr_db']['std'])} dB "
                      f"(autoencoder ceiling {fmt_num(tx['autoencoder_ceiling']['psnr_db']['mean'])}), flicker "
                      f"{fmt_num(tx['flicker_ratio'])}x the ground truth's, {tx['test_animations']} held-out animations")
