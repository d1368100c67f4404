"""docs/conventions.md is what the code cites for its conventions, and the citations hold."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONVENTIONS = ROOT / "docs" / "conventions.md"
# a citation with a section: docs/conventions.md, "Signals and time"
CITATION = re.compile(r'conventions\.md`?,\s+"([^"]+)"')


def _files():
    for folder in ("src", "tests", "docs", "examples"):
        for path in sorted((ROOT / folder).rglob("*")):
            if path.suffix in {".py", ".md", ".toml"} and path.is_file():
                yield path
    yield ROOT / "README.md"


def _sections() -> set[str]:
    text = CONVENTIONS.read_text(encoding="utf-8")
    return {m[1].strip() for m in re.finditer(r"^##+ (.+)$", text, re.M)}


def test_no_citation_of_the_design_notes_outside_the_repository():
    # the design notes are not shipped with the repository: a user cannot follow a citation
    name = "method" + ".md"  # split so this file does not cite it
    cited = [str(p.relative_to(ROOT)) for p in _files() if name in p.read_text(encoding="utf-8")]
    assert cited == []


def test_every_cited_section_exists():
    sections = _sections()
    assert "Signals and time" in sections  # the one most cited
    bad = []
    for path in _files():
        text = " ".join(path.read_text(encoding="utf-8").split())  # citations may wrap lines
        for m in CITATION.finditer(text):
            if not any(s.startswith(m[1]) for s in sections):
                bad.append((str(path.relative_to(ROOT)), m[1]))
    assert bad == []


def test_the_document_pins_down_what_the_code_relies_on():
    text = CONVENTIONS.read_text(encoding="utf-8")
    # T and y_r of the paper's study (not in the paper), the boundary rules, the d wording
    for phrase in ("T = 200", "held at their value at `t = T`", "0 for `t < 0`", "equation error"):
        assert phrase in text, phrase
