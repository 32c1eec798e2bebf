"""The rig is not the actor, through the CLI: a take of one actor solved with a model of another rig.

``capture simulate`` on the actor, then ``calibrate TAKE RIG``, ``train``,
``solve`` with the actor's own rig and with another one, and ``evaluate``
on the actor: the other rig's model gives the animator an expression that
is not the actor's, and that error is what the study's ``model_rigs``
factor measures (``benchmarks/bench_rig_mismatch.py`` on ICT actor_G).
"""

from __future__ import annotations

import json

import pytest

from cli_helpers import run
from mocaptools import io, synth
from mocaptools.sample import make_sample_rig


def _ok(*args):
    out = run(*args)
    assert out.exit_code == 0, out.output
    return out


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    d = tmp_path_factory.mktemp("mismatch")
    actor = io.write_rig(make_sample_rig(seed=1), d / "actor.glb")
    other = io.write_rig(make_sample_rig(seed=0), d / "character.glb")
    shapes = make_sample_rig(seed=1).shape_names
    io.write_curves(synth.rom(shapes, seconds=30, fps=30, seed=0), d / "rom.json")
    io.write_curves(synth.performance(shapes, seconds=6, fps=30, seed=3), d / "take.json")
    _ok("layout", "greedy", actor, "--rom", d / "rom.json", "-k", "24", "-o", d / "layout.json")
    _ok("capture", "simulate", actor, d / "layout.json", d / "take.json", "-o", d / "take.c3d", "--truth",
        d / "truth.json", "--jitter-mm", "0.05")
    rms = {}
    for tag, rig in (("own", actor), ("other", other)):
        _ok("calibrate", d / "take.c3d", rig, "-o", d / f"{tag}-layout.json")
        _ok("train", rig, d / f"{tag}-layout.json", "--rom", d / "rom.json", "-o", d / f"{tag}.npz")
        _ok("solve", d / "take.c3d", "--model", d / f"{tag}.npz", "-o", d / f"{tag}.json", "--force")
        _ok("evaluate", actor, "--truth", d / "truth.json", "--estimate", d / f"{tag}.json", "-o", d / f"{tag}-eval")
        rms[tag] = json.loads((d / f"{tag}-eval" / "report.json").read_text())["vertex_rms_mm"]
    return rms


def test_another_rigs_model_solves_the_actor_worse_than_its_own(solved):
    assert solved["own"] < 0.5
    assert solved["other"] > 1.2 * solved["own"]
