"""Deprecated names of the evaluation's dataset: evaluation and the baselines take the one dataset
type, :class:`animateme.data.prepare.PreparedDataset` (given index sets: ``view``; plain arrays:
``PreparedDataset.from_arrays``; landmarks: its ``landmarks`` field).

``EvalData(...)`` (deprecated) builds a PreparedDataset from the keywords ``EvalData`` took;
``as_eval_data`` = :func:`animateme.data.prepare.as_dataset`; ``load_eval_data`` =
``PreparedDataset.load``.
"""
from __future__ import annotations

import warnings

from ..data.prepare import PreparedDataset, as_dataset

__all__ = ["EvalData", "as_eval_data", "load_eval_data"]

as_eval_data = as_dataset


def EvalData(**arrays) -> PreparedDataset:  # noqa: N802 - the old class name, kept for external code
    """Deprecated: ``PreparedDataset.from_arrays(**arrays)`` (same keywords)."""
    warnings.warn("animateme.evaluate.data.EvalData is deprecated: use PreparedDataset.from_arrays "
                  "(the evaluation takes a PreparedDataset)", DeprecationWarning, stacklevel=2)
    return PreparedDataset.from_arrays(**arrays)


def load_eval_data(path) -> PreparedDataset:
    """Load a prepared dataset file (``animateme data prepare`` output)."""
    return PreparedDataset.load(path)
