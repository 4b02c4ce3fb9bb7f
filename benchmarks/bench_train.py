"""Training throughput of the default denoiser on a ~5,000-vertex face template.

    python benchmarks/bench_train.py [--steps 10] [--batch 32] [--profile] [--compile] [--backward-ab] [--fused-ab]
                                     [--vertices 5000]
                                     [--config '{"channels": [8,16,32,64,128]}'] [--device cpu]

Prints frames/s (fwd + bwd + Adam + EMA, the real training step) vs issue #15's 300 frames/s
target, peak memory, and with --profile the top ops of one step (torch.profiler). ``--config
'{"decoder_width": "next", "channels": [8, 16, 32, 96, 192]}'`` times ``train --preset fast``;
``--ablation`` compares variants' held-out losses at equal steps (``--variants base,preset:fast``; a
``preset:NAME`` variant is ``train --preset NAME``).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import torch

TARGET_FPS = 300.0  # issue #15 (the first rounds aimed at 150)


def face_template(n_vertices: int):
    from animateme.data.synthetic_face import make_face_template
    from animateme.mesh.template import Template

    ft = make_face_template(n_vertices)
    cache = os.path.join(os.path.expanduser("~"), ".cache", "animateme")
    return Template.cached(ft.vertices, ft.faces, cache_dir=cache)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--vertices", type=int, default=5000)
    ap.add_argument("--config", type=str, default="{}", help="DenoiserConfig overrides (JSON)")
    ap.add_argument("--device", type=str, default=None)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--compile", action="store_true",
                    help="also time the step through torch.compile (train --compile), interleaved with the "
                         "eager one in this run, from the same initial weights, and compare their losses")
    ap.add_argument("--backward-ab", action="store_true",
                    help="also time the step with autograd's own backward of the spiral convs (the code before "
                         "session 7), interleaved with the default hand-written one in this run, from the same "
                         "initial weights, and compare their losses")
    ap.add_argument("--fused-ab", action="store_true",
                    help="also time the step with the decoder up-sampling and concatenating before its first "
                         "conv (the code before session 9) in place of up_spiral_conv, interleaved in this run "
                         "from the same initial weights, and compare their losses")
    ap.add_argument("--ablation", type=str, default=None,
                    help="prepared dataset: train short runs of the variants and compare held-out metrics")
    ap.add_argument("--ablation-steps", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", type=str, default="base,luo,identity_encoder,no_identity,per_vertex")
    args = ap.parse_args(argv)
    if args.ablation:
        return ablation(args)

    from animateme.diffusion.schedule import DiffusionSchedule
    from animateme.diffusion.schedule import ScheduleConfig
    from animateme.nn import DenoiserConfig, build_denoiser, count_parameters
    from animateme.optim import EMA, fused_adam
    from animateme.train import optimisation_step
    from animateme.utils import resolve_device

    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    dev = resolve_device(args.device)
    t0 = time.perf_counter()
    tpl = face_template(args.vertices)
    print(f"template: levels {tpl.level_sizes} ({time.perf_counter() - t0:.1f} s to build/load)")
    model_d, old_sched = ScheduleConfig.split_model_config(json.loads(args.config))  # T in --config: the schedule's
    cfg = DenoiserConfig.from_dict(model_d)
    schedule = DiffusionSchedule.from_config(old_sched or ScheduleConfig())
    print(f"config: {cfg.to_json()}")
    torch.manual_seed(0)
    model = build_denoiser(tpl, cfg, schedule).to(dev)
    ema = EMA(model, 0.999)
    opt = fused_adam(model.parameters(), lr=1e-3)  # as the trainer's
    alpha_bar = schedule.alpha_bar.to(dev, torch.float32)
    B, N = args.batch, tpl.level_sizes[0]
    g = torch.Generator().manual_seed(0)
    x = torch.randn(B, N, 3, generator=g).to(dev)
    nu = torch.randn(B, N, 3, generator=g).to(dev)
    noise = torch.randn(B, N, 3, generator=g).to(dev)
    t = torch.randint(0, schedule.num_steps, (B,), generator=g).to(dev)
    s = torch.rand(B, cfg.signal_dim, generator=g).to(dev)
    print(f"parameters: {count_parameters(model):,}  batch {B}  vertices {N}  device {dev}  "
          f"threads {torch.get_num_threads()}")

    def step(i):  # the training loop's own step (animateme.train.optimisation_step)
        return optimisation_step(model, model, opt, ema, i, x, t, noise, s, nu, alpha_bar, grad_clip=1.0,
                                 schedule=schedule)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    if args.compile or args.backward_ab or args.fused_ab:
        return compare_steps(args, model, opt, ema, step, sync, B, (x, t, noise, s, nu, alpha_bar), tpl, schedule)
    for i in range(args.warmup):
        step(i)
    sync()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0, c0 = time.perf_counter(), time.process_time()
    times = []
    for i in range(args.steps):
        t1 = time.perf_counter()
        step(i)
        sync()
        times.append(time.perf_counter() - t1)
    dt_mean = (time.perf_counter() - t0) / args.steps
    dc = (time.process_time() - c0) / args.steps
    dt = sorted(times)[len(times) // 2]  # the median: one slow step (another process) moves it least
    fps = B / dt
    print(f"train step: {dt * 1e3:.1f} ms wall (median of {args.steps}; mean {dt_mean * 1e3:.1f} ms = "
          f"{B / dt_mean:.1f} frames/s)  ->  {fps:.1f} frames/s  (target {TARGET_FPS:.0f}: ratio {fps / TARGET_FPS:.2f}x)")
    print(f"  CPU time per step {dc * 1e3:.1f} ms over {torch.get_num_threads()} threads; load average "
          f"{os.getloadavg()[0]:.2f} (other processes slow the wall-clock number down)")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS: {rss:.0f} MB" + (f"; peak CUDA: {torch.cuda.max_memory_allocated() / 2**20:.0f} MB"
                                        if dev.type == "cuda" else ""))
    with torch.no_grad():
        model.eval()
        for _ in range(2):
            model(x, t, s, nu)
        sync()
        t0 = time.perf_counter()
        for _ in range(args.steps):
            model(x, t, s, nu)
        sync()
        dti = (time.perf_counter() - t0) / args.steps
        print(f"inference forward (batch {B}): {dti * 1e3:.1f} ms  ->  {B / dti:.1f} frames/s")
        model.train()

    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
        with profile(activities=acts) as prof:
            for i in range(3):
                step(i)
            sync()
        key = "self_cuda_time_total" if dev.type == "cuda" else "self_cpu_time_total"
        print(prof.key_averages().table(sort_by=key, row_limit=15, max_name_column_width=40))
    return 0


def compare_steps(args, model, opt, ema, step, sync, B, batch, tpl, schedule) -> int:
    """The default training step vs another way to run it, same initial weights and batch, timed
    interleaved: ``--compile``: through torch.compile (as ``train --compile on`` runs it);
    ``--backward-ab``: with autograd's own backward of the spiral convs in place of theirs;
    ``--fused-ab``: with the decoder up-sampling and concatenating before its first conv. Prints
    both throughputs, their ratio, a compilation's one-off time and both loss trajectories (the
    same function: they agree to float rounding)."""
    import contextlib

    from animateme.nn import build_denoiser
    from animateme.nn.spiral import autograd_backward, unfused_up
    from animateme.optim import EMA, fused_adam
    from animateme.train import optimisation_step

    x, t, noise, s, nu, alpha_bar = batch
    model2 = build_denoiser(tpl, model.config, schedule).to(x.device)  # (sparse CSR buffers: no deepcopy)
    model2.load_state_dict(model.state_dict())
    opt2 = fused_adam(model2.parameters(), lr=1e-3)
    opt2.load_state_dict(opt.state_dict())
    ema2 = EMA(model2, 0.999)
    other = "compiled" if args.compile else "unfused-up" if args.fused_ab else "autograd-backward"
    net2 = torch.compile(model2) if args.compile else model2
    ctx = contextlib.nullcontext if args.compile else unfused_up if args.fused_ab else autograd_backward

    def cstep(i):
        with ctx():
            return optimisation_step(net2, model2, opt2, ema2, i, x, t, noise, s, nu, alpha_bar, grad_clip=1.0,
                                     schedule=schedule)

    t0 = time.perf_counter()
    losses = {"default": [float(step(0))], other: [float(cstep(0))]}
    sync()
    if args.compile:
        print(f"compilation (first compiled step): {time.perf_counter() - t0:.1f} s")
    else:
        for i in range(1, args.warmup):
            losses["default"].append(float(step(i)))
            losses[other].append(float(cstep(i)))
    times = {"default": [], other: []}
    first = len(losses["default"])
    for i in range(first, first + args.steps):
        for name, f in (("default", step), (other, cstep)):
            t1 = time.perf_counter()
            losses[name].append(float(f(i)))
            sync()
            times[name].append(time.perf_counter() - t1)
    med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
    for k in ("default", other):
        print(f"{k:17s} step {med[k] * 1e3:7.1f} ms (median of {args.steps})  ->  {B / med[k]:6.1f} frames/s")
    print(f"{other} / default throughput: {med['default'] / med[other]:.2f}x  (target {TARGET_FPS:.0f} frames/s; "
          f"load average {os.getloadavg()[0]:.2f})")
    le, lc = losses["default"], losses[other]
    print(f"loss per step, default vs {other}: " + ", ".join(f"{a:.5f}/{b:.5f}" for a, b in zip(le, lc)))
    print(f"largest relative loss difference: {max(abs(a - b) / max(abs(a), 1e-12) for a, b in zip(le, lc)):.2e}")
    return 0


VARIANTS = {
    "base": ({}, {}),
    "luo": ({"time_embedding": "luo"}, {}),
    "learned_t": ({"time_embedding": "learned"}, {}),
    "identity_encoder": ({"identity_encoder": True}, {}),
    "no_identity": ({"identity_encoder": False, "neutral_input": False}, {}),
    "per_vertex": ({}, {"normalisation": "per_vertex"}),
    "no_index_emb": ({"index_embedding_dim": 0}, {}),
    "uniform_frames": ({}, {"frame_sampling": "uniform"}),
    "dec_level0": ({"decoder_convs": [1, 1, 1, 1, 1]}, {}),
    # plain "next" on the default channels (session 8, docs/NOTES.md; `preset:fast` is the layout
    # that widens the coarse levels too)
    "dec_next": ({"decoder_width": "next"}, {}),
}


def ablation(args) -> int:
    """Short training runs of model/training variants on one prepared dataset; held-out metrics
    (EMA weights, test subjects): eps-MSE (t uniform) and one-step x0 error in mm at t=50/250."""
    import tempfile

    from animateme.checkpoint import load_model
    from animateme.data.prepare import PreparedDataset
    from animateme.train import TrainConfig, heldout_metrics, train

    ds = PreparedDataset.load(args.ablation)
    print(f"dataset: {args.ablation}: {ds.deformations.shape} levels {ds.template.level_sizes}, "
          f"{len(ds.train_indices)} train / {len(ds.test_indices)} test animations ({ds.test_subjects})")
    rows = []
    for name in args.variants.split(","):
        preset = name[len("preset:"):] if name.startswith("preset:") else None
        mkw, tkw = ({}, {}) if preset else VARIANTS[name]
        cfg = TrainConfig.preset(preset).replace(steps=args.ablation_steps, batch_size=args.batch, log_every=10 ** 9,
                                                 checkpoint_every=0, warmup_steps=50, threads=args.threads,
                                                 seed=args.seed)
        cfg = cfg.replace(model=mkw, **tkw)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            ck = train(ds, tmp, cfg, progress=False)
            dt = time.perf_counter() - t0
            lm = load_model(ck, device="cpu")
            defs = torch.from_numpy(ds.deformations)
            sig = torch.from_numpy(ds.expression_signal(cfg.scaling))
            neu = lm.normalise_neutral(torch.from_numpy(ds.neutral))
            te = heldout_metrics(lm.model, lm.schedule, lm.normalisation, defs, sig, neu, ds.test_indices,
                                 n_frames=512)
            tr = heldout_metrics(lm.model, lm.schedule, lm.normalisation, defs, sig, neu, ds.train_indices,
                                 n_frames=512)
        rows.append((name, te, tr, dt))
        print(f"{name:14s} seed {args.seed} test eps {te['eps_mse']:.4f}  x0@50 {te['x0_mm_t50']:.3f} mm  x0@250 "
              f"{te['x0_mm_t250']:.3f} mm | train eps {tr['eps_mse']:.4f} x0@50 {tr['x0_mm_t50']:.3f} mm "
              f"| {dt:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
