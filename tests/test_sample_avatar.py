"""The sample avatar (multi-mesh, skinned, textured, no landmarks) through the whole CLI with default options."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from gltf_helpers import patch_glb, read_glb
from gltf_validator import validate
from optional import missing, required
from scipy.spatial.transform import Rotation

from mocaptools.cli.main import cli
from mocaptools.io import read_curves, read_rig
from mocaptools.sample import AVATAR_VISEME, make_sample_rig, write_sample_avatar

ROOT = Path(__file__).resolve().parents[1]
AVATAR = ROOT / "samples" / "sample_avatar.glb"
KHRONOS = """
const validator = require('gltf-validator');
const data = new Uint8Array(require('fs').readFileSync(process.argv[2]));
validator.validateBytes(data, {maxIssues: 20}).then(r => process.stdout.write(JSON.stringify(
  {errors: r.issues.numErrors, warnings: r.issues.numWarnings, messages: r.issues.messages.filter(m => m.severity < 2)})));
"""


def run(*args) -> str:
    res = CliRunner().invoke(cli, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    return res.output


def _khronos(path: Path, tmp: Path) -> dict | None:
    """Khronos glTF-Validator's verdict, or None when node or the npm package is absent."""
    node = shutil.which("node")
    bases = [os.environ.get("GLTF_VALIDATOR_DIR"), str(ROOT.parent / "node-tools")]
    modules = next((Path(b) / "node_modules" for b in bases if b and (Path(b) / "node_modules" / "gltf-validator").is_dir()), None)
    if node is None or modules is None:
        if required("gltf-validator"):
            missing("gltf-validator", "node or the npm package gltf-validator not found (set GLTF_VALIDATOR_DIR)")
        return None
    script = tmp / "validate.js"
    script.write_text(KHRONOS)
    out = subprocess.run([node, str(script), str(path)], capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, NODE_PATH=str(modules)), check=True)
    return json.loads(out.stdout)


def test_the_face_is_the_head_although_the_eyes_have_as_many_targets():
    rig = read_rig(AVATAR)
    assert rig.meta["mesh"] == "Head" and rig.n_vertices == make_sample_rig().n_vertices
    assert rig.landmarks == {} and rig.regions == {}
    eyes, teeth = read_rig(AVATAR, mesh="Eyes"), read_rig(AVATAR, mesh="#2")
    assert eyes.n_shapes == rig.n_shapes and teeth.shape_names[-1] == AVATAR_VISEME
    np.testing.assert_allclose(rig.neutral, make_sample_rig().neutral, atol=1e-7)  # skinned: the bind pose


def test_a_tie_in_moving_surface_never_goes_to_an_eye(tmp_path):
    def tie(doc: dict) -> None:  # mesh 0 is now called Eyes, mesh 1 "Face" has the very same geometry
        doc["meshes"][1]["primitives"] = json.loads(json.dumps(doc["meshes"][0]["primitives"]))
        doc["meshes"][1]["extras"] = doc["meshes"][0]["extras"]
        doc["meshes"][0]["name"], doc["meshes"][1]["name"] = "Eyes", "Face"

    path = patch_glb(AVATAR, tie, tmp_path / "tie.glb")
    assert read_rig(path).meta["mesh"] == "Face"


def test_a_skinned_mesh_ignores_its_nodes_transform_as_players_do(tmp_path):
    def move(doc: dict) -> None:
        head = next(n for n in doc["nodes"] if n.get("mesh") == 0)
        head["translation"] = [0.0, 1.0, 0.0]

    path = patch_glb(AVATAR, move, tmp_path / "moved.glb")
    np.testing.assert_array_equal(read_rig(path).neutral, read_rig(AVATAR).neutral)


def test_the_bundled_avatar_is_the_one_the_code_writes(tmp_path):
    assert write_sample_avatar(tmp_path / "a.glb").read_bytes() == AVATAR.read_bytes()


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> dict[str, Path]:
    """The tutorial's path on the avatar, no --mesh anywhere: ROM, layout, model, capture, solve, predict."""
    d = tmp_path_factory.mktemp("avatar")
    f = {k: d / v for k, v in dict(rom="rom.json", layout="layout.json", model="model.npz", take="take.json",
                                   c3d="take.c3d", still="still.c3d", truth="truth.json", solved="solved.glb",
                                   predicted="predicted.glb", csv="solved.csv", converted="converted.glb").items()}
    run("curves", "rom", AVATAR, "-o", f["rom"], "--seconds", 40)
    out = run("layout", "greedy", AVATAR, "--rom", f["rom"], "-k", 24, "-o", f["layout"],
              "--stabilisation", "forehead", "--stabilisation", "temple_R", "--stabilisation", "temple_L")
    assert "24 markers (3 stabilisation)" in out
    run("train", AVATAR, f["layout"], "--rom", f["rom"], "-o", f["model"])
    run("curves", "take", AVATAR, "-o", f["take"], "--seconds", 10, "--seed", 3)
    run("capture", "simulate", AVATAR, f["layout"], f["take"], "-o", f["c3d"], "--jitter-mm", 0.1,
        "--head-deg", 5, "--head-mm", 5, "--truth", f["truth"])
    run("capture", "simulate", AVATAR, f["layout"], f["take"], "-o", f["still"], "--jitter-mm", 0.1)
    run("solve", f["c3d"], "--model", f["model"], "-o", f["solved"])
    run("predict", f["still"], "--model", f["model"], "-o", f["predicted"])
    run("curves", "convert", f["solved"], f["csv"])
    run("curves", "convert", f["take"], f["converted"], "--rig", AVATAR)
    return f


def test_solve_on_the_landmark_free_avatar_is_as_good_as_predict(session, tmp_path):
    rms = {}
    for kind in ("solved", "predicted"):
        out = run("evaluate", AVATAR, "--truth", session["truth"], "--estimate", session[kind], "-o", tmp_path / kind)
        rms[kind] = float(out.split("per-vertex RMS ")[1].split(" mm")[0])
    # issue 14 asks for 1.3x: the head poses smoothed over time (GCV) take 1.41x to 1.26x (predict knows the pose)
    assert rms["solved"] <= 1.3 * rms["predicted"], rms


@pytest.mark.parametrize("kind", ["solved", "predicted", "converted"])
def test_the_avatar_comes_back_whole_and_animated(session, kind, tmp_path):
    path = session[kind]
    source, _ = read_glb(AVATAR)
    doc, _ = read_glb(path)
    for key in ("nodes", "meshes", "skins", "materials", "textures", "images", "samplers", "scenes"):
        assert len(doc[key]) == len(source[key]), key
    assert [m["name"] for m in doc["meshes"]] == ["Head", "Eyes", "Teeth"]
    anim = doc["animations"][0]
    driven = {doc["nodes"][c["target"]["node"]]["mesh"] for c in anim["channels"] if c["target"]["path"] == "weights"}
    assert driven == {0, 1, 2}
    assert validate(path) == []
    curves = read_curves(path)
    assert curves.shape_names == read_rig(AVATAR).shape_names and curves.meta["mesh"] == "Head"
    if kind == "solved":
        assert any(c["target"]["path"] == "rotation" for c in anim["channels"]) and anim["extras"]["head_joint"] == "Head"
    verdict = _khronos(path, tmp_path)
    if verdict is not None:
        assert (verdict["errors"], verdict["warnings"]) == (0, 0), verdict["messages"]


def test_the_teeth_follow_the_jaw_and_their_viseme_stays_at_zero(session):
    doc, blob = read_glb(session["solved"])
    anim = doc["animations"][0]
    teeth_node = next(i for i, n in enumerate(doc["nodes"]) if n.get("mesh") == 2)
    channel = next(c for c in anim["channels"] if c["target"]["node"] == teeth_node)
    acc = doc["accessors"][anim["samplers"][channel["sampler"]]["output"]]
    view = doc["bufferViews"][acc["bufferView"]]
    W = np.frombuffer(blob, "<f4", acc["count"], view["byteOffset"]).reshape(-1, len(doc["meshes"][2]["extras"]["targetNames"]))
    names = doc["meshes"][2]["extras"]["targetNames"]
    face = read_curves(session["solved"])
    assert np.all(W[:, names.index(AVATAR_VISEME)] == 0)
    np.testing.assert_allclose(W[:, names.index("jawOpen")], face.weights[:, face.shape_names.index("jawOpen")], atol=1e-6)


def test_the_head_joint_turns_with_the_solved_head(session):
    doc, blob = read_glb(session["solved"])
    anim = doc["animations"][0]
    channel = next(c for c in anim["channels"] if c["target"]["path"] == "rotation")
    assert doc["nodes"][channel["target"]["node"]]["name"] == "Head"
    acc = doc["accessors"][anim["samplers"][channel["sampler"]]["output"]]
    q = np.frombuffer(blob, "<f4", 4 * acc["count"], doc["bufferViews"][acc["bufferView"]]["byteOffset"]).reshape(-1, 4)
    angles = read_curves(session["solved"]).channels  # the solve's head angles, as the file keeps them
    want = Rotation.from_euler("YXZ", np.stack([angles[k] for k in ("HeadYaw", "HeadPitch", "HeadRoll")], 1))
    got = Rotation.from_quat(q.astype(np.float64))
    assert np.degrees((got.inv() * want).magnitude()).max() < 0.01
    turn = np.degrees(got.magnitude())
    assert 1.0 < turn.max() < 15.0  # the simulated head turned up to 5 degrees per axis


def test_kmeans_and_empirical_layouts_work_on_the_avatar_as_it_is(session, tmp_path):
    out = run("layout", "kmeans", AVATAR, "--rom", session["rom"], "-k", 20, "-o", tmp_path / "km.json")
    assert "20 markers" in out
    out = run("layout", "empirical", AVATAR, "facerobot35-like", "-o", tmp_path / "fr.json")
    assert "35 markers (3 stabilisation)" in out


def test_a_model_trained_on_another_mesh_is_solved_on_it(session, tmp_path):
    model = tmp_path / "teeth-model.npz"
    layout = tmp_path / "teeth.json"
    from mocaptools.layout import vertex_markers

    teeth = read_rig(AVATAR, mesh="Teeth")
    vertex_markers(teeth, np.arange(8, 16)).save(layout)
    run("train", AVATAR, layout, "--rom", session["rom"], "-o", model, "--mesh", "Teeth", "--solver", "lsq")
    run("capture", "simulate", AVATAR, layout, session["take"], "-o", tmp_path / "t.c3d", "--mesh", "Teeth")
    out = run("solve", tmp_path / "t.c3d", "--model", model, "-o", tmp_path / "t.json")  # the model names the mesh
    assert "25 shapes" in out
    run("predict", tmp_path / "t.c3d", "--model", model, "-o", tmp_path / "t.glb")
    assert read_curves(tmp_path / "t.glb").meta["mesh"] == "Teeth"
