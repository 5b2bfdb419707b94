"""The repository is self-contained: every design note the code cites exists, with the
section it names, and no citation points outside the repository."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SOURCES = sorted(p for d in ("tpgmm_jax", "sims", "experiments", "benchmarks", "tests")
                 for p in (ROOT / d).rglob("*.py") if p != Path(__file__).resolve())
# `docs/NAME.md` optionally followed by a quoted section name, across comment lines.
CITATION = re.compile(r"docs/(\w+)\.md`?,? *(?:\"([^\"]+)\"|'([^']+)')|docs/(\w+)\.md")


def _flat(text: str) -> str:
  """Comment and docstring line breaks folded to one space."""
  return re.sub(r"\n[ \t]*#?[ \t]*", " ", text)


def _sections(doc: Path) -> list[str]:
  """A note's headings and bold items, lower case, spaces folded."""
  text = doc.read_text()
  names = [m.group(1) for m in re.finditer(r"^#+\s+(.+)$", text, re.M)]
  names += re.findall(r"\*\*(.+?)\*\*", _flat(text), re.S)
  return [" ".join(n.lower().split()) for n in names]


def _citations():
  for path in SOURCES + [ROOT / "README.md"]:
    for m in CITATION.finditer(_flat(path.read_text())):
      yield path.relative_to(ROOT), m.group(1) or m.group(4), m.group(2) or m.group(3)


def test_cited_notes_and_sections_exist():
  cites = list(_citations())
  assert len(cites) >= 10  # the scan finds the code's citations
  for path, name, section in cites:
    doc = ROOT / "docs" / f"{name}.md"
    assert doc.is_file(), f"{path} cites docs/{name}.md, which does not exist"
    if section:
      wanted = " ".join(section.lower().split())
      assert any(s.startswith(wanted) for s in _sections(doc)), (
          f"{path} cites docs/{name}.md, {section!r}: no such heading or bold item")


@pytest.mark.parametrize("outside", ["NOTATION.md", "STACK.md", "../shared", "shared/"])
def test_no_citation_outside_the_repository(outside):
  found = [str(p.relative_to(ROOT)) for p in SOURCES + sorted((ROOT / "docs").glob("*.md"))
           + [ROOT / "README.md"] if outside in p.read_text()]
  assert not found, found
