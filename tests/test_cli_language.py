"""One CLI language: RIG first, --model an option, --labels vs --mapping, --mesh with every rig, one -p parser, one --seed.

Old spellings keep working for one release with a one-line notice on stderr; each is tested both ways.
"""

from __future__ import annotations

import os
import subprocess
import sys

import click
import numpy as np
import pytest
from click.testing import CliRunner

from cli_helpers import run
from mocaptools import io
from mocaptools.cli.main import cli
from mocaptools.cli.options import parse_params
from mocaptools.layout.empirical import place
from solve_helpers import per_shape_layout, rom, take


def _commands(group: click.Group = cli, prefix: str = ""):
    ctx = click.Context(group)
    for name in group.list_commands(ctx):
        cmd = group.get_command(ctx, name)
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, f"{prefix}{name} ")
        elif cmd is not None:
            yield f"{prefix}{name}", cmd


COMMANDS = dict(_commands())
#: Commands whose rigs come from a config or the bundled sample (issue 17 owns paper/study), or an OBJ folder.
NO_RIG_OPTION = {"paper", "study", "demo", "rig import-obj"}


def _stderr(res) -> list[str]:
    return [line for line in res.stderr.splitlines() if line.strip()]


def test_rig_comes_first_wherever_it_is_a_positional():
    for name, cmd in COMMANDS.items():
        args = [p for p in cmd.params if isinstance(p, click.Argument)]
        if name == "layout fit":  # `layout fit METHOD RIG...` is `layout METHOD RIG...`: METHOD names the command
            args = args[1:]
        rigs = [i for i, p in enumerate(args) if (p.metavar or "").startswith("RIG")]
        assert rigs in ([], [0]), f"{name}: RIG is argument {rigs}"


def test_every_command_that_reads_a_rig_takes_mesh():
    for name, cmd in COMMANDS.items():
        names = {p.name for p in cmd.params}
        reads_rig = any("rig" in (p.name or "") for p in cmd.params) or any(
            (p.metavar or "").startswith("RIG") for p in cmd.params if isinstance(p, click.Argument))
        if reads_rig and name not in NO_RIG_OPTION:
            assert "mesh" in names, f"{name} reads a rig but has no --mesh"


def test_model_is_an_option_and_seed_defaults_alike():
    for name, cmd in COMMANDS.items():
        for p in cmd.params:
            if p.name == "model_path":
                assert isinstance(p, click.Option) and "--model" in p.opts, name
            if p.name == "seed":
                assert p.default == 0, f"{name} --seed defaults to {p.default}"


def test_mapping_means_shape_names_and_labels_means_labels():
    for name, cmd in COMMANDS.items():
        for p in cmd.params:
            if isinstance(p, click.Option) and "--mapping" in p.opts and not p.hidden:
                assert "shape" in (p.help or ""), f"{name}: --mapping is not a shape map"
            if isinstance(p, click.Option) and "--labels" in p.opts:
                assert "label" in (p.help or ""), name


def test_one_param_parser():
    assert parse_params(["alpha=0.5", "exclude=[\"hairline\"]", "min-spacing-mm=8", "init=k-means++"]) == {
        "alpha": 0.5, "exclude": ["hairline"], "min_spacing_mm": 8, "init": "k-means++"}
    with pytest.raises(click.BadParameter, match="'novalue' is not KEY=VALUE"):
        parse_params(["novalue"])
    a = CliRunner().invoke(cli, ["train", "r.glb", "l.json", "--rom", "x.json", "-o", "m.npz", "-p", "novalue"])
    b = CliRunner().invoke(cli, ["layout", "fit", "greedy", "r.glb", "-o", "l.json", "-p", "novalue"])
    assert a.exit_code == b.exit_code == 2
    assert "'novalue' is not KEY=VALUE" in a.output and "'novalue' is not KEY=VALUE" in b.output


@pytest.fixture(scope="module")
def files(sample_rig, tmp_path_factory):
    d = tmp_path_factory.mktemp("language")
    io.write_rig(sample_rig, d / "rig.glb")
    place("man15-like", sample_rig).save(d / "man15.json")
    layout = per_shape_layout(sample_rig)
    layout.save(d / "layout.json")
    io.write_curves(rom(sample_rig, 20.0), d / "rom.json")
    P = layout.tracks(sample_rig, take(sample_rig, 2.0).weights)
    np.savez(d / "take.npz", positions=P, labels=np.array(layout.labels), rate=30.0)
    return d


def test_template_rig_first_and_the_old_order_with_a_notice(files):
    new = run("template", files / "rig.glb", files / "man15.json", "-o", files / "new")
    assert new.exit_code == 0 and not _stderr(new), new.output
    old = run("template", files / "man15.json", files / "rig.glb", "-o", files / "old")
    assert old.exit_code == 0, old.output
    assert _stderr(old) == ["Warning: `template LAYOUT RIG` is deprecated, write `template RIG LAYOUT` "
                            "(the old spelling goes in the next release)."]
    assert (files / "old" / "man15-like.c3d").read_bytes() == (files / "new" / "man15-like.c3d").read_bytes()


def test_layout_empirical_rig_first_and_the_old_order(files):
    new = run("layout", "empirical", files / "rig.glb", "man15-like", "-o", files / "e_new.json")
    old = run("layout", "empirical", "man15-like", files / "rig.glb", "-o", files / "e_old.json")
    assert new.exit_code == old.exit_code == 0 and not _stderr(new)
    assert len(_stderr(old)) == 1 and "`layout empirical NAME RIG` is deprecated" in old.stderr
    assert (files / "e_old.json").read_text() == (files / "e_new.json").read_text()


def test_predict_model_option_and_the_old_positional(files):
    model = files / "m.npz"
    assert run("train", files / "rig.glb", files / "layout.json", "--rom", files / "rom.json", "-o", model,
               "--solver", "lsq").exit_code == 0
    new = run("predict", files / "take.npz", "--model", model, "-o", files / "p_new.json")
    old = run("predict", model, files / "take.npz", "-o", files / "p_old.json")
    assert new.exit_code == old.exit_code == 0 and not _stderr(new)
    assert _stderr(old) == ["Warning: `predict MODEL MARKERS` is deprecated, write `predict MARKERS --model MODEL` "
                            "(the old spelling goes in the next release)."]
    assert (files / "p_old.json").read_bytes() == (files / "p_new.json").read_bytes()
    bad = run("predict", files / "take.npz", "-o", files / "p_none.json")
    assert bad.exit_code == 2 and "expected MARKERS --model MODEL" in bad.output


def test_calibrate_rig_first_and_solve_labels_with_their_old_spellings(files, tmp_path):
    """The old spellings are recognised before any file is read (a missing take: the same error, plus the notice)."""
    take = tmp_path / "none.c3d"
    new = run("calibrate", files / "rig.glb", take, "-o", tmp_path / "l.json")
    old = run("calibrate", take, files / "rig.glb", "-o", tmp_path / "l.json")
    assert new.exit_code == old.exit_code == 1 and not _stderr(new)[:-1]
    assert "`calibrate TAKE.c3d RIG` is deprecated, write `calibrate RIG TAKE.c3d`" in old.stderr
    assert new.stderr.splitlines()[-1] == old.stderr.splitlines()[-1]
    labels = tmp_path / "labels.json"
    labels.write_text("{}")
    new = run("solve", take, "--model", files / "m.npz", "--labels", labels, "-o", tmp_path / "o.json")
    old = run("solve", take, "--model", files / "m.npz", "--mapping", labels, "-o", tmp_path / "o.json")
    assert new.exit_code == old.exit_code == 1
    assert "`solve --mapping LABELS.json` is deprecated, write `solve --labels LABELS.json`" in old.stderr
    assert "deprecated" not in new.stderr and new.stderr.splitlines()[-1] == old.stderr.splitlines()[-1]


def test_commands_are_imported_when_asked_for_and_a_broken_one_explains_itself():
    """Entry-point commands load lazily (``solve`` does not import ``paper``'s study engine); one that fails
    to import is listed and says why when run, and the others still work."""
    import subprocess
    import sys
    from importlib.metadata import EntryPoint

    from mocaptools.cli.main import MocapGroup

    probe = ("import sys; from mocaptools.cli.main import cli; assert cli.get_command(None, 'solve') is not None; "
             "print(sorted(m for m in ('mocaptools.paper', 'mocaptools.study', 'mocaptools.review') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"

    group = MocapGroup(name="t")
    group.add_entry_points([EntryPoint("bad", "mocaptools_no_such_module:cmd", "mocaptools.commands"),
                            EntryPoint("plugins", "mocaptools.cli.plugins:plugins", "mocaptools.commands")])
    assert group.list_commands(click.Context(group)) == ["bad", "plugins"]
    res = CliRunner().invoke(group, ["bad"])
    assert res.exit_code == 1 and "command 'bad' failed to load: ModuleNotFoundError" in res.output
    assert "broken plugin" in CliRunner().invoke(group, ["--help"]).output
    assert CliRunner().invoke(group, ["plugins"]).exit_code == 0


_HEAP = """
import ctypes, sys
import numpy as np
from mocaptools.cli.main import _keep_freed_memory

class Info(ctypes.Structure):  # glibc's struct mallinfo2
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = Info
if sys.argv[1] == "tuned":
    _keep_freed_memory()
a = np.ones(40 << 17)  # a 40 MB array, as a session's window allocates and frees
mapped = libc.mallinfo2().hblkhd
del a
print(mapped >= 40 << 20, libc.mallinfo2().arena >= 40 << 20)
"""


def _mallinfo2() -> bool:
    import ctypes

    try:
        return hasattr(ctypes.CDLL("libc.so.6"), "mallinfo2")  # glibc 2.33 and later
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux") or not _mallinfo2(),
                    reason="glibc's malloc is tuned on Linux only; its accounting (mallinfo2) needs glibc 2.33")
def test_the_cli_keeps_freed_arrays_memory_instead_of_mapping_it_again():
    """With the CLI's malloc settings a 40 MB array comes from the heap, and the heap keeps it once freed (for the
    next window); by default glibc maps it apart and hands it back. A user's own MALLOC_* setting is left alone."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}

    def heap(mode: str, **extra: str) -> str:
        out = subprocess.run([sys.executable, "-c", _HEAP, mode], capture_output=True, text=True, check=True,
                             env=env | extra)
        return out.stdout.strip()

    assert heap("plain") == "True False"  # mapped on its own, unmapped when freed
    assert heap("tuned") == "False True"  # from the heap, kept there
    assert heap("tuned", MALLOC_ARENA_MAX="2") == "True False"  # the user's tuning wins: nothing set


def test_the_malloc_trim_threshold_is_set_only_once_the_map_threshold_is(monkeypatch):
    """Setting either threshold turns off glibc's growing map threshold: a refused map threshold must not leave
    the trim threshold set alone (a 128 kB map threshold, many more faults)."""
    import ctypes

    from mocaptools.cli import main

    calls = []

    class Libc:
        def __init__(self, ok: int) -> None:
            self.ok = ok

        def mallopt(self, param: int, value: int) -> int:
            calls.append(param)
            return self.ok if param == -3 else 1

    for k in [k for k in os.environ if k.startswith("MALLOC_") or k == "GLIBC_TUNABLES"]:
        monkeypatch.delenv(k)
    monkeypatch.setattr(main.sys, "platform", "linux")
    for ok, want in ((1, [-3, -1]), (0, [-3])):
        calls.clear()
        monkeypatch.setattr(ctypes, "CDLL", lambda name, ok=ok: Libc(ok))
        main._keep_freed_memory()
        assert calls == want
    calls.clear()
    monkeypatch.setattr(ctypes, "CDLL", lambda name: (_ for _ in ()).throw(OSError("no glibc")))
    main._keep_freed_memory()  # musl and the like: nothing to tune, no error
    assert calls == []


def test_solve_defaults_are_the_librarys():
    """`mocaptools solve` with no options is `convert` with `SessionOptions()`: one default, not two that drift."""
    from mocaptools.session import SessionOptions

    lib = SessionOptions()
    parsed = COMMANDS["solve"].make_context("solve", ["take.c3d", "--model", "m.npz", "-o", "out.glb"]).params
    shared = {k: v for k, v in parsed.items() if k in vars(lib)}
    assert {"chunk_frames", "max_spline_frames", "flag_mm", "neutral_frames", "smooth_pose", "force"} <= set(shared)
    for name, default in shared.items():
        assert default == getattr(lib, name), f"solve --{name.replace('_', '-')}: {default!r}, the library: {getattr(lib, name)!r}"
