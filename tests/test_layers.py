"""The layering of docs/DEVELOPING.md: import-linter's contracts of pyproject.toml on the package,
and a scan of experiments/, benchmarks/ and notebooks/, which may depend on the package's public
modules only (not a private ``raumvo_jax._x`` / ``raumvo_jax.pkg._x``, not the demo or the commands)."""

from __future__ import annotations

import ast
import json
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
LINT = shutil.which("lint-imports") or os.path.join(os.path.dirname(sys.executable), "lint-imports")

# Imports that break the rule today, each with why (none: keep it so).
KNOWN: set[tuple[str, str]] = set()
# The application layer: scripts use the library below it, not the commands or the demo.
APPLICATION = ("raumvo_jax.demo", "raumvo_jax.cli", "raumvo_jax._odometry_cli", "raumvo_jax._train_cli",
               "raumvo_jax._depth_cli")


def _lint(config: pathlib.Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([LINT, "--config", str(config), "--no-cache"], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=300)


@pytest.mark.skipif(not os.path.exists(LINT), reason="import-linter is not installed (the test extra has it)")
def test_import_contracts_of_pyproject_hold():
    result = _lint(REPO / "pyproject.toml")
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]
    assert "0 broken" in result.stdout


@pytest.mark.skipif(not os.path.exists(LINT), reason="import-linter is not installed (the test extra has it)")
def test_a_broken_contract_is_reported(tmp_path):
    # geometry above train: train's imports of geometry must be reported (the checker sees this code)
    config = tmp_path / "contracts.toml"
    config.write_text('[tool.importlinter]\nroot_packages = ["raumvo_jax"]\n\n[[tool.importlinter.contracts]]\n'
                      'name = "upside down"\ntype = "layers"\nlayers = ["raumvo_jax.geometry", "raumvo_jax.train"]\n')
    result = _lint(config)
    assert result.returncode != 0 and "raumvo_jax.train" in result.stdout and "1 broken" in result.stdout


def _code(path: pathlib.Path) -> str:
    """A script's source, or a notebook's code cells (IPython's ``%`` / ``!`` lines left out)."""
    if path.suffix != ".ipynb":
        return path.read_text()
    cells = json.loads(path.read_text())["cells"]
    lines = [line for c in cells if c["cell_type"] == "code" for line in "".join(c["source"]).splitlines()]
    return "\n".join(line for line in lines if not line.lstrip().startswith(("%", "!")))


def _imports(path: pathlib.Path) -> list[list[str]]:
    """Per import statement of ``path``, the names it may bring in (``from a import b``: a, a.b)."""
    tree = ast.parse(_code(path), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend([alias.name] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append([node.module] + [f"{node.module}.{alias.name}" for alias in node.names])
    return out


def _private(name: str) -> bool:
    """``raumvo_jax._x`` or ``raumvo_jax.pkg._x`` (dunders such as ``__version__`` are public)."""
    parts = name.split(".")
    return parts[0] == "raumvo_jax" and any(p.startswith("_") and not p.startswith("__") for p in parts[1:])


def _violations(folder: str) -> list[str]:
    root = REPO / folder
    own = {p.stem for p in root.glob("*.py")}
    # a notebook may show an experiment's measurements through its functions (04_real_kitti)
    shown = {p.stem for p in (REPO / "experiments").glob("*.py")} if folder == "notebooks" else set()
    local = {p.stem for d in ("tests", "experiments", "benchmarks") for p in (REPO / d).glob("*.py")} - own - shown
    local |= {"tests", "experiments", "benchmarks", "notebooks"}

    def within(name, module):
        return name == module or name.startswith(module + ".")

    bad = []
    for path in sorted([*root.rglob("*.py"), *root.rglob("*.ipynb")]):
        rel = path.relative_to(REPO).as_posix()
        for names in _imports(path):
            wrong = [n for n in names if n.split(".")[0] in local or any(within(n, a) for a in APPLICATION)
                     or _private(n)]
            if wrong and not any(rel == k and within(wrong[0], m) for k, m in KNOWN):
                bad.append(f"{rel}: imports {wrong[0]}")
    return bad


@pytest.mark.parametrize("folder", ["experiments", "benchmarks", "notebooks"])
def test_scripts_depend_on_the_public_package_only(folder):
    assert _violations(folder) == []


def test_the_script_scan_can_fail(tmp_path, monkeypatch):
    (tmp_path / "experiments").mkdir()
    (tmp_path / "experiments" / "x.py").write_text(
        "from raumvo_jax.demo import run_demo\nimport test_layers\nfrom raumvo_jax._atomic import atomic_path\n"
        "from raumvo_jax.odometry._driver import run_odometry\nfrom raumvo_jax import __version__, evaluation\n")
    (tmp_path / "notebooks").mkdir()
    cell = {"cell_type": "code", "source": ["%matplotlib inline\n", "from raumvo_jax.evaluation import _training\n"]}
    (tmp_path / "notebooks" / "n.ipynb").write_text(json.dumps({"cells": [cell]}))
    for d in ("tests", "benchmarks"):
        (tmp_path / d).mkdir()
    (tmp_path / "tests" / "test_layers.py").write_text("")
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    assert sorted(_violations("experiments")) == ["experiments/x.py: imports raumvo_jax._atomic",
                                                  "experiments/x.py: imports raumvo_jax.demo",
                                                  "experiments/x.py: imports raumvo_jax.odometry._driver",
                                                  "experiments/x.py: imports test_layers"]
    assert _violations("notebooks") == ["notebooks/n.ipynb: imports raumvo_jax.evaluation._training"]
