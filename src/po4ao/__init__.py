"""po4ao: Policy Optimization for Adaptive Optics (Nousiainen et al.), as a Python package.

Top-level names are resolved lazily, so ``import po4ao`` imports nothing heavy and has
no side effects:

``po4ao.run(plant, preset=..., out=..., **overrides)``
    the main job on a plant object (:func:`po4ao.jobs.run_api.run`)
``po4ao.evaluate(run_dir, seeds, plant=None, ...)``
    a run's policy against its integrator on held-out seeds (:func:`po4ao.jobs.evaluate.evaluate`;
    pass ``plant`` for a run made with ``po4ao.run(plant)``)
``po4ao.check_pipeline(plant)``, ``po4ao.Pipeline``, ``po4ao.PipelineError``
    the pipeline contract and its validator (:mod:`po4ao.pipeline`)
``po4ao.ActuatorGrid``
    actuator geometry (:mod:`po4ao.geometry`)
``po4ao.Controller``, ``po4ao.PO4AOAgent``, ``po4ao.make_plant``
    the controller protocol, Algorithm 1, the plant factory
"""

from importlib import import_module

__version__ = "0.2.0"

_EXPORTS = {
    "run": "po4ao.jobs.run_api",
    "evaluate": "po4ao.jobs.evaluate",
    "check_pipeline": "po4ao.pipeline_check",
    "Pipeline": "po4ao.pipeline",
    "PipelineError": "po4ao.pipeline",
    "ActuatorGrid": "po4ao.geometry",
    "Controller": "po4ao.control.controller",
    "PO4AOAgent": "po4ao.agent",
    "make_plant": "po4ao.backends",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'po4ao' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
