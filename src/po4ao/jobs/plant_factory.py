"""The main job's plants: one factory for every step, and the DM's safe state however the job ends.

:class:`PlantFactory` builds the plant of each step of the main job (the gain scan, PO4AO,
the integrator reference, the held-out evaluation) from the run's configuration, or hands
out the user's plant object, applies an experiment's wrapper, and records what it built so
that :func:`release_plants` can put a bench's DM in ``safety.dm_on_exit`` at the end.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from pathlib import Path

from ..backends import BACKENDS, make_plant
from ..config import ConfigError
from ..loop import ControlLoop, LoopBridge, plant_clock, release_plant
from ..pipeline import check_n_modes
from ..sim.scenarios import Scenario

__all__ = [
    "PlantFactory",
    "ROLES",
    "PYTHON_PLANT_HINT",
    "check_plant_request",
    "hold_loop",
    "plant_label",
    "release_plants",
    "sigterm_interrupts",
]

PYTHON_PLANT_HINT = (
    "resume it with po4ao.run(plant, out=run_dir, resume=True), evaluate it with "
    "po4ao.evaluate(run_dir, seeds, plant=plant)"
)
"""What to do with a run directory whose plant was an object given to ``po4ao.run``."""

ROLES = ("gain scan", "po4ao", "integrator", "held-out")
"""The steps that build a plant, as an experiment's ``plant_wrapper(plant, role)`` receives them."""


def check_plant_request(scenario: Scenario | None, backend: str, key: str = "run.backend") -> None:
    """Bad input before any work: an unknown or uninstalled backend, or a scenario the embedded one cannot run."""
    from ..backends import resolve_backend

    if backend == "python":
        raise ConfigError(
            key,
            f"{backend!r}: this run was made on a plant object in Python (po4ao.run(plant)), which "
            f"only Python can rebuild: {PYTHON_PLANT_HINT}",
        )
    try:
        resolve_backend(backend)
    except (ValueError, RuntimeError) as e:
        raise ConfigError(key, str(e)) from None
    if backend == "oopao":
        import importlib.util

        if importlib.util.find_spec("OOPAO") is None:  # po4ao's module imports OOPAO only when a plant is built
            raise ConfigError(
                key, "'oopao': OOPAO is not installed; install the optional extra: pip install 'po4ao[oopao]'"
            )
    if scenario is not None and backend == "embedded" and scenario.wfs.kind != "shack-hartmann":
        raise ConfigError(
            "wfs.kind",
            f"{scenario.wfs.kind!r}: the embedded simulator has only a Shack-Hartmann "
            "(use --backend oopao for a pyramid)",
        )


def plant_label(plant, default: str) -> str:
    """A plugin plant's name for logs, titles and summaries: its ``name``, its bench file's, or ``default``."""
    name = getattr(plant, "name", None)
    if isinstance(name, str) and name:
        return name
    path = getattr(getattr(plant, "bench", None), "path", None)
    return f"bench {Path(path).name}" if path else default


class PlantFactory:
    """Every plant of one run of the main job, built the same way for each step.

    Parameters
    ----------
    cfg : po4ao.jobs.rundir.RunConfig
        The run's (validated) configuration: scenario, backend, bench file, inference device.
    plant : Pipeline, optional
        A plant object (``po4ao.run(plant)``): every step gets this object (batch 1).
    n_modes : int, optional
        With ``plant``: the policy's controlled modes (default all of ``plant.grid``'s).
    wrapper : callable, optional
        ``wrapper(plant, role) -> plant`` applied to every plant, ``role`` one of :data:`ROLES`.

    Attributes
    ----------
    label : str
        The plant's name in logs, titles and the summary (the scenario's, the plant class's,
        a plugin's own once built).
    delay : int or None
        The plant's total delay in frames (None: unknown, e.g. a bench before ``po4ao rtc check``).
    n_modes : int
        The modes the policy controls.
    backend : str
        ``cfg.run.backend``, or ``"python"`` for a plant object.
    built : list of (str, Pipeline)
        The newest plant handed out for each role, in the order they were handed out (PO4AO's
        controlled the DM last: the integrator reference's ran before it).  An older plant of a
        role is dropped, so that nothing here keeps a finished step's plant alive (the held-out
        evaluation builds two per seed); the job's peak RSS did not measurably change with it.
        A simulator's plant also goes once its step is done (:meth:`finished`).
    """

    def __init__(self, cfg, plant=None, n_modes: int | None = None, wrapper=None):
        from ..backends import parse_backend_args

        self._scenario, self._spec, self._device = cfg.scenario, cfg.run, cfg.po4ao.device.inference
        self._options = parse_backend_args(cfg.run.backend_args, "run.backend_args")
        self._plant, self._wrapper = plant, wrapper
        self.built: list = []
        self.on_built = None  # called once a plant has been built (the main job then writes its directory)
        self.on_plant = None  # on_plant(plant): each plant as the step gets it, before any frame
        if plant is not None:
            if plant.batch != 1:
                raise ValueError(f"plant.batch is {plant.batch}: po4ao.run controls one system (batch 1)")
            if n_modes is None:
                self.n_modes = plant.grid.n_modes_available
            else:
                check_n_modes(plant.grid, n_modes)  # 0, too many or not an int: named now, before any work
                self.n_modes = int(n_modes)
            self.label = type(plant).__name__
            self.delay = getattr(plant, "total_delay", None)
            self.backend = "python"
            self.grid_shape = tuple(plant.grid.shape)
        else:
            sc, spec = cfg.scenario, cfg.run
            self.n_modes = sc.control.n_modes
            # a plugin plant (a bench) is not the scenario: name it by its bench file until it is built
            self.label = sc.name if self.builtin else f"bench {Path(spec.bench).name}" if spec.bench else spec.backend
            self.delay = sc.loop.total_delay if self.builtin else None
            self.backend = spec.backend
            self.grid_shape = (sc.dm.n_act, sc.dm.n_act)

    @property
    def user_plant(self) -> bool:
        """The plant is an object given to the job (``po4ao.run(plant)``), not built from the configuration."""
        return self._plant is not None

    @property
    def builtin(self) -> bool:
        """The plant is one of po4ao's simulators, so the scenario is its physics."""
        return self._plant is None and self._spec.backend in BACKENDS

    @property
    def scans_in_batch(self) -> bool:
        """The gain scan may run all gains side by side on one batched plant (same turbulence)."""
        return self._plant is None and self._spec.backend == "embedded"

    def __call__(self, role: str, batch: int = 1, identical: bool = False):
        """A plant for step ``role`` (:data:`ROLES`); ``identical``: every batch member sees the same turbulence."""
        if role not in ROLES:
            raise ValueError(f"plant role {role!r}: expected one of {', '.join(ROLES)}")
        if self._plant is not None:
            p = self._plant
        else:
            p = make_plant(
                self._scenario,
                self._spec.backend,
                batch=batch,
                device=self._device,
                identical_batch=identical,
                bench=self._spec.bench or None,
                options=self._options,
            )
        if self.on_built is not None:
            self.on_built()
        if self._wrapper is not None:
            p = self._wrapper(p, role)
        self.built = [(r, q) for r, q in self.built if r != role] + [(role, p)]
        if self.on_plant is not None:
            self.on_plant(p)
        return p

    def finished(self, role: str) -> None:
        """Step ``role`` is done: forget its plant if it is a simulator's (it waits for its command), so that
        nothing here keeps it alive for the rest of the job.

        The gain scan's batched simulator (19 systems) held ~170 MB from the scan to the job's end
        (docs/notes/2026-12-25-cpu-path-seeds-memory.md).  A plant on its own clock (a bench) is
        kept: :func:`release_plants` and :func:`hold_loop` may need it; so is a user's plant object.
        """
        if self._plant is not None:
            return
        self.built = [(r, q) for r, q in self.built if r != role or plant_clock(q) == "free"]

    def learn_from(self, plant) -> None:
        """A plugin plant, once built, names itself, its modes (its grid's) and its delay."""
        if self._plant is None and not self.builtin:
            self.n_modes = plant.grid.n_modes_available
            self.label = plant_label(plant, self.label)
            self.delay = getattr(plant, "total_delay", None)


def hold_loop(
    plants: list, role: str, gain: float, leak: float, min_frames: int = 0, record: tuple | None = None
) -> LoopBridge | None:
    """The integrator keeping a bench's loop closed between two steps of the job, or None.

    A free-running plant (``clock = "free"``) does not wait while po4ao builds PO4AO's agent
    or starts its telemetry writer (seconds): without a controller its DM holds the last
    command meanwhile.  This starts a :class:`po4ao.loop.LoopBridge` with the integrator at
    ``gain`` (from a flat DM, as each gain of the scan starts) on the newest plant of
    ``role`` in ``plants`` (:attr:`PlantFactory.built`); the caller stops it right before the
    next step's loop writes the DM.  None for a plant that waits for its command.
    ``record``: ``(telemetry, episode, label, capacity)`` of :meth:`LoopBridge.record` (its
    frames as a ``"bridge"`` episode; telemetry None: not recorded).
    """
    from ..control.integrator import IntegratorController

    plant = next((p for r, p in reversed(plants) if r == role), None)
    if plant is None or plant_clock(plant) != "free":
        return None
    loop = ControlLoop(plant, k=1, leak=leak)
    loop.reset(None)
    bridge = LoopBridge(loop, IntegratorController(gain), min_frames=min_frames)
    if record is not None:
        bridge.record(*record)
    return bridge.start()


def release_plants(plants: list, how: str, error: BaseException | None, log) -> None:
    """The DM of a bench in its safe state (``safety.dm_on_exit``, ``how``) when the job ends, however it ends.

    ``plants``: :attr:`PlantFactory.built`, (role, plant) pairs.
    """
    if not plants:
        return
    # every plant the job built for a bench writes the same DM stream; PO4AO's controlled it last (the
    # integrator reference's ran before it), and it followed any re-creation of the streams
    p = next((q for role, q in reversed(plants) if role == "po4ao"), plants[-1][1])
    why = "" if error is None else f" after {type(error).__name__}" + (f": {error}" if str(error) else "")
    try:
        said = release_plant(p, how)
    except Exception as e:  # noqa: BLE001 - the DM stream itself may be what failed: say so, keep the first error
        log(f"po4ao stopped{why}; could not set the DM to its safe state ({type(e).__name__}: {e}): check the DM")
        return
    if said:
        log(f"po4ao stopped{why}: {said}")


@contextlib.contextmanager
def sigterm_interrupts():
    """SIGTERM (kill, a service manager) interrupts the job like Ctrl-C, so its ``finally`` blocks run.

    Only in the main thread, and only where SIGTERM has its default action (an embedding
    program's own handler is kept).  The agent's episodes handle it more gently (the
    episode finishes, then a checkpoint).
    """
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    ):
        yield
        return

    def on_term(signum, frame):
        raise KeyboardInterrupt("SIGTERM")

    signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
