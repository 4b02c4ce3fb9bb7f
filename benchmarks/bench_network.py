"""Benchmark: one network pass of the shipped denoiser at sampling, before vs after the cheap wins.

Interleaved in one process, median of ``--repeats``, batch ``--batch`` (40 = one animation's
frames in the one-chain sampler) on the ~5,000-vertex face:

- ``reference``: the pass as it was: the identity encoder on every row's neutral, the input
  conv on [x_t ; neutral], the index-embedding conv, and [upsampled ; skip] concatenated before
  the output conv, at every call (re-implemented here from the model's modules);
- ``forward(neutral)``: today's plain pass (training's; the same computation);
- ``forward(prepared)``: what sampling runs (:meth:`Denoiser.prepare_neutral` once per sample:
  identity code and the neutral's input-conv response reused at every step).

(Measured and dropped on the 2-core machine: convolving [upsampled ; skip] in two parts instead
of concatenating them before the 3-channel output conv, 0.97-1.19x; one fused matmul + one
gather for the L spiral slots, 1.4-2.5x slower per conv than the per-slot loop.)

It prints each pass's time, the ratios to the reference, and the largest output difference
(float summation order only), and the prepared pass under torch.no_grad vs torch.inference_mode.

    python benchmarks/bench_network.py [--batch 40] [--repeats 9] [--threads N]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from animateme.threads import early_configure  # noqa: E402

early_configure(sys.argv[1:])

import numpy as np  # noqa: E402
import torch  # noqa: E402

from animateme.generation import load_checkpoint, load_neutral  # noqa: E402
from animateme.threads import set_threads  # noqa: E402


def reference_forward(net, schedule, x_t, t, signal, neutral):
    """The denoiser's pass before the sampling-time savings (same modules, same maths)."""
    b, n, _ = x_t.shape
    x_vm = x_t.transpose(0, 1)
    nvm = neutral.transpose(0, 1)
    c = torch.cat([net.time_embed(t), signal, net.identity(nvm)], dim=1)
    h = net.input_conv(torch.cat([x_vm, nvm], dim=2))
    h = h + net.index_conv(net.index_embedding[:, None, :])
    h = net.act0(torch.addcmul(net.input_hbias(c), h, torch.sigmoid(net.input_gate(c))))
    out = net.trunk(h, c)   # the U-Net itself is shared: the savings are all before it
    return out + (1.0 - schedule.alpha_bar).sqrt().float()[t.long()].view(-1, 1, 1) * x_t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    set_threads(args.threads)
    m = load_checkpoint(None)
    net = m.model.eval()
    cfg = net.config
    if not (cfg.identity_encoder and cfg.neutral_input and cfg.index_embedding_dim and cfg.prior_skip):
        raise SystemExit("the reference pass assumes the shipped model's config")
    neu, _ = load_neutral(None, m.template)
    n = m.normalise_neutral(neu)
    B = args.batch
    g = torch.Generator().manual_seed(0)
    x = torch.randn(B, n.shape[0], 3, generator=g)
    t = torch.randint(0, 1000, (B,), generator=g)
    s = torch.rand(B, cfg.signal_dim, generator=g)
    nb = n.expand(B, -1, -1)
    with torch.inference_mode():
        prep1 = net.prepare_neutral(n[None])
        prep = {k: v.expand(B, *v.shape[1:]) for k, v in prep1.items()}
        passes = {
            "reference": lambda: reference_forward(net, m.schedule, x, t, s, nb),
            "forward(neutral)": lambda: net.eps(x, t, s, nb, schedule=m.schedule),
            "forward(prepared)": lambda: net.eps(x, t, s, prepared=prep, schedule=m.schedule),
        }
        outs = {k: f() for k, f in passes.items()}
        times = {k: [] for k in passes}
        for _ in range(args.repeats):
            for k, f in passes.items():
                t0 = time.perf_counter()
                f()
                times[k].append(time.perf_counter() - t0)
    with torch.no_grad():
        nograd = []
        ref_inf = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            net(x, t, s, prepared=prep)
            nograd.append(time.perf_counter() - t0)
            with torch.inference_mode():
                t0 = time.perf_counter()
                net(x, t, s, prepared=prep)
                ref_inf.append(time.perf_counter() - t0)
    med = {k: float(np.median(v)) for k, v in times.items()}
    print(f"batch {B}, {n.shape[0]} vertices, {torch.get_num_threads()} thread(s), median of {args.repeats} (interleaved)")
    for k in passes:
        diff = float((outs[k] - outs["reference"]).abs().max())
        print(f"{k:<18} {med[k] * 1e3:8.1f} ms  {med[k] / med['reference']:.3f}x of reference  "
              f"max |eps - reference eps| {diff:.1e} (|eps| max {float(outs['reference'].abs().max()):.2f})")
    print(f"forward(prepared) under no_grad {np.median(nograd) * 1e3:.1f} ms vs inference_mode "
          f"{np.median(ref_inf) * 1e3:.1f} ms ({np.median(ref_inf) / np.median(nograd):.3f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
