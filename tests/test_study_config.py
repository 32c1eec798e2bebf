"""Study configs: the sweep they describe, stable cell keys, and bad configs refused with the line."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from mocaptools.errors import ConfigError
from mocaptools.study.config import Locator, load_config, stable_hash

GOOD = """\
[study]
name = "tiny"
actors = ["sample:0", "sample:3"]
takes = ["performance:5"]
seeds = [0, 1]
take_seconds = 4.0
sample_vertices = 1200

[rom]
seconds = 20.0

[layouts]
methods = [
    "kmeans",
    "greedy",
]
n_markers = [8, 12]

[layouts.greedy]
prior = "rom"

[solvers]
names = ["ridge"]

[[noise]]
name = "jitter"
levels.sigma_mm = [0.1, 0.5]

[[noise]]
name = "misplacement"
sigma_mm = 1.0
"""


def write(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def refused(tmp_path: Path, text: str) -> tuple[int, str]:
    """(line, reason) of the ConfigError a config raises."""
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(p)
    msg = str(info.value)
    assert "\n" not in msg
    m = re.match(rf"{re.escape(str(p))}:(\d+): (.*)$", msg)
    assert m, msg
    return int(m.group(1)), m.group(2)


def line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


def test_good_config_describes_the_full_sweep(tmp_path):
    cfg = load_config(write(tmp_path, GOOD))
    cells = cfg.cells()
    assert len(cells) == 2 * 1 * (2 * 2) * 1 * 2 * 2  # actors × takes × layouts × solvers × noise × seeds
    assert cfg.methods == ["kmeans", "greedy"] and cfg.marker_counts == [8, 12]
    assert [c.label for c in cfg.noise] == ["jitter σ 0.1 mm", "jitter σ 0.5 mm"]
    assert cfg.factors == ["jitter.sigma_mm"]
    assert cfg.solve_with == "direct"  # no gaps / head motion in the sweep
    keys = [cfg.cell_key(c) for c in cells]
    assert len(set(keys)) == len(keys)
    # every noise condition carries both models, the fixed one with its value
    for c in cfg.noise:
        names = [s["name"] for s in c.settings]
        assert names == ["jitter", "misplacement"]
        assert c.settings[1]["sigma_mm"] == 1.0


def test_keys_are_stable_and_defaults_do_not_change_them(tmp_path):
    a = load_config(write(tmp_path, GOOD, "a.toml"))
    b = load_config(write(tmp_path, GOOD, "b.toml"))
    assert [a.cell_key(c) for c in a.cells()] == [b.cell_key(c) for c in b.cells()]
    # spelling out a default (greedy's alpha, jitter's default) is the same sweep
    spelled = GOOD.replace('prior = "rom"', 'prior = "rom"\nalpha = 0.1')
    c = load_config(write(tmp_path, spelled, "c.toml"))
    assert [a.cell_key(x) for x in a.cells()] == [c.cell_key(x) for x in c.cells()]
    # a real change (another ROM seed) changes every key
    d = load_config(write(tmp_path, GOOD.replace("seconds = 20.0", "seconds = 20.0\nseed = 4"), "d.toml"))
    assert not set(a.cell_key(x) for x in a.cells()) & set(d.cell_key(x) for x in d.cells())


def test_a_method_under_another_name_compares_variants(tmp_path):
    text = GOOD.replace('    "greedy",\n]', '    "greedy",\n    "greedy_id",\n]') + '\n[layouts.greedy_id]\nmethod = "greedy"\nprior = "identity"\n'
    cfg = load_config(write(tmp_path, text))
    assert cfg.methods == ["kmeans", "greedy", "greedy_id"]
    spec = next(l for l in cfg.layouts if l.method == "greedy_id")
    assert spec.registered == "greedy" and spec.kwargs()["prior"] == "identity"
    line, msg = refused(tmp_path, text.replace('method = "greedy"', 'method = "greedie"'))
    assert "unknown layout method 'greedie'" in msg and line == line_of(text, 'method = "greedy"')


def test_session_is_chosen_when_noise_needs_it(tmp_path):
    text = GOOD + '\n[[noise]]\nname = "gaps"\ncount = 3\n'
    assert load_config(write(tmp_path, text)).solve_with == "session"


@pytest.mark.parametrize(
    "change, needle, reason",
    [
        (('    "greedy",', '    "greedyy",'), '"greedyy"', "unknown layout method 'greedyy'"),
        (('names = ["ridge"]', 'names = ["ridge", "magic"]'), "magic", "unknown solver 'magic'"),
        (('name = "misplacement"', 'name = "wobble"'), "wobble", "unknown noise 'wobble'"),
        (("sigma_mm = 1.0", "sigmaa_mm = 1.0"), "sigmaa_mm", "unexpected keyword argument 'sigmaa_mm'"),
        (("levels.sigma_mm = [0.1, 0.5]", "levels.sigma_mm = [0.1, -0.5]"), "levels.sigma_mm", "negative noise"),
        (("sigma_mm = 1.0", "sigma_mm = -1.0"), "sigma_mm = -1.0", "'sigma_mm' parameter of Misplacement must be a float in the range [0.0, inf)"),
        (("n_markers = [8, 12]", "n_markers = [8, 5000]"), "n_markers", "impossible sweep: 5000 markers"),
        (("n_markers = [8, 12]", "n_markers = []"), "n_markers", "'n_markers' is empty"),
        (("seeds = [0, 1]", "seeds = [0, 1, 1]"), "seeds", "lists 1 twice"),
        (('actors = ["sample:0", "sample:3"]', 'actors = ["sample:0", "nowhere/actor.glb"]'), "nowhere", "no such file"),
        (('takes = ["performance:5"]', 'takes = ["take.csv"]'), "take.csv", "no such file"),
        (("seconds = 20.0", 'file = "rom_missing.json"'), "rom_missing", "no such file"),
        (("seconds = 20.0", "seconds = 5.0"), "seconds = 5.0", "too short for 24 shapes"),
        (('prior = "rom"', 'priorr = "rom"'), "priorr", "unknown parameter 'priorr'"),
        (('prior = "rom"', 'prior = "rom"\nalpha = -1.0'), "alpha = -1.0", "'alpha'"),
        (('names = ["ridge"]', 'names = ["ridge"]\n\n[solvers.ridge]\nalpha = -5.0'), "alpha = -5.0",
         "solver 'ridge': The 'alpha' parameter of RidgeSolver must be a float in the range [0.0, inf) or None"),
        (("take_seconds = 4.0", "take_second = 4.0"), "take_second", "unknown key 'take_second'"),
        (("[layouts.greedy]", "[layouts.qr]"), "[layouts.qr]", "not in 'methods'"),
        (("[rom]", "[rom\n"), "[rom", "not valid TOML"),
        (('actors = ["sample:0", "sample:3"]', 'actors = ["sample:x"]'), "sample:x", "must be a whole number"),
        (('name = "tiny"', 'name = "tiny"\nsolve_with = "magic"'), "solve_with", "'solve_with' must be one of"),
    ],
)
def test_bad_configs_are_refused_with_line_and_reason(tmp_path, change, needle, reason):
    old, new = change
    assert old in GOOD
    text = GOOD.replace(old, new, 1)
    line, msg = refused(tmp_path, text)
    assert reason in msg
    assert line == line_of(text, needle), (line, msg)


def test_no_work_starts_for_a_bad_config(tmp_path):
    from mocaptools.cli.main import cli

    p = write(tmp_path, GOOD.replace("n_markers = [8, 12]", "n_markers = [8, 5000]"))
    out = tmp_path / "results"
    res = CliRunner().invoke(cli, ["study", str(p), "-o", str(out)])
    assert res.exit_code == 1
    err = res.output.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"Error: {p}:{line_of(GOOD, 'n_markers')}: impossible sweep")
    assert not out.exists()


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "none.toml")


# -- the line finder and the hash, as properties ----------------------------------------------

KEYS = ["alpha", "beta", "gamma_mm", "delta"]


@settings(max_examples=60, deadline=None)
@given(pads=st.lists(st.integers(0, 3), min_size=len(KEYS) + 1, max_size=len(KEYS) + 1),
       target=st.sampled_from(KEYS), comment=st.booleans())
def test_locator_finds_the_key_inside_its_table(pads, target, comment):
    """Keys of the same name in another table, comments and blank lines never mislead it."""
    lines = ["[other]", *(f"{k} = 1" for k in KEYS), "[wanted]"]
    where = {}
    for pad, k in zip(pads, KEYS):
        lines += ["# note" if comment else ""] * pad
        where[k] = len(lines) + 1
        lines.append(f"{k} = [1.5, 2]  # {k} again" if comment else f"{k} = 2")
    text = "\n".join(lines)
    loc = Locator(text)
    assert loc.line("wanted", target) == where[target]
    assert loc.line("wanted") == len(KEYS) + 2
    assert loc.line("missing_table", target) == 1


def test_locator_finds_the_value_in_a_multiline_list():
    text = 'x = 1\n[t]\nnames = [\n  "a",\n  "b",  # b\n]\nother = "b"\n'
    assert Locator(text).line("t", "names", "b") == 5
    assert Locator(text).line("t", "names", "zzz") == 3


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(st.text(min_size=1, max_size=5),
                       st.one_of(st.integers(), st.floats(allow_nan=False), st.text(max_size=5),
                                 st.lists(st.integers(), max_size=3)), max_size=6))
def test_stable_hash_ignores_key_order(d):
    assert stable_hash(d) == stable_hash(dict(reversed(list(d.items()))))
    assert len(stable_hash(d)) == 16
    if d:
        k = next(iter(d))
        changed = dict(d)
        changed[k] = ["changed", repr(d[k])]
        assert stable_hash(changed) != stable_hash(d)


def test_empirical_sets_and_training_jitter_that_follows_the_noise(tmp_path):
    from mocaptools.study.schema import EMPIRICAL, MATCH_NOISE

    text = """\
[study]
actors = ["sample:0"]
takes = ["performance:1"]
[layouts]
sets = ["man15-like", "mpeg4-53"]
methods = ["kmeans"]
n_markers = [10]
[solvers]
names = ["ridge", "lsq"]
training_jitter_mm = "noise"
[[noise]]
name = "jitter"
levels.sigma_mm = [0.1, 0.5]
"""
    p = tmp_path / "s.toml"
    p.write_text(text, encoding="utf-8")
    cfg = load_config(p)
    assert [(s.method, s.n_markers, s.entry) for s in cfg.layouts] == [
        ("man15-like", 15, EMPIRICAL), ("mpeg4-53", 53, EMPIRICAL), ("kmeans", 10, "")]
    assert cfg.training_jitter_mm == MATCH_NOISE
    ridge = [c for c in cfg.cells() if c.solver.name == "ridge"]
    assert sorted(cfg.training_jitter(c) for c in ridge) == [0.1] * 3 + [0.5] * 3
    p.write_text(text.replace('"mpeg4-53"', '"mpeg5-1"'), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"s.toml:5: unknown empirical set 'mpeg5-1'"):
        load_config(p)
