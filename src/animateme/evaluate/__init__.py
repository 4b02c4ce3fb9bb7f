"""animateme.evaluate: the paper's evaluation (§4.1.3) and baselines.

- :mod:`.classifier` — PCA + LSTM + 2 FC expression classifier (accuracy, features for FD);
- :mod:`.metrics` — specificity (mm), per-frame curve, per-vertex error, diversity, smoothness, FD;
- :mod:`.methods` — the method calling convention, "ours" via animateme.generation;
- :mod:`.baselines` — LSTM, MO3DGAN, mean interpolation (train / save / load);
- :mod:`.run` — the protocol; :mod:`.report` — report.md / report.json / figures;
- :func:`evaluate` — all of it (``animateme evaluate``).
"""
from __future__ import annotations

from .data import EvalData, as_eval_data  # noqa: F401  (deprecated names; the type is data.prepare.PreparedDataset)


def evaluate(*args, **kwargs):
    """See :func:`animateme.evaluate.pipeline.evaluate`."""
    from .pipeline import evaluate as _evaluate

    return _evaluate(*args, **kwargs)
