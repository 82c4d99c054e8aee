"""gRPC stubs for proto/riskscreen/v1/scoring.proto, generated on demand into service/_generated.

Why generated, not committed: the .proto is the single source. `load()` regenerates the stubs
with grpcio-tools whenever the .proto (or the grpcio-tools version) changed since the last
generation, so a fresh clone needs no manual step. The Docker image runs `python -m
service.grpc_stubs` at build time and then removes grpcio-tools: stubs stamped with the current
.proto's digest are used as they are when grpcio-tools is not installed, so the running container
never writes to its code folder.
When the .proto is absent (an installed wheel carries only service/_generated) the existing
stubs are used as they are.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import os
import shutil
import tempfile
from pathlib import Path
from types import ModuleType

SERVICE_DIR = Path(__file__).resolve().parent
GENERATED_DIR = SERVICE_DIR / "_generated"
PROTO_ROOT = SERVICE_DIR.parent / "proto"
PROTO_FILE = "riskscreen/v1/scoring.proto"
STAMP_NAME = "STAMP"


class StubGenerationError(RuntimeError):
    """The .proto could not be compiled (the message carries protoc's output)."""


def _tools_version() -> str:
    try:
        from importlib.metadata import version

        return version("grpcio-tools")
    except Exception:  # noqa: BLE001 - not installed: stamp says so, generation will fail clearly
        return "absent"


def _stamp() -> str:
    digest = hashlib.sha256((PROTO_ROOT / PROTO_FILE).read_bytes()).hexdigest()
    return f"{digest} grpcio-tools={_tools_version()}\n"


def generate(out_dir: Path) -> None:
    """Compile the .proto into `out_dir` (scoring_pb2.py, scoring_pb2_grpc.py, __init__.py)."""
    try:
        from grpc_tools import protoc
    except ImportError as exc:  # pragma: no cover - exercised only without grpcio-tools
        raise StubGenerationError(
            "grpcio-tools is needed to generate the gRPC stubs (pip install -c constraints.txt grpcio-tools)"
        ) from exc
    import grpc_tools

    include = Path(grpc_tools.__file__).resolve().parent / "_proto"
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{include}",
            f"--python_out={tmp}",
            f"--grpc_python_out={tmp}",
            str(PROTO_ROOT / PROTO_FILE),
        ]
        if protoc.main(args) != 0:
            raise StubGenerationError(f"protoc failed on {PROTO_ROOT / PROTO_FILE}")
        src = Path(tmp) / "riskscreen" / "v1"
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "scoring_pb2.py").write_text((src / "scoring_pb2.py").read_text())
        grpc_code = (src / "scoring_pb2_grpc.py").read_text()
        # protoc writes an absolute import named after the proto package, which would collide
        # with our own `riskscreen` package; the two files live side by side, so import relatively.
        grpc_code = grpc_code.replace("from riskscreen.v1 import scoring_pb2", "from . import scoring_pb2")
        (out_dir / "scoring_pb2_grpc.py").write_text(grpc_code)
        (out_dir / "__init__.py").write_text(
            '"""Generated from proto/riskscreen/v1/scoring.proto; do not edit."""\n'
        )


def ensure_generated() -> Path:
    """Regenerate service/_generated when stale; atomic, so concurrent processes are safe."""
    if not (PROTO_ROOT / PROTO_FILE).is_file():
        if (GENERATED_DIR / "scoring_pb2.py").is_file():
            return GENERATED_DIR
        raise StubGenerationError(f"neither {PROTO_ROOT / PROTO_FILE} nor generated stubs in {GENERATED_DIR}")
    stamp = _stamp()
    stamp_file = GENERATED_DIR / STAMP_NAME
    old_stamp = stamp_file.read_text() if stamp_file.is_file() else ""
    if old_stamp == stamp:
        return GENERATED_DIR
    if _tools_version() == "absent" and old_stamp.split(" ")[0] == stamp.split(" ")[0]:
        # built from this very .proto (e.g. at image build time); grpcio-tools is not a runtime need
        return GENERATED_DIR
    staging = Path(tempfile.mkdtemp(prefix="_generated.", dir=SERVICE_DIR))
    try:
        generate(staging)
        (staging / STAMP_NAME).write_text(stamp)
        old = None
        if GENERATED_DIR.exists():
            old = Path(tempfile.mkdtemp(prefix="_generated.old.", dir=SERVICE_DIR))
            with contextlib.suppress(FileNotFoundError):  # another process swapped it first
                os.replace(GENERATED_DIR, old / "g")
        with contextlib.suppress(OSError):  # another process installed fresh stubs between our renames
            os.replace(staging, GENERATED_DIR)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return GENERATED_DIR


def load() -> tuple[ModuleType, ModuleType]:
    """(scoring_pb2, scoring_pb2_grpc), generating them first when needed."""
    ensure_generated()
    importlib.invalidate_caches()
    pb2 = importlib.import_module("service._generated.scoring_pb2")
    pb2_grpc = importlib.import_module("service._generated.scoring_pb2_grpc")
    return pb2, pb2_grpc


if __name__ == "__main__":
    print(ensure_generated())
