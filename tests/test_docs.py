"""The documents that ship: the README's size and examples, links that resolve, and code comments that keep the
why (no dates, no history, no references to documents that do not ship)."""

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md")) + [README, ROOT / "CHANGELOG.md", ROOT / "flexlog/weights/README.md"]
CODE = sorted(p for d in ("flexlog", "station", "planning", "experiments", "tests") for p in (ROOT / d).rglob("*.py"))


def test_the_readme_is_short():
    assert len(README.read_bytes()) <= 12_000


def test_the_readme_speaks_to_users():
    text = README.read_text()
    assert not re.search(r"\bsession|\bstop \d+", text, re.IGNORECASE)
    assert "](runs/" not in text  # run folders do not ship
    for heading in ("## Install", "## Quick start", "## Results", "## Training", "## Tests", "## Layout",
                    "## Licences"):
        assert heading in text, heading


def test_the_readmes_python_examples_parse():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.DOTALL)
    assert len(blocks) >= 3
    for block in blocks:
        ast.parse(block)


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(doc):
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text()):
        if re.match(r"[a-z]+://", target) or target.startswith("mailto:"):
            continue
        assert (doc.parent / target).exists(), f"{doc.relative_to(ROOT)} links to a missing {target}"


def _comments(path: Path) -> list[tuple[int, str]]:
    tokens = tokenize.generate_tokens(io.StringIO(path.read_text()).readline)
    return [(t.start[0], t.string) for t in tokens if t.type == tokenize.COMMENT]


def test_code_comments_hold_no_dates_history_or_unshipped_documents():
    unshipped = re.compile(r"\b(DESIGN|FLEXLOG_SPEC|STYLE|NOTES)\.md\b")
    history = re.compile(r"\b20\d\d-\d\d-\d\d\b|\bsession\b|\bstop \d+\b|\bin earlier (trial )?runs\b", re.IGNORECASE)
    found = []
    for path in CODE:
        text = path.read_text()
        if unshipped.search(text):
            found.append(f"{path.relative_to(ROOT)}: names a document that does not ship")
        for line, comment in _comments(path):
            if history.search(comment):
                found.append(f"{path.relative_to(ROOT)}:{line}: {comment.strip()}")
    assert found == []
