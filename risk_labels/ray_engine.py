"""Scale-out on Ray (optional extra `riskscreen[ray]`): one Ray task per recording file.

`riskscreen label | build-cache | screen --engine ray [--ray-address ADDR]` run through here; the
default engine stays the local process pool. Ray is imported lazily, inside the functions, so
this module costs nothing to import and the rest of riskscreen never needs Ray.

This module holds what the three stages share, plus the `label` stage (it lives in `risk_labels`,
the most upstream package, so every stage may build on it; `training.ray_stages` adds build-cache
and screen):

- `connect(address, num_cpus)`: join a cluster (`address`, e.g. `auto` or `ray://head:10001`) or
  start a local Ray with `num_cpus` CPUs; a Ray already initialised in the process is reused.
- `run_file_tasks(...)`: one Ray task per file, `max_retries` retries when a worker dies (a killed
  process, a lost node), none for an exception raised by the work itself: a bad recording fails
  its file with its error and the other files go on. A tqdm bar on the driver counts files.
- Output folder (a dataset that pyarrow, DuckDB and Spark read as is): one Parquet file per
  recording file in hive-style partition folders, `scenario=<scenario>/<file stem>.parquet`,
  written atomically (temp file + rename), so a retried or repeated task replaces its file and
  never duplicates rows; plus `_manifest.json` (names starting with `_` are skipped by dataset
  readers).
- Manifest (`Manifest`): stage, config hash and config, and per recording file its source
  fingerprint (size, mtime), status (`done` / `failed`), row count, output path, error, seconds.
  A re-run with the same config skips the files whose entry is `done`, whose source is
  unchanged and whose output exists; failed files are tried again. A new config hash starts a
  new manifest (every file is redone).

Output folders must be visible to every node (local disk on one machine; NFS/EFS/Lustre or
another shared mount on a cluster). docs/SCALE.md has the cluster set-up and measured throughput.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import hashlib
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import quote

MANIFEST_NAME = "_manifest.json"
MANIFEST_VERSION = 1
RAY_EXTRA_HINT = "pip install 'riskscreen[ray]'"


class Engine(enum.StrEnum):
    """Where a stage runs: this machine's process pool, or a Ray cluster (local or remote)."""

    local = "local"
    ray = "ray"


ENGINE_HELP = (
    "local: this machine's worker processes (default). ray: one Ray task per recording file, "
    "partitioned Parquet output with a manifest, failed files reported and retried on re-run "
    "(needs the riskscreen[ray] extra; docs/SCALE.md)."
)
RAY_ADDRESS_HELP = (
    "With --engine ray: the cluster to join (`auto`, `ray://head:10001`, or host:port). Default: "
    "a local Ray with --workers CPUs."
)
RETRIES_HELP = "With --engine ray: retries of a file whose worker process died (killed, node lost)."


class RayUnavailableError(ImportError):
    """Ray is not installed: the `ray` extra is optional."""


class RayConnectError(ConnectionError):
    """The Ray cluster at --ray-address cannot be joined (or a local Ray cannot start)."""


def require_ray():
    """The `ray` module, or RayUnavailableError saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailableError(f"--engine ray needs Ray, which is not installed ({exc}); "
                                  f"{RAY_EXTRA_HINT}") from None
    return ray


def connect(address: str | None = None, num_cpus: int | None = None) -> bool:
    """Join the cluster at `address`, or start a local Ray with `num_cpus` CPUs (all when None).

    A Ray already initialised in this process (a test, a notebook) is used as it is. Returns True
    when this call started or joined Ray (the caller may `ray.shutdown()`), False when reused.
    """
    ray = require_ray()
    if ray.is_initialized():
        return False
    try:
        if address:
            ray.init(address=address, log_to_driver=True)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=True)
    except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ValueError here
        where = f"join the Ray cluster at --ray-address {address}" if address else "start a local Ray"
        raise RayConnectError(f"cannot {where} ({type(exc).__name__}: {exc})") from None
    return True


def quiet_ray_data() -> None:
    """Ray Data's own progress bars off (the driver draws one tqdm bar per stage instead)."""
    import ray.data

    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.print_on_execution_start = False


# ---------------------------------------------------------------------------------------------
# Files, partitions, hashes
# ---------------------------------------------------------------------------------------------


def file_key(path: str | Path) -> str:
    """`"<scenario>/<file stem>"` of a recording file (its recording name; cases share it)."""
    from risk_labels.recordings import recording_name

    return recording_name(path)[0]


def partition_path(key: str, suffix: str = ".parquet") -> str:
    """Relative output path of a recording file: `scenario=<scenario>/<stem>.parquet` (URI-escaped,
    as hive partitioning expects)."""
    scenario, stem = key.split("/", 1)
    return f"scenario={quote(scenario, safe='')}/{quote(stem, safe='')}{suffix}"


def source_fingerprint(path: str | Path) -> dict[str, int]:
    st = Path(path).stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}


def stable_hash(obj: Any) -> str:
    """Short sha256 of a JSON-able object (dataclasses converted), keys sorted."""
    def plain(o: Any) -> Any:
        if dataclasses.is_dataclass(o) and not isinstance(o, type):
            return dataclasses.asdict(o)
        return str(o)

    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=plain).encode()).hexdigest()[:16]


def write_parquet_atomic(table, path: str | Path, **kwargs) -> Path:
    """`pyarrow.parquet.write_table` to a temp file beside `path`, then rename over it."""
    import pyarrow.parquet as pq

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        pq.write_table(table, tmp, **kwargs)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_dataset(out_dir: str | Path):
    """The partitioned output as one pyarrow Table (the `scenario` partition read as a string;
    label outputs gain that column, screen outputs already hold it)."""
    import pyarrow as pa
    import pyarrow.dataset as ds

    part = ds.partitioning(pa.schema([("scenario", pa.string())]), flavor="hive")
    return ds.dataset(str(out_dir), format="parquet", partitioning=part).to_table()


# ---------------------------------------------------------------------------------------------
# Manifest
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class FileStatus:
    """What happened to one recording file in one run."""

    name: str  # "<scenario>/<file stem>"
    source: str
    status: str  # "done" (this run), "reused" (done by an earlier run), "failed"
    rows: int = 0
    output: str | None = None  # relative to the output folder
    error: str | None = None
    seconds: float = 0.0
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)


class Manifest:
    """`<out>/_manifest.json`: per recording file status, rows, output and error, for one config."""

    def __init__(self, out_dir: str | Path, stage: str, config: dict[str, Any]) -> None:
        self.out_dir = Path(out_dir)
        self.path = self.out_dir / MANIFEST_NAME
        self.stage = stage
        self.config = config
        self.config_hash = stable_hash(config)
        self.files: dict[str, dict[str, Any]] = {}
        self.replaced: str | None = None  # config hash of a manifest this run started over from
        old = self._read()
        if old is not None:
            if old.get("stage") == stage and old.get("config_hash") == self.config_hash:
                self.files = dict(old.get("files", {}))
            else:
                self.replaced = str(old.get("config_hash"))
        self._saved = 0.0

    def _read(self) -> dict[str, Any] | None:
        if not self.path.is_file():
            return None
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return None
        return data if isinstance(data, dict) and data.get("version") == MANIFEST_VERSION else None

    def finished(self, name: str, source: str | Path) -> dict[str, Any] | None:
        """The entry of a file done earlier with this config from the same source, if its output
        is still there; else None."""
        entry = self.files.get(name)
        if not entry or entry.get("status") != "done":
            return None
        try:
            if entry.get("source") != {"path": str(source), **source_fingerprint(source)}:
                return None
        except OSError:
            return None
        out = entry.get("output")
        if out is not None and not (self.out_dir / out).is_file():
            return None
        return entry

    def reused(self, path: str | Path) -> FileStatus | None:
        """A `reused` status for a file `finished` earlier, else None (the file has to run)."""
        name = file_key(path)
        entry = self.finished(name, path)
        if entry is None:
            return None
        return FileStatus(name, str(path), "reused", int(entry.get("rows", 0)), entry.get("output"))

    def record(self, st: FileStatus) -> None:
        try:
            src: dict[str, Any] = {"path": st.source, **source_fingerprint(st.source)}
        except OSError:
            src = {"path": st.source}
        self.files[st.name] = {
            "source": src,
            "status": "done" if st.status in ("done", "reused") else st.status,
            "rows": st.rows,
            "output": st.output,
            "error": st.error,
            "seconds": round(st.seconds, 3),
            **st.extra,
        }

    def save(self, every_s: float = 0.0) -> None:
        """Write atomically; with `every_s`, only if the last write is older than that."""
        now = time.monotonic()
        if every_s and now - self._saved < every_s:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        names = sorted(self.files)
        data = {
            "version": MANIFEST_VERSION,
            "stage": self.stage,
            "config_hash": self.config_hash,
            "config": self.config,
            "totals": {
                "files": len(names),
                "done": sum(self.files[n]["status"] == "done" for n in names),
                "failed": sum(self.files[n]["status"] == "failed" for n in names),
                "rows": sum(int(self.files[n]["rows"]) for n in names if self.files[n]["status"] == "done"),
            },
            "files": {n: self.files[n] for n in names},
        }
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data, indent=1, sort_keys=False, default=str))
        os.replace(tmp, self.path)
        self._saved = now


# ---------------------------------------------------------------------------------------------
# One Ray task per file
# ---------------------------------------------------------------------------------------------


class FileTaskError(RuntimeError):
    """The work on one file raised; carries `"<exception type>: <message>"` (always picklable, unlike
    some exceptions, e.g. ones whose __init__ takes other arguments than their message)."""


def _run_one(task: Callable[[Path], dict[str, Any]], path: str) -> dict[str, Any]:
    t0 = time.perf_counter()
    try:
        out = dict(task(Path(path)))
    except Exception as exc:
        raise FileTaskError(f"{type(exc).__name__}: {exc}") from None
    out["seconds"] = time.perf_counter() - t0
    return out


def error_text(exc: BaseException) -> str:
    """One line for the summary: the task's own exception (unwrapped from Ray's), else Ray's."""
    ray = require_ray()
    if isinstance(exc, ray.exceptions.RayTaskError):
        cause = exc.cause if getattr(exc, "cause", None) is not None else exc
        if isinstance(cause, FileTaskError):
            return str(cause)
        if cause is not exc:
            return f"{type(cause).__name__}: {cause}"
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def run_file_tasks(
    files: Sequence[Path],
    task: Callable[[Path], dict[str, Any]],
    *,
    manifest: Manifest | None = None,
    max_retries: int = 3,
    desc: str = "files",
    progress: bool = True,
    reuse: bool = True,
    address: str | None = None,
    num_cpus: int | None = None,
    on_done: Callable[[FileStatus], None] | None = None,
) -> list[FileStatus]:
    """Run `task(path) -> {"rows": int, "output": str | None, ...}` as one Ray task per file.

    Files already finished in `manifest` (with `reuse`) are not run (status `reused`). Worker
    deaths are retried `max_retries` times by Ray; an exception raised by `task` fails that file
    only (status `failed`, its error in `FileStatus.error`). Returns statuses in `files` order;
    the manifest (if any) is updated as files finish and saved at the end. Ray is started
    (`connect(address, num_cpus)`) only when some file has to run. `on_done(status)` is called on
    the driver for each file this run finished (e.g. a database writer, issue 10).
    """
    from tqdm import tqdm

    ray = require_ray()
    statuses: dict[str, FileStatus] = {}
    todo: list[tuple[str, Path]] = []
    for f in files:
        old = manifest.reused(f) if (manifest is not None and reuse) else None
        if old is not None:
            statuses[old.name] = old
        else:
            todo.append((file_key(f), f))
    if todo:
        connect(address, num_cpus)
    remote = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(_run_one)
    task_ref = ray.put(task) if todo else None
    pending = {remote.remote(task_ref, str(f)): (name, f) for name, f in todo}
    failed = rows = 0
    with tqdm(total=len(files), initial=len(files) - len(todo), desc=desc, unit="file",
              disable=not progress, dynamic_ncols=True) as bar, _saved_at_exit(manifest):
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                name, f = pending.pop(ref)
                try:
                    out = ray.get(ref)
                except Exception as exc:  # the task's error, or Ray's after the last retry
                    st = FileStatus(name, str(f), "failed", error=error_text(exc))
                    failed += 1
                else:
                    extra = {k: v for k, v in out.items() if k not in ("rows", "output", "seconds")}
                    st = FileStatus(name, str(f), "done", int(out.get("rows", 0)), out.get("output"),
                                    seconds=float(out["seconds"]), extra=extra)
                statuses[name] = st
                if manifest is not None:
                    manifest.record(st)
                    manifest.save(every_s=2.0)
                if on_done is not None and st.status == "done":
                    on_done(st)
                rows += st.rows
                bar.update()
                bar.set_postfix_str(f"{rows:,} rows" + (f", {failed} failed" if failed else ""))
    return [statuses[file_key(f)] for f in files]


@contextlib.contextmanager
def _saved_at_exit(manifest: Manifest | None):
    """Save the manifest however the block ends (an interrupted run keeps what it finished)."""
    try:
        yield
    finally:
        if manifest is not None:
            manifest.save()


@dataclasses.dataclass
class RunSummary:
    """Statuses of one Ray run over files, and where its output and manifest are."""

    stage: str
    out: Path
    statuses: list[FileStatus]
    seconds: float
    unit: str = "rows"

    @property
    def failed(self) -> list[FileStatus]:
        return [s for s in self.statuses if s.status == "failed"]

    @property
    def rows(self) -> int:
        return sum(s.rows for s in self.statuses if s.status != "failed")

    def lines(self) -> list[str]:
        done = sum(s.status == "done" for s in self.statuses)
        reused = sum(s.status == "reused" for s in self.statuses)
        head = (f"{self.stage} (ray): {len(self.statuses)} files, {done} done, {reused} already done "
                f"(skipped), {len(self.failed)} failed; {self.rows:,} {self.unit} in {self.seconds:.1f} s "
                f"-> {self.out} (manifest {self.out / MANIFEST_NAME})")
        return [head] + [f"  failed {s.name}: {s.error}" for s in self.failed]


def echo_summary(summary: RunSummary) -> None:
    """Print the summary line, and each failed file with its error (red, on stderr)."""
    import typer

    lines = summary.lines()
    typer.echo(lines[0])
    for line in lines[1:]:
        typer.secho(line, err=True, fg="red")


def exit_on_failures(summary: RunSummary) -> None:
    """Exit with code 2 (`Error: ...`) when any file failed."""
    from risk_labels.cli_common import fail

    if summary.failed:
        raise fail(f"{len(summary.failed)} of {len(summary.statuses)} files failed (listed above; "
                   "a re-run retries them and skips the finished ones)")


def finish_cli(summary: RunSummary) -> None:
    """`echo_summary`, then `exit_on_failures`."""
    echo_summary(summary)
    exit_on_failures(summary)


# ---------------------------------------------------------------------------------------------
# label
# ---------------------------------------------------------------------------------------------


class LabelFileTask:
    """Label one recording file into its partition file (picklable; runs in a Ray worker)."""

    def __init__(self, out_dir: Path, cfg, metrics: Sequence[str], skip_bad_rows: bool = False,
                 registry=None, frames_per_batch: int = 16) -> None:
        self.out_dir = Path(out_dir).resolve()
        self.args = (cfg, tuple(metrics), skip_bad_rows, registry, frames_per_batch)

    def __call__(self, path: Path) -> dict[str, Any]:
        import pyarrow as pa

        from risk_labels.pipeline import label_file, table_schema

        cfg, metrics, skip, registry, fpb = self.args
        result = label_file(path, cfg, metrics, skip, registry, fpb)
        schema = table_schema(metrics)
        tables = [t.select(schema.names).cast(schema) for t in result.tables if t.num_rows]
        table = pa.concat_tables(tables) if tables else schema.empty_table()
        rel = partition_path(file_key(path))
        write_parquet_atomic(table, self.out_dir / rel, compression="zstd")
        return {"rows": table.num_rows, "output": rel, "recordings": result.recordings,
                "skipped_rows": result.skipped_rows}


def check_out_dir(out: Path, option: str = "--out") -> None:
    """`out` must be a folder (or not exist yet): Ray outputs are partitioned datasets."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"{option} {out} is a file; with --engine ray it names a folder (one Parquet "
                         "file per recording plus _manifest.json)")


def label_with_ray(
    files: Sequence[Path],
    out: str | Path,
    cfg=None,
    metrics: Sequence[str] | None = None,
    *,
    skip_bad_rows: bool = False,
    registry=None,
    frames_per_batch: int = 16,
    address: str | None = None,
    num_cpus: int | None = None,
    max_retries: int = 3,
    progress: bool = True,
    sink: Callable[[Any], None] | None = None,
) -> RunSummary:
    """`riskscreen label --engine ray`: the rows of `label_files`, one Parquet file per recording
    file under `out` (see the module docstring), plus the manifest.

    `sink(result)` gets, on the driver, a `risk_labels.pipeline.FileResult` (source path, its
    partition read back as `tables`) for each file labelled by this run, like `label_files`'
    `progress` callback: the hook for `--db` (issue 10's label writer).
    """
    from risk_labels.config import RiskLabelConfig, config_to_dict
    from risk_labels.pipeline import METRIC_NAMES, parse_metrics

    t0 = time.perf_counter()
    out = Path(out)
    check_out_dir(out)
    cfg = cfg or RiskLabelConfig()
    names = parse_metrics(list(metrics or METRIC_NAMES), registry)
    config = {"risk_config": config_to_dict(cfg), "metrics": list(names), "skip_bad_rows": skip_bad_rows,
              "registry": None if registry is None else sorted(registry)}
    manifest = Manifest(out, "label", config)
    task = LabelFileTask(out, cfg, names, skip_bad_rows, registry, frames_per_batch)
    on_done = None if sink is None else (lambda st: sink(_label_result(out, st)))
    statuses = run_file_tasks(files, task, manifest=manifest, max_retries=max_retries, desc="label",
                              progress=progress, address=address, num_cpus=num_cpus, on_done=on_done)
    return RunSummary("label", out, statuses, time.perf_counter() - t0, unit="agent-frames")


def _label_result(out: Path, st: FileStatus):
    """The `FileResult` of a labelled file, its table read back from its partition."""
    import pyarrow.parquet as pq

    from risk_labels.pipeline import FileResult

    table = pq.read_table(out / st.output)
    return FileResult(st.source, [table], table.num_rows, int(st.extra.get("skipped_rows", 0)),
                      int(st.extra.get("recordings", 0)))
