"""benchmarks/run_all.py: RESULTS.md blocks are replaced in place, prose kept, failures marked."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "run_all.py"


def _load():
    spec = importlib.util.spec_from_file_location("run_all", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_blocks_are_replaced_in_place_and_appended_when_missing():
    ra = _load()
    text = ("# R\n\nprose before\n\n<!-- BEGIN run_all:a -->\nold a\n<!-- END run_all:a -->\n\nprose between\n\n"
            "<!-- BEGIN run_all:b -->\nold b\n<!-- END run_all:b -->\n")
    new = ra.replace_block(text, "a", "new a\n| 1 |")
    assert "old a" not in new and "new a\n| 1 |" in new and "old b" in new
    assert new.index("prose before") < new.index("new a") < new.index("prose between") < new.index("old b")
    new2 = ra.replace_block(new, "c", "fresh c")
    assert new2.startswith(new.rstrip()) and "## c (`benchmarks/run_all.py`)" in new2
    assert "<!-- BEGIN run_all:c -->\nfresh c\n<!-- END run_all:c -->" in new2
    failed = ra.mark_failed(new2, "b", "abc123", "exit status 1")
    assert "Not regenerated at abc123" in failed and "old b" in failed
    assert ra._markdown('table\n| x |\n{"json": 1}\n') == "table\n| x |"


def test_every_benchmark_script_exists_and_unknown_names_are_refused(tmp_path):
    ra = _load()
    for name, (cmd, minutes, what) in ra.BENCHMARKS.items():
        scripts = [c for c in cmd if c.endswith(".py")]
        assert all(Path(s).exists() for s in scripts), name
        assert minutes > 0 and what
    p = subprocess.run([sys.executable, str(SCRIPT), "--only", "nope", "--results", str(tmp_path / "R.md")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "unknown benchmark" in p.stderr and "main_job" in p.stderr
    assert not (tmp_path / "R.md").exists()  # nothing written
