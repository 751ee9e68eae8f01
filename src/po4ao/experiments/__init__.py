"""The paper's experiments, one floor above :mod:`po4ao.jobs`: ``po4ao experiment NAME|all``.

One module per experiment (:mod:`~po4ao.experiments.delay`, :mod:`~po4ao.experiments.flux`,
:mod:`~po4ao.experiments.history`, :mod:`~po4ao.experiments.misregistration`), each one
:class:`~po4ao.experiments.protocol.Experiment` (its options, ``plan``, ``report``, ``claims``,
the paper's quotes as data), registered in :mod:`~po4ao.experiments.registry` and planned by :mod:`~po4ao.experiments.planning`.  Shared parts:
:mod:`~po4ao.experiments.cells` (what a cell is and runs), :mod:`~po4ao.experiments.instruments`
(camera, tip recorder, misregistration schedule), :mod:`~po4ao.experiments.runner` (one by one,
a process pool or Ray; resume by content key), :mod:`~po4ao.experiments.rows` (typed rows),
:mod:`~po4ao.experiments.tables`, :mod:`~po4ao.experiments.plots`,
:mod:`~po4ao.experiments.combined` (``all``'s report) and :mod:`~po4ao.experiments.driver`
(the commands).
"""

from __future__ import annotations

__all__ = [
    "ExperimentOptions",
    "RayOptions",
    "run_experiment",
    "run_all",
    "plot_only",
    "plan_experiment",
    "experiment_names",
]


def __getattr__(name):  # lazy: importing the package does not import torch or matplotlib
    if name in ("run_experiment", "run_all", "plot_only", "experiment_names"):
        from . import driver

        return getattr(driver, name)
    if name == "ExperimentOptions":
        from .protocol import ExperimentOptions

        return ExperimentOptions
    if name == "plan_experiment":
        from .planning import plan_experiment

        return plan_experiment
    if name == "RayOptions":
        from .runner import RayOptions

        return RayOptions
    raise AttributeError(name)
