"""The thin typer command-line app. Each sub-module registers its commands; logic lives in the API."""
from __future__ import annotations

import sys

import typer

from ..errors import AnimateMeError

app = typer.Typer(
    name="animateme",
    help="AnimateMe: 4D facial expressions via diffusion models on meshes.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

from . import data as _data  # noqa: E402
from . import train as _train  # noqa: E402
from . import generate as _generate  # noqa: E402
from . import evaluate as _evaluate  # noqa: E402
from . import texture as _texture  # noqa: E402
from . import template as _template  # noqa: E402
from . import view as _view  # noqa: E402

for _mod in (_data, _train, _generate, _evaluate, _texture, _template, _view):
    _mod.register(app)


def _click_errors() -> tuple[tuple, tuple]:
    """Usage-error and abort classes of click and of the click copy newer typers carry."""
    import click

    usage, abort = {click.exceptions.UsageError}, {click.exceptions.Abort}
    try:
        from typer._click import exceptions as tce  # typer >= 0.25 vendors click
    except ImportError:
        pass
    else:
        usage.add(tce.UsageError)
        if hasattr(tce, "Abort"):
            abort.add(tce.Abort)
    return tuple(usage), tuple(abort)


def main(argv: list[str] | None = None) -> None:
    """Entry point: bad input becomes one line on stderr and exit status 2."""
    from ..threads import early_configure

    early_configure(sys.argv[1:] if argv is None else argv)  # before anything imports torch
    usage_errors, aborts = _click_errors()
    try:
        rc = app(args=argv, standalone_mode=False, prog_name="animateme")
    except usage_errors as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":   # `animateme` / `animateme data` alone: the help
            exc.show()
            sys.exit(exc.exit_code)
        # a flag typer could not parse (`--frames x`, an unknown option): one line, like our own errors
        cmd = exc.ctx.command_path if exc.ctx is not None else "animateme"
        print(f"error: {cmd}: {exc.format_message()} (see {cmd} --help)", file=sys.stderr)
        sys.exit(2)
    except aborts:
        print("error: interrupted (Ctrl-C); outputs of this run were not written", file=sys.stderr)
        sys.exit(130)
    except AnimateMeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except OSError as exc:  # a path the checks did not foresee: still one line naming it
        where = exc.filename if exc.filename is not None else "output"
        print(f"error: {where}: {exc.strerror or exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("error: interrupted (Ctrl-C); outputs of this run were not written", file=sys.stderr)
        sys.exit(130)
    sys.exit(rc if isinstance(rc, int) else 0)   # as click's standalone mode: SystemExit on success too


@app.callback()
def _root() -> None:
    """AnimateMe: 4D facial expressions via diffusion models on meshes."""
