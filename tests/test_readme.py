"""The README's Python quick start runs as written, and the README stays a short quick start."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from conftest import REPO

README = REPO / "README.md"


def python_blocks() -> list[str]:
    """The ```python blocks of README.md, in order."""
    return re.findall(r"^```python\n(.*?)^```", README.read_text(encoding="utf-8"), re.S | re.M)


def test_readme_is_short() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; method and results go to docs/"


def test_readme_links_resolve() -> None:
    text = README.read_text(encoding="utf-8")
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if "://" not in target:
            assert (REPO / target).exists(), f"README.md links to {target}, which is missing"


def test_readme_python_quick_start_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    blocks = python_blocks()
    assert blocks, "README.md has no ```python block"
    monkeypatch.chdir(tmp_path)
    for k, code in enumerate(blocks, start=1):
        exec(compile(code, f"README.md python block {k}", "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out
    assert "ATE rmse" in out and "Q1" in out, out
    assert re.search(r"path \d+\.\d\d m in \d+\.\d s", out), out
    for name in ("sim.mcap", "run.mcap"):
        assert (tmp_path / name).stat().st_size > 0
