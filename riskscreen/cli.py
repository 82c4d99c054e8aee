"""The `riskscreen` command: one typer app, each stage registering its own subcommands.

Stage CLI modules import their heavy dependencies (torch, onnxruntime) inside the command
functions, so `riskscreen --help` is fast and `riskscreen serve` works without torch installed.
"""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="riskscreen",
    help=(
        "Screen naturalistic driving logs for safety-critical scenarios.\n\n"
        "Pipeline: label (physics risk) -> build-cache -> train -> export (ONNX) -> serve / screen -> report."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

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
