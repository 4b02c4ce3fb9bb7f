"""The training toolkit (animateme.training): RNG states of either generator kind, the CSV
metrics log's resume (whole-run and per-stage steps)."""
from __future__ import annotations

import csv
import random

import numpy as np
import pytest
import torch

from animateme.training import MetricsLog, rng_state, set_rng_state


def _draws(gen):
    """Draws from ``gen`` (when any) and from the global torch / numpy / python RNGs."""
    if isinstance(gen, np.random.Generator):
        own = gen.integers(0, 1 << 30, 4).tolist()
    elif gen is not None:
        own = torch.randint(0, 1 << 30, (4,), generator=gen).tolist()
    else:
        own = None
    return own, torch.rand(3).tolist(), np.random.rand(2).tolist(), random.random()


def _gen(kind, seed):
    return {"torch": torch.Generator().manual_seed(seed), "numpy": np.random.default_rng(seed), "none": None}[kind]


@pytest.mark.parametrize("kind", ["torch", "numpy", "none"])
def test_rng_state_round_trips_through_a_weights_only_file(tmp_path, kind):
    gen = _gen(kind, 3)
    torch.manual_seed(1); np.random.seed(1); random.seed(1)
    _draws(gen)
    torch.save(rng_state(gen), tmp_path / "s.pt")
    first = _draws(gen)
    torch.manual_seed(9); np.random.seed(9); random.seed(9)
    fresh = _gen(kind, 0)
    set_rng_state(torch.load(tmp_path / "s.pt", weights_only=True), fresh)
    assert _draws(fresh) == first


def test_metrics_log_resume_drops_rows_after_the_step_of_one_stage(tmp_path):
    header = ["step", "stage", "loss", "lr", "time"]
    log = MetricsLog(tmp_path / "m.csv", header, time_column=4, stage_column=1)
    log.start()
    for row in ([1, "ae", 0.5, 1, 0.1], [2, "ae", 0.4, 1, 0.2], [3, "ae", 0.3, 1, 0.3],
                [1, "ldm", 0.9, 1, 1.5], [2, "ldm", 0.8, 1, 2.5], [3, "ldm", 0.7, 1, 3.5]):
        log.append(row)

    def rows():
        return [(r[0], r[1]) for r in list(csv.reader(open(tmp_path / "m.csv")))[1:]]

    assert log.resume(2, stage="ldm") == 2.5            # the ae rows (steps 1-3) stay
    assert rows() == [("1", "ae"), ("2", "ae"), ("3", "ae"), ("1", "ldm"), ("2", "ldm")]
    assert log.resume(0, stage="ldm") == 0.0 and rows() == [("1", "ae"), ("2", "ae"), ("3", "ae")]
    assert log.resume(1) == 0.1 and rows() == [("1", "ae")]          # no stage: every row's step
    with pytest.raises(ValueError, match="stage column"):
        MetricsLog(tmp_path / "m.csv", header).resume(1, stage="ae")


def test_fused_adam_is_fused_on_the_cpu_and_steps_as_torchs_adam(monkeypatch):
    """optim.fused_adam: torch's fused Adam kernel on the CPU (one call for all tensors), the same
    updates as torch's AdamW (decoupled weight decay) to float rounding over several steps; where
    the fused kernel is refused it falls back to the default implementation."""
    from animateme.optim import fused_adam

    g = torch.Generator().manual_seed(0)
    init = [torch.randn(7, 5, generator=g), torch.randn(5, generator=g)]
    grads = [[torch.randn_like(p) for p in init] for _ in range(4)]

    def run(make):
        ps = [p.clone().requires_grad_() for p in init]
        opt = make(ps)
        for gs in grads:
            for p, gr in zip(ps, gs):
                p.grad = gr.clone()
            opt.step()
        return opt, [p.detach() for p in ps]

    fused, a = run(lambda ps: fused_adam(ps, lr=1e-2, weight_decay=0.1))
    plain, b = run(lambda ps: torch.optim.AdamW(ps, lr=1e-2, weight_decay=0.1))
    _, coupled = run(lambda ps: torch.optim.Adam(ps, lr=1e-2, weight_decay=0.1))
    _, no_decay = run(lambda ps: fused_adam(ps, lr=1e-2))
    _, adam = run(lambda ps: torch.optim.Adam(ps, lr=1e-2))
    assert fused.defaults["fused"] is True and not plain.defaults.get("fused")
    for x, y, c, n, m in zip(a, b, coupled, no_decay, adam):
        assert not torch.equal(x, init[0] if x.dim() == 2 else init[1])  # it stepped
        torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-7)
        assert (x - c).abs().max() > 1e-4                                 # not Adam's L2 term
        torch.testing.assert_close(n, m, rtol=1e-6, atol=1e-7)            # no decay: plain Adam

    real = torch.optim.Adam

    def refuses_fused(params, **kw):
        if kw.get("fused"):
            raise RuntimeError("`fused=True` requires all the params to be floating point Tensors of supported devices")
        return real(params, **kw)

    monkeypatch.setattr(torch.optim, "Adam", refuses_fused)
    fallback = fused_adam([init[0].clone().requires_grad_()], lr=1e-3)
    assert isinstance(fallback, real) and not fallback.defaults.get("fused")


def test_zero_subnormals_and_the_flush_mode():
    """optim.zero_subnormals_ zeroes exactly the entries below float32's normal range (returning
    how many); optim.flush_denormals flushes them on the calling thread inside the block and
    restores the mode after it."""
    from animateme.optim import _flushes_subnormals, flush_denormals, zero_subnormals_

    tiny = torch.finfo(torch.float32).tiny
    x = torch.tensor([0.0, -0.0, tiny / 8, -tiny / 2, tiny, -tiny, 1e-30, -3.0, float("inf")])
    y = torch.tensor([tiny / 3, 5e-324], dtype=torch.float64)   # normal in float64, then subnormal
    h = torch.tensor([1e-6, 1e-4, 0.0], dtype=torch.float16)    # float16: 1e-6 is subnormal
    assert zero_subnormals_([x, y, h, torch.arange(3), None]) == 4
    assert x.tolist() == [0.0, 0.0, 0.0, 0.0, tiny, -tiny, pytest.approx(1e-30), -3.0, float("inf")]
    assert torch.signbit(x[1]) and y.tolist() == [tiny / 3, 0.0] and h[0] == 0 and h[1] > 0
    assert zero_subnormals_([x, y, h]) == 0

    if _flushes_subnormals():
        pytest.skip("this process already flushes subnormals")
    sub = torch.full((8,), tiny / 2)
    assert ((sub * 1.5) != 0).all()
    with flush_denormals() as on:
        if not on:
            pytest.skip("torch cannot set the flush mode on this CPU")
        assert _flushes_subnormals() and ((sub * 1.5) == 0).all()
    assert not _flushes_subnormals() and ((sub * 1.5) != 0).all()
