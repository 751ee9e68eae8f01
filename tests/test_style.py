"""The tree passes ruff's lint and format check (the rules: [tool.ruff] in pyproject.toml).

Part of the README's test command, so CI runs it; ``ruff check --fix . && ruff format .`` mends most
of what it reports.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _ruff():
    exe = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    if not Path(exe).exists():
        if os.environ.get("CI"):
            pytest.fail("ruff is not installed (the 'test' extra installs it)")
        pytest.skip("ruff is not installed (pip install 'po4ao[test]')")
    return exe


@pytest.mark.parametrize("args", [["check", "."], ["format", "--check", "."]], ids=["lint", "format"])
def test_ruff(args):
    p = subprocess.run([_ruff(), *args], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout[-4000:] + p.stderr[-2000:]
