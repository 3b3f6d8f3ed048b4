"""Every cross-reference in the docs and in code comments resolves to a file in the repository.

Checked in README.md, docs/**/*.md and bench/README.md: relative Markdown links (and their
``#anchor`` when they point at a Markdown page) and backticked repository paths such as
``docs/guides/tuning.md`` or ``bench/loop.py``. Checked in the code folders: every mention
of a ``docs/....md`` page, and that no file cites the reference notes the project was built
from, which are not part of it, nor an issue tracker ("issue 5"), which is not either.
"""
from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CODE_DIRS = ("daemon", "drivers", "config", "tests", "bench")
CODE_SUFFIXES = {".py", ".toml", ".service", ".rules"}
# Notes kept outside the repository while it was written; nothing may point at them.
OUTSIDE_NOTES = ("protocols.md", "second-order.md", "peers.md")
# Top-level folders (and files) a backticked path may start with.
REPO_PREFIXES = ("docs/", "bench/", "config/", "daemon/", "drivers/", "tests/")

LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)|!\[[^\]]*\]\(([^)\s]+)\)")
BACKTICKED = re.compile(r"`([^`\s]+)`")
REPO_PATH = re.compile(r"^(?:%s)[\w./-]*\.(?:md|py|toml|png|service|rules)$"
                       % "|".join(re.escape(p) for p in REPO_PREFIXES))
CODE_DOC_REF = re.compile(r"\bdocs/[\w./-]+\.md\b")
TRACKER_REF = re.compile(r"\bissue #?\d+", re.IGNORECASE)
FENCE = re.compile(r"^(```|~~~)")


def doc_pages() -> list[Path]:
    pages = [ROOT / "README.md", ROOT / "bench" / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return [p for p in pages if p.is_file()]


def code_files() -> list[Path]:
    files = [ROOT / "Makefile"]
    for d in CODE_DIRS:
        files += [p for p in sorted((ROOT / d).rglob("*")) if p.suffix in CODE_SUFFIXES and p.is_file()]
    return files


def prose_lines(text: str) -> Iterator[tuple[int, str]]:
    """(line number, line) outside fenced code blocks; indented code blocks are kept, since
    their commands name repository files too."""
    fenced = False
    for n, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line.lstrip()):
            fenced = not fenced
            continue
        if not fenced:
            yield n, line


def prose(text: str) -> str:
    """The text with fenced code blocks blanked, line numbers kept (a link's text may be
    wrapped over two lines, so links are searched in the whole text, not line by line)."""
    kept = dict(prose_lines(text))
    return "\n".join(kept.get(n, "") for n in range(1, len(text.splitlines()) + 1))


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]|\[([^\]]*)\]\([^)]*\)", lambda m: m.group(1) or "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    found: set[str] = set()
    counts: dict[str, int] = {}
    for _, line in prose_lines(page.read_text(encoding="utf-8")):
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            base = slug(m.group(1))
            k = counts.get(base, 0)
            counts[base] = k + 1
            found.add(base if k == 0 else f"{base}-{k}")
    return found


def broken_links(page: Path) -> list[str]:
    problems: list[str] = []
    text = prose(page.read_text(encoding="utf-8"))
    for m in LINK.finditer(text):
        target = m.group(1) or m.group(2)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):   # http:, mailto: ...
            continue
        path_part, _, anchor = target.partition("#")
        dest = page if not path_part else (page.parent / path_part).resolve()
        where = f"{page.relative_to(ROOT)}:{text.count(chr(10), 0, m.start()) + 1}: {target}"
        if not dest.exists() or ROOT not in (dest, *dest.parents):
            problems.append(f"{where}: no such file in the repository")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            problems.append(f"{where}: no heading with anchor #{anchor} in {dest.relative_to(ROOT)}")
    for m in BACKTICKED.finditer(text):
        path = m.group(1)
        if REPO_PATH.match(path) and not any(c in path for c in "*<>") and not (ROOT / path).exists():
            n = text.count("\n", 0, m.start()) + 1
            problems.append(f"{page.relative_to(ROOT)}:{n}: `{path}`: no such file in the repository")
    return problems


@pytest.mark.parametrize("page", doc_pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_doc_links_resolve(page: Path) -> None:
    assert broken_links(page) == []


def test_docs_exist_for_the_readme_index() -> None:
    # the README promises a docs/ index and a benchmark page; the link checks above only
    # run on pages that exist, so their existence is checked here
    assert (ROOT / "docs" / "README.md").is_file()
    assert (ROOT / "bench" / "README.md").is_file()


def code_lines() -> Iterator[tuple[str, str]]:
    """("path:line", text) of every line of the code files, this test excepted (it names
    the outside notes on purpose)."""
    for path in code_files():
        if path == Path(__file__).resolve():
            continue
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            yield f"{path.relative_to(ROOT)}:{n}", line


def test_code_references_to_docs_resolve() -> None:
    problems = [f"{where}: {m.group(0)}: no such file"
                for where, line in code_lines() for m in CODE_DOC_REF.finditer(line)
                if not (ROOT / m.group(0)).is_file()]
    assert problems == []


def test_code_cites_no_notes_outside_the_repository() -> None:
    problems: list[str] = []
    for where, line in code_lines():
        for name in OUTSIDE_NOTES:
            if re.search(rf"(?<![\w/-]){re.escape(name)}", line):
                problems.append(f"{where}: cites {name}, which is not in the repository")
        if TRACKER_REF.search(line):
            problems.append(f"{where}: cites an issue tracker that is not in the repository")
    assert problems == []
