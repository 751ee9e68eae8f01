"""The user-facing documentation (README.md, docs/*.md) says what things are, in the user's terms.

docs/notes/ holds dated investigation notes, which may cite the issues they answered.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
USER_DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_user_docs_name_no_internal_issue_numbers():
    """'(issue 11)', 'issue #9', 'issues 12-14' mean nothing to a user: say what the thing is."""
    pattern = re.compile(r"\bissues?\s*#?\s*\d+|\(issue\b", re.IGNORECASE)
    found = [f"{p.relative_to(ROOT)}:{i}: {line.strip()[:120]}" for p in USER_DOCS
             for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not found, "\n".join(found)

