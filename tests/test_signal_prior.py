"""The signal prior (`train --signal-prior`, `Normalisation.basis`): the diffusion runs on a frame's
departure from the training frames' linear map from signal to deformation, at unit scale."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from animateme.checkpoint import Normalisation, load_model, read_checkpoint
from animateme.diffusion.settings import SamplingSettings
from animateme.errors import AnimateMeError
from animateme.nn import DenoiserConfig
from animateme.pipelines import GeometryPipeline
from animateme.train import TrainConfig, train

from _nn_fixtures import tiny_dataset

pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = DenoiserConfig(channels=(8, 16, 16), time_dim=16)


def _cfg(**kw):
    base = dict(steps=6, batch_size=8, log_every=3, checkpoint_every=0, warmup_steps=2, seed=0, threads=1,
                model=SMALL)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def dataset():
    return tiny_dataset(n=12, subjects=3, classes=3, frames=6)


def _linear_data(noise: float, seed: int = 0):
    """Deformations [A,K,N,3] = signal . B (+ noise), one class per animation, and their signals."""
    rng = np.random.default_rng(seed)
    a_, k_, n_, m_ = 9, 5, 7, 3
    basis = rng.normal(size=(m_, n_, 3)) * 1e-3
    sig = np.zeros((a_, k_, m_))
    for a in range(a_):
        sig[a, :, a % m_] = np.linspace(0.0, 1.0, k_) * (0.5 + rng.random())
    d = np.einsum("akm,mnc->aknc", sig, basis) + noise * rng.normal(size=(a_, k_, n_, 3))
    return d.astype(np.float32), sig.astype(np.float32), basis, rng.normal(size=(a_, n_, 3))


def test_the_basis_is_the_least_squares_map_and_the_scale_that_of_the_residuals():
    d, sig, basis, neu = _linear_data(noise=0.0)
    idx = np.arange(6)  # the training animations: the last three play no part
    d[6:] += 1.0
    norm = Normalisation.fit(d, neu, "global", indices=idx, signal=sig)
    np.testing.assert_allclose(norm.basis.numpy(), basis, rtol=1e-4, atol=1e-9)   # exact on linear data
    d, sig, basis, neu = _linear_data(noise=2e-5)
    norm = Normalisation.fit(d, neu, "global", indices=idx, signal=sig)
    ref = np.linalg.lstsq(sig[idx].reshape(-1, 3).astype(np.float64),
                          d[idx].reshape(len(idx) * 5, -1).astype(np.float64), rcond=None)[0]
    np.testing.assert_allclose(norm.basis.numpy().reshape(3, -1), ref, rtol=1e-4, atol=1e-9)
    x = norm.normalise(torch.from_numpy(d[idx]), torch.from_numpy(sig[idx]))
    assert float(x.square().mean()) == pytest.approx(1.0, rel=1e-4)               # unit-variance residuals
    plain = Normalisation.fit(d, neu, "global", indices=idx)
    assert plain.basis is None and float(plain.d_std[0, 0]) > 20 * float(norm.d_std[0, 0])
    back = norm.denormalise(x, torch.from_numpy(sig[idx]))
    np.testing.assert_allclose(back.numpy(), d[idx], atol=1e-9)
    with pytest.raises(ValueError, match="signal prior"):
        norm.normalise(torch.from_numpy(d[idx]))
    with pytest.raises(ValueError, match="signal"):
        Normalisation.fit(d, neu, "global", indices=idx, signal=sig[:, :3])
    # a class no training frame carries: a zero row, no error
    sig2 = sig.copy()
    sig2[:, :, 2] = 0.0
    assert float(Normalisation.fit(d, neu, "global", indices=idx, signal=sig2).basis[2].abs().max()) == 0.0
    # the tensors round trip; a normalisation without a prior writes no basis
    back_norm = Normalisation.from_tensors(norm.to_tensors())
    assert torch.equal(back_norm.basis, norm.basis) and torch.equal(back_norm.d_std, norm.d_std)
    assert "norm/basis" not in plain.to_tensors() and Normalisation.from_tensors(plain.to_tensors()).basis is None


def test_training_with_the_signal_prior_feeds_the_residual_and_saves_the_basis(dataset, tmp_path, monkeypatch):
    import animateme.train as T

    seen, drawn = [], []
    real_step, real_draw = T.optimisation_step, T.FrameSampler.draw

    def spy_draw(self, b, gen):
        a, k = real_draw(self, b, gen)
        drawn.append((a.clone(), k.clone()))
        return a, k

    def spy_step(net, model, opt, ema, step, x0, t, noise, signal, *a, **kw):
        seen.append((x0.detach().clone(), signal.detach().clone()))
        return real_step(net, model, opt, ema, step, x0, t, noise, signal, *a, **kw)

    monkeypatch.setattr(T, "optimisation_step", spy_step)
    monkeypatch.setattr(T.FrameSampler, "draw", spy_draw)
    ckpt = train(dataset, tmp_path / "run", _cfg(signal_prior=True), progress=False)
    defs = np.asarray(dataset.deformations, dtype=np.float32)
    sig = np.asarray(dataset.expression_signal("global"), dtype=np.float32)
    idx = np.asarray(dataset.train_indices)
    ref = Normalisation.fit(defs, np.asarray(dataset.neutral), "global", indices=idx, signal=sig)
    ck = read_checkpoint(ckpt)
    assert "norm/basis" in ck and torch.equal(ck["norm/basis"], ref.basis)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["signal_prior"] is True
    lm = load_model(ckpt)
    assert torch.equal(lm.normalisation.basis, ref.basis) and torch.equal(lm.normalisation.d_std, ref.d_std)
    # every training frame reaches the network as its residual from the prior, in residual units
    assert len(seen) == len(drawn) == 6
    defs_t, sig_t = torch.from_numpy(defs), torch.from_numpy(sig)
    for (x0, s), (a, k) in zip(seen, drawn):
        assert torch.equal(s, sig_t[a, k])
        want = (defs_t[a, k] - torch.einsum("bm,mnc->bnc", s, ref.basis)) / ref.d_std
        assert torch.allclose(x0, want, atol=1e-4) and float(want.abs().max()) > 0.1
    plain = train(dataset, tmp_path / "plain", _cfg(), progress=False)
    assert "norm/basis" not in read_checkpoint(plain) and load_model(plain).normalisation.basis is None
    # resuming with the other setting is one line naming it
    with pytest.raises(AnimateMeError, match="signal_prior"):
        train(dataset, tmp_path / "run", _cfg(steps=8, signal_prior=False), resume=True, progress=False)
    with pytest.raises(AnimateMeError, match="signal_prior"):
        TrainConfig(signal_prior="yes").validate()


def test_the_pipeline_adds_each_frames_prior_to_the_sampled_residual(dataset, tmp_path):
    """The same network and noise with and without a basis: the deformations differ by exactly
    e_k . basis per frame (the network never sees the basis), anchored or not; the extra anchor
    frame has the zero signal, whose prior is zero."""
    import dataclasses

    ckpt = train(dataset, tmp_path / "run", _cfg(signal_prior=True), progress=False)
    lm = load_model(ckpt)
    with_prior = GeometryPipeline(lm.model, lm.schedule, lm.normalisation)
    without = GeometryPipeline(lm.model, lm.schedule, dataclasses.replace(lm.normalisation, basis=None))
    neu = dataset.neutral[int(dataset.test_indices[0])]
    k, m = 5, len(dataset.classes)
    for start in (0.0, 0.5):   # from the neutral (frame 0 the anchor) / not (one extra neutral frame)
        signal = np.zeros((k, m), np.float32)
        signal[:, 1] = np.linspace(start, 1.0, k) * 0.9
        signal[:, 2] = np.linspace(start, 0.6, k) * 0.3
        prior = np.einsum("km,mnc->knc", signal, lm.normalisation.basis.numpy())
        assert np.abs(prior).max() > 1e-4
        for anchor in (True, False):
            st = SamplingSettings("ddim", steps=4, anchor=anchor)
            a = with_prior(neu, signal, samples=2, seed=5, settings=st)
            b = without(neu, signal, samples=2, seed=5, settings=st)
            np.testing.assert_allclose(a - b, np.broadcast_to(prior, a.shape), atol=2e-7)
