"""A foreign capture through the default path, with files and the CLI: calibrate TAKE RIG, train, solve.

The take comes from :mod:`mocaptools.simulate.foreign` on the bundled sample
rig (another seed of it is the actor): z up in mm facing −y, a rigid scalp
cap, a ghost marker, a neutral hold in the middle, 0.1 mm jitter, 1 mm
misplacement. Every figure is checked against the truth the generator keeps.
"""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cli_helpers import run
from mocaptools import io, synth
from mocaptools.simulate.foreign import GHOST_LABEL, ForeignSettings, cap_points, foreign_capture
from mocaptools.simulate import model_rng
from mocaptools.evaluate import vertex_rms_mm
from mocaptools.io.bvh import read_head_bvh
from mocaptools.io.c3d import read_markers, write_markers
from mocaptools.layout import Layout
from mocaptools.layout.geometry import snap
from mocaptools.sample import make_sample_rig

SETTINGS = ForeignSettings(seconds=12.0)


@pytest.fixture(scope="module")
def actor():
    return make_sample_rig(seed=7)


@pytest.fixture(scope="module")
def perf(actor):
    return synth.performance(actor.shape_names, seconds=13, fps=30, seed=1)


@pytest.fixture(scope="module")
def session(tmp_path_factory, actor, perf, sample_rig):
    """The three variants written as C3D files, and the rig and ROM they are solved with."""
    d = tmp_path_factory.mktemp("foreign")
    rig = io.write_rig(sample_rig, d / "rig.glb")
    rom = d / "rom.json"
    assert run("curves", "rom", rig, "-o", rom, "--seconds", 40).exit_code == 0
    out = {"dir": d, "rig": rig, "rom": rom}
    for variant in ("labelled", "stripped", "corrupted"):
        take, truth = foreign_capture(actor, perf, variant=variant, settings=SETTINGS, seed=0)
        out[variant] = write_markers(take, d / f"{variant}.c3d")
        out[f"{variant}-truth"] = truth
    io.write_curves(out["labelled-truth"].curves, d / "truth.json")
    return out


def default_path(session, variant: str) -> dict:
    """``calibrate TAKE RIG``, ``train`` (lsq: the default solver is changing elsewhere), ``solve``, no other option."""
    d, take = session["dir"], session[variant]
    lay, model = d / f"{variant}-layout.json", d / f"{variant}-model.npz"
    curves, bvh, report = d / f"{variant}.json", d / f"{variant}.bvh", d / f"{variant}-report.json"
    if report.exists():
        return json.loads((d / f"{variant}-summary.json").read_text())
    res = run("calibrate", session["rig"], take, "-o", lay)
    assert res.exit_code == 0, res.output
    res = run("train", session["rig"], lay, "--rom", session["rom"], "--solver", "lsq", "-o", model)
    assert res.exit_code == 0, res.output
    res = run("solve", take, "--model", model, "-o", curves, "--bvh", bvh, "--report", report)
    assert res.exit_code == 0, res.output
    summary = {"calibrate": lay.read_text(), "solve_output": res.output, "report": json.loads(report.read_text())}
    (d / f"{variant}-summary.json").write_text(json.dumps(summary))
    return summary


def test_the_generator_makes_a_foreign_take(actor, perf, tmp_path):
    take, truth = foreign_capture(actor, perf, settings=SETTINGS, seed=3)
    n = take.n_frames
    assert n == 720 and take.n_markers == 30 + 6 + 1 and take.meta["units"] == "mm"
    # z up, the face towards -y: the chin is below the cap, the nose in front (more negative y) of the cap
    lab = take.labels
    med = np.nanmedian(take.positions, axis=0)
    assert lab[0] == "Actor1:" + truth.physical[0]  # vendor labels with a subject prefix
    cap = med[[lab.index(c) for c in truth.cap]]
    nose = med[:30].mean(0)  # the face markers' centre
    assert cap[:, 2].mean() > nose[2] + 0.05 and nose[1] < cap[:, 1].mean() - 0.03
    assert np.abs(med[:36, 2]).min() > 1.0  # the actor stands in the volume, not at the origin
    # the cap sits within 3 mm of the actor's scalp and is rigid
    pts = cap_points(actor, 6, SETTINGS.cap_mm, model_rng(3, "foreign-cap", 0))
    d = np.linalg.norm(pts - snap(actor, pts)[2], axis=1) * 1e3
    assert d.max() <= 3.0
    C = take.positions[:, [lab.index(c) for c in truth.cap]]
    dist = np.linalg.norm(C[:, 0] - C[:, 1], axis=-1)
    assert np.nanstd(dist) < 0.3e-3
    ghost = np.isfinite(take.positions[:, lab.index(GHOST_LABEL), 0]).mean()
    assert 0.01 <= ghost <= 0.05
    a, b = truth.hold
    assert b - a == 120 and 0.3 * n < a < b < 0.8 * n and truth.curves.weights[a:b].max() == 0.0
    assert truth.curves.weights[:a].max() > 0.3


def test_the_stripped_variant_keeps_nothing_but_fragments(actor, perf):
    take, truth = foreign_capture(actor, perf, variant="stripped", settings=SETTINGS, seed=3)
    assert all(l.startswith("Unlabeled") for l in take.labels) and take.n_markers > 37
    ids = truth.identity
    seen = ids >= 0
    assert (seen.sum(1) <= 37).all()  # one point per physical marker per frame
    for c in range(take.n_markers):  # each column shows one physical marker
        assert np.unique(ids[seen[:, c], c]).size == 1
    assert set(np.unique(ids[seen])) == set(range(37))


def test_same_seed_same_bytes(actor, perf, tmp_path):
    a = write_markers(foreign_capture(actor, perf, settings=SETTINGS, seed=5)[0], tmp_path / "a.c3d")
    b = write_markers(foreign_capture(actor, perf, settings=SETTINGS, seed=5)[0], tmp_path / "b.c3d")
    assert a.read_bytes() == b.read_bytes()


def _vertex_rms(session, variant, sample_rig) -> float:
    est = io.read_curves(session["dir"] / f"{variant}.json")
    return vertex_rms_mm(sample_rig, session["labelled-truth"].curves.weights, est.weights)


def test_default_path_stabilises_solves_and_rests(session, sample_rig):
    s = default_path(session, "labelled")
    lay = json.loads(s["calibrate"])
    truth = session["labelled-truth"]
    caps = [f"Cap{i}" for i in range(1, 7)]
    head = lay["provenance"]["head"]["markers"]
    assert set(caps) <= set(head) and len(head) <= 8  # the cap, and at most skin the take and the rig leave still
    assert GHOST_LABEL not in [m["name"] for m in lay["markers"]]
    a, b = lay["provenance"]["neutral"]
    assert b - a == 30 and truth.curves.weights[a:b].max() < 0.1  # a neutral stretch, not the first frames
    rep = s["report"]
    assert set(caps) <= set(rep["stabilisation"]["labels"])
    assert rep["stabilisation"]["residual_mm"]["median"] <= 0.5
    curves = io.read_curves(session["dir"] / "labelled.json")
    h0, h1 = truth.hold
    assert curves.weights[h0:h1, curves.shape_names.index("jawOpen")].max() <= 0.05
    assert _vertex_rms(session, "labelled", sample_rig) <= 0.30
    # the BVH is in the rig's frame: R_bvh = S R_true C with S the calibration's rotation and C constant
    head = read_head_bvh(session["dir"] / "labelled.bvh")
    S = np.asarray(lay["provenance"]["similarity"]["rotation"])
    E = Rotation.from_matrix(np.einsum("nji,jk,nkl->nil", truth.head.rotations, S.T, head.rotations))
    assert np.degrees((E * E.mean().inv()).magnitude()).max() <= 0.5
    assert head.rate == pytest.approx(60.0)


def test_stripped_labels_solve_nearly_as_well(session, sample_rig):
    default_path(session, "labelled")
    s = default_path(session, "stripped")
    lay = json.loads(s["calibrate"])
    truth = session["stripped-truth"]
    labels = read_markers(session["stripped"]).labels
    a, b = lay["provenance"]["neutral"]
    right = total = 0
    for marker, segs in s["report"]["labels"]["segments"].items():
        ids = truth.identity[a:b, labels.index(marker)]
        phys = np.bincount(ids[ids >= 0]).argmax()
        for x, y, col in segs:
            right += int((truth.identity[x:y, labels.index(col)] == phys).sum())
            total += y - x
    assert total > 0.9 * 36 * 720 and right / total >= 0.99
    assert s["report"]["labels"]["relabelled_samples"] > 0 and "re-labelled" in s["solve_output"]
    assert _vertex_rms(session, "stripped", sample_rig) <= 1.2 * _vertex_rms(session, "labelled", sample_rig)


def test_swapped_and_displaced_samples_do_not_drag_the_face(session, sample_rig):
    default_path(session, "labelled")
    s = default_path(session, "corrupted")
    assert s["report"]["labels"]["relabelled_samples"] > 0
    assert _vertex_rms(session, "corrupted", sample_rig) <= 2.0 * _vertex_rms(session, "labelled", sample_rig)


def test_head_and_ignore_globs(session, tmp_path):
    out = tmp_path / "lay.json"
    res = run("calibrate", session["rig"], session["labelled"], "-o", out, "--head", "cap*", "--ignore", "Unlabeled*")
    assert res.exit_code == 0, res.output
    lay = Layout.load(out)
    assert lay.provenance["head"]["markers"] == [f"Cap{i}" for i in range(1, 7)]
    assert "given by --head cap*" in lay.provenance["head"]["why"] and GHOST_LABEL not in lay.labels
    res = run("calibrate", session["rig"], session["labelled"], "-o", tmp_path / "bad.json", "--head", "nose*")
    assert res.exit_code == 1 and "matches 0 markers" in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "bad.json").exists()
    res = run("calibrate", session["rig"], session["labelled"], "-o", tmp_path / "n.json", "--neutral", "300:330")
    assert res.exit_code == 0 and Layout.load(tmp_path / "n.json").provenance["neutral"] == [300, 330]
    res = run("calibrate", session["rig"], session["labelled"], "-o", tmp_path / "bad.json", "--neutral", "30:10")
    assert res.exit_code == 2 and "--neutral" in res.output


def test_a_take_the_model_does_not_explain_is_refused_unless_forced(session, tmp_path):
    default_path(session, "labelled")
    take = read_markers(session["labelled"])
    rng = np.random.default_rng(0)
    P = take.positions.copy()
    face = [i for i, l in enumerate(take.labels) if not l.startswith(("Cap", "Unlabeled"))]
    P[:, face] += rng.normal(size=(1, len(face), 3)) * 0.02  # the face markers are not where the layout says
    bad = write_markers(type(take)(P, take.labels, take.rate, {"source": "bad"}), tmp_path / "bad.c3d")
    model = session["dir"] / "labelled-model.npz"
    res = run("solve", bad, "--model", model, "-o", tmp_path / "bad.json")
    assert res.exit_code != 0 and "does not explain" in res.output and "--force" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "bad.json").exists()
    res = run("solve", bad, "--model", model, "-o", tmp_path / "bad.json", "--force")
    assert res.exit_code == 0 and (tmp_path / "bad.json").exists()


def test_solve_neutral_option(session, tmp_path):
    default_path(session, "labelled")
    model = session["dir"] / "labelled-model.npz"
    rep = tmp_path / "r.json"
    res = run("solve", session["labelled"], "--model", model, "-o", tmp_path / "c.json", "--report", rep,
              "--neutral", "400:420")
    assert res.exit_code == 0, res.output
    assert json.loads(rep.read_text())["neutral"]["frames"] == [400, 420]
    assert "frames 400:420 (given)" in res.output
    res = run("solve", session["labelled"], "--model", model, "-o", tmp_path / "c.json", "--report", rep, "--neutral", "off")
    assert res.exit_code == 0 and json.loads(rep.read_text())["neutral"]["from"] == "off"


@pytest.mark.parametrize("name", ["dec_processor_real", "motionanalysis_walk1", "qualisys_upper_body",
                                  "qualisys_walking_hybrid", "vicon_eb015pr"])
def test_vendor_body_captures_are_refused(session, tmp_path, shared_data, name):
    default_path(session, "labelled")
    path = shared_data / "c3d" / f"{name}.c3d"
    model = session["dir"] / "labelled-model.npz"
    labels = read_markers(path).labels
    layout = Layout.load(session["dir"] / "labelled-layout.json").labels
    mapping = tmp_path / "map.json"
    mapping.write_text(json.dumps(dict(zip(labels, layout))))
    corr = tmp_path / "corr.json"
    corr.write_text(json.dumps(dict(zip(labels[:4], [8, 30, 36, 45]))))
    for args in ((), ("--correspondences", corr)):
        res = run("calibrate", session["rig"], path, "-o", tmp_path / "l.json", *args)
        assert res.exit_code != 0 and len(res.output.strip().splitlines()) == 1, res.output
    for args in ((), ("--labels", mapping)):
        res = run("solve", path, "--model", model, "-o", tmp_path / "c.json", *args)
        assert res.exit_code != 0 and len(res.output.strip().splitlines()) == 1, res.output
    assert not (tmp_path / "l.json").exists() and not (tmp_path / "c.json").exists()


def test_solve_fps_and_timecodes(session, tmp_path):
    default_path(session, "labelled")
    model = session["dir"] / "labelled-model.npz"
    take = read_markers(session["labelled"])
    late = write_markers(take, tmp_path / "late.c3d")
    csv, bvh = tmp_path / "c.csv", tmp_path / "h.bvh"
    res = run("solve", late, "--model", model, "-o", csv, "--bvh", bvh, "--fps", 30)
    assert res.exit_code == 0, res.output and "at 30 fps" in res.output
    curves, head = io.read_curves(csv), read_head_bvh(bvh)
    assert curves.n_frames == 360 and head.n_frames == 360 and head.rate == pytest.approx(30.0)
    assert curves.timecode[0] == "00:00:00:00.000" and curves.timecode[1] == "00:00:00:02.000"
    res = run("solve", late, "--model", model, "-o", csv, "--start-timecode", "01:02:03:30")
    assert res.exit_code == 0, res.output
    curves = io.read_curves(csv)
    assert curves.timecode[0] == "01:02:03:30.000" and curves.timecode[1] == "01:02:03:31.000"  # 60 Hz take, base 60
    # a take that starts at frame 61 of the capture system (C3D header words 4 and 5): its timecode starts at 1 s
    raw = bytearray(late.read_bytes())
    first, last = struct.unpack_from("<HH", raw, 6)
    struct.pack_into("<HH", raw, 6, 61, last - first + 61)
    late.write_bytes(bytes(raw))
    assert read_markers(late).meta["first_frame"] == 61
    res = run("solve", late, "--model", model, "-o", csv)
    assert res.exit_code == 0, res.output
    assert io.read_curves(csv).timecode[0] == "00:00:01:00.000"
    res = run("solve", late, "--model", model, "-o", csv, "--start-timecode", "1:2:3")
    assert res.exit_code == 2 and "--start-timecode" in res.output


def test_the_calibration_carries_through_solve(session, tmp_path):
    """Solve applies the stored similarity: the same numbers as a take aligned by hand and a layout without it."""
    default_path(session, "labelled")
    d = session["dir"]
    lay = json.loads((d / "labelled-layout.json").read_text())
    sim = lay["provenance"].pop("similarity")
    (tmp_path / "plain.json").write_text(json.dumps(lay))
    model = tmp_path / "plain.npz"
    assert run("train", session["rig"], tmp_path / "plain.json", "--rom", session["rom"], "--solver", "lsq",
               "-o", model).exit_code == 0
    take = read_markers(session["labelled"])
    P = sim["scale"] * take.positions @ np.asarray(sim["rotation"]).T + np.asarray(sim["translation_m"])
    (tmp_path / "aligned").mkdir()
    aligned = write_markers(type(take)(P, take.labels, take.rate, {}), tmp_path / "aligned" / "labelled.c3d")
    out = tmp_path / "aligned.json"
    res = run("solve", aligned, "--model", model, "-o", out)
    assert res.exit_code == 0, res.output
    a, b = io.read_curves(out).weights, io.read_curves(d / "labelled.json").weights
    assert np.abs(a - b).max() < 2e-3


def test_another_take_of_the_session_finds_its_own_neutral(session, actor, sample_rig, tmp_path):
    default_path(session, "labelled")
    other = synth.performance(actor.shape_names, seconds=13, fps=30, seed=9)
    take, truth = foreign_capture(actor, other, settings=SETTINGS, seed=0)  # same markers and cap, another take
    path = write_markers(take, tmp_path / "take2.c3d")
    out, rep = tmp_path / "take2.json", tmp_path / "take2-report.json"
    res = run("solve", path, "--model", session["dir"] / "labelled-model.npz", "-o", out, "--report", rep)
    assert res.exit_code == 0, res.output
    neutral = json.loads(rep.read_text())["neutral"]
    assert neutral["from"] == "smallest solved expression"
    a, b = neutral["frames"]
    assert truth.curves.weights[a:b].max() < 0.1
    curves = io.read_curves(out)
    h0, h1 = truth.hold
    assert curves.weights[h0:h1, curves.shape_names.index("jawOpen")].max() <= 0.05
    assert vertex_rms_mm(sample_rig, truth.curves.weights, curves.weights) <= 0.30


def test_solve_head_and_ignore_globs(session, tmp_path):
    default_path(session, "labelled")
    model = session["dir"] / "labelled-model.npz"
    rep = tmp_path / "r.json"
    res = run("solve", session["labelled"], "--model", model, "-o", tmp_path / "c.json", "--report", rep,
              "--head", "Cap[1-4]", "--ignore", "Unlabeled*", "--ignore", "chin")
    assert res.exit_code == 0, res.output
    r = json.loads(rep.read_text())
    assert r["stabilisation"]["labels"] == ["Cap1", "Cap2", "Cap3", "Cap4"]
    assert r["stabilisation"]["residual_mm"]["median"] <= 0.5
    assert not r["labels"]["segments"]["chin"] and r["labels"]["segments"]["chin_bottom"]  # never read
    res = run("solve", session["labelled"], "--model", model, "-o", tmp_path / "c.json", "--head", "nothing*")
    assert res.exit_code == 1 and "matches 0 layout markers" in res.output
