"""The acceptance battery (issue 10's target), slow tier: every bad input one clear line, nothing lost.

Each case of ``tests/_bad_input_battery.py`` is one test: a ``po4ao`` command line in a
subprocess, or a library call in a child process, on the ``tiny`` scenario with the battery's
smallest training budget (``SMALL``), classified as in that module; a test passes when its case is
``clear`` or ``edge_ok``.  The whole battery is ~290 cases of 2-30 s each (about 18 CPU minutes
on the 2-core machine, measured on its 19 ``resume`` cases: 134 s, 70 s CPU), hence the slow
tier and one test per case: ``pytest -m slow tests/test_acceptance_bad_input.py -k resume`` runs
a subset, ``python tests/_bad_input_battery.py`` prints the table.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bad_input_battery as battery  # noqa: E402


def test_battery_cases_are_consistent():
    """Unique names, and every library case has both its spec and its function (fast)."""
    names = [c.name for c in battery.CASES]
    assert len(names) == len(set(names))
    assert set(battery._lib_cases()) == {c.name for c in battery.CASES if c.kind == "lib"}


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """The finished tiny run that the cases needing a run directory copy (built once)."""
    root = tmp_path_factory.mktemp("battery")
    return root, battery.make_base(root)


# Open findings of the battery (case name -> what it found), reported, not fixed: a finding that is fixed shows
# as XPASS, drop it.  The two of commit fb8b7a3 (a resume with a changed delay rewrote gain_scan.json; an
# interrupt in the gain scan printed a resume hint for a directory it had not written) are fixed.
FINDINGS: dict[str, str] = {}


def _param(c):
    marks = [pytest.mark.xfail(reason=FINDINGS[c.name], strict=False)] if c.name in FINDINGS else []
    return pytest.param(c, id=c.name, marks=marks)


@pytest.mark.slow
@pytest.mark.parametrize("case", [_param(c) for c in battery.CASES])
def test_bad_input_case(case, base):
    root, run = base
    result = battery.run_case(case, run, root)
    assert result["class"] in battery.GOOD, f"{case.name}: {result['class']}: {result['detail']}"
