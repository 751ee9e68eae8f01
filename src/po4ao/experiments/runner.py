"""The one runner of the experiments' cells: one by one, a local process pool, or Ray tasks; resume by content key.

:func:`run_cells` takes the cells of one or several experiments (dependencies first), keeps
on ``resume`` every cell whose directory holds a ``cell.json`` with the cell's content key
(:func:`po4ao.experiments.cells.content_key`: the same configuration and dependencies), and
runs the others: in this process, in ``jobs`` spawned worker processes, or as Ray tasks
(:class:`RayRunner`, ``po4ao experiment NAME --ray [ADDRESS]``; extra ``po4ao[ray]``).

A Ray task may run on another machine with another file system, so it never writes into the
experiment directory: it runs the cell in a temporary directory, with the directories of the
cells it depends on (the misregistration experiment's pre-training) shipped to it, and returns
its ``cell.json`` with an archive of what it wrote (its run directory and its FITS PSFs).  The
driver unpacks that archive into the experiment directory, rewrites the paths to it and writes
``cell.json`` there: results and figures end up exactly where a local run puts them.
``ray.init(address)`` joins a running cluster; without an address it starts a local instance
(``num_cpus`` = the cores the cells may use).  On a cluster every worker needs po4ao installed
(the same version as the driver).
"""

from __future__ import annotations

import io
import json
import shutil
import sys
import tarfile
import tempfile
from dataclasses import dataclass
from pathlib import Path

from ..config import ConfigError
from .cells import Cell, load_cell, run_cell
from .rows import CellResult

__all__ = ["RayOptions", "RayRunner", "ray_available", "run_cells"]

_ROOT = "@PO4AO_EXPERIMENT@"
"""Placeholder for the experiment directory in a cell sent to a worker."""


@dataclass
class RayOptions:
    """``--ray [ADDRESS]``: run the cells as Ray tasks (:class:`RayRunner`)."""

    address: str | None = None
    """Cluster address for ``ray.init``; None starts a local instance."""
    cpus_per_cell: float = 1.0
    gpus_per_cell: float = 0.0
    """GPUs of a cell whose device is CUDA (cells on the CPU ask for none)."""
    local_cpus: int | None = None
    """CPUs of a local instance (None: Ray's choice, every core)."""


def _uid(c: Cell) -> tuple[str, str]:
    return (c.experiment, c.name)


def _progress_value(r: CellResult) -> tuple[float | None, str]:
    s = r.summary or {}
    if s.get("ratio") is not None:
        return float(s["ratio"]), f"ratio {s['ratio']:.3g}"
    if r.kind == "integrator" and r.controllers:
        rms = [e.residual_rms_nm for e in r.episodes() if e.residual_rms_nm is not None]
        if rms:
            return None, f"residual RMS {rms[-1]:.1f} nm (last episode)"
    return None, "no ratio (reference cell)"


def run_cells(
    cells: list[Cell], jobs: int = 1, resume: bool = False, log=None, ray: RayOptions | None = None
) -> dict[tuple[str, str], CellResult]:
    """Run ``cells`` (of one or several experiments; dependencies first); ``{(experiment, name): result}``.

    With ``resume``, a cell whose directory holds a finished ``cell.json`` of the same key is
    taken as it is.  One progress line per finished cell: ``[done/total] cell done in s: ratio
    ... (so far: mean ratio ...)``.  A failed cell raises, naming its error.
    """
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    results: dict[tuple[str, str], CellResult] = {}
    total = len(cells)
    ratios: list[float] = []
    todo = []
    for c in cells:
        r = load_cell(Path(c.dir) / "cell.json", c.key) if resume else None
        if r is not None:
            results[_uid(c)] = r
            log(f"[{c.name}] finished before (--resume): kept")
        else:
            todo.append(c)
    several = len({x.experiment for x in cells}) > 1

    def done(c, r):
        results[_uid(c)] = r
        v, what = _progress_value(r)
        if v is not None:
            ratios.append(v)
        sofar = f"mean ratio {sum(ratios) / len(ratios):.3g} over {len(ratios)} cell(s)" if ratios else "no ratio yet"
        exp = f"{c.experiment} " if c.experiment and several else ""
        log(f"[{len(results)}/{total}] {exp}{c.name} done in {r.wall_s or 0:.1f} s: {what} (so far: {sofar})")

    if jobs <= 1 and ray is None:
        for c in todo:
            log(f"[{c.name}] start")
            done(c, run_cell(c))
        return results
    pending = {_uid(c): c for c in todo}

    def ready():
        for u, c in list(pending.items()):
            if all((c.experiment, d) in results for d in c.deps):
                del pending[u]
                yield c

    if ray is not None:
        runner = RayRunner(ray.address, ray.cpus_per_cell, ray.gpus_per_cell, ray.local_cpus, log=log)
        running = {}
        try:
            while pending or running:
                for c in ready():
                    log(f"[{c.name}] start (Ray task)")
                    running[runner.submit(c, [results[(c.experiment, d)].dir for d in c.deps])] = c
                if not running:
                    raise RuntimeError(f"cells {sorted(n for _, n in pending)} wait for cells that never ran")
                for ref in runner.wait(list(running)):
                    done(running.pop(ref), runner.result(ref))
        finally:
            runner.close()
        return results
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    running = {}
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as ex:
        while pending or running:
            for c in ready():
                log(f"[{c.name}] start (worker)")
                running[ex.submit(run_cell, c)] = c
            if not running:
                raise RuntimeError(f"cells {sorted(n for _, n in pending)} wait for cells that never ran")
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in finished:
                done(running.pop(fut), fut.result())  # a failed cell raises here, naming its error
    return results


# ---------------------------------------------------------------------- Ray
def ray_available() -> bool:
    """Whether ``import ray`` works."""
    import importlib.util

    return importlib.util.find_spec("ray") is not None


def _root(cell) -> Path:
    return Path(cell.psf_dir).parent  # <experiment>/psf


def _pack(base: Path, rel_paths: list[str]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for rel in rel_paths:
            if (base / rel).exists():
                tar.add(str(base / rel), arcname=rel)
    return buf.getvalue()


def _unpack(blob: bytes, dest: Path) -> None:
    with tarfile.open(fileobj=io.BytesIO(blob), mode="r:gz") as tar:
        if hasattr(tarfile, "data_filter"):  # Python >= 3.11.4 / 3.10.12: no absolute paths, links out, ...
            tar.extractall(dest, filter="data")
        else:  # what we packed: relative regular files and directories only
            members = [
                m
                for m in tar.getmembers()
                if (m.isfile() or m.isdir()) and not Path(m.name).is_absolute() and ".." not in Path(m.name).parts
            ]
            tar.extractall(dest, members=members)


def _remote_cell(cell: Cell, archives: list[bytes]) -> tuple[dict, str, bytes]:
    """The Ray task: run one cell in a temporary directory; return (its cell.json, that directory, archive)."""
    tmp = Path(tempfile.mkdtemp(prefix="po4ao-cell-"))
    try:
        for blob in archives:
            _unpack(blob, tmp)
        local = cell.rebased(_ROOT, str(tmp))
        result = run_cell(local)
        rel = [str(Path(local.dir).relative_to(tmp))]
        rel += [str(Path(p).relative_to(tmp)) for p in (result.fits or {}).values() if str(p).startswith(str(tmp))]
        return json.loads((Path(local.dir) / "cell.json").read_text()), str(tmp), _pack(tmp, rel)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


class RayRunner:
    """Submit cells as Ray tasks and gather what they wrote back into the experiment directory.

    Parameters
    ----------
    address : str or None
        A cluster address (``ray.init(address=...)``, e.g. ``auto`` or ``ray://host:10001``);
        None starts a local instance with ``local_cpus`` CPUs.
    cpus, gpus : float
        Resources of every cell (a cell on a CUDA device asks for ``gpus``, others for none).
    """

    def __init__(
        self, address: str | None = None, cpus: float = 1.0, gpus: float = 0.0, local_cpus: int | None = None, log=None
    ):
        try:
            import ray
        except ImportError as e:
            raise ConfigError("--ray", f"needs Ray: pip install 'po4ao[ray]' ({e})") from None
        self.ray = ray
        self.cpus, self.gpus = float(cpus), float(gpus)
        self.log = log or (lambda m: None)
        self._own = not ray.is_initialized()
        if self._own:
            kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
            if address:
                ray.init(address=address, **kw)
            else:
                ray.init(num_cpus=local_cpus, **kw)
        res = ray.cluster_resources()
        self.log(
            f"Ray {'cluster ' + address if address else 'local instance'}: {res.get('CPU', 0):g} CPUs, "
            f"{res.get('GPU', 0):g} GPUs; each cell asks for {self.cpus:g} CPU(s)"
            + (f", {self.gpus:g} GPU(s) on CUDA" if self.gpus else "")
        )
        self._task = ray.remote(_remote_cell)
        self._specs = {}

    def submit(self, cell: Cell, deps: list[str]):
        """Start ``cell``; ``deps``: the directories of the finished cells it depends on (shipped to it)."""
        root = _root(cell)
        archives = [_pack(root, [str(Path(d).relative_to(root))]) for d in deps]
        portable = cell.rebased(str(root), _ROOT)
        cuda = str(cell.cfg.po4ao.device.inference).startswith("cuda") or str(
            cell.cfg.po4ao.device.training
        ).startswith("cuda")
        ref = self._task.options(
            num_cpus=self.cpus, num_gpus=self.gpus if cuda else 0.0, name=f"po4ao-{cell.experiment}-{cell.name}"
        ).remote(portable, archives)
        self._specs[ref] = cell
        return ref

    def wait(self, refs: list) -> list:
        """The handles of ``refs`` that finished (at least one; blocks)."""
        ready, _ = self.ray.wait(list(refs), num_returns=1)
        return ready

    def result(self, ref) -> CellResult:
        """The cell's result, its files unpacked into the experiment directory (paths rewritten to it)."""
        from ..runs import atomic_write_text

        cell = self._specs.pop(ref)
        result, tmp, blob = self.ray.get(ref)  # a failed cell raises here, naming its error
        root = _root(cell)
        cell_dir = Path(cell.dir)
        if cell_dir.exists():
            shutil.rmtree(cell_dir)
        Path(cell.psf_dir).mkdir(parents=True, exist_ok=True)
        _unpack(blob, root)
        result = json.loads(json.dumps(result).replace(json.dumps(tmp)[1:-1], json.dumps(str(root))[1:-1]))
        atomic_write_text(cell_dir / "cell.json", json.dumps(result))
        return CellResult.from_json(result)

    def close(self) -> None:
        if self._own and self.ray.is_initialized():
            self.ray.shutdown()
