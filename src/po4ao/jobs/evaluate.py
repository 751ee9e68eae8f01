"""Held-out evaluation: a trained policy, frozen or still learning, against the best-gain integrator.

``po4ao evaluate RUN_DIR --seeds S ...`` runs, for each seed (turbulence and noise the
controller was not trained or tuned on), the run's best-gain integrator and the run's
final policy on the same frames, and reports the ratio per block of frames, so a decay of
a frozen policy is visible:

* ``frozen`` (default): the policy of the checkpoint, weights fixed, no training;
* ``train``: PO4AO continues to learn from the checkpoint's models and buffers on the new
  turbulence (``--pretrained`` semantics: no warm-up), as a real-time loop whose trainer
  keeps up would.

Ratios are integrator ÷ PO4AO of the mean ‖o‖² per frame (> 1: PO4AO better), and of the
true residual variance (``rms_ratio``) when the plant reports ``residual_rms_nm``.

By default both controllers start from a flat DM, so the first block holds the loop closing
for both.  With ``handover = n`` the loop is first closed by the integrator for ``n`` frames
(identical frames in both runs: same seed, same controller) and the policy then takes over
the running loop, its history holding the integrator's frames, as in operation, where
PO4AO is engaged on a loop the integrator closed.  Only the frames after the hand-over are
scored, for both controllers.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

__all__ = ["evaluate", "evaluate_frozen_policy", "block_means", "result_name"]


def block_means(x: torch.Tensor, block: int) -> list[float]:
    """Means of consecutive blocks of ``block`` frames of ``x`` ``(frames,)`` (a last partial block dropped)."""
    n = (int(x.shape[0]) // block) * block
    return x[:n].double().view(-1, block).mean(1).tolist() if n else []


def _close_with_integrator(loop, gain: float, handover: int, telemetry=None, episode: int = 0, seed=None) -> None:
    """Run the integrator for ``handover`` frames on a reset ``loop`` (state carries over).

    With ``telemetry``: those frames as episode ``episode`` of the stream ``"handover"`` (phase
    ``handover``, the seed in the index entry), numbered as the ``"eval"`` episode they precede,
    so that with it every frame the evaluation's loop ran is on disk."""
    if handover > 0:
        from ..control.integrator import IntegratorController

        if telemetry is None:
            loop.run(IntegratorController(gain), handover, metrics=False)
            return
        telemetry.begin_episode(episode, "handover", handover, loop.t, stream="handover")
        loop.run(IntegratorController(gain), handover, tap=telemetry.tap)  # with the true metrics, for the record
        telemetry.end_episode(complete=True, seed=None if seed is None else int(seed))


def _run_after_handover(
    plant,
    controller,
    k: int,
    leak: float,
    seed: int,
    frames: int,
    gain: float,
    handover: int,
    device=None,
    recorder=None,
    metrics: bool = True,
    telemetry=None,
    episode: int = 0,
    phase: str = "eval",
    policy_version: int = -1,
):
    """``controller`` for ``frames`` frames on a loop reset with ``seed`` and first closed by the
    integrator of ``gain`` for ``handover`` frames (not scored; ``recorder`` sees only the
    ``frames`` after it).  With ``telemetry``: the scored frames as episode ``episode`` of the
    stream ``"eval"`` (phase ``phase``, the seed in the index entry), the hand-over before them
    as the same episode of the stream ``"handover"``."""
    from ..loop import ControlLoop

    loop = ControlLoop(plant, k=k, leak=leak, device=device)
    loop.reset(seed)
    _close_with_integrator(loop, gain, handover, telemetry, episode, seed)
    if telemetry is None:
        return loop.run(controller, frames, recorder=recorder, metrics=metrics)
    telemetry.begin_episode(episode, phase, frames, loop.t, policy_version=policy_version, stream="eval")
    res = loop.run(controller, frames, recorder=recorder, metrics=metrics, tap=telemetry.tap)
    telemetry.end_episode(complete=True, seed=int(seed), handover=int(handover))
    return res


def _run_training(
    cfg,
    plant,
    checkpoint: Path,
    n_modes: int,
    gain: float,
    seed: int,
    frames: int,
    handover: int = 0,
    reference: float | None = None,
):
    """PO4AO continuing to learn from ``checkpoint`` on ``plant`` (no warm-up); per-frame ‖o‖² and residual.

    ``reference``: the divergence guard's level (the integrator's mean ‖o‖² on the same seed);
    the agent's guards (divergence guard, path supervisor) run as in the job."""
    import copy

    from ..agent import PO4AOAgent

    pc = copy.deepcopy(cfg.po4ao)
    T = pc.rl.episode_length
    pc.rl.episodes = math.ceil(frames / T)
    obs_sq, res_nm = [], []

    def hook(t, o):
        obs_sq.append(float(torch.sum(o * o)))
        if callable(getattr(plant, "metrics", None)):
            m = plant.metrics()
            if "residual_rms_nm" in m:
                res_nm.append(float(m["residual_rms_nm"][0]))

    agent = PO4AOAgent(pc, plant, n_modes, gain, seed=seed, frame_hooks=[hook], guard_reference=reference)
    agent.reset()
    agent.load_checkpoint(checkpoint, resume=False)
    _close_with_integrator(agent.loop, gain, handover)  # not recorded: the agent's buffers start after it
    start = agent.loop.t
    agent.run()
    o = torch.tensor(obs_sq[:frames])
    r = torch.tensor(res_nm[:frames]) if len(res_nm) >= frames else None
    trips = {}
    for name, g in (("guard", agent.guard), ("path_guard", getattr(agent.path_guard, "guard", None))):
        if g is not None:
            g.sync()
            trips[f"{name}_trip_frames"] = [t - start for t in g.trips if t > start]
            if name == "guard":
                trips["guard_trip_reasons"] = [g.reasons.get(t, "") for t in g.trips if t > start]
    return o, r, trips


def guarded_policy(pc, policy, gain: float, reference: float, path_state: dict | None = None):
    """The frozen ``policy`` behind the job's guards: ``(controller, frame_hook, guards)``.

    The divergence guard (``realtime.guard``: the integrator of ``gain`` takes over; level
    ``reference``, the integrator's mean ‖o‖² on the same system) and, for a policy with a
    fitted linear path, the path supervisor from the run's checkpoint (``path_state``: the
    CNN-only fallback and its level, :mod:`po4ao.agent.path_guard`).  ``guards`` maps
    ``"guard"`` / ``"path_guard"`` to the :class:`~po4ao.agent.safety.DivergenceGuard` in use.
    """
    from ..agent.inference import PolicyController
    from ..agent.path_guard import PathSupervisor
    from ..agent.safety import DivergenceGuard, GuardedController
    from ..agent.timing import chain_hooks
    from ..control.integrator import IntegratorController

    rt, dev = pc.realtime, pc.device.inference
    ctrl = PolicyController(policy, dev)
    guards = {}
    if path_state and "flat" in path_state and not path_state.get("path_off") and rt.path_guard_factor > 0:
        sup = PathSupervisor(ctrl, rt.path_guard_factor, rt.path_guard_frames, settle=rt.guard_settle)
        sup.load_state_dict(path_state)
        sup.refresh(ctrl.flat, ctrl.version)  # a trained fallback: as trained as the policy evaluated
        sup.guard.rearm()  # judged afresh on the new system
        ctrl, guards["path_guard"] = sup.wrap(ctrl), sup.guard
    if rt.guard and math.isfinite(reference) and reference > 0:
        g = DivergenceGuard(
            reference,
            rt.guard_factor,
            rt.guard_frames,
            device=dev,
            fast_factor=rt.guard_fast_factor,
            fast_frames=rt.guard_fast_frames,
            settle=rt.guard_settle,
            min_gain=rt.guard_min_gain,
            min_gain_frames=rt.guard_min_gain_frames,
        )
        ctrl, guards["guard"] = GuardedController(ctrl, IntegratorController(gain), g), g
    hooks = [guards[k].frame_hook for k in ("guard", "path_guard") if k in guards]
    return ctrl, (chain_hooks(*hooks) if hooks else None), guards


def evaluate_frozen_policy(
    cfg,
    policy,
    make,
    seeds,
    frames: int,
    block: int,
    gain: float,
    handover: int = 0,
    path_state: dict | None = None,
    telemetry=None,
    policy_version: int = -1,
) -> list[dict]:
    """Frozen ``policy`` vs the integrator of ``gain`` on each seed; ``make()`` builds a fresh plant.

    ``handover`` frames of the integrator close the loop before the scored ``frames`` (module
    docstring); 0 starts both controllers from a flat DM.  The policy runs behind the job's
    guards (:func:`guarded_policy`), their level the integrator's on the same seed; a row
    says where they tripped (``guard_trip_frames``, ``path_guard_trip_frames``: scored frames).
    ``telemetry`` (:class:`po4ao.telemetry.Telemetry`) records the scored frames of both, stream
    ``"eval"``: episodes ``2 i`` (phase ``"eval-integrator"``) and ``2 i + 1`` (phase ``"eval"``,
    ``policy_version``) for seed ``i``.
    """
    from ..control.integrator import IntegratorController
    from ..loop import ControlLoop, settle_frames

    pc = cfg.po4ao
    handover = _check_handover(handover)
    rows = []
    for i, seed in enumerate(seeds):
        dev, leak = pc.device.inference, pc.integrator.leak
        ri = _run_after_handover(
            make(),
            IntegratorController(gain),
            1,
            leak,
            seed,
            frames,
            gain,
            handover,
            dev,
            telemetry=telemetry,
            episode=2 * i,
            phase="eval-integrator",
        )
        level = float(ri.obs_sq[settle_frames(frames) :, 0].double().mean())
        ctrl, hook, guards = guarded_policy(pc, policy, gain, level, path_state)
        loop = ControlLoop(make(), k=pc.mdp.n_history, leak=leak, device=dev)
        loop.reset(seed)
        _close_with_integrator(loop, gain, handover, telemetry, 2 * i + 1, seed)
        start = loop.t
        if telemetry is None:
            rp = loop.run(ctrl, frames, frame_hook=hook)
        else:
            telemetry.begin_episode(2 * i + 1, "eval", frames, loop.t, policy_version=policy_version, stream="eval")
            rp = loop.run(ctrl, frames, frame_hook=hook, tap=telemetry.tap)
            telemetry.end_episode(complete=True, seed=int(seed), handover=int(handover))
        row = _compare(seed, ri.obs_sq[:, 0], rp.obs_sq[:, 0], ri.residual_rms_nm, rp.residual_rms_nm, block)
        row["handover"] = handover
        for name, g in guards.items():
            g.sync()
            row[f"{name}_trip_frames"] = [t - start for t in g.trips]
            if name == "guard":  # which rule: "slow", "fast", "gain floor" (the CPU's guard knows)
                row["guard_trip_reasons"] = [g.reasons.get(t, "") for t in g.trips]
        rows.append(row)
    return rows


def _check_handover(handover) -> int:
    if isinstance(handover, bool) or not isinstance(handover, int) or handover < 0:
        raise ValueError(f"handover must be an integer number of frames >= 0, got {handover!r}")
    return handover


def _compare(seed, o_int, o_po, r_int, r_po, block) -> dict:
    bi, bp = block_means(o_int, block), block_means(o_po, block)
    out = {
        "seed": int(seed),
        "frames": int(o_int.shape[0]),
        "block": block,
        "integrator_residual": float(o_int.double().mean()),
        "po4ao_residual": float(o_po.double().mean()),
        "integrator_blocks": bi,
        "po4ao_blocks": bp,
        "block_ratios": [a / b if b > 0 else float("inf") for a, b in zip(bi, bp)],
    }
    out["ratio"] = out["integrator_residual"] / out["po4ao_residual"] if out["po4ao_residual"] > 0 else float("inf")
    out["min_block_ratio"] = min(out["block_ratios"]) if out["block_ratios"] else None
    if r_int is not None and r_po is not None:
        ri = r_int.reshape(-1)[: o_int.shape[0]].double()
        rp = r_po.reshape(-1)[: o_po.shape[0]].double()
        out["integrator_residual_rms_nm"] = float(ri.pow(2).mean().sqrt())
        out["po4ao_residual_rms_nm"] = float(rp.pow(2).mean().sqrt())
        out["rms_ratio"] = (out["integrator_residual_rms_nm"] / out["po4ao_residual_rms_nm"]) ** 2
        # true residual RMS (nm) per block: comparable across calibrations, unlike ||o||^2
        out["integrator_rms_blocks"] = [v**0.5 for v in block_means(ri.pow(2), block)]
        out["po4ao_rms_blocks"] = [v**0.5 for v in block_means(rp.pow(2), block)]
    return out


def summarise_seeds(rows: list[dict]) -> dict:
    """Mean and spread (sample std) over seeds of the ratios."""

    def stats(key):
        v = [r[key] for r in rows if r.get(key) is not None and math.isfinite(r[key])]
        if not v:
            return None, None
        m = sum(v) / len(v)
        sd = math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
        return m, sd

    out = {}
    for key in ("ratio", "rms_ratio", "min_block_ratio"):
        m, sd = stats(key)
        out[f"{key}_mean"], out[f"{key}_std"] = m, sd
    return out


def evaluate(
    run_dir: str | Path,
    seeds,
    frames: int = 10000,
    block: int = 500,
    train: bool = False,
    log=None,
    handover: int = 0,
    misregistration: float = 0.0,
    plant=None,
    guard: list[str] | tuple = (),
) -> dict:
    """Evaluate a run directory's final policy on ``seeds`` (see the module docstring).

    ``guard``: ``realtime.KEY=VALUE`` overrides of the guards' settings (the keys
    ``realtime.guard*`` and ``realtime.path_guard*``) for this evaluation only, e.g.
    ``["realtime.guard_min_gain=1.1"]``; recorded in the result (``guard_overrides``).

    ``misregistration`` shifts the DM along x by this fraction of the actuator pitch after the
    plant's (centred) calibration, for the integrator and the policy alike: a DM that drifted
    after calibration, tuning and training.

    The result is written to a new file of the run directory named by what was evaluated
    (:func:`result_name`: mode, frames, seeds, hand-over, shift), numbered ``-2``, ``-3``, ...
    where that name is taken, so no evaluation overwrites another's; ``out["result_file"]``
    is its path.  The run directory's lock is held for the evaluation: a run still training
    in it, or another evaluation, is a :class:`po4ao.runs.RunDirError` naming the holder.

    ``plant``: a plant object (batch 1) to evaluate on instead of the one the run's
    config.toml describes; required for a run made with ``po4ao.run(plant)``, whose plant
    only Python can rebuild (``po4ao.evaluate(run_dir, seeds, plant=plant)``).
    """
    from .rundir import open_run

    log = log or (lambda m: None)
    handover = _check_handover(handover)
    rd, cfg = open_run(run_dir)
    guard = list(guard or ())
    if guard:
        cfg = _with_guard(cfg, guard)
    rd.lock("po4ao evaluate")
    try:
        out = _evaluate_locked(rd, cfg, run_dir, seeds, frames, block, train, log, handover, misregistration, plant)
        return {**out, "guard_overrides": guard} if guard else out
    finally:
        rd.unlock()


def _with_guard(cfg, overrides: list[str]):
    """``cfg`` with the guard overrides applied to ``cfg.po4ao`` (only ``realtime.guard*`` and ``realtime.path_guard*``)."""
    import dataclasses

    from ..config import ConfigError, apply_overrides

    for item in overrides:
        key = item.split("=", 1)[0].strip()
        if "=" not in item or not key.startswith(("realtime.guard", "realtime.path_guard")):
            raise ConfigError(
                key or item, f"--guard {item!r}: expected realtime.guard*=VALUE or realtime.path_guard*=VALUE"
            )
    po = apply_overrides(cfg.po4ao, overrides)
    po.realtime.validate("realtime")
    return dataclasses.replace(cfg, po4ao=po)


def result_name(mode: str, seeds, frames: int, handover: int = 0, shift: float = 0.0) -> str:
    """The stem of an evaluation's result file: ``evaluate-frozen-seeds1000-1001-10000f[-handover500][-shift0.4]``."""
    seeds = [int(s) for s in seeds]
    if len(seeds) <= 6:
        which = "-".join(map(str, seeds))
    else:  # a long list: its first and last, and how many
        which = f"{seeds[0]}..{seeds[-1]}x{len(seeds)}"
    return (
        f"evaluate-{mode}-seeds{which}-{int(frames)}f"
        + (f"-handover{int(handover)}" if handover else "")
        + (f"-shift{shift:g}" if shift else "")
    )


def _new_result_path(directory: Path, stem: str) -> Path:
    """``stem.json`` in ``directory``, or ``stem-2.json``, ``stem-3.json``, ... where it is taken."""
    p, n = directory / f"{stem}.json", 1
    while p.exists():
        n += 1
        p = directory / f"{stem}-{n}.json"
    return p


def _evaluate_locked(rd, cfg, run_dir, seeds, frames, block, train, log, handover, misregistration, plant) -> dict:
    from ..backends import make_plant, parse_backend_args
    from ..config import ConfigError
    from ..loop import settle_frames
    from ..runs import CheckpointError, atomic_write_text, json_safe, load_checkpoint_file

    if block > frames:  # one block of every scored frame, not zero blocks
        log(f"block {block} > frames {frames}: one block of {frames} frames")
        block = frames
    from .export import policy_from_run
    from .plant_factory import PYTHON_PLANT_HINT

    if plant is None and cfg.run.backend == "python":
        raise ConfigError(
            "run.backend",
            f"'python' in {rd.config_path}: {rd.path} was run on a plant object in "
            f"Python (po4ao.run(plant)), which po4ao evaluate cannot rebuild: "
            f"{PYTHON_PLANT_HINT}",
        )
    if plant is not None and getattr(plant, "batch", 1) != 1:
        raise ValueError(f"plant.batch is {plant.batch}: the evaluation controls one system (batch 1)")
    seeds = [int(s) for s in seeds]
    if cfg.run.seed in seeds:
        log(f"warning: seed {cfg.run.seed} is the training seed, not a held-out one")
    gain = cfg.po4ao.integrator.gain
    if gain <= 0:
        raise CheckpointError(f"{rd.config_path}: no resolved integrator gain (the run stopped before its gain scan)")

    shift = float(misregistration)
    if not math.isfinite(shift) or abs(shift) > 2:
        raise ValueError(f"misregistration must be a fraction of the actuator pitch within ±2, got {misregistration!r}")

    def make():
        p = (
            plant
            if plant is not None
            else make_plant(
                cfg.scenario,
                cfg.run.backend,
                batch=1,
                device=cfg.po4ao.device.inference,
                bench=cfg.run.bench or None,
                options=parse_backend_args(cfg.run.backend_args, "run.backend_args"),
            )
        )
        if shift:
            if not callable(getattr(p, "set_misregistration", None)):
                what = f"plant {type(p).__name__}" if plant is not None else f"the {cfg.run.backend!r} backend"
                raise ValueError(f"misregistration: {what} cannot move its DM")
            p.set_misregistration(shift, 0.0, 0.0)
        return p

    if train:
        n_modes = cfg.run.n_modes or cfg.scenario.control.n_modes  # a plant object's or plugin's, as the run recorded
        rows = []
        for seed in seeds:
            from ..control.integrator import IntegratorController

            ri = _run_after_handover(
                make(), IntegratorController(gain), 1, cfg.po4ao.integrator.leak, seed, frames, gain, handover
            )
            level = float(ri.obs_sq[settle_frames(frames) :, 0].double().mean())
            o, r, trips = _run_training(
                cfg, make(), rd.checkpoint_path, n_modes, gain, seed, frames, handover=handover, reference=level
            )
            rows.append(_compare(seed, ri.obs_sq[:, 0], o, ri.residual_rms_nm, r, block))
            rows[-1].update(trips)
            rows[-1]["handover"] = handover
            log(
                f"seed {seed} (still learning): ratio {rows[-1]['ratio']:.3g}, min block {rows[-1]['min_block_ratio']:.3g}"
            )
    else:
        policy, _ = policy_from_run(run_dir)
        path_state = (load_checkpoint_file(rd.checkpoint_path).get("realtime") or {}).get("path_guard")
        rows = []
        for seed in seeds:
            rows += evaluate_frozen_policy(
                cfg, policy, make, [seed], frames, block, gain, handover=handover, path_state=path_state
            )
            log(f"seed {seed} (frozen): ratio {rows[-1]['ratio']:.3g}, min block {rows[-1]['min_block_ratio']:.3g}")
    out = {
        "run_dir": str(rd.path),
        "mode": "train" if train else "frozen",
        "seeds": seeds,
        "frames": frames,
        "block": block,
        "handover": handover,
        "misregistration_pitch": shift,
        "integrator_gain": gain,
        "training_seed": cfg.run.seed,
        "per_seed": rows,
        **summarise_seeds(rows),
    }
    import json

    path = _new_result_path(rd.path, result_name(out["mode"], seeds, frames, handover, shift))
    out["result_file"] = str(path)
    atomic_write_text(path, json.dumps(json_safe(out), indent=1))
    return out
