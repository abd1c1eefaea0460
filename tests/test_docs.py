"""The docs stay readable and true to the tree: a short README, one page per method, links that resolve, and no
histories of defaults in docstrings (they leak into ``--help``; they belong in ``CHANGELOG.md``)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
METHODS = ("kplanes", "nerfbusters", "protocol", "disentangle", "triplane", "laplace")
"""The method pages ``docs/methods/<name>.md``."""
HISTORY_PHRASES = ("the default before", "previous default", "was the default")
"""Phrases that mark a history of defaults (case-insensitive)."""
_FENCE = re.compile(r"^```.*?^```", re.S | re.M)
_CODE_SPAN = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def doc_files() -> list[Path]:
    """The Markdown files whose links must resolve."""
    files = [README, ROOT / "CHANGELOG.md", ROOT / "benchmarks" / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return [f for f in files if f.exists()]


def links(text: str) -> list[str]:
    """Targets of the Markdown links and images of ``text`` outside code blocks and code spans."""
    prose = _CODE_SPAN.sub("", _FENCE.sub("", text))
    return _LINK.findall(prose)


def anchors(text: str) -> set[str]:
    """GitHub's anchors of the headings of ``text``."""
    out = set()
    for line in _FENCE.sub("", text).splitlines():
        match = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if match:
            slug = re.sub(r"[^\w\- ]", "", match.group(1).lower()).replace(" ", "-")
            out.add(slug)
    return out


def broken_links(path: Path) -> list[str]:
    """Links of ``path`` to files of the repository (or headings in them) that do not exist."""
    text = path.read_text()
    broken = []
    for target in links(text):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file_part, _, fragment = target.partition("#")
        resolved = (path.parent / file_part).resolve() if file_part else path
        if not resolved.exists():
            broken.append(target)
        elif fragment and resolved.suffix == ".md" and fragment not in anchors(resolved.read_text()):
            broken.append(target)
    return broken


def test_readme_is_short():
    lines = README.read_text().splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; per-method detail goes to docs/methods/"


def test_readme_links_every_method_page_and_each_exists():
    linked = {t.partition("#")[0] for t in links(README.read_text()) if t.startswith("docs/methods/")}
    linked.discard("docs/methods/")
    for target in linked:
        assert (ROOT / target).is_file(), f"README links {target}, which does not exist"
    assert {f"docs/methods/{m}.md" for m in METHODS} <= linked
    pages = {f"docs/methods/{p.name}" for p in (ROOT / "docs" / "methods").glob("*.md")}
    assert pages <= linked, f"method pages the README does not link: {sorted(pages - linked)}"


@pytest.mark.parametrize("path", doc_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_links_resolve(path):
    assert broken_links(path) == []


def test_link_check_catches_a_broken_link(tmp_path):
    page = tmp_path / "page.md"
    (tmp_path / "there.md").write_text("# A heading\n")
    page.write_text(
        "[ok](there.md) [ok](there.md#a-heading) [gone](missing.md) [bad anchor](there.md#nope) "
        "`[in code](nowhere.md)` [web](https://docs.nerf.studio)\n```\n[fenced](nowhere.md)\n```\n"
    )
    assert broken_links(page) == ["missing.md", "there.md#nope"]


def test_method_pages_follow_the_per_method_format():
    for method in METHODS:
        text = (ROOT / "docs" / "methods" / f"{method}.md").read_text()
        for section in ("## Running the method", "## Outputs", "## Caveats", "## Headline result", "## References"):
            assert section in text, f"docs/methods/{method}.md lacks {section!r}"


def test_readme_keeps_the_blocks_that_ci_and_tests_read():
    text = README.read_text()
    block = re.search(r"<!-- test-command -->\n```bash\n(.+?)\n```\n<!-- /test-command -->", text, re.S)
    assert block is not None and text.count("<!-- test-command -->") == 1
    assert block.group(1).startswith("python3 -m venv .venv && ") and "pytest -q" in block.group(1)
    assert "ns-train kplanes-small --data data/demo" in text  # the main job
    recipe = (ROOT / "docs" / "methods" / "protocol.md").read_text()
    assert re.search(r"<!-- two-video-recipe -->\s*```bash\n.*?```\s*<!-- /two-video-recipe -->", recipe, re.S)


def docstrings(source: str) -> list[tuple[int, str]]:
    """Every docstring of ``source``: module, class and function docstrings and the string statements after
    assignments that tyro shows as field help."""
    return [
        (node.lineno, node.value.value)
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)
    ]


def histories(source: str) -> list[tuple[int, str]]:
    """The docstrings of ``source`` that tell a history of defaults."""
    return [(line, doc) for line, doc in docstrings(source) if any(p in doc.lower() for p in HISTORY_PHRASES)]


def test_history_check_catches_a_field_docstring():
    source = 'class C:\n    x: int = 1\n    """Steps; the default before 2026-12-16 was 2."""\n'
    assert histories(source) == [(3, "Steps; the default before 2026-12-16 was 2.")]
    assert histories('"""A module."""\nX = 1\n"""One, the current default."""\n') == []


def test_no_history_of_defaults_in_docstrings():
    found = []
    for folder in ("prob3d_plugins", "method_configs"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for line, doc in histories(path.read_text()):
                found.append(f"{path.relative_to(ROOT)}:{line}: {doc.strip()[:80]}")
    assert found == [], "histories of defaults belong in CHANGELOG.md:\n" + "\n".join(found)
