"""Packaging: imports, the one-way import rule, wheel contents, README/CI consistency."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from conftest import REPO

PACKAGES = ("datasets", "frontend", "backend", "planning", "tools")
# package -> packages it may import (DESIGN.md: datasets <- frontend <- backend; datasets <- planning)
ALLOWED = {
    "datasets": {"datasets"},
    "frontend": {"datasets", "frontend"},
    "backend": {"datasets", "frontend", "backend"},
    "planning": {"datasets", "planning"},
    "tools": set(PACKAGES),
}


def _vsplam_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    found = set()
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module]
        for name in names:
            parts = name.split(".")
            if parts[0] == "vsplam" and len(parts) > 1:
                found.add(parts[1])
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_imports_go_one_way(package: str) -> None:
    for path in (REPO / package).rglob("*.py"):
        bad = _vsplam_imports(path) - ALLOWED[package]
        assert not bad, f"{path.relative_to(REPO)} imports vsplam.{sorted(bad)}"


def test_datasets_imports_no_other_package_at_runtime() -> None:
    code = (
        "import importlib, pkgutil, sys, vsplam.datasets as d\n"
        "for m in pkgutil.walk_packages(d.__path__, 'vsplam.datasets.'):\n"
        "    importlib.import_module(m.name)\n"
        "bad = [m for m in sys.modules if m.split('.')[:2] in "
        "(['vsplam','frontend'],['vsplam','backend'],['vsplam','planning'],['vsplam','tools'])]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd="/")


def test_every_package_imports() -> None:
    import importlib

    for package in PACKAGES:
        mod = importlib.import_module(f"vsplam.{package}")
        assert Path(mod.__file__).parent.name == package


def test_built_wheel_imports(tmp_path: Path) -> None:
    """A wheel built from the tree holds every module under vsplam/ and imports from there."""
    build = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(REPO),
        ],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = tmp_path.glob("vsplam-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        zf.extractall(tmp_path / "site")
    for package in PACKAGES:
        for src in (REPO / package).rglob("*.py"):
            rel = "vsplam/" + src.relative_to(REPO).as_posix()
            assert rel in names, f"{rel} missing from the wheel"
    assert not any(n.startswith("vsplam/__init__") for n in names), "vsplam must be a namespace"
    # -S: no site processing, so the editable install's finder cannot shadow the wheel;
    # the dependencies come from the same site-packages folders, put on the path by hand.
    site_dirs = [p for p in sys.path if p.endswith("site-packages")]
    code = "import vsplam.datasets.log.reader, vsplam.tools.cli; print(vsplam.datasets.__file__)"
    out = subprocess.run(
        [sys.executable, "-S", "-c", code],
        check=True,
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={"PYTHONPATH": ":".join([str(tmp_path / "site"), *site_dirs]), "PATH": "/usr/bin:/bin"},
    ).stdout
    assert str(tmp_path / "site") in out


def test_readme_commands_are_what_ci_runs() -> None:
    readme = (REPO / "README.md").read_text()
    ci = (REPO / ".ci" / "run").read_text()
    blocks = re.findall(r"```(?:bash|sh)?\n(.*?)```", readme, re.S)
    setup, test = blocks[0].strip().splitlines()[0], blocks[1].strip().splitlines()[0]
    assert setup.startswith("pip install")
    assert setup in ci, f"CI does not run the README's set-up command {setup!r}"
    assert test in ci, f"CI does not run the README's test command {test!r}"
    assert blocks[2].strip() == "vsplam demo", "the README's third command is the demo"
