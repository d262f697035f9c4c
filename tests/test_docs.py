"""The manual and its pages: README stays a manual, every relative link of README and docs/
resolves (file and heading), and no text speaks of anything but the product."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    return {anchor(m.group(1)) for m in re.finditer(r"^#{1,6} (.+)$", text, re.M)}


def test_readme_is_a_manual_of_at_most_250_lines():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 250, len(lines)
    headings = [line for line in lines if line.startswith("## ")]
    assert headings[:3] == ["## Two commands", "## A quick tour", "## What the vehicle does"]
    assert "## Exit codes" in headings and headings[-1] == "## Documentation"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_resolves(page):
    broken = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"[a-z]+:", target):                      # http:, mailto:, ...
            continue
        path, _, frag = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif frag and dest.suffix == ".md" and frag not in anchors(dest):
            broken.append(f"{target}: no heading #{frag}")
    assert not broken, broken


def test_the_repository_speaks_of_the_product_only():
    out = subprocess.run(["git", "grep", "-n", "-i", "-E",
                          r"issue [0-9]+|issue #[0-9]+|session [0-9]+|\bhelper'?s? (run|task)",
                          "--", ".", ":!CHANGELOG.md", ":!tests/test_docs.py"],
                         capture_output=True, text=True, cwd=ROOT, timeout=60)
    if out.returncode not in (0, 1):
        pytest.skip(f"not a git checkout ({out.stderr.strip()[:80]})")
    assert out.stdout == "", out.stdout
