"""Cells of an experiment on a Ray cluster (``po4ao experiment NAME --ray [ADDRESS]``; extra ``po4ao[ray]``).

A cell (:func:`po4ao.jobs.experiment_cells.run_cell`) runs as one Ray task with its own CPU/GPU
resources.  The worker may be on another machine with another file system, so a task never
writes into the experiment directory: it runs the cell in a temporary directory, with the
directories of the cells it depends on (the misregistration experiment's pre-training) shipped
to it, and returns the result with an archive of what the cell wrote (its run directory and its
FITS PSFs).  The driver unpacks that archive into the experiment directory, rewrites the paths in
the result to the experiment directory and writes the cell's ``cell.json`` there: results and
figures end up exactly where a local run puts them.

``ray.init(address)`` joins a running cluster; without an address it starts a local instance
(``num_cpus`` = the cores the cells may use).  Ray must be importable, and on a cluster every
worker needs po4ao installed (the same version as the driver).
"""

from __future__ import annotations

import copy
import io
import json
import shutil
import tarfile
import tempfile
from pathlib import Path

from ..config import ConfigError

__all__ = ["RayRunner", "ray_available"]

_ROOT = "@PO4AO_EXPERIMENT@"
"""Placeholder for the experiment directory in a spec sent to a worker."""
_PATH_KEYS = ("dir", "psf_dir", "pretrained", "gain_from")


def ray_available() -> bool:
    """Whether ``import ray`` works."""
    import importlib.util

    return importlib.util.find_spec("ray") is not None


def _root(spec: dict) -> Path:
    return Path(spec["psf_dir"]).parent  # <experiment>/psf


def _rebase(spec: dict, old: str, new: str) -> dict:
    s = dict(spec)
    for k in _PATH_KEYS:
        if isinstance(s.get(k), str) and s[k].startswith(old):
            s[k] = new + s[k][len(old):]
    return s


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
            members = [m for m in tar.getmembers() if (m.isfile() or m.isdir()) and not Path(m.name).is_absolute()
                       and ".." not in Path(m.name).parts]
            tar.extractall(dest, members=members)


def _remote_cell(spec: dict, archives: list[bytes]) -> tuple[dict, str, bytes]:
    """The Ray task: run one cell in a temporary directory; return (result, that directory, archive)."""
    from .experiment_cells import run_cell

    tmp = Path(tempfile.mkdtemp(prefix="po4ao-cell-"))
    try:
        for blob in archives:
            _unpack(blob, tmp)
        local = _rebase(spec, _ROOT, str(tmp))
        result = run_cell(local)
        rel = [str(Path(local["dir"]).relative_to(tmp))]
        rel += [str(Path(p).relative_to(tmp)) for p in (result.get("fits") or {}).values()
                if str(p).startswith(str(tmp))]
        return result, str(tmp), _pack(tmp, rel)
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

    def __init__(self, address: str | None = None, cpus: float = 1.0, gpus: float = 0.0,
                 local_cpus: int | None = None, log=None):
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
        self.log(f"Ray {'cluster ' + address if address else 'local instance'}: {res.get('CPU', 0):g} CPUs, "
                 f"{res.get('GPU', 0):g} GPUs; each cell asks for {self.cpus:g} CPU(s)"
                 + (f", {self.gpus:g} GPU(s) on CUDA" if self.gpus else ""))
        self._task = ray.remote(_remote_cell)
        self._specs = {}

    def submit(self, spec: dict, deps: list[dict]):
        """Start ``spec``; ``deps``: the finished cells it depends on (their directories are shipped)."""
        root = _root(spec)
        archives = [_pack(_root(d), [str(Path(d["dir"]).relative_to(_root(d)))]) for d in deps]
        portable = _rebase(copy.copy(spec), str(root), _ROOT)
        cuda = str(spec["cfg"].po4ao.device.inference).startswith("cuda") or \
            str(spec["cfg"].po4ao.device.training).startswith("cuda")
        ref = self._task.options(num_cpus=self.cpus, num_gpus=self.gpus if cuda else 0.0,
                                 name=f"po4ao-{spec.get('experiment', '')}-{spec['name']}").remote(portable, archives)
        self._specs[ref] = spec
        return ref

    def wait(self, refs: list) -> list:
        """The handles of ``refs`` that finished (at least one; blocks)."""
        ready, _ = self.ray.wait(list(refs), num_returns=1)
        return ready

    def result(self, ref) -> dict:
        """The cell's result, its files unpacked into the experiment directory (paths rewritten to it)."""
        from ..runs import atomic_write_text

        spec = self._specs.pop(ref)
        result, tmp, blob = self.ray.get(ref)  # a failed cell raises here, naming its error
        root = _root(spec)
        cell_dir = Path(spec["dir"])
        if cell_dir.exists():
            shutil.rmtree(cell_dir)
        Path(spec["psf_dir"]).mkdir(parents=True, exist_ok=True)
        _unpack(blob, root)
        result = json.loads(json.dumps(result).replace(json.dumps(tmp)[1:-1], json.dumps(str(root))[1:-1]))
        atomic_write_text(cell_dir / "cell.json", json.dumps(result))
        return result

    def close(self) -> None:
        if self._own and self.ray.is_initialized():
            self.ray.shutdown()
