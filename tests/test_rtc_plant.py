"""RTCPlant over ISIO streams: the bench file, formats and units, the emulator process, faults, selftest."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from po4ao.backends import make_plant
from po4ao.cli import main
from po4ao.config import ConfigError
from po4ao.geometry import circular_actuator_mask
from po4ao.rtc.bench import load_bench, write_bench
from po4ao.rtc.isio import IsioStream
from po4ao.rtc.plant import RTCPlant
from po4ao.rtc.stream import StreamMismatch, StreamNotFound, StreamTimeout
from po4ao.sim.scenarios import get_scenario

SRC = str(Path(__file__).resolve().parents[1] / "src")


@pytest.fixture
def shm(tmp_path, monkeypatch):
    d = tmp_path / "shm"
    d.mkdir()
    monkeypatch.setenv("MILK_SHM_DIR", str(d))
    return d


def _streams(shm, mask, res_fmt="vector", dm_fmt="vector", **bench_kw):
    nv, n = int(mask.sum()), mask.shape[0]
    res = IsioStream.create("res", (nv,) if res_fmt == "vector" else (n, n), np.float32, shm)
    dm = IsioStream.create("dm", (nv,) if dm_fmt == "vector" else (n, n), np.float32, shm)
    path = write_bench(
        shm.parent / "bench.toml",
        residual="res",
        dm="dm",
        mask=mask,
        directory=str(shm),
        residual_format=res_fmt,
        dm_format=dm_fmt,
        timeout_s=0.2,
        **bench_kw,
    )
    return res, dm, path


# ------------------------------------------------------------------------------------------ bench file
def test_bench_file_errors_name_the_key(tmp_path):
    mask = circular_actuator_mask(6)
    p = write_bench(tmp_path / "b.toml", residual="r", dm="d", mask=mask)
    b = load_bench(p)
    assert (b.residual, b.dm, b.n_valid, b.sign, b.commands, b.modes) == (
        "r",
        "d",
        int(mask.sum()),
        1,
        "absolute",
        None,
    )
    text = p.read_text()
    for bad, key in (
        (text.replace('residual = "r"\n', ""), "streams.residual"),
        (text.replace("sign = 1", "sign = 2"), "format.sign"),
        (text.replace('commands = "absolute"', 'commands = "relative"'), "format.commands"),
        (text + "\n[extra]\nx = 1\n", "extra"),
        (text.replace("[format]", "[format]\nsgn = 1"), "format.sgn"),
        (text.replace("b_mask.npy", "nope.npy"), "grid.mask"),
        # a wrong type names its key too (it was a bare ValueError from float())
        (text.replace("timeout_s = 1.0", 'timeout_s = "1 s"'), "streams.timeout_s"),
        (text.replace("sign = 1", 'sign = "+"'), "format.sign"),
        (text.replace("frame_rate_hz = 1000.0", "frame_rate_hz = 0.0"), "grid.frame_rate_hz"),
        (text.replace('clock = "free"', 'clock = "camera"'), "streams.clock"),
        (text.replace("[grid]", "[grid]\ndelay_frames = true"), "grid.delay_frames"),
    ):
        p.write_text(bad)
        with pytest.raises(ConfigError) as e:
            load_bench(p)
        assert e.value.key == key and str(p) in str(e.value)
    np.save(tmp_path / "modes.npy", np.zeros((3, 2)))
    p.write_text(
        text.replace("[format]", "[format]").replace('mask = "b_mask.npy"', 'mask = "b_mask.npy"\nmodes = "modes.npy"')
    )
    with pytest.raises(ConfigError, match=r"grid.modes.*n_valid=32"):
        load_bench(p)
    with pytest.raises(FileNotFoundError, match="bench file"):
        load_bench(tmp_path / "missing.toml")


def test_backend_rtc_needs_a_bench_file():
    with pytest.raises(ValueError, match="--bench"):
        make_plant(get_scenario("tiny"), "rtc")


def test_missing_or_mismatched_streams(shm):
    mask = circular_actuator_mask(6)
    path = write_bench(shm.parent / "bench.toml", residual="res", dm="dm", mask=mask, directory=str(shm))
    with pytest.raises(StreamNotFound, match=f"'res'.*{shm}"):
        RTCPlant(bench=path)
    IsioStream.create("res", (5,), np.float32, shm)
    with pytest.raises(StreamMismatch, match=r"'res'.*shape \(5,\) found, \(32,\) expected"):
        RTCPlant(bench=path)


# ------------------------------------------------------------------------------------------ formats
def test_step_writes_the_command_and_returns_the_next_residual(shm):
    mask = circular_actuator_mask(6)
    idx = np.flatnonzero(mask.ravel())
    res, dm, path = _streams(shm, mask)
    res.write(np.arange(32, dtype=np.float32))
    p = make_plant(get_scenario("tiny"), "rtc", bench=str(path))
    assert p.reproducible is False and p.batch == 1 and p.grid.n_valid == 32 and p.grid.modes is None
    o0 = p.reset(123)
    assert o0.shape == (1, 6, 6) and o0.dtype == torch.float32
    assert (
        np.array_equal(o0.numpy().reshape(-1)[idx], np.arange(32))
        and float(o0[0][~torch.from_numpy(mask)].abs().sum()) == 0
    )
    cmd = torch.zeros(1, 6, 6)
    cmd.view(-1)[idx] = torch.linspace(-0.5, 0.5, 32)
    p.write_command(cmd)
    res.write(np.full(32, 0.25, np.float32))  # the RTC's next frame, once the command is written
    o1 = p.read_observation()
    assert np.array_equal(dm.read()[0], cmd.view(-1)[idx].numpy()) and dm.cnt0 == 1
    assert torch.all(o1.view(-1)[idx] == 0.25)
    with pytest.raises(StreamTimeout, match=r"'res'.*went silent"):  # no new residual frame: the writer stopped
        p.step(cmd)
    p.close()


def test_a_frame_published_before_the_command_is_never_its_measurement(shm):
    """Issue 13: a bench that kept publishing while the loop paused (training, another plant on the same
    streams, a slow frame) must not hand the loop one of those frames as the response to its next command:
    that added one frame of delay depending on timing, and PO4AO through shared memory diverged."""
    import threading

    mask = circular_actuator_mask(6)
    res, dm, path = _streams(shm, mask)
    res.write(np.zeros(32, np.float32))
    p = RTCPlant(bench=str(path))
    p.reset(None)
    for v in (1.0, 2.0, 3.0):  # the bench ran on while po4ao was busy (or someone else drove it)
        res.write(np.full(32, v, np.float32))

    def bench():  # lockstep: the measurement of the command comes after it
        t0 = time.monotonic()
        while dm.cnt0 < 1 and time.monotonic() - t0 < 5:
            time.sleep(1e-4)
        res.write(np.full(32, 7.0, np.float32))

    th = threading.Thread(target=bench)
    th.start()
    o = p.step(torch.zeros(1, 6, 6))
    th.join()
    assert torch.all(o.view(-1)[np.flatnonzero(mask.ravel())] == 7.0)  # not 3.0, the frame written before it
    assert p.reader.stats.stale == 3 and p.reader.stats.dropped == 0 and p.describe()["stale"] == 3
    p.close()


def test_image_format_sign_scale_and_delta_commands(shm):
    mask = circular_actuator_mask(6)
    idx = np.flatnonzero(mask.ravel())
    res, dm, path = _streams(shm, mask, res_fmt="image", dm_fmt="image")
    text = path.read_text().replace("sign = 1", "sign = -1\nresidual_scale = 2.0\ndm_scale = 10.0")
    path.write_text(text.replace('commands = "absolute"', 'commands = "delta"'))
    img = np.ones((6, 6), np.float32)  # outside the mask too: must not leak into o
    res.write(img)
    p = RTCPlant(bench=path)
    o0 = p.reset(None)
    assert torch.all(o0.view(-1)[idx] == -2.0) and float(o0.view(-1)[np.setdiff1d(np.arange(36), idx)].abs().sum()) == 0
    cmd = torch.zeros(1, 6, 6)
    cmd.view(-1)[idx] = 0.1
    for k, expect in ((1, 1.0), (2, 0.0)):  # delta: the change of the command, times dm_scale
        p.write_command(cmd)
        res.write(img)
        p.read_observation()
        out = dm.read()[0].reshape(-1)
        assert np.allclose(out[idx], expect) and np.all(out[np.setdiff1d(np.arange(36), idx)] == 0)
    p.close()


def test_metrics_row_and_torn_frames_from_the_crc(shm):
    """The metrics stream describes a frame when its first column is that frame's cnt0; its CRC column
    catches a residual frame whose bytes are not the ones the bench sent (a torn or corrupted copy).
    The CRC is compared off the measurement-to-command path, but before any counter is read."""
    import zlib

    from po4ao.rtc.bench import METRIC_COLUMNS

    mask = circular_actuator_mask(6)
    idx = np.flatnonzero(mask.ravel())
    res, dm, _ = _streams(shm, mask)
    met = IsioStream.create("met", (len(METRIC_COLUMNS),), np.float64, shm)
    path = write_bench(
        shm.parent / "bench_m.toml",
        residual="res",
        dm="dm",
        metrics="met",
        mask=mask,
        directory=str(shm),
        timeout_s=0.2,
    )
    p = RTCPlant(bench=path)
    row = np.zeros(len(METRIC_COLUMNS))

    def publish(frame, crc=None, rms=0.0):  # as the emulator does: the row first, then the frame it describes
        row[0], row[1], row[3] = res.cnt0 + 1, rms, 0.5
        row[5] = zlib.crc32(frame) if crc is None else crc
        met.write(row)
        res.write(frame)

    publish(np.zeros(32, np.float32))
    p.reset(None)
    cmd = torch.zeros(1, 6, 6)
    seen = []
    for k in range(4):
        frame = np.full(32, k + 1, np.float32)
        p.write_command(cmd)
        publish(frame, crc=12345 if k == 2 else None, rms=10.0 * (k + 1))  # frame 3: bytes and CRC disagree
        o = p.read_observation()
        assert torch.all(o.view(-1)[idx] == k + 1) and p.metrics_row_current
        seen.append(p.metrics())
        assert p.stats.torn == (1 if k >= 2 else 0)  # counted as soon as the counters are read
    # each call gives tensors of its own (a caller may keep them), float32 (1,), per the contract
    assert [float(m["residual_rms_nm"][0]) for m in seen] == [10.0, 20.0, 30.0, 40.0]
    assert all(m["strehl"].shape == (1,) and m["strehl"].dtype == torch.float32 for m in seen)
    assert p.describe()["torn"] == 1
    # a row that is not the frame's (the bench fell behind with its metrics) is not current: no CRC check
    p.write_command(cmd)
    row[0] = 0
    met.write(row)
    res.write(np.full(32, 9.0, np.float32))
    p.read_observation()
    assert not p.metrics_row_current and p.stats.torn == 1
    p.close()


# ------------------------------------------------------------------------------------------ the emulator
def _start_emulator(shm, *extra, prefix="po4ao"):
    bench = shm.parent / f"{prefix}.toml"
    env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "po4ao.cli",
            "bench-emulator",
            "--scenario",
            "tiny",
            "--dir",
            str(shm),
            "--write-bench",
            str(bench),
            "--idle-timeout",
            "20",
            "--prefix",
            prefix,
            *extra,
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    t0 = time.monotonic()
    while True:
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() - t0 < 60, "emulator did not start"
        if bench.exists():
            try:
                with IsioStream.open(f"{prefix}_residual", shm) as s:
                    if s.cnt0 >= 1:
                        return proc, bench
            except (FileNotFoundError, RuntimeError):
                pass
        time.sleep(0.02)


def _stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_rtc_check_against_the_emulator_then_the_emulator_dies(shm, capsys):
    proc, bench = _start_emulator(shm)
    try:
        assert main(["rtc", "check", "--bench", str(bench), "--cycles", "8", "--json"]) == 0
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        rep = out["report"]
        assert rep["sign"] == 1 and rep["reproducible"] is False
        assert rep["delay_frames"] == get_scenario("tiny").loop.total_delay
        assert out["streams"]["dropped"] == 0 and out["streams"]["torn"] == 0
        assert set(rep["metric_keys"]) == {"residual_rms_nm", "open_loop_rms_nm", "strehl"}
        p = RTCPlant(bench=bench)
        p.bench.timeout_s = 0.3
        o = p.reset(None)
        o = p.step(torch.zeros_like(o))
        proc.kill()  # the bench dies mid-episode
        proc.wait()
        t0 = time.monotonic()
        with pytest.raises(StreamTimeout, match=r"'po4ao_residual'.*went silent.*no new frame for 0\.3"):
            p.step(torch.zeros_like(o))
        assert time.monotonic() - t0 < 3
        p.close()
    finally:
        _stop(proc)


def test_clocked_emulator_counts_late_frames_and_the_plant_counts_stale_ones(shm):
    proc, bench = _start_emulator(shm, "--hz", "400")
    try:
        p = RTCPlant(bench=bench)
        o = p.reset(None)
        for i in range(40):
            o = p.step(torch.zeros_like(o))
            time.sleep(0.006 if i % 2 else 0.0)  # slower than the 2.5 ms clock every other frame
        st = p.reader.stats
        # frames the clock published while the loop slept were written before its next command: passed over
        assert st.stale > 0 and st.out_of_order == 0
        assert p.metrics_row()["late_frames"] > 0  # the emulator's late frames (the DM kept the previous command)
        assert p.stats.torn == 0
        p.close()
    finally:
        _stop(proc)


def test_selftest_shared_memory_equals_in_process(capsys):
    rc = main(["rtc", "selftest", "--frames", "300", "--json"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0
    assert (out["frames"], out["lost"], out["torn"], out["out_of_order"], out["bit_identical"]) == (300, 0, 0, 0, True)
    assert out["residual_var_shm"] == out["residual_var_inprocess"]
    assert 0 < out["overhead_p50_us"] <= out["overhead_p99_us"]


@pytest.mark.slow
def test_selftest_10000_frames_image_format(capsys):
    assert main(["rtc", "selftest", "--frames", "10000", "--format", "image", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (out["lost"], out["torn"], out["out_of_order"], out["bit_identical"]) == (0, 0, 0, True)
