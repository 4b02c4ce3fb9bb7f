"""Benchmark of `animateme evaluate`: measured on small configs, projected to the default run.

    python benchmarks/bench_evaluate.py [--quick]

1. the whole pipeline on the tiny toy dataset (classifier + mean/LSTM/MO3DGAN baselines, trained
   briefly), wall time per stage;
2. per test item evaluation overhead at CoMA size (S=50 samples, K=40 frames, N≈5000 vertices):
   metrics + classifier, measured;
3. baseline training step times at N≈5000 (the synthetic face), measured, projected to the
   default 3000 steps per stage;
4. "ours": denoiser frame-evaluations per animation for each sampler (counted by running the real
   sampler with a dummy network) × the default denoiser's measured frames/s at N≈5000 on this
   machine -> projected sampling time of the default run (3 ours rows x test items x 50 samples).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings

import numpy as np
import torch

warnings.filterwarnings("ignore")


def _t(fn, *a, repeat=1, **k):
    t0 = time.perf_counter()
    for _ in range(repeat):
        out = fn(*a, **k)
    return (time.perf_counter() - t0) / repeat, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="smaller measurements")
    ap.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--test-items", type=int, default=36, help="test animations of the default run "
                    "(synthetic default: 3 test subjects x 12 expressions)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from animateme.evaluate import metrics as M
    from animateme.evaluate.baselines import make_config, train_lstm, train_mo3dgan
    from animateme.evaluate.classifier import ClassifierConfig, train_classifier
    from animateme.data.prepare import PreparedDataset
    from animateme.evaluate.toy import toy_eval_data
    from animateme.evaluate.pipeline import evaluate

    print(f"bench_evaluate: torch {torch.__version__}, {args.threads} CPU threads, cuda={torch.cuda.is_available()}")

    # 1. toy pipeline ------------------------------------------------------------------
    data = toy_eval_data()
    with tempfile.TemporaryDirectory() as tmp:
        stages: dict[str, float] = {}
        last = [time.perf_counter(), None]

        def progress(stage, i, n):
            now = time.perf_counter()
            key = stage.split("/")[0]
            stages[key] = stages.get(key, 0.0) + now - last[0]
            last[0] = now

        t_total, res = _t(evaluate, data, tmp, methods="lstm,mo3dgan,mean", samples=10, train_baselines=True,
                          baseline_steps=50 if args.quick else 150, progress=progress,
                          classifier_config=ClassifierConfig(pca_dim=16, hidden=32, steps=250))
    print(f"[1] toy pipeline (100 vertices, 10 frames, {data.test_indices.size} test items, S=10): "
          f"{t_total:.1f} s total; " + ", ".join(f"{k} {v:.1f} s" for k, v in stages.items()))
    for r in res["rows"]:
        print(f"    {r['name']:<20} acc {r['accuracy']:6.2f} %  spec {r['specificity_mm']['mean']:.3f} mm  "
              f"div {r['diversity_mm']:.3f} mm  {r['seconds_per_animation'] * 1e3:.2f} ms/anim")

    # 2. per-item overhead at CoMA size --------------------------------------------------
    from animateme.data.synthetic_face import make_face_template
    from animateme.mesh.template import Template

    face = make_face_template(5000)
    t_tpl, tpl = _t(Template.build, face.vertices, face.faces)
    n = tpl.vertices.shape[0]
    k, s = 40, 50
    rng = np.random.default_rng(0)
    basis = rng.standard_normal((12, n, 3)).astype(np.float32) * 0.002
    a_train = 24 if args.quick else 120
    lab = np.arange(a_train) % 12
    prog = np.linspace(0, 1, k, dtype=np.float32)
    deform = (prog[None, :, None, None] * basis[lab][:, None]).astype(np.float32)
    deform += 1e-4 * rng.standard_normal(deform.shape).astype(np.float32)
    steps_c = 30
    t_clf, clf = _t(train_classifier, deform, lab, np.arange(a_train), [str(i) for i in range(12)],
                    ClassifierConfig(steps=steps_c))
    gen = deform[:1].repeat(s, 0) + 5e-4 * rng.standard_normal((s, k, n, 3)).astype(np.float32)
    gt = deform[0]

    def per_item():
        pf = M.per_frame_error(gen, gt)
        M.diversity(gen)
        M.mean_acceleration(gen)
        M.per_vertex_error(gen, gt)
        clf.predict(gen)
        return pf

    t_item, _ = _t(per_item, repeat=1 if args.quick else 2)
    print(f"[2] CoMA size (N={n}, K={k}, S={s}): template build {t_tpl:.1f} s; classifier PCA + {steps_c} steps "
          f"on {a_train} animations {t_clf:.1f} s; per-item metrics + classifier {t_item:.2f} s "
          f"-> {t_item * args.test_items:.0f} s per stochastic method over {args.test_items} test items")

    # 3. baseline step times at N≈5000 ----------------------------------------------------
    ed = PreparedDataset.from_arrays(deformations=deform, label=lab, subject=np.arange(a_train) // 12, neutral=np.repeat(tpl.vertices[None], a_train, 0),
                  progression=np.repeat(prog[None], a_train, 0), extremeness=np.ones(a_train), classes=[str(i) for i in range(12)],
                  train_indices=np.arange(a_train), test_indices=np.arange(2), template=tpl)
    few = 4

    def step_time(trainer, cfg, stage):
        """Seconds per step of ``stage``, from the progress callbacks of steps 1 and ``few``."""
        marks = {}

        def cb(st, i, n):
            if st == stage:
                marks[i] = time.perf_counter()

        trainer(ed, cfg, progress=cb)
        return (marks[few] - marks[1]) / (few - 1)

    ae = step_time(train_lstm, make_config("lstm", steps=0, ae_steps=few), "autoencoder")
    seq = step_time(train_lstm, make_config("lstm", steps=0, lstm_steps=few), "lstm")
    gan = step_time(train_mo3dgan, make_config("mo3dgan", steps=0, gan_steps=few), "wgan-gp")
    s2d = step_time(train_mo3dgan, make_config("mo3dgan", steps=0, s2d_steps=few), "sparse-to-dense")
    print(f"[3] baselines at N={n} (CPU): LSTM AE step {ae * 1e3:.0f} ms, LSTM seq step {seq * 1e3:.0f} ms "
          f"-> default 3000+3000 steps ≈ {(ae + seq) * 3000 / 60:.0f} min; MO3DGAN gen step (5 critic) "
          f"{gan * 1e3:.0f} ms, S2D step {s2d * 1e3:.0f} ms -> default ≈ {(gan + s2d) * 3000 / 60:.0f} min")

    # 4. ours: frame evaluations per sampler x denoiser throughput ---------------------------
    from animateme.diffusion.samplers import SamplerStats, sample
    from animateme.nn.denoiser import Denoiser, DenoiserConfig

    evals = {}
    for name, kw in (("consistent", {}), ("ddim", {"steps": 50})):
        st = SamplerStats()
        sig = torch.zeros(1, k, 12)
        sample(lambda x, t, c: torch.zeros_like(x), {"signal": sig}, (4, 3), sampler=name, seed=0, stats=st,
               branch_step=400, **kw)
        evals[name] = st.frame_evaluations
    den = Denoiser(tpl, DenoiserConfig()).eval()
    b = 16 if args.quick else 32
    x = torch.randn(b, n, 3)
    with torch.inference_mode():
        den(x, torch.zeros(b, dtype=torch.long), torch.zeros(b, 12), torch.zeros(b, n, 3))
        t_fwd, _ = _t(den, x, torch.full((b,), 10, dtype=torch.long), torch.zeros(b, 12), torch.zeros(b, n, 3),
                      repeat=2)
    fps = b / t_fwd
    rows = 3
    for name, e in evals.items():
        total = e * rows * args.test_items * 50
        print(f"[4] ours, {name}: {e} frame evaluations per animation; default denoiser "
              f"{sum(p.numel() for p in den.parameters()):,} params at {fps:.0f} frames/s on this CPU -> "
              f"{e / fps:.1f} s per animation; default run (3 rows x {args.test_items} items x 50 samples) "
              f"{total / fps / 3600:.1f} h on this CPU, {total / 1e6:.0f} M frame evaluations")
    print(f"    ratio: evaluation overhead / ours sampling time (consistent) = "
          f"{t_item / (evals['consistent'] * 50 / fps):.2e} (target < 0.05)")


if __name__ == "__main__":
    sys.exit(main())
