"""Pointers that stay true: every relative link in the README and docs/ names a file that exists and, with
an anchor, a section heading of that file; every repository path cited in the code, the scripts and the docs
(docs/..., scripts/..., tests/..., a stage file) exists."""

from __future__ import annotations

import re

from helpers import REPO

DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
CODE = [*sorted(REPO.glob("*.py")), *sorted((REPO / "scripts").glob("*")), *sorted((REPO / "tests").glob("*.py"))]
CITED = re.compile(r"(?<![\w./-])((?:docs|scripts|tests|\.ci)/[\w./-]*\w)")  # paths below the repository root


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    h = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return h.replace(" ", "-")


def anchors(path) -> set[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    return {slug(m.group(1)) for m in re.finditer(r"^#+ (.+)$", text, re.M)}


def test_links_in_readme_and_docs_resolve():
    bad = []
    for doc in DOCS:
        for target in re.findall(r"\]\(([^)\s]+)\)", doc.read_text()):
            if re.match(r"[a-z]+://", target) or target.startswith("mailto:"):
                continue
            path, _, anchor = target.partition("#")
            dest = (doc.parent / path).resolve() if path else doc
            if not dest.exists():
                bad.append(f"{doc.name}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                bad.append(f"{doc.name}: {target} (no such section)")
    assert not bad, "\n".join(bad)


def test_repository_paths_cited_in_code_and_docs_exist():
    bad = []
    for f in DOCS + CODE:
        if f.is_dir() or f.suffix not in (".py", ".md", ".sh", ".txt", ""):
            continue
        for path in set(CITED.findall(f.read_text())):
            if not any((REPO / (path + ext)).exists() for ext in ("", ".py", ".sh")):  # stage_cmd adds ".py"
                bad.append(f"{f.relative_to(REPO)}: {path}")
    assert not bad, "\n".join(sorted(bad))


SECTION = re.compile(r"\b(README(?:\.md)?|docs/\w+\.md),? \"([^\"]+)\"")  # `docs/data.md, "SAC speed"`


def headings(path) -> set[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    return {re.sub(r"`", "", m.group(1)).strip() for m in re.finditer(r"^#+ (.+)$", text, re.M)}


def test_sections_cited_by_name_exist():
    """A comment or doc that sends the reader to a section by its title (`docs/data.md, "SAC speed"`) names a
    heading of that file (the start of one: titles may go on in parentheses)."""
    bad = []
    for f in DOCS + CODE:
        if f.is_dir() or f.suffix not in (".py", ".md", ".sh", ".txt", ""):
            continue
        text = re.sub(r"\s*\n\s*#?\s*", " ", f.read_text())  # a citation may wrap onto the next comment line
        for doc, title in SECTION.findall(text):
            target = REPO / (doc if doc.endswith(".md") else "README.md")
            if not any(re.match(re.escape(title) + r"(\W|$)", h) for h in headings(target)):
                bad.append(f"{f.relative_to(REPO)}: {doc}, {title!r}")
    assert not bad, "\n".join(sorted(set(bad)))
