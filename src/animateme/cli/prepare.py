"""CLI command `animateme data prepare` (registered onto the `data` sub-app by cli/data.py)."""
from __future__ import annotations

import typer


def register_data(data_app: typer.Typer) -> None:
    """Attach `prepare` to the `data` sub-app."""
    return None
