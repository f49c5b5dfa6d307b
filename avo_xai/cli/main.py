"""The ``avo-xai`` command: a click group whose subcommands are imported on first use."""

from __future__ import annotations

import importlib
import os
import pkgutil
import sys
import warnings

os.environ.setdefault("MPLBACKEND", "Agg")  # the CLI only writes files; never open a window

import click

from avo_xai import __version__
from avo_xai.errors import AvoXaiError

def _command_modules() -> dict[str, str]:
    """Every command of the package: each ``avo_xai/cli/NAME_cmd.py`` defines the click command
    ``NAME`` (``-`` for ``_`` in the command's name). Command modules import nothing heavy at
    the top, so listing them for ``--help`` stays fast; a new command is one file here."""
    import avo_xai.cli

    return {info.name.removesuffix("_cmd").replace("_", "-"): f"avo_xai.cli.{info.name}"
            for info in pkgutil.iter_modules(avo_xai.cli.__path__) if info.name.endswith("_cmd")}


class LazyGroup(click.Group):
    """A click group whose subcommands are the package's command modules, imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(_command_modules()))

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        modules = _command_modules()
        if name in modules:
            return getattr(importlib.import_module(modules[name]), name.replace("-", "_"))
        return super().get_command(ctx, name)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="avo-xai")
def cli() -> None:
    """Explain learned visual odometry: saliency, loss traces, salient-category consistency."""


_PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """avo-xai's own warnings as one line like its errors; other libraries' as Python shows them."""
    if os.path.abspath(filename).startswith(_PACKAGE_DIR + os.sep):
        click.echo(f"avo-xai: warning: {message}", err=True)
    else:
        (file or sys.stderr).write(warnings.formatwarning(message, category, filename, lineno, line))


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the CLI, turning :class:`AvoXaiError` into one line and exit code 1."""
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        return _run(argv)


def _run(argv: list[str] | None) -> int:
    try:
        cli.main(args=argv, prog_name="avo-xai", standalone_mode=False)
    except AvoXaiError as err:
        click.echo(f"avo-xai: error: {err}", err=True)
        return err.exit_code
    except click.exceptions.Abort:
        click.echo("avo-xai: aborted", err=True)
        return 130
    except click.ClickException as err:
        err.show()
        return err.exit_code
    except click.exceptions.Exit as err:
        return err.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(main())
