"""The registered experiments, in the order ``po4ao experiment all`` runs them: one line each.

A new experiment is a module with an :class:`~po4ao.experiments.protocol.Experiment` subclass
and one ``register(...)`` line here (docs/experiments.md, "Adding an experiment").
"""

from __future__ import annotations

from ..config import ConfigError
from .delay import Delay
from .flux import Flux
from .history import History
from .misregistration import Misregistration
from .protocol import OPTIONAL, Experiment

__all__ = ["REGISTRY", "register", "get_experiment", "names"]

REGISTRY: dict[str, Experiment] = {}
"""Experiment name -> the experiment, in registration order (the order of ``all``)."""


def register(exp: Experiment) -> Experiment:
    """Add ``exp`` to :data:`REGISTRY` (its ``takes`` must be options of :data:`OPTIONAL`)."""
    bad = set(exp.takes) - set(OPTIONAL)
    if not exp.name or bad:
        raise ValueError(f"experiment {exp.name!r}: no name, or options {sorted(bad)} that are not options")
    REGISTRY[exp.name] = exp
    return exp


def get_experiment(name: str) -> Experiment:
    """The registered experiment ``name``; a :class:`~po4ao.config.ConfigError` keyed ``name`` otherwise."""
    if name not in REGISTRY:
        raise ConfigError("name", f"unknown experiment {name!r} (known: {', '.join(REGISTRY)})")
    return REGISTRY[name]


def names() -> tuple[str, ...]:
    """The registered experiments, in registration order."""
    return tuple(REGISTRY)


register(Delay())
register(Flux())
register(History())
register(Misregistration())
