"""Load and validate INTERACTION recordings (and INTERPRET cases) into dense `Recording`s.

Parsing goes through pyarrow's multithreaded CSV reader (plain or gzip), so loading the whole
corpus costs seconds, not minutes. A file that pyarrow cannot convert (a stray word in a numeric
column, a row with the wrong number of fields) is re-read by a slow, line-exact Python parser so
the error can name the line. Every row is then validated with array operations; a corrupt row is
never labelled silently: it raises `RecordingError` (file, line, column, reason), or with
`skip_bad_rows=True` it is dropped and counted in `Recording.skipped_rows`.

INTERACTION leaves heading, length and width empty for pedestrians/bicycles; for those agent
types (only) the heading is taken from the velocity direction and the size from
`DEFAULT_VRU_SIZE_M`.
"""

from __future__ import annotations

import csv
import gzip
import io
import re
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from risk_labels.types import AGENT_TYPES, AgentStates, Recording, normalise_agent_type

ID_COLUMNS: tuple[str, ...] = ("track_id", "frame_id")
FLOAT_COLUMNS: tuple[str, ...] = ("x", "y", "vx", "vy", "psi_rad", "length", "width")
REQUIRED_COLUMNS: tuple[str, ...] = ("track_id", "frame_id", "agent_type", *FLOAT_COLUMNS)
OPTIONAL_INT_COLUMNS: tuple[str, ...] = ("timestamp_ms",)
CASE_COLUMN = "case_id"

DEFAULT_VRU_SIZE_M: dict[str, tuple[float, float]] = {
    "bicycle": (1.8, 0.6),
    "pedestrian": (0.5, 0.5),
    "motorcycle": (2.2, 0.8),
}
"""(length, width) in m used when INTERACTION leaves a vulnerable road user's size empty."""

VRU_HEADING_MIN_SPEED = 0.2
"""m/s: below this a VRU's velocity direction is noise, so its last heading is kept."""

_CASE_SUFFIX = re.compile(r"_(train|val|test|validation)$")

# what a truncated or corrupt file (gzip stream, bytes) raises while it is being read
_READ_ERRORS = (OSError, EOFError, UnicodeDecodeError, zlib.error)


class RecordingError(ValueError):
    """A recording file is malformed; names the file, the 1-based line and the column."""

    def __init__(self, path: str | Path, line: int | None, column: str | None, reason: str) -> None:
        self.path = str(path)
        self.line = line
        self.column = column
        self.reason = reason
        where = self.path if line is None else f"{self.path}, line {line}"
        if column is not None:
            where += f", column {column!r}"
        super().__init__(f"{where}: {reason}")

    def __reduce__(self):
        # rebuilt from its four fields, so it crosses process pools intact (labelling workers)
        return type(self), (self.path, self.line, self.column, self.reason)


def _unreadable(path: Path, exc: BaseException) -> RecordingError:
    """The RecordingError for a file that cannot be read through (corrupt gzip, bad bytes)."""
    kind = "corrupt or truncated gzip data" if path.name.endswith(".gz") else "unreadable bytes"
    name = "zlib.error" if isinstance(exc, zlib.error) else type(exc).__name__
    return RecordingError(path, None, None, f"cannot read file: {kind} ({name}: {exc})")


def _plain(value) -> str:
    """A number as it would be written in the CSV (no numpy repr such as np.float64(-4.2))."""
    v = float(value)
    return str(int(v)) if v.is_integer() and abs(v) < 1e15 else repr(v)


@dataclass
class _Rows:
    """Parsed rows of one file as flat arrays, plus the file line of each row."""

    columns: dict[str, np.ndarray]  # ints as int64, floats as float64 (NaN = missing), str as object
    line: np.ndarray  # (R,) int64, 1-based line in the (decompressed) file
    bad: np.ndarray  # (R,) bool, rows already known to be bad (unparsable)
    first_bad: tuple[int, str | None, str] | None  # (line, column, reason) of the first parse error
    unparsable_lines: list[tuple[int, str]]  # rows that could not even be split into fields


def recording_name(path: str | Path) -> tuple[str, str]:
    """`(name, scenario)` of a recording file: `"<parent folder>/<stem>"` and the parent folder."""
    p = Path(path)
    scenario = p.parent.name or "recording"
    return f"{scenario}/{_stem(p)}", scenario


def _stem(p: Path) -> str:
    name = p.name
    for suffix in (".csv.gz", ".csv"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return p.stem


def _open_text(path: Path) -> io.TextIOBase:
    if path.name.endswith(".gz"):
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", newline="")
    return open(path, encoding="utf-8", newline="")


def read_header(path: str | Path) -> list[str]:
    """Column names of a csv / csv.gz file (raises RecordingError when unreadable or empty)."""
    p = Path(path)
    try:
        with _open_text(p) as fh:
            first = fh.readline()
    except FileNotFoundError:
        raise RecordingError(p, None, None, "file does not exist") from None
    except IsADirectoryError:
        raise RecordingError(p, None, None, "is a folder, not a recording file") from None
    except _READ_ERRORS as exc:
        raise _unreadable(p, exc) from None
    if not first.strip():
        raise RecordingError(p, 1, None, "empty file (no header)")
    return [c.strip() for c in next(csv.reader([first]))]


def _check_header(path: Path, header: list[str]) -> bool:
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise RecordingError(
            path, 1, missing[0], f"missing column; the header needs {', '.join(REQUIRED_COLUMNS)}"
        )
    dupes = sorted({c for c in header if header.count(c) > 1})
    if dupes:
        raise RecordingError(path, 1, dupes[0], "column appears twice in the header")
    return CASE_COLUMN in header


def _int_columns(header: list[str]) -> list[str]:
    cols = [c for c in (CASE_COLUMN, *ID_COLUMNS, *OPTIONAL_INT_COLUMNS) if c in header]
    return cols


def _read_fast(path: Path, header: list[str]) -> _Rows | None:
    """pyarrow parse; None when the file needs the line-exact slow parser."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    invalid: list[int] = []

    def on_invalid(row) -> str:
        invalid.append(1)
        return "skip"

    types = {c: pa.int64() for c in _int_columns(header)}
    types.update({c: pa.float64() for c in FLOAT_COLUMNS})
    types["agent_type"] = pa.string()
    wanted = [c for c in header if c in types]
    try:
        table = pacsv.read_csv(
            path,
            # blank lines count as invalid rows so the slow parser keeps line numbers exact
            parse_options=pacsv.ParseOptions(invalid_row_handler=on_invalid, ignore_empty_lines=False),
            convert_options=pacsv.ConvertOptions(column_types=types, include_columns=wanted),
        )
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return None  # the slow parser names the line (or the read error)
    except _READ_ERRORS as exc:
        raise _unreadable(path, exc) from None
    if invalid:
        return None
    n = table.num_rows
    cols: dict[str, np.ndarray] = {}
    bad = np.zeros(n, dtype=bool)
    for name in wanted:
        arr = table.column(name)
        if name == "agent_type":
            cols[name] = np.asarray(arr.to_pylist(), dtype=object)
        elif name in types and types[name] == pa.int64():
            if arr.null_count:
                return None  # empty id: let the slow parser name the line
            cols[name] = arr.to_numpy().astype(np.int64, copy=False)
        else:
            cols[name] = arr.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
    # No blank lines (they were sent to the slow parser), so row i sits on line i + 2.
    line = np.arange(n, dtype=np.int64) + 2
    return _Rows(cols, line, bad, None, [])


def _read_slow(path: Path, header: list[str]) -> _Rows:
    """Line-exact parser for files pyarrow rejects: finds every unparsable value with its line."""
    int_cols = set(_int_columns(header))
    index = {c: header.index(c) for c in header if c in int_cols or c in FLOAT_COLUMNS or c == "agent_type"}
    try:
        return _read_slow_rows(path, header, index, int_cols)
    except _READ_ERRORS as exc:
        raise _unreadable(path, exc) from None


def _read_slow_rows(path: Path, header: list[str], index: dict[str, int], int_cols: set[str]) -> _Rows:
    values: dict[str, list] = {c: [] for c in index}
    lines: list[int] = []
    bad: list[bool] = []
    first_bad: tuple[int, str | None, str] | None = None
    unparsable: list[tuple[int, str]] = []
    with _open_text(path) as fh:
        reader = csv.reader(fh)
        next(reader, None)
        for row in reader:
            line_no = reader.line_num
            if not row or (len(row) == 1 and not row[0].strip()):
                continue
            if len(row) != len(header):
                reason = f"expected {len(header)} fields, got {len(row)}"
                unparsable.append((line_no, reason))
                if first_bad is None:
                    first_bad = (line_no, None, reason)
                continue
            row_bad = False
            for c, i in index.items():
                raw = row[i].strip()
                if c == "agent_type":
                    values[c].append(raw)
                    continue
                if c in int_cols:
                    try:
                        v = int(raw)
                    except ValueError:
                        v = 0
                        if not row_bad and first_bad is None:
                            first_bad = (line_no, c, f"not an integer: {raw!r}")
                        row_bad = True
                else:
                    if raw == "" or raw.lower() in ("nan", "na", "null", "none"):
                        v = float("nan")
                    else:
                        try:
                            v = float(raw)
                        except ValueError:
                            v = float("nan")
                            if not row_bad and first_bad is None:
                                first_bad = (line_no, c, f"not a number: {raw!r}")
                            row_bad = True
                values[c].append(v)
            lines.append(line_no)
            bad.append(row_bad)
    cols: dict[str, np.ndarray] = {}
    for c, v in values.items():
        if c == "agent_type":
            cols[c] = np.asarray(v, dtype=object)
        elif c in int_cols:
            cols[c] = np.asarray(v, dtype=np.int64)
        else:
            cols[c] = np.asarray(v, dtype=np.float64)
    return _Rows(cols, np.asarray(lines, dtype=np.int64), np.asarray(bad, dtype=bool), first_bad, unparsable)


def _group_cummax_prev(group: np.ndarray, value: np.ndarray) -> np.ndarray:
    """For rows sorted by group: the max of `value` over the earlier rows of the same group (-1 if none)."""
    n = value.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    span = int(value.max()) + 2
    keyed = group.astype(np.int64) * span + value.astype(np.int64) + 1
    run = np.maximum.accumulate(keyed)
    prev = np.empty(n, dtype=np.int64)
    prev[0] = -1
    prev[1:] = run[:-1] - group[1:].astype(np.int64) * span - 1
    prev[prev < 0] = -1  # the running max came from an earlier group
    return prev


def _validate(
    path: Path, rows: _Rows, is_case: bool, skip_bad_rows: bool
) -> tuple[np.ndarray, dict[str, np.ndarray], int]:
    """Check every row; returns (keep mask, normalised agent types, rows skipped)."""
    cols = rows.columns
    n = rows.line.shape[0]
    problems: list[tuple[np.ndarray, str | None, object]] = []  # (row mask, column, reason or fn(i))
    if rows.bad.any():
        problems.append((rows.bad.copy(), None, None))  # reasons from the parser (first_bad)

    raw_types = cols["agent_type"]
    uniq, inverse = np.unique(raw_types.astype(str), return_inverse=True)
    normalised = []
    unknown_u = np.zeros(uniq.shape[0], dtype=bool)
    for k, name in enumerate(uniq):
        try:
            normalised.append(normalise_agent_type(name))
        except ValueError:
            normalised.append("")
            unknown_u[k] = True
    agent_type = np.asarray(normalised, dtype=object)[inverse]
    unknown = unknown_u[inverse]
    problems.append(
        (
            unknown,
            "agent_type",
            lambda i: f"unknown agent type {raw_types[i]!r} (known: {', '.join(AGENT_TYPES)})",
        )
    )

    vru = np.isin(agent_type, list(DEFAULT_VRU_SIZE_M))
    for c in FLOAT_COLUMNS:
        v = cols[c]
        missing = np.isnan(v)
        if c in ("psi_rad", "length", "width"):
            missing &= ~vru  # filled in for pedestrians / bicycles (see module docstring)
        problems.append((missing & ~rows.bad, c, "missing or NaN value"))
        problems.append((np.isinf(v), c, "infinite value"))
    for c in ("length", "width"):
        v = cols[c]
        problems.append((v <= 0, c, lambda i, c=c: f"must be positive, got {_plain(cols[c][i])}"))

    # Duplicates, then order: within each (case, track), frames must strictly increase in file order.
    bad_so_far = np.zeros(n, dtype=bool)
    for mask, _, _ in problems:
        bad_so_far |= mask
    ok = np.flatnonzero(~bad_so_far)
    case = cols[CASE_COLUMN] if is_case else np.zeros(n, dtype=np.int64)
    track, frame = cols["track_id"], cols["frame_id"]
    dup = np.zeros(n, dtype=bool)
    first_line = np.zeros(n, dtype=np.int64)  # of a duplicate: the line of the row it repeats
    order = np.zeros(n, dtype=bool)
    if ok.size:
        # a repeat of an earlier (case, track, frame), wherever it sits in the file
        by_key = ok[np.lexsort((rows.line[ok], frame[ok], track[ok], case[ok]))]
        same = ((case[by_key][1:] == case[by_key][:-1]) & (track[by_key][1:] == track[by_key][:-1])
                & (frame[by_key][1:] == frame[by_key][:-1]))
        run_start = np.maximum.accumulate(np.where(np.r_[True, ~same], np.arange(by_key.size), 0))
        repeat = by_key[1:][same]
        dup[repeat] = True
        first_line[repeat] = rows.line[by_key[run_start[1:][same]]]
        # out of order: a (non-duplicate) frame below one seen earlier in the same track
        rest = ok[~dup[ok]]
        srt = rest[np.lexsort((track[rest], case[rest]))]  # stable: keeps file order inside a track
        gkey = np.stack([case[srt], track[srt]], axis=1)
        new_group = np.ones(srt.size, dtype=bool)
        new_group[1:] = np.any(gkey[1:] != gkey[:-1], axis=1)
        gid = np.cumsum(new_group) - 1
        f = frame[srt] - frame[srt].min() if srt.size else frame[srt]
        prev = _group_cummax_prev(gid, f)
        order[srt[(f < prev) & (prev >= 0)]] = True
    problems.append(
        (
            dup,
            "frame_id",
            lambda i: f"duplicate row for (track_id={track[i]}, frame_id={frame[i]}): "
            f"lines {first_line[i]} and {rows.line[i]}",
        )
    )
    problems.append(
        (
            order,
            "frame_id",
            lambda i: f"frame_id {frame[i]} of track {track[i]} comes after a later frame (out of order)",
        )
    )

    drop = np.zeros(n, dtype=bool)
    for mask, _, _ in problems:
        drop |= mask
    skipped = int(drop.sum()) + len(rows.unparsable_lines)
    if skipped and not skip_bad_rows:
        best: tuple[int, str | None, str] | None = None
        if rows.unparsable_lines:
            line, reason = rows.unparsable_lines[0]
            best = (line, None, reason)
        for mask, column, reason in problems:
            idx = np.flatnonzero(mask)
            if not idx.size:
                continue
            i = int(idx[np.argmin(rows.line[idx])])
            line = int(rows.line[i])
            if best is not None and best[0] <= line:
                continue
            if reason is None:  # a value the parser could not read; it recorded the first one
                best = rows.first_bad or (line, None, "unparsable value")
            else:
                best = (line, column, reason(i) if callable(reason) else str(reason))
        if best is None:  # cannot happen: something was counted as skipped
            raise RecordingError(path, None, None, f"{skipped} bad rows")
        raise RecordingError(path, best[0], best[1], best[2] + " (use --skip-bad-rows to drop bad rows)")
    return ~drop, agent_type, skipped


def _forward_fill_within_groups(values: np.ndarray, gid: np.ndarray) -> np.ndarray:
    """Forward-fill NaNs inside each group (rows sorted by group, then frame); NaN before a
    group's first value. Never back-fills: a frame's value must not come from a later frame."""
    n = values.size
    pos = np.arange(n)
    starts = np.r_[0, np.flatnonzero(np.diff(gid)) + 1]
    have = ~np.isnan(values)
    last = np.maximum.accumulate(np.where(have, pos, -1))
    return np.where(last >= starts[gid], values[np.maximum(last, 0)], np.nan)


def _fill_vru(rows: dict[str, np.ndarray], agent_type: np.ndarray, gid: np.ndarray) -> None:
    """Heading from velocity and default sizes where INTERACTION leaves them empty (VRUs only).

    Causal: below VRU_HEADING_MIN_SPEED the last usable heading of the track is kept, and before
    the first one the frame's own velocity direction is used (0 when at rest)."""
    psi = rows["psi_rad"]
    missing = np.isnan(psi)
    if missing.any():
        vx, vy = rows["vx"], rows["vy"]
        usable = np.hypot(vx, vy) >= VRU_HEADING_MIN_SPEED
        cand = np.where(missing, np.where(usable, np.arctan2(vy, vx), np.nan), psi)
        filled = _forward_fill_within_groups(cand, gid)
        filled = np.where(np.isnan(filled), np.arctan2(vy, vx), filled)
        rows["psi_rad"] = np.where(missing, filled, psi)
    for c, k in (("length", 0), ("width", 1)):
        v = rows[c]
        miss = np.isnan(v)
        if miss.any():
            v = v.copy()
            v[miss] = [DEFAULT_VRU_SIZE_M[t][k] for t in agent_type[miss]]
            rows[c] = v


def _dense(
    name: str,
    scenario: str,
    rows: dict[str, np.ndarray],
    agent_type: np.ndarray,
    case_id: int | None,
    skipped: int,
) -> Recording:
    """Rows of one recording (sorted by track, frame) -> dense (A, T) arrays."""
    track, frame = rows["track_id"], rows["frame_id"]
    track_ids, first, a_idx = np.unique(track, return_index=True, return_inverse=True)
    f0 = int(frame.min())
    frame_ids = np.arange(f0, int(frame.max()) + 1, dtype=np.int64)
    t_idx = frame - f0
    shape = (track_ids.size, frame_ids.size)
    dense = {}
    for c in ("x", "y", "vx", "vy", "psi_rad"):
        arr = np.zeros(shape, dtype=np.float64)
        arr[a_idx, t_idx] = rows[c]
        dense[c] = arr
    valid = np.zeros(shape, dtype=bool)
    valid[a_idx, t_idx] = True
    return Recording(
        name=name,
        scenario=scenario,
        track_ids=track_ids.astype(np.int64),
        frame_ids=frame_ids,
        agent_type=np.asarray(agent_type[first], dtype=str),
        length=rows["length"][first].astype(np.float64),
        width=rows["width"][first].astype(np.float64),
        x=dense["x"],
        y=dense["y"],
        vx=dense["vx"],
        vy=dense["vy"],
        psi=dense["psi_rad"],
        valid=valid,
        case_id=case_id,
        skipped_rows=skipped,
    )


def _parse(path: Path, skip_bad_rows: bool) -> tuple[bool, dict[str, np.ndarray], np.ndarray, int]:
    """Parse + validate a file: (is_case, kept rows sorted by (case, track, frame), agent types, skipped)."""
    header = read_header(path)
    is_case = _check_header(path, header)
    rows = _read_fast(path, header) or _read_slow(path, header)
    keep, agent_type, skipped = _validate(path, rows, is_case, skip_bad_rows)
    cols = {c: v[keep] for c, v in rows.columns.items()}
    agent_type = agent_type[keep]
    if not cols["track_id"].size:
        raise RecordingError(
            path, None, None, "no valid data rows" + (f" ({skipped} bad rows skipped)" if skipped else "")
        )
    case = cols[CASE_COLUMN] if is_case else np.zeros(cols["track_id"].size, dtype=np.int64)
    srt = np.lexsort((cols["frame_id"], cols["track_id"], case))
    cols = {c: v[srt] for c, v in cols.items()}
    agent_type = agent_type[srt]
    case = case[srt]
    gkey = np.stack([case, cols["track_id"]], axis=1)
    gid = np.r_[0, np.cumsum(np.any(gkey[1:] != gkey[:-1], axis=1))]
    _fill_vru(cols, agent_type, gid)
    cols[CASE_COLUMN] = case
    return is_case, cols, agent_type, skipped


def case_scenario(path: str | Path) -> str:
    """Scenario of a case file from its name: `DR_USA_Intersection_GL_train` -> `DR_USA_Intersection_GL`."""
    return _CASE_SUFFIX.sub("", _stem(Path(path)))


def file_scenario(path: str | Path) -> str:
    """The scenario a file's recordings get, from its header alone: the parent folder of a
    continuous recording, the file name of a case file (as `load_recordings` names them)."""
    if CASE_COLUMN in read_header(path):
        return case_scenario(path)
    return recording_name(path)[1]


def load_recording(
    path: str | Path, *, skip_bad_rows: bool = False, scenario: str | None = None
) -> Recording:
    """Load one INTERACTION recording file (csv or csv.gz) as a dense, validated `Recording`.

    For a case-format file use `load_recordings`; this raises if the file has several cases.
    """
    recs = _load_file(Path(path), skip_bad_rows=skip_bad_rows, scenario=scenario)
    if len(recs) != 1:
        raise RecordingError(path, None, CASE_COLUMN, f"file holds {len(recs)} cases; use load_recordings")
    return recs[0]


def _load_file(path: Path, *, skip_bad_rows: bool, scenario: str | None = None) -> list[Recording]:
    is_case, cols, agent_type, skipped = _parse(path, skip_bad_rows)
    if not is_case:
        name, folder = recording_name(path)
        scen = scenario or folder
        if scenario is not None:
            name = f"{scenario}/{_stem(path)}"
        return [_dense(name, scen, cols, agent_type, None, skipped)]
    scen = scenario or case_scenario(path)
    case = cols[CASE_COLUMN]
    bounds = np.r_[0, np.flatnonzero(np.diff(case)) + 1, case.size]
    recs = []
    for k in range(bounds.size - 1):
        sl = slice(bounds[k], bounds[k + 1])
        cid = int(case[bounds[k]])
        part = {c: v[sl] for c, v in cols.items()}
        recs.append(
            _dense(
                f"{scen}/{_stem(path)}/case_{cid}", scen, part, agent_type[sl], cid, skipped if k == 0 else 0
            )
        )
    return recs


def find_recording_files(path: str | Path) -> list[Path]:
    """The csv / csv.gz files at `path` (a file, or a folder searched recursively), sorted."""
    p = Path(path)
    if p.is_dir():
        files = sorted(q for q in p.rglob("*") if q.is_file() and q.name.endswith((".csv", ".csv.gz")))
        return files
    if p.is_file():
        return [p]
    raise FileNotFoundError(f"{p}: no such file or folder")


def load_recordings(path: str | Path, *, skip_bad_rows: bool = False) -> list[Recording]:
    """All recordings under `path`: one per continuous file, one per case of a case-format file."""
    out: list[Recording] = []
    for f in find_recording_files(path):
        out.extend(_load_file(f, skip_bad_rows=skip_bad_rows))
    return out


def states_at_frames(
    rec: Recording, frame_indices: np.ndarray, curvature: np.ndarray | None = None
) -> tuple[AgentStates, np.ndarray, np.ndarray]:
    """Flatten the valid agents of several frames into one `AgentStates` (group = frame index).

    Returns the states plus, per state, its agent index and frame index into `rec`, so kernel
    outputs can be scattered back into (A, T) arrays. Agents are ordered frame by frame.
    """
    frame_indices = np.asarray(frame_indices, dtype=np.int64)
    t_pos, a = np.nonzero(rec.valid[:, frame_indices].T)
    t = frame_indices[t_pos]
    states = AgentStates(
        x=rec.x[a, t],
        y=rec.y[a, t],
        vx=rec.vx[a, t],
        vy=rec.vy[a, t],
        psi=rec.psi[a, t],
        length=rec.length[a],
        width=rec.width[a],
        agent_type=rec.agent_type[a],
        curvature=None if curvature is None else curvature[a, t],
        group=t.astype(np.int64),
    )
    return states, a.astype(np.int64), t.astype(np.int64)
