"""`riskscreen screen --db`: one WindowWriter per run, fed the ranked rows as they are produced.

The streaming screen path calls, once per run and then once per batch:

    writer = open_screen_writer(url, meta, recordings)   # meta = training.screen.screen_metadata(...)
    writer.write(rows_batch, agents=None)                # columns dict or list of row dicts
    summary = writer.close()                             # ranks the model's windows, ends the run

`write_ranked(url, ranked, meta, recordings)` does all three for a finished table (columns of
numpy arrays), in slices of `StoreConfig.batch_windows`.
"""

from __future__ import annotations

import re
import shlex
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from store.config import StoreConfig, store_config
from store.errors import WriteError
from store.labels import file_sha256
from store.rows import scenario_of
from store.writer import RunInfo, WindowWriter, WriteSummary

_PASSWORD = re.compile(r"(://[^:/@\s]+:)[^@\s]*@")


def run_info(meta: Mapping[str, Any], command: str | None = None) -> RunInfo:
    """The run of a `screen_metadata` dict (model path and sha256, aggregation, inputs...)."""
    model = meta.get("model") or {}
    if not model.get("sha256"):
        raise WriteError("screen metadata: model.sha256 is missing")
    command = command if command is not None else shlex.join(["riskscreen", *sys.argv[1:]])
    command = _PASSWORD.sub(r"\1***@", command)  # never store a database password
    return RunInfo(
        model_sha256=model["sha256"], model_path=model.get("path"), command=command, config=dict(meta)
    )


def recording_rows(recordings: Iterable[tuple[str, str | Path | None]]) -> list[dict[str, Any]]:
    """Catalogue rows of (recording name, file path) pairs: scenario from the name, sha256 of the file."""
    out = []
    for name, path in recordings:
        p = Path(path) if path is not None else None
        out.append(
            {
                "name": name,
                "scenario": scenario_of(name),
                "path": str(p) if p else None,
                "sha256": file_sha256(p) if p is not None and p.is_file() else None,
            }
        )
    return out


def open_screen_writer(
    url: str | None,
    meta: Mapping[str, Any],
    recordings: Iterable[tuple[str, str | Path | None]] = (),
    cfg: StoreConfig | None = None,
) -> WindowWriter:
    """A WindowWriter for one screening run, the screened recordings catalogued."""
    writer = WindowWriter(url, run_info(meta), cfg=cfg)
    try:
        writer.add_recordings(recording_rows(recordings))
    except BaseException:
        writer.abort()
        raise
    return writer


def write_ranked(
    url: str | None,
    ranked: Mapping[str, Any],
    meta: Mapping[str, Any],
    recordings: Iterable[tuple[str, str | Path | None]] = (),
    cfg: StoreConfig | None = None,
) -> WriteSummary:
    """Write a whole ranked table (columns of equal length) as one run."""
    cfg = cfg or store_config()
    names = list(ranked)
    n = len(ranked[names[0]]) if names else 0
    with open_screen_writer(url, meta, recordings, cfg) as writer:
        for start in range(0, n, cfg.batch_windows):
            writer.write({c: ranked[c][start : start + cfg.batch_windows] for c in names})
    return writer.summary
