"""House rules on imports (design section 1): data flows one way, risk_labels -> model -> training.

Static: every `import` / `from ... import` in a package's modules (including those inside
functions) is read with `ast`, so lazily imported dependencies are checked too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OURS = ("risk_labels", "model", "training", "service", "riskscreen", "bench", "tests")

# package -> our packages it may import (besides itself)
ALLOWED: dict[str, set[str]] = {
    "risk_labels": set(),
    "model": {"risk_labels"},
    "training": {"risk_labels", "model"},
}
NUMPY_ONLY_MODULES = ("model/features.py", "model/maps.py", "model/polylines.py")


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
        for name in sorted(ours - ALLOWED[package] - {package}):
            bad.append(f"{path.relative_to(REPO)} imports {name}")
    assert not bad, bad


@pytest.mark.parametrize("module", NUMPY_ONLY_MODULES)
def test_feature_modules_import_no_torch(module):
    names = _imported_top_levels(REPO / module)
    assert not names & {"torch", "training", "service"}, sorted(names)


def test_riskscreen_package_root_imports_nothing_of_ours():
    assert not _imported_top_levels(REPO / "riskscreen" / "__init__.py") & set(OURS)


def test_risk_labels_is_numpy_only():
    bad = []
    for path in sorted((REPO / "risk_labels").glob("*.py")):
        for name in sorted(_imported_top_levels(path) & {"torch", "onnx", "onnxruntime"}):
            bad.append(f"{path.relative_to(REPO)} imports {name}")
    assert not bad, bad


def _declared_distributions() -> set[str]:
    """Distribution names in pyproject's dependencies and the `train` and `ray` extras (not
    test-only ones; Ray is imported lazily, by the `--engine ray` modules only)."""
    import re
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    reqs = list(project["dependencies"]) + list(extras["train"]) + list(extras["ray"])
    return {re.split(r"[\s<>=!~\[;]", r, maxsplit=1)[0].lower().replace("_", "-") for r in reqs}


@pytest.mark.parametrize("package", ["risk_labels", "model", "training", "riskscreen"])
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
