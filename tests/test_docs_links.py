"""Every link in the project's markdown resolves: relative paths to files that exist in the repository, `#anchors`
to a heading of the target file (GitHub's heading slugs), and no document points outside the repository."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SKIP_DIRS = {".venv", "runs", ".git", "node_modules", ".pytest_cache", ".mypy_cache", ".ruff_cache"}
LINK = re.compile(r"(?<!!)\[[^\]\n]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$")
FENCE = re.compile(r"^\s*(```|~~~)")


def markdown_files() -> list[Path]:
    """The repository's markdown files, outside virtual environments and run folders."""
    return sorted(p for p in ROOT.rglob("*.md") if not SKIP_DIRS & set(p.relative_to(ROOT).parts))


def prose_lines(text: str) -> list[str]:
    """The lines of a markdown text outside fenced code blocks."""
    out, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out.append(line)
    return out


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: inline code marks and links dropped, lower case, punctuation other than
    `-` and `_` removed, spaces to `-`."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text.lower())
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a markdown file (repeated headings get GitHub's `-1`, `-2` suffixes)."""
    seen: dict[str, int] = {}
    out = set()
    for line in prose_lines(path.read_text(encoding="utf-8")):
        m = HEADING.match(line)
        if not m:
            continue
        s = slug(m.group(1))
        n = seen.get(s, 0)
        out.add(s if n == 0 else f"{s}-{n}")
        seen[s] = n + 1
    return out


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
    """The links of one markdown file under `root` that do not resolve, each as `file: target (why)`."""
    bad = []
    rel = path.relative_to(root)
    for line in prose_lines(path.read_text(encoding="utf-8")):
        for target in LINK.findall(line):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto: ...
                continue
            file_part, _, anchor = target.partition("#")
            dest = path if not file_part else (path.parent / file_part).resolve()
            if root not in dest.parents and dest != root:
                bad.append(f"{rel}: {target} (outside the repository)")
                continue
            if not dest.exists():
                bad.append(f"{rel}: {target} (no such file)")
                continue
            if anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                bad.append(f"{rel}: {target} (no heading with that anchor)")
    return bad


def test_that_the_slugs_follow_githubs_rules() -> None:
    assert slug("E-stop, land-all and the local bus") == "e-stop-land-all-and-the-local-bus"
    assert slug("Run a mission: `marvel up`") == "run-a-mission-marvel-up"
    assert slug("The lockstep world, benchmarks and tools") == "the-lockstep-world-benchmarks-and-tools"


def test_that_a_broken_link_and_an_outside_link_are_found(tmp_path: Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "usage.md").write_text("# Usage\n", encoding="utf-8")
    doc = tmp_path / "docs" / "probe.md"
    doc.write_text("# Top\n\n[ok](#top) [gone](missing.md) [out](../../etc/passwd) [bad](usage.md#no-such-heading)\n"
                   "[fine](usage.md#usage)\n```\n[in code](nowhere.md)\n```\n", encoding="utf-8")
    bad = broken_links(doc, tmp_path)
    assert [b.split(" (")[1] for b in bad] == ["no such file)", "outside the repository)",
                                               "no heading with that anchor)"]


@pytest.mark.parametrize("path", markdown_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_that_every_link_resolves(path: Path) -> None:
    assert broken_links(path) == []


def test_that_no_file_cites_documents_outside_the_repository() -> None:
    outside = re.compile(r"\.\./shared/docs|marvel-reference\.md|middleware-and-radio\.md")
    hits = []
    for p in ROOT.rglob("*"):
        if SKIP_DIRS & set(p.relative_to(ROOT).parts) or not p.is_file() or p.suffix not in {".py", ".md", ".toml"}:
            continue
        if p == Path(__file__).resolve():
            continue
        hits += [f"{p.relative_to(ROOT)}:{i}" for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
                 if outside.search(line)]
    assert hits == []
