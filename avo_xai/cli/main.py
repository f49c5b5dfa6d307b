"""The ``avo-xai`` command: a click group whose subcommands are imported on first use."""

from __future__ import annotations

import importlib
import os
import sys
import warnings

os.environ.setdefault("MPLBACKEND", "Agg")  # the CLI only writes files; never open a window

import click

from avo_xai import __version__
from avo_xai.errors import AvoXaiError

# name -> "module:attribute"; modules are imported only when their command runs, so that
# `avo-xai --help` does not pay for importing torch.
COMMANDS: dict[str, str] = {
    "synth": "avo_xai.cli.synth_cmd:synth",
    "metrics": "avo_xai.cli.metrics_cmd:metrics",
    "train": "avo_xai.cli.train_cmd:train",
    "evaluate": "avo_xai.cli.evaluate_cmd:evaluate",
    "export": "avo_xai.cli.export_cmd:export",
    "zoo": "avo_xai.cli.zoo_cmd:zoo",
    "saliency": "avo_xai.cli.saliency_cmd:saliency",
    "loss": "avo_xai.cli.loss_cmd:loss",
    "consistency": "avo_xai.cli.consistency_cmd:consistency",
    "segment": "avo_xai.cli.segment_cmd:segment",
    "trust": "avo_xai.cli.trust_cmd:trust",
    "scenarios": "avo_xai.cli.scenarios_cmd:scenarios",
    "report": "avo_xai.cli.report_cmd:report",
    "demo": "avo_xai.cli.demo_cmd:demo",
}


class LazyGroup(click.Group):
    """A click group that resolves subcommands from :data:`COMMANDS` lazily."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(COMMANDS))

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name in COMMANDS:
            module_name, attr = COMMANDS[name].split(":")
            return getattr(importlib.import_module(module_name), attr)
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
