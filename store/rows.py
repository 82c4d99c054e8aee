"""Turning ranked rows and decoded results into database rows (plain Python values, checked).

A *batch* of ranked rows is either a mapping of columns (name -> sequence or numpy array, all of
one length, as `training.screen` produces them) or a sequence of row mappings. Columns of
`store.schema.WINDOW_VALUES` go to their columns (a `rank` is stored as given; the writer's
`close()` corrects it over all the model's windows, see `store.writer.rank_windows`), anything
else goes to `windows.extra`.

Per-agent data, optional, is one list per window of mappings with `agent_id` (or `id`), `valid`,
`risk` (F,), and optionally `conflict_probability`, `trajectories` (K, F, 2), `probabilities` (K,):
the shape of `model.features.decode_outputs`' agents.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from store.errors import WriteError
from store.schema import WINDOW_BOOLS, WINDOW_FLOATS, WINDOW_INTS, WINDOW_TEXTS

IGNORED = frozenset({"model_sha256", "run_id", "id", "segment"})
_FLOATS, _TEXTS, _INTS, _BOOLS = (
    frozenset(c) for c in (WINDOW_FLOATS, WINDOW_TEXTS, WINDOW_INTS, WINDOW_BOOLS)
)


def _plain(v: Any) -> Any:
    """numpy scalars -> Python scalars."""
    return v.item() if hasattr(v, "item") and not isinstance(v, (list, tuple)) else v


def as_float(v: Any, what: str) -> float | None:
    v = _plain(v)
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise WriteError(f"{what}: expected a number, got {v!r}") from None
    return None if math.isnan(f) else f


def as_int(v: Any, what: str) -> int | None:
    v = _plain(v)
    if v is None:
        return None
    if isinstance(v, bool) or (isinstance(v, float) and not v.is_integer()):
        raise WriteError(f"{what}: expected an integer, got {v!r}")
    try:
        return int(v)
    except (TypeError, ValueError):
        raise WriteError(f"{what}: expected an integer, got {v!r}") from None


def as_text(v: Any, what: str) -> str | None:
    v = _plain(v)
    if v is None or v == "":
        return None
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, (str, int)):
        return str(v)
    if isinstance(v, float) and math.isnan(v):
        return None
    raise WriteError(f"{what}: expected text, got {v!r}")


def as_bool(v: Any, what: str) -> bool | None:
    v = _plain(v)
    if v is None:
        return None
    if isinstance(v, bool):
        return v
    if isinstance(v, (int, float)) and v in (0, 1):
        return bool(v)
    raise WriteError(f"{what}: expected true/false, got {v!r}")


def _json_scalar(v: Any) -> Any:
    v = _plain(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if v is None or isinstance(v, (str, int, float, bool)):
        return v
    return str(v)


def scenario_of(recording: str) -> str | None:
    """`<scenario>/<file stem>` -> scenario (the recording naming of risk_labels.recordings)."""
    return recording.split("/", 1)[0] if "/" in recording else None


def batch_rows(batch: Any) -> list[Mapping[str, Any]]:
    """A batch given as a sequence of row mappings, checked to be one."""
    if isinstance(batch, Sequence) and not isinstance(batch, (str, bytes)):
        for i, row in enumerate(batch):
            if not isinstance(row, Mapping):
                raise WriteError(f"row {i}: expected a mapping of column -> value, got {type(row).__name__}")
        return list(batch)
    raise WriteError(f"a batch is a mapping of columns or a list of rows, got {type(batch).__name__}")


def _per_value(values: list, name: str, offset: int, convert: Any) -> list:
    return [convert(v, f"row {offset + i}: {name}") for i, v in enumerate(values)]


def _float_column(col: Any, name: str, offset: int) -> list:
    try:
        arr = np.asarray(col, dtype=np.float64)
    except (TypeError, ValueError):
        return _per_value(list(col), name, offset, as_float)  # raises, naming the first bad row
    out = arr.tolist()
    for i in np.flatnonzero(np.isnan(arr)).tolist():
        out[i] = None
    return out


def _int_column(col: Any, name: str, offset: int) -> list:
    arr = np.asarray(col)
    if arr.dtype.kind in "iu":
        return arr.tolist()
    return _per_value(arr.tolist(), name, offset, as_int)


def _text_column(col: Any, name: str, offset: int) -> list:
    values = col.tolist() if hasattr(col, "tolist") else list(col)
    if all(type(v) is str for v in values):
        return [v or None for v in values]
    return _per_value(values, name, offset, as_text)


def _bool_column(col: Any, name: str, offset: int) -> list:
    arr = np.asarray(col)
    if arr.dtype.kind == "b":
        return arr.tolist()
    return _per_value(arr.tolist(), name, offset, as_bool)


def window_rows_from_columns(batch: Mapping[str, Any], offset: int = 0) -> list[dict[str, Any]]:
    """Checked database rows of a columns batch, converted column by column (numpy where it can)."""
    names = list(batch)
    n = None
    for name in names:
        length = len(batch[name])
        if n is None:
            n = length
        elif length != n:
            raise WriteError(f"column {name!r} has {length} values, column {names[0]!r} has {n}")
    if not n:
        return []
    for key in ("recording", "start_frame"):
        if key not in batch:
            raise WriteError(f"row {offset}: column {key!r} is missing")
    cols: dict[str, list] = {}
    extra: dict[str, list] = {}
    for name in names:
        if name in IGNORED:
            continue
        col = batch[name]
        if name in _FLOATS:
            cols[name] = _float_column(col, name, offset)
        elif name in _TEXTS or name == "recording":
            cols[name] = _text_column(col, name, offset)
        elif name in _INTS or name == "start_frame":
            cols[name] = _int_column(col, name, offset)
        elif name in _BOOLS:
            cols[name] = _bool_column(col, name, offset)
        else:
            values = col.tolist() if hasattr(col, "tolist") else list(col)
            extra[str(name)] = [_json_scalar(v) for v in values]
    for i, (rec, frame) in enumerate(zip(cols["recording"], cols["start_frame"], strict=True)):
        if rec is None:
            raise WriteError(f"row {offset + i}: column 'recording' is missing")
        if frame is None:
            raise WriteError(f"row {offset + i}: column 'start_frame' is missing")
    scen = cols.get("scenario") or [None] * n
    recs = cols["recording"]
    cols["scenario"] = [s if s is not None else scenario_of(r) for s, r in zip(scen, recs, strict=True)]
    keys = list(cols)
    rows = [dict(zip(keys, vals, strict=True)) for vals in zip(*cols.values(), strict=True)]
    if extra:
        ex_keys = list(extra)
        for row, vals in zip(rows, zip(*extra.values(), strict=True), strict=True):
            row["extra"] = dict(zip(ex_keys, vals, strict=True))
    else:
        for row in rows:
            row["extra"] = None
    return rows


def window_row(row: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Checked database values of one ranked row (key, value columns, `extra`)."""
    if "recording" not in row or row["recording"] in (None, ""):
        raise WriteError(f"{where}: column 'recording' is missing")
    if "start_frame" not in row or row["start_frame"] is None:
        raise WriteError(f"{where}: column 'start_frame' is missing")
    recording = as_text(row["recording"], f"{where}: recording")
    out: dict[str, Any] = {
        "recording": recording,
        "start_frame": as_int(row["start_frame"], f"{where}: start_frame"),
        "scenario": None,
    }
    extra: dict[str, Any] = {}
    for name, value in row.items():
        if name in ("recording", "start_frame") or name in IGNORED:
            continue
        what = f"{where}: {name}"
        if name in _FLOATS:
            out[name] = as_float(value, what)
        elif name in _TEXTS:
            out[name] = as_text(value, what)
        elif name in _INTS:
            out[name] = as_int(value, what)
        elif name in _BOOLS:
            out[name] = as_bool(value, what)
        else:
            extra[str(name)] = _json_scalar(value)
    if out["scenario"] is None:
        out["scenario"] = scenario_of(recording)
    out["extra"] = extra or None
    return out


def float_array(v: Any, what: str, ndim: int) -> np.ndarray | None:
    """A contiguous float64 array of rank `ndim` (None stays None); WriteError otherwise."""
    if v is None:
        return None
    try:
        a = np.ascontiguousarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise WriteError(f"{what}: expected a {ndim}-dimensional array of numbers") from None
    if a.ndim != ndim:
        raise WriteError(f"{what}: expected a {ndim}-dimensional array of numbers, got shape {a.shape}")
    return a


def agent_row(agent: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Checked database values of one agent of a window (arrays as float64 numpy arrays)."""
    ident = agent.get("agent_id", agent.get("id"))
    agent_id = as_text(ident, f"{where}: agent_id")
    if agent_id is None:
        raise WriteError(f"{where}: agent_id is missing")
    risk = float_array(agent.get("risk"), f"{where}: risk", 1)
    finite = risk[np.isfinite(risk)] if risk is not None else np.zeros(0)
    return {
        "agent_id": agent_id,
        "valid": bool(as_bool(agent.get("valid", True), f"{where}: valid")),
        "peak_risk": float(finite.max()) if finite.size else None,
        "risk": risk,
        "conflict_probability": as_float(agent.get("conflict_probability"), f"{where}: conflict_probability"),
        "trajectories": float_array(agent.get("trajectories"), f"{where}: trajectories", 3),
        "probabilities": float_array(agent.get("probabilities"), f"{where}: probabilities", 1),
    }


def parse_segment_id(segment_id: str) -> tuple[str, int]:
    """(recording, start_frame) of a segment id: `<recording>@<start_frame>` (a training window's id)
    names that window; any other id is its own recording at frame 0."""
    name, sep, frame = segment_id.rpartition("@")
    if sep and name and frame.lstrip("-").isdigit():
        return name, int(frame)
    return segment_id, 0


def result_rows(result: Mapping[str, Any], dt: float) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(ranked row, agent rows) of one decoded result (`decode_outputs` / the service's runtime).

    The explanation fields are taken from the result when it carries them (`driver`,
    `counterpart`, `peak_t_s`, `conflict_probability`); otherwise the driver is the valid agent
    with the largest risk peak and `peak_t_s` the time of that peak ((f + 1) * dt)."""
    recording, start = parse_segment_id(str(result["id"]))
    agents = list(result.get("agents", []))
    row: dict[str, Any] = {
        "recording": recording,
        "start_frame": start,
        "score": result.get("score"),
        "n_agents": sum(1 for a in agents if a.get("valid", True)),
    }
    best, best_f, best_v = None, None, -math.inf
    for a in agents:
        if not a.get("valid", True):
            continue
        risk = a.get("risk")
        risk = risk.tolist() if hasattr(risk, "tolist") else list(risk or [])
        for f, v in enumerate(risk):
            if v is not None and v > best_v:
                best, best_f, best_v = a, f, v
    if best is not None:
        row["driver"] = str(best.get("id", best.get("agent_id")))
        row["peak_t_s"] = (best_f + 1) * dt
    for name in ("driver", "counterpart", "peak_t_s", "conflict_probability"):
        if result.get(name) is not None:
            row[name] = result[name]
    return row, agents
