"""The documentation: the site builds under `mkdocs build --strict`, the README stays a
newcomer's page, and the pages it points to exist."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_MAX_BYTES = 8192  # issue 10: the README is a newcomer's page, at most 8 KB


def test_docs_build_strict(tmp_path: Path) -> None:
    if importlib.util.find_spec("mkdocs") is None:
        pytest.fail("mkdocs is not installed in this environment: it is a dev dependency "
                    "(pip install -e '.[dev]', or make test, installs it)")
    site = tmp_path / "site"
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file",
         str(ROOT / "mkdocs.yml"), "--site-dir", str(site)],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, (f"mkdocs build --strict failed (exit {result.returncode}):\n"
                                    f"{result.stdout}\n{result.stderr}")
    assert (site / "index.html").is_file()


def test_readme_is_a_newcomers_page() -> None:
    size = README.stat().st_size
    assert size <= README_MAX_BYTES, (f"README.md has {size} bytes, more than "
                                      f"{README_MAX_BYTES}: move the detail into docs/")
    text = README.read_text(encoding="utf-8")
    assert "make demo" in text and "make test" in text


def test_readme_links_and_picture_exist() -> None:
    text = README.read_text(encoding="utf-8")
    targets = re.findall(r"\]\((docs/[^)#\s]+)", text)
    assert "docs/dashboard.jpg" in targets
    missing = [t for t in targets if not (ROOT / t).is_file()]
    assert not missing, f"README.md links to files that do not exist: {missing}"
