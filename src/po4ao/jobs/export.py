"""``po4ao export-onnx``: the trained policy (modal filter included) as a self-describing ONNX model.

The model's ``metadata_props`` (:func:`onnx_metadata`) carry everything an RTC written in
C/C++ needs to close the loop around it without po4ao's source: the state layout, ``k``,
the integrator (leak, clip), the valid-actuator mask, units, input/output names and shapes,
and a sidecar ``.npz`` with the mask, the controlled modes and the modal projector
(docs/rtc.md, "Closing the loop with the exported policy").
"""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

from ..learning.models import Policy
from ..runs import CheckpointError, load_checkpoint_file
from .rundir import open_run

__all__ = ["policy_from_run", "export_onnx", "onnx_metadata", "METADATA_FORMAT"]

METADATA_FORMAT = "1"
"""Version of the ``po4ao.*`` metadata keys (raised when a key changes meaning)."""


def policy_from_run(run_dir: str | Path) -> tuple[Policy, dict]:
    """Rebuild the run's policy from ``config.toml`` and ``checkpoint["trainer"]["policy"]``.

    The valid-actuator mask, the image-space modal projector and the input scales are
    buffers of the state dict, so no plant is needed.
    """
    rd, cfg = open_run(run_dir)
    ck = load_checkpoint_file(rd.checkpoint_path)
    try:
        sd = ck["trainer"]["policy"]
    except (KeyError, TypeError):
        raise CheckpointError(f"{rd.checkpoint_path}: no trainer policy in the checkpoint") from None
    nn_cfg, k = cfg.po4ao.nn, cfg.po4ao.mdp.n_history
    if not isinstance(sd, dict) or not isinstance(sd.get("mask"), torch.Tensor) or sd["mask"].ndim != 2:
        raise CheckpointError(
            f"{rd.checkpoint_path}: the trainer policy has no valid 'mask' entry (the valid-actuator "
            "mask, (n_act, n_act)); incomplete or from another program"
        )
    mask = sd["mask"] > 0.5
    n_valid = int(mask.sum())
    skip = 0.0 if "skip" in sd else None
    modes, gain, arx, lin = None, "mode_gain" in sd, "arx_weight" in sd, "lin_weight" in sd
    if gain or arx or lin:
        m = sd["mode_gain" if gain else "arx_weight" if arx else "lin_weight"].shape[-1]
        modes = torch.eye(n_valid, m)  # placeholder: the buffers come from the state dict
    pol = Policy(
        mask,
        k,
        torch.eye(n_valid),
        nn_cfg.filters,
        nn_cfg.policy_bound,
        skip,
        nn_cfg.leaky_slope,
        nn_cfg.policy_head,
        modes,
        mode_gain=gain,
        arx=arx,
        linear_path=lin,
        linear_path_command=lin and nn_cfg.linear_path_levels > 0,
        cnn_fallback=lin and any(n.startswith("cnn_fallback.") for n in sd),
    )
    if lin and "lin_fits" not in sd:  # a checkpoint of before the path supervisor: fits not counted
        sd = {**sd, "lin_fits": torch.tensor(float(bool(sd["lin_weight"].abs().max() > 0)))}
    try:
        pol.load_state_dict(sd)
    except RuntimeError as e:
        raise CheckpointError(f"{rd.checkpoint_path}: policy does not match config.toml ({e})") from None
    pol.eval().requires_grad_(False)
    info = {
        "n_history": k,
        "filters": nn_cfg.filters,
        "grid": list(mask.shape),
        "channels": 2 * k + 1,
        "episode": ck.get("episode"),
        "command_input": pol.lin_command,
    }
    return pol, info


def _plant_units(cfg, run_dir: Path) -> dict:
    """Stroke and frame rate of the run's plant: the bench file's for a bench, else the scenario's."""
    sc = cfg.scenario
    out = {
        "stroke_nm": float(sc.dm.stroke_nm),
        "frame_rate_hz": float(sc.loop.frame_rate_hz),
        "units_from": f"scenario {sc.name!r} (dm.stroke_nm, loop.frame_rate_hz)",
    }
    if cfg.run.bench:
        from ..rtc.bench import load_bench

        for path in (Path(cfg.run.bench), run_dir / cfg.run.bench):
            try:
                b = load_bench(path)
            except (OSError, ValueError):
                continue
            return {"stroke_nm": b.stroke_nm, "frame_rate_hz": b.frame_rate_hz, "units_from": f"bench file {path}"}
        out["units_from"] += f" (bench file {cfg.run.bench} not readable at export)"
    return out


def onnx_metadata(pol: Policy, info: dict, cfg, run_dir: str | Path, sidecar: str) -> dict[str, str]:
    """The ``metadata_props`` of the exported model: ``po4ao.*`` keys, every value a string.

    Parameters
    ----------
    pol : Policy
        The policy as exported.
    info : dict
        :func:`policy_from_run`'s description.
    cfg : po4ao.jobs.rundir.RunConfig
        The run's configuration.
    run_dir : str or Path
        The run directory (its name is the run id).
    sidecar : str
        File name of the sidecar ``.npz`` (relative to the model file).

    Returns
    -------
    dict of str to str
        Flat keys for a C/C++ reader (numbers in ``repr`` form, lists comma-separated,
        the mask as ``n_act * n_act`` characters ``'0'``/``'1'`` in row-major order) and
        ``po4ao.json``, all of them as one JSON object.
    """
    # the top-level package is loaded before any of its modules: read its version without an upward import
    version = getattr(sys.modules.get("po4ao"), "__version__", "unknown")
    k = int(info["n_history"])
    h, w = info["grid"]
    mask = pol.mask.detach().cpu().numpy() > 0.5
    channels = [f"o[t-{k - i}]" for i in range(k)] + ["o[t]"] + [f"a[t-{k - i}]" for i in range(k)]
    rd = Path(run_dir).resolve()
    modal = "mode_gain" if pol.mode_gain is not None else "projector"
    # a projector's rank is its trace (no SVD of an (n_act², n_act²) matrix)
    n_modes = round(float(pol.projector_img.double().trace())) if modal == "projector" else int(pol.mode_gain.numel())
    inputs = ["state"] + (["command"] if pol.lin_command else [])
    d = {
        "format": METADATA_FORMAT,
        "version": version,
        "run_id": rd.name,
        "run_dir": str(rd),
        "episode": info.get("episode"),
        "inputs": inputs,
        "outputs": ["action"],
        "dtype": "float32",
        "state_shape": ["batch", 2 * k + 1, h, w],
        "action_shape": ["batch", h, w],
        "command_shape": ["batch", h, w] if pol.lin_command else None,
        "k": k,
        "state_channels": channels,
        "state_layout": (
            f"state[:, c] for c = 0..{k}: observations o[t-{k}]..o[t], oldest first; c = {k + 1}.."
            f"{2 * k}: actions a[t-{k}]..a[t-1], oldest first (po4ao.control.state.StateLayout)"
        ),
        "state_reset": f"all channels 0, then o[0] in channel {k}; the command v = 0",
        "state_update": (
            f"after frame t: channels 0..{k - 1} <- 1..{k}, channel {k} <- o[t+1]; channels "
            f"{k + 1}..{2 * k - 1} <- {k + 2}..{2 * k}, channel {2 * k} <- a[t]"
        ),
        "integrator": "v[t] = clip(leak * v[t-1] + a[t], -command_clip, command_clip) * mask",
        "leak": float(cfg.po4ao.integrator.leak),
        "command_clip": 1.0,
        "integrator_gain": float(cfg.po4ao.integrator.gain),
        "action_bound": float(pol.bound),
        "action_head": pol.head_kind,
        "action": (
            f"a[t] = model(state[t]): the command increment, {pol.head_kind} bound "
            f"{pol.bound:g} per actuator before the modal filter (inside the model), zero outside the mask"
        ),
        "command_input": (
            "command = v[t-1], the DM command held when a[t] is computed (normalised units)"
            if pol.lin_command
            else None
        ),
        "units": (
            "normalised DM units: +-1 = full stroke, 1 unit = stroke_nm nm of optical path; observations, "
            "actions and commands alike"
        ),
        **_plant_units(cfg, rd),
        "observation": (
            "o[t]: the WFS measurement in DM space on the (n_act, n_act) actuator image, zero outside "
            "the mask; o is the command change that cancels the residual (pushing the DM by +d moves o "
            "by -d: po4ao.pipeline's sign convention)"
        ),
        "normalisation": (
            "inside the model: observation channels / obs_scale, action channels / act_scale; feed raw o and a"
        ),
        "obs_scale": float(pol.obs_scale),
        "act_scale": float(pol.act_scale),
        "mask_shape": [h, w],
        "n_valid": int(mask.sum()),
        "mask": "".join("1" if m else "0" for m in mask.ravel()),
        "modal_filter": (
            f"inside the model ({modal}): a[t] is already projected on the {n_modes} controlled "
            "modes; the modes and projector are in the sidecar for reference"
        ),
        "n_modes": n_modes,
        "sidecar": sidecar,
        "sidecar_arrays": "mask (n_act, n_act) bool; projector (n_valid, n_valid) float32 on valid-actuator "
        "vectors (row-major order); modes (n_valid, n_modes) float32 if the policy has them",
    }

    def text(v):
        return ",".join(str(x) for x in v) if isinstance(v, list) else repr(v) if isinstance(v, float) else str(v)

    out = {f"po4ao.{key}": text(v) for key, v in d.items() if v is not None}
    out["po4ao.json"] = json.dumps(d)
    return out


def _sidecar_arrays(pol: Policy) -> dict[str, np.ndarray]:
    mask = pol.mask.detach().cpu().numpy() > 0.5
    idx = np.flatnonzero(mask.ravel())
    arrays = {"mask": mask, "projector": pol.projector_img.detach().cpu().numpy()[np.ix_(idx, idx)]}
    for name in ("modes_img", "lin_out", "arx_out"):
        m = getattr(pol, name, None)
        if isinstance(m, torch.Tensor):
            arrays["modes"] = m.detach().cpu().numpy()[idx]
            break
    return arrays


def export_onnx(run_dir: str | Path, out: str | Path | None = None, opset: int = 17) -> tuple[Path, dict]:
    """Write the policy as ONNX: input ``state`` (batch, 2k+1, H, W) -> output ``action`` (batch, H, W).

    A policy whose linear path reads the DM command (``nn.linear_path_levels``) has a second
    input, ``command`` (batch, H, W): v_{t-1}, the command the RTC holds when it computes a_t.

    The model carries :func:`onnx_metadata` in its ``metadata_props`` (written with the
    ``onnx`` package, the ``onnx`` extra), and a sidecar ``<stem>.npz`` beside it holds the
    mask, the modal projector and the modes (``info["sidecar"]``).

    Raises
    ------
    RuntimeError
        The ``onnx`` package is not installed (``pip install 'po4ao[onnx]'``).
    """
    try:
        import onnx
    except ImportError as e:
        raise RuntimeError(
            "export-onnx writes the model's metadata with the onnx package: pip install 'po4ao[onnx]'"
        ) from e
    pol, info = policy_from_run(run_dir)
    _, cfg = open_run(run_dir)
    out = Path(out) if out is not None else Path(run_dir) / "policy.onnx"
    h, w = info["grid"]
    example = (torch.zeros((1, info["channels"], h, w)),)
    names, axes = ["state"], {"state": {0: "batch"}, "action": {0: "batch"}}
    if pol.lin_command:
        example += (torch.zeros((1, h, w)),)
        names.append("command")
        axes["command"] = {0: "batch"}
    kwargs = dict(input_names=names, output_names=["action"], opset_version=opset, dynamic_axes=axes)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter needs no onnxscript
        try:
            torch.onnx.export(pol, example, str(out), dynamo=False, **kwargs)
        except TypeError:  # torch without the dynamo switch
            torch.onnx.export(pol, example, str(out), **kwargs)
    sidecar = out.with_suffix(".npz")
    meta = onnx_metadata(pol, info, cfg, run_dir, sidecar.name)
    model = onnx.load(str(out))
    del model.metadata_props[:]
    for key, value in meta.items():
        model.metadata_props.add(key=key, value=value)
    model.doc_string = (
        "PO4AO policy a[t] = model(state[t]); loop and units in metadata_props po4ao.* "
        "(po4ao.json: all of them as JSON)"
    )
    onnx.save(model, str(out))
    np.savez(sidecar, **_sidecar_arrays(pol))
    info["path"] = str(out)
    info["sidecar"] = str(sidecar)
    info["metadata_keys"] = sorted(meta)
    return out, info
