"""Plants other than the embedded simulator, and the one factory that picks a plant by name.

:func:`make_plant` is the only backend switch.  A backend is a *factory*: a callable
(usually a class) ``factory(scenario, **options) -> pipeline`` taking any of the
keywords ``batch``, ``device``, ``identical_batch``, ``disturbance`` and ``bench`` (only
those its signature accepts are passed).  Names:

* ``"embedded"`` — :class:`po4ao.sim.AOSystem`, the fast torch simulator;
* ``"oopao"`` — :class:`po4ao.backends.oopao.OOPAOPlant` (``pip install 'po4ao[oopao]'``);
* ``"package.module:Factory"`` — a plugin, imported on demand;
* the name of an entry point in the group ``"po4ao.backends"`` (:data:`ENTRY_POINT_GROUP`)
  of an installed distribution, whose object is a factory.

A cascade scenario (``scenario.cascade`` set) is not a backend: :func:`make_plant` builds
the first-stage disturbance (:func:`po4ao.sim.cascade.make_disturbance`, live or replayed) and
passes it as ``disturbance=`` to whichever plant it builds.  A factory may say how:

``pupil_px(scenario) -> int``
    pixels across its phase grid, on which the disturbance is rendered (default
    ``(dm.n_act - 1) * wfs.px_per_subap``);
``disturbance_device``
    where the disturbance lives (default: the ``device`` passed to :func:`make_plant`).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import inspect
import os
import sys

__all__ = ["BACKENDS", "ENTRY_POINT_GROUP", "make_plant", "resolve_backend", "known_backends", "parse_backend_args"]

BACKENDS = ("embedded", "oopao")
"""Built-in backend names (accepted by ``--backend``)."""

ENTRY_POINT_GROUP = "po4ao.backends"
"""Entry-point group in which installed distributions register plugin backends."""

_BUILTIN = {
    "embedded": "po4ao.sim.system:AOSystem",
    "oopao": "po4ao.backends.oopao:OOPAOPlant",
    "rtc": "po4ao.rtc.plant:RTCPlant",
}  # rtc: a real bench over ImageStreamIO streams (--bench FILE)
_OPTIONS = ("batch", "device", "identical_batch", "disturbance", "bench")


def _entry_points() -> dict:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def known_backends() -> list[str]:
    """Built-in names followed by the entry points of group :data:`ENTRY_POINT_GROUP`."""
    return list(BACKENDS) + sorted(n for n in _entry_points() if n not in BACKENDS)


def _load(spec: str, backend: str):
    """Import ``"module:attr"`` (``attr`` may be dotted) and return the object."""
    mod_name, _, attr = spec.partition(":")
    if not mod_name or not attr:
        raise ValueError(f"backend: {backend!r} is not 'package.module:Factory'")
    plugin = backend not in _BUILTIN
    if plugin:
        _search_cwd()
    try:
        obj = importlib.import_module(mod_name)
    except ImportError as e:
        hint = " (the OOPAO backend needs the optional extra: pip install 'po4ao[oopao]')" if backend == "oopao" else ""
        if plugin and isinstance(e, ModuleNotFoundError) and e.name == mod_name.split(".")[0]:
            hint = (
                f" (looked in the current directory {os.getcwd()} and on sys.path: run from the directory that "
                f"holds it, or set PYTHONPATH=<that directory>)"
            )
        raise RuntimeError(f"backend {backend!r}: cannot import module {mod_name!r}: {e}{hint}") from e
    try:
        for part in attr.split("."):
            obj = getattr(obj, part)
    except AttributeError as e:
        raise RuntimeError(f"backend {backend!r}: module {mod_name!r} has no attribute {attr!r}") from e
    if not callable(obj):
        raise RuntimeError(f"backend {backend!r}: {spec!r} is not callable")
    return obj


def _search_cwd() -> None:
    """Put the current directory on ``sys.path`` (last), as ``python -m`` does (first), so that
    ``--backend myplant:MyPlant`` finds ``./myplant.py`` from the ``po4ao`` console script too."""
    cwd = os.getcwd()
    if "" not in sys.path and cwd not in sys.path and os.path.realpath(cwd) not in map(_real, sys.path):
        sys.path.append(cwd)


def _real(p: str) -> str:
    try:
        return os.path.realpath(p)
    except (OSError, ValueError):
        return p


def resolve_backend(backend: str):
    """The factory named by ``backend`` (see the module docstring).

    Raises
    ------
    ValueError
        Unknown name (the message lists the known ones).
    RuntimeError
        The backend's module (or entry point) cannot be imported.
    """
    if not isinstance(backend, str) or not backend:
        raise ValueError(f"backend: expected a backend name, got {backend!r} (known: {', '.join(known_backends())})")
    if backend in _BUILTIN:
        return _load(_BUILTIN[backend], backend)
    if ":" in backend:
        return _load(backend, backend)
    eps = _entry_points()
    if backend in eps:
        ep = eps[backend]
        try:
            return ep.load()
        except ImportError as e:
            raise RuntimeError(
                f"backend {backend!r}: cannot import entry point {ep.value!r} (group {ENTRY_POINT_GROUP!r}): {e}"
            ) from e
    raise ValueError(
        f"backend: unknown backend {backend!r} (known: {', '.join(known_backends())}; or 'package.module:Factory')"
    )


def _accepted(factory, options: dict) -> dict:
    """The keywords of ``options`` that ``factory``'s signature accepts."""
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):  # no introspectable signature: pass everything
        return dict(options)
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return dict(options)
    ok = {
        n
        for n, p in params.items()
        if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    }
    return {k: v for k, v in options.items() if k in ok}


def parse_backend_args(items, key: str = "--backend-arg") -> dict:
    """``["KEY=VALUE", ...]`` (``--backend-arg``, repeatable) as the factory's keyword arguments.

    Values are TOML literals (``3``, ``0.5``, ``true``, ``[1, 2]``, ``"text"``); anything else is
    taken as a string.  A key must be a Python identifier and not one po4ao passes itself
    (``batch``, ``device``, ``identical_batch``, ``disturbance``, ``bench``).

    Raises
    ------
    po4ao.config.ConfigError
        An item without ``=``, a key that is not an identifier, one of po4ao's own, or given twice
        (the message names ``key`` and the item).
    """
    from ..config import ConfigError, _parse_literal

    out: dict = {}
    for item in items or ():
        name, eq, text = str(item).partition("=")
        name = name.strip()
        if not eq:
            raise ConfigError(key, f"{item!r} must look like KEY=VALUE (a keyword argument of the backend's factory)")
        if not name.isidentifier():
            raise ConfigError(key, f"{item!r}: {name!r} is not a keyword argument name")
        if name in _OPTIONS:
            raise ConfigError(
                key,
                f"{item!r}: po4ao passes {name!r} itself"
                + (" (use --bench)" if name == "bench" else " (use --device)" if name == "device" else ""),
            )
        if name in out:
            raise ConfigError(key, f"{item!r}: {name!r} given twice")
        out[name] = _parse_literal(text.strip())
    return out


def make_plant(
    scenario,
    backend: str = "embedded",
    batch: int = 1,
    device="cpu",
    identical_batch: bool = False,
    bench: str | None = None,
    options: dict | None = None,
):
    """Build a pipeline for ``scenario`` on the named backend.

    Parameters
    ----------
    scenario : po4ao.sim.Scenario
        Physical parameters; every backend maps the same fields.  With
        ``scenario.cascade`` set, the plant is the second stage and its disturbance the
        first-stage residuals (live or replayed, ``cascade.mode``).
    backend : str
        ``"embedded"``, ``"oopao"``, ``"package.module:Factory"`` or an entry point of
        group ``"po4ao.backends"`` (see the module docstring).
    batch : int
        Independent systems (backends without batching ignore it and return
        ``batch == 1``; callers check ``plant.batch``).
    device : str or torch.device
        Torch device of the plant's tensors.
    identical_batch : bool
        Same turbulence for every system of the batch (where the backend batches).
    bench : str, optional
        A bench description file (``--bench``) for backends that take ``bench=`` (e.g. a
        real RTC reached through shared memory); an error for a backend that does not.
    options : dict, optional
        More keyword arguments for the backend's factory (``--backend-arg KEY=VALUE``,
        :func:`parse_backend_args`); a key its signature does not accept is an error.

    Raises
    ------
    ValueError
        Unknown ``backend``.
    RuntimeError
        The backend cannot be imported (e.g. a missing optional extra).
    """
    from ..config import device_problem
    from ..sim.scenarios import Scenario

    user_options = options
    if not isinstance(scenario, Scenario):
        raise ValueError(
            f"scenario: expected a po4ao Scenario (e.g. po4ao.sim.get_scenario({scenario!r})), "
            f"got {type(scenario).__name__}"
        )
    problem = device_problem(str(device))
    if problem:
        raise ValueError(f"device: {problem}")
    factory = resolve_backend(backend)
    wanted = {"batch": batch, "device": device, "identical_batch": identical_batch, "disturbance": None}
    if bench:
        wanted["bench"] = bench
    options = _accepted(factory, wanted)
    if bench and "bench" not in options:
        raise ValueError(f"backend: {backend!r} takes no bench file (--bench {bench})")
    extra = dict(user_options or {})
    if extra:
        taken = sorted(set(extra) & set(_OPTIONS))
        if taken:
            raise ValueError(f"backend: po4ao passes {', '.join(taken)} itself; not as a factory option")
        refused = sorted(set(extra) - set(_accepted(factory, extra)))
        if refused:
            raise ValueError(
                f"backend: {backend!r} takes no keyword argument {', '.join(map(repr, refused))} "
                f"(--backend-arg {refused[0]}=...)"
            )
        options.update(extra)
    if getattr(scenario, "cascade", None) is not None:  # two-stage: replayed first-stage residuals
        if "disturbance" not in options:
            raise ValueError(
                f"backend: {backend!r} takes no disturbance= and cannot run the cascade scenario {scenario.name!r}"
            )
        from ..sim.cascade import make_disturbance

        pupil_px = getattr(factory, "pupil_px", None)
        n_px = int(pupil_px(scenario)) if pupil_px is not None else (scenario.dm.n_act - 1) * scenario.wfs.px_per_subap
        options["disturbance"] = make_disturbance(
            scenario,
            n_px,
            batch=int(options.get("batch", 1)),
            identical_batch=bool(identical_batch),
            device=getattr(factory, "disturbance_device", device),
        )
    try:
        return factory(scenario, **options)
    except ImportError as e:  # e.g. OOPAO itself is imported when the plant is built
        hint = ": pip install 'po4ao[oopao]'" if backend == "oopao" else ""
        raise RuntimeError(f"backend {backend!r} failed to import a dependency{hint} ({e})") from e
