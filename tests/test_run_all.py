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
    text = (
        "# R\n\nprose before\n\n<!-- BEGIN run_all:a -->\nold a\n<!-- END run_all:a -->\n\nprose between\n\n"
        "<!-- BEGIN run_all:b -->\nold b\n<!-- END run_all:b -->\n"
    )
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
    p = subprocess.run(
        [sys.executable, str(SCRIPT), "--only", "nope", "--results", str(tmp_path / "R.md")],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2 and "unknown benchmark" in p.stderr and "main_job" in p.stderr
    assert not (tmp_path / "R.md").exists()  # nothing written


RESULTS = SCRIPT.parent / "RESULTS.md"
BENCH = SCRIPT.parent


def test_every_entry_has_a_block_and_its_minutes_are_the_blocks_wall_time():
    """An entry of BENCHMARKS has a non-empty block, and its minutes are that block's wall time (rounded up)."""
    import math
    import re

    ra = _load()
    text = RESULTS.read_text()
    for name, (cmd, minutes, what) in ra.BENCHMARKS.items():
        assert ra.has_block(text, name), f"{name}: no block in RESULTS.md (move it to CANDIDATES)"
        if name in ra.ESTIMATED:
            continue
        wall = ra.block_wall_s(text, name)
        assert wall is not None, f"{name}: the block's stamp records no wall time"
        assert minutes == max(1, math.ceil(wall / 60)), (name, minutes, wall)
    for name in ra.CANDIDATES:
        assert name not in ra.BENCHMARKS
        assert not ra.has_block(text, name), f"{name} has a block now: move it to BENCHMARKS"
    # the docstring's total is the sum of the entries
    total = sum(m for _, m, _ in ra.BENCHMARKS.values())
    stated = re.search(r"about (\d+) minutes", ra.__doc__)
    assert stated and int(stated.group(1)) == total, (stated and stated.group(1), total)
    cand = re.search(r"CANDIDATES` \((\d+) entries, about\s+(\d+) minutes", ra.__doc__)
    assert cand and int(cand.group(1)) == len(ra.CANDIDATES)
    assert int(cand.group(2)) == sum(m for _, m, _ in ra.CANDIDATES.values())


def test_candidates_are_refused_nowhere_but_not_run_by_default(tmp_path):
    ra = _load()
    assert set(ra.CANDIDATES).isdisjoint(ra.BENCHMARKS)
    for name, (cmd, minutes, what) in ra.CANDIDATES.items():
        assert all(Path(c).exists() for c in cmd if c.endswith(".py")), name
        assert minutes > 0 and what


def test_front_table_is_built_from_records(tmp_path):
    """Two records -> their rows, in the scenarios' order, a † on the transcribed one, '—' where not measured."""
    import json

    ra = _load()
    (tmp_path / "b.json").write_text(
        json.dumps(
            {
                "name": "b",
                "provenance": "transcribed",
                "source": "RESULTS.md § x, commit abc1234",
                "commit": "abc1234",
                "machine_short": "EPYC",
                "front": [
                    {
                        "scenario": "tiny +1",
                        "controller": "PO4AO `cpu`",
                        "training": [3.014, 0.055],
                        "frozen": [3.04, 0.04],
                        "nm": None,
                        "seeds": "4/5/6 / 3000/3001",
                        "link": "docs/notes/n.md#tiny",
                    }
                ],
            }
        )
    )
    (tmp_path / "a.json").write_text(
        json.dumps(
            {
                "name": "a",
                "provenance": "measured",
                "commit": "def5678",
                "machine": "Xeon, 2 cores",
                "front": [
                    {
                        "scenario": "ghost-like +1",
                        "controller": "PO4AO `cpu`",
                        "training": [3.176, 0.023],
                        "frozen": [3.173, 0.028],
                        "nm": 131.3,
                        "integrator_nm": 227.4,
                        "seeds": "4/5/6 / 2000/2001",
                    }
                ],
            }
        )
    )
    table = ra.front_table(tmp_path).splitlines()
    assert table[0].startswith("| scenario")
    assert table[2] == (
        "| ghost-like +1 | PO4AO `cpu` | 3.176 ± 0.023 | 3.173 ± 0.028 | 131.3 (227.4) | — | "
        "4/5/6 / 2000/2001 | def5678 | Xeon, 2 cores |"
    )
    assert table[3] == (
        "| tiny +1 | [PO4AO `cpu`](docs/notes/n.md#tiny) | 3.014 ± 0.055 | 3.040 ± 0.040 | — | — | "
        "4/5/6 / 3000/3001 | abc1234† | EPYC |"
    )
    assert table[-1].startswith("† transcribed")
    # and the block in RESULTS.md is replaced in place, nothing else touched
    text = "# R\n\n<!-- BEGIN front_page -->\nold\n<!-- END front_page -->\n\nprose\n"
    new = ra.replace_front_page(text, "T")
    assert new == "# R\n\n<!-- BEGIN front_page -->\nT\n<!-- END front_page -->\n\nprose\n"


def test_front_page_in_results_is_what_the_records_give():
    """RESULTS.md's front table is the generated one (regenerate: run_all.py --front-page)."""
    ra = _load()
    text = RESULTS.read_text()
    assert ra.replace_front_page(text, ra.front_table()) == text
    assert text.index("<!-- BEGIN front_page -->") < 400  # at the top


def test_records_say_where_they_come_from():
    import json

    for path in sorted((BENCH / "records").glob("*.json")):
        rec = json.loads(path.read_text())
        assert rec["provenance"] in ("measured", "transcribed"), path
        assert rec.get("commit") and rec.get("date"), path
        if rec["provenance"] == "transcribed":
            assert "commit" in rec["source"] and ("RESULTS.md" in rec["source"] or "docs/notes" in rec["source"]), path


def test_no_benchmark_script_imports_another_script():
    """Scripts share helpers through benchmarks/_common.py only (issue 27 item 5)."""
    import re

    scripts = {p.stem for p in BENCH.rglob("*.py") if not p.name.startswith("_")}
    # benchmarks/experiment.py belongs to the experiments branch, which drops its heldout_seeds import
    checked = [p for p in BENCH.rglob("*.py") if p.name != "experiment.py"]
    bad = []
    for p in checked:
        for line in p.read_text().splitlines():
            m = re.match(r"\s*(?:from|import)\s+(\w+)", line)
            if m and m.group(1) in scripts:
                bad.append(f"{p.relative_to(BENCH)}: {line.strip()}")
    assert not bad, bad
    assert not list(BENCH.glob("*.py")) or {p.name for p in BENCH.glob("*.py")} <= {
        "run_all.py",
        "experiment.py",
        "_common.py",
    }, "scripts belong in speed/ or studies/"


def _slugs(md: str) -> set[str]:
    """GitHub's heading anchors of a markdown text (duplicates get -1, -2, ...)."""
    import re

    seen: dict[str, int] = {}
    out = set()
    in_code = False
    for line in md.splitlines():
        if line.startswith("```"):
            in_code = not in_code
        m = None if in_code else re.match(r"#{1,6} (.*)$", line)
        if m:
            s = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
            n = seen.get(s, 0)
            seen[s] = n + 1
            out.add(s if n == 0 else f"{s}-{n}")
    return out


def test_links_into_results_and_notes_resolve():
    """Every relative link of README.md, RESULTS.md and docs/ (notes included) names a file and a heading there."""
    import re

    root = BENCH.parent
    files = [root / "README.md", RESULTS, *sorted((root / "docs").rglob("*.md"))]
    bad = []
    for f in files:
        text = f.read_text()
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (f.parent / path).resolve() if path else f
            if not dest.exists():
                bad.append(f"{f.relative_to(root)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in _slugs(dest.read_text()):
                bad.append(f"{f.relative_to(root)}: {target} (no such heading)")
    assert not bad, "\n".join(bad)


def test_write_record_from_a_json_line_and_old_rows_kept_as_transcribed(tmp_path):
    import json

    ra = _load()
    values = {
        "scenario": "ghost-like",
        "extra_delay": 1,
        "preset": "cpu",
        "overrides": [],
        "heldout": [2000, 2001],
        "rows": [
            {"seed": 4, "ratio": 3.0, "frozen": 3.1, "po_nm": 130.0, "int_nm": 220.0},
            {"seed": 5, "ratio": 3.2, "frozen": 3.3, "po_nm": 132.0, "int_nm": 230.0},
        ],
    }
    cmd = [sys.executable, "benchmarks/studies/heldout_seeds.py", "--seeds", "4", "5", "--heldout", "2000", "2001"]
    path = ra.write_record("heldout_seeds", cmd, "| table |\n" + json.dumps(values) + "\n", "abc1234", 61.0, tmp_path)
    rec = json.loads(path.read_text())
    assert rec["provenance"] == "measured" and rec["commit"] == "abc1234" and rec["mode"] == "sync"
    assert rec["seeds"] == ["4", "5"] and rec["heldout"] == ["2000", "2001"] and rec["values"] == values
    (row,) = rec["front"]
    assert row["scenario"] == "ghost-like +1" and row["controller"] == "PO4AO `cpu`" and row["nm"] == 131.0
    assert abs(row["training"][0] - 3.1) < 1e-12 and row["seeds"] == "4/5 / 2000/2001"
    assert "†" not in ra.front_table(tmp_path)
    # an entry without an extractor keeps its transcribed rows, still marked, with their own commit
    (tmp_path / "linear_gap.json").write_text(
        json.dumps(
            {
                "name": "linear_gap",
                "provenance": "transcribed",
                "source": "RESULTS.md § x, commit old1234",
                "commit": "old1234",
                "machine_short": "EPYC",
                "front": [{"scenario": "tiny +1", "controller": "PO4AO `cpu`", "frozen": 3.04}],
            }
        )
    )
    ra.write_record(
        "linear_gap", [sys.executable, "x.py", "--parallel", "process"], "no json\n", "new5678", 5.0, tmp_path
    )
    rec = json.loads((tmp_path / "linear_gap.json").read_text())
    assert rec["provenance"] == "measured" and rec["mode"] == "parallel" and rec["values"] is None
    assert rec["front"][0]["transcribed"] and rec["front"][0]["commit"] == "old1234"
    assert "| old1234† | EPYC |" in ra.front_table(tmp_path)


def test_front_page_option_measures_nothing(tmp_path):
    import json

    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "a.json").write_text(
        json.dumps(
            {
                "name": "a",
                "provenance": "measured",
                "commit": "c0ffee1",
                "date": "d",
                "machine": "m",
                "front": [{"scenario": "tiny +1", "controller": "PO4AO `cpu`", "frozen": 3.0}],
            }
        )
    )
    results = tmp_path / "R.md"
    results.write_text("# R\n\nprose\n")
    p = subprocess.run(
        [sys.executable, str(SCRIPT), "--front-page", "--results", str(results), "--records", str(tmp_path / "rec")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 0, p.stderr
    text = results.read_text()
    assert text.startswith("# R\n\n<!-- BEGIN front_page -->\n| scenario") and text.endswith("prose\n")
    assert "| tiny +1 | PO4AO `cpu` | — | 3.00 | — | — | — | c0ffee1 | m |" in text


def test_every_front_row_has_an_entry_that_regenerates_it(tmp_path):
    # `run_all.py --front-rows` re-measures the whole front table at one commit: every record with front
    # rows must be an entry it can run; with --list it only says which and how long
    ra = _load()
    names = ra.front_entries()
    assert names and set(names) <= {**ra.BENCHMARKS, **ra.CANDIDATES}.keys()
    rec = tmp_path / "records"
    rec.mkdir()
    (rec / "x.json").write_text('{"front": [{"scenario": "s", "controller": "c"}]}')
    (rec / "y.json").write_text('{"front": []}')
    assert ra.front_entries(rec) == ["x"]
    p = subprocess.run(
        [sys.executable, str(SCRIPT), "--front-rows", "--list"], capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 0, p.stderr
    assert f"the front table's {len(names)} entries" in p.stderr and all(n in p.stderr for n in names)


def test_study_front_rows_name_each_controller_with_mean_and_spread():
    ra = _load()
    base = {
        "scenario": "ghost-like",
        "summary": [
            {"delay": 0, "controller": "best-gain integrator", "ratio": [1.0, 0.0], "nm": [130.0, 1.0],
             "integrator_nm": 130.0, "heldout": [3000, 3001], "training_seeds": [], "gain": [1.5, 1.5]},
            {"delay": 0, "controller": "MIMO linear predictor", "ratio": [2.3, 0.02], "nm": [109.26, 0.5],
             "integrator_nm": 130.0, "heldout": [3000, 3001], "training_seeds": [], "gain": []},
            {"delay": 2, "controller": "PO4AO `cpu`", "ratio": [3.2, 0.1], "nm": [161.6, 2.0],
             "integrator_nm": 324.1, "heldout": [3000, 3001], "training_seeds": [4, 5, 6], "gain": []},
        ],
    }  # fmt: skip
    rows = ra._front_rows("baselines_every_delay", base)
    assert [(r["scenario"], r["controller"], r["frozen"], r["nm"], r["seeds"]) for r in rows] == [
        ("ghost-like +0", "MIMO linear predictor", [2.3, 0.02], 109.3, "— / 3000/3001"),
        ("ghost-like +2", "PO4AO `cpu`", [3.2, 0.1], 161.6, "4/5/6 / 3000/3001"),
    ]
    sup = {"seed": 6, "rows": [
        {"preset": "cpu-path", "shift_pitch": sh, "mode": mode, "seed": s, "ratio": ratio, "integrator_nm": 250.0,
         "po4ao_nm": 140.0, "worst_block_nm": 150.0, "path_trips": [], "guard_trips": []}
        for sh, mode, s, ratio in [(0.0, "frozen", 3004, 4.6), (0.27, "frozen", 3004, 3.3), (0.27, "frozen", 3005, 3.5),
                                   (0.27, "learning", 3004, 3.6)]
    ]}  # fmt: skip
    rows = ra._front_rows("cpu_path_misregistration", sup)  # frozen rows: gain_floor_cpu_path's three seeds
    assert [(r["scenario"], r["controller"], r["training"], r["frozen"], r["seeds"]) for r in rows] == [
        (
            "misregistration 80 µm, +1",
            "PO4AO `cpu-path` + path supervisor, still learning",
            3.6,
            None,
            "6 / 3004",
        ),
    ]
    assert rows[0]["trips"] == "0 in 1 run"
    floor = {"preset": "cpu", "rows": [
        {"training_seed": t, "shift_pitch": 0.405, "arm": arm, "min_gain": 1.1, "seed": s, "ratio": 1.0,
         "integrator_nm": 280.0, "po4ao_nm": 290.0, "guard_trips": [500] if (arm == "on" and t == 4) else []}
        for t in (4, 5) for s in (3006, 3007) for arm in ("on", "off")
    ]}  # fmt: skip
    rows = ra._front_rows("gain_floor", floor)
    assert [(r["controller"], r["trips"]) for r in rows] == [
        ("PO4AO `cpu` (gain floor 1.1, the default)", "2 in 4 runs"),
        ("PO4AO `cpu`, gain floor off", "0 in 4 runs"),
    ]
    table = ra.front_table()
    assert "| guard trips |" in table.splitlines()[0]
