"""The bench file: what po4ao needs to know about a real AO bench (TOML).

Example (every key but ``streams.residual``, ``streams.dm`` and ``grid.mask`` optional)::

    [streams]
    port = "isio"              # "isio": ImageStreamIO v2.00 (milk, cacao, COSMIC); "dao": daoBase
    directory = "/milk/shm"    # isio default: $MILK_SHM_DIR, else /milk/shm, else /tmp; dao default: /tmp
    residual = "po4ao_resid"   # DM-space residual, written by the RTC every frame
    dm = "po4ao_dm"            # DM command, written by po4ao
    metrics = "po4ao_metrics"  # optional: float64 [cnt0, residual_rms_nm, open_loop_rms_nm, strehl, ...]
    timeout_s = 1.0            # a residual stream silent this long stops the loop
    spin_us = 0.0              # busy-poll the residual this long before sleeping (lower latency, one core)
    clock = "free"             # "free": the RTC's camera runs on its own clock (a real bench, the default);
                               # "lockstep": it waits for each DM command (po4ao bench-emulator without --hz)
    semaphore = 9              # residual semaphore index to wait on (isio: preferred, default first free;
                               # dao: required distinct from other readers' of the stream, default the last)

    [grid]
    mask = "mask.npy"          # (n_act, n_act) bool valid actuators (.npy, or .fits with astropy)
    modes = "kl.npy"           # (n_valid, n_modes) KL command vectors; absent: zonal control
    frame_rate_hz = 1000.0
    stroke_nm = 1000.0         # nm of optical path per unit normalised command
    pitch_m = 0.3
    delay_frames = 2           # optional: the loop's total delay, as `po4ao rtc check` measured it (labels,
                               # checkpoints, the warm-up's expected excess); absent: unknown

    [format]
    residual = "vector"        # "vector": (n_valid,) valid actuators row-major; "image": (n_act, n_act)
    dm = "vector"
    sign = 1                   # o_t = sign * residual_scale * residual  (see po4ao.pipeline's convention)
    residual_scale = 1.0       # residual stream units -> normalised DM units
    dm_scale = 1.0             # normalised command -> DM stream units (e.g. stroke in µm, volts)
    commands = "absolute"      # "absolute": the DM stream is the command; "delta": its change per frame
    max_abs_residual = 100.0   # normalised units (after sign and residual_scale; 1 = the full stroke): a
                               # residual frame with |o| above it stops the loop (names the stream, cnt0 and
                               # the value); 0 disables the range check.  NaN/Inf frames always stop it

Relative file names are relative to the bench file.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..config import ConfigError, check, from_dict, validate

__all__ = ["Bench", "load_bench", "write_bench", "METRIC_COLUMNS"]

METRIC_COLUMNS = (
    "cnt0",
    "residual_rms_nm",
    "open_loop_rms_nm",
    "strehl",
    "sim_step_s",
    "crc32",
    "late_frames",
    "dm_dropped",
)
"""Columns of the optional metrics stream (float64 vector); a bench may send only the first ones.

``cnt0`` is the residual frame the row belongs to; ``sim_step_s``, ``crc32`` (of the residual
frame's bytes), ``late_frames`` and ``dm_dropped`` are written by ``po4ao bench-emulator``.
"""


@dataclass
class Bench:
    """A parsed bench file (see the module docstring for the keys and units).

    Attributes
    ----------
    mask : numpy.ndarray
        ``(n_act, n_act)`` bool valid actuators.
    modes : numpy.ndarray or None
        ``(n_valid, n_modes)`` float64 KL command vectors.
    """

    path: str
    residual: str
    dm: str
    mask: np.ndarray
    metrics: str | None = None
    directory: str | None = None
    port: str = "isio"
    timeout_s: float = 1.0
    spin_us: float = 0.0
    semaphore: int | None = None
    modes: np.ndarray | None = None
    frame_rate_hz: float = 1000.0
    stroke_nm: float = 1.0
    pitch_m: float = 1.0
    residual_format: str = "vector"
    dm_format: str = "vector"
    sign: int = 1
    residual_scale: float = 1.0
    dm_scale: float = 1.0
    commands: str = "absolute"
    clock: str = "free"
    delay_frames: int | None = None
    max_abs_residual: float = 100.0

    @property
    def n_valid(self) -> int:
        return int(self.mask.sum())


@dataclass
class _Streams:
    """``[streams]`` of a bench file (typed; see the module docstring)."""

    residual: str
    dm: str
    port: Literal["isio", "dao"] = "isio"
    directory: str = ""
    metrics: str = ""
    timeout_s: float = 1.0
    spin_us: float = 0.0
    semaphore: int | None = None
    clock: Literal["free", "lockstep"] = "free"

    def validate(self, key: str) -> None:
        check(self.timeout_s > 0, f"{key}.timeout_s", f"{self.timeout_s}: expected a positive number (seconds)")
        check(self.spin_us >= 0, f"{key}.spin_us", f"{self.spin_us}: expected a number >= 0 (microseconds)")
        check(
            self.semaphore is None or 0 <= self.semaphore <= 99,
            f"{key}.semaphore",
            f"{self.semaphore!r}: expected an integer 0..99 (a semaphore index of the residual stream)",
        )


@dataclass
class _Grid:
    """``[grid]`` of a bench file."""

    mask: str
    modes: str = ""
    frame_rate_hz: float = 1000.0
    stroke_nm: float = 1.0
    pitch_m: float = 1.0
    delay_frames: int | None = None

    def validate(self, key: str) -> None:
        for name in ("frame_rate_hz", "stroke_nm", "pitch_m"):
            v = getattr(self, name)
            check(v > 0, f"{key}.{name}", f"{v}: expected a positive number")
        check(
            self.delay_frames is None or self.delay_frames >= 1,
            f"{key}.delay_frames",
            f"{self.delay_frames!r}: expected an integer >= 1 (frames)",
        )


@dataclass
class _Format:
    """``[format]`` of a bench file."""

    residual: Literal["vector", "image"] = "vector"
    dm: Literal["vector", "image"] = "vector"
    sign: int = 1
    residual_scale: float = 1.0
    dm_scale: float = 1.0
    commands: Literal["absolute", "delta"] = "absolute"
    max_abs_residual: float = 100.0

    def validate(self, key: str) -> None:
        check(self.sign in (1, -1), f"{key}.sign", f"{self.sign}: expected 1 or -1")
        for name in ("residual_scale", "dm_scale"):
            v = getattr(self, name)
            check(v > 0, f"{key}.{name}", f"{v}: expected a positive number")
        check(
            self.max_abs_residual >= 0,
            f"{key}.max_abs_residual",
            f"{self.max_abs_residual}: expected a number >= 0 (normalised units; 0 disables the range check)",
        )


_SECTIONS = {"streams": _Streams, "grid": _Grid, "format": _Format}


def _array(path: Path, key: str) -> np.ndarray:
    """The array of file ``path`` (``.npy``, or FITS with astropy); :class:`ConfigError` for ``key`` if unreadable."""
    check(path.exists(), key, f"file {path} not found")
    if path.suffix.lower() in (".fits", ".fit", ".fts"):
        try:
            from astropy.io import fits
        except ImportError as e:
            raise ConfigError(
                key, f"{path} is FITS: reading it needs astropy (pip install astropy), or save the array as .npy"
            ) from e
        try:
            return np.asarray(fits.getdata(path))
        except Exception as e:
            raise ConfigError(key, f"cannot read {path} as FITS: {e}") from e
    try:
        return np.load(path, allow_pickle=False)
    except Exception as e:
        raise ConfigError(key, f"cannot read {path} as .npy: {e}") from e


def _grid_arrays(gr: _Grid, base: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """``grid.mask`` and ``grid.modes`` of ``[grid]`` ``gr`` read (relative to ``base``) and checked."""
    mask = _array(base / gr.mask, "grid.mask")
    check(
        mask.ndim == 2 and mask.shape[0] == mask.shape[1] and bool(mask.any()),
        "grid.mask",
        f"{gr.mask}: expected a square (n_act, n_act) mask with valid actuators, got shape {mask.shape}",
    )
    mask = mask.astype(bool)
    if not gr.modes:
        return mask, None
    modes = _array(base / gr.modes, "grid.modes")
    try:
        modes = modes.astype(np.float64)
    except (TypeError, ValueError) as e:  # an array that is not numbers
        raise ConfigError("grid.modes", f"{gr.modes}: expected numbers, got {modes.dtype} ({e})") from e
    n_valid = int(mask.sum())
    check(
        modes.ndim == 2 and modes.shape[0] == n_valid,
        "grid.modes",
        f"{gr.modes}: expected (n_valid={n_valid}, n_modes), got shape {modes.shape}",
    )
    return mask, modes


def load_bench(path: str | os.PathLike) -> Bench:
    """Read and validate a bench file.

    Each section is a typed dataclass read by :func:`po4ao.config.from_dict` and checked by its
    ``validate(key)``, the idiom of every po4ao configuration; errors also name the file.

    Raises
    ------
    FileNotFoundError
        No such bench file.
    ConfigError
        A file that is not UTF-8 TOML, a missing, unknown or invalid key, or a ``grid.mask`` or
        ``grid.modes`` array that cannot be read or has the wrong shape (the message names the
        dotted key and the file).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"bench file {p} not found")
    try:
        d = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("bench", f"{p} is not valid TOML: {e}") from e
    except UnicodeDecodeError as e:
        raise ConfigError("bench", f"{p} is not UTF-8 text ({e})") from e
    base = p.parent
    try:
        sec = {}
        for name, v in d.items():
            check(
                name in _SECTIONS and isinstance(v, dict),
                name,
                f"unknown section (known: {', '.join(_SECTIONS)})",
            )
        for name, cls in _SECTIONS.items():
            data = d.get(name, {})
            for f in dataclasses.fields(cls):
                required = f.default is dataclasses.MISSING
                check(not required or f.name in data, f"{name}.{f.name}", "required")
            sec[name] = from_dict(cls, data, prefix=name)
            validate(sec[name], name)
        st, gr, fm = sec["streams"], sec["grid"], sec["format"]
        mask, modes = _grid_arrays(gr, base)
    except ConfigError as e:
        raise ConfigError(e.key, f"{e.message} (bench file {p})") from None
    directory = st.directory or None
    if directory is not None and not os.path.isabs(directory):
        directory = str(base / directory)
    return Bench(
        path=str(p),
        residual=st.residual,
        dm=st.dm,
        mask=mask,
        modes=modes,
        metrics=st.metrics or None,
        directory=directory,
        port=st.port,
        timeout_s=st.timeout_s,
        spin_us=st.spin_us,
        semaphore=st.semaphore,
        frame_rate_hz=gr.frame_rate_hz,
        stroke_nm=gr.stroke_nm,
        pitch_m=gr.pitch_m,
        residual_format=fm.residual,
        dm_format=fm.dm,
        sign=fm.sign,
        residual_scale=fm.residual_scale,
        dm_scale=fm.dm_scale,
        commands=fm.commands,
        clock=st.clock,
        delay_frames=gr.delay_frames,
        max_abs_residual=fm.max_abs_residual,
    )


def write_bench(
    path: str | os.PathLike,
    *,
    residual: str,
    dm: str,
    mask: np.ndarray,
    modes: np.ndarray | None = None,
    metrics: str | None = None,
    directory: str | None = None,
    frame_rate_hz: float = 1000.0,
    stroke_nm: float = 1.0,
    pitch_m: float = 1.0,
    residual_format: str = "vector",
    dm_format: str = "vector",
    sign: int = 1,
    timeout_s: float = 1.0,
    spin_us: float = 0.0,
    port: str = "isio",
    semaphore: int | None = None,
    clock: str = "free",
    max_abs_residual: float | None = None,
) -> Path:
    """Write a bench file and its ``.npy`` arrays (``<stem>_mask.npy``, ``<stem>_modes.npy``) beside it.

    ``max_abs_residual``: ``format.max_abs_residual`` (None: not written, the default applies).
    ``directory`` is the stream directory as the caller sees it: a relative one (to the
    current directory) is written absolute, since :func:`load_bench` reads a relative
    ``streams.directory`` relative to the bench file (``--dir D --write-bench D/bench.toml``
    would otherwise point its readers at ``D/D``).
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    np.save(p.with_name(p.stem + "_mask.npy"), np.asarray(mask, bool))
    lines = ["[streams]", f"port = {_q(port)}"]
    if directory is not None:
        lines.append(f"directory = {_q(os.path.abspath(directory))}")
    lines += [f"residual = {_q(residual)}", f"dm = {_q(dm)}"]
    if metrics:
        lines.append(f"metrics = {_q(metrics)}")
    if semaphore is not None:
        lines.append(f"semaphore = {int(semaphore)}")
    lines += [
        f"timeout_s = {float(timeout_s)!r}",
        f"spin_us = {float(spin_us)!r}",
        f"clock = {_q(clock)}",
        "",
        "[grid]",
        f"mask = {_q(p.stem + '_mask.npy')}",
    ]
    if modes is not None:
        np.save(p.with_name(p.stem + "_modes.npy"), np.asarray(modes, np.float64))
        lines.append(f"modes = {_q(p.stem + '_modes.npy')}")
    lines += [
        f"frame_rate_hz = {float(frame_rate_hz)!r}",
        f"stroke_nm = {float(stroke_nm)!r}",
        f"pitch_m = {float(pitch_m)!r}",
        "",
        "[format]",
        f"residual = {_q(residual_format)}",
        f"dm = {_q(dm_format)}",
        f"sign = {int(sign)}",
        'commands = "absolute"',
    ]
    if max_abs_residual is not None:
        lines.append(f"max_abs_residual = {float(max_abs_residual)!r}")
    lines.append("")
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, p)
    return p


def _q(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'
