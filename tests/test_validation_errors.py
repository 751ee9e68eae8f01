"""One validation idiom (issue 27): the bench file and ``LinearSpec`` name the dotted key (and the file)."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from po4ao.config import ConfigError
from po4ao.geometry import circular_actuator_mask
from po4ao.jobs.linear import LinearSpec
from po4ao.rtc.bench import load_bench, write_bench
from po4ao.sim.scenarios import get_scenario


@pytest.fixture
def bench_file(tmp_path):
    mask = circular_actuator_mask(6)
    p = write_bench(tmp_path / "b.toml", residual="r", dm="d", mask=mask, spin_us=5.0, semaphore=3)
    assert load_bench(p).spin_us == 5.0
    return p, int(mask.sum())


@pytest.mark.parametrize(
    "old, new, key",
    [
        ("spin_us = 5.0", "spin_us = -1.0", "streams.spin_us"),
        ("spin_us = 5.0", "spin_us = nan", "streams.spin_us"),
        ("timeout_s = 1.0", "timeout_s = 0.0", "streams.timeout_s"),
        ("semaphore = 3", "semaphore = 100", "streams.semaphore"),
        ('port = "isio"', 'port = "zmq"', "streams.port"),
        ("stroke_nm = 1.0", "stroke_nm = -1.0", "grid.stroke_nm"),
        ("pitch_m = 1.0", "pitch_m = 0", "grid.pitch_m"),
        ("[grid]\n", "[grid]\ndelay_frames = 0\n", "grid.delay_frames"),
        ('residual = "vector"', 'residual = "cube"', "format.residual"),
        ("sign = 1", "sign = 0", "format.sign"),
        ("[format]\n", "[format]\ndm_scale = 0.0\n", "format.dm_scale"),
        ("[format]\n", "[format]\nresidual_scale = -2.0\n", "format.residual_scale"),
        ("[format]\n", "[format]\nmax_abs_residual = -1.0\n", "format.max_abs_residual"),
        ("[streams]\n", "[streams]\nspin = 1.0\n", "streams.spin"),
        ('dm = "d"\n', "", "streams.dm"),
    ],
)
def test_a_bad_bench_value_names_the_dotted_key_and_the_file(bench_file, old, new, key):
    p, _ = bench_file
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError) as e:
        load_bench(p)
    assert e.value.key == key, e.value
    assert str(p) in e.value.message and str(e.value).startswith(f"{key}: ")


def test_bench_arrays_name_their_key_and_the_bench_file(bench_file, tmp_path):
    p, n_valid = bench_file
    text = p.read_text()
    cases = []
    np.save(tmp_path / "square.npy", np.ones((3, 4), bool))
    cases.append(('mask = "b_mask.npy"', 'mask = "square.npy"', "grid.mask", "square"))
    (tmp_path / "junk.npy").write_bytes(b"not an array")
    cases.append(('mask = "b_mask.npy"', 'mask = "junk.npy"', "grid.mask", "cannot read"))
    np.save(tmp_path / "modes.npy", np.zeros((n_valid + 1, 2)))
    cases.append(('mask = "b_mask.npy"', 'mask = "b_mask.npy"\nmodes = "modes.npy"', "grid.modes", "n_valid"))
    np.save(tmp_path / "words.npy", np.array([["a", "b"]] * n_valid))
    cases.append(('mask = "b_mask.npy"', 'mask = "b_mask.npy"\nmodes = "words.npy"', "grid.modes", "numbers"))
    cases.append(('mask = "b_mask.npy"', 'mask = "b_mask.npy"\nmodes = "absent.npy"', "grid.modes", "not found"))
    for old, new, key, what in cases:
        p.write_text(text.replace(old, new))
        with pytest.raises(ConfigError) as e:
            load_bench(p)
        assert e.value.key == key and what in e.value.message and f"(bench file {p})" in e.value.message, e.value


def test_a_bench_file_that_is_not_utf8_toml_is_a_config_error(bench_file):
    p, _ = bench_file
    p.write_bytes(b'[streams]\nresidual = "\xff"\n')
    with pytest.raises(ConfigError, match="UTF-8") as e:
        load_bench(p)
    assert str(p) in str(e.value)
    p.write_text("[streams\n")
    with pytest.raises(ConfigError, match="TOML") as e:
        load_bench(p)
    assert str(p) in str(e.value)


def test_linear_spec_validates_under_a_key():
    assert list(inspect.signature(LinearSpec.validate).parameters) == ["self", "key"]
    assert inspect.signature(LinearSpec.validate).parameters["key"].default is inspect.Parameter.empty
    sc = get_scenario("tiny")
    LinearSpec(sc).validate("linear")  # the defaults are consistent
    for kwargs, field in (
        ({"history": 0}, "history"),
        ({"frames": 2.5}, "frames"),
        ({"train_seeds": (1, 1)}, "train_seeds"),
        ({"eval_seed": 5}, "tune_seed"),
        ({"train_seeds": (0, 1), "eval_seed": 0}, "eval_seed"),
        ({"train_frames": 7}, "train_frames"),
        ({"delay": 0}, "delay"),
        ({"leak": 0.0}, "leak"),
        ({"local_radius": -1}, "local_radius"),
        ({"refit_frames": 10}, "refit_frames"),
        ({"mimo": False}, "mimo"),
        ({"noise_sigma": -0.1}, "noise_sigma"),
        ({"misregistration": (3.0,)}, "misregistration"),
    ):
        with pytest.raises(ConfigError) as e:
            LinearSpec(sc, **kwargs).validate("linear")
        assert e.value.key == f"linear.{field}", (kwargs, e.value)
        with pytest.raises(ConfigError) as e:
            LinearSpec(sc, **kwargs).validate("spec")
        assert e.value.key == f"spec.{field}"


@pytest.mark.parametrize(
    "argv, field",
    [
        (["--train-seeds", "0", "--eval-seed", "0"], "linear.eval_seed"),
        (["--tune-seed", "0"], "linear.tune_seed"),
        (["--train-seeds", "1", "1"], "linear.train_seeds"),
        (["--no-mimo"], "linear.mimo"),
        (["--refit-frames", "100"], "linear.refit_frames"),
    ],
)
def test_po4ao_linear_names_the_field_of_a_bad_flag(capsys, argv, field):
    from po4ao.cli import main

    assert main(["linear", "--scenario", "tiny", *argv]) == 2
    err = capsys.readouterr().err
    assert f"po4ao: configuration error: {field}: " in err, err
