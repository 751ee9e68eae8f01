"""GPU paths (issue 12 item 6): skipped without CUDA.

The CUDA-graph inference path, a GPU training step, the simulator on a GPU and the GPU
benchmark commands, each against the CPU where a reference exists.  ``scripts/gpu_check.sh``
runs these and the GPU benchmarks in one go on a machine with a GPU.

``PO4AO_GPU_TEST_DEVICE=cpu`` runs the same tests with the CPU as the "GPU" (the comparisons
then hold trivially, the CUDA graph is not captured): a check of the tests themselves on a
machine without one.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest
import torch

from po4ao.agent.inference import PolicyController
from po4ao.control.history import History
from po4ao.learning.config import get_preset
from po4ao.learning.models import Policy
from po4ao.learning.trainer import Trainer
from po4ao.sim import AOSystem, get_scenario

DEV = os.environ.get("PO4AO_GPU_TEST_DEVICE", "cuda")
CUDA = DEV.startswith("cuda")
pytestmark = pytest.mark.skipif(CUDA and not torch.cuda.is_available(), reason="needs CUDA")


def _policy(mask, k=4, filters=16, seed=0):
    n = int(mask.sum())
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(n, n, generator=g))
    pol = Policy(mask, k, q[:, : n // 2] @ q[:, : n // 2].T, filters, 0.2, 0.3)
    with torch.no_grad():
        for conv in (pol.conv1, pol.conv2, pol.conv3):
            conv.weight.normal_(0, 0.1, generator=g)
    pol.set_scales(0.05, 0.02)
    return pol


def _history(mask, k, device, seed=1, frames=6):
    h = History(1, mask.shape, k, device=device)
    g = torch.Generator().manual_seed(seed)
    obs = [torch.randn((1,) + tuple(mask.shape), generator=g) * 0.05 * mask for _ in range(frames)]
    h.reset(obs[0].to(device))
    for o in obs[1:]:
        h.push_action((0.3 * o).to(device))
        h.push_obs(o.to(device))
    return h


def test_cuda_graph_inference_matches_cpu_and_follows_weight_swaps(no_tf32):
    mask = torch.ones(8, 8)
    k = 4
    pol = _policy(mask, k)
    cpu = PolicyController(pol, "cpu", incremental=False)
    gpu = PolicyController(pol, DEV, cuda_graph=True, incremental=False)
    h_cpu, h_gpu = _history(mask, k, "cpu"), _history(mask, k, DEV)
    with torch.inference_mode():
        a_cpu = cpu.act(h_cpu).clone()
        a_gpu = gpu.act(h_gpu).clone()
    assert ("cudagraph" in gpu.backend) == CUDA
    assert torch.allclose(a_gpu.cpu(), a_cpu, rtol=1e-4, atol=1e-6)
    # a weight swap is copied in place into the captured graph's tensors: the replay follows it
    other = _policy(mask, k, seed=5)
    for c in (cpu, gpu):
        c.load(other.state_dict())
    with torch.inference_mode():
        b_cpu = cpu.act(h_cpu).clone()
        b_gpu = gpu.act(h_gpu).clone()
    assert not torch.allclose(b_cpu, a_cpu)
    assert torch.allclose(b_gpu.cpu(), b_cpu, rtol=1e-4, atol=1e-6)


@pytest.fixture
def no_tf32():
    """TF32 off for convolutions and products (float32 rounding only), restored afterwards."""
    conv, mm = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = conv, mm


def test_a_training_step_on_the_gpu_matches_the_cpu(no_tf32):
    """The rollout loss and its policy gradient on the device equal the CPU's (TF32 off: float32
    rounding only); a policy step then runs there with a finite loss."""
    mask = torch.ones(8, 8)
    mask[0, 0] = 0
    n = int(mask.sum())
    cfgs = {
        d: get_preset("quick", [f"device.training={d}", "mdp.n_history=4", "nn.filters=8", "training.batch_size=4"])
        for d in ("cpu", DEV)
    }
    trs = {d: Trainer(c, mask, torch.eye(n), skip_gain=0.3, seed=0) for d, c in cfgs.items()}
    g = torch.Generator().manual_seed(3)
    states = torch.randn(4, 9, 8, 8, generator=g) * 0.05 * mask
    out = {}
    for d, tr in trs.items():
        tr.set_scales(0.05, 0.02)
        with torch.no_grad():  # a policy whose CNN acts (its last layer starts at zero)
            tr.policy.conv3.weight.normal_(0, 0.05, generator=torch.Generator().manual_seed(1))
        params = [p for p in tr.policy.parameters() if p.requires_grad]
        loss = tr.rollout_loss(states.to(tr.device))
        grads = torch.autograd.grad(loss, params)
        out[d] = float(loss.detach()), torch.cat([x.detach().flatten().cpu() for x in grads])
    (l_cpu, g_cpu), (l_dev, g_dev) = out["cpu"], out[DEV]
    assert l_dev == pytest.approx(l_cpu, rel=1e-4)
    assert float((g_dev - g_cpu).norm()) <= 1e-3 * float(g_cpu.norm())
    tr = trs[DEV]
    assert math.isfinite(tr.policy_step(states))
    assert all(p.device.type == torch.device(DEV).type for p in tr.policy.parameters())


def test_the_guard_on_the_gpu_trips_where_the_cpus_does():
    """DivergenceGuard's device-side rules (no host synchronisation per frame) against its CPU ones:
    the fast rule and the min-gain rule, through a settle, a trip, a rearm and a second trip."""
    from po4ao.agent.safety import DivergenceGuard

    g = torch.Generator().manual_seed(3)
    vals = torch.cat([torch.full((30,), 9.0), 0.5 + 0.05 * torch.rand(300, generator=g), torch.full((150,), 0.97)])
    vals = torch.cat([vals, vals[30:], torch.full((20,), 40.0)])
    kw = dict(factor=10.0, frames=50, fast_factor=20.0, fast_frames=10, settle=30, min_gain=1.2, min_gain_frames=100)
    trips = []
    for dev in ("cpu", DEV):
        gd = DivergenceGuard(1.0, device=dev, **kw)
        for t, v in enumerate(vals.tolist(), 1):
            if t == 481:
                gd.sync()
                gd.rearm()
            gd.frame_hook(t, torch.full((1, 1), v**0.5, device=dev))
        gd.sync()
        trips.append(list(gd.trips))
    assert trips[0] == trips[1] and len(trips[0]) == 2, trips


def test_the_simulator_on_the_gpu_matches_the_cpu(no_tf32):
    sc = get_scenario("tiny", ["atmosphere.screens=periodic"])
    a, b = AOSystem(sc, kernel="torch"), AOSystem(sc, device=DEV, kernel="torch" if not CUDA else "auto")
    assert b.kernel == "torch"  # the compiled frame is for the CPU
    oa, ob = a.reset(0), b.reset(0)
    v = torch.zeros_like(oa)
    for _ in range(50):
        v = (v - 0.4 * oa / a.stroke) * a.command_mask
        oa, ob = a.step(v), b.step(v.to(DEV))
    assert float((oa - ob.cpu()).abs().max() / oa.abs().max()) < 1e-3


@pytest.mark.parametrize(
    "cmd",
    [
        ["bench", "latency", "--frames", "300", "--history", "4", "--no-integrator", "--train-steps", "1"],
        ["bench", "train", "--preset", "quick", "--steps", "2"],
    ],
)
def test_gpu_benchmark_commands_print_their_rows(cmd):
    p = subprocess.run(
        [sys.executable, "-m", "po4ao.cli", *cmd, "--device", DEV, "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["rows"]
    for r in out["rows"]:  # latency rows (paper Table 3-4) or training-step rows, timed on the device
        t = r.get("p50_us", r.get("policy_step_s"))
        assert t is not None and t > 0, r
        assert r.get("device", DEV) == DEV
