"""Scenario configuration: validation errors name the field; TOML round trip; preset physics."""

from __future__ import annotations

import dataclasses
import math

import pytest

from po4ao.config import ConfigError, apply_overrides, from_dict, load_toml, to_dict, to_toml
from po4ao.sim.scenarios import SCENARIOS, Scenario, effective_wind_speed, get_scenario


@pytest.mark.parametrize(
    "override,key",
    [
        ("loop.delay_frames=0", "loop.delay_frames"),
        ("loop.extra_delay_frames=-1", "loop.extra_delay_frames"),
        ("loop.frame_rate_hz=0", "loop.frame_rate_hz"),
        ("atmosphere.r0_m=-0.1", "atmosphere.r0_m"),
        ("atmosphere.cn2_fractions=[0.5, 0.2]", "atmosphere.cn2_fractions"),
        ("atmosphere.wind_speed_mps=[10.0]", "atmosphere.wind_speed_mps"),
        ("dm.coupling=1.5", "dm.coupling"),
        ("wfs.photons_per_frame=0", "wfs.photons_per_frame"),
        ("control.n_modes=0", "control.n_modes"),
        ("control.n_modes=5000", "control.n_modes"),
        ("telescope.obstruction=0.95", "telescope.obstruction"),
    ],
)
def test_invalid_values_name_the_field(override, key):
    with pytest.raises(ConfigError) as e:
        get_scenario("ghost-like", [override])
    assert e.value.key == key
    assert str(e.value).startswith(key)


def test_cn2_fractions_must_sum_to_one():
    with pytest.raises(ConfigError, match="sum to 1") as e:
        get_scenario("tiny", ["atmosphere.cn2_fractions=[0.6, 0.6]"])
    assert e.value.key == "atmosphere.cn2_fractions"
    # a valid re-weighting is accepted
    s = get_scenario("tiny", ["atmosphere.cn2_fractions=[0.4, 0.6]"])
    assert s.atmosphere.cn2_fractions == (0.4, 0.6)


@pytest.mark.parametrize(
    "override,key,msg",
    [
        ("loop.delay_frame=2", "loop.delay_frame", "unknown key"),
        ("loops.delay_frames=2", "loops", "unknown section"),
        ("loop.delay_frames=two", "loop.delay_frames", "expected an integer"),
        ("loop.delay_frames=1.5", "loop.delay_frames", "expected an integer"),
        ("wfs.noise=1", "wfs.noise", "true/false"),
        ('atmosphere.r0_m="big"', "atmosphere.r0_m", "expected a number"),
        ("atmosphere.wind_speed_mps=3.0", "atmosphere.wind_speed_mps", "expected a list"),
        ('wfs.kind="pyramid-xyz"', "wfs.kind", "must be one of"),
        ("loop.delay_frames", "loop.delay_frames", "section.key=value"),
    ],
)
def test_unknown_keys_and_wrong_types(override, key, msg):
    with pytest.raises(ConfigError, match=msg) as e:
        get_scenario("tiny", [override])
    assert e.value.key == key


def test_overrides_parse_toml_literals():
    s = get_scenario(
        "tiny", ["loop.delay_frames=3", "atmosphere.wind_scale=0.5", "wfs.noise=false", "loop.frame_rate_hz=1000"]
    )
    assert s.loop.delay_frames == 3 and isinstance(s.loop.delay_frames, int)
    assert s.atmosphere.wind_scale == 0.5 and s.wfs.noise is False
    assert s.loop.frame_rate_hz == 1000.0 and isinstance(s.loop.frame_rate_hz, float)
    assert s.loop.total_delay == 3
    # overrides return a copy: the preset is untouched
    assert get_scenario("tiny").loop.delay_frames == 1


def test_unknown_scenario_name():
    with pytest.raises(ConfigError, match="unknown scenario 'nope'") as e:
        get_scenario("nope")
    assert e.value.key == "scenario"
    assert "ghost-like" in str(e.value) and "tiny" in str(e.value)


def test_from_dict_rejects_unknown_nested_key():
    with pytest.raises(ConfigError) as e:
        from_dict(Scenario, {"dm": {"n_act": 12, "actuators": 3}})
    assert e.value.key == "dm.actuators"
    with pytest.raises(ConfigError) as e:
        from_dict(Scenario, {"dm": 12})
    assert e.value.key == "dm"
    with pytest.raises(ConfigError) as e:
        from_dict(Scenario, {"atmosphere": {"wind_dir_deg": [0.0, "north"]}})
    assert e.value.key == "atmosphere.wind_dir_deg[1]"


def test_non_finite_float_rejected():
    with pytest.raises(ConfigError, match="finite") as e:
        get_scenario("tiny", ["atmosphere.L0_m=inf"])
    assert e.value.key == "atmosphere.L0_m"


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_toml_round_trip(name, tmp_path):
    s = get_scenario(name)
    path = tmp_path / f"{name}.toml"
    path.write_text(to_toml(s, header=f"scenario {name}\nresolved"))
    back = load_toml(Scenario, path)
    assert back == s
    assert to_dict(back) == to_dict(s)
    assert path.read_text().startswith("# scenario")


def test_toml_round_trip_after_overrides(tmp_path):
    s = get_scenario("ghost-like", ["loop.extra_delay_frames=2", "atmosphere.wind_scale=0.5", "wfs.noise=false"])
    path = tmp_path / "s.toml"
    path.write_text(to_toml(s))
    assert load_toml(Scenario, path) == s


def test_load_toml_errors_name_file_and_key(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_toml(Scenario, tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_toml(Scenario, bad)
    invalid = tmp_path / "invalid.toml"
    invalid.write_text("[loop]\ndelay_frames = 0\n")
    with pytest.raises(ConfigError, match="invalid.toml") as e:
        load_toml(Scenario, invalid)
    assert e.value.key == "loop.delay_frames"


def test_ghost_like_preset_physics():
    s = get_scenario("ghost-like")
    a = s.atmosphere
    assert a.r0_m == 0.15 and a.L0_m == 30.0
    assert len(a.cn2_fractions) == 9 == len(a.wind_speed_mps) == len(a.wind_dir_deg)
    assert math.isclose(sum(a.cn2_fractions), 1.0, abs_tol=1e-9)
    assert s.dm.n_act == 24 and s.telescope.diameter_m == 8.0
    assert s.loop.total_delay >= 1
    # effective wind speed (Σ c_l v_l^{5/3})^{3/5}, computed here independently
    v_eff = sum(c * v ** (5 / 3) for c, v in zip(a.cn2_fractions, a.wind_speed_mps)) ** (3 / 5)
    assert v_eff == pytest.approx(34.0, abs=0.5)
    assert effective_wind_speed(a) == pytest.approx(v_eff, rel=1e-12)
    # Greenwood-like time scale: τ0 = 0.314 r0 / v_eff ~ 1.4 ms
    assert 0.314 * a.r0_m / v_eff == pytest.approx(1.4e-3, abs=0.1e-3)


def test_effective_wind_scales_linearly_with_wind_scale():
    a = get_scenario("ghost-like").atmosphere
    v1 = effective_wind_speed(a)
    a2 = dataclasses.replace(a, wind_scale=2.0)
    assert effective_wind_speed(a2) == pytest.approx(2 * v1)
    # single layer: the effective speed is the layer speed
    a3 = dataclasses.replace(a, cn2_fractions=(1.0,), wind_speed_mps=(12.0,), wind_dir_deg=(0.0,))
    assert effective_wind_speed(a3) == pytest.approx(12.0)


def test_preset_variants():
    bright, faint = get_scenario("ghost-like-bright"), get_scenario("ghost-like-faint")
    base = get_scenario("ghost-like")
    assert bright.wfs.photons_per_frame > base.wfs.photons_per_frame > faint.wfs.photons_per_frame
    assert faint.wfs.read_noise_e > 0
    assert bright.atmosphere == base.atmosphere == faint.atmosphere
    t = get_scenario("tiny")
    assert t.dm.n_act == 8 and t.control.n_modes == 20 and len(t.atmosphere.cn2_fractions) == 2


def test_scenario_replace_validates():
    s = get_scenario("tiny")
    r = s.replace(["loop.delay_frames=2"])
    assert r.loop.delay_frames == 2 and s.loop.delay_frames == 1
    with pytest.raises(ConfigError):
        s.replace(["loop.delay_frames=0"])
    with pytest.raises(ConfigError) as e:
        apply_overrides(s, ["dm.n_act=2"])
    assert e.value.key == "dm.n_act"
