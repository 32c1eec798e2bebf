"""Placement templates: JSON with mm and landmark distances, glTF spheres, PNG sheets, static C3D."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mocaptools.errors import LayoutError
from mocaptools.layout import Layout, vertex_markers
from mocaptools.layout.empirical import place
from mocaptools.layout.template import marker_table, static_take, write_template


@pytest.fixture(scope="module")
def files(sample_rig, tmp_path_factory):
    lay = place("man30-like", sample_rig)
    out = tmp_path_factory.mktemp("template")
    return lay, write_template(lay, sample_rig, out)


def test_json_has_positions_in_mm_and_nearest_landmarks(files, sample_rig):
    lay, f = files
    data = json.loads(f.layout.read_text())
    assert Layout.load(f.layout).labels == lay.labels
    P = lay.positions(sample_rig) * 1e3
    L = sample_rig.landmark_positions() * 1e3
    for entry, p in zip(data["markers"], P):
        np.testing.assert_allclose(entry["position_mm"], p, atol=0.006)
        near = entry["nearest_landmarks"]
        assert len(near) == 3
        d = np.linalg.norm(L - p, axis=1)
        assert [n["landmark"] for n in near] == list(np.argsort(d, kind="stable")[:3])
        assert near[0]["distance_mm"] == pytest.approx(d.min(), abs=0.06)
        assert f"({near[0]['landmark']})" in near[0]["name"] and near[0]["name"] in entry["how_to_find"]
    assert data["template"]["units"].startswith("mm")


def test_gltf_has_the_face_and_one_named_sphere_per_marker(files, sample_rig):
    import pygltflib

    lay, f = files
    doc = pygltflib.GLTF2().load(str(f.gltf))
    names = [n.name for n in doc.nodes]
    assert names == ["face"] + lay.labels
    P = lay.positions(sample_rig)
    for node, p, m in zip(doc.nodes[1:], P, lay.markers):
        np.testing.assert_allclose(node.translation, p, atol=1e-9)
        assert doc.meshes[node.mesh].name == f"marker_{m.role}"
    face = doc.meshes[doc.nodes[0].mesh].primitives[0]
    assert doc.accessors[face.attributes.POSITION].count == sample_rig.n_vertices


def test_static_c3d_reads_back_in_ezc3d_with_labels_and_positions(files, sample_rig):
    import ezc3d

    lay, f = files
    c = ezc3d.c3d(str(f.c3d))
    labels = c["parameters"]["POINT"]["LABELS"]["value"]
    assert [s.strip() for s in labels] == lay.labels
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == 100.0
    assert c["parameters"]["POINT"]["UNITS"]["value"][0].strip() == "mm"
    pts = c["data"]["points"][:3]  # (3, K, frames), mm
    assert pts.shape[2] == 100
    expected = lay.positions(sample_rig) * 1e3
    np.testing.assert_allclose(pts[:, :, 0].T, expected, atol=1e-3)
    np.testing.assert_allclose(pts[:, :, -1].T, expected, atol=1e-3)


def test_png_sheets_are_images_of_a_shaded_face(files):
    import matplotlib.image as mpimg

    _, f = files
    for path in (f.front, f.side):
        img = mpimg.imread(path)
        assert img.shape[0] > 1000 and img.shape[1] > 1000
        grey = img[..., :3].mean(-1)
        assert (grey < 0.95).mean() > 0.1  # the face covers a good part of the sheet
        assert grey.std() > 0.1  # shading, not a flat blank
        red = (img[..., 0] > 0.6) & (img[..., 1] < 0.3) & (img[..., 2] < 0.3)
        assert red.sum() > 500  # markers, leader lines and labels are drawn


def test_template_marker_table_without_landmarks_and_bad_layout(sample_rig, tmp_path):
    from mocaptools.rig import Rig

    bare = Rig(sample_rig.neutral, sample_rig.triangles, sample_rig.deltas, sample_rig.shape_names, {}, {}, "bare")
    lay = vertex_markers(bare, np.array([10, 200, 900]))
    rows = marker_table(lay, bare)
    assert [r["name"] for r in rows] == lay.labels and "nearest_landmarks" not in rows[0]
    take = static_take(lay, bare)
    assert take.positions.shape == (100, 3, 3) and take.rate == 100.0
    wrong = Layout([m for m in lay.markers], "wrong")
    wrong.markers[0].triangle = 10**6
    with pytest.raises(LayoutError, match="refer to triangles beyond"):
        write_template(wrong, bare, tmp_path / "out")
    assert not (tmp_path / "out").exists()
