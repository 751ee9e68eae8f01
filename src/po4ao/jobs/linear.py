"""``po4ao linear``: the linear predictor and the modal-gain integrator against the best-gain integrator.

One comparison on held-out turbulence (issue 11):

1. the plant's delay, from a poke (:func:`po4ao.control.linear.identify_delay`) unless given;
2. the single-gain integrator's best gain, from a gain scan on the *tuning* seed;
3. POL telemetry on the *training* seeds: that integrator plus a little modal noise,
   ``train_frames / len(train_seeds)`` frames per seed;
4. the ridge MIMO predictor (ridge chosen per mode on the last training seed, held out),
   optionally its spatially-local variant, and the per-mode integrator gains, all from
   that telemetry;
5. the three controllers on the *evaluation* seed, the same frames for each (same
   turbulence and noise), scored after :func:`po4ao.loop.settle_frames`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch

from ..config import ConfigError, as_int, check
from ..control.integrator import IntegratorController, ModalNoise
from ..control.linear import (
    DEFAULT_RIDGE,
    LinearPredictiveController,
    PolRecorder,
    PseudoOpenLoop,
    fit_local_predictor,
    fit_predictor,
    identify_delay,
)
from ..control.modal_gains import ModalIntegratorController, optimise_modal_gains
from ..loop import ControlLoop, LoopResult, settle_frames
from .gain_scan import gain_scan

__all__ = ["LinearSpec", "run_linear", "collect_pol", "collect_telemetry", "evaluate"]


@dataclass
class LinearSpec:
    """What :func:`run_linear` compares.

    Attributes
    ----------
    scenario : po4ao.sim.scenarios.Scenario
        The plant's scenario.
    backend : str
        ``make_plant`` backend.
    history : int
        POL frames per prediction ``n``.
    train_frames : int
        Telemetry frames in all, split evenly over ``train_seeds``.
    train_seeds : tuple of int
        Turbulence seeds of the telemetry (the last one holds out the ridge choice).
    tune_seed : int
        Seed of the integrator gain scan.
    eval_seed : int
        Held-out seed of the comparison (not a training or tuning seed).
    frames : int
        Frames of each controller on the evaluation seed.
    scan_frames : int
        Frames per gain in the scan.
    leak : float
        Loop leak ``l`` (every controller).
    noise_sigma : float
        Modal exploration noise of the telemetry integrator (RMS per actuator, normalised units).
    delay : int or None
        The plant's total delay; None: measured by a poke.
    ridge : tuple of float
        Relative ridge grid.
    modal : bool
        Also optimise and evaluate the modal-gain integrator.
    local_radius : int or None
        Also fit and evaluate the spatially-local predictor
        (:func:`~po4ao.control.linear.fit_local_predictor`) with this neighbourhood radius.
    mimo : bool
        Fit and evaluate the full MIMO predictor (False: only the local one and the
        integrators, e.g. with too few frames for the MIMO fit; its JSON fields are then None).
    misregistration : tuple of float
        DM shifts along x (fractions of the actuator pitch) at which every controller is
        evaluated again on ``eval_seed``, after the delay, gain, telemetry and fits were all
        obtained on the centred DM (the calibration is not redone: a DM that drifted).
    refit_frames : int
        With ``misregistration`` and ``local_radius``: also re-fit the local predictor at each
        shift on this many frames of integrator telemetry taken there (``local_refit``; the
        POL model, i.e. the calibration, stays the centred one).  0: no re-fit.
    """

    scenario: object
    backend: str = "embedded"
    history: int = 24
    train_frames: int = 25000
    train_seeds: tuple = (1, 2, 3, 4)
    tune_seed: int = 5
    eval_seed: int = 0
    frames: int = 5000
    scan_frames: int = 1000
    leak: float = 0.99
    noise_sigma: float = 0.005
    delay: int | None = None
    ridge: tuple = DEFAULT_RIDGE
    modal: bool = True
    local_radius: int | None = None
    device: str = "cpu"
    bench: str | None = None
    backend_options: dict = field(default_factory=dict)
    """More keyword arguments of the backend's factory (``--backend-arg``)."""
    mimo: bool = True
    misregistration: tuple = ()
    refit_frames: int = 0

    def validate(self, key: str) -> None:
        """Raise :class:`ConfigError` naming the field of an inconsistent spec.

        Parameters
        ----------
        key : str
            The spec's dotted prefix: :func:`run_linear` passes ``"linear"`` (errors name
            ``linear.eval_seed``, ``linear.history``, ...: the field of the ``po4ao linear`` flag).
        """
        seeds = tuple(int(s) for s in self.train_seeds)
        check(
            bool(seeds) and len(set(seeds)) == len(seeds),
            f"{key}.train_seeds",
            f"must be distinct seeds, at least one, got {self.train_seeds}",
        )
        check(
            self.eval_seed not in seeds,
            f"{key}.eval_seed",
            f"{self.eval_seed} is a training seed ({seeds}): the comparison must be on held-out turbulence",
        )
        check(self.tune_seed != self.eval_seed, f"{key}.tune_seed", f"must differ from eval_seed ({self.eval_seed})")
        for name in ("history", "train_frames", "frames", "scan_frames"):
            v = getattr(self, name)
            msg = f"must be an int >= 1, got {v!r}"
            check(as_int(v, f"{key}.{name}", msg) >= 1, f"{key}.{name}", msg)
        check(
            self.train_frames // len(seeds) >= 2,
            f"{key}.train_frames",
            f"{self.train_frames} frames over {len(seeds)} seeds is too few",
        )
        if self.delay is not None:
            msg = f"must be None (measured) or an int >= 1, got {self.delay!r}"
            check(as_int(self.delay, f"{key}.delay", msg) >= 1, f"{key}.delay", msg)
        check(0 < self.leak <= 1, f"{key}.leak", f"must be in (0, 1], got {self.leak}")
        if self.local_radius is not None:
            msg = f"must be None or an int >= 0, got {self.local_radius!r}"
            check(as_int(self.local_radius, f"{key}.local_radius", msg) >= 0, f"{key}.local_radius", msg)
        msg = f"must be an int >= 0, got {self.refit_frames!r}"
        check(as_int(self.refit_frames, f"{key}.refit_frames", msg) >= 0, f"{key}.refit_frames", msg)
        check(
            not self.refit_frames or (self.local_radius is not None and bool(self.misregistration)),
            f"{key}.refit_frames",
            "re-fits the local predictor at each shift: needs local_radius and misregistration",
        )
        check(
            self.mimo or self.local_radius is not None,
            f"{key}.mimo",
            "without the MIMO predictor, local_radius must be given (nothing to fit)",
        )
        check(self.noise_sigma >= 0, f"{key}.noise_sigma", f"must be >= 0, got {self.noise_sigma}")
        for v in self.misregistration:
            check(
                not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and abs(v) <= 2,
                f"{key}.misregistration",
                f"shifts are fractions of the actuator pitch within ±2, got {v!r}",
            )


def collect_pol(
    plant, controller, frames: int, seed: int, n_modes: int, delay: int, leak: float = 0.99, progress=None
) -> torch.Tensor:
    """POL telemetry of ``controller`` on ``plant``: ``(batch, frames, m)`` coefficients (nm).

    The loop is reset with ``seed``; :class:`~po4ao.control.linear.PolRecorder` wraps the controller.
    """
    loop = ControlLoop(plant, leak=leak)
    pol = PseudoOpenLoop(plant.grid, n_modes, delay, plant.batch, leak, device=loop.device)
    rec = PolRecorder(controller, pol, frames)
    loop.reset(seed)
    rec.reset()
    loop.run(rec, frames, progress=progress, metrics=False)
    return rec.pol_runs().cpu()


def collect_telemetry(
    plant,
    gain: float,
    seeds,
    frames_per_seed: int,
    n_modes: int,
    delay: int,
    leak: float = 0.99,
    noise_sigma: float = 0.005,
    progress=None,
    what: str = "telemetry",
) -> list:
    """POL telemetry of the integrator of ``gain`` plus modal noise (RMS ``noise_sigma``), one run per seed.

    Returns a list of ``(frames_per_seed, m)`` runs (nm), the input of the fits; ``progress`` as
    for :func:`run_linear`.
    """
    bar = progress or (lambda total, desc: None)
    runs = []
    for i, seed in enumerate(seeds):
        noise = None
        if noise_sigma > 0:
            noise = ModalNoise(plant.grid, n_modes, plant.batch, seed=seed, device=getattr(plant, "device", "cpu"))
            noise.sigma = noise_sigma
        b = bar(frames_per_seed, f"{what} {i + 1}/{len(seeds)}")
        runs.append(
            collect_pol(plant, IntegratorController(gain, noise), frames_per_seed, seed, n_modes, delay, leak, b)[0]
        )
        if b is not None:
            b.close()
    return runs


def evaluate(plant, controller, frames: int, seed: int, leak: float = 0.99, progress=None) -> tuple[dict, LoopResult]:
    """Run ``controller`` from a reset with ``seed``; mean ‖o‖² and true residual after settling."""
    loop = ControlLoop(plant, leak=leak)
    loop.reset(seed)
    if callable(getattr(controller, "reset", None)):
        controller.reset()
    res = loop.run(controller, frames, progress=progress)
    s = settle_frames(frames)
    out = {"residual": float(res.residual_var_per_system(s)[0])}
    if res.residual_rms_nm is not None:
        out["residual_var_nm2"] = float(res.residual_rms_nm[s:, 0].double().pow(2).mean())
        out["residual_rms_nm"] = out["residual_var_nm2"] ** 0.5
    if res.open_loop_rms_nm is not None:
        out["open_loop_rms_nm"] = float(res.open_loop_rms_nm[s:, 0].double().pow(2).mean().sqrt())
    if res.strehl is not None:
        out["strehl"] = float(res.strehl[s:, 0].double().mean())
    out["frames_per_s"] = frames / res.wall_s
    return out, res


def _ratio(a, b):
    return a / b if a is not None and b else None


def run_linear(spec: LinearSpec, log=None, progress=None) -> dict:
    """The comparison of the module docstring; returns the JSON summary (see ``po4ao linear``).

    Parameters
    ----------
    spec : LinearSpec
    log : callable, optional
        ``log(str)`` for progress lines.
    progress : callable, optional
        ``progress(total, desc)`` returning a bar with ``update(n)``/``close()``, or None.
    """
    from ..backends import make_plant

    spec.validate("linear")
    say = log or (lambda s: None)
    bar = progress or (lambda total, desc: None)
    sc, t_all = spec.scenario, time.perf_counter()
    plant = make_plant(sc, spec.backend, batch=1, device=spec.device, bench=spec.bench, options=spec.backend_options)
    n_modes = int(getattr(plant, "n_modes", None) or plant.grid.n_modes_available)
    if spec.misregistration and not callable(getattr(plant, "set_misregistration", None)):
        raise ConfigError(
            "linear.misregistration", f"the {spec.backend!r} backend cannot move its DM (no set_misregistration)"
        )

    t0 = time.perf_counter()
    delay = spec.delay if spec.delay is not None else identify_delay(plant)
    delay_s = time.perf_counter() - t0
    say(f"delay: {delay} frame(s){' (given)' if spec.delay is not None else f' (poke, {delay_s:.1f} s)'}")

    t0 = time.perf_counter()
    embedded = spec.backend == "embedded"
    scan = gain_scan(
        lambda b: make_plant(
            sc,
            spec.backend,
            batch=b if embedded else 1,
            device=spec.device,
            identical_batch=True,
            bench=spec.bench,
            options=spec.backend_options,
        ),
        frames=spec.scan_frames,
        seed=spec.tune_seed,
        leak=spec.leak,
    )
    gain, scan_s = scan.best_gain, time.perf_counter() - t0
    say(f"gain scan on seed {spec.tune_seed}: best gain {gain:.2f} ({scan_s:.0f} s)")

    def telemetry(frames_per_seed: int, what: str) -> list:
        return collect_telemetry(
            plant, gain, spec.train_seeds, frames_per_seed, n_modes, delay, spec.leak, spec.noise_sigma, bar, what
        )

    t0 = time.perf_counter()
    per_seed = spec.train_frames // len(spec.train_seeds)
    runs = telemetry(per_seed, "telemetry")
    telemetry_s = time.perf_counter() - t0
    say(f"telemetry: {per_seed} frames x {len(runs)} seeds ({telemetry_s:.0f} s)")

    pred = fit_predictor(runs, spec.history, delay, spec.ridge) if spec.mimo else None
    if pred is not None:
        say(
            f"fit: {spec.history} frames x {n_modes} modes in {pred.fit_s:.1f} s; held-out prediction error "
            f"{float(pred.val_error.sum()):.4g} nm² vs {float(pred.persistence_error.sum()):.4g} nm² for c_t"
        )
    local = None
    if spec.local_radius is not None:
        local = fit_local_predictor(runs, plant.grid, spec.history, delay, spec.local_radius, spec.ridge)
        say(f"local fit (radius {spec.local_radius}, {local.info['kernel'].numel()} weights) in {local.fit_s:.1f} s")
    modal = optimise_modal_gains(runs, delay, spec.leak) if spec.modal else None
    if modal is not None:
        say(
            f"modal gains in {modal.fit_s:.1f} s: {float(modal.gains.min()):.2f}..{float(modal.gains.max()):.2f} "
            f"(replayed single gain {modal.single_gain:.2f})"
        )
    del runs

    dev = getattr(plant, "device", "cpu")
    controllers = {"integrator": IntegratorController(gain)}
    if modal is not None:
        controllers["modal_integrator"] = ModalIntegratorController(plant.grid, modal.gains, plant.batch, device=dev)
    if pred is not None:
        controllers["linear"] = LinearPredictiveController(
            pred, PseudoOpenLoop(plant.grid, n_modes, delay, plant.batch, spec.leak, device=dev)
        )
    if local is not None:
        controllers["local"] = LinearPredictiveController(
            local, PseudoOpenLoop(plant.grid, n_modes, delay, plant.batch, spec.leak, device=dev)
        )
    scores = {}
    for name, ctrl in controllers.items():
        b = bar(spec.frames, name)
        scores[name], _ = evaluate(plant, ctrl, spec.frames, spec.eval_seed, spec.leak, b)
        if b is not None:
            b.close()
        say(
            f"{name}: <|o|^2> {scores[name]['residual']:.4g}"
            + (f", {scores[name]['residual_rms_nm']:.1f} nm RMS" if "residual_rms_nm" in scores[name] else "")
        )

    shifted = []
    if spec.misregistration:
        for shift in spec.misregistration:
            plant.set_misregistration(float(shift), 0.0, 0.0)
            row = {"shift_x_pitch": float(shift)}
            ctrls = dict(controllers)
            if spec.refit_frames and local is not None:
                # the operator's re-fit: integrator telemetry at the new DM position, the same POL model
                rr = telemetry(spec.refit_frames // len(spec.train_seeds), f"re-fit telemetry, shift {shift:g}")
                refit = fit_local_predictor(rr, plant.grid, spec.history, delay, spec.local_radius, spec.ridge)
                ctrls["local_refit"] = LinearPredictiveController(
                    refit, PseudoOpenLoop(plant.grid, n_modes, delay, plant.batch, spec.leak, device=dev)
                )
                row["refit_frames"] = (spec.refit_frames // len(spec.train_seeds)) * len(spec.train_seeds)
            for name, ctrl in ctrls.items():
                sc_, _ = evaluate(plant, ctrl, spec.frames, spec.eval_seed, spec.leak)
                row[f"{name}_residual"] = sc_["residual"]
                row[f"{name}_rms_nm"] = sc_.get("residual_rms_nm")
                row[f"{name}_var_nm2"] = sc_.get("residual_var_nm2")
            for name in ctrls:
                if name != "integrator":
                    key = "" if name == "linear" else f"{name}_"
                    row[f"{key}ratio"] = _ratio(row["integrator_residual"], row[f"{name}_residual"])
                    row[f"{key}rms_ratio"] = _ratio(row["integrator_var_nm2"], row[f"{name}_var_nm2"])
            say(
                f"DM shifted by {shift:g} pitch: "
                + ", ".join(f"{n} {row[f'{n}_rms_nm']:.1f} nm" for n in ctrls if row[f"{n}_rms_nm"] is not None)
            )
            shifted.append(row)
        plant.set_misregistration(0.0, 0.0, 0.0)

    integ, lin = scores["integrator"], scores.get("linear", {})
    pinfo = pred.info if pred is not None else {}
    out = {
        "scenario": sc.name,
        "backend": spec.backend,
        "history": spec.history,
        "n_modes": n_modes,
        "delay_frames": delay,
        "delay_measured": spec.delay is None,
        "train_frames": per_seed * len(spec.train_seeds),
        "train_seeds": list(spec.train_seeds),
        "tune_seed": spec.tune_seed,
        "eval_seed": spec.eval_seed,
        "frames": spec.frames,
        "settle_frames": settle_frames(spec.frames),
        "leak": spec.leak,
        "noise_sigma": spec.noise_sigma,
        "fit_s": pred.fit_s if pred is not None else None,
        "telemetry_s": telemetry_s,
        "gain_scan_s": scan_s,
        "ridge_grid": pinfo.get("ridge_grid"),
        "ridge_counts": pinfo.get("ridge_counts"),
        "held_out_prediction_error_nm2": float(pred.val_error.sum()) if pred is not None else None,
        "held_out_persistence_error_nm2": float(pred.persistence_error.sum()) if pred is not None else None,
        "integrator_gain": gain,
        "integrator_residual": integ["residual"],
        "linear_residual": lin.get("residual"),
        "ratio": _ratio(integ["residual"], lin.get("residual")),
        "rms_ratio": _ratio(integ.get("residual_var_nm2"), lin.get("residual_var_nm2")),
        "integrator_rms_nm": integ.get("residual_rms_nm"),
        "linear_rms_nm": lin.get("residual_rms_nm"),
        "open_loop_rms_nm": integ.get("open_loop_rms_nm"),
        "integrator_strehl": integ.get("strehl"),
        "linear_strehl": lin.get("strehl"),
        "linear_frames_per_s": lin.get("frames_per_s"),
        "integrator_frames_per_s": integ["frames_per_s"],
    }
    if modal is not None:
        mi = scores["modal_integrator"]
        out.update(
            {
                "modal_integrator_residual": mi["residual"],
                "modal_ratio": _ratio(integ["residual"], mi["residual"]),
                "modal_rms_ratio": _ratio(integ.get("residual_var_nm2"), mi.get("residual_var_nm2")),
                "modal_integrator_rms_nm": mi.get("residual_rms_nm"),
                "modal_fit_s": modal.fit_s,
                "modal_gain_min": float(modal.gains.min()),
                "modal_gain_max": float(modal.gains.max()),
                "modal_gain_median": float(modal.gains.median()),
                "linear_vs_modal_ratio": _ratio(mi["residual"], lin.get("residual")),
            }
        )
    if local is not None:
        lo = scores["local"]
        out.update(
            {
                "local_radius": spec.local_radius,
                "local_ridge": local.info["ridge"],
                "local_fit_s": local.fit_s,
                "local_residual": lo["residual"],
                "local_ratio": _ratio(integ["residual"], lo["residual"]),
                "local_rms_ratio": _ratio(integ.get("residual_var_nm2"), lo.get("residual_var_nm2")),
                "local_rms_nm": lo.get("residual_rms_nm"),
            }
        )
    if shifted:
        out["misregistration"] = shifted
    out["wall_s"] = time.perf_counter() - t_all
    return out
