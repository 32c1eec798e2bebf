"""The bundled sample face rig: geometry, symmetry, landmarks, regions and shapes."""

from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mocaptools import synth
from mocaptools.errors import MocapError
from mocaptools.io import read_curves, read_rig
from mocaptools.sample import LANDMARK_MIRROR, SHAPE_NAMES, load_sample_rig, make_sample_rig, mirror_map

FLIP = np.array([-1.0, 1.0, 1.0])
MIDLINE = [8, 27, 28, 29, 30, 33, 51, 57, 62, 66]


def _digest(rig) -> str:
    h = hashlib.sha256()
    for a in (rig.neutral, rig.triangles, rig.deltas):
        h.update(a.tobytes())
    for sets in (rig.landmarks, rig.regions):
        for k in sorted(sets):
            h.update(k.encode() + sets[k].tobytes())
    return h.hexdigest()


def _face_normals(verts, tris):
    n = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _pose(rig, **weights):
    w = np.zeros(rig.n_shapes)
    for name, value in weights.items():
        w[rig.shape_names.index(name)] = value
    return rig.evaluate(w, dtype=np.float64)[0]


def test_deterministic_and_named(sample_rig):
    again = make_sample_rig()
    assert _digest(again) == _digest(sample_rig)
    assert _digest(load_sample_rig()) == _digest(sample_rig)
    assert sample_rig.name == "sample"
    assert sample_rig.meta["generator"] == "mocaptools.sample.make_sample_rig"
    assert sample_rig.meta["seed"] == 0 and sample_rig.meta["version"] >= 1
    assert sample_rig.shape_names == SHAPE_NAMES


def test_size_and_units(sample_rig):
    assert 2000 <= sample_rig.n_vertices <= 6000
    lo, hi = sample_rig.bounds()
    height, width, depth = hi[1] - lo[1], hi[0] - lo[0], hi[2] - lo[2]
    assert 0.18 <= height <= 0.25 and 0.12 <= width <= 0.18 and 0.18 <= depth <= 0.25
    lm = sample_rig.landmark_positions("multipie68")
    assert lm[30, 2] == lm[:, 2].max()  # the nose tip points to +z
    assert lm[27:31, 1].min() > lm[48:68, 1].max()  # y up: nose above mouth
    assert lm[17:27, 1].min() > lm[36:48, 1].max() > lm[30, 1] > lm[51, 1] > lm[57, 1] > lm[8, 1]
    assert lm[8, 1] == lm[:, 1].min()


def test_closed_outward_surface(sample_rig):
    mesh = sample_rig.trimesh()
    assert mesh.is_winding_consistent and mesh.is_watertight
    v, t = sample_rig.neutral, sample_rig.triangles
    signed_volume = np.einsum("ij,ij->i", v[t[:, 0]], np.cross(v[t[:, 1]], v[t[:, 2]])).sum() / 6
    assert signed_volume > 0.002  # m³: outward normals, head-sized
    centre = v.mean(0)
    out = np.einsum("ij,ij->i", _face_normals(v, t), v[t].mean(1) - centre)
    assert (out > 0).mean() > 0.95


def test_denser_on_the_face_than_on_the_back(sample_rig):
    v = sample_rig.neutral
    mesh = sample_rig.trimesh()
    edge = mesh.edges_unique_length
    mid_z = v[mesh.edges_unique].mean(1)[:, 2]
    assert np.median(edge[mid_z > 0.07]) < 0.6 * np.median(edge[mid_z < -0.05])


def test_vertex_set_is_mirror_symmetric(sample_rig):
    v = sample_rig.neutral
    dist, nearest = cKDTree(v).query(v * FLIP)
    assert dist.max() < 1e-9
    assert np.array_equal(nearest[(v[:, 0] != 0)], mirror_map(sample_rig)[v[:, 0] != 0])
    m = mirror_map(sample_rig)
    assert np.array_equal(m[m], np.arange(sample_rig.n_vertices))
    with pytest.raises(MocapError, match="not made by make_sample_rig"):
        mirror_map(sample_rig.subset_vertices(np.arange(100)))


def test_landmarks_in_multipie_order_and_mirror_consistent(sample_rig):
    ids = sample_rig.landmarks["multipie68"]
    assert ids.shape == (68,) and np.unique(ids).size == 68
    p = sample_rig.neutral[ids]
    m = mirror_map(sample_rig)
    assert np.array_equal(ids[LANDMARK_MIRROR], m[ids])
    for a, b in [(36, 45), (39, 42), (48, 54), (17, 26), (0, 16), (31, 35), (60, 64), (37, 44), (41, 46)]:
        assert np.allclose(p[a], p[b] * FLIP, atol=1e-12)
        assert p[a, 0] < 0 < p[b, 0]  # "right" is the subject's right, on -x
    assert np.abs(p[MIDLINE, 0]).max() < 1e-12
    assert np.all(np.diff(p[0:17, 0]) > 0)  # jawline from the right ear to the left
    assert np.all(np.diff(p[17:22, 0]) > 0) and np.all(np.diff(p[22:27, 0]) > 0)  # brows outer→inner, inner→outer
    assert np.all(np.diff(p[27:31, 1]) < 0)  # nose ridge downwards to the tip
    assert p[37, 1] > p[41, 1] and p[38, 1] > p[40, 1] and p[43, 1] > p[47, 1]  # upper lids above lower lids
    assert p[51, 1] > p[62, 1] > p[66, 1] > p[57, 1]  # outer/inner lips, upper to lower
    face = set(sample_rig.regions["face"].tolist())
    assert set(ids.tolist()) <= face


def test_regions(sample_rig):
    expected = {"face", "brows", "eyes", "nose", "cheeks", "mouth", "jaw", "eyelid_margin", "inner_lips",
                "nostrils", "hairline"}
    assert expected <= set(sample_rig.regions)
    m = mirror_map(sample_rig)
    face = set(sample_rig.regions["face"].tolist())
    for name in expected:
        ids = sample_rig.regions[name]
        assert ids.size > 0, name
        assert set(m[ids].tolist()) == set(ids.tolist()), f"{name} is not symmetric"
        if name not in ("face", "hairline", "jaw"):
            assert set(ids.tolist()) <= face, name
    lm = sample_rig.landmarks["multipie68"]
    assert set(lm[36:48].tolist()) <= set(sample_rig.regions["eyelid_margin"].tolist())
    assert set(lm[60:68].tolist()) <= set(sample_rig.regions["inner_lips"].tolist())
    assert set(lm[17:27].tolist()) <= set(sample_rig.regions["brows"].tolist())
    assert set(lm[48:60].tolist()) <= set(sample_rig.regions["mouth"].tolist())
    hair = sample_rig.neutral[sample_rig.regions["hairline"]]
    assert hair[:, 1].min() > sample_rig.landmark_positions()[17:27, 1].max() + 0.015
    assert 0.3 < sample_rig.regions["face"].size / sample_rig.n_vertices < 0.9


def test_shapes_are_localised(sample_rig):
    moved = np.linalg.norm(sample_rig.deltas, axis=2) > 1e-4
    for name, mask in zip(sample_rig.shape_names, moved):
        assert 0 < mask.mean() < 0.4, name
    reach = np.linalg.norm(sample_rig.deltas, axis=2).max(1)
    assert (reach > 0.003).all() and (reach < 0.045).all()
    assert 0.020 <= reach[SHAPE_NAMES.index("jawOpen")] <= 0.040


def test_shapes_move_their_region(sample_rig):
    lm = sample_rig.landmarks["multipie68"]
    d = {n: sample_rig.deltas[i][lm].astype(np.float64) for i, n in enumerate(sample_rig.shape_names)}
    # Blinks close the lids of their own eye.
    for name, lids, other in (("eyeBlink_L", [43, 44], range(36, 42)), ("eyeBlink_R", [37, 38], range(42, 48))):
        assert (d[name][lids, 1] < -0.005).all()
        assert np.linalg.norm(d[name][list(other)], axis=1).max() < 1e-4
        assert np.argmax(np.linalg.norm(d[name], axis=1)) in lids
    assert np.linalg.norm(d["eyeBlink_L"][[43, 44, 45, 46, 47]], axis=1).max() > 0.008
    assert (d["eyeWide_L"][[43, 44], 1] > 0.002).all()
    # The jaw opens the chin downwards, not the upper lip.
    assert d["jawOpen"][8, 1] < -0.015
    assert np.linalg.norm(d["jawOpen"][[51, 62, 30]], axis=1).max() < 1e-3
    assert (d["jawOpen"][[57, 66], 1] < -0.01).all()
    # mouthClose, used with jawOpen, brings the lower lip back to the upper one.
    lips_closed = _pose(sample_rig, jawOpen=1.0, mouthClose=1.0)[lm]
    assert abs(lips_closed[66, 1] - lips_closed[62, 1]) < abs(sample_rig.neutral[lm[66], 1] - sample_rig.neutral[lm[62], 1]) + 0.002
    # Brows, corners of the mouth, nose wings.
    assert (d["browInnerUp_L"][[22, 23], 1] > 0.002).all() and (d["browOuterUp_L"][[25, 26], 1] > 0.002).all()
    assert (d["browDown_L"][[22, 23, 24], 1] < -0.002).all()
    assert d["mouthSmile_L"][54, 0] > 0.003 and d["mouthSmile_L"][54, 1] > 0.003
    assert d["mouthFrown_L"][54, 1] < -0.003
    assert d["mouthPucker"][[51, 57], 2].min() > 0.004
    assert d["noseSneer_L"][35, 1] > 0.001
    # Sided shapes act on their side.
    v = sample_rig.neutral
    for i, name in enumerate(sample_rig.shape_names):
        if name[-2:] in ("_L", "_R"):
            mag = np.linalg.norm(sample_rig.deltas[i], axis=1)
            centroid_x = (mag * v[:, 0]).sum() / mag.sum()
            assert (centroid_x > 0.01) if name.endswith("_L") else (centroid_x < -0.01), name


def test_left_and_right_shapes_are_mirror_images(sample_rig):
    m = mirror_map(sample_rig)
    D = sample_rig.deltas
    for i, name in enumerate(sample_rig.shape_names):
        if name.endswith("_L"):
            j = sample_rig.shape_names.index(name[:-2] + "_R")
            assert np.array_equal(D[j], D[i][m] * FLIP.astype(np.float32)), name
        elif not name.endswith("_R"):
            assert np.allclose(D[i], D[i][m] * FLIP, atol=1e-9), name


def test_shapes_are_linearly_independent_at_markers(sample_rig):
    ids = np.unique(np.concatenate([sample_rig.landmarks["multipie68"], *sample_rig.regions.values()]))
    M = sample_rig.deltas[:, ids].reshape(sample_rig.n_shapes, -1).astype(np.float64)
    assert np.linalg.matrix_rank(M) == sample_rig.n_shapes
    s = np.linalg.svd(M, compute_uv=False)
    assert s[-1] / s[0] > 1e-3


def test_no_triangle_flips_under_the_shapes(sample_rig):
    v, t = sample_rig.neutral, sample_rig.triangles
    n0 = _face_normals(v, t)
    poses = [{n: 1.0} for n in SHAPE_NAMES if n != "mouthClose"]  # alone, mouthClose crosses the lips (as on ICT)
    poses += [{"jawOpen": 1.0, "mouthClose": 1.0}, {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0, "mouthSmile_L": 1.0,
                                                     "mouthSmile_R": 1.0, "cheekSquint_L": 1.0, "cheekSquint_R": 1.0}]
    for weights in poses:
        n1 = _face_normals(_pose(sample_rig, **weights), t)
        assert (np.einsum("ij,ij->i", n0, n1) > 0).all(), weights


def test_other_seeds_are_other_actors(sample_rig):
    other = make_sample_rig(seed=2)
    assert np.array_equal(other.triangles, sample_rig.triangles)
    assert np.array_equal(other.landmarks["multipie68"], sample_rig.landmarks["multipie68"])
    assert other.shape_names == sample_rig.shape_names
    gap = np.abs(other.neutral - sample_rig.neutral).max()
    assert 1e-4 < gap < 0.02
    dist, _ = cKDTree(other.neutral).query(other.neutral * FLIP)
    assert dist.max() < 1e-9
    assert _digest(make_sample_rig(seed=2)) == _digest(other)


def test_vertex_hint(sample_rig):
    small, big = make_sample_rig(n_vertices_hint=1500), make_sample_rig(n_vertices_hint=6000)
    assert small.n_vertices < sample_rig.n_vertices < big.n_vertices
    assert abs(big.n_vertices - 6000) < 300
    for rig in (small, big):
        assert np.unique(rig.landmarks["multipie68"]).size == 68
    with pytest.raises(MocapError, match="n_vertices_hint"):
        make_sample_rig(n_vertices_hint=100)


SAMPLES = Path(__file__).resolve().parents[1] / "samples"


def _load_script():
    spec = importlib.util.spec_from_file_location("make_sample", SAMPLES / "make_sample.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_make_sample_script_writes_readable_deterministic_files(tmp_path, sample_rig):
    script = _load_script()
    first = script.write_samples(tmp_path / "a")
    second = script.write_samples(tmp_path / "b")
    assert [p.name for p in first] == ["sample_rig.glb", "sample_rom.json", "sample_take.json", "sample_avatar.glb"]
    for a, b in zip(first, second):
        assert a.read_bytes() == b.read_bytes()
    assert first[0].stat().st_size < 1.5e6
    rig = read_rig(first[0])
    assert rig.shape_names == sample_rig.shape_names
    assert np.allclose(rig.neutral, sample_rig.neutral, atol=1e-7)
    assert np.array_equal(rig.deltas, sample_rig.deltas)
    assert np.array_equal(rig.landmarks["multipie68"], sample_rig.landmarks["multipie68"])
    assert set(rig.regions) >= set(sample_rig.regions)
    assert np.array_equal(mirror_map(rig), mirror_map(sample_rig))  # the grid travels in the glTF extras
    rom, take = read_curves(first[1]), read_curves(first[2])
    assert rom.n_frames == 1800 and take.n_frames == 600 and rom.shape_names == sample_rig.shape_names
    jaw, close = SHAPE_NAMES.index("jawOpen"), SHAPE_NAMES.index("mouthClose")
    for curves in (rom, take):
        assert curves.weights.min() >= 0 and curves.weights.max() <= 1
        assert (curves.weights[:, close] <= curves.weights[:, jaw]).all()
    exact = synth.rom(SHAPE_NAMES, seconds=60.0, seed=0).weights
    assert np.abs(rom.weights - exact).max() <= 1.0001e-4


def test_bundled_files_are_up_to_date(sample_rig):
    """samples/ must hold what make_sample.py writes now (run it after changing the generators)."""
    hint = "out of date: run python samples/make_sample.py"
    rig = read_rig(SAMPLES / "sample_rig.glb")
    assert np.allclose(rig.neutral, sample_rig.neutral, atol=1e-7), hint
    assert np.array_equal(rig.deltas, sample_rig.deltas), hint
    assert np.array_equal(rig.triangles, sample_rig.triangles), hint
    rom = read_curves(SAMPLES / "sample_rom.json")
    take = read_curves(SAMPLES / "sample_take.json")
    script = _load_script()
    assert np.array_equal(rom.weights, script._compact(synth.rom(SHAPE_NAMES, seconds=60.0, seed=0)).weights), hint
    assert np.array_equal(take.weights, script._compact(synth.performance(SHAPE_NAMES, seconds=20.0, seed=1)).weights), hint
