"""Methods under evaluation, all behind one calling convention:

    fn(neutral [N,3] metres, label int, progression [K] in [0,1], intensity float,
       n_samples int, seed int) -> deformations float32 [S,K,N,3] metres

(:class:`Method` wraps such a callable with its name and whether it is stochastic). "Ours" goes
through the lead's :mod:`animateme.generation`; the baselines through
:func:`animateme.evaluate.baselines.load_baseline`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import AnimateMeError

__all__ = ["Method", "METHOD_NAMES", "from_baseline", "ours_method"]

GenerateFn = Callable[[np.ndarray, int, np.ndarray, float, int, int], np.ndarray]

#: CLI key -> display name (report rows, in the paper's order)
METHOD_NAMES = {
    "mo3dgan": "MO3DGAN",
    "lstm": "LSTM",
    "mean": "Mean interpolation",
    "ours-extreme": "Ours-Extreme",
    "ours-local": "Ours-Local",
    "ours-varying": "Ours-Varying",
    "ours-mean-signal": "Ours (training-mean signal)",
    "ours-varied": "Ours (varied takes)",
}


@dataclass
class Method:
    """A method to evaluate.

    key: CLI key (e.g. "ours-varying"); name: display name; fn: see module doc; stochastic: draw
    ``samples`` animations per test item (else 1); intensity: "extreme" (1.0), "varying" (the
    held-out animation's own extremeness), "training-mean" (per class the training animations'
    mean progression curve and mean extremeness: nothing from the held-out animation, what a
    user has) or "ignored" (1.0 is passed; the method does not use it); sampler: free text for
    the report; notes: free text.
    """

    key: str
    name: str
    fn: GenerateFn
    stochastic: bool = True
    intensity: str = "extreme"
    sampler: str = ""
    notes: str = ""

    def __post_init__(self):
        if self.intensity not in ("extreme", "varying", "training-mean", "ignored"):
            raise AnimateMeError(f"method {self.key} intensity: expected 'extreme', 'varying', 'training-mean' "
                                 f"or 'ignored', found {self.intensity!r}")


def from_baseline(baseline, key: str | None = None) -> Method:
    """Wrap a loaded baseline (see :mod:`animateme.evaluate.baselines`) as a :class:`Method`."""
    key = key or baseline.kind
    notes = {
        "lstm": "spiral AE + LSTM on the expression signal (global scaling), deterministic",
        "mo3dgan": "WGAN-GP landmark sequences + sparse-to-dense decoder; ignores progression/intensity",
        "mean": "per-class mean training deformation curve; ignores progression/intensity",
    }.get(baseline.kind, "")
    if baseline.kind == "mo3dgan":
        notes += f"; landmarks: {len(baseline.landmarks)} ({baseline.landmark_source})"
    return Method(key=key, name=METHOD_NAMES.get(key, baseline.name), fn=baseline.generate,
                  stochastic=bool(baseline.stochastic),
                  intensity="extreme" if baseline.kind == "lstm" else "ignored", sampler="—", notes=notes)


def ours_method(checkpoint, key: str = "ours-extreme", classes: list | None = None, sampler: str = "dpm++2m-sde",
                steps: int | None = None, branch_step: int | None = None, device=None,
                temperature: float = 1.0, anchor: bool = True, vary: float = 1.0) -> Method:
    """"Ours" through :func:`animateme.generation.generate`, with the model loaded once.

    checkpoint: a path or an already loaded ``animateme.checkpoint.LoadedModel``.
    key: ours-extreme (intensity 1), ours-varying (intensity = the held-out animation's own
    extremeness), ours-local (a model trained with ``--scaling local``; intensity 1),
    ours-mean-signal (per class the training animations' mean progression and extremeness) or
    ours-varied (that mean signal, every take varied by ``vary`` x a random training
    performance's deviation from it, as ``generate --vary``; needs a checkpoint with its
    training signals).
    The held-out animation's own progression curve [K] is passed as ``progression``; the S samples
    of one item are drawn in one batched call (noise keys 0..S-1 of the item's seed).
    temperature: the sampler's noise scale (1 = the learned distribution; the row's name gets
    it appended when it is not 1). A key "ours-varying@0.5" is an extra Ours-Varying row.
    anchor: the neutral anchor of :class:`animateme.pipelines.GeometryPipeline` (default on).
    """
    from ..diffusion.settings import SamplingSettings, check_temperature
    from ..generation import generate, load_checkpoint

    temperature = check_temperature(temperature, "--temperature")
    SamplingSettings(sampler, steps, branch_step, temperature=temperature, anchor=anchor)  # bad settings fail before any work
    model = load_checkpoint(checkpoint, device)
    model_classes = list(model.classes)
    names = list(classes) if classes is not None else model_classes
    missing = [c for c in names if c not in model_classes]
    if missing:
        raise AnimateMeError(f"{checkpoint}: expected a model trained on the classes {names}, found {model_classes}")
    base = key.split("@")[0]
    if base == "ours-varied" and getattr(model, "training_signals", None) is None:
        raise AnimateMeError(f"{checkpoint}: ours-varied expects a model that carries its training signals, found "
                             "one written before they were saved (retrain it)")
    from ..utils import check_number

    vary = check_number(vary, "--vary", 0.0, 1.0) if base == "ours-varied" else 0.0
    extra = {"steps": steps} if steps is not None else {}
    if branch_step is not None:
        extra["branch_step"] = branch_step

    def fn(neutral, label, progression, intensity, n_samples, seed):
        prog = np.asarray(progression, dtype=np.float32).reshape(-1)
        res = generate(np.asarray(neutral, np.float32), names[int(label)], float(min(max(intensity, 0.0), 1.0)),
                       frames=int(prog.shape[0]), progression=prog, samples=int(n_samples), seed=int(seed),
                       sampler=sampler, temperature=temperature, anchor=anchor, checkpoint=model, vary=vary,
                       **extra)
        return np.asarray(res.deformations, dtype=np.float32)

    intensity = {"ours-varying": "varying", "ours-mean-signal": "training-mean",
                 "ours-varied": "training-mean"}.get(base, "extreme")
    notes = {"ours-extreme": "intensity 1", "ours-varying": "intensity = the held-out animation's own extremeness",
             "ours-local": "model trained with --scaling local; intensity 1",
             "ours-mean-signal": "per class the training animations' mean progression and mean extremeness "
                                 "(nothing from the held-out animation)",
             "ours-varied": f"the training-mean signal, every take varied by {vary:g} x a random training "
                            "performance's deviation from it in timing and amplitude (generate --vary)"}.get(base, "")
    if base not in ("ours-mean-signal", "ours-varied"):
        notes += "; progression = the held-out animation's own curve"
    notes += f"; checkpoint {getattr(model, 'path', '') or checkpoint}"
    samp = (sampler + (f" ({steps} steps)" if steps else "") + f", t_s = {branch_step if branch_step is not None else 'T'}"
            + (f", τ = {temperature:g}" if temperature != 1.0 else ""))
    name = METHOD_NAMES.get(base, key) + (f" (τ = {temperature:g})" if temperature != 1.0 else "")
    if temperature != 1.0:
        notes += f"; sampling temperature {temperature:g} (every noise draw scaled by it)"
    # temperature 0 draws no noise at all: one deterministic animation per test item
    return Method(key=key, name=name, fn=fn, stochastic=temperature > 0, intensity=intensity,
                  sampler=samp, notes=notes)
