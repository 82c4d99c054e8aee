"""What every stage's CLI shares: one-line errors with exit code 2, config loading, input checks.

It lives in `risk_labels`, the most upstream package, so every stage (risk_labels, training,
service) may import it without breaking the one-way import rule. typer only: importing it costs
nothing, and command modules keep their heavy imports inside the command functions.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any, TypeVar

import typer
from typer.core import TyperCommand

T = TypeVar("T")

RECORDING_PATHS_HELP = (
    "Recording files (csv / csv.gz, INTERACTION or INTERPRET case format) or folders searched recursively."
)
REQUIRE_MAPS_HELP = "Stop (exit 2) when a scenario has no <scenario>.osm map, instead of warning."


class PlainUsageCommand(TyperCommand):
    """Usage lines in the usual notation, `riskscreen label [OPTIONS] PATHS...`, instead of this
    typer's `{paths}...` for required arguments (optional ones stay in brackets)."""

    def collect_usage_pieces(self, ctx) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for param in self.get_params(ctx):
            if param.param_type_name != "argument":
                pieces.extend(param.get_usage_pieces(ctx))
                continue
            name = (param.metavar or param.name or "").upper()
            name = name if param.required else f"[{name}]"
            pieces.append(name + ("..." if param.nargs != 1 else ""))
        return pieces


def fail(message: str) -> typer.Exit:
    """Print `Error: message` in red on stderr (no traceback); return the exit (code 2) to raise."""
    typer.secho(f"Error: {message}", err=True, fg="red")
    return typer.Exit(code=2)


def warn(message: str) -> None:
    """Print `Warning: message` in yellow on stderr (the run goes on)."""
    typer.secho(f"Warning: {message}", err=True, fg="yellow")


def check_maps(missing: dict[str, int], require_maps: bool) -> None:
    """Warn once per scenario without a map ({scenario: files}); with `--require-maps`, exit 2."""
    if not missing:
        return
    listed = ", ".join(f"{s} ({n} file{'s' if n != 1 else ''})" for s, n in missing.items())
    if require_maps:
        raise fail(f"--require-maps: no <scenario>.osm map for {listed}")
    for scenario, n in missing.items():
        warn(f"no map for scenario {scenario}: its {n} file{'s' if n != 1 else ''} get windows without "
             "polylines (recorded in the shard metadata; --require-maps makes this an error)")


def load_stage_config(cls: type[T], config: Path | None, overrides: Iterable[str] | None = None,
                      **flags: Any) -> T:
    """`cls` defaults <- TOML file `config` <- `--set KEY=VALUE` overrides <- explicit CLI flags
    (those not None); a bad file, key or value exits with code 2 naming it."""
    from risk_labels.config import ConfigError, load_config, parse_override

    try:
        pairs = dict(parse_override(o) for o in overrides or ())
        pairs.update({k: v for k, v in flags.items() if v is not None})
        return load_config(cls, config, pairs)
    except ConfigError as exc:
        raise fail(f"config: {exc}") from None


def require_inputs(paths: Iterable[Path] = (), *, maps: Path | None = None,
                   labels: Path | None = None) -> None:
    """Exit with code 2 unless every PATH exists, `--maps` (if given) is a folder and `--labels`
    (if given) is a file."""
    for p in paths:
        if not p.exists():
            raise fail(f"{p}: no such file or folder")
    if maps is not None and not maps.is_dir():
        raise fail(f"--maps {maps}: not a folder")
    if labels is not None and not labels.is_file():
        raise fail(f"--labels {labels}: no such file")
