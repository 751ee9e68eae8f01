"""What the monitor shows, read from a run directory (read-only; the run may still be writing it).

One :class:`RunData` per served run directory.  Every panel is a method returning a plain
JSON-able dict; :meth:`RunData.panel` wraps each in a short-lived cache (so N browsers polling
at 2 Hz cause one disk read per :attr:`RunData.ttl_s`, not N) and turns any exception into
``{"error": "..."}`` for that panel alone.

Sources (nothing here ever opens a file for writing):

``metrics.jsonl``
    one row per episode, tailed incrementally (:class:`JsonlTail`: a partial last line is kept
    back until its newline arrives; a file that shrinks, i.e. a run written again, is re-read).
``integrator.json``, ``summary.json``, ``config.toml``
    the best-gain integrator's reference curve, the final summary (present: the run ended), the
    episode length and the warm-up.
``telemetry/``
    the frame-level store (:class:`po4ao.telemetry.store.TelemetryReader`): ‖o‖² per frame, the
    residual and command maps, per-mode variance, tip/tilt PSD, the latency histogram.  Its
    frames are read through a :class:`ChunkCache` (committed rows never change, so a chunk is
    decoded once, not once per poll; bounded in bytes) and its index is re-read only when
    ``index.json`` was replaced.
``*.fits`` (the run directory and one level below)
    science-camera exposures (:func:`po4ao.sim.camera.read_fits`): long-exposure PSF, contrast.
"""

from __future__ import annotations

import json
import threading
import time
import tomllib
from pathlib import Path

import numpy as np

from .chunks import CACHE_BYTES, ChunkCache
from .jsonio import JsonlTail, _arr, _finite, _finite_rows
from .modal import kl_like_basis, mode_variance, tiptilt_psd, tiptilt_ramps

__all__ = ["RunData", "JsonlTail", "ChunkCache", "INTEGRATOR_PHASES", "PO4AO_PHASES"]

INTEGRATOR_PHASES = ("integrator", "reference", "heldout-integrator")
"""Telemetry phases that are the best-gain integrator (the comparison of the mode and PSD panels)."""
PO4AO_PHASES = ("po4ao", "heldout-po4ao", "pretrained")
MAX_FRAMES_SENT = 6000  # the ‖o‖² panel: at most this many newest frames per answer
PSD_FRAMES = 4096  # frames per controller that enter the mode-variance and PSD panels


class RunData:
    """The panels of one run directory (thread-safe; the server's worker threads share it).

    Parameters
    ----------
    run_dir : path
        The run directory; it may not exist yet.
    ttl_s : float
        How long an answer is reused before the files are looked at again.
    cache_bytes : int
        The bound of the decoded telemetry rows kept (:class:`ChunkCache`).
    """

    def __init__(self, run_dir, ttl_s: float = 0.4, cache_bytes: int = CACHE_BYTES):
        self.run_dir = Path(run_dir)
        self.ttl_s = float(ttl_s)
        self._metrics = JsonlTail(self.run_dir / "metrics.jsonl")
        self._locks: dict = {}  # one per panel answer: a slow panel never holds up another
        self._locks_lock = threading.Lock()
        self._metrics_lock = threading.Lock()
        self._tel_lock = threading.Lock()
        self._cache: dict = {}
        self._telemetry = None
        self._tel_stamp = None
        self.chunks = ChunkCache(cache_bytes)
        self._basis_cache = None
        self.reads = 0  # how many times a panel was computed (the cache test counts them)

    # ------------------------------------------------------------------ plumbing
    HEAVY = {"modes": 1.0, "psd": 1.0, "camera": 2.0}
    """Panels that compute (eigenvectors, Welch, FITS): at most once per this many seconds."""

    def _stamp(self) -> tuple:
        """What the run directory looks like, cheaply (stat calls): an answer is reused while it holds."""
        out = []
        for p in (
            self.run_dir / "metrics.jsonl",
            self.run_dir / "telemetry" / "index.json",
            self.run_dir / "summary.json",
            self.run_dir / "integrator.json",
            self.run_dir / "config.toml",
        ):
            try:
                st = p.stat()
                out.append((st.st_mtime_ns, st.st_size, st.st_ino))
            except OSError:
                out.append(None)
        return tuple(out)

    def panel(self, name: str, **kw) -> dict:
        """The answer of panel ``name``; an exception becomes ``{"error": ...}``.

        An answer is reused for ``ttl_s`` (a heavy panel: :attr:`HEAVY` seconds), and beyond
        that for as long as the run directory's files are unchanged (a finished run replayed:
        computed once).  Clients asking the same answer at once wait for one computation.
        """
        return self._entry(name, kw)[1]

    def panel_json(self, name: str, **kw) -> bytes:
        """:meth:`panel` as JSON bytes, serialised once per answer (N browsers: one ``json.dumps``)."""
        return self._entry(name, kw)[3]

    def _entry(self, name: str, kw: dict) -> tuple:
        key = (name, tuple(sorted(kw.items())))
        ttl = max(self.ttl_s, self.HEAVY.get(name, 0.0))

        def fresh(hit) -> bool:
            if hit is None:
                return False
            if time.monotonic() - hit[0] < ttl:
                return True
            return name != "camera" and hit[2] == self._stamp()  # camera files are not in the stamp

        hit = self._cache.get(key)
        if fresh(hit):
            return hit
        with self._locks_lock:
            lock = self._locks.setdefault(key, threading.Lock())
            if len(self._locks) > 256:
                self._locks.clear()
        with lock:  # N clients asking the same answer at once: one computes, the others reuse it
            hit = self._cache.get(key)
            if fresh(hit):
                return hit
            stamp = self._stamp()
            try:
                self.reads += 1
                out = getattr(self, f"p_{name}")(**kw)
                out.setdefault("t_unix", time.time())
                body = json.dumps(out, ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode()
            except Exception as e:  # a panel's failure is that panel's, never the server's
                out = {"error": f"{type(e).__name__}: {e}", "t_unix": time.time()}
                body = json.dumps(out).encode()
            if len(self._cache) > 256:
                self._cache.clear()
            entry = (time.monotonic(), out, stamp, body)
            self._cache[key] = entry
            return entry

    PANELS = ("status", "episodes", "frames", "maps", "modes", "psd", "latency", "camera")

    def _json(self, name: str):
        try:
            return json.loads((self.run_dir / name).read_text())
        except (FileNotFoundError, ValueError, OSError):
            return None

    def _config(self) -> dict:
        try:
            return tomllib.loads((self.run_dir / "config.toml").read_text())
        except (FileNotFoundError, OSError, tomllib.TOMLDecodeError):
            return {}

    def _rows(self) -> list[dict]:
        with self._metrics_lock:
            self._metrics.poll()
            got = list(self._metrics.rows)
        rows = {}
        for r in got:
            if "episode" in r:
                rows[int(r["episode"])] = r  # an episode written again (resume): the last row wins
        return [rows[k] for k in sorted(rows)]

    def telemetry(self):
        """The run's :class:`TelemetryReader` (refreshed), or None when the run writes none (yet)."""
        with self._tel_lock:
            if not (self.run_dir / "telemetry" / "index.json").exists():
                self._telemetry = None
                return None
            if self._telemetry is None:
                from ..telemetry.store import TelemetryReader

                self._telemetry = TelemetryReader(self.run_dir)
                self._tel_stamp = self._index_stamp()
            elif time.monotonic() - getattr(self, "_tel_refreshed", 0) > self.ttl_s / 2:
                stamp = self._index_stamp()
                if stamp is None or stamp != self._tel_stamp:  # the writer replaced index.json: read it again
                    self._telemetry.refresh()
                    self._tel_stamp = stamp
            self._tel_refreshed = time.monotonic()
            return self._telemetry if self._telemetry.exists else None

    def _index_stamp(self):
        try:
            st = (self.run_dir / "telemetry" / "index.json").stat()
        except OSError:
            return None
        return (st.st_mtime_ns, st.st_size, st.st_ino)

    def _read(self, tel, e: dict, field: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """``tel.read(e, field, start, stop)`` through the chunk cache."""
        return self.chunks.read(tel, e, field, start, stop)

    # ------------------------------------------------------------------ panels
    def p_status(self) -> dict:
        cfg = self._config()
        rl = cfg.get("po4ao", {}).get("rl", {})
        summary = self._json("summary.json")
        tel = self.telemetry()
        rows = self._rows()
        return {
            "run_dir": str(self.run_dir),
            "exists": self.run_dir.is_dir(),
            "finished": summary is not None,
            "summary": summary,
            "scenario": cfg.get("run", {}).get("scenario") or (summary or {}).get("scenario"),
            "preset": cfg.get("po4ao", {}).get("preset") or (summary or {}).get("preset"),
            "episode_length": rl.get("episode_length"),
            "warmup_episodes": rl.get("warmup_episodes"),
            "episodes_planned": rl.get("episodes"),
            "episodes_done": len(rows),
            "last_row_unix": (self.run_dir / "metrics.jsonl").stat().st_mtime
            if (self.run_dir / "metrics.jsonl").exists()
            else None,
            "telemetry": tel is not None,
            "telemetry_frames": tel.frames_total if tel else 0,
            "telemetry_meta": {k: v for k, v in (tel.meta if tel else {}).items() if k != "mask"},
            "metrics_bad_lines": self._metrics.bad_lines,
        }

    ROW_KEYS = (
        "episode",
        "phase",
        "policy_version",
        "frames_total",
        "cum_obs_sq",
        "mean_obs_sq",
        "peak_obs_sq",
        "residual_rms_nm",
        "strehl",
        "train_s",
        "dynamics_s",
        "policy_s",
        "episode_period_s",
        "episode_s",
        "control_s",
        "train_fit",
        "train_version",
        "swapped_to",
        "guard_tripped",
        "guard_trip_frames",
        "guard_late_trip",
        "late_frames",
        "paced_late_frames",
        "late_commands",
        "dropped_frames",
        "dropped_commands",
        "stale_frames",
        "late_fraction",
        "latency_p50_us",
        "latency_p99_us",
        "latency_p999_us",
        "latency_max_us",
    )

    def p_episodes(self, since: int = 0) -> dict:
        """Episode rows from ``since`` on (a cursor: the client sends back ``next``)."""
        rows = self._rows()
        integ = self._json("integrator.json") or {}
        out = [{k: r[k] for k in self.ROW_KEYS if k in r} for r in rows if int(r["episode"]) >= since]
        return {
            "rows": _finite_rows(out),
            "next": (int(rows[-1]["episode"]) + 1) if rows else 0,
            "integrator": {
                "gain": integ.get("gain"),
                "cum_obs_sq": _finite(integ.get("cum_obs_sq", [])),
                "mean_obs_sq": _finite(integ.get("mean_obs_sq", [])),
                "residual_rms_nm": _finite(integ.get("residual_rms_nm", [])),
            },
            "warmup_episodes": self._config().get("po4ao", {}).get("rl", {}).get("warmup_episodes"),
        }

    def p_frames(self, since: int = 0) -> dict:
        """‖o‖² per frame (batch mean), guard and policy version, from global frame ``since`` on."""
        tel = self.telemetry()
        if tel is None:
            return {"available": False, "next": 0}
        eps = tel.episodes()
        total = sum(e["frames"] for e in eps)
        reset = int(since) > total  # the client is ahead: the store was written again, start over
        since = max(0 if reset else int(since), total - MAX_FRAMES_SENT)
        x, y, guard, pv, bounds = [], [], [], [], []
        first = 0
        for e in eps:
            n = e["frames"]
            lo, hi = max(since - first, 0), n
            if lo < hi and "obs_sq" in e["fields"]:
                q = self._read(tel, e, "obs_sq", lo, hi)
                q = q.reshape(len(q), -1).mean(axis=1)
                x.extend(range(first + lo, first + hi))
                y.extend(q.tolist())
                guard.extend(
                    self._read(tel, e, "guard", lo, hi).tolist() if "guard" in e["fields"] else [0] * (hi - lo)
                )
                pv.extend(
                    self._read(tel, e, "policy_version", lo, hi).tolist()
                    if "policy_version" in e["fields"]
                    else [-1] * (hi - lo)
                )
            bounds.append({"episode": e["episode"], "phase": e["phase"], "first": first})
            first += n
        return {
            "available": True,
            "x": x,
            "obs_sq": _finite(y),
            "guard": guard,
            "policy_version": pv,
            "episodes": bounds,
            "next": total,
            "reset": reset,
        }

    def _mask(self, tel, n: int):
        m = tel.meta.get("mask")
        if m is None:
            return np.ones((n, n), bool)
        m = np.asarray(m, bool)
        return m if m.shape == (n, n) else np.ones((n, n), bool)

    def p_maps(self) -> dict:
        """The newest committed frame's residual (``obs``) and DM command on the actuator grid (system 0)."""
        tel = self.telemetry()
        if tel is None:
            return {"available": False}
        for e in reversed(tel.episodes()):
            if e["frames"]:
                break
        else:
            return {"available": False}
        f = e["frames"] - 1
        obs = self._read(tel, e, "obs", f, f + 1)[0, 0]
        mask = self._mask(tel, obs.shape[-1])
        out = {
            "available": True,
            "episode": e["episode"],
            "phase": e["phase"],
            "frame": f,
            "n": int(obs.shape[-1]),
            "mask": mask.astype(int).tolist(),
            "residual": _arr(np.where(mask, obs, np.nan), 4),
        }
        name = "command" if "command" in e["fields"] else "action" if "action" in e["fields"] else None
        if name:
            c = self._read(tel, e, name, f, f + 1)[0, 0]
            out["command"], out["command_field"] = _arr(np.where(mask, c, np.nan), 4), name
        return out

    def _samples(self, tel, phases, field: str = "obs") -> np.ndarray:
        """Up to :data:`PSD_FRAMES` newest frames of ``field`` (system 0) of episodes in ``phases``, (T, n, n)."""
        x = self.chunks.tail(tel, field, PSD_FRAMES, phases=phases)
        if x.ndim < 4 or not len(x):
            return np.zeros((0,))
        return x[:, 0]

    def _basis(self, tel, mask):
        """(n_valid, m) modal basis and what it is: the run's (``meta['basis']``) or a KL-like one
        (eigenvectors of the integrator frames' covariance, largest first)."""
        name = tel.meta.get("basis")
        if name:
            p = tel.root / Path(name).name
            key = ("file", str(p), p.stat().st_mtime_ns)
            if self._basis_cache and self._basis_cache[0] == key:
                return self._basis_cache[1], self._basis_cache[2]
            b = np.load(p, allow_pickle=False)
            self._basis_cache = (key, b, "the run's KL modes")
            return b, "the run's KL modes"
        ref, what = self._reference(tel)
        if ref is None or len(ref) < 8:
            return None, None
        key = ("kl", what, len(ref))
        if self._basis_cache and self._basis_cache[0][:2] == key[:2] and self._basis_cache[0][2] >= min(len(ref), 512):
            return self._basis_cache[1], self._basis_cache[2]
        b = kl_like_basis(ref, mask)
        label = f"KL-like modes: eigenvectors of the {what} frames' ‖o‖ covariance (the run wrote no basis)"
        self._basis_cache = (key, b, label)
        return b, label

    def _reference(self, tel):
        ph = {e["phase"] for e in tel.episodes() if e["frames"]}
        for phases, what in ((INTEGRATOR_PHASES, "integrator"), (("warmup",), "warm-up (integrator + noise)")):
            if ph & set(phases):
                return self._samples(tel, phases), what
        return None, None

    def p_modes(self) -> dict:
        """Residual variance per mode, PO4AO vs the integrator."""
        tel = self.telemetry()
        if tel is None:
            return {"available": False}
        ref, what = self._reference(tel)
        if ref is None or not len(ref):
            return {"available": False, "why": "no integrator or warm-up frames yet"}
        mask = self._mask(tel, ref.shape[-1])
        basis, label = self._basis(tel, mask)
        if basis is None:
            return {"available": False, "why": "too few integrator frames for a modal basis"}
        pinv = np.linalg.pinv(basis)
        out = {"available": True, "basis": label, "reference": what, "series": {}}
        for name, x in (("integrator", ref), ("po4ao", self._samples(tel, PO4AO_PHASES))):
            if len(x):
                out["series"][name] = _arr(mode_variance(x, mask, pinv), 4)
                out[f"{name}_frames"] = int(len(x))
        out["modes"] = int(basis.shape[1])
        return out

    def _tiptilt(self, tel, mask):
        """(n_valid, 2) tip and tilt: the run's first two modes, else unit-RMS x and y ramps over the pupil."""
        if tel.meta.get("basis"):
            b, _ = self._basis(tel, mask)
            return b[:, :2], "modes 1-2 of the run's basis"
        return tiptilt_ramps(mask), "x and y ramps over the valid actuators (unit RMS)"

    def p_psd(self) -> dict:
        """Temporal PSD of the tip and tilt coefficients of ``obs`` (Welch), PO4AO vs the integrator (Fig. 10)."""
        tel = self.telemetry()
        if tel is None:
            return {"available": False}
        frame_s = float(tel.meta.get("frame_s") or 0) or None
        fs = 1.0 / frame_s if frame_s else 1.0
        ref, what = self._reference(tel)
        series, f_out, mode_label = {}, None, None
        for name, x in (
            ("integrator", ref if ref is not None else np.zeros((0,))),
            ("po4ao", self._samples(tel, PO4AO_PHASES)),
        ):
            if len(x) < 16:
                continue
            mask = self._mask(tel, x.shape[-1])
            tt, mode_label = self._tiptilt(tel, mask)
            f, p = tiptilt_psd(x, mask, tt, fs)
            f_out = f
            series[name] = {"tip": _arr(p[:, 0], 4), "tilt": _arr(p[:, 1], 4), "frames": int(len(x))}
        if not series:
            return {"available": False, "why": "fewer than 16 frames per controller yet"}
        return {
            "available": True,
            "f": _arr(f_out, 5),
            "unit_hz": bool(frame_s),
            "series": series,
            "modes": mode_label,
            "reference": what,
        }

    def p_latency(self) -> dict:
        """Histogram of the end-to-end control latency (command written − measurement available)."""
        tel = self.telemetry()
        rows = self._rows()
        late = [
            {
                "episode": r["episode"],
                "late": r.get("late_frames", r.get("late_commands", 0)) or 0,
                "dropped": (r.get("dropped_frames", 0) or 0) + (r.get("dropped_commands", 0) or 0),
            }
            for r in rows
        ]
        out = {"late": late, "available": False}
        if tel is None:
            return out
        stages = tel.meta.get("latency_stages") or []
        try:
            a, c = stages.index("available"), stages.index("command")
        except ValueError:
            return out
        lat = None
        for e in reversed(tel.episodes()):
            if e["frames"] and "latency_ns" in e["fields"]:
                lat = self._read(tel, e, "latency_ns", max(0, e["frames"] - 5000))
                ep = e
                break
        if lat is None:
            return out
        lat = lat.astype(np.float64)
        ok = (lat[:, c] > 0) & (lat[:, a] > 0)
        same = lat[:, c] - lat[:, a]
        if np.mean(same[ok] < 0) > 0.5 and len(lat) > 1:
            # the LatencyRecorder's own rows: "available" is the next measurement's, so the command of
            # frame i answers the measurement stamped in row i-1 (as po4ao.agent.timing.latency_stats)
            d = lat[1:, c] - lat[:-1, a]
            ok = ok[1:] & ok[:-1]
        else:
            d = same
        d = d[ok & (d >= 0)] / 1e3
        if not len(d):
            return out
        hi = float(np.percentile(d, 99.9)) * 1.2
        counts, edges = np.histogram(np.clip(d, 0, hi), bins=40, range=(0, hi))
        frame_us = float(tel.meta.get("frame_s") or 0) * 1e6 or None
        out.update(
            {
                "available": True,
                "episode": ep["episode"],
                "frames": int(len(d)),
                "edges_us": _arr(edges, 5),
                "counts": counts.tolist(),
                "p50_us": float(np.percentile(d, 50)),
                "p99_us": float(np.percentile(d, 99)),
                "p999_us": float(np.percentile(d, 99.9)),
                "frame_us": frame_us,
                "over_frame": int(np.sum(d > frame_us)) if frame_us else None,
            }
        )
        return out

    def p_camera(self) -> dict:
        """The newest science-camera exposures (FITS files of the run): PSF (log10, cropped) and contrast."""
        files = sorted(
            set(self.run_dir.glob("*.fits")) | set(self.run_dir.glob("*/*.fits")), key=lambda p: p.stat().st_mtime
        )
        if not files:
            return {"available": False}
        from ..sim.camera import read_fits  # (imports torch: only when there is a camera file)

        newest = {}
        for p in files:  # one per controller name (header CONTROLR, else the file name)
            newest[p.stem] = p
        images = []
        for stem, p in list(newest.items())[-4:]:
            d = read_fits(p)
            psf = np.asarray(d["psf"], float)
            psf = psf[0] if psf.ndim == 3 else psf
            n = psf.shape[0]
            k = max(1, n // 96)
            if k > 1:
                m = (n // k) * k
                psf = psf[:m, :m].reshape(m // k, k, m // k, k).mean(axis=(1, 3))
            with np.errstate(divide="ignore"):
                lg = np.log10(np.maximum(psf, psf.max() * 1e-7 if psf.max() > 0 else 1e-12))
            c = np.asarray(d["contrast"], float)
            images.append(
                {
                    "name": str(d["header"].get("CONTROLR", stem)),
                    "file": p.name,
                    "log10_psf": _arr(lg, 3),
                    "radius": _arr(d["radius"], 4),
                    "contrast": _arr(c[0] if c.ndim == 2 else c, 4),
                    "episodes": [d["header"].get("EPIFIRST"), d["header"].get("EPILAST")],
                }
            )
        return {"available": True, "images": images}
