"""The `riskscreen` command: one typer app, each stage registering its own subcommands.

Stage CLI modules import their heavy dependencies (torch, onnxruntime) inside the command
functions, so `riskscreen --help` is fast and `riskscreen serve` works without torch installed.
"""

from __future__ import annotations

import importlib

import typer

from risk_labels.cli_common import PlainUsageCommand
from riskscreen import __version__


class _App(typer.Typer):
    """The app whose commands (registered by each stage) print usage lines as `PATHS...`."""

    def command(self, *args, **kwargs):
        kwargs.setdefault("cls", PlainUsageCommand)
        return super().command(*args, **kwargs)


app = _App(
    name="riskscreen",
    help=(
        "Screen naturalistic driving logs for safety-critical scenarios.\n\n"
        "Pipeline: label (physics risk) -> build-cache -> train -> export (ONNX) -> serve / screen -> report."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"riskscreen {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: bool = typer.Option(False, "--version", "-V", callback=_print_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """Screen naturalistic driving logs for safety-critical scenarios."""

STAGE_CLI_MODULES = (
    "risk_labels.cli",
    "training.cache_cli",
    "training.train_cli",
    "training.screen_cli",
    "service.cli",
    "store.cli",
)

for _module in STAGE_CLI_MODULES:
    importlib.import_module(_module).register(app)


def main() -> None:
    app()
