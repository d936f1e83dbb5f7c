"""The docs' links lead somewhere: every relative link names a file of the project, every #anchor a heading of
that file (as GitHub makes anchors of headings), and the contents of docs/numbers.md and of the record of
experiments list every section they have."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "records").glob("*.md"))]
WITH_CONTENTS = [ROOT / "docs" / "numbers.md", ROOT / "records" / "experiments.md"]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^(#{1,6}) (.+)$")


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped (hyphens kept), every space a hyphen."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def headings(path: Path) -> list[tuple[int, str]]:
    """(level, text) of the file's headings, outside code blocks."""
    out, fenced = [], False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and (m := HEADING.match(line)):
            out.append((len(m.group(1)), m.group(2)))
    return out


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for _, text in headings(path):
        s = slug(text)
        out.add(s if s not in seen else f"{s}-{seen[s] + 1}")  # GitHub numbers a repeated heading's anchor
        seen[s] = seen.get(s, -1) + 1
    return out


def test_slug_is_githubs() -> None:
    assert slug("The commander's slots near the camera (40 % within 4.5 m)") == (
        "the-commanders-slots-near-the-camera-40--within-45-m")
    assert slug("Vision worker per frame (`bench/vision_latency.py`)") == (
        "vision-worker-per-frame-benchvision_latencypy")


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_relative_link_resolves(doc: Path) -> None:
    broken = []
    for target in LINK.findall(doc.read_text()):
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        path_part, _, anchor = target.partition("#")
        linked = (doc.parent / path_part).resolve() if path_part else doc
        if not linked.exists():
            broken.append(f"{target}: no such file")
        elif anchor and linked.suffix == ".md" and anchor not in anchors(linked):
            broken.append(f"{target}: no heading with that anchor in {linked.name}")
    assert not broken, f"{doc.name}: " + "; ".join(broken)


@pytest.mark.parametrize("doc", WITH_CONTENTS, ids=lambda p: p.name)
def test_contents_list_every_section(doc: Path) -> None:
    text = doc.read_text()
    contents = text[text.index("## Contents"):text.index("\n## ", text.index("## Contents") + 1)]
    listed = set(re.findall(r"\]\(#([^)]+)\)", contents))
    sections = {slug(t) for level, t in headings(doc) if level in (2, 3) and t != "Contents"}
    assert sections - listed == set(), "sections missing from the contents"
    assert listed - sections == set(), "contents entries with no section"
