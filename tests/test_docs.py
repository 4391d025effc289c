"""The docs stay reference pages: the pages under docs/ other than the model card total at most
1,200 lines, the README at most 150, and neither docs/ nor the README names a commit (a run's
history and its commit ids belong to experiments/RESULTS.md and to commit messages). Every
relative link in them points at a file that exists."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
REFERENCE_LINES = 1200
README_LINES = 150

# 7 to 40 hex digits standing alone, with at least one digit and one letter a-f: a short or full
# commit id. Requiring both keeps out decimal numbers and all-hex English words ("effaced").
COMMIT_ID = re.compile(r"(?<![0-9A-Za-z_])(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}(?![0-9A-Za-z_])")
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def _reference_pages() -> list:
    return sorted(p for p in DOCS.glob("*.md") if p.name != "model-card.md")


def _lines(path: Path) -> int:
    return len(path.read_text().splitlines())


def test_reference_pages_fit_the_budget():
    pages = _reference_pages()
    assert len(pages) >= 5, [p.name for p in pages]  # the count below is only a test if they are found
    total = sum(_lines(p) for p in pages)
    detail = ", ".join(f"{p.name} {_lines(p)}" for p in pages)
    assert total <= REFERENCE_LINES, f"docs/ reference pages total {total} lines: {detail}"


def test_readme_fits_the_budget():
    assert _lines(ROOT / "README.md") <= README_LINES


def test_the_commit_pattern_finds_ids_and_spares_words():
    text = "at 699277a, full 55ae651f0c2b, in 2026 on 1,480 steps, effaced 0xdeadbeef deadbeef"
    assert COMMIT_ID.findall(text) == ["699277a", "55ae651f0c2b"]


@pytest.mark.parametrize("path", sorted(DOCS.glob("*.md")) + [ROOT / "README.md"],
                         ids=lambda p: p.name)
def test_no_commit_ids(path):
    hits = [(n, m.group(0)) for n, line in enumerate(path.read_text().splitlines(), 1)
            for m in COMMIT_ID.finditer(line)]
    assert not hits, f"{path.relative_to(ROOT)} names commits (line, id): {hits}"


@pytest.mark.parametrize("path", sorted(DOCS.glob("*.md")) + [ROOT / "README.md"],
                         ids=lambda p: p.name)
def test_relative_links_resolve(path):
    targets = [t for t in LINK.findall(path.read_text()) if "://" not in t]
    missing = [t for t in targets if not (path.parent / t).exists()]
    assert not missing, f"{path.relative_to(ROOT)} links to missing files: {missing}"
