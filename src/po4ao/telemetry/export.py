"""``po4ao telemetry info`` and ``export``: a run's telemetry as a summary, AOT FITS, npz or plain FITS.

The AOT file (ESO's Adaptive Optics Telemetry standard, written and read by the ``aotpy``
package) maps po4ao's rows onto one single-conjugate system:

==========================  =======================================================================
AOT                         po4ao
==========================  =======================================================================
``loops[0].time``           ``timestamps`` = ``t_ns`` / 1e9 (s, Unix), ``frame_numbers`` = the loop's
                            frame count (``first_frame`` + row)
wavefront sensor            ``measurements`` ``(t, 1, n_valid)`` = ``o_{t+1}``: po4ao's observation,
``measurements``            the *reconstructed residual on the actuator grid* (normalised command
                            units), not raw slopes; row ``t`` holds the measurement read after
                            command ``t`` was applied (metadata ``PO4AO_MEAS_LAG = 1``);
                            ``subaperture_mask`` = the valid actuators' index map
``loops[0].commands``       ``(t, n_valid)`` = ``v_t``, the DM command written (after leak and clip)
``residual_commands``       ``(t, n_valid)`` = ``a_t``, the controller's action (the increment)
``modes_to_commands``       ``(n_valid, m)`` = the plant's KL basis (when it has one)
DM ``pupil_mask``           the valid actuator mask
==========================  =======================================================================

Per-frame scalars AOT has no place for (‖o‖², the true residual, Strehl, policy version,
guard, episode, phase) are in the npz and plain FITS exports; the AOT file carries their
means as metadata.
"""

from __future__ import annotations

import datetime
import json
from pathlib import Path

import numpy as np

from .store import TelemetryError, TelemetryReader, telemetry_dir

__all__ = [
    "telemetry_info",
    "select_episodes",
    "gather",
    "export_npz",
    "export_fits",
    "export_aot",
    "export",
    "FORMATS",
]

FORMATS = ("aot", "npz", "fits")


def _reader(run_dir) -> TelemetryReader:
    r = TelemetryReader(run_dir)
    if not r.exists:
        raise TelemetryError(f"{telemetry_dir(run_dir)}: no telemetry (run with --telemetry or [telemetry] enabled)")
    return r


def telemetry_info(run_dir) -> dict:
    """Episodes, frames and bytes of a run's telemetry, per stream and phase.

    Returns
    -------
    dict
        ``path``, ``episodes``, ``frames``, ``bytes``, ``dropped_chunks``, ``dropped_frames``,
        ``evicted`` (episodes), ``superseded`` (episodes written again after a resume),
        ``incomplete`` (episodes cut short), ``phases`` (``{stream/phase: {"episodes", "frames",
        "first", "last"}}``), ``fields``, ``meta`` (without the mask).
    """
    r = _reader(run_dir)
    eps = r.episodes()
    phases: dict = {}
    for e in eps:
        k = f"{e.get('stream', 'main')}/{e['phase']}"
        p = phases.setdefault(k, {"episodes": 0, "frames": 0, "first": e["episode"], "last": e["episode"]})
        p["episodes"] += 1
        p["frames"] += e["frames"]
        p["first"], p["last"] = min(p["first"], e["episode"]), max(p["last"], e["episode"])
    root = telemetry_dir(run_dir)
    size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    return {
        "path": str(root),
        "episodes": len(eps),
        "frames": sum(e["frames"] for e in eps),
        "bytes": size,
        "dropped_chunks": sum(e.get("dropped_chunks", 0) for e in eps),
        "dropped_frames": sum(e.get("dropped_frames", 0) for e in eps),
        "evicted": len(r.index.get("evicted", [])),
        "superseded": len(r.episodes(superseded=True)) - len(eps),
        "incomplete": sum(not e["complete"] for e in eps),
        "phases": phases,
        "fields": sorted({f for e in eps for f in e["fields"]}),
        "meta": {k: v for k, v in r.meta.items() if k != "mask"},
    }


def _parse_range(spec: str | None) -> tuple[int | None, int | None]:
    if not spec:
        return None, None
    a, sep, b = spec.partition(":")
    try:
        lo = int(a) if a.strip() else None
        hi = int(b) if b.strip() else None
        if not sep:  # one episode
            hi = lo + 1
    except ValueError:
        raise ValueError(f"--episodes {spec!r}: expected A:B (episodes A..B-1), A: or :B, or one number") from None
    return lo, hi


def select_episodes(
    reader: TelemetryReader, episodes: str | None = None, phase: str | None = None, stream: str = "main"
) -> list[dict]:
    """Index entries of ``stream`` with episode numbers in ``episodes`` (``"A:B"``: A..B-1) and ``phase``.

    Raises
    ------
    ValueError
        A malformed range, or a selection without frames (the message lists what the store has).
    """
    lo, hi = _parse_range(episodes)
    out = [
        e
        for e in reader.episodes(stream=stream)
        if (lo is None or e["episode"] >= lo)
        and (hi is None or e["episode"] < hi)
        and (phase is None or e["phase"] == phase)
        and e["frames"]
    ]
    if not out:
        have = sorted({(e.get("stream", "main"), e["phase"]) for e in reader.episodes()})
        raise ValueError(
            f"{reader.root}: no telemetry frames for stream {stream!r}, episodes {episodes or 'all'}, "
            f"phase {phase or 'any'} (the store has stream/phase {have})"
        )
    return out


def gather(reader: TelemetryReader, entries: list[dict], fields=None) -> dict[str, np.ndarray]:
    """Concatenate ``fields`` (default: every field any entry has) over ``entries``, frames along axis 0.

    An episode without a field (a decimated episode's grids, a plant without metrics) gets
    fill values (NaN, or 0 for integers) there.  Three columns are added: ``episode`` (int32),
    ``frame`` (int64, the loop's frame count: ``first_frame`` + row) and ``phase_id`` (int8,
    the index into ``phases``, returned as ``gather(...)["phases"]``).
    """
    from .store import FIELDS, LATENCY_STAGES

    names = sorted({f for e in entries for f in e["fields"]}) if fields is None else list(fields)
    phases = sorted({e["phase"] for e in entries})
    parts: dict[str, list] = {n: [] for n in names}
    ep, fr, ph = [], [], []
    for e in entries:
        n, b, a = e["frames"], e["batch"], e["n_act"]
        tails = {"frame": (), "system": (b,), "grid": (b, a, a), "stages": (len(LATENCY_STAGES),)}
        for name in names:
            if name in e["fields"]:
                parts[name].append(reader.read(e, name))
            else:
                kind, dtype = FIELDS[name]
                parts[name].append(np.full((n, *tails[kind]), np.nan if dtype.startswith("float") else 0, dtype=dtype))
        ep.append(np.full(n, e["episode"], np.int32))
        fr.append(e["first_frame"] + np.arange(n, dtype=np.int64))
        ph.append(np.full(n, phases.index(e["phase"]), np.int8))
    out = {name: np.concatenate(v) for name, v in parts.items()}
    out.update(episode=np.concatenate(ep), frame=np.concatenate(fr), phase_id=np.concatenate(ph))
    out["phases"] = np.array(phases)
    return out


def _entries_table(entries: list[dict]) -> list[dict]:
    keys = (
        "episode",
        "phase",
        "stream",
        "group",
        "frames",
        "first_frame",
        "policy_version",
        "complete",
        "decimated",
        "dropped_frames",
    )
    return [{k: e.get(k) for k in keys} for e in entries]


def export_npz(reader: TelemetryReader, entries: list[dict], out) -> Path:
    """Plain arrays (:func:`gather`) plus ``meta_json`` and ``episodes_json`` (strings) in one ``.npz``."""
    data = gather(reader, entries)
    data["meta_json"] = np.array(json.dumps(reader.meta))
    data["episodes_json"] = np.array(json.dumps(_entries_table(entries)))
    basis = reader.array("basis")
    if basis is not None:
        data["basis"] = basis
    out = Path(out)
    np.savez(out, **data)
    return out if out.suffix == ".npz" else out.with_name(out.name + ".npz")


def export_fits(reader: TelemetryReader, entries: list[dict], out) -> Path:
    """One image HDU per field (EXTNAME = the field), a table of the episodes, the meta as JSON in the header."""
    from astropy.io import fits

    data = gather(reader, entries)
    phases = [str(p) for p in data.pop("phases")]
    prim = fits.PrimaryHDU()
    prim.header["ORIGIN"] = "po4ao"
    prim.header["PO4AOFMT"] = ("po4ao-telemetry-fits", "one HDU per field, frames first")
    prim.header["PHASES"] = (",".join(phases), "phase_id -> phase")
    prim.header["META"] = json.dumps(reader.meta)  # long strings become CONTINUE cards
    hdus = [prim]
    for name, arr in data.items():
        if arr.dtype == np.int8:
            arr = arr.astype(np.int16)  # FITS has no signed 8-bit images
        h = fits.ImageHDU(np.ascontiguousarray(arr), name=name.upper())
        hdus.append(h)
    basis = reader.array("basis")
    if basis is not None:
        hdus.append(fits.ImageHDU(basis, name="BASIS"))
    tab = _entries_table(entries)
    cols = [
        fits.Column(name="episode", format="J", array=[t["episode"] for t in tab]),
        fits.Column(name="phase", format="16A", array=[t["phase"] for t in tab]),
        fits.Column(name="frames", format="J", array=[t["frames"] for t in tab]),
        fits.Column(name="first_frame", format="K", array=[t["first_frame"] for t in tab]),
        fits.Column(
            name="policy_version",
            format="J",
            array=[-1 if t["policy_version"] is None else t["policy_version"] for t in tab],
        ),
        fits.Column(name="complete", format="L", array=[bool(t["complete"]) for t in tab]),
    ]
    hdus.append(fits.BinTableHDU.from_columns(cols, name="EPISODES"))
    out = Path(out)
    fits.HDUList(hdus).writeto(out, overwrite=True)
    return out


def _mean(x) -> float | None:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def export_aot(reader: TelemetryReader, entries: list[dict], out, system: int = 0) -> Path:
    """An AOT FITS file (``aotpy``) of system ``system`` (see the module docstring for the mapping)."""
    try:
        import aotpy
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise TelemetryError("the AOT export needs aotpy: pip install 'po4ao[telemetry]'") from e
    meta = reader.meta
    mask = np.asarray(meta.get("mask") or np.ones((entries[0]["n_act"],) * 2), dtype=bool)
    n_valid = int(mask.sum())
    data = gather(
        reader,
        entries,
        [
            f
            for f in ("obs", "command", "action", "obs_sq", "t_ns", "residual_rms_nm", "strehl")
            if any(f in e["fields"] for e in entries)
        ],
    )
    if "obs" not in data or "command" not in data:
        raise TelemetryError("the AOT export needs the obs and command fields (a decimated-only selection has none)")
    t_ns = data["t_ns"]
    tm = aotpy.Time(uid="PO4AO LOOP TIME", timestamps=(t_ns / 1e9).tolist(), frame_numbers=data["frame"].tolist())

    def valid(grid):  # (t, B, n, n) -> (t, n_valid) of one system, in the mask's row-major order
        return np.ascontiguousarray(grid[:, system][:, mask], dtype=np.float32)

    index = np.full(mask.shape, -1, dtype=np.int32)
    index[mask] = np.arange(n_valid)
    tel = aotpy.MainTelescope(uid="PO4AO PLANT")
    star = aotpy.NaturalGuideStar(uid="PO4AO GUIDE STAR")
    wfs = aotpy.Pyramid(
        uid="PO4AO WFS",
        source=star,
        n_valid_subapertures=n_valid,
        n_sides=4,
        dimensions=1,
        measurements=aotpy.Image("PO4AO OBSERVATIONS", valid(data["obs"])[:, None, :], time=tm),
        subaperture_mask=aotpy.Image("PO4AO ACTUATOR INDEX", index),
    )
    dm = aotpy.DeformableMirror(
        uid="PO4AO DM",
        telescope=tel,
        n_valid_actuators=n_valid,
        pupil_mask=aotpy.Image("PO4AO VALID ACTUATORS", mask.astype(np.int32)),
    )
    kw = {}
    if "action" in data:
        kw["residual_commands"] = aotpy.Image("PO4AO ACTIONS", valid(data["action"]), time=tm)
    basis = reader.array("basis")
    if basis is not None:
        kw["modes_to_commands"] = aotpy.Image("PO4AO MODES TO COMMANDS", np.asarray(basis, np.float32))
    frame_s = meta.get("frame_s")
    loop = aotpy.ControlLoop(
        uid="PO4AO LOOP",
        input_sensor=wfs,
        commanded_corrector=dm,
        time=tm,
        commands=aotpy.Image("PO4AO DM COMMANDS", valid(data["command"]), time=tm),
        framerate=1.0 / frame_s if frame_s else None,
        delay=float(meta["delay_frames"]) if meta.get("delay_frames") is not None else None,
        **kw,
    )
    phases = [str(p) for p in data["phases"]]
    md = [
        aotpy.Metadatum("PO4AO_MEAS_LAG", 1, "meas[t] read after cmd[t]"),
        aotpy.Metadatum("PO4AO_EPISODES", f"{entries[0]['episode']}-{entries[-1]['episode']}", "episodes"),
        aotpy.Metadatum("PO4AO_PHASES", ",".join(phases), "phases"),
        aotpy.Metadatum("PO4AO_SYSTEM", int(system), "system of the batch"),
    ]
    for k, key, comment in (
        ("integrator_gain", "PO4AO_GAIN", "integrator gain"),
        ("leak", "PO4AO_LEAK", "v_t = l v_(t-1) + a_t"),
        ("plant", "PO4AO_PLANT", "plant"),
        ("backend", "PO4AO_BACKEND", "plant backend"),
        ("seed", "PO4AO_SEED", "run seed"),
    ):
        if meta.get(k) is not None:
            md.append(aotpy.Metadatum(key, meta[k], comment))
    for f, key in (("obs_sq", "PO4AO_MEAN_OBS_SQ"), ("residual_rms_nm", "PO4AO_MEAN_RESIDUAL_NM")):
        if f in data and (m := _mean(data[f][:, system])) is not None:
            md.append(aotpy.Metadatum(key, m, "mean over the frames"))
    finite = t_ns[t_ns > 0]
    dates = {}
    if finite.size:
        dates = {
            "date_beginning": datetime.datetime.fromtimestamp(finite.min() / 1e9, datetime.UTC),
            "date_end": datetime.datetime.fromtimestamp(finite.max() / 1e9, datetime.UTC),
        }
    strehl = _mean(data["strehl"][:, system]) if "strehl" in data else None
    config = (
        "po4ao telemetry (model-based RL control, PO4AO). The WFS measurements are po4ao's observation: the "
        "reconstructed residual on the DM's actuator grid in normalised command units (1 = the DM stroke), "
        "not raw WFS slopes; the subapertures are the valid actuators. measurements[t] is the measurement read "
        "after commands[t] was applied; residual_commands are the controller's actions a_t (v_t = leak v_(t-1) "
        f"+ a_t). Units: {json.dumps(meta.get('units', {}))}"
    )
    system_ = aotpy.AOSystem(
        ao_mode="SCAO",
        name=f"po4ao {meta.get('plant', '')}".strip(),
        config=config,
        main_telescope=tel,
        sources=[star],
        wavefront_sensors=[wfs],
        wavefront_correctors=[dm],
        loops=[loop],
        metadata=md,
        strehl_ratio=strehl,
        **dates,
    )
    out = Path(out)
    system_.write_to_file(out, file_type="fits", overwrite=True)
    return out


def export(run_dir, fmt: str, out, episodes: str | None = None, phase: str | None = None, stream: str = "main") -> dict:
    """Export a run's telemetry (``fmt`` one of :data:`FORMATS`); returns what was written."""
    if fmt not in FORMATS:
        raise ValueError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    r = _reader(run_dir)
    entries = select_episodes(r, episodes, phase, stream)
    path = {"aot": export_aot, "npz": export_npz, "fits": export_fits}[fmt](r, entries, out)
    return {
        "out": str(path),
        "format": fmt,
        "episodes": len(entries),
        "frames": sum(e["frames"] for e in entries),
        "first_episode": entries[0]["episode"],
        "last_episode": entries[-1]["episode"],
        "bytes": Path(path).stat().st_size,
    }
