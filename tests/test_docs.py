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
    found = [
        f"{p.relative_to(ROOT)}:{i}: {line.strip()[:120]}"
        for p in USER_DOCS
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert not found, "\n".join(found)


def test_quick_is_not_described_as_minutes():
    """--quick takes 25-80 s on 2 CPU cores, not 'a few minutes'."""
    from po4ao.cli import build_parser

    parser = build_parser()
    run = next(a for a in parser._actions if a.dest == "command").choices["run"]
    texts = {"po4ao run --help": " ".join(run.format_help().split())}
    texts.update({str(p.relative_to(ROOT)): " ".join(p.read_text().split()) for p in USER_DOCS})
    for where, text in texts.items():
        for m in re.finditer(r"quick", text):
            near = text[max(0, m.start() - 150) : m.end() + 150]
            assert not re.search(r"few minutes|minutes\)", near, re.IGNORECASE), (where, near)
    assert "25-80 s" in texts["po4ao run --help"] and "25-80 s" in texts["README.md"]
