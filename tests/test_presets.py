"""PO4AO presets as data (src/po4ao/presets/NAME.toml): frozen values, the loader's errors, the docs.

tests/data/presets.json is every preset's resolved :class:`PO4AOConfig` (``dataclasses.asdict``,
keys sorted): a change to a preset is a visible diff there.  When a change is meant, rewrite it with::

    PYTHONPATH=src python -c "import json, dataclasses; from po4ao.learning.config import PRESETS, \\
    get_preset; print(json.dumps({n: dataclasses.asdict(get_preset(n)) for n in PRESETS}, indent=1, \\
    sort_keys=True))" > tests/data/presets.json

The six presets of the Python factories they replaced (paper, full, cpu, cpu-paper, cpu-path,
quick) resolve to exactly the configurations those factories gave (checked when the files were
written: equal JSON text, so an int turned float would show too).  The one change of that step is
the label of the bare dataclass, ``PO4AOConfig().preset``: it said "paper" but holds po4ao's own
method, the ``full`` preset, and now says "full".
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import pytest

import po4ao.learning.config as lc
from po4ao.config import ConfigError
from po4ao.learning.config import PRESETS, PO4AOConfig, Preset, get_preset

ROOT = Path(__file__).resolve().parents[1]
SNAPSHOT = Path(__file__).with_name("data") / "presets.json"


def _json(cfg: PO4AOConfig) -> str:
    return json.dumps(dataclasses.asdict(cfg), indent=1, sort_keys=True)


def test_every_preset_equals_its_frozen_snapshot():
    frozen = json.loads(SNAPSHOT.read_text())
    assert list(PRESETS) == sorted(frozen)
    for name in PRESETS:
        # JSON text, not parsed values: 10 and 10.0 compare equal in Python, not here
        assert _json(get_preset(name)) == json.dumps(frozen[name], indent=1, sort_keys=True), (
            f"preset {name} changed; if meant, rewrite {SNAPSHOT} (see this module's docstring)"
        )


def test_the_bare_defaults_say_they_are_the_full_preset():
    # PO4AOConfig() once said preset = "paper" though it holds po4ao's method; paper applies the published one
    assert PO4AOConfig().preset == "full"
    assert _json(PO4AOConfig()) == _json(get_preset("full"))
    assert get_preset("paper").nn.policy_skip is False and PO4AOConfig().nn.policy_skip is True


def test_each_file_has_a_description_and_lists_only_what_differs_from_its_parent():
    for name, p in PRESETS.items():
        assert isinstance(p, Preset) and p.name == name and p.description and "\n" not in p.description
        assert get_preset(name).preset == name and _json(p()) == _json(get_preset(name))
        parent = dataclasses.asdict(get_preset(p.extends) if p.extends else PO4AOConfig())
        for key, value in p.values:
            section, field = key.split(".")
            assert parent[section][field] != value, f"{p.source}: {key} = {value!r} is its parent's value already"


def test_cpu_paper_is_cpu_with_the_paper_method_and_table_1_replay():
    def diff(a, b):
        da, db = dataclasses.asdict(get_preset(a)), dataclasses.asdict(get_preset(b))
        return {(s, k): v for s in da if isinstance(da[s], dict) for k, v in da[s].items() if db[s][k] != v}

    assert diff("cpu-paper", "cpu") == {**diff("paper", "full"), ("replay", "replay_episodes"): 20}


def test_presets_and_overrides_on_top():
    c = get_preset("tiny", ["rl.episodes=5"])
    assert (c.rl.episodes, c.rl.episode_length, c.nn.filters, c.preset) == (5, 60, 8, "tiny")
    assert get_preset("tiny").rl.episodes == 3  # a fresh configuration each call
    with pytest.raises(ConfigError, match="unknown preset 'nope'") as e:
        get_preset("nope")
    assert e.value.key == "preset"
    assert "nope" not in PRESETS and "../cpu" not in PRESETS and "cpu" in PRESETS
    with pytest.raises(KeyError):
        PRESETS["nope"]


def _files(tmp_path, monkeypatch, **files):
    for name, text in files.items():
        (tmp_path / f"{name.replace('_', '-')}.toml").write_text(text)
    monkeypatch.setattr(lc, "_preset_dir", lambda: tmp_path)


@pytest.mark.parametrize(
    "body,key,message,same_as_set",
    [
        ("[nn]\nfilters = 0\n", "nn.filters", "must be >= 1", "nn.filters=0"),  # a section's validate()
        ('[nn]\nfilters = "many"\n', "nn.filters", "expected an integer", 'nn.filters="many"'),  # the type
        ("[nn]\nfliters = 8\n", "nn.fliters", "unknown key", "nn.fliters=8"),
        ("[nnn]\nfilters = 8\n", "nnn", "unknown section", "nnn.filters=8"),
        ("[nn.filters]\nx = 1\n", "nn.filters", "unknown section", "nn.filters.x=1"),
        ("[rl]\nepisode_length = 12\n", "mdp.n_history", "shorter than the episode", "rl.episode_length=12"),
        ('preset = "other"\n', "preset", "the file's name", None),
    ],
)
def test_a_bad_value_in_a_preset_file_names_the_dotted_key_and_the_file(
    tmp_path, monkeypatch, body, key, message, same_as_set
):
    _files(
        tmp_path,
        monkeypatch,
        base='description = "the base"\nextends = "cpu"\n',
        bad='description = "bad"\nextends = "base"\n' + body,
        cpu=(ROOT / "src/po4ao/presets/cpu.toml").read_text(),
        full=(ROOT / "src/po4ao/presets/full.toml").read_text(),
    )
    with pytest.raises(ConfigError, match=message) as e:
        get_preset("bad")
    assert e.value.key == key and str(tmp_path / "bad.toml") in str(e.value)
    if same_as_set:  # the path of --set: the same key and message, without the file
        with pytest.raises(ConfigError) as s:
            get_preset("base", [same_as_set])
        assert (s.value.key, s.value.message) == (key, e.value.message.removesuffix(f" (in {tmp_path / 'bad.toml'})"))


def test_extends_chains_resolve_and_a_circle_names_the_files(tmp_path, monkeypatch):
    _files(
        tmp_path,
        monkeypatch,
        a='description = "a"\n[nn]\nfilters = 8\n',
        b='description = "b"\nextends = "a"\n[rl]\nepisodes = 7\n',
        c='description = "c"\nextends = "b"\n[nn]\nfilters = 4\n',
    )
    c = get_preset("c")
    assert (c.nn.filters, c.rl.episodes, c.preset) == (4, 7, "c")
    assert (get_preset("b").nn.filters, get_preset("b").preset) == (8, "b")

    _files(tmp_path, monkeypatch, a='description = "a"\nextends = "c"\n')
    with pytest.raises(ConfigError, match="circle") as e:
        get_preset("c")
    assert e.value.key == "extends"
    assert all(str(tmp_path / f"{n}.toml") in str(e.value) for n in "abc")

    _files(tmp_path, monkeypatch, a='description = "a"\nextends = "zzz"\n')
    with pytest.raises(ConfigError, match="unknown preset 'zzz'") as e:
        get_preset("c")
    assert e.value.key == "extends" and str(tmp_path / "a.toml") in str(e.value)


def test_a_preset_file_needs_a_description_and_valid_toml(tmp_path, monkeypatch):
    _files(tmp_path, monkeypatch, nodesc="[nn]\nfilters = 8\n", broken='description = "x"\n[nn\n')
    with pytest.raises(ConfigError, match="one-line description") as e:
        get_preset("nodesc")
    assert e.value.key == "description" and "nodesc.toml" in str(e.value)
    with pytest.raises(ConfigError, match="invalid TOML") as e:
        get_preset("broken")
    assert "broken.toml" in e.value.key


def test_the_files_ship_as_package_data():
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["po4ao"]
    assert "presets/*.toml" in data
    assert sorted(f.stem for f in (ROOT / "src" / "po4ao" / "presets").glob("*.toml")) == list(PRESETS)


def test_run_help_the_readme_and_po4ao_run_list_every_preset():
    from po4ao.cli import build_parser
    from po4ao.jobs.run_api import run

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices["run"]
    text = " ".join(sub.format_help().split())
    readme = (ROOT / "README.md").read_text()
    table = readme[readme.index("## Scenarios and presets") : readme.index("## Documentation")]
    for name, p in PRESETS.items():
        assert f"{name} {p.description}" in text, name
        assert f"| `{name}` |" in table, name
        assert f"``{name}``" in run.__doc__, name
