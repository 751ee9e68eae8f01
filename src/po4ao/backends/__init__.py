"""Plants other than the embedded simulator, and the factory that picks one by name."""

from __future__ import annotations

__all__ = ["BACKENDS", "make_plant"]

BACKENDS = ("embedded", "oopao")
"""Names accepted by ``--backend``."""


def make_plant(scenario, backend: str = "embedded", batch: int = 1, device="cpu", identical_batch: bool = False):
    """Build a pipeline for ``scenario`` on the named backend.

    Parameters
    ----------
    scenario : po4ao.sim.Scenario
        Physical parameters; every backend maps the same fields.
    backend : {"embedded", "oopao"}
        ``embedded`` is the fast torch simulator; ``oopao`` needs ``pip install 'po4ao[oopao]'``.
    batch : int
        Independent systems (backends without batching raise for ``batch > 1`` or
        return ``batch == 1``; callers check ``plant.batch``).
    """
    if getattr(scenario, "cascade", None) is not None:  # two-stage: replayed first-stage residuals
        from ..sim.cascade import make_cascade_plant

        return make_cascade_plant(scenario, backend, batch=batch, device=device, identical_batch=identical_batch)
    if backend == "embedded":
        from ..sim import AOSystem

        return AOSystem(scenario, batch=batch, device=device, identical_batch=identical_batch)
    if backend == "oopao":
        try:
            from .oopao import OOPAOPlant
        except ImportError as e:  # the optional extra is missing
            raise RuntimeError(f"the OOPAO backend needs the optional extra: pip install 'po4ao[oopao]' ({e})") from e
        return OOPAOPlant(scenario, device=device)
    raise ValueError(f"backend: unknown backend {backend!r} (known: {', '.join(BACKENDS)})")
