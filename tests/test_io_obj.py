"""Rigs from OBJ folders (ICT-FaceKit layout): parsing, triangulation, ranges, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocaptools.errors import ReadError
from mocaptools.io import read_rig
from mocaptools.io.obj import read_obj_folder

# A 3 x 3 grid of vertices (ids 0..8) with two quads, one triangle and one
# pentagon, plus two loose vertices (9, 10) that only the range tests cut off.
GRID = np.array([[x, y, 0.1 * x * y] for y in range(3) for x in range(3)] + [[5, 5, 5], [6, 6, 6]], dtype=float)
POLYGONS = [[0, 1, 4, 3], [1, 2, 5, 4], [3, 4, 7], [4, 5, 8, 7, 6]]


def fan(polygons: list[list[int]]) -> set[tuple[int, ...]]:
    return {(p[0], p[i], p[i + 1]) for p in polygons for i in range(1, len(p) - 1)}


def obj_text(verts: np.ndarray, polygons: list[list[int]] | None = POLYGONS, style: str = "full", eol: str = "\n") -> str:
    lines = ["# made by the test", "mtllib face.mtl", "o face"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in verts.tolist()]
    lines += ["vt 0.5 0.5"] * len(verts) + ["vn 0 0 1"] * len(verts)
    lines += ["g skin", "usemtl skin", "s 1"]
    for poly in polygons or []:
        if style == "full":
            refs = [f"{i + 1}/{i + 1}/{i + 1}" for i in poly]
        elif style == "normal":
            refs = [f"{i + 1}//{i + 1}" for i in poly]
        elif style == "negative":
            refs = [f"{i - len(verts)}/{i + 1}" for i in poly]
        else:
            refs = [str(i + 1) for i in poly]
        lines.append("f " + " ".join(refs))
    return eol.join(lines) + eol


def make_folder(root: Path, n_shapes: int = 3, seed: int = 0, style: str = "full") -> tuple[Path, np.ndarray]:
    """Neutral + shapes; returns the folder and the deltas (shapes in file-name order)."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    (root / "generic_neutral_mesh.obj").write_text(obj_text(GRID, style=style))
    deltas = rng.normal(scale=0.5, size=(n_shapes, len(GRID), 3))
    for k in range(n_shapes):
        (root / f"shape{k}_L.obj").write_text(obj_text(GRID + deltas[k], polygons=None if k else POLYGONS))
    return root, deltas


def test_reads_neutral_deltas_and_fan_triangles(tmp_path):
    folder, deltas = make_folder(tmp_path / "rig")
    rig = read_obj_folder(folder)
    assert rig.shape_names == ["shape0_L", "shape1_L", "shape2_L"]
    np.testing.assert_array_equal(rig.neutral, GRID)
    np.testing.assert_allclose(rig.deltas, deltas, atol=1e-6)  # float32 deltas
    assert {tuple(t) for t in rig.triangles.tolist()} == fan(POLYGONS)
    assert rig.n_triangles == 2 + 2 + 1 + 3
    assert rig.name == "rig" and rig.meta["neutral_file"] == "generic_neutral_mesh.obj"


@pytest.mark.parametrize("style", ["plain", "normal", "negative"])
def test_face_index_forms_give_the_same_triangles(tmp_path, style):
    folder, _ = make_folder(tmp_path / style, n_shapes=1, style=style)
    assert {tuple(t) for t in read_obj_folder(folder).triangles.tolist()} == fan(POLYGONS)


def test_crlf_files_and_read_rig_dispatch(tmp_path):
    folder = tmp_path / "crlf"
    folder.mkdir()
    (folder / "neutral.obj").write_text(obj_text(GRID, eol="\r\n"), newline="")
    (folder / "jawOpen.obj").write_text(obj_text(GRID * 2, eol="\r\n"), newline="")
    rig = read_rig(folder)
    assert rig.shape_names == ["jawOpen"]
    np.testing.assert_allclose(rig.deltas[0], GRID, atol=1e-6)
    assert rig.n_triangles == 8


def test_scale_turns_centimetres_into_metres(tmp_path):
    folder, deltas = make_folder(tmp_path / "cm")
    rig = read_obj_folder(folder, scale=0.01)
    np.testing.assert_allclose(rig.neutral, GRID * 0.01, rtol=1e-15)
    np.testing.assert_allclose(rig.deltas, deltas * 0.01, atol=1e-8)


def test_vertex_range_keeps_inner_triangles_and_renumbers(tmp_path):
    folder, deltas = make_folder(tmp_path / "range")
    rig = read_obj_folder(folder, vertices=(3, 9), landmarks={"lm": [4, 8]})
    np.testing.assert_array_equal(rig.neutral, GRID[3:9])
    np.testing.assert_allclose(rig.deltas, deltas[:, 3:9], atol=1e-6)
    inside = [p for p in POLYGONS if min(p) >= 3 and max(p) < 9]
    kept = {t for t in fan(POLYGONS) if min(t) >= 3 and max(t) < 9}
    assert inside == [[3, 4, 7], [4, 5, 8, 7, 6]]
    assert {tuple(t) for t in (rig.triangles + 3).tolist()} == kept
    np.testing.assert_array_equal(rig.landmarks["lm"], [1, 5])
    assert read_obj_folder(folder, vertices=slice(0, 9)).n_vertices == 9


def test_landmarks_from_a_json_file_and_a_list(tmp_path):
    folder, _ = make_folder(tmp_path / "lm")
    lm = tmp_path / "landmarks.json"
    lm.write_text(json.dumps({"multipie68": [0, 2, 8], "note": "0-indexed"}))
    assert read_obj_folder(folder, landmarks=lm).landmarks["multipie68"].tolist() == [0, 2, 8]
    assert read_obj_folder(folder, landmarks=[1, 7]).landmarks["multipie68"].tolist() == [1, 7]


def test_named_neutral_shape_filter_and_progress(tmp_path):
    folder, deltas = make_folder(tmp_path / "pick")
    (folder / "base.obj").write_text(obj_text(GRID))
    (folder / "identity000.obj").write_text(obj_text(GRID + 1))
    calls = []
    rig = read_obj_folder(folder, neutral="base.obj", shapes="shape*", progress=lambda d, t: calls.append((d, t)))
    assert rig.shape_names == ["shape0_L", "shape1_L", "shape2_L"]
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]
    # generic_neutral_mesh is an ordinary shape when another file is the neutral.
    rig = read_obj_folder(folder, neutral="base", shapes=["generic_neutral_mesh", "shape1_L"])
    np.testing.assert_allclose(rig.deltas[1], deltas[1], atol=1e-6)
    assert not rig.deltas[0].any()


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=3, max_size=3), min_size=3, max_size=12),
    st.data(),
)
def test_random_meshes_round_trip(tmp_path_factory, verts, data):
    verts = np.array(verts)
    P = len(verts)
    polygons = data.draw(st.lists(st.lists(st.integers(0, P - 1), min_size=3, max_size=6), max_size=8))
    style = data.draw(st.sampled_from(["full", "normal", "negative", "plain"]))
    folder = tmp_path_factory.mktemp("random")
    (folder / "neutral.obj").write_text(obj_text(verts, polygons, style))
    (folder / "a.obj").write_text(obj_text(verts * 0.5, None))
    rig = read_obj_folder(folder)
    np.testing.assert_array_equal(rig.neutral, verts)
    np.testing.assert_allclose(rig.deltas[0], -0.5 * verts, rtol=1e-6, atol=1e-9)
    assert rig.n_triangles == sum(len(p) - 2 for p in polygons)
    expected = [(p[0], p[i], p[i + 1]) for p in polygons for i in range(1, len(p) - 1)]
    assert [tuple(t) for t in rig.triangles.tolist()] == expected


# -- bad input -----------------------------------------------------------------
def test_vertex_count_mismatch_names_the_file(tmp_path):
    folder, _ = make_folder(tmp_path / "mismatch")
    (folder / "shape1_L.obj").write_text(obj_text(GRID[:-2], None))
    with pytest.raises(ReadError) as err:
        read_obj_folder(folder)
    assert str(err.value) == f"{folder / 'shape1_L.obj'}: 9 vertices, the neutral has 11"


def test_unparsable_vertex_line_gives_the_line_number(tmp_path):
    folder, _ = make_folder(tmp_path / "bad")
    text = obj_text(GRID + 1, None).replace("v 1.0 1.0 1.0", "v 1.0 oops 1.0", 1)
    (folder / "shape2_L.obj").write_text(text)
    with pytest.raises(ReadError, match=r"shape2_L\.obj: line 4: vertex coordinates are not numbers"):
        read_obj_folder(folder)


@pytest.mark.parametrize(
    "face, message",
    [("f 1 2 99", "line 40: face refers to a vertex outside 1..11"), ("f 1 2", "line 40: a face needs at least 3"),
     ("f 1 x 3", "line 40: face vertex indices are not integers"), ("f 0 1 2", "outside 1..11")],
)
def test_bad_faces(tmp_path, face, message):
    folder = tmp_path / "faces"
    folder.mkdir()
    (folder / "my_neutral.obj").write_text(obj_text(GRID, None) + face + "\n")
    with pytest.raises(ReadError, match=message) as err:
        read_obj_folder(folder)
    assert "my_neutral.obj" in str(err.value)


def test_short_vertex_line(tmp_path):
    folder = tmp_path / "short"
    folder.mkdir()
    (folder / "neutral.obj").write_text("v 1 2 3\nv 1 2\n")
    with pytest.raises(ReadError, match=r"neutral\.obj: line 2: a vertex needs x y z"):
        read_obj_folder(folder)


def test_missing_or_ambiguous_neutral(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ReadError, match="no .obj files") as err:
        read_obj_folder(empty)
    assert "empty" in str(err.value)
    (empty / "jawOpen.obj").write_text(obj_text(GRID))
    with pytest.raises(ReadError, match="no neutral OBJ"):
        read_obj_folder(empty)
    with pytest.raises(ReadError, match="no neutral OBJ named 'base'"):
        read_obj_folder(empty, neutral="base")
    (empty / "neutral_a.obj").write_text(obj_text(GRID))
    (empty / "neutral_b.obj").write_text(obj_text(GRID))
    with pytest.raises(ReadError, match="several OBJ files look like the neutral"):
        read_obj_folder(empty)
    with pytest.raises(ReadError, match="no such folder"):
        read_obj_folder(tmp_path / "absent")


@pytest.mark.parametrize("vertices", [(0, 12), (5, 5), (-1, 4), slice(0, 8, 2)])
def test_vertex_range_out_of_bounds(tmp_path, vertices):
    folder, _ = make_folder(tmp_path / "oob", n_shapes=1)
    with pytest.raises(ReadError) as err:
        read_obj_folder(folder, vertices=vertices)
    assert "generic_neutral_mesh.obj" in str(err.value)


def test_landmarks_outside_the_kept_range(tmp_path):
    folder, _ = make_folder(tmp_path / "lmout", n_shapes=1)
    with pytest.raises(ReadError, match="outside the kept range"):
        read_obj_folder(folder, vertices=(0, 9), landmarks=[2, 10])
    with pytest.raises(ReadError, match=r"outside \[0, 11\)"):
        read_obj_folder(folder, landmarks=[2, 11])
