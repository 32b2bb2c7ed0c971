"""The README and docs/: every relative link (and its #anchor) resolves inside the repository, and the README
stays a front door."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def _anchors(path: Path) -> set:
    """GitHub's anchors of a markdown page's headings: lower case, punctuation dropped, spaces as hyphens."""
    out = set()
    for line in path.read_text(encoding="utf-8").splitlines():
        m = re.match(r"#+\s+(.*)", line)
        if m:
            slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
            out.add(slug)
    return out


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_every_link_resolves_inside_the_repository(page):
    links = LINK.findall(page.read_text(encoding="utf-8"))
    for link in links:
        if re.match(r"[a-z]+://", link):
            continue  # (the OpenPBR specification's own site)
        target, _, anchor = link.partition("#")
        path = (page.parent / target).resolve() if target else page
        assert path.exists(), f"{page.name}: {link} does not exist"
        assert ROOT in path.parents or path == ROOT, f"{page.name}: {link} leaves the repository"
        if anchor:
            assert anchor in _anchors(path), f"{page.name}: {link}: no such heading in {path.name}"


def test_the_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 250
    for page in ("formats", "bsdf", "fitting", "performance", "safety"):
        assert f"(docs/{page}.md)" in text
    # its two set-up commands, the second exactly what CI runs
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    test_command = next(line for line in ci.splitlines() if "pytest" in line and "venv" in line)
    assert test_command.strip() in text
