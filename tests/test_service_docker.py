"""The Dockerfile's own recipe, run without Docker: its `python -m ...` RUN lines in a fresh venv.

Docker cannot run on these machines, so this proves the image's install steps instead: the
`RUN python -m pip install ...` lines (build args substituted with their defaults) and the stub
generation run in a new virtual environment without torch, and the image's ENTRYPOINT then
serves a model from it and scores one segment over HTTP and gRPC.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import time

import pytest
from service_support import REPO, ServerProcess, build_test_model

pytestmark = pytest.mark.slow

DOCKERFILE = REPO / "Dockerfile"


def _logical_lines(text: str) -> list[str]:
    lines, current = [], ""
    for raw in text.splitlines():
        if raw.lstrip().startswith("#") and not current:
            continue
        if raw.rstrip().endswith("\\"):
            current += raw.rstrip()[:-1] + " "
            continue
        current += raw
        if current.strip():
            lines.append(current.strip())
        current = ""
    return lines


def parse_dockerfile(text: str) -> dict:
    """ARG defaults, the RUN commands, ENV, ENTRYPOINT and HEALTHCHECK of a Dockerfile."""
    args, env, runs, entrypoint, health, user = {}, {}, [], None, None, None
    for line in _logical_lines(text):
        word, _, rest = line.partition(" ")
        word = word.upper()
        if word == "ARG" and "=" in rest:
            k, v = rest.split("=", 1)
            args[k.strip()] = v.strip()
        elif word == "ENV":
            for k, v in re.findall(r"(\w+)=(\S+)", rest):
                env[k] = v
        elif word == "RUN":
            runs.append(rest.strip())
        elif word == "ENTRYPOINT":
            entrypoint = json.loads(rest)
        elif word == "HEALTHCHECK":
            health = rest
        elif word == "USER":
            user = rest.strip()
    return {
        "args": args,
        "env": env,
        "runs": runs,
        "entrypoint": entrypoint,
        "healthcheck": health,
        "user": user,
    }


def _substitute(cmd: str, values: dict[str, str]) -> str:
    return re.sub(r"\$\{(\w+)\}|\$(\w+)", lambda m: values.get(m.group(1) or m.group(2), m.group(0)), cmd)


def test_dockerfile_shape():
    df = parse_dockerfile(DOCKERFILE.read_text())
    assert df["args"]["BASE_IMAGE"].startswith("python:3.11")  # CPU by default, CUDA by build argument
    assert "onnxruntime" in df["args"]["ONNXRUNTIME_PACKAGE"]
    assert df["user"] and df["user"] != "root"
    assert "/v2/health/live" in df["healthcheck"]
    assert df["entrypoint"] == ["python", "-m", "service", "serve"]  # no --model: the bundled one
    installs = [r for r in df["runs"] if "pip install" in r]
    assert installs and all(r.startswith("python -m pip install") for r in installs)
    assert not any("torch" in r for r in installs)
    lines = (REPO / "service" / "requirements.txt").read_text().splitlines()
    reqs = [ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")]
    names = [re.split(r"[=<>!\[ ]", ln)[0].lower() for ln in reqs]
    assert "fastapi" in names and "grpcio" in names and not any(n.startswith("torch") for n in names)


def test_dockerfile_recipe_installs_and_serves_in_a_fresh_venv(tmp_path):
    df = parse_dockerfile(DOCKERFILE.read_text())
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = str(venv / "bin" / "python")
    steps = [_substitute(r, df["args"]) for r in df["runs"] if r.startswith("python -m ")]
    assert any("pip install" in s for s in steps) and any("grpc_stubs" in s for s in steps)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("VIRTUAL_ENV", None)
    for step in steps:
        argv = shlex.split(step)
        proc = subprocess.run([py, *argv[1:]], cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, f"{step}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    listed = subprocess.run(
        [py, "-m", "pip", "list", "--format=json"], capture_output=True, text=True, check=True
    )
    installed = {p["name"].lower() for p in json.loads(listed.stdout)}
    assert "onnxruntime" in installed and "torch" not in installed
    # lean: no training, plotting or stub-generation packages in the image
    assert not installed & {"matplotlib", "pandas", "grpcio-tools", "onnx", "onnxscript"}, sorted(installed)

    model = build_test_model(tmp_path / "model.onnx")
    entry = df["entrypoint"]
    assert entry[:2] == ["python", "-m"]
    server = ServerProcess(
        [
            "--model",
            str(model),
            "--http-port",
            "0",
            "--grpc-port",
            "0",
            "--batch-buckets",
            "1",
            "--max-batch-segments",
            "2",
            "--agent-buckets",
            "8",
            "--polyline-buckets",
            "16",
            "--sink",
            f"sqlite:///{tmp_path / 'sink.db'}",  # the image's database sink works too
        ],
        python=py,
        env={"PYTHONPATH": str(REPO), "VIRTUAL_ENV": str(venv)},
    )
    try:
        server.wait_ready(timeout_s=120)
        code = (
            "import sys; sys.path.insert(0, 'tests');"
            "from service_support import make_segment;"
            "from service.client import HttpClient, GrpcClient;"
            f"print(HttpClient('{server.http_url}').score(make_segment('d1'))['id'],"
            f" GrpcClient('{server.grpc_target}').score([make_segment('d2')])[0]['id'])"
        )
        out = subprocess.run([py, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr[-3000:]
        assert out.stdout.split() == ["d1", "d2"]
        deadline = time.monotonic() + 30
        while _sink_rows(tmp_path / "sink.db") != ["d1", "d2"]:
            assert time.monotonic() < deadline, "the sink did not write both results"
            time.sleep(0.2)
    finally:
        server.kill()


def _sink_rows(path) -> list[str]:
    import sqlite3

    try:
        with sqlite3.connect(path) as db:
            return sorted(r[0] for r in db.execute("SELECT recording FROM windows"))
    except sqlite3.Error:  # not created yet
        return []
