"""CLI commands: generate. Parses arguments and calls the Python API; no logic here."""
from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Attach this module's commands to the main app."""
    return None
