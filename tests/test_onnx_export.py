"""The self-describing ONNX export (issue 26, item 9): a loop written only from the model's metadata and its
sidecar, run with onnxruntime, gives the same actions as the torch policy inside po4ao's own loop."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from po4ao.config import to_toml
from po4ao.jobs.main import RunConfig, RunSpec
from po4ao.learning.config import get_preset
from po4ao.learning.models import Policy
from po4ao.loop import ControlLoop
from po4ao.runs import RunDir
from po4ao.sim import AOSystem, get_scenario

onnx = pytest.importorskip("onnx")


def _tiny_run(path, overrides=()):
    """A run directory (config.toml + checkpoint.pt) whose policy has random weights: no training needed."""
    cfg = RunConfig(
        run=RunSpec(scenario="tiny", seed=0),
        po4ao=get_preset("quick", ["mdp.n_history=2", "nn.filters=8", "integrator.leak=0.97", *overrides]),
        scenario=get_scenario("tiny"),
    )
    rd = RunDir(path)
    rd.write_config(to_toml(cfg))
    grid = AOSystem(cfg.scenario).grid
    n_modes, nn_cfg = cfg.scenario.control.n_modes, cfg.po4ao.nn
    modal = nn_cfg.modal_gain or nn_cfg.linear_path
    pol = Policy(
        grid.mask,
        cfg.po4ao.mdp.n_history,
        grid.projector(n_modes),
        nn_cfg.filters,
        nn_cfg.policy_bound,
        0.3 if nn_cfg.policy_skip else None,
        nn_cfg.leaky_slope,
        nn_cfg.policy_head,
        grid.modes[:, :n_modes] if modal else None,
        mode_gain=nn_cfg.modal_gain,
        linear_path=nn_cfg.linear_path,
        linear_path_command=nn_cfg.linear_path_levels > 0,
    )
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, p in pol.named_parameters():  # the dense linear path sums (2k+2)·m inputs: smaller weights
            p.add_((0.3 if name != "lin_weight" else 0.3 / p.shape[0]) * torch.randn(p.shape, generator=gen))
    pol.set_scales(0.05, 0.02)
    rd.save_checkpoint({"trainer": {"policy": pol.state_dict()}, "episode": 3})
    return cfg


def _meta(path) -> dict[str, str]:
    return {p.key: p.value for p in onnx.load(str(path)).metadata_props}


class _PolicyActs:
    """po4ao's side: the torch policy as a controller of po4ao's ControlLoop, recording a_t."""

    def __init__(self, pol):
        self.pol, self.actions = pol, []

    def act(self, history):
        with torch.no_grad():
            a = self.pol(history.state(), history.command) if self.pol.lin_command else self.pol(history.state())
        self.actions.append(a[0].clone())
        return a


def _metadata_loop(model_path, meta, sidecar, plant, frames, seed):
    """The RTC's side, from the metadata alone (numpy + onnxruntime): what docs/rtc.md shows."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    k = int(meta["po4ao.k"])
    h, w = (int(x) for x in meta["po4ao.mask_shape"].split(","))
    mask = np.array([c == "1" for c in meta["po4ao.mask"]]).reshape(h, w)
    assert np.array_equal(mask, sidecar["mask"])
    leak, clip = float(meta["po4ao.leak"]), float(meta["po4ao.command_clip"])
    inputs = meta["po4ao.inputs"].split(",")
    state = np.zeros((1, 2 * k + 1, h, w), np.float32)
    v = np.zeros((1, h, w), np.float32)
    state[0, k] = plant.reset(seed)[0].numpy()
    actions = []
    for _ in range(frames):
        feed = {"state": state} if inputs == ["state"] else {"state": state, "command": v}
        a = sess.run([meta["po4ao.outputs"]], feed)[0]
        actions.append(a[0].copy())
        v = (np.clip(leak * v + a, -clip, clip) * mask).astype(np.float32)
        o = plant.step(torch.from_numpy(v.copy()))[0].numpy()
        state[0, :k] = state[0, 1 : k + 1]  # observations: drop o[t-k], o[t+1] into channel k
        state[0, k] = o
        state[0, k + 1 : 2 * k] = state[0, k + 2 :]  # actions: drop a[t-k], a[t] into channel 2k
        state[0, 2 * k] = a[0]
    return np.stack(actions)


@pytest.mark.parametrize(
    "overrides",
    [(), ("nn.linear_path=true", "nn.linear_path_fit_episodes=2", "nn.linear_path_levels=2")],
    ids=["cnn", "linear-path-with-command-input"],
)
def test_a_loop_written_from_the_metadata_equals_the_torch_policy(tmp_path, overrides):
    pytest.importorskip("onnxruntime")
    from po4ao.jobs.export import export_onnx, policy_from_run

    cfg = _tiny_run(tmp_path / "run", overrides)
    path, info = export_onnx(tmp_path / "run")
    meta = _meta(path)
    sidecar = np.load(tmp_path / "run" / meta["po4ao.sidecar"])
    frames = 12

    pol, _ = policy_from_run(tmp_path / "run")
    ref = _PolicyActs(pol)
    loop = ControlLoop(AOSystem(cfg.scenario), k=cfg.po4ao.mdp.n_history, leak=cfg.po4ao.integrator.leak)
    loop.reset(7)
    loop.run(ref, frames, metrics=False)
    expected = torch.stack(ref.actions).numpy()

    got = _metadata_loop(path, meta, sidecar, AOSystem(cfg.scenario), frames, seed=7)
    assert np.abs(expected).max() > 1e-3  # the policy acts
    np.testing.assert_allclose(got, expected, atol=2e-5, rtol=0)
    assert ("command" in meta["po4ao.inputs"]) == bool(overrides)


def test_the_metadata_has_everything_an_rtc_needs(tmp_path):
    from po4ao import __version__
    from po4ao.jobs.export import export_onnx

    cfg = _tiny_run(tmp_path / "run7")
    (tmp_path / "out").mkdir()
    path, info = export_onnx(tmp_path / "run7", tmp_path / "out" / "p.onnx")
    meta = _meta(path)
    d = json.loads(meta["po4ao.json"])
    grid = AOSystem(cfg.scenario).grid
    assert (meta["po4ao.version"], meta["po4ao.run_id"], meta["po4ao.episode"]) == (__version__, "run7", "3")
    assert meta["po4ao.k"] == "2" and d["k"] == 2
    assert meta["po4ao.state_channels"] == "o[t-2],o[t-1],o[t],a[t-2],a[t-1]"
    assert meta["po4ao.state_shape"] == "batch,5,8,8" and meta["po4ao.action_shape"] == "batch,8,8"
    assert (meta["po4ao.inputs"], meta["po4ao.outputs"], meta["po4ao.dtype"]) == ("state", "action", "float32")
    assert float(meta["po4ao.leak"]) == 0.97 and float(meta["po4ao.command_clip"]) == 1.0
    assert meta["po4ao.integrator"] == "v[t] = clip(leak * v[t-1] + a[t], -command_clip, command_clip) * mask"
    assert float(meta["po4ao.stroke_nm"]) == cfg.scenario.dm.stroke_nm and "+-1 = full stroke" in meta["po4ao.units"]
    assert float(meta["po4ao.frame_rate_hz"]) == cfg.scenario.loop.frame_rate_hz
    assert float(meta["po4ao.obs_scale"]) == pytest.approx(0.05) and float(meta["po4ao.act_scale"]) == pytest.approx(
        0.02
    )
    assert meta["po4ao.mask_shape"] == "8,8" and len(meta["po4ao.mask"]) == 64
    assert meta["po4ao.mask"] == "".join("1" if m else "0" for m in grid.mask.flatten().tolist())
    assert int(meta["po4ao.n_valid"]) == grid.n_valid and int(meta["po4ao.n_modes"]) == cfg.scenario.control.n_modes
    # the sidecar, named relative to the model file
    side = np.load(tmp_path / "out" / meta["po4ao.sidecar"])
    assert meta["po4ao.sidecar"] == "p.npz" and side["mask"].dtype == bool
    assert np.allclose(side["projector"], grid.projector(cfg.scenario.control.n_modes).numpy(), atol=1e-6)
    # every flat key is in the JSON too, every value a string
    assert {f"po4ao.{k}" for k, v in d.items() if v is not None} | {"po4ao.json"} == set(meta)
    assert info["sidecar"].endswith("p.npz") and "po4ao.mask" in info["metadata_keys"]


def test_export_onnx_cli_reports_the_sidecar(tmp_path, capsys):
    from po4ao.cli import main

    _tiny_run(tmp_path / "r")
    assert main(["export-onnx", str(tmp_path / "r"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["path"].endswith("policy.onnx") and out["sidecar"].endswith("policy.npz")
    assert _meta(out["path"])["po4ao.run_id"] == "r"
