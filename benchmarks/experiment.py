"""One of the paper's experiments as RESULTS.md reports it: ``po4ao experiment`` and its tables.

Runs ``po4ao experiment NAME --out DIR --json [ARGS]`` in a child process (one thread per
cell), then prints the experiment's own results table (``results.md``: the "Results" and
"The paper beside ours" sections) under a line with the command, date, machine, commit, load
and wall time, and the experiment's JSON summary as the last line::

    python benchmarks/experiment.py NAME [--out DIR] [-- ARGS passed to po4ao experiment]

e.g. ``python benchmarks/experiment.py delay -- --jobs 2`` or ``python benchmarks/experiment.py
misregistration -- --set realtime.guard_fast_factor=2 --set realtime.guard_follow=true``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import child_json, commit  # noqa: E402


def _sections(md: str, titles: tuple[str, ...]) -> str:
    """The ``## `` sections of ``md`` whose titles start with one of ``titles``, in order."""
    out = []
    for part in md.split("\n## ")[1:]:
        if part.startswith(titles):
            out.append("#### " + part.strip())
    return "\n\n".join(out)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    rest = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("name", help="delay, flux, history or misregistration")
    ap.add_argument("--out", default=None, help="experiment directory (default: a temporary one)")
    args = ap.parse_args(argv)
    out = args.out or tempfile.mkdtemp(prefix=f"po4ao-experiment-{args.name}-")
    cmd = [sys.executable, "-m", "po4ao.cli", "experiment", args.name, "--out", out, "--overwrite", "--json", *rest]
    load0, t0 = os.getloadavg()[0], time.time()
    summary = child_json(cmd)
    wall = time.time() - t0
    stamp = commit()
    md = Path(summary["table"]).read_text()
    shown = " ".join(shlex.quote(a) for a in ["po4ao", "experiment", args.name, "--out", "DIR", "--json", *rest])
    print(
        f"`{shown}`, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(t0))}, {platform.machine()} "
        f"{os.cpu_count()} cores, commit {stamp}, load {load0:.1f} -> {os.getloadavg()[0]:.1f}, "
        f"**{wall:.0f} s**; sync mode, one thread per cell.\n"
    )
    print(_sections(md, ("Results", "The paper beside ours")))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
