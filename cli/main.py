"""`gbev`: the command line of gaussianbev. Each verb lives in its own module and registers here."""

from __future__ import annotations

import sys
import warnings
from typing import Annotated

import typer
from typer.core import TyperCommand, TyperGroup

from gaussianbev import __version__
from gaussianbev.runtime.errors import GbevWarning, ParameterError, UserError, WriteError

from . import (
    bag_cmd,
    bench_cmd,
    demo_cmd,
    eval_cmd,
    export_cmd,
    infer_cmd,
    nuscenes_cmd,
    quantize_cmd,
    synth_cmd,
    train_cmd,
)
from .options import flag_for, rewrite_aliases


class _PlainHelp:
    """Boolean flags (--help included) show as plain flags in rich help, without typer's `<bool>` type column."""

    def get_params(self, ctx):
        params = super().get_params(ctx)
        for p in params:
            if getattr(p, "is_flag", False) and p.metavar is None:
                p.metavar = ""
        return params


class _Command(_PlainHelp, TyperCommand):
    def parse_args(self, ctx, args):
        """Deprecated spellings (cli/options.py ALIASES) become their new flags, with one note each."""
        def note(old: str, new: str) -> None:
            typer.secho(f"deprecated: {old} is now {new} (the old spelling goes in a later release)",
                        fg=typer.colors.YELLOW, err=True)

        return super().parse_args(ctx, rewrite_aliases(self.name or "", list(args), note))


class _Group(_PlainHelp, TyperGroup):
    pass


app = typer.Typer(
    cls=_Group,
    name="gbev",
    help="GaussianBeV: multi-camera bird's-eye-view segmentation. Train in torch, export to ONNX, "
    "run torch-free.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"gbev (gaussianbev) {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", metavar="", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """GaussianBeV: multi-camera bird's-eye-view segmentation."""


for _module in (synth_cmd, train_cmd, eval_cmd, export_cmd, infer_cmd, bench_cmd, demo_cmd, quantize_cmd, nuscenes_cmd,
                bag_cmd):
    _module.register(app)
for _info in app.registered_commands:
    _info.cls = _Command if _info.cls in (None, TyperCommand) else _info.cls


def _verb(argv: list[str]) -> str | None:
    return next((a for a in argv if not a.startswith("-")), None)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Runtime warnings (`GbevWarning`) as one `warning:` line; others as Python shows them."""
    if issubclass(category, GbevWarning):
        typer.secho(f"warning: {message}", fg=typer.colors.YELLOW, err=True)
    else:
        _python_showwarning(message, category, filename, lineno, file, line)


_python_showwarning = warnings.showwarning


def _log_warnings_as_lines() -> None:
    """The runtime's logged warnings (e.g. a regenerated cache file) as the same `warning:` lines."""
    import logging

    class _Stderr(logging.StreamHandler):
        """Writes to sys.stderr as it is when a line is logged (redirected, captured), not as it was at set-up."""

        @property
        def stream(self):
            return sys.stderr

        @stream.setter
        def stream(self, value):
            pass

    logger = logging.getLogger("gaussianbev")
    if not logger.handlers:
        handler = _Stderr()
        handler.setFormatter(logging.Formatter("warning: %(message)s"))
        handler.setLevel(logging.WARNING)
        logger.addHandler(handler)


def main() -> None:
    """Console entry point: user mistakes become one line on stderr and exit code 2."""
    warnings.showwarning = _show_warning
    _log_warnings_as_lines()
    try:
        app()
    except ParameterError as e:  # the runtime names its parameter (`threads`); a user typed the flag
        typer.secho(f"error: {e.message_for(flag_for(_verb(sys.argv[1:]), e.param))}", fg=typer.colors.RED, err=True)
        sys.exit(2)
    except UserError as e:
        typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.secho("interrupted", err=True)
        sys.exit(130)
    except SystemExit as e:
        if e.code == 130 and _caused_by_interrupt(e):  # typer turns Ctrl-C into a silent exit 130
            typer.secho("interrupted", err=True)
        raise
    except OSError as e:  # a write that no check foresaw: no room, a read-only or vanished filesystem
        if e.errno not in WriteError.STOP_ERRNOS:
            raise
        where = f"{e.filename}: " if e.filename else ""
        typer.secho(f"error: {where}cannot write ({e.strerror or e})", fg=typer.colors.RED, err=True)
        sys.exit(2)


def _caused_by_interrupt(e: BaseException) -> bool:
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False
