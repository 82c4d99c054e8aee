"""The gRPC stubs are generated from proto/ (never hand-written) and regenerate when the .proto changes."""

from __future__ import annotations

import subprocess
import sys

import pytest
from service_support import REPO

from service import grpc_stubs
from service.schemas import EXPLANATION_FIELDS


def test_generated_stubs_match_a_fresh_generation_from_the_proto(tmp_path):
    grpc_stubs.ensure_generated()
    grpc_stubs.generate(tmp_path)
    for name in ("scoring_pb2.py", "scoring_pb2_grpc.py"):
        assert (grpc_stubs.GENERATED_DIR / name).read_text() == (tmp_path / name).read_text(), name
    assert (grpc_stubs.GENERATED_DIR / grpc_stubs.STAMP_NAME).read_text() == grpc_stubs._stamp()


def test_stubs_carry_the_api_of_the_proto():
    pb2, pb2_grpc = grpc_stubs.load()
    service = pb2.DESCRIPTOR.services_by_name["RiskScorer"]
    assert service.full_name == "riskscreen.v1.RiskScorer"
    methods = {m.name: (m.client_streaming, m.server_streaming) for m in service.methods}
    assert methods == {"Score": (False, False), "ScoreStream": (True, True)}
    assert hasattr(pb2_grpc, "RiskScorerStub") and hasattr(pb2_grpc, "add_RiskScorerServicer_to_server")
    fields = {f.name for f in pb2.Result.DESCRIPTOR.fields}
    assert {"id", "scenario_score", "agents", "model_version", "queue_ms", "compute_ms", "error"} <= fields
    assert set(EXPLANATION_FIELDS) <= fields  # the explanation travels over gRPC too
    assert "conflict_probability" in {f.name for f in pb2.AgentResult.DESCRIPTOR.fields}


def test_a_fresh_checkout_without_stubs_generates_them_on_import(tmp_path):
    """Copy service/ and proto/ without _generated: importing the server module must just work."""
    import shutil

    shutil.copytree(
        REPO / "service", tmp_path / "service", ignore=shutil.ignore_patterns("_generated*", "__pycache__")
    )
    shutil.copytree(REPO / "proto", tmp_path / "proto")
    code = "import service.grpc_server as g; print(g.SERVICE_NAME)"
    env = {"PYTHONPATH": f"{tmp_path}:{REPO}", "PATH": "/usr/bin:/bin"}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "riskscreen.v1.RiskScorer"
    assert (tmp_path / "service" / "_generated" / "scoring_pb2.py").is_file()


def test_stubs_of_the_current_proto_are_used_without_grpcio_tools(tmp_path, monkeypatch):
    """The image removes grpcio-tools after generating: stubs stamped with the .proto's digest (by
    any grpcio-tools version) are used as they are; stubs of another .proto would be regenerated."""
    import shutil

    grpc_stubs.ensure_generated()
    gen = tmp_path / "_generated"
    shutil.copytree(grpc_stubs.GENERATED_DIR, gen)
    digest = grpc_stubs._stamp().split(" ")[0]
    (gen / grpc_stubs.STAMP_NAME).write_text(f"{digest} grpcio-tools=0.0.1\n")
    monkeypatch.setattr(grpc_stubs, "GENERATED_DIR", gen)
    monkeypatch.setattr(grpc_stubs, "_tools_version", lambda: "absent")
    calls = []
    monkeypatch.setattr(grpc_stubs, "generate", lambda out: calls.append(out))
    assert grpc_stubs.ensure_generated() == gen and not calls
    (gen / grpc_stubs.STAMP_NAME).write_text("0" * 64 + " grpcio-tools=0.0.1\n")
    monkeypatch.setattr(grpc_stubs, "SERVICE_DIR", tmp_path)

    def refuse(out):
        raise grpc_stubs.StubGenerationError("grpcio-tools is needed")

    monkeypatch.setattr(grpc_stubs, "generate", refuse)
    with pytest.raises(grpc_stubs.StubGenerationError, match="grpcio-tools"):
        grpc_stubs.ensure_generated()
