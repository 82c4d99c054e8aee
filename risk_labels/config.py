"""Typed configuration: frozen dataclasses with documented defaults, overridable from TOML and CLI.

Every stage keeps its tunables in one config object built from these helpers, so a constant has
exactly one home. `load_config(RiskLabelConfig, "risk.toml", {"drf.H0": 2.0})` applies the TOML
file, then dotted overrides, and rejects unknown keys or values of the wrong type by name.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration key or value is invalid; the message names the key."""


def _coerce(value: Any, annotation: Any, key: str) -> Any:
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {type(value).__name__}")
        return _build(annotation, value, key + ".")
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, args[0], key)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {type(value).__name__}")
        _, vt = typing.get_args(annotation)
        return {str(k): _coerce(v, vt, f"{key}.{k}") for k, v in value.items()}
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {type(value).__name__}")
        args = typing.get_args(annotation)
        inner = args[0] if args else Any
        return tuple(_coerce(v, inner, f"{key}[{i}]") for i, v in enumerate(value))
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return int(value)
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    return value


def _build(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown key {prefix}{unknown[0]} (known: {', '.join(sorted(names))})")
    base = cls()
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            current = getattr(base, f.name)
            value = data[f.name]
            if dataclasses.is_dataclass(current) and isinstance(value, dict):
                merged = dataclasses.asdict(current)
                merged.update(value)
                value = merged
            kwargs[f.name] = _coerce(value, hints[f.name], prefix + f.name)
    return cls(**kwargs)


def _set_dotted(tree: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = tree
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{dotted}: {p} is not a table")
    node[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """Parse a CLI override `section.key=value`, the value in TOML syntax (bare words = strings)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected KEY=VALUE")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip(), value


def load_config(cls: type[T], path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> T:
    """Defaults from `cls`, then the TOML file at `path`, then dotted `overrides`."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {p} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {p}: {exc}") from None
    for key, value in (overrides or {}).items():
        _set_dotted(data, key, value)
    return _build(cls, data)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config (for model cards and logs)."""
    return dataclasses.asdict(cfg)


def config_hash(cfg: Any) -> str:
    """Short stable hash of a config dataclass (JSON of its fields, sorted keys): the identity a
    label table or a cache shard records of the config that produced it."""
    import hashlib
    import json

    text = json.dumps(config_to_dict(cfg), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --------------------------------------------------------------------------------------------
# The risk-label stage's config. Section owners: drf/cost/grid -> integrated risk, podar -> PODAR,
# ssm -> surrogate safety measures. Units in the comments; values justified in docs/RISK_MODEL.md.
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DRFConfig:
    """Improved Driver Risk Field (Kolekar et al. 2020, design section 3); see docs/RISK_MODEL.md.

    The defaults are calibrated against FLUID conflicts on training files only
    (`bench/calibrate_risk.py`, docs/RISK_MODEL.md); the paper's starting constants are
    `configs/risk_paper.toml`.
    """

    H0: float = 1.0  # field height for 0 < s <= s_min (dimensionless; a pure scale)
    s_min: float = 1.545  # m, distance ahead of the bumper below which the height is flat (paper 1)
    d_s: float = 5.467  # look-ahead gain: s_max = d_s * v_tilde^gamma_s, m with v in m/s (paper 3)
    gamma_s: float = 0.6518  # exponent of the look-ahead law (paper 1 = constant look-ahead time)
    v0: float = 1.502  # m/s, softplus speed floor (paper 2)
    k: float = 0.5  # s/m, softplus sharpness (paper 2)
    beta_w: float = 0.006168  # m/m, field width growth with distance (paper 0.05)
    w0: float = 0.9142  # m, field width (sigma) at the bumper (paper 1)
    k_in: float = 0.3877  # 1/rad, width growth with |steer| * s on the inside of the turn (paper 0.3)
    k_out: float = 0.288  # 1/rad, width growth with |steer| * s on the outside of the turn (paper 1.4)
    wheelbase: float = 2.7  # m, for the steering angle delta = atan(kappa * wheelbase)
    kappa_max: float = 0.2  # 1/m, clip of the path curvature (5 m turning radius)
    curvature_min_travel: float = 2.0  # m, heading change is measured over at least this distance
    curvature_min_frames: int = 3  # frames, ... and over at least this many frames
    curvature_max_frames: int = 20  # frames, look back at most this far (else curvature 0)
    width_sigmas: float = 4.0  # field cut (continuously) at |t| = width_sigmas * sigma(s)

    def __post_init__(self) -> None:
        for name in ("H0", "s_min", "d_s", "gamma_s", "v0", "k", "w0", "wheelbase", "width_sigmas"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"drf.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("beta_w", "k_in", "k_out", "kappa_max", "curvature_min_travel"):
            if getattr(self, name) < 0:
                raise ConfigError(f"drf.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.d_s * self.v0**self.gamma_s <= self.s_min:
            raise ConfigError("drf: the shortest look-ahead d_s * v0^gamma_s must exceed s_min")
        if not 1 <= self.curvature_min_frames <= self.curvature_max_frames:
            raise ConfigError("drf: need 1 <= curvature_min_frames <= curvature_max_frames")


@dataclasses.dataclass(frozen=True)
class CostConfig:
    """Dynamic cost of obstacles (design section 3); see docs/RISK_MODEL.md. Calibrated defaults
    (the paper's starting constants in comments and in `configs/risk_paper.toml`)."""

    C_base: float = 1.0  # cost of any obstacle, whatever its motion (dimensionless)
    w_b: float = 3.0  # weight of the base term (paper 1)
    w_a: float = 0.0  # weight of ln(1 + 0.5 M |v_j|^2) (kinetic energy of the obstacle, J) (paper 0.1)
    w_r: float = 0.25  # weight of ln(1 + 0.25 M |v_j - v_i|^2) (relative kinetic energy, J) (paper 0.5)
    sigma_c: float = 0.6354  # m, Gaussian diffusion of the obstacle cost beyond its box (paper 1)
    support_sigmas: float = 4.0  # cost is 0 beyond this many sigma_c from the box (exp(-8) = 3e-4)
    aggregation: str = "sum"  # R_i over obstacles: "sum" of C_ij I_ij (the design) or their "max"
    masses_kg: dict[str, float] = dataclasses.field(
        default_factory=lambda: {
            "car": 1500.0, "truck": 10000.0, "bus": 10000.0, "motorcycle": 250.0,
            "bicycle": 90.0, "pedestrian": 70.0,
        }
    )

    def __post_init__(self) -> None:
        if not self.sigma_c > 0 or not self.support_sigmas > 0:
            raise ConfigError("cost.sigma_c and cost.support_sigmas must be > 0")
        if self.aggregation not in ("sum", "max"):
            raise ConfigError(f"cost.aggregation must be sum or max, got {self.aggregation!r}")
        for name, m in self.masses_kg.items():
            if not m > 0:
                raise ConfigError(f"cost.masses_kg.{name} must be > 0, got {m!r}")


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """Quadrature of the integrated risk: a lattice in each obstacle's box frame (docs/RISK_MODEL.md)."""

    step: float = 0.5  # m, lattice step along and across the obstacle's box (convergence: docs/RISK_MODEL.md)
    chunk_points: int = 65_536  # lattice points evaluated at once (0.5 MB per temporary: stays in cache)

    def __post_init__(self) -> None:
        if not self.step > 0:
            raise ConfigError(f"grid.step must be > 0, got {self.step!r}")
        if self.chunk_points < 1:
            raise ConfigError(f"grid.chunk_points must be >= 1, got {self.chunk_points!r}")


@dataclasses.dataclass(frozen=True)
class PodarConfig:
    """PODAR (Chen et al.), after the official PODAR_v0.0.2 code (risk_labels/podar.py)."""

    horizon_s: float = 4.0  # s, prediction horizon (41 states with step_s = 0.1)
    step_s: float = 0.1  # s, prediction step
    distance_decay: float = 1.94  # 1/m, risk_k ~ exp(-distance_decay * d_k)
    time_decay: float = 1.04  # 1/s, risk_k ~ exp(-time_decay * t_k)
    dv_weight: float = 0.7  # weight of the bumper-projected relative speed in v'
    speed_weight: float = 0.3  # weight of the speed sum v_ego + v_obj in v'
    damage_gain: float = 0.05  # damage = gain * (m_e s_e + m_o s_o) * v' |v'|
    # masses in tonnes and sensitivities by type; the design fixes car, truck, bicycle and
    # pedestrian; bus follows truck, motorcycle is a light vulnerable road user (our choice)
    masses_t: dict[str, float] = dataclasses.field(
        default_factory=lambda: {
            "car": 1.8, "truck": 4.5, "bus": 4.5, "motorcycle": 0.3, "bicycle": 0.09, "pedestrian": 0.07,
        }
    )
    sensitivity: dict[str, float] = dataclasses.field(
        default_factory=lambda: {
            "car": 1.0, "truck": 1.0, "bus": 1.0, "motorcycle": 50.0, "bicycle": 50.0, "pedestrian": 50.0,
        }
    )
    # ordered pairs evaluated per vectorised chunk (bounds memory: ~chunk_pairs * 41 * 8 B per array);
    # pair culling itself is exact (bounds, see podar.py), so there is no distance cut-off to tune
    chunk_pairs: int = 4_000


@dataclasses.dataclass(frozen=True)
class SSMConfig:
    """Surrogate safety measures: box-aware 2D TTC, THW, DRAC, predicted PET (risk_labels/ssm.py)."""

    ttc_horizon_s: float = 10.0  # s, TTC beyond this is reported as inf
    # m, the THW corridor's half-width is the ego's half-width plus this margin: a box counts as a
    # leader when it reaches within this distance of the lines of the ego's sides. 0.5 m keeps
    # offset leaders in the same lane (lanes ~3.5 m, cars ~1.8-2.2 m leave ~1.5 m to the
    # adjacent lane) and drops cars in the adjacent lane.
    thw_half_width: float = 0.5
    stopped_speed: float = 0.1  # m/s, an ego slower than this has THW = inf
    pet_horizon_s: float = 10.0  # s, predicted PET sweeps both boxes this far ahead
    chunk_pairs: int = 100_000  # pairs evaluated per vectorised chunk (bounds memory)


@dataclasses.dataclass(frozen=True)
class RiskLabelConfig:
    """Everything `riskscreen label` can tune."""

    drf: DRFConfig = dataclasses.field(default_factory=DRFConfig)
    cost: CostConfig = dataclasses.field(default_factory=CostConfig)
    grid: GridConfig = dataclasses.field(default_factory=GridConfig)
    podar: PodarConfig = dataclasses.field(default_factory=PodarConfig)
    ssm: SSMConfig = dataclasses.field(default_factory=SSMConfig)
