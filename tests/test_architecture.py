"""The import-layer contract of pyproject.toml ([tool.importlinter]) holds: each floor of the
package imports only the floors below it (import-linter, function-level imports included);
and the package type-checks ([tool.mypy]: ``python -m mypy`` reports no issues)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEST_EXTRA = "install the test extra: pip install -e '.[test]'"


def _lint_imports(*args: str) -> subprocess.CompletedProcess:
    pytest.importorskip("importlinter", reason=TEST_EXTRA)
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    return subprocess.run([exe, "--no-cache", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def test_layers_contract_is_kept():
    res = _lint_imports()
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 broken" in res.stdout


def test_a_broken_layer_fails(tmp_path):
    """The check is live: a contract that puts geometry below types is reported broken."""
    cfg = tmp_path / "inverted.toml"
    cfg.write_text('[tool.importlinter]\nroot_package = "diffusearch"\n\n'
                   '[[tool.importlinter.contracts]]\nname = "inverted"\ntype = "layers"\n'
                   'layers = ["diffusearch.types", "diffusearch.geometry"]\n')
    res = _lint_imports("--config", str(cfg))
    assert res.returncode != 0 and "BROKEN" in res.stdout, res.stdout + res.stderr


def test_package_type_checks():
    """``python -m mypy`` from the repository root (the [tool.mypy] section: the package)."""
    pytest.importorskip("mypy", reason=TEST_EXTRA)
    res = subprocess.run([sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, f"mypy found issues:\n{res.stdout}{res.stderr}"
