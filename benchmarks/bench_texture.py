"""Benchmark of the textured extension (paper §4.2) on a small synthetic set, CPU-sized.

1. Synthesises a small CoMA-layout dataset (geometry + procedural textures) in a work folder.
2. Trains the texture autoencoder and the LDM briefly (sizes/steps from the flags).
3. On the held-out subjects' animations (the geometry split): samples textures with the geometry's
   consistent noise sampler (DDIM trajectory) from the ground-truth neutral texture and expression
   signal, and measures against the ground truth per frame:
   - PSNR (dB) on the texels the mesh uses (face + mouth interior) and on the *dynamic* texels
     (where the ground truth changes by > 8/255 from its neutral somewhere in the animation);
   - temporal flicker: mean absolute frame-to-frame change, vs the ground truth's.
   References measured in the same run: the autoencoder's reconstruction of the ground truth
   (the upper bound of any latent model), "neutral copy" (every frame = the neutral texture:
   no expression change at all) and per-frame independent noise (the same DDIM trajectory with
   its own noise per frame instead of consistent noise).

Run: ``python benchmarks/bench_texture.py`` (defaults ~10 min on one CPU thread);
``--quick`` for a smoke run (~1-2 min). ``--json PATH`` writes every number.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--subjects", type=int, default=6)
    ap.add_argument("--vertices", type=int, default=2000)
    ap.add_argument("--seq-frames", type=int, default=40, help="frames per synthetic sequence")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--frames", type=int, default=16, help="K frames per prepared animation")
    ap.add_argument("--ae-steps", type=int, default=500)
    ap.add_argument("--ldm-steps", type=int, default=1200)
    ap.add_argument("--ldm-batch", type=int, default=16)
    ap.add_argument("--eval-steps", type=int, default=25, help="DDIM steps when sampling")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a temp folder)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--stage", default="all", choices=("all", "ldm", "eval"),
                    help="ldm: reuse the autoencoder already trained in --work; eval: only evaluate")
    ap.add_argument("--branch-steps", default="400,800,1000",
                    help="branch steps t_s (of T=1000) of consistent noise sampling to evaluate")
    ap.add_argument("--no-prior-skip", "--no-eps-skip", dest="no_prior_skip", action="store_true",
                    help="ablation: plain UNet eps output (prior_skip=False)")
    ap.add_argument("--no-residual", action="store_true", help="ablation: diffuse z_k, not z_k - z_0")
    a = ap.parse_args(argv)
    if a.quick:
        a.subjects, a.vertices, a.seq_frames, a.size, a.frames = 4, 600, 24, 32, 8
        a.ae_steps, a.ldm_steps, a.ldm_batch, a.eval_steps = 60, 60, 16, 10
    torch.set_num_threads(a.threads)

    from animateme.data.synthetic import synthesize_dataset
    from animateme.diffusion.settings import SamplingSettings
    from animateme.texture.pipeline import TexturePipeline
    from animateme.texture.metrics import texture_scores
    from animateme.texture.synth import synthesize_texture_dataset
    from animateme.texture.train import TextureTrainConfig, load_texture_data, train_texture
    from animateme.texture.uv import UVRaster

    work_ctx = tempfile.TemporaryDirectory(prefix="bench_texture_") if a.work is None else None
    work = Path(work_ctx.name) if work_ctx else a.work
    work.mkdir(parents=True, exist_ok=True)
    res: dict = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()}}
    t0 = time.perf_counter()
    ds = work / "ds"
    if not (ds / "textures.json").exists():
        synthesize_dataset(ds, subjects=a.subjects, vertices=a.vertices, frames=a.seq_frames)
        synthesize_texture_dataset(ds, size=a.size)
    res["data_s"] = round(time.perf_counter() - t0, 1)

    cfg = TextureTrainConfig(size=a.size, frames=a.frames, ae_steps=a.ae_steps, ldm_steps=a.ldm_steps,
                             ae_batch=8, ae_lr=1e-3, ldm_batch=a.ldm_batch, ldm_lr=1e-3, ldm_warmup=50,
                             ae_channels=(32, 64, 64) if a.size >= 64 else (16, 32),
                             unet_channels=(32, 64, 64), attention=(False, True, True), n_tokens=4,
                             cross_attention_dim=64, ema=0.995, log_every=50, test_fraction=0.34,
                             prior_skip=not a.no_prior_skip, residual=not a.no_residual)
    t1 = time.perf_counter()
    td = load_texture_data(ds, cfg)
    res["prepare_s"] = round(time.perf_counter() - t1, 1)
    if a.stage != "eval":
        train_texture(ds, work / "run", cfg, texture_data=td, stage=a.stage,
                      progress=lambda st, i, n, row: print(f"  [{st}] {i}/{n} {row.get('loss', row.get('l1')):.4f} "
                                                           f"{row['time_s']:.0f}s", flush=True)
                      if i % 200 == 0 or i == n else None)
    summary = json.loads((work / "run" / "train_log.json").read_text())
    res["train"] = {"ae_s": summary.get("ae_s"), "ldm_s": summary.get("ldm_s"), "data": summary["data"],
                    "ae_final_l1": next(r["l1"] for r in reversed(summary["log"]) if r["stage"] == "ae"),
                    "ldm_final_loss": next(r["loss"] for r in reversed(summary["log"]) if r["stage"] == "ldm")}
    pipe = TexturePipeline.from_checkpoint(work / "run" / "texture.pt")

    te = td.test_indices
    gt = td.textures[te]                                           # [A,K,H,W,3]
    A, K = gt.shape[:2]
    r = UVRaster(pipe.layout, a.size)
    used = r.covered                                               # face + mouth interior (not gutter)
    branches = [int(x) for x in a.branch_steps.split(",") if x.strip()]
    preds, times = {}, {}
    for ts in branches:
        t2 = time.perf_counter()
        preds[ts] = pipe(gt[:, 0], td.signal[te], td.label[te], seed=0,
                         settings=SamplingSettings("ddim", steps=a.eval_steps, branch_step=ts))
        times[ts] = round(time.perf_counter() - t2, 1)
    res["sample_s"] = times
    # per-frame independent noise on the same DDIM trajectory: every frame its own "sample"
    n_ind = min(A, 8)
    sub = te[:n_ind]
    t3 = time.perf_counter()
    ind = pipe(np.repeat(td.textures[sub, 0], K, 0), td.signal[sub].reshape(n_ind * K, 1, -1),
               np.repeat(td.label[sub], K, 0), settings=SamplingSettings("ddim", steps=a.eval_steps),
               seed=0, sample_ids=list(range(n_ind * K))).reshape(n_ind, K, a.size, a.size, 3)
    res["sample_independent_s"] = round(time.perf_counter() - t3, 1)
    with torch.no_grad():
        rec = pipe.autoencoder.decode_latents(pipe.autoencoder.encode_images(gt.reshape(A * K, a.size, a.size, 3)))
    rec = rec.reshape(gt.shape)
    copy = np.repeat(gt[:, :1], K, 1)

    def evaluate(p, g):
        # the evaluation report's scores (animateme.texture.metrics.texture_scores)
        sc = texture_scores(p, g, used)
        return {**sc, "psnr": sc["psnr"]["mean"], "psnr_std": sc["psnr"]["std"],
                "psnr_per_frame": [round(float(x), 2) for x in sc["psnr_per_frame"]]}

    res["metrics"] = {f"ldm_consistent_ts{ts}": evaluate(p, gt) for ts, p in preds.items()}
    res["metrics"].update({
        "ldm_independent_noise*": evaluate(ind, gt[:len(ind)]),
        f"ldm_consistent_ts{branches[-1]}*": evaluate(preds[branches[-1]][:len(ind)], gt[:len(ind)]),
        "autoencoder_reconstruction": evaluate(rec, gt),
        "neutral_copy": evaluate(copy, gt),
    })
    res["test_animations"] = int(A)
    res["frames"] = int(K)
    res["total_s"] = round(time.perf_counter() - t0, 1)

    print(f"\ntexture benchmark: {a.subjects} subjects, {a.size}x{a.size} textures, K={K}, "
          f"{A} held-out animations ({', '.join(td.stats['test_subjects'])})")
    print(f"train: autoencoder {a.ae_steps} steps {res['train']['ae_s']} s (L1 {res['train']['ae_final_l1']:.4f}), "
          f"LDM {a.ldm_steps} steps {res['train']['ldm_s']} s (loss {res['train']['ldm_final_loss']:.4f}); "
          f"sampling s by t_s {res['sample_s']} (DDIM {a.eval_steps} steps, consistent noise)")
    print(f"{'method':<30}{'PSNR dB':>9}{'late':>7}{'apex dyn':>10}{'chg corr':>9}{'flicker':>10}{'gt flick':>10}"
          f"{'ratio':>8}")
    for k, m in res["metrics"].items():
        dyn = f"{m['psnr_dynamic']:.2f}" if m["psnr_dynamic"] is not None else "-"
        cc = f"{m['change_corr']:.3f}" if m["change_corr"] is not None else "-"
        print(f"{k:<30}{m['psnr']:>9.2f}{m['psnr_late']:>7.2f}{dyn:>10}{cc:>9}{m['flicker'] * 255:>10.3f}{m['flicker_gt'] * 255:>10.3f}"
              f"{m['flicker_ratio']:>8.2f}")
    print("(PSNR on the texels the mesh uses, mean over frames; late: frames K/2..K-1; flicker in 8-bit "
          "levels per frame; apex dyn: PSNR of the apex frame on the texels where the ground truth's apex "
          "differs from its neutral by > 8/255; chg corr: cosine of (apex - frame 0) with the ground truth's "
          f"on those texels; tsN: consistent noise branching at t_s = N; * rows: first {len(ind)} animations)")
    for ts in branches:
        pf = res["metrics"][f"ldm_consistent_ts{ts}"]["psnr_per_frame"]
        print(f"LDM t_s={ts} PSNR per frame:", " ".join(f"{x:.1f}" for x in pf))
    print(f"total {res['total_s']} s")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=2) + "\n")
    if work_ctx:
        work_ctx.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
