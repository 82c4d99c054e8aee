"""`riskscreen serve`: one option per ServiceConfig knob (also settable as RISKSCREEN_<KNOB>).

The options are generated from ServiceConfig's fields so the CLI, the env vars and the config
cannot disagree; heavy imports (onnxruntime, uvicorn, grpc) happen inside the command.
"""

from __future__ import annotations

import inspect
import typing
from typing import Any, Optional

import typer

from service.config import ServiceConfig, env_var, knob_help, knob_names, knob_type

SERVE_HELP = """Serve the predictor over HTTP (POST /score, /docs) and gRPC (riskscreen.v1.RiskScorer).

With no arguments it serves the bundled model on 127.0.0.1:8000 (HTTP) and :50051 (gRPC).
Every option can also be set by an environment variable (shown with each option); the command
line wins over the environment, which wins over --config (a TOML file of the same keys).
List-valued options take comma-separated values, e.g. --agent-buckets 8,12,16,24,32.
"""


def _option_type(name: str) -> Any:
    kind = knob_type(name)
    if typing.get_origin(kind) is tuple:
        return Optional[str]  # noqa: UP045 - typer needs typing.Optional here
    return Optional[kind]  # noqa: UP045


def _serve(**values: Any) -> None:
    from risk_labels.config import ConfigError
    from service.config import load_service_config

    config_path = values.pop("config", None)
    try:
        cfg = load_service_config(config_path, values)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from None
    from service.runtime import ModelLoadError
    from service.server import run

    try:
        code = run(cfg)
    except ModelLoadError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    except (OSError, FileNotFoundError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if code:
        raise typer.Exit(code)


def _build_serve_command():
    params = [
        inspect.Parameter(
            "config",
            inspect.Parameter.KEYWORD_ONLY,
            annotation=Optional[str],  # noqa: UP045
            default=typer.Option(
                None, "--config", help="TOML file of service settings (same keys as the options)"
            ),
        )
    ]
    annotations: dict[str, Any] = {"config": Optional[str], "return": None}  # noqa: UP045
    defaults = ServiceConfig()
    for name in knob_names():
        flag = "--" + name.replace("_", "-")
        kind = knob_type(name)
        # the option itself defaults to None (unset: env / --config / ServiceConfig decide), so the
        # help states ServiceConfig's default
        value = getattr(defaults, name)
        # a switch that is off by default needs no --no- form (and a narrower help column: 80-column
        # terminals then show each default whole)
        decls = [f"{flag}/--no-{name.replace('_', '-')}"] if kind is bool and value else [flag]
        if isinstance(value, tuple):
            shown = ",".join(map(str, value))
        else:
            shown = (str(value).lower() if kind is bool else str(value)) or "none"
        text = f"{knob_help(name)} (env {env_var(name)})"
        if "default:" not in knob_help(name):  # the model's help already says which
            text = f"{knob_help(name)} (default: {shown}; env {env_var(name)})"
        option = typer.Option(None, *decls, help=text, show_default=False)
        params.append(
            inspect.Parameter(
                name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=_option_type(name)
            )
        )
        annotations[name] = _option_type(name)

    def serve(**values: Any) -> None:
        _serve(**values)

    serve.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    serve.__annotations__ = annotations
    serve.__doc__ = SERVE_HELP
    return serve


def register(app: typer.Typer) -> None:
    """Add `serve` to the `riskscreen` app."""
    app.command("serve", help=SERVE_HELP)(_build_serve_command())


def main() -> None:
    """`python -m service`: the serve command alone (what the container runs)."""
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, no_args_is_help=True)

    @app.callback()
    def _group() -> None:
        """riskscreen scoring service."""

    register(app)
    app(prog_name="riskscreen")
