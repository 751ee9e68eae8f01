"""The layering of docs/architecture.md, checked on the source: no import runs upwards, none runs in a circle."""

from __future__ import annotations

import ast
import re
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "po4ao"

LAYERS = {
    # shared ground: the contract, geometry, calibration, config, run directories
    "config": 0,
    "runs": 0,
    "pipeline": 0,
    "pipeline_check": 0,
    "geometry": 0,
    "calibration": 0,
    "turbulence": 0,
    "sim": 1,
    "backends": 1,
    "rtc": 1,  # plants (rtc: shared-memory streams and the bench plant)
    "control": 2,
    "loop": 2,
    "telemetry": 2,  # controllers, history, the frame loop and its telemetry
    "learning": 3,  # models, replay, trainer
    "agent": 4,  # Algorithm 1, training workers, weight slot, hooks
    "jobs": 5,
    "plots": 5,
    "gym": 5,  # orchestration; Gymnasium environments over the plants
    "monitor": 5,  # the live monitor (its own process): reads run directories, serves a page
    "experiments": 6,  # the paper's experiments: cells, runner, reports, one module per experiment (above jobs)
    "cli": 7,
    "__init__": 8,  # po4ao's lazy top-level exports
    "__main__": 8,  # python -m po4ao
}


def _module(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.get(parts[1] if len(parts) > 1 else "__init__")


def _imports(path: Path):
    mod = _module(path)
    pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - (node.level - 1)]
                yield ".".join(base + ([node.module] if node.module else [])), node.lineno
            elif node.module and node.module.startswith("po4ao"):
                yield node.module, node.lineno
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("po4ao"):
                    yield a.name, node.lineno


def test_every_module_has_a_layer():
    for path in SRC.rglob("*.py"):
        assert _layer(_module(path)) is not None, f"{path}: add its package to LAYERS (and to docs/architecture.md)"


def test_no_import_runs_from_a_lower_layer_to_a_higher_one():
    upward = []
    for path in SRC.rglob("*.py"):
        me = _layer(_module(path))
        for target, line in _imports(path):
            t = _layer(target)
            if t is not None and t > me:
                upward.append(f"{path.relative_to(SRC)}:{line} imports {target}")
    assert not upward, "\n".join(upward)


def _module_graph() -> dict[str, set[str]]:
    """Every module of po4ao -> the po4ao modules it imports, at module or function level.

    ``from .pkg import name`` counts as an import of the submodule ``pkg.name`` where one
    exists, else of ``pkg`` itself; a name imported from a module is an import of that module.
    """
    paths = {_module(p): p for p in SRC.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in paths}
    for mod, path in paths.items():
        pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = ".".join(pkg[: len(pkg) - (node.level - 1)] + ([node.module] if node.module else []))
                elif node.module and node.module.startswith("po4ao"):
                    base = node.module
                else:
                    continue
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in paths else base for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names if a.name.startswith("po4ao")]
            for t in targets:
                while t not in paths and "." in t:  # po4ao.x.Name -> po4ao.x
                    t = t.rsplit(".", 1)[0]
                if t in paths and t != mod:
                    graph[mod].add(t)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def test_cycle_finder_finds_a_circle_hidden_in_a_function():
    graph = {"p.a": {"p.b"}, "p.b": {"p.c"}, "p.c": {"p.a"}, "p.d": {"p.a"}, "p.e": set()}
    assert _cycles(graph) == [["p.a", "p.b", "p.c"]]
    assert _cycles({"p.a": {"p.b"}, "p.b": set()}) == []


def test_no_import_circle():
    """No two modules import each other, directly or round a circle, even from inside a function.

    Within a package (jobs/, rtc/, ...) no layer forbids it, so this is the check; a circle
    across packages would also be an upward import.
    """
    cycles = _cycles(_module_graph())
    assert not cycles, "import circles (break each by moving what both need into a module of its own):\n" + "\n".join(
        " <-> ".join(c) for c in cycles
    )


def test_no_global_seeding_and_no_test_switches_in_production_code():
    bad = []
    for path in SRC.rglob("*.py"):
        text = path.read_text()
        for needle in (r"torch\.manual_seed\(", r"_fail_midway", r"step_sleep", r"member_loop", r"\bfaults\b"):
            for i, line in enumerate(text.splitlines(), 1):
                if re.search(needle, line) and not (needle.startswith("torch") and _in_fork(text, i)):
                    bad.append(f"{path.relative_to(SRC)}:{i}: {line.strip()}")
    assert not bad, "\n".join(bad)


def _in_fork(text: str, lineno: int) -> bool:
    """``torch.manual_seed`` inside a ``torch.random.fork_rng()`` block (the caller's RNG untouched)."""
    lines = text.splitlines()
    return any("fork_rng" in lines[j] for j in range(max(0, lineno - 3), lineno - 1))


def test_every_configuration_validates_one_way():
    """One validation idiom (docs/architecture.md, "Configuration"): a configuration dataclass checks
    itself in ``validate(self, key)``, naming its fields under ``key`` (``po4ao.config.validate`` walks a
    tree of them, ``check`` raises).  A ``validate`` without the key, or one that is not a dataclass's,
    would be a second idiom."""
    bad = []
    for path in SRC.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ClassDef):
                continue
            is_dc = any(
                (isinstance(d, ast.Name) and d.id == "dataclass")
                or (isinstance(d, ast.Call) and getattr(d.func, "id", None) == "dataclass")
                for d in node.decorator_list
            )
            for fn in node.body:
                if isinstance(fn, ast.FunctionDef) and fn.name == "validate":
                    names = [a.arg for a in fn.args.args]
                    if not is_dc or names[:2] != ["self", "key"]:
                        bad.append(
                            f"{path.relative_to(SRC.parent)}:{fn.lineno} {node.name}.validate({', '.join(names)})"
                        )
    assert not bad, bad
