"""``po4ao export-onnx``: the trained policy (modal filter included) as an ONNX model."""

from __future__ import annotations

import warnings
from pathlib import Path

import torch

from ..config import load_toml
from ..learning.models import Policy
from ..runs import CheckpointError, RunDir, load_checkpoint_file

__all__ = ["policy_from_run", "export_onnx"]


def policy_from_run(run_dir: str | Path) -> tuple[Policy, dict]:
    """Rebuild the run's policy from ``config.toml`` and ``checkpoint["trainer"]["policy"]``.

    The valid-actuator mask, the image-space modal projector and the input scales are
    buffers of the state dict, so no plant is needed.
    """
    from .main import RunConfig

    rd = RunDir(run_dir, create=False)
    if not rd.config_path.exists():
        raise CheckpointError(f"{rd.config_path}: no config.toml, {run_dir} is not a run directory")
    cfg = load_toml(RunConfig, rd.config_path)
    ck = load_checkpoint_file(rd.checkpoint_path)
    try:
        sd = ck["trainer"]["policy"]
    except (KeyError, TypeError):
        raise CheckpointError(f"{rd.checkpoint_path}: no trainer policy in the checkpoint") from None
    nn_cfg, k = cfg.po4ao.nn, cfg.po4ao.mdp.n_history
    if not isinstance(sd, dict) or not isinstance(sd.get("mask"), torch.Tensor) or sd["mask"].ndim != 2:
        raise CheckpointError(f"{rd.checkpoint_path}: the trainer policy has no valid 'mask' entry (the valid-actuator "
                              "mask, (n_act, n_act)); incomplete or from another program")
    mask = sd["mask"] > 0.5
    n_valid = int(mask.sum())
    skip = 0.0 if "skip" in sd else None
    modes, gain, arx, lin = None, "mode_gain" in sd, "arx_weight" in sd, "lin_weight" in sd
    if gain or arx or lin:
        m = sd["mode_gain" if gain else "arx_weight" if arx else "lin_weight"].shape[-1]
        modes = torch.eye(n_valid, m)  # placeholder: the buffers come from the state dict
    pol = Policy(mask, k, torch.eye(n_valid), nn_cfg.filters, nn_cfg.policy_bound, skip, nn_cfg.leaky_slope,
                 nn_cfg.policy_head, modes, mode_gain=gain, arx=arx, linear_path=lin,
                 linear_path_command=lin and nn_cfg.linear_path_levels > 0)
    try:
        pol.load_state_dict(sd)
    except RuntimeError as e:
        raise CheckpointError(f"{rd.checkpoint_path}: policy does not match config.toml ({e})") from None
    pol.eval().requires_grad_(False)
    info = {"n_history": k, "filters": nn_cfg.filters, "grid": list(mask.shape), "channels": 2 * k + 1,
            "episode": ck.get("episode"), "command_input": pol.lin_command}
    return pol, info


def export_onnx(run_dir: str | Path, out: str | Path | None = None, opset: int = 17) -> tuple[Path, dict]:
    """Write the policy as ONNX: input ``state`` (batch, 2k+1, H, W) -> output ``action`` (batch, H, W).

    A policy whose linear path reads the DM command (``nn.linear_path_levels``) has a second
    input, ``command`` (batch, H, W): v_{t-1}, the command the RTC holds when it computes a_t.
    """
    pol, info = policy_from_run(run_dir)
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
    info["path"] = str(out)
    return out, info
