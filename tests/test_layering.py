"""House rules on imports (design section 1): data flows one way, risk_labels -> model -> training.

Static: every `import` / `from ... import` in a package's modules (including those inside
functions) is read with `ast`, so lazily imported dependencies are checked too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OURS = ("risk_labels", "model", "training", "service", "riskscreen", "store", "bench", "tests")

# package -> our packages it may import (besides itself)
ALLOWED: dict[str, set[str]] = {
    "risk_labels": set(),
    "model": {"risk_labels"},
    "training": {"risk_labels", "model"},
}
NUMPY_ONLY_MODULES = ("model/features.py", "model/maps.py", "model/polylines.py")
# `service` runs without torch: of our code it may import only these numpy-only modules
SERVICE_MAY_IMPORT = {
    "model.features", "model.maps", "model.polylines", "model.checksum",
    "risk_labels.types", "risk_labels.config", "risk_labels.cli_common",
    "model.fusion",  # the fused screening score: numpy, and what it imports is numpy-only too
    "model.onnx_io",  # opening an exported model: onnxruntime + numpy, no torch or onnx package
    "risk_labels.pair_kernels",  # the decoder's compiled pair loops (numba + numpy), warmed up at start
    "model.polyline_kernels",  # the feature builder's compiled map loops, warmed up at start too
    "model.future_kernels",  # the decoder's compiled predicted-track loops, the same
    "risk_labels.jit",  # the numba set-up of those loops, which service.wire_read uses too
}
PRODUCTION = ("risk_labels", "model", "training", "service", "riskscreen")


def _imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def _imported_top_levels(path: Path) -> set[str]:
    """Top-level packages imported; the bare `riskscreen` package (only `__version__`, imports
    nothing) is not counted, its submodules (`riskscreen.cli` imports every stage) are."""
    return {m.split(".")[0] for m in _imported_modules(path) if m != "riskscreen"}


def test_the_scanner_sees_lazy_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import numpy\n\ndef g():\n    from training.cache import x\n    import torch.nn\n"
                 "    from riskscreen import __version__\n    import riskscreen.cli\n")
    assert _imported_top_levels(f) == {"numpy", "training", "torch", "riskscreen"}


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_no_package_imports_one_downstream_of_it(package):
    bad = []
    for path in sorted((REPO / package).rglob("*.py")):
        ours = _imported_top_levels(path) & set(OURS)
        if _is_cli_module(path):
            ours -= {"store"}  # a stage's command may write its results to the database
        for name in sorted(ours - ALLOWED[package] - {package}):
            bad.append(f"{path.relative_to(REPO)} imports {name}")
    assert not bad, bad


def _is_cli_module(path: Path) -> bool:
    return path.name == "cli.py" or path.name.endswith("_cli.py")


def test_store_is_a_leaf_reached_only_from_commands_and_the_service_sink():
    """`store` imports nothing of ours (its cli.py only the shared CLI helpers and recording names);
    outside it, only command modules and service/sink.py import it, lazily for the service."""
    bad = []
    for path in sorted((REPO / "store").rglob("*.py")):
        ours = _imported_top_levels(path) & set(OURS) - {"store"}
        allowed = {"risk_labels"} if path.name == "cli.py" else set()
        bad += [f"{path.relative_to(REPO)} imports {n}" for n in sorted(ours - allowed)]
    for package in ("risk_labels", "model", "training", "service"):
        for path in sorted((REPO / package).rglob("*.py")):
            rel = path.relative_to(REPO).as_posix()
            allowed = _is_cli_module(path) or rel == "service/sink.py"
            if "store" in _imported_top_levels(path) and not allowed:
                bad.append(f"{rel} imports store")
    assert not bad, bad


@pytest.mark.parametrize("module", NUMPY_ONLY_MODULES)
def test_feature_modules_import_no_torch(module):
    names = _imported_top_levels(REPO / module)
    assert not names & {"torch", "training", "service"}, sorted(names)


def test_service_imports_only_numpy_only_modules_of_ours():
    bad = []
    for path in sorted((REPO / "service").rglob("*.py")):
        for name in sorted(_imported_modules(path)):
            top = name.split(".")[0]
            ours_not_allowed = top in OURS and top != "service" and name not in SERVICE_MAY_IMPORT
            if path.name == "sink.py" and top == "store":
                ours_not_allowed = False  # the optional result sink; store is a leaf (test above)
            if top in {"torch", "training"} or ours_not_allowed:
                bad.append(f"{path.relative_to(REPO)} imports {name}")
    assert not bad, bad


def _our_module_path(name: str) -> Path | None:
    for candidate in (REPO / (name.replace(".", "/") + ".py"), REPO / name.replace(".", "/") / "__init__.py"):
        if candidate.exists():
            return candidate
    return None


def test_service_allowed_modules_are_numpy_only():
    """What service may import, and everything of ours that it imports in turn, must stay clear
    of torch, training and onnx."""
    seen: set[str] = set()
    todo = sorted(SERVICE_MAY_IMPORT)
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        path = _our_module_path(module)
        assert path is not None, module
        names = _imported_modules(path)
        assert not {n.split(".")[0] for n in names} & {"torch", "training", "onnx"}, module
        todo += [n for n in names if n.split(".")[0] in OURS and _our_module_path(n) is not None]
    assert "risk_labels.ssm" in seen  # the walk follows imports (model.fusion -> risk_labels.ssm)


def _imports_reference(path: Path) -> bool:
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import) and any(a.name == "risk_labels.reference" for a in node.names):
            return True
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (
            node.module == "risk_labels.reference"
            or (node.module == "risk_labels" and any(a.name == "reference" for a in node.names))
        ):
            return True
    return False


def test_production_code_never_imports_the_loop_oracles(tmp_path):
    """risk_labels/reference.py is for tests and bench only."""
    probe = tmp_path / "m.py"
    probe.write_text("def f():\n    from risk_labels import reference, ssm\n")
    assert _imports_reference(probe)
    bad = [str(p.relative_to(REPO)) for package in PRODUCTION for p in sorted((REPO / package).rglob("*.py"))
           if p.name != "reference.py" and _imports_reference(p)]
    assert not bad, bad


def test_riskscreen_package_root_imports_nothing_of_ours():
    assert not _imported_top_levels(REPO / "riskscreen" / "__init__.py") & set(OURS)


def test_risk_labels_is_numpy_only():
    bad = []
    for path in sorted((REPO / "risk_labels").glob("*.py")):
        for name in sorted(_imported_top_levels(path) & {"torch", "onnx", "onnxruntime"}):
            bad.append(f"{path.relative_to(REPO)} imports {name}")
    assert not bad, bad


def _declared_distributions() -> set[str]:
    """Distribution names in pyproject's dependencies and the `train`, `analysis`, `db` and `ray` extras (not
    test-only ones; Ray is imported lazily, by the `--engine ray` modules only)."""
    import re
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    reqs = (list(project["dependencies"]) + list(extras["train"]) + list(extras["analysis"])
            + list(extras["db"]) + list(extras["ray"]))
    return {re.split(r"[\s<>=!~\[;]", r, maxsplit=1)[0].lower().replace("_", "-") for r in reqs}


@pytest.mark.parametrize("package", ["risk_labels", "model", "training", "riskscreen", "store"])
def test_third_party_imports_are_declared_dependencies(package):
    """A fresh `pip install riskscreen[train]` must have every library these packages import."""
    import sys
    from importlib.metadata import packages_distributions

    dists = packages_distributions()
    declared = _declared_distributions()
    missing = []
    for path in sorted((REPO / package).rglob("*.py")):
        for name in sorted(_imported_top_levels(path) - set(OURS) - set(sys.stdlib_module_names)):
            provided = {d.lower().replace("_", "-") for d in dists.get(name, [name])}
            if not provided & declared:
                missing.append(f"{path.relative_to(REPO)} imports {name} ({', '.join(sorted(provided))})")
    assert not missing, missing


def test_only_the_ray_engine_modules_import_ray():
    """Ray is an optional extra: the service never imports it, the stages only in their engine modules."""
    engine_modules = {"risk_labels/ray_engine.py", "training/ray_stages.py"}
    bad = []
    for package in ("risk_labels", "model", "training", "service", "riskscreen"):
        for path in sorted((REPO / package).rglob("*.py")):
            rel = path.relative_to(REPO).as_posix()
            if "ray" in _imported_top_levels(path) and rel not in engine_modules:
                bad.append(rel)
    assert not bad, bad


def test_screening_and_cache_modules_load_without_torch():
    """`riskscreen screen / report / build-cache` run through onnxruntime: importing them pulls no torch."""
    import subprocess
    import sys

    code = (
        "import sys, training.screen, training.screen_cli, training.report, training.cache, "
        "training.cache_cli, training.windows, training.conflicts, training.screening_metrics; "
        "bad = [m for m in sys.modules if m.split('.')[0] == 'torch']; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)
