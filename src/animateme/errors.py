"""User-facing errors: one line that names the file or field, what was expected, what was found."""
from __future__ import annotations


class AnimateMeError(Exception):
    """An error caused by the user's input. The CLI prints it as one line and exits non-zero."""
