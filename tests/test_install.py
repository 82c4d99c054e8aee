"""A lean, reproducible install: one constraints file of exact versions (constraints.txt) used by
setup.sh (and so .ci/run) and the Dockerfile; the service's requirements pin the same versions
and pull no training, plotting or stub-generation dependencies."""

from __future__ import annotations

import re
import tomllib

from service_support import REPO

HEAVY = {"torch", "matplotlib", "pandas", "onnx", "onnxscript"}  # never in the service image


def _name(requirement: str) -> str:
    """Normalised distribution name (PEP 503) of a requirement line, extras dropped."""
    raw = re.split(r"[\s<>=!~\[;]", requirement.strip(), maxsplit=1)[0]
    return re.sub(r"[-_.]+", "-", raw).lower()


def _pins(path) -> dict[str, str]:
    pins = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        assert re.fullmatch(r"[A-Za-z0-9_.\-]+(\[[a-z,\-]+\])?==\S+", line), f"{path.name}: not exact: {line}"
        pins[_name(line)] = line.split("==", 1)[1]
    return pins


def test_constraints_are_exact_and_leave_riskscreen_out():
    pins = _pins(REPO / "constraints.txt")
    assert "riskscreen" not in pins and len(pins) > 30
    assert pins["torch"].split("+")[0] == "2.13.0"  # the CPU build on the local mirror


def test_requirements_files_pin_the_constraints_versions():
    constraints = _pins(REPO / "constraints.txt")
    for rel in ("service/requirements.txt", "store/requirements.txt"):
        pins = _pins(REPO / rel)
        missing = sorted(set(pins) - set(constraints))
        differ = {n: (v, constraints[n]) for n, v in pins.items() if n in constraints and constraints[n] != v}
        assert not missing and not differ, f"{rel}: not constrained {missing}, versions differ {differ}"


def test_service_requirements_pull_no_training_plotting_or_stub_tools():
    names = set(_pins(REPO / "service" / "requirements.txt"))
    assert {"fastapi", "grpcio", "numpy", "protobuf"} <= names
    assert not names & (HEAVY | {"grpcio-tools"}), sorted(names & (HEAVY | {"grpcio-tools"}))


def test_pyproject_base_is_lean_and_every_declared_dependency_is_constrained():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    base = {_name(r) for r in project["dependencies"]}
    assert not base & (HEAVY | {"grpcio-tools"}), sorted(base & (HEAVY | {"grpcio-tools"}))
    declared = base | {_name(r) for reqs in project["optional-dependencies"].values() for r in reqs}
    unpinned = sorted(declared - {"riskscreen"} - set(_pins(REPO / "constraints.txt")))
    assert not unpinned, f"declared but not in constraints.txt: {unpinned}"


def test_setup_ci_and_dockerfile_install_with_the_constraints():
    setup = (REPO / "setup.sh").read_text()
    installs = [ln for ln in setup.splitlines() if "pip install" in ln and "--upgrade pip" not in ln]
    assert installs and all("-c constraints.txt" in ln for ln in installs), installs
    assert "./setup.sh" in (REPO / ".ci" / "run").read_text()
    docker = (REPO / "Dockerfile").read_text()
    runs = [ln for ln in docker.splitlines() if ln.startswith("RUN python -m pip install")]
    assert runs and all("-c constraints.txt" in ln for ln in runs), runs
    assert "COPY constraints.txt" in docker
    assert "constraints.txt" in (REPO / ".dockerignore").read_text()
    # stubs at build time, grpcio-tools removed afterwards
    steps = [ln for ln in docker.splitlines() if ln.startswith("RUN python -m ")]
    stub = next(i for i, s in enumerate(steps) if "service.grpc_stubs" in s)
    assert any("uninstall -y grpcio-tools" in s for s in steps[stub + 1:])
