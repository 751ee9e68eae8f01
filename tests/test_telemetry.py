"""Frame-level telemetry (issue 29): the tap and writer, the main job's recording, resume, disk bound, export."""

import json
import os
import time

import numpy as np
import pytest
import torch

from po4ao.agent.timing import LatencyRecorder
from po4ao.config import ConfigError
from po4ao.control.integrator import IntegratorController
from po4ao.jobs.main import RunConfig, RunSpec, run_job
from po4ao.learning.config import get_preset
from po4ao.loop import ControlLoop
from po4ao.sim import AOSystem, get_scenario
from po4ao.telemetry import Telemetry, TelemetryConfig, TelemetryReader

pytest.importorskip("zarr")

T = 60


def _cfg(episodes=2, warmup=2, **po):
    over = [
        f"rl.episodes={episodes}",
        f"rl.warmup_episodes={warmup}",
        f"replay.warmup_buffer_episodes={warmup}",
        f"rl.episode_length={T}",
        "integrator.gain=0.75",
        "telemetry.enabled=true",
        "telemetry.chunk_frames=16",
    ]
    over += [f"{k}={v}" for k, v in po.items()]
    return RunConfig(
        run=RunSpec(scenario="tiny", seed=0, checkpoint_every=1),
        po4ao=get_preset("tiny", over),
        scenario=get_scenario("tiny", ["loop.extra_delay_frames=1"]),
    )


def _rows(d):
    return [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("tel") / "run"
    cfg = _cfg()
    cfg.run.heldout_frames, cfg.run.heldout_seeds = 50, [7]
    run_job(cfg, d, progress=False, log=lambda m: None)
    return d


class _Recorder:
    """What the loop saw, frame by frame (a replay buffer's view)."""

    records_command = True

    def __init__(self):
        self.o, self.a, self.v = [], [], []

    def append(self, a, o, v):
        self.a.append(a.clone())
        self.o.append(o.clone())
        self.v.append(v.clone())

    def arrays(self):
        return [torch.stack(x).numpy() for x in (self.o, self.a, self.v)]


def _loop():
    p = AOSystem(get_scenario("tiny"), batch=1)
    loop = ControlLoop(p, leak=0.99)
    loop.reset(0)
    return loop, IntegratorController(0.5)


def _bytes_on_disk(root):
    """Bytes under ``root``, tolerating files and folders the writer removes during the walk."""
    total = 0
    for d, _, files in os.walk(root):  # os.walk skips a folder that vanished (onerror=None)
        for f in files:
            try:
                total += os.stat(os.path.join(d, f)).st_size
            except FileNotFoundError:
                pass
    return total


def _episodes(tel, loop, ctl, n, frames=100, split=(), **run):
    """``n`` episodes of ``frames``, each in runs cut at ``split`` (an episode spanning several loop runs)."""
    for ep in range(n):
        tel.begin_episode(ep, "integrator", frames, loop.t)
        cuts = [0, *split, frames]
        for a, b in zip(cuts[:-1], cuts[1:]):
            loop.run(ctl, b - a, tap=tel.tap, **run)
        tel.end_episode()


# ----------------------------------------------------------------------------- the main job
def test_tiny_run_records_every_frame_of_every_episode(tiny_run):
    r = TelemetryReader(tiny_run)
    main = r.episodes(stream="main")
    rows = _rows(tiny_run)
    # warm-up included: every episode of metrics.jsonl, every frame
    assert [e["episode"] for e in main] == [row["episode"] for row in rows] == [0, 1, 2, 3]
    assert [e["phase"] for e in main] == ["warmup", "warmup", "po4ao", "po4ao"]
    assert all(e["frames"] == T and e["complete"] for e in main)
    assert [e["first_frame"] for e in main] == [0, T, 2 * T, 3 * T]
    assert main[0]["policy_version"] is None and main[2]["policy_version"] >= 1
    # equal to what the loop saw: the per-episode mean of ‖o‖² is the metrics row's, to float32 rounding
    for e, row in zip(main, rows):
        sq = r.read(e, "obs_sq")[:, 0].astype(np.float64)
        assert sq.mean() == pytest.approx(row["mean_obs_sq"], rel=1e-6)
        obs = r.read(e, "obs").astype(np.float64)
        np.testing.assert_allclose((obs**2).sum((1, 2, 3)), sq, rtol=1e-5)
        assert np.isfinite(r.read(e, "residual_rms_nm")).all()
        assert (np.diff(r.read(e, "t_ns")) > 0).all()
        assert set(r.read(e, "policy_version")) == {-1 if e["policy_version"] is None else e["policy_version"]}
    # the integrator reference, one episode per T frames, against integrator.json
    ref = json.loads((tiny_run / "integrator.json").read_text())
    refs = r.episodes(stream="reference")
    assert [e["episode"] for e in refs] == list(range(4)) and all(e["phase"] == "integrator" for e in refs)
    for e, m in zip(refs, ref["mean_obs_sq"]):
        assert r.read(e, "obs_sq")[:, 0].astype(np.float64).mean() == pytest.approx(m, rel=1e-6)
    # the held-out evaluation: the integrator and the frozen final policy on seed 7
    ev = r.episodes(stream="eval")
    assert [(e["episode"], e["phase"], e["frames"], e["seed"]) for e in ev] == [
        (0, "eval-integrator", 50, 7),
        (1, "eval", 50, 7),
    ]
    # the last round's policy (trained after the last episode ran)
    assert ev[0]["policy_version"] is None and ev[1]["policy_version"] >= main[-1]["policy_version"]
    meta = r.meta
    assert meta["n_act"] == 8 and meta["batch"] == 1 and meta["frame_s"] == pytest.approx(1 / 500)
    assert meta["delay_frames"] == 2 and meta["integrator_gain"] == 0.75
    mask = np.array(meta["mask"])
    assert mask.shape == (8, 8) and set(np.unique(mask)) == {0, 1}
    basis = r.array(meta["basis"].removesuffix(".npy"))
    assert basis.shape == (int(mask.sum()), meta["n_modes"])


def test_the_evaluations_handover_frames_are_recorded_before_its_scored_frames(tiny_run, tmp_path):
    # po4ao evaluate's integrator hand-over (frames the loop runs before the scored ones): the stream
    # "handover", numbered as the eval episode it precedes; with it no frame of the evaluation's loops is missing
    from po4ao.jobs.evaluate import evaluate_frozen_policy
    from po4ao.jobs.export import policy_from_run

    cfg = _cfg()
    policy, _ = policy_from_run(tiny_run)
    make = lambda: AOSystem(get_scenario("tiny", ["loop.extra_delay_frames=1"]), batch=1)  # noqa: E731
    tel = Telemetry(tmp_path, TelemetryConfig(enabled=True, chunk_frames=16), 1, make().grid.n_act, clock="lockstep")
    try:
        rows = evaluate_frozen_policy(cfg, policy, make, [7, 8], 40, 20, 0.75, handover=25, telemetry=tel)
    finally:
        tel.close()
    assert [r["handover"] for r in rows] == [25, 25]
    # recording changes nothing the evaluation measures
    plain = evaluate_frozen_policy(cfg, policy, make, [7, 8], 40, 20, 0.75, handover=25)
    assert [(r["ratio"], r["po4ao_residual_rms_nm"]) for r in rows] == [
        (r["ratio"], r["po4ao_residual_rms_nm"]) for r in plain
    ]
    r = TelemetryReader(tmp_path)
    ev, ho = r.episodes(stream="eval"), r.episodes(stream="handover")
    assert [(e["episode"], e["seed"], e["frames"]) for e in ev] == [(0, 7, 40), (1, 7, 40), (2, 8, 40), (3, 8, 40)]
    assert [(e["episode"], e["phase"], e["seed"], e["frames"]) for e in ho] == [
        (i, "handover", s, 25) for i, s in enumerate([7, 7, 8, 8])
    ]
    for h, e in zip(ho, ev):
        assert h["complete"] and h["first_frame"] + h["frames"] == e["first_frame"]
        assert np.isfinite(r.read(h, "residual_rms_nm")).all()
        assert set(r.read(h, "policy_version")) == {-1}  # the integrator's frames


def test_aot_export_round_trips_through_aotpy(tiny_run, tmp_path):
    aotpy = pytest.importorskip("aotpy")
    from po4ao.telemetry.export import export, gather, select_episodes

    d = export(tiny_run, "aot", tmp_path / "t.fits", phase="po4ao")
    assert d["episodes"] == 2 and d["frames"] == 2 * T
    s = aotpy.AOSystem.read_from_file(tmp_path / "t.fits")
    r = TelemetryReader(tiny_run)
    g = gather(r, select_episodes(r, phase="po4ao"))
    mask = np.array(r.meta["mask"], bool)
    loop = s.loops[0]
    np.testing.assert_array_equal(loop.commands.data, g["command"][:, 0][:, mask])
    np.testing.assert_array_equal(s.wavefront_sensors[0].measurements.data[:, 0], g["obs"][:, 0][:, mask])
    np.testing.assert_array_equal(loop.residual_commands.data, g["action"][:, 0][:, mask])
    np.testing.assert_allclose(loop.time.timestamps, g["t_ns"] / 1e9, rtol=0, atol=1e-6)
    assert list(loop.time.frame_numbers) == list(range(2 * T, 4 * T))
    assert loop.framerate == pytest.approx(500) and loop.delay == 2
    assert loop.modes_to_commands.data.shape == (int(mask.sum()), r.meta["n_modes"])
    assert "reconstructed residual" in s.config
    assert {m.key for m in s.metadata} >= {"PO4AO_MEAS_LAG", "PO4AO_GAIN"}


def test_npz_and_fits_exports_and_the_cli(tiny_run, tmp_path, capsys):
    from astropy.io import fits

    from po4ao.cli import main

    assert (
        main(
            [
                "telemetry",
                "export",
                str(tiny_run),
                "--format",
                "npz",
                "--out",
                str(tmp_path / "t.npz"),
                "--episodes",
                "1:3",
                "--json",
            ]
        )
        == 0
    )
    z = np.load(tmp_path / "t.npz")
    assert list(np.unique(z["episode"])) == [1, 2] and z["obs"].shape == (2 * T, 1, 8, 8)
    assert json.loads(str(z["meta_json"]))["n_act"] == 8
    assert main(["telemetry", "export", str(tiny_run), "--format", "fits", "--out", str(tmp_path / "t.fits")]) == 0
    with fits.open(tmp_path / "t.fits") as h:
        np.testing.assert_array_equal(
            h["OBS_SQ"].data, TelemetryReader(tiny_run).tail("obs_sq", 4 * T, ["warmup", "po4ao"])
        )
        assert len(h["EPISODES"].data) == 4
    capsys.readouterr()
    assert main(["telemetry", "info", str(tiny_run), "--json"]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert info["episodes"] == 10 and info["frames"] == 8 * T + 100 and info["bytes"] > 0
    assert info["phases"]["main/warmup"]["episodes"] == 2
    # a selection without frames is bad input (exit 2), naming what the store has
    assert (
        main(["telemetry", "export", str(tiny_run), "--format", "npz", "--out", str(tmp_path / "x"), "--phase", "nope"])
        == 2
    )
    assert "warmup" in capsys.readouterr().err


def test_resumed_run_appends_continuously(tmp_path, monkeypatch):
    """A crash mid-episode loses no committed frame; the resumed run supersedes the cut episode and continues."""
    import po4ao.agent.agent as agent_mod

    real = agent_mod.chain_hooks
    crash_at = 3 * T + 30  # in episode 3 (the second PO4AO one), after its checkpoint of episode 3

    def chain(*hooks):
        h = real(*hooks)

        def hook(t, obs):
            if h is not None:
                h(t, obs)
            if t == crash_at:
                raise KeyboardInterrupt("test crash")

        return hook

    monkeypatch.setattr(agent_mod, "chain_hooks", chain)
    with pytest.raises(KeyboardInterrupt):
        run_job(_cfg(episodes=3), tmp_path / "r", progress=False, log=lambda m: None)
    r = TelemetryReader(tmp_path / "r")
    cut = r.episodes(stream="main")[-1]
    assert cut["episode"] == 3 and not cut["complete"] and cut["frames"] == 30  # every frame that ran
    monkeypatch.setattr(agent_mod, "chain_hooks", real)
    run_job(None, tmp_path / "r", resume=True, progress=False, log=lambda m: None)
    r.refresh()
    main = r.episodes(stream="main")
    assert [e["episode"] for e in main] == list(range(5))
    assert all(e["frames"] == T and e["complete"] for e in main)
    assert [e["first_frame"] for e in main] == [i * T for i in range(5)]
    assert [e["group"] for e in r.episodes(superseded=True) if e.get("superseded")] == [cut["group"]]
    for e, row in zip(main, _rows(tmp_path / "r")):
        assert r.read(e, "obs_sq")[:, 0].astype(np.float64).mean() == pytest.approx(row["mean_obs_sq"], rel=1e-6)
    t = np.concatenate([r.read(e, "t_ns") for e in main])
    assert (np.diff(t) > 0).all()


# ----------------------------------------------------------------------------- the tap and the writer
@pytest.mark.parametrize("writer", ["process", "thread"])
def test_tap_records_what_the_loop_saw_across_runs_with_stamps(tmp_path, writer):
    loop, ctl = _loop()
    rec, st = _Recorder(), LatencyRecorder(100)
    with Telemetry(
        tmp_path, TelemetryConfig(chunk_frames=32, writer=writer), 1, loop.grid.n_act, clock="lockstep"
    ) as tel:
        for ep in range(3):
            st.clear()
            tel.begin_episode(ep, "integrator", 100, loop.t)
            loop.run(ctl, 37, recorder=rec, stamper=st, tap=tel.tap)
            loop.run(ctl, 63, recorder=rec, stamper=st, tap=tel.tap)
            tel.end_episode()
    r = TelemetryReader(tmp_path)
    assert [e["frames"] for e in r.episodes()] == [100] * 3
    o, a, v = rec.arrays()
    for name, want in (("obs", o), ("action", a), ("command", v)):
        np.testing.assert_array_equal(np.concatenate([r.read(e, name) for e in r.episodes()]), want)
    lat = r.read(2, "latency_ns")
    np.testing.assert_array_equal(lat, st.ns[:100])
    assert (lat[:, 0] > 0).all()


@pytest.mark.parametrize("writer", ["process", "thread"])
def test_slow_writer_drops_chunks_and_never_blocks_the_loop(tmp_path, writer):
    loop, ctl = _loop()
    rec = _Recorder()
    cfg = TelemetryConfig(chunk_frames=10, ring_chunks=2, when_behind="drop", writer=writer)
    tel = Telemetry(tmp_path, cfg, 1, loop.grid.n_act, clock="lockstep", write_delay_s=0.05)
    tel.begin_episode(0, "integrator", 400, loop.t)
    loop.run(ctl, 400, recorder=rec, tap=tel.tap)  # 40 chunks; the writer takes 50 ms for each
    tel.end_episode()
    st = tel.close()
    assert st["telemetry_dropped_chunks"] > 10 and st["telemetry_waits"] == 0
    r = TelemetryReader(tmp_path)
    (e,) = r.episodes()
    assert e["frames"] == 400 and e["dropped_frames"] == st["telemetry_dropped_frames"] == 10 * e["dropped_chunks"]
    assert r.index["dropped_chunks"] == st["telemetry_dropped_chunks"]
    obs, want = r.read(e, "obs"), rec.arrays()[0]
    kept = np.isfinite(obs).all((1, 2, 3))
    assert kept.sum() == 400 - e["dropped_frames"]  # dropped rows read as NaN, the others as the loop saw them
    np.testing.assert_array_equal(obs[kept], want[kept])


def test_lockstep_plant_waits_for_the_writer_instead_of_dropping(tmp_path):
    loop, ctl = _loop()
    with Telemetry(
        tmp_path,
        TelemetryConfig(chunk_frames=10, ring_chunks=2),
        1,
        loop.grid.n_act,
        clock="lockstep",
        write_delay_s=0.01,
    ) as tel:
        _episodes(tel, loop, ctl, 1, 200)
    assert tel.stats()["telemetry_dropped_chunks"] == 0 and tel.stats()["telemetry_waits"] > 0
    assert TelemetryReader(tmp_path).episodes()[0]["frames"] == 200


def test_a_live_reader_sees_frames_within_flush_s(tmp_path):
    loop, ctl = _loop()
    tel = Telemetry(tmp_path, TelemetryConfig(chunk_frames=10_000, flush_s=0.05), 1, loop.grid.n_act)
    r = TelemetryReader(tmp_path)
    tel.begin_episode(0, "integrator", 300, loop.t)
    # ~0.2 s: a chunk of 10 000 frames would never fill, the flush hands parts of it over
    loop.run(ctl, 150, tap=tel.tap, frame_hook=lambda t, o: time.sleep(0.001))
    assert tel.tap.frames > 0
    for _ in range(40):  # the writer's commit cadence (flush_s), the episode still open
        time.sleep(0.05)
        r.refresh()
        if r.episodes() and r.episodes()[0]["frames"] == 150:
            break
    (e,) = r.episodes()
    assert not e["complete"] and e["frames"] == 150
    tel.close()
    r.refresh()
    assert r.episodes()[0]["frames"] == 150


def test_disk_bound_keeps_the_newest_episodes(tmp_path):
    loop, ctl = _loop()
    with Telemetry(
        tmp_path / "a", TelemetryConfig(keep_episodes=2, chunk_frames=25), 1, loop.grid.n_act, clock="lockstep"
    ) as tel:
        _episodes(tel, loop, ctl, 4, 50)
    r = TelemetryReader(tmp_path / "a")
    assert [e["episode"] for e in r.episodes()] == [2, 3]
    assert [e["episode"] for e in r.index["evicted"]] == [0, 1]
    assert sorted(p.name for p in (tmp_path / "a" / "telemetry").glob("ep*")) == ["ep000002", "ep000003"]

    # max_gb: bytes stay below the bound plus one episode; the episode being written is never evicted
    probe = tmp_path / "probe"
    with Telemetry(probe, TelemetryConfig(chunk_frames=25), 1, loop.grid.n_act, clock="lockstep") as tel:
        _episodes(tel, loop, ctl, 1, 50)
    one = TelemetryReader(probe).episodes()[0]["bytes"]
    bound = 2.5 * one
    with Telemetry(
        tmp_path / "b", TelemetryConfig(max_gb=bound / 1e9, chunk_frames=25), 1, loop.grid.n_act, clock="lockstep"
    ) as tel:
        for ep in range(5):
            _episodes(tel, loop, ctl, 1, 50)  # (numbered 0 each time: superseded, then evicted)
            # measured while the writer may still be evicting (a group can vanish mid-walk), then after it caught up
            assert _bytes_on_disk(tmp_path / "b" / "telemetry") <= bound + 2 * one
            tel.sync()
            assert _bytes_on_disk(tmp_path / "b" / "telemetry") <= bound + one
    r = TelemetryReader(tmp_path / "b")
    eps = r.episodes(superseded=True)
    assert 1 <= len(eps) <= 3 and len(r.index["evicted"]) == 5 - len(eps)
    assert not eps[-1].get("superseded")  # the newest is kept
    with Telemetry(
        tmp_path / "c", TelemetryConfig(max_gb=1e-9, chunk_frames=25), 1, loop.grid.n_act, clock="lockstep"
    ) as tel:
        _episodes(tel, loop, ctl, 2, 50)
    assert [e["episode"] for e in TelemetryReader(tmp_path / "c").episodes()] == [1]  # over the bound alone: kept


def test_keep_episodes_counts_each_stream_on_its_own(tmp_path):
    """A bridge after every main episode must not halve the main episodes a ring of N keeps."""
    loop, ctl = _loop()
    with Telemetry(tmp_path, TelemetryConfig(keep_episodes=2, chunk_frames=25), 1, loop.grid.n_act) as tel:
        for ep in range(4):
            for stream in ("main", "bridge"):
                tel.begin_episode(ep, "po4ao" if stream == "main" else "bridge", 30, loop.t, stream=stream)
                loop.run(ctl, 30, tap=tel.tap)
                tel.end_episode()
    r = TelemetryReader(tmp_path)
    assert [e["episode"] for e in r.episodes(stream="main")] == [2, 3]
    assert [e["episode"] for e in r.episodes(stream="bridge")] == [2, 3]
    assert len(r.index["evicted"]) == 4


def test_decimate_keeps_the_scalars_of_the_other_episodes(tmp_path):
    loop, ctl = _loop()
    with Telemetry(tmp_path, TelemetryConfig(decimate=2, chunk_frames=30), 1, loop.grid.n_act, clock="lockstep") as tel:
        _episodes(tel, loop, ctl, 3, split=(40,))
    r = TelemetryReader(tmp_path)
    full, dec = r.episodes()[0], r.episodes()[1]
    assert "obs" in full["fields"] and "obs" not in dec["fields"] and dec["decimated"]
    assert {"obs_sq", "t_ns", "residual_rms_nm"} <= set(dec["fields"])
    assert r.read(dec, "obs_sq").shape == (100, 1)
    with Telemetry(
        tmp_path / "f", TelemetryConfig(fields=["obs_sq", "t_ns"], writer="thread"), 1, loop.grid.n_act
    ) as tel:
        _episodes(tel, loop, ctl, 1, 50)
    (e,) = TelemetryReader(tmp_path / "f").episodes()
    assert e["fields"] == ["obs_sq", "t_ns"] and e["frames"] == 50


@pytest.mark.parametrize(
    "key,value",
    [
        ("max_gb", "-1"),
        ("chunk_frames", "0"),
        ("decimate", "0"),
        ("flush_s", "0"),
        ("keep_episodes", "-2"),
        ("when_behind", '"later"'),
        ("fields", '["obs", "nope"]'),
        ("ring_chunks", "1"),
        ("writer", '"fork"'),
    ],
)
def test_bad_telemetry_config_names_the_key(key, value):
    with pytest.raises(ConfigError, match=rf"telemetry\.{key}"):
        get_preset("tiny", [f"telemetry.{key}={value}"])


def test_cli_telemetry_flag_turns_it_on():
    from po4ao.cli import build_parser
    from po4ao.cli.run import build_run_config

    args = build_parser().parse_args(["run", "--preset", "tiny", "--scenario", "tiny", "--telemetry"])
    assert build_run_config(args).po4ao.telemetry.enabled
    args = build_parser().parse_args(["run", "--preset", "tiny", "--scenario", "tiny"])
    assert not build_run_config(args).po4ao.telemetry.enabled


class _FreeRunningPlant:
    """The embedded simulator declared free-running (a bench's clock): the tap must drop, never wait."""

    clock = "free"

    def __init__(self):
        self.sim = AOSystem(get_scenario("tiny", ["loop.extra_delay_frames=1"]), batch=1)
        self.grid, self.batch, self.total_delay = self.sim.grid, 1, 2

    def reset(self, seed=0):
        return self.sim.reset(seed)

    def step(self, command):
        return self.sim.step(command)

    def metrics(self):
        return self.sim.metrics()


def _run_free(out, warmup: int, **over):
    """``po4ao.run`` on :class:`_FreeRunningPlant` with telemetry: ``warmup`` + 1 episodes of ``T`` frames."""
    import po4ao

    return po4ao.run(
        _FreeRunningPlant(),
        preset="tiny",
        out=out,
        progress=False,
        log=lambda m: None,
        heldout_frames=0,
        validate=False,
        **{
            "rl.episodes": 1,
            "rl.warmup_episodes": warmup,
            "replay.warmup_buffer_episodes": warmup,
            "rl.episode_length": T,
            "telemetry.enabled": True,
            **over,
        },
    )


def test_a_user_plant_on_its_own_clock_is_recorded_through_po4ao_run(tmp_path):
    s = _run_free(tmp_path / "r", warmup=2, **{"integrator.gain": 0.75})
    r = TelemetryReader(tmp_path / "r")
    assert r.meta["when_behind"] == "drop" and r.meta["clock"] == "free" and r.meta["plant"]
    main = r.episodes(stream="main")
    assert [e["phase"] for e in main] == ["warmup", "warmup", "po4ao"] and s["episodes"] == 3
    for e, row in zip(main, _rows(tmp_path / "r")):
        assert e["frames"] == T
        if not e.get("dropped_frames"):
            assert r.read(e, "obs_sq")[:, 0].astype(np.float64).mean() == pytest.approx(row["mean_obs_sq"], rel=1e-6)
    # the integrator's frames before the first episode (from the end of the integrator reference), between
    # episodes (the bridge keeping the loop closed while po4ao trains) and after the last one (the hold until the
    # job ends) are the "bridge" stream: with them every frame of PO4AO's loop is there
    bridges = r.episodes(stream="bridge")
    assert [b["label"] for b in bridges] == ["before training"] + ["training"] * 3 + ["end of training"]
    assert [b["episode"] for b in bridges] == [-1, 0, 1, 2, 3]
    seq = sorted(main + bridges, key=lambda e: e["first_frame"])
    assert [e.get("stream") for e in seq] == ["bridge"] + ["main", "bridge"] * 3 + ["bridge"]
    assert seq[0]["first_frame"] == 0  # the agent's loop starts with the hold
    for a, b in zip(seq, seq[1:]):
        assert b["first_frame"] == a["first_frame"] + a.get("frames_run", a["frames"]), (a, b)
    for b in bridges:
        assert b["phase"] == "bridge" and b["complete"] and b["policy_version"] is None
        assert b["frames"] == b["frames_run"] >= 3  # at least k + 1 + delay frames (a fresh history)
        if not b.get("dropped_frames"):
            assert np.isfinite(r.read(b, "obs_sq")).all() and (r.read(b, "policy_version") == -1).all()


def test_a_bench_gain_scan_and_the_hold_after_it_are_recorded(tmp_path):
    """On a free-running plant the scan runs one gain at a time: each gain is an episode of ``gain_scan``,
    the integrator holding the loop until the reference is bridge episode -2, the scanned gain in the meta."""
    _run_free(tmp_path / "r", warmup=1, **{"integrator.gain": 0.0, "integrator.scan_frames": 50})
    scan = json.loads((tmp_path / "r" / "gain_scan.json").read_text())
    r = TelemetryReader(tmp_path / "r")
    eps = r.episodes(stream="gain_scan")
    assert sorted(e["gain"] for e in eps) == scan["gains"]  # the coarse grid and the refinements, each once
    assert [e["episode"] for e in eps] == list(range(len(eps))) and len(eps) >= 19
    assert r.meta["integrator_gain"] == scan["best_gain"]
    for e in eps:
        assert e["phase"] == "gain scan" and e["complete"] and e["frames"] == 50 and e["seed"] == 0
        assert e["first_frame"] == 0  # each gain starts from a flat DM, its own loop
    # the recorded frames are what the scan scored (mean ||o||^2 after its 20 % settling)
    from po4ao.loop import settle_frames

    for e in eps:
        v = scan["residual_var"][scan["gains"].index(e["gain"])]
        if v is not None and not e.get("dropped_frames"):
            assert r.read(e, "obs_sq")[settle_frames(50) :, 0].astype(np.float64).mean() == pytest.approx(v, rel=1e-5)
    hold = [b for b in r.episodes(stream="bridge") if b["label"] == "after gain scan"]
    assert len(hold) == 1 and hold[0]["episode"] == -2 and hold[0]["complete"] and hold[0]["frames_run"] > 0


def test_the_gain_scan_records_without_changing_a_score(tmp_path):
    from po4ao.jobs.gain_scan import gain_scan

    plant = _FreeRunningPlant()
    plain = gain_scan(lambda b: plant, gains=(0.3, 0.6), frames=30, seed=3, refine=False)
    with Telemetry(tmp_path, TelemetryConfig(chunk_frames=16), 1, plant.grid.n_act, clock="lockstep") as tel:
        rec = gain_scan(lambda b: plant, gains=(0.3, 0.6), frames=30, seed=3, refine=False, telemetry=lambda p: tel)
    assert rec.residual_var == plain.residual_var and rec.best_gain == plain.best_gain
    eps = TelemetryReader(tmp_path).episodes(stream="gain_scan")
    assert [(e["episode"], e["gain"], e["frames"]) for e in eps] == [(0, 0.3, 30), (1, 0.6, 30)]


def test_backend_rtc_is_recorded_the_same_way(tmp_path, capsys):
    """``po4ao run --backend rtc --telemetry`` against the emulator in its own process: the same store."""
    from po4ao.cli import main
    from po4ao.rtc.emulator import EmulatorProcess

    with EmulatorProcess("tiny", seed=1, idle_timeout_s=300) as emu:
        rc = main(
            [
                "run",
                "--backend",
                "rtc",
                "--bench",
                str(emu.bench),
                "--scenario",
                "tiny",
                "--preset",
                "tiny",
                "--heldout-frames",
                "0",
                "--seed",
                "1",
                "--set",
                "integrator.gain=0.4",
                "--set",
                "rl.episodes=1",
                "--out",
                str(tmp_path / "run"),
                "--telemetry",
            ]
        )
        assert rc == 0, emu.log_text()[-2000:]
    r = TelemetryReader(tmp_path / "run")
    # the emulator's bench file says lockstep or free; the tap waits only on a lockstep one
    assert r.meta["backend"] == "rtc" and r.meta["when_behind"] == {"free": "drop", "lockstep": "wait"}[r.meta["clock"]]
    rows = _rows(tmp_path / "run")
    main_eps = r.episodes(stream="main")
    assert [e["episode"] for e in main_eps] == [row["episode"] for row in rows]
    assert r.episodes(stream="reference")
    for e, row in zip(main_eps, rows):
        assert e["frames"] == row["frames_total"] // (row["episode"] + 1)
        if not e.get("dropped_frames"):
            assert r.read(e, "obs_sq")[:, 0].astype(np.float64).mean() == pytest.approx(row["mean_obs_sq"], rel=1e-6)
            assert np.isfinite(r.read(e, "residual_rms_nm")).all()  # the bench's metrics stream


def test_guard_column_follows_the_guard_frame_by_frame(tmp_path):
    from types import SimpleNamespace

    loop, ctl = _loop()
    guard = SimpleNamespace(tripped=False)

    def trip(t, obs):  # after frame t; the action of frame t (0-based row t) is the fallback's from then on
        if t == 50:
            guard.tripped = True

    with Telemetry(tmp_path, TelemetryConfig(chunk_frames=16, writer="thread"), 1, loop.grid.n_act) as tel:
        tel.begin_episode(4, "po4ao", 100, loop.t, policy_version=7, guard=guard)
        loop.run(ctl, 100, tap=tel.tap, frame_hook=trip)
        tel.end_episode()
    r = TelemetryReader(tmp_path)
    g = r.read(4, "guard")
    assert g[:50].sum() == 0 and g[50:].all()
    assert set(r.read(4, "policy_version")) == {7} and r.episodes()[0]["policy_version"] == 7


def test_a_killed_run_keeps_what_it_handed_to_the_writer(tmp_path):
    """The run's process dies without closing (os._exit): the writer process writes what it was sent and commits."""
    import subprocess
    import sys
    from pathlib import Path

    src = Path(__file__).resolve().parents[1] / "src"
    script = f"""
import os, sys
sys.path.insert(0, {str(src)!r})
from po4ao.control.integrator import IntegratorController
from po4ao.loop import ControlLoop
from po4ao.sim import AOSystem, get_scenario
from po4ao.telemetry import Telemetry, TelemetryConfig
loop = ControlLoop(AOSystem(get_scenario("tiny"), batch=1), leak=0.99)
loop.reset(0)
tel = Telemetry({str(tmp_path)!r}, TelemetryConfig(chunk_frames=20), 1, loop.grid.n_act, clock="lockstep")
assert tel.sync()  # the writer is up (the main job waits for it too)
tel.begin_episode(0, "integrator", 200, loop.t)
loop.run(IntegratorController(0.5), 150, tap=tel.tap)  # the run's end hands over its last rows
os._exit(3)  # no close, no finally: a crash
"""
    rc = subprocess.run([sys.executable, "-c", script], timeout=120).returncode
    assert rc == 3
    r = TelemetryReader(tmp_path)
    for _ in range(100):  # the orphaned writer finishes on its own
        r.refresh()
        if r.episodes() and r.episodes()[0]["frames"] == 150:
            break
        time.sleep(0.1)
    (e,) = r.episodes()
    assert e["frames"] == 150 and not e["complete"]
    assert np.isfinite(r.read(e, "obs")).all()
