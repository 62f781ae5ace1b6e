"""Every relative link and picture in the markdown users read (README.md, probes/README.md,
docs/**/*.md) names a file that exists, so that moving a doc or a picture cannot leave a dead
link behind."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _docs() -> list[Path]:
    return [ROOT / "README.md", ROOT / "probes" / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


@pytest.mark.fast
def test_every_relative_markdown_link_resolves() -> None:
    broken = []
    for doc in _docs():
        # fenced blocks hold commands and output, not links
        text = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
        for target in LINK.findall(text):
            if re.match(r"[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
                continue  # a URL, or an anchor in the same file
            if not (doc.parent / target.split("#")[0]).exists():
                broken.append(f"{doc.relative_to(ROOT)}: {target}")
    assert not broken, broken


@pytest.mark.fast
def test_the_link_check_reads_every_doc() -> None:
    """A pattern that matched nothing would pass the check above on any tree."""
    found = sum(len(LINK.findall(doc.read_text())) for doc in _docs())
    assert found > 50
