"""glTF 2.0 rigs (morph targets) and curves (weights animations): reader, writer, validator."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pygltflib
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gltf_helpers import FACE_NAMES, Builder, avatar, grid_rig, patch_glb, read_glb, static_mesh
from gltf_validator import validate
from mocaptools import io
from mocaptools.curves import Curves
from mocaptools.errors import ReadError, WriteError
from mocaptools.io import gltf
from mocaptools.rig import Rig
from optional import missing

ROOT = Path(__file__).resolve().parents[1]


def assert_same_rig(a: Rig, b: Rig) -> None:
    """Equal up to the float32 storage of glTF."""
    np.testing.assert_array_equal(a.neutral, b.neutral.astype(np.float32))
    np.testing.assert_array_equal(a.triangles, b.triangles)
    np.testing.assert_array_equal(a.deltas, b.deltas)
    assert a.shape_names == b.shape_names
    assert a.name == b.name
    assert a.landmarks.keys() == b.landmarks.keys() and a.regions.keys() == b.regions.keys()
    for k in a.landmarks:
        np.testing.assert_array_equal(a.landmarks[k], b.landmarks[k])
    for k in a.regions:
        np.testing.assert_array_equal(a.regions[k], b.regions[k])


# -- real data -------------------------------------------------------------


def test_ict_actor_reads_with_its_annotations(shared_data):
    path = shared_data / "ict-facekit" / "actor_A.glb"
    rig = gltf.read_rig(path)
    assert (rig.n_vertices, rig.n_triangles, rig.n_shapes) == (11248, 22288, 53)
    assert rig.landmarks["multipie68"].shape == (68,)
    reference = json.loads((shared_data / "ict-facekit" / "landmarks.json").read_text())["multipie68"]
    np.testing.assert_array_equal(rig.landmarks["multipie68"], reference)
    np.testing.assert_array_equal(rig.regions["face"], np.arange(9409))
    assert rig.regions["narrow_face"].size == 6706
    assert rig.name == "actor_A" and rig.meta["units"] == "metres" and rig.meta["source"] == str(path)
    assert {"browInnerUp_L", "browInnerUp_R", "eyeBlink_L", "jawOpen"} <= set(rig.shape_names)
    # the README's fact: jawOpen moves the chin about 42 mm
    jaw = rig.deltas[rig.shape_index(["jawOpen"])[0]]
    assert 0.040 < np.linalg.norm(jaw, axis=1).max() < 0.045
    assert validate(path) == []


def test_ict_rig_round_trips_exactly(ict_rig, tmp_path):
    out = gltf.write_rig(ict_rig, tmp_path / "actor.glb")
    back = gltf.read_rig(out)
    assert_same_rig(back, ict_rig)
    assert back.meta["extras"]["identity_seed"] == ict_rig.meta["extras"]["identity_seed"]
    assert validate(out) == []


def test_registry_dispatches_glb_and_gltf(tmp_path):
    rig = grid_rig()
    for suffix in (".glb", ".gltf"):
        out = io.write_rig(rig, tmp_path / f"r{suffix}")
        assert_same_rig(io.read_rig(out), rig)


# -- writer round trips ----------------------------------------------------


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_write_read_round_trip(tmp_path, suffix):
    rig = grid_rig(seed=3, n_shapes=3)
    out = gltf.write_rig(rig, tmp_path / f"tiny{suffix}")
    assert out.exists() and not list(tmp_path.glob("*.part"))
    assert_same_rig(gltf.read_rig(out), rig)
    assert validate(out) == []


def test_written_structure_follows_the_conventions(tmp_path):
    rig = grid_rig(n_shapes=2)
    doc, blob = read_glb(gltf.write_rig(rig, tmp_path / "r.glb"))
    mesh = doc["meshes"][0]
    assert mesh["extras"]["targetNames"] == rig.shape_names and mesh["weights"] == [0.0, 0.0]
    prim = mesh["primitives"][0]
    pos = doc["accessors"][prim["attributes"]["POSITION"]]
    assert pos["componentType"] == 5126 and pos["min"] == rig.neutral.astype(np.float32).min(0).tolist()
    assert doc["accessors"][prim["indices"]]["componentType"] == 5125
    for t in prim["targets"]:
        acc = doc["accessors"][t["POSITION"]]
        assert acc["componentType"] == 5126 and len(acc["min"]) == 3 and len(acc["max"]) == 3
    assert all(bv["byteOffset"] % 4 == 0 for bv in doc["bufferViews"])
    assert doc["extras"]["landmarks"] == {"corners": [0, 2, 6, 8]} and doc["extras"]["regions"] == {"top": [6, 7, 8]}
    text = (gltf.write_rig(rig, tmp_path / "r.gltf")).read_text()
    assert json.loads(text)["buffers"][0]["uri"].startswith("data:application/octet-stream;base64,")


def test_writer_refuses_to_overwrite_its_source(tmp_path):
    path = gltf.write_rig(grid_rig(), tmp_path / "r.glb")
    rig = gltf.read_rig(path)
    with pytest.raises(WriteError, match="overwrite an input"):
        gltf.write_rig(rig, path)


names_st = st.lists(st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=1, max_size=10),
                    min_size=1, max_size=4, unique=True)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(names=names_st, n_vertices=st.integers(3, 12), n_tris=st.integers(1, 10),
       seed=st.integers(0, 2**32 - 1), suffix=st.sampled_from([".glb", ".gltf"]))
def test_round_trip_property(tmp_path_factory, names, n_vertices, n_tris, seed, suffix):
    rng = np.random.default_rng(seed)
    rig = Rig(rng.uniform(-1, 1, (n_vertices, 3)), rng.integers(0, n_vertices, (n_tris, 3)),
              rng.uniform(-0.1, 0.1, (len(names), n_vertices, 3)), names,
              {"lm": rng.choice(n_vertices, 2, replace=False)}, {"part": np.arange(n_vertices // 2), "none": []},
              name="r" + str(seed % 97))
    out = gltf.write_rig(rig, tmp_path_factory.mktemp("rt") / f"rig{suffix}")
    assert_same_rig(gltf.read_rig(out), rig)


# -- real-export structure: several meshes, node transforms, sparse, quantised ---------


@pytest.mark.parametrize("quantized", [False, True], ids=["float-interleaved", "KHR_mesh_quantization"])
@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_multi_mesh_face_in_world_coordinates(tmp_path, quantized, suffix):
    truth = avatar(tmp_path / f"avatar{suffix}", quantized=quantized)
    rig = gltf.read_rig(tmp_path / f"avatar{suffix}")
    world = truth["face_world"]
    A, t = world[:3, :3], world[:3, 3]
    assert rig.shape_names == FACE_NAMES  # 3 targets beat the teeth's 1, although teeth come first
    np.testing.assert_allclose(rig.neutral, truth["face_positions"] @ A.T + t, atol=1e-12)
    np.testing.assert_allclose(rig.deltas, truth["face_deltas"] @ A.T, atol=1e-8)
    np.testing.assert_array_equal(rig.triangles, truth["face_triangles"])
    assert rig.name == "avatar_test" and rig.meta["node"] == "face_node"
    np.testing.assert_array_equal(rig.landmarks["corners"], [0, 4, 7])
    np.testing.assert_array_equal(rig.regions["face"], np.arange(5))
    assert validate(tmp_path / f"avatar{suffix}") == []


def test_mesh_option_picks_another_mesh(tmp_path):
    truth = avatar(tmp_path / "avatar.glb")
    teeth = gltf.read_rig(tmp_path / "avatar.glb", mesh="teeth")
    world = truth["teeth_world"]
    assert teeth.shape_names == ["teethOpen"]  # names from the primitive's extras
    np.testing.assert_allclose(teeth.neutral, truth["teeth_positions"] @ world[:3, :3].T + world[:3, 3], atol=1e-12)
    np.testing.assert_allclose(teeth.deltas, truth["teeth_deltas"] @ world[:3, :3].T, atol=1e-8)
    # the top-level landmarks describe the face: skipped, and said so
    assert teeth.landmarks == {} and "landmarks['corners']" in teeth.meta["dropped_sets"]
    assert gltf.read_rig(tmp_path / "avatar.glb", mesh="face_node").shape_names == FACE_NAMES
    listing = r"avatar\.glb: no mesh named 'nose' \(meshes: 'teeth' \(1 morph targets\), 'face' \(3"
    with pytest.raises(ReadError, match=listing):
        gltf.read_rig(tmp_path / "avatar.glb", mesh="nose")


def test_mirroring_node_keeps_triangles_facing_out(tmp_path):
    rig = grid_rig()
    path = gltf.write_rig(rig, tmp_path / "r.glb")
    patch_glb(path, lambda d: d["nodes"][0].update(scale=[-1.0, 1.0, 1.0]), tmp_path / "m.glb")
    mirrored = gltf.read_rig(tmp_path / "m.glb")
    np.testing.assert_allclose(mirrored.neutral, rig.neutral * [-1, 1, 1], atol=1e-7)
    np.testing.assert_allclose(mirrored.deltas, rig.deltas * np.float32([-1, 1, 1]))

    def normals(r):
        v = r.neutral[r.triangles]
        return np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])

    np.testing.assert_allclose(normals(mirrored) * [-1, 1, 1], normals(rig), atol=1e-7)


@pytest.mark.parametrize("dtype,divisor", [(np.int8, 127), (np.uint8, 255), (np.int16, 32767), (np.uint16, 65535)])
def test_normalized_components_dequantise_per_spec(tmp_path, dtype, divisor):
    info = np.iinfo(dtype)
    raw = np.array([[info.min, 0, info.max], [1, info.max // 2, info.min + 1], [3, 2, 1]], dtype=dtype)
    b = Builder()
    pos = b.accessor(raw, normalized=True, bounds=True)
    delta = b.accessor(raw[::-1].copy(), normalized=True, bounds=True)
    b.gltf.meshes = [pygltflib.Mesh(primitives=[pygltflib.Primitive(
        attributes=pygltflib.Attributes(POSITION=pos), targets=[{"POSITION": delta}])])]
    b.gltf.nodes, b.gltf.scenes = [pygltflib.Node(mesh=0)], [pygltflib.Scene(nodes=[0])]
    rig = gltf.read_rig(b.save(tmp_path / "n.glb"))
    np.testing.assert_allclose(rig.neutral, np.maximum(raw / divisor, -1.0))
    np.testing.assert_allclose(rig.deltas[0], np.maximum(raw[::-1] / divisor, -1.0), rtol=1e-6)
    assert rig.shape_names == ["target_0"]


def test_sparse_over_a_base_view_with_byte_offset(tmp_path):
    b = Builder()
    pos = b.accessor(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=np.float32), bounds=True)
    base = np.arange(12, dtype=np.float32).reshape(4, 3) / 100
    values = np.array([[9, 9, 9], [7, 7, 7]], dtype=np.float32)
    tgt = b.sparse(4, np.array([1, 3], dtype=np.uint16), values, base=base,
                   bounds=([0.0, 0.01, 0.02], [9.0, 9.0, 9.0]))
    b.gltf.meshes = [pygltflib.Mesh(primitives=[pygltflib.Primitive(
        attributes=pygltflib.Attributes(POSITION=pos), indices=b.accessor(np.array([0, 1, 2, 1, 3, 2], np.uint32)),
        targets=[{"POSITION": tgt}])])]
    b.gltf.nodes, b.gltf.scenes = [pygltflib.Node(mesh=0)], [pygltflib.Scene(nodes=[0])]
    path = b.save(tmp_path / "sparse.gltf")
    expected = base.copy()
    expected[[1, 3]] = values
    np.testing.assert_array_equal(gltf.read_rig(path).deltas[0], expected)
    assert validate(path) == []


def test_shared_vertex_buffer_primitives_are_not_duplicated(tmp_path):
    b = Builder()
    pos = b.accessor(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=np.float32), bounds=True)
    tgt = b.accessor(np.full((4, 3), 0.5, dtype=np.float32), bounds=True)
    prims = [pygltflib.Primitive(attributes=pygltflib.Attributes(POSITION=pos), targets=[{"POSITION": tgt}],
                                 indices=b.accessor(np.array(ids, dtype=np.uint8)))
             for ids in ([0, 1, 2], [1, 3, 2])]
    b.gltf.meshes = [pygltflib.Mesh(primitives=prims, extras={"targetNames": ["up"]})]
    b.gltf.nodes, b.gltf.scenes = [pygltflib.Node(mesh=0)], [pygltflib.Scene(nodes=[0])]
    rig = gltf.read_rig(b.save(tmp_path / "shared.glb"))
    assert rig.n_vertices == 4
    np.testing.assert_array_equal(rig.triangles, [[0, 1, 2], [1, 3, 2]])


def test_external_bin_next_to_gltf(tmp_path):
    rig = grid_rig()
    doc, blob = read_glb(gltf.write_rig(rig, tmp_path / "r.glb"))
    doc["buffers"][0]["uri"] = "r%20data.bin"
    (tmp_path / "r data.bin").write_bytes(blob)
    (tmp_path / "ext.gltf").write_text(json.dumps(doc))
    assert_same_rig(gltf.read_rig(tmp_path / "ext.gltf"), rig)
    (tmp_path / "r data.bin").unlink()
    with pytest.raises(ReadError, match=r"ext\.gltf: buffer 0 file 'r%20data\.bin' not found"):
        gltf.read_rig(tmp_path / "ext.gltf")


def test_sidecar_landmarks(tmp_path):
    rig = grid_rig()
    path = gltf.write_rig(rig, tmp_path / "face.glb")
    (tmp_path / "face.landmarks.json").write_text(json.dumps({"multipie68": [1, 3, 5]}))
    auto = gltf.read_rig(path)
    np.testing.assert_array_equal(auto.landmarks["multipie68"], [1, 3, 5])
    assert "corners" in auto.landmarks and auto.meta["landmarks_file"].endswith("face.landmarks.json")
    other = tmp_path / "lm.json"
    other.write_text(json.dumps({"landmarks": {"corners": [4]}, "regions": {"top": [0, 1]}}))
    explicit = gltf.read_rig(path, landmarks=other)
    np.testing.assert_array_equal(explicit.landmarks["corners"], [4])
    np.testing.assert_array_equal(explicit.regions["top"], [0, 1])
    other.write_text(json.dumps({"multipie68": [1, 99]}))
    with pytest.raises(ReadError, match=r"lm\.json: landmarks\['multipie68'\] has vertex ids outside \[0, 9\)"):
        gltf.read_rig(path, landmarks=other)


# -- curves ------------------------------------------------------------------


def _curves(n_frames=40, fps=60.0, names=None, seed=0):
    rng = np.random.default_rng(seed)
    names = names or grid_rig().shape_names
    tc = [f"00:00:{i // 60:02d}:{i % 60:02d}.000" for i in range(n_frames)]
    ch = {"HeadYaw": rng.normal(size=n_frames), "LeftEyePitch": rng.normal(size=n_frames)}
    return Curves(rng.uniform(0, 1, (n_frames, len(names))), names, fps, tc, ch, {"source": "take.csv"})


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_curves_round_trip_through_animation(tmp_path, suffix):
    rig, curves = grid_rig(), _curves()
    out = gltf.write_curves(curves, tmp_path / f"anim{suffix}", rig=rig)
    back = gltf.read_curves(out)
    np.testing.assert_allclose(back.weights, curves.weights, atol=1e-6)
    assert back.fps == 60.0 and back.shape_names == rig.shape_names and back.timecode == curves.timecode
    for k, v in curves.channels.items():
        np.testing.assert_array_equal(back.channels[k], v)
    assert back.meta["derived_from"] == "take.csv"
    assert validate(out) == []
    assert_same_rig(gltf.read_rig(out), rig)  # the file is also the rig


def test_channels_are_kept_bit_for_bit_nan_and_inf_included(tmp_path):
    rig, curves = grid_rig(), _curves(n_frames=6)
    curves.channels["HeadYaw"][[1, 4]] = [np.nan, np.inf]
    out = gltf.write_curves(curves, tmp_path / "a.glb", rig=rig)
    doc, _ = read_glb(out)
    assert all(isinstance(v, str) for v in doc["animations"][0]["extras"]["channels"].values())  # not decimal lists
    back = gltf.read_curves(out)
    for k, v in curves.channels.items():
        assert back.channels[k].tobytes() == v.tobytes()


def test_channels_written_as_json_lists_still_read(tmp_path):
    """Files written before the base64 samples: a list per channel, null where the value was not finite."""
    rig, curves = grid_rig(), _curves(n_frames=5)
    out = gltf.write_curves(curves, tmp_path / "a.glb", rig=rig)

    def as_lists(doc):
        doc["animations"][0]["extras"]["channels"] = {"HeadYaw": [0.5, None, -1.25, 2.0, 3.0], "Short": [1.0, 2.0]}

    back = gltf.read_curves(patch_glb(out, as_lists))
    np.testing.assert_array_equal(back.channels["HeadYaw"], [0.5, np.nan, -1.25, 2.0, 3.0])
    assert "Short" not in back.channels  # not one value per frame: left out, as before


def test_malformed_channels_are_left_out_not_a_traceback(tmp_path):
    rig, curves = grid_rig(), _curves(n_frames=5)
    out = gltf.write_curves(curves, tmp_path / "a.glb", rig=rig)
    bad = {"NotBase64": "%%%", "Ragged": "AAAA", "Text": ["a", "b", "c", "d", "e"], "Nested": {"x": 1}, "Number": 3}

    def corrupt(doc):
        doc["animations"][0]["extras"]["channels"] = dict(bad, HeadYaw=doc["animations"][0]["extras"]["channels"]["HeadYaw"])

    back = gltf.read_curves(patch_glb(out, corrupt))
    assert set(back.channels) == {"HeadYaw"}
    np.testing.assert_array_equal(back.channels["HeadYaw"], curves.channels["HeadYaw"])

    def not_a_mapping(doc):
        doc["animations"][0]["extras"]["channels"] = ["HeadYaw"]

    assert gltf.read_curves(patch_glb(out, not_a_mapping)).channels == {}


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), max_size=50))
def test_channel_samples_round_trip_exactly(values):
    from mocaptools.io.gltf.container import _samples_of, _samples_text

    x = np.asarray(values, dtype=np.float64)
    text = _samples_text(x)
    json.dumps(text)  # plain ASCII
    assert _samples_of(json.loads(json.dumps(text))).tobytes() == x.tobytes()


def test_animation_structure_plays_in_blender(tmp_path):
    rig, curves = grid_rig(), _curves(n_frames=5, fps=25.0)
    doc, _ = read_glb(gltf.write_curves(curves, tmp_path / "a.glb", rig=rig))
    (anim,) = doc["animations"]
    (channel,) = anim["channels"]
    sampler = anim["samplers"][channel["sampler"]]
    assert channel["target"] == {"node": 0, "path": "weights"} and doc["nodes"][0]["mesh"] == 0
    assert sampler["interpolation"] == "LINEAR"
    t_in, t_out = doc["accessors"][sampler["input"]], doc["accessors"][sampler["output"]]
    assert t_in["count"] == 5 and t_in["min"] == [0.0] and t_in["max"] == [pytest.approx(4 / 25)]
    assert t_out["count"] == 5 * rig.n_shapes and t_out["componentType"] == 5126
    assert anim["extras"]["fps"] == 25.0


def test_curves_are_conformed_to_the_rig(tmp_path):
    rig = grid_rig(n_shapes=3)
    rig = Rig(rig.neutral, rig.triangles, rig.deltas, ["eyeBlink_L", "eyeBlink_R", "jawOpen"])
    curves = _curves(names=["EyeBlinkLeft", "JawOpen", "EyeBlinkRight", "TongueOut"])
    back = gltf.read_curves(gltf.write_curves(curves, tmp_path / "a.glb", rig=rig))
    np.testing.assert_allclose(back.weights, curves.weights[:, [0, 2, 1]], atol=1e-6)
    assert back.meta["source_shape_names"] == curves.shape_names


def test_write_curves_needs_a_rig(tmp_path):
    with pytest.raises(WriteError, match=r"a\.glb: .*pass --rig"):
        gltf.write_curves(_curves(), tmp_path / "a.glb")
    assert not (tmp_path / "a.glb").exists()


def _keyed_animation(path, times, output, interpolation, *, extras=None, n_targets=2):
    """A one-triangle rig animated by a hand-made sampler (no mocaptools writer)."""
    b = Builder()
    pos = b.accessor(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32), bounds=True)
    targets = [{"POSITION": b.accessor(np.full((3, 3), 0.1 * (k + 1), dtype=np.float32), bounds=True)}
               for k in range(n_targets)]
    b.gltf.meshes = [pygltflib.Mesh(primitives=[pygltflib.Primitive(
        attributes=pygltflib.Attributes(POSITION=pos), targets=targets)],
        extras={"targetNames": ["a", "b"][:n_targets]})]
    b.gltf.nodes, b.gltf.scenes = [pygltflib.Node(mesh=0)], [pygltflib.Scene(nodes=[0])]
    t_in = b.accessor(np.asarray(times, dtype=np.float32), bounds=True)
    t_out = b.accessor(np.asarray(output, dtype=np.float32).ravel())
    b.gltf.animations = [
        pygltflib.Animation(name="blink", samplers=[], channels=[]),
        pygltflib.Animation(name="talk", extras=extras or {},
                            samplers=[pygltflib.AnimationSampler(input=t_in, output=t_out,
                                                                 interpolation=interpolation)],
                            channels=[pygltflib.AnimationChannel(
                                sampler=0, target=pygltflib.AnimationChannelTarget(node=0, path="weights"))]),
    ]
    return b.save(path)


@pytest.mark.parametrize("fps", [24.0, 29.97, 30000 / 1001, 30.0, 59.94, 120.0, 47.123456])
def test_fps_from_key_spacing(tmp_path, fps):
    n = 200
    W = np.linspace(0, 1, n * 2).reshape(n, 2)
    curves = gltf.read_curves(_keyed_animation(tmp_path / "k.glb", np.arange(n) / fps + 3.0, W, "LINEAR"))
    assert curves.fps == round(fps, 6) and curves.n_frames == n
    np.testing.assert_allclose(curves.weights, W, atol=1e-7)
    assert curves.meta["start_time"] == pytest.approx(3.0) and curves.meta["animation"] == "talk"


def test_cubicspline_takes_values_and_step_is_read(tmp_path):
    values = np.array([[0.0, 1.0], [0.5, 0.25], [1.0, 0.0]])
    tangents = np.full_like(values, 7.0)
    packed = np.stack([tangents, values, -tangents], axis=1)  # in-tangent, value, out-tangent per key
    cubic = gltf.read_curves(_keyed_animation(tmp_path / "c.glb", [0, 0.1, 0.2], packed, "CUBICSPLINE"))
    np.testing.assert_allclose(cubic.weights, values, atol=1e-7)
    assert cubic.fps == 10.0 and cubic.meta["interpolation"] == "CUBICSPLINE"
    step = gltf.read_curves(_keyed_animation(tmp_path / "s.glb", [0, 0.1, 0.2], values, "STEP"))
    np.testing.assert_allclose(step.weights, values, atol=1e-7)


def test_irregular_keys_are_resampled_with_the_sampler(tmp_path):
    values = np.array([[0.0, 1.0], [0.5, 0.0], [1.0, 1.0]])
    path = _keyed_animation(tmp_path / "i.glb", [0.0, 0.1, 0.3], values, "LINEAR", extras={"fps": 10.0})
    curves = gltf.read_curves(path)
    np.testing.assert_allclose(curves.weights, [[0, 1], [0.5, 0], [0.75, 0.5], [1, 1]], atol=1e-6)
    assert curves.meta["resampled_from_keys"] == 3
    step = gltf.read_curves(_keyed_animation(tmp_path / "j.glb", [0.0, 0.1, 0.3], values, "STEP", extras={"fps": 10.0}))
    np.testing.assert_allclose(step.weights, [[0, 1], [0.5, 0], [0.5, 0], [1, 1]], atol=1e-6)


def test_curves_errors(tmp_path):
    rig_file = gltf.write_rig(grid_rig(), tmp_path / "still.glb")
    with pytest.raises(ReadError, match=r"still\.glb: has no animation"):
        gltf.read_curves(rig_file)
    path = _keyed_animation(tmp_path / "k.glb", [0, 0.1], np.zeros((2, 2)), "LINEAR")
    with pytest.raises(ReadError, match=r"k\.glb: no animation named 'sing' \(animations: blink, talk\)"):
        gltf.read_curves(path, animation="sing")
    with pytest.raises(ReadError, match=r"k\.glb: has no animation with a morph-target 'weights' channel"):
        gltf.read_curves(path, animation="blink")
    short = _keyed_animation(tmp_path / "short.glb", [0, 0.1, 0.2], np.zeros(5), "LINEAR")
    with pytest.raises(ReadError, match=r"short\.glb: animation 1 has 5 weight values for 3 keys × 2 targets"):
        gltf.read_curves(short)
    assert any("output has 5 values, expected 3 keys × 2 targets = 6" in p for p in validate(short))


def test_live_link_csv_through_gltf_keeps_everything(shared_data, ict_rig, tmp_path):
    assert "csv" in io.formats(), "the built-in csv format must be registered"
    take = io.read_curves(shared_data / "curves" / "livelinkface_short_take.csv")
    back = gltf.read_curves(gltf.write_curves(take, tmp_path / "take.glb", rig=ict_rig))
    expected = take.conform(ict_rig.shape_names)
    np.testing.assert_allclose(back.weights, expected.weights, atol=1e-6)
    assert back.fps == take.fps and back.timecode == take.timecode and back.n_frames == 328
    assert back.channels.keys() == take.channels.keys()
    for k, v in take.channels.items():
        np.testing.assert_array_equal(back.channels[k], v)
    assert back.meta["source_shape_names"] == take.shape_names


# -- validator -----------------------------------------------------------------


def test_validate_finds_deliberate_breakage(tmp_path):
    good = gltf.write_curves(_curves(), tmp_path / "good.glb", rig=grid_rig())
    assert validate(good) == []

    def misalign(doc):
        doc["accessors"][0]["byteOffset"] = 2
        doc["bufferViews"][2]["byteOffset"] += 1

    def drop_bounds(doc):
        del doc["accessors"][0]["min"], doc["accessors"][0]["max"]
        sampler = doc["animations"][0]["samplers"][0]
        del doc["accessors"][sampler["input"]]["min"]

    def shrink_bounds(doc):
        doc["accessors"][2]["max"] = [0.0, 0.0, 0.0]

    def bad_indices(doc):
        doc["accessors"][1]["count"] = 3
        doc["bufferViews"][1]["byteLength"] = 12
        doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]["count"] = 2
        doc["asset"]["version"] = "2.1"

    found = {f.__name__: validate(patch_glb(good, f, tmp_path / f"{f.__name__}.glb"))
             for f in (misalign, drop_bounds, shrink_bounds, bad_indices)}
    assert any("accessors[0] byteOffset 2 (+ bufferView 0) is not a multiple of its component size 4" in p
               for p in found["misalign"])
    assert any("bufferViews[2] byteOffset" in p and "not 4-byte aligned" in p for p in found["misalign"])
    assert any("accessors[0] (meshes[0].primitives[0] POSITION) has no min/max" in p for p in found["drop_bounds"])
    assert any("samplers[0] input accessor" in p and "has no min/max" in p for p in found["drop_bounds"])
    assert any("accessors[2]" in p and "values outside its min/max" in p for p in found["shrink_bounds"])
    assert any("indices reach" in p and "for 2 vertices" in p for p in found["bad_indices"])
    assert any("asset.version is '2.1'" in p for p in found["bad_indices"])


def test_validate_reports_unreadable_files(tmp_path):
    (tmp_path / "x.glb").write_text("hello")
    (problem,) = validate(tmp_path / "x.glb")
    assert "x.glb: not a binary glTF" in problem


def _khronos_validator() -> tuple[str, Path]:
    node = shutil.which("node")
    if node is None:
        missing("gltf-validator", "node is not installed (optional Khronos glTF-Validator check)")
    for base in filter(None, (os.environ.get("GLTF_VALIDATOR_DIR"), str(ROOT.parent / "node-tools"))):
        if (Path(base) / "node_modules" / "gltf-validator").is_dir():
            return node, Path(base) / "node_modules"
    missing("gltf-validator", "npm package gltf-validator not found (npm install --prefix ../node-tools "
            "gltf-validator, or set GLTF_VALIDATOR_DIR)")


KHRONOS_SCRIPT = """
const validator = require('gltf-validator');
const fs = require('fs');
const data = new Uint8Array(fs.readFileSync(process.argv[2]));
validator.validateBytes(data, {maxIssues: 20}).then(r => {
  process.stdout.write(JSON.stringify({errors: r.issues.numErrors, warnings: r.issues.numWarnings,
                                       messages: r.issues.messages.filter(m => m.severity < 2)}));
}).catch(e => { process.stderr.write(String(e)); process.exit(3); });
"""


@pytest.mark.parametrize("kind", ["rig.glb", "rig.gltf", "curves.glb", "avatar-quantized.glb"])
def test_khronos_validator_accepts_our_files(tmp_path, kind):
    node, modules = _khronos_validator()
    rig = grid_rig()
    if kind.startswith("rig"):
        path = gltf.write_rig(rig, tmp_path / kind)
    elif kind.startswith("curves"):
        path = gltf.write_curves(_curves(n_frames=8), tmp_path / kind, rig=rig)
    else:
        path = tmp_path / kind
        avatar(path, quantized=True)
    script = tmp_path / "validate.js"
    script.write_text(KHRONOS_SCRIPT)
    run = subprocess.run([node, str(script), str(path)], capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, NODE_PATH=str(modules)))
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    assert (report["errors"], report["warnings"]) == (0, 0), report["messages"]


# -- bad input ------------------------------------------------------------------


def test_truncated_glb(tmp_path):
    data = gltf.write_rig(grid_rig(), tmp_path / "r.glb").read_bytes()
    for cut in (10, 30, len(data) // 2, len(data) - 1):
        (tmp_path / "cut.glb").write_bytes(data[:cut])
        with pytest.raises(ReadError, match=r"cut\.glb: truncated GLB file"):
            gltf.read_rig(tmp_path / "cut.glb")


def test_text_file_named_glb(tmp_path):
    (tmp_path / "notes.glb").write_text("these are not the meshes you are looking for\n")
    with pytest.raises(ReadError, match=r"notes\.glb: not a binary glTF file \(starts with b'thes'"):
        gltf.read_rig(tmp_path / "notes.glb")
    (tmp_path / "notes.gltf").write_text("{not json")
    with pytest.raises(ReadError, match=r"notes\.gltf: not a glTF file: invalid JSON \(line 1 column 2"):
        gltf.read_rig(tmp_path / "notes.gltf")


def test_no_morph_targets(tmp_path):
    path = static_mesh(tmp_path / "static.glb")
    with pytest.raises(ReadError, match=r"static\.glb: has no morph targets: not a blendshape rig"):
        gltf.read_rig(path)
    with pytest.raises(ReadError, match=r"static\.glb: mesh 'static' has no morph targets"):
        gltf.read_rig(path, mesh="static")


def test_bad_json_chunk_and_short_buffer(tmp_path):
    data = bytearray(gltf.write_rig(grid_rig(), tmp_path / "r.glb").read_bytes())
    data[20] = ord("[")  # the JSON chunk's opening brace
    data[21] = ord("]")
    (tmp_path / "badjson.glb").write_bytes(bytes(data))
    with pytest.raises(ReadError, match=r"badjson\.glb: bad JSON chunk"):
        gltf.read_rig(tmp_path / "badjson.glb")
    patch_glb(tmp_path / "r.glb", lambda d: d["buffers"][0].update(byteLength=10**6), tmp_path / "short.glb")
    with pytest.raises(ReadError, match=r"short\.glb: buffer 0 is too short: \d+ bytes, byteLength says 1000000"):
        gltf.read_rig(tmp_path / "short.glb")
    patch_glb(tmp_path / "r.glb", lambda d: d["bufferViews"][0].update(byteLength=8), tmp_path / "view.glb")
    with pytest.raises(ReadError, match=r"view\.glb: accessor 0 \(mesh 'face' POSITION\) needs 108 bytes of bufferView"):
        gltf.read_rig(tmp_path / "view.glb")


@pytest.mark.parametrize("change,message", [
    ({"asset": {"version": "1.0"}}, r"glTF version 1\.0; only 2\.0 is supported"),
    ({"asset": {}}, r"no asset\.version"),
    ({"extensionsUsed": ["EXT_meshopt_compression"], "extensionsRequired": ["EXT_meshopt_compression"]},
     r"requires unsupported glTF extension EXT_meshopt_compression \(meshopt-compressed buffers\)"),
    ({"extensionsRequired": ["KHR_draco_mesh_compression", "KHR_materials_unlit"]},
     r"requires unsupported glTF extension KHR_draco_mesh_compression \(Draco"),
])
def test_version_and_required_extensions(tmp_path, change, message):
    path = patch_glb(gltf.write_rig(grid_rig(), tmp_path / "r.glb"), lambda d: d.update(change), tmp_path / "x.glb")
    with pytest.raises(ReadError, match=r"x\.glb: " + message):
        gltf.read_rig(path)


def test_render_only_required_extension_is_fine(tmp_path):
    path = patch_glb(gltf.write_rig(grid_rig(), tmp_path / "r.glb"),
                     lambda d: d.update(extensionsUsed=["KHR_materials_unlit"],
                                        extensionsRequired=["KHR_materials_unlit"]),
                     tmp_path / "x.glb")
    assert gltf.read_rig(path).n_shapes == 3


def test_strip_mode_and_target_without_position(tmp_path):
    strip = static_mesh(tmp_path / "strip.glb", mode=5, target={"POSITION": "accessor"})
    with pytest.raises(ReadError, match=r"strip\.glb: mesh 'static' primitive 0 has mode 5 \(TRIANGLE_STRIP\)"):
        gltf.read_rig(strip)
    normals = static_mesh(tmp_path / "normals.glb", target={"NORMAL": "accessor"})
    with pytest.raises(ReadError, match=r"normals\.glb: mesh 'static' morph target 0 has no POSITION deltas"):
        gltf.read_rig(normals)
    assert gltf.read_rig(static_mesh(tmp_path / "ok.glb", target={"POSITION": "accessor"})).n_shapes == 1


def test_wrong_target_name_count(tmp_path):
    path = patch_glb(gltf.write_rig(grid_rig(), tmp_path / "r.glb"),
                     lambda d: d["meshes"][0]["extras"].update(targetNames=["a", "b"]), tmp_path / "x.glb")
    with pytest.raises(ReadError, match=r"x\.glb: mesh 'face' lists 2 targetNames for 3 morph targets"):
        gltf.read_rig(path)


def test_malformed_structure_is_one_line(tmp_path):
    path = patch_glb(gltf.write_rig(grid_rig(), tmp_path / "r.glb"),
                     lambda d: d["accessors"][0].update(sparse=5), tmp_path / "x.glb")
    with pytest.raises(ReadError, match=r"x\.glb: malformed glTF \(AttributeError"):
        gltf.read_rig(path)
    assert any("malformed structure" in p for p in validate(path))


def test_images_of_a_rig_source_decode_data_uris_and_confined_files(tmp_path):
    """The image copy of ``write_curves(rig=...)`` (a latent NameError before the glTF package split: no imports)."""
    from types import SimpleNamespace

    from mocaptools.io.gltf.write import _image_bytes

    src = SimpleNamespace(path=tmp_path / "face.gltf", error=lambda m: ReadError(f"face.gltf: {m}"))
    assert _image_bytes(src, 0, "data:image/png;base64,iVBORw==") == (b"\x89PNG", "image/png")
    assert _image_bytes(src, 0, "data:image/webp,a%20b") == (b"a b", "image/webp")
    with pytest.raises(ReadError, match="image 3 has a bad data URI"):
        _image_bytes(src, 3, "data:image/png;base64,!!")
    (tmp_path / "skin tex.jpg").write_bytes(b"jpg")
    assert _image_bytes(src, 1, "skin%20tex.jpg") == (b"jpg", "image/jpeg")
    with pytest.raises(ReadError, match="points outside the glTF's folder"):
        _image_bytes(src, 2, "../x.png")
