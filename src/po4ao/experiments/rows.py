"""Typed rows: what a cell measured (:class:`EpisodeRow`, :class:`CellResult`) and how a controller
scored against its best-gain integrator (:class:`ComparisonRow`, :func:`compare_to_integrator`,
:func:`score_segment`).

Cells write these rows as JSON (``cell.json``, ``metrics.jsonl``) and the reports read them back
as dataclasses, so a number is an attribute (``row.mean_obs_sq``), never a string key passed
from module to module.  ``to_json()`` leaves out the fields a row does not have (None), so the
files hold exactly the keys they held when rows were dicts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

__all__ = [
    "EpisodeRow",
    "CellResult",
    "ComparisonRow",
    "Segment",
    "Claim",
    "Claims",
    "compare_to_integrator",
    "score_segment",
    "last_fraction",
    "rms_last",
    "verdict",
]


def _drop_none(obj) -> dict:
    return {f.name: getattr(obj, f.name) for f in fields(obj) if getattr(obj, f.name) is not None}


@dataclass
class EpisodeRow:
    """One episode of one controller: mean and cumulative ‖o‖² (WFS units² per frame / per episode),
    true residual RMS (nm), Strehl, and what the episode ran under."""

    episode: int
    """1-based within the cell (warm-up included; a pre-trained run starts at 1 after its warm-up)."""
    phase: str
    mean_obs_sq: float
    cum_obs_sq: float
    residual_rms_nm: float | None = None
    strehl: float | None = None
    guard_tripped: bool | None = None
    """True when the safety guard tripped in the episode (absent otherwise)."""
    open_loop_rms_nm: float | None = None
    gain: float | None = None
    misregistration_pitch: float | None = None
    """DM shift along x (fraction of the pitch) during the episode."""

    def to_json(self) -> dict:
        return _drop_none(self)

    @classmethod
    def from_json(cls, d: dict) -> EpisodeRow:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass
class CellResult:
    """What one cell returns and writes as ``cell.json``.

    ``summary`` is the main job's summary for a ``po4ao`` cell (:func:`po4ao.jobs.main.run_job`,
    scored by :func:`po4ao.jobs.summary.summarise`), the integrator's gains for an ``integrator``
    cell, the frame count and system description for ``references``.
    """

    name: str
    kind: str
    key: str
    seed: int
    params: dict
    dir: str
    wall_s: float | None = None
    summary: dict = field(default_factory=dict)
    controllers: dict[str, list[EpisodeRow]] | None = None
    episode_length: int | None = None
    warmup_episodes: int | None = None
    gain_scan: dict | None = None
    fits: dict[str, str] | None = None
    """Label -> FITS path of a long-exposure PSF (``integrator``, ``po4ao``, ``bench_limit``, ``open_loop``)."""
    psd: dict | None = None

    def episodes(self, controller: str | None = None) -> list[EpisodeRow]:
        """The episodes of ``controller`` (None: the cell's only or first controller)."""
        ctrls = self.controllers or {}
        if controller is None:
            return next(iter(ctrls.values()), [])
        return ctrls[controller]

    def to_json(self) -> dict:
        d = _drop_none(self)
        if self.controllers is not None:
            d["controllers"] = {k: [e.to_json() for e in v] for k, v in self.controllers.items()}
        return d

    @classmethod
    def from_json(cls, d: dict) -> CellResult:
        names = {f.name for f in fields(cls)}
        kw = {k: v for k, v in d.items() if k in names}
        if kw.get("controllers") is not None:
            kw["controllers"] = {k: [EpisodeRow.from_json(e) for e in v] for k, v in kw["controllers"].items()}
        kw.setdefault("summary", {})
        return cls(**kw)


def last_fraction(values, frac: float = 0.2) -> float | None:
    """Mean of the last ``frac`` of ``values`` (at least one; None values dropped), as
    :func:`po4ao.jobs.summary.summarise` scores a run."""
    v = [x for x in values if x is not None]
    if not v:
        return None
    n = max(1, math.ceil(frac * len(v)))
    return sum(v[-n:]) / n


def rms_last(values, frac: float = 0.2) -> float | None:
    """Root of :func:`last_fraction` of the squares: the RMS (nm) over the last ``frac`` of the episodes."""
    m = last_fraction([x * x for x in values if x is not None], frac)
    return None if m is None else math.sqrt(m)


@dataclass
class ComparisonRow:
    """One controller scored against its own best-gain integrator on one training seed.

    Residuals are mean ‖o‖² per frame over the last 20% of the controller's episodes, the
    integrator on the same frames (same seed, same turbulence); ``ratio`` is the integrator's
    over the controller's (> 1: the controller is better), ``rms_ratio`` the same for the true
    residual variance (nm²).  ``heldout_*``: the frozen final policy on held-out seeds.
    """

    cell: str
    seed: int
    params: dict
    controller: str = "po4ao"
    baseline: str = "integrator (best gain)"
    integrator_gain: float | None = None
    integrator_residual: float | None = None
    po4ao_residual: float | None = None
    ratio: float | None = None
    rms_ratio: float | None = None
    integrator_rms_nm: float | None = None
    po4ao_rms_nm: float | None = None
    integrator_strehl: float | None = None
    po4ao_strehl: float | None = None
    heldout_ratio: float | None = None
    heldout_seeds: list | None = None
    frames_to_beat_integrator: int | None = None
    guard_trips: int | None = None
    wall_s: float | None = None
    fits: dict | None = None

    _TABLE = (
        "integrator_gain",
        "integrator_residual",
        "po4ao_residual",
        "ratio",
        "integrator_rms_nm",
        "po4ao_rms_nm",
        "integrator_strehl",
        "po4ao_strehl",
        "heldout_ratio",
        "heldout_seeds",
        "frames_to_beat_integrator",
        "guard_trips",
        "wall_s",
    )

    def table_row(self) -> dict:
        """The results table's row: cell, seed, the cell's parameters, then the scores (JSON/CSV/markdown)."""
        row = {"cell": self.cell, "seed": self.seed, **self.params}
        row.update({k: getattr(self, k) for k in self._TABLE})
        if self.fits:
            row["fits"] = self.fits
        return row


def compare_to_integrator(cell, result: CellResult) -> ComparisonRow:
    """Score a ``po4ao`` cell against its best-gain integrator on its seed: the one place that reads
    the main job's scores (:func:`po4ao.jobs.summary.summarise`, :meth:`po4ao.jobs.main.MainJob.evaluate_heldout`)."""
    s = result.summary
    return ComparisonRow(
        cell=cell.name,
        seed=cell.seed,
        params=dict(cell.params),
        integrator_gain=s.get("integrator_gain"),
        integrator_residual=s.get("integrator_residual"),
        po4ao_residual=s.get("po4ao_residual"),
        ratio=s.get("ratio"),
        rms_ratio=s.get("rms_ratio"),
        integrator_rms_nm=s.get("integrator_residual_rms_nm"),
        po4ao_rms_nm=s.get("po4ao_residual_rms_nm"),
        integrator_strehl=s.get("integrator_strehl"),
        po4ao_strehl=s.get("po4ao_strehl"),
        heldout_ratio=s.get("heldout_ratio"),
        heldout_seeds=s.get("heldout_seeds"),
        frames_to_beat_integrator=s.get("frames_to_beat_integrator"),
        guard_trips=s.get("guard_trips"),
        wall_s=result.wall_s,
        fits=result.fits or None,
    )


@dataclass
class Segment:
    """Episodes ``first..last`` (1-based, inclusive) at one DM position: mean ‖o‖² and true RMS (nm)."""

    shift_um: float
    shift_pitch: float
    first: int
    last: int
    mean_obs_sq: float | None
    residual_rms_nm: float | None
    diverged: bool | None = None
    """Some episode's RMS reached 90% of the open loop's over the segment (None: no open loop known)."""

    def row(self) -> dict:
        """The table's form (results.json ``rows[].segments``)."""
        d = {
            "shift_um": self.shift_um,
            "shift_pitch": self.shift_pitch,
            "episodes": [self.first, self.last],
            "mean_obs_sq": self.mean_obs_sq,
            "residual_rms_nm": self.residual_rms_nm,
        }
        if self.diverged is not None:
            d["diverged"] = self.diverged
        return d

    def entry(self) -> dict:
        """The ``--json`` cell entry's form (``cells[].segments``)."""
        return {"shift_um": self.shift_um, "mean_obs_sq": self.mean_obs_sq, "residual_rms_nm": self.residual_rms_nm}


def score_segment(
    eps: list[EpisodeRow], first: int, last: int, shift_pitch: float, pitch_um: float, open_loop_rms=None
) -> Segment:
    """The episodes ``first..last`` of ``eps`` at one DM position (``open_loop_rms``: the open loop's
    RMS per episode, for ``diverged``)."""
    part = eps[first - 1 : last]
    rms = [e.residual_rms_nm for e in part]
    seg = Segment(
        shift_um=shift_pitch * pitch_um,
        shift_pitch=shift_pitch,
        first=first,
        last=last,
        mean_obs_sq=sum(e.mean_obs_sq for e in part) / len(part) if part else None,
        residual_rms_nm=(math.sqrt(sum(x * x for x in rms) / len(rms)) if part and None not in rms else None),
    )
    olp = [x for x in (open_loop_rms or [])[first - 1 : last] if x is not None]
    if olp and seg.residual_rms_nm is not None:
        olr = math.sqrt(sum(x * x for x in olp) / len(olp))
        seg.diverged = any(x is not None and x >= 0.9 * olr for x in rms)
    return seg


# ---------------------------------------------------------------------- claims (po4ao experiment all)
def verdict(ok) -> str:
    """``yes``/``no`` for a boolean, ``n/a`` for None (not measured)."""
    return "n/a" if ok is None else ("yes" if ok else "no")


@dataclass
class Claim:
    """One line of the report: what the paper says about an experiment, its value, ours, and whether they agree."""

    experiment: str
    claim: str
    paper: str
    ours: str
    agrees: str

    def to_json(self) -> dict:
        return {
            "experiment": self.experiment,
            "claim": self.claim,
            "paper": self.paper,
            "ours": self.ours,
            "agrees": self.agrees,
        }


@dataclass
class Claims:
    """An experiment's part of the report: ``rows``; ``ratio`` and ``contrast``: ``(label, values per seed)``
    for the shared panels; ``panels``: its own (:func:`po4ao.experiments.plots.summary_figure`'s form)."""

    rows: list[Claim] = field(default_factory=list)
    ratio: list[tuple[str, list]] = field(default_factory=list)
    contrast: list[tuple[str, list]] = field(default_factory=list)
    panels: list[dict] = field(default_factory=list)

    def add(self, experiment: str, claim: str, paper: str, ours: str, agrees: str) -> None:
        self.rows.append(Claim(experiment, claim, paper, ours, agrees))
