"""How well PO4AO's dynamics model predicts each KL-mode group, against per-mode linear models (issue 11 diagnosis).

For a run directory: its final dynamics ensemble (``checkpoint.pt``) predicts ``o_{t+1}`` from
``(s_t, a_t)`` on the replay buffer's last ``--test-episodes`` episodes (closed-loop PO4AO data of
the final policies; the model trained on them for at most the last rounds).  Beside it, on the same
windows: persistence (``o_{t+1} = o_t``) and a per-mode linear ARX model, each KL coefficient
predicted from its own ``k + 1`` past observations and ``k + 1`` actions (ridge least squares fitted
on the buffer's other episodes).  Errors are projected on the KL modes (nm² of phase, mean square
per frame) and summed per mode group.  Prints a markdown table and one JSON line::

    python benchmarks/studies/dynamics_modes.py RUN_DIR [RUN_DIR ...] [--test-episodes 5]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402

import torch  # noqa: E402

GROUPS = ((0, 2), (2, 10), (10, 50), (50, 150), (150, 300))


def _coefficients(x: torch.Tensor, idx: torch.Tensor, pinv: torch.Tensor) -> torch.Tensor:
    """KL coefficients ``(..., m)`` of images ``(..., H, W)``."""
    return x.flatten(-2)[..., idx].double() @ pinv.T


def _windows(buf, slots, k: int):
    """All windows of the given slots: states, actions, next observations."""
    e = torch.repeat_interleave(torch.as_tensor(slots), buf.T - k)
    t = torch.arange(k, buf.T).repeat(len(slots))
    return buf.windows(e, t)


def run_one(run_dir: str, test_episodes: int, ridge: float, grid_cache: dict) -> dict:
    from po4ao.config import load_toml
    from po4ao.control.linear import modal_basis
    from po4ao.jobs.main import RunConfig
    from po4ao.learning.models import EnsembleDynamics
    from po4ao.learning.replay import EpisodeBuffer
    from po4ao.runs import load_checkpoint_file
    from po4ao.sim import AOSystem

    cfg = load_toml(RunConfig, os.path.join(run_dir, "config.toml"))
    ck = load_checkpoint_file(os.path.join(run_dir, "checkpoint.pt"))
    key = cfg.scenario.name
    if key not in grid_cache:
        plant = AOSystem(cfg.scenario)
        grid_cache[key] = (plant.grid, int(plant.n_modes))
    grid, n_modes = grid_cache[key]
    _, pinv = modal_basis(grid, n_modes)
    idx = torch.nonzero(grid.mask.reshape(-1)).reshape(-1)
    p, k = cfg.po4ao, cfg.po4ao.mdp.n_history
    dyn = EnsembleDynamics(grid.mask, k, p.nn.ensemble_size, p.nn.filters, p.nn.leaky_slope, p.nn.predict_delta)
    dyn.load_state_dict(ck["trainer"]["dynamics"])
    dyn.eval().requires_grad_(False)
    rb = ck["replay_buffer"]
    buf = EpisodeBuffer(rb["capacity"], rb["T"], tuple(rb["shape"]), rb["k"])
    buf.load_state_dict(rb)
    count = int(rb["count"])
    order = [(count - 1 - i) % buf.capacity for i in range(min(count, buf.capacity))]  # newest first
    test, train = order[:test_episodes], order[test_episodes:]

    # per-mode ARX fitted on the training episodes: features o_{t-k..t}, a_{t-k..t} of the same mode
    gram = torch.zeros(n_modes, 2 * k + 2, 2 * k + 2, dtype=torch.float64)
    cross = torch.zeros(n_modes, 2 * k + 2, dtype=torch.float64)
    for e in train:
        s, a, nxt = _windows(buf, [e], k)
        obs = s[:, : k + 1]  # o_{t-k} .. o_t (StateLayout: observations first)
        acts = torch.cat([s[:, k + 1 :], a.unsqueeze(1)], 1)  # a_{t-k} .. a_t
        f = torch.cat([_coefficients(obs, idx, pinv), _coefficients(acts, idx, pinv)], 1)  # (n, 2k+2, m)
        y = _coefficients(nxt, idx, pinv)  # (n, m)
        gram += torch.einsum("nfm,ngm->mfg", f, f)
        cross += torch.einsum("nfm,nm->mf", f, y)
    lam = ridge * gram.diagonal(dim1=1, dim2=2).mean(1)
    w = torch.linalg.solve(gram + lam[:, None, None] * torch.eye(2 * k + 2, dtype=torch.float64), cross)

    err = {
        "model": torch.zeros(n_modes, dtype=torch.float64),
        "persistence": torch.zeros(n_modes, dtype=torch.float64),
        "arx": torch.zeros(n_modes, dtype=torch.float64),
        "signal": torch.zeros(n_modes, dtype=torch.float64),
    }
    n = 0
    for e in test:
        s, a, nxt = _windows(buf, [e], k)
        pred = dyn(s, a).mean(1)
        y = _coefficients(nxt, idx, pinv)
        obs = s[:, : k + 1]
        acts = torch.cat([s[:, k + 1 :], a.unsqueeze(1)], 1)
        f = torch.cat([_coefficients(obs, idx, pinv), _coefficients(acts, idx, pinv)], 1)
        err["model"] += (_coefficients(pred, idx, pinv) - y).pow(2).sum(0)
        err["persistence"] += (_coefficients(s[:, k], idx, pinv) - y).pow(2).sum(0)
        err["arx"] += (torch.einsum("nfm,mf->nm", f, w) - y).pow(2).sum(0)
        err["signal"] += y.pow(2).sum(0)
        n += y.shape[0]
    per_mode = {kk: v / n for kk, v in err.items()}
    groups = [(g0, min(g1, n_modes)) for g0, g1 in GROUPS if g0 < n_modes] + [(0, n_modes)]
    rows = [{"modes": [g0, g1], **{kk: float(v[g0:g1].sum()) for kk, v in per_mode.items()}} for g0, g1 in groups]
    return {"run_dir": run_dir, "k": k, "test_windows": n, "train_episodes": len(train), "groups": rows}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--test-episodes", type=int, default=5)
    ap.add_argument("--ridge", type=float, default=1e-4, help="relative ridge of the ARX fit")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cache, out = {}, []
    for r in args.runs:
        res = run_one(r, args.test_episodes, args.ridge, cache)
        out.append(res)
        print(
            f"One-step prediction error of o_(t+1), `{r}` (k = {res['k']}; {res['test_windows']} windows of the "
            f"replay buffer's last {args.test_episodes} episodes; ARX fitted on the other "
            f"{res['train_episodes']}): mean square per frame in nm² of phase, per KL-mode group.\n"
        )
        print("| KL modes | o_(t+1) itself | persistence | per-mode ARX | dynamics ensemble | ensemble ÷ ARX |")
        print("|---|---|---|---|---|---|")
        for g in res["groups"]:
            a, b = g["modes"]
            print(
                f"| {a + 1}-{b} | {g['signal']:.0f} | {g['persistence']:.0f} | {g['arx']:.0f} | {g['model']:.0f} | "
                f"{g['model'] / g['arx']:.2f} |"
            )
        print()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
