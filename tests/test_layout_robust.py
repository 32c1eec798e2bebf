"""RobustLayout: least expected vertex error under jitter + misplacement, checked against the simulation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import pdist
from sklearn.base import clone

from mocaptools import registry, synth
from mocaptools.simulate.noise import Context, Misplacement
from mocaptools.errors import LayoutError
from mocaptools.layout.constraints import zone_vertices
from mocaptools.layout.greedy import GreedyLayout
from mocaptools.layout.kmeans import KMeansLayout
from mocaptools.layout.robust import RobustLayout, _ErrorModel, expected_error, point_gradients, skin_gradients
from mocaptools.rig import Rig
from mocaptools.sample import make_sample_rig


@pytest.fixture(scope="module")
def small():
    rig = make_sample_rig(n_vertices_hint=1200)
    return rig, synth.rom(rig.shape_names, seconds=20.0, fps=30.0, seed=0)


def test_registered_and_sklearn_style(small):
    rig, rom = small
    assert registry.get("mocaptools.layouts", "robust") is RobustLayout
    est = RobustLayout(12, jitter_mm=0.3, misplacement_mm=1.5)
    assert clone(est).get_params() == est.get_params()
    assert est.fit(rig, rom) is est
    assert len(est.layout_) == 12 and est.marker_vertices_.size == 12
    assert est.layout_.provenance["method"] == "robust" and est.layout_.provenance["misplacement_mm"] == 1.5
    assert np.isin(est.marker_vertices_, est.candidates_).all()


def test_constraints_hold(small):
    rig, rom = small
    est = RobustLayout(14, min_spacing_mm=12.0, symmetric=True, stabilisation=("forehead", "temple_R", "temple_L")).fit(rig, rom)
    lay = est.layout_
    assert len(lay) == 14 and int(lay.stabilisation.sum()) == 3
    assert pdist(lay.positions(rig)).min() >= 12.0e-3 - 1e-9
    for zone in ("eyelid_margin", "inner_lips", "nostrils", "hairline"):
        assert not np.isin(est.marker_vertices_, zone_vertices(rig, zone)).any()
    mirrored = [m for m in lay.markers if m.mirror]
    assert all(any(o.name == m.mirror for o in lay.markers) for m in mirrored) and mirrored


def test_expected_error_is_the_criterion_and_falls_with_each_marker(small):
    rig, rom = small
    est = RobustLayout(15).fit(rig, rom)
    assert expected_error(rig, est.layout_, rom) == pytest.approx(est.expected_rms_mm_, rel=1e-6)
    path = est.expected_rms_path_
    assert path.size == 15 and np.all(np.diff(path) <= 1e-9) and path[0] < est.prior_rms_mm_
    assert np.all(est.gains_ > 0)


def test_beats_kmeans_and_greedy_on_its_criterion(small):
    rig, rom = small
    for k in (10, 20):
        robust = expected_error(rig, RobustLayout(k).fit(rig, rom).layout_, rom)
        for other in (KMeansLayout(k).fit(rig, rom).layout_, GreedyLayout(k).fit(rig, rom).layout_):
            assert robust < expected_error(rig, other, rom)


def test_misplacement_changes_the_choice(small):
    rig, rom = small
    jitter_only = RobustLayout(12, jitter_mm=0.5, misplacement_mm=0.0).fit(rig, rom)
    glued = RobustLayout(12, jitter_mm=0.5, misplacement_mm=3.0).fit(rig, rom)
    assert set(jitter_only.marker_vertices_) != set(glued.marker_vertices_)
    # each is best under the noise it was made for
    kw0, kw3 = dict(jitter_mm=0.5, misplacement_mm=0.0), dict(jitter_mm=0.5, misplacement_mm=3.0)
    assert expected_error(rig, jitter_only.layout_, rom, **kw0) < expected_error(rig, glued.layout_, rom, **kw0)
    assert expected_error(rig, glued.layout_, rom, **kw3) < expected_error(rig, jitter_only.layout_, rom, **kw3)


def test_noise_model_matches_the_misplacement_simulation(small):
    """The Jacobian-weighted misplacement covariance vs Monte Carlo of simulate.noise.Misplacement."""
    rig, rom = small
    lay = KMeansLayout(8).fit(rig, rom).layout_
    W = rom.weights[::6]
    sigma = 0.5
    acc = np.zeros((len(lay), 3, 3))
    n = 0
    for seed in range(120):
        ctx = Context(30.0, lay.labels, rig, lay, W)
        d = Misplacement(sigma_mm=sigma, region_scale={}).apply(np.zeros((W.shape[0], len(lay), 3)),
                                                                 np.random.default_rng(seed), ctx) * 1e3
        acc += np.einsum("nki,nkj->kij", d, d)
        n += W.shape[0]
    empirical = np.trace(acc / n, axis1=1, axis2=2)
    em = _ErrorModel(rig, W, evaluate_region="face", prior_floor=1e-3)
    frames, grads = point_gradients(rig, lay.triangles, lay.barycentric)
    model = np.trace(em.noise(frames, grads, 0.0, np.full(len(lay), sigma**2)), axis1=1, axis2=2)
    assert 0.8 < model.sum() / empirical.sum() < 1.25
    assert np.all((model / empirical > 0.6) & (model / empirical < 1.6))


def _plane_rig(A: np.ndarray, b: np.ndarray) -> Rig:
    """A 7 × 7 planar grid (z = 0, 5 mm apart) whose deltas are linear in position: D_l(p) = A_l p + b_l."""
    xs, ys = np.meshgrid(np.arange(7) * 5e-3, np.arange(7) * 5e-3)
    V = np.c_[xs.ravel(), ys.ravel(), np.zeros(49)]
    tris = []
    for i in range(6):
        for j in range(6):
            a, c = i * 7 + j, (i + 1) * 7 + j
            tris += [(a, a + 1, c + 1), (a, c + 1, c)]
    deltas = (np.einsum("lij,pj->lpi", A, V) + b[:, None, :]).astype(np.float32)
    return Rig(V, np.array(tris), deltas, [f"s{l}" for l in range(A.shape[0])], {}, {}, "plane", {})


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-2.0, 2.0), min_size=18, max_size=18), st.lists(st.floats(-0.01, 0.01), min_size=6, max_size=6))
def test_skin_gradients_are_exact_for_linear_deltas(a, b):
    A = np.array(a).reshape(2, 3, 3)
    rig = _plane_rig(A, np.array(b).reshape(2, 3))
    verts = np.arange(rig.n_vertices)
    frames, G = skin_gradients(rig, verts)
    expected = np.einsum("lij,njb->nlib", A, frames)
    assert np.allclose(G, expected, atol=2e-3 * (1 + np.abs(A).max()))
    assert np.allclose(np.abs(frames[:, 2]), 0.0)  # the plane's tangent frame lies in it


def test_generic_layout_command(small, tmp_path):
    from click.testing import CliRunner

    from mocaptools import io
    from mocaptools.cli.layout_fit import layout
    from mocaptools.cli.main import MocapGroup
    from mocaptools.layout import Layout

    rig, rom = small
    io.write_rig(rig, tmp_path / "rig.glb")
    io.write_curves(rom, tmp_path / "rom.json")
    root = MocapGroup(commands={"layout": layout})
    args = ["layout", "robust", str(tmp_path / "rig.glb"), "--rom", str(tmp_path / "rom.json"), "-k", "9",
            "-p", "misplacement_mm=1.0", "-p", "exclude=[]", "-o", str(tmp_path / "r.json")]
    res = CliRunner().invoke(root, args)
    assert res.exit_code == 0, res.output
    lay = Layout.load(tmp_path / "r.json")
    assert len(lay) == 9 and lay.provenance["params"]["misplacement_mm"] == 1.0 and lay.provenance["params"]["exclude"] == []
    res = CliRunner().invoke(root, args[:2] + [str(tmp_path / "rig.glb"), "-k", "9", "-o", str(tmp_path / "s.json")])
    assert res.exit_code == 1 and "needs ROM curves" in res.output and not (tmp_path / "s.json").exists()


def test_from_noise_reads_the_simulation_models():
    est = RobustLayout.from_noise([{"name": "jitter", "sigma_mm": 0.3}, {"name": "misplacement", "sigma_mm": 2.5,
                                    "region_scale": {"cheeks": 2.0}}, {"name": "gaps"}], 9)
    assert (est.n_markers, est.jitter_mm, est.misplacement_mm) == (9, 0.3, 2.5)
    assert est.region_scale == {"cheeks": 2.0}


def test_bad_parameters(small):
    rig, rom = small
    with pytest.raises(LayoutError, match="no noise at all"):
        RobustLayout(5, jitter_mm=0.0, misplacement_mm=0.0).fit(rig, rom)
    with pytest.raises(LayoutError, match="'jitter_mm'"):
        RobustLayout(5, jitter_mm=-1.0).fit(rig, rom)
    with pytest.raises(LayoutError, match="needs ROM curves"):
        RobustLayout(5).fit(rig)
    with pytest.raises(LayoutError, match="candidate vertices"):
        RobustLayout(5000).fit(rig, rom)
    assert len(RobustLayout(6, prior="identity").fit(rig).layout_) == 6


@pytest.mark.shared
def test_on_an_ict_actor(shared_data):
    from mocaptools import io

    rig = io.read_rig(shared_data / "ict-facekit" / "actor_A.glb")
    rom = synth.rom(rig.shape_names, seconds=100.0, fps=30.0, seed=0)
    est = RobustLayout(30).fit(rig, rom)
    assert len(est.layout_) == 30 and pdist(est.layout_.positions(rig)).min() >= 10e-3 - 1e-9
    assert est.expected_rms_mm_ < expected_error(rig, GreedyLayout(30).fit(rig, rom).layout_, rom)
    assert est.expected_rms_mm_ < expected_error(rig, KMeansLayout(30).fit(rig, rom).layout_, rom)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["isotropic", "bayes"]), st.sampled_from([1, 2]))
def test_rank_update_gains_equal_the_brute_force_change(seed, estimator, markers):
    """The closed-form gain of adding a marker (or a mirror pair) equals the change of the recomputed error."""
    rig = make_sample_rig(n_vertices_hint=800)
    rng = np.random.default_rng(seed)
    W = rng.uniform(0, 1, (200, rig.n_shapes)) ** 3
    em = _ErrorModel(rig, W, evaluate_region="face", prior_floor=1e-3, estimator=estimator)
    em.s2 = float(rng.uniform(0.1, 2.0))
    L = rig.n_shapes
    em.observe(rng.normal(size=(2, 3, L)), np.stack([np.eye(3) * 0.3] * 2))  # markers already placed
    U = rng.normal(size=(markers, 3, L))
    R = rng.normal(size=(markers, 3, 3))
    N = R @ R.transpose(0, 2, 1) + 0.1 * np.eye(3)
    block = np.zeros((1, 3 * markers, 3 * markers))
    for i in range(markers):
        block[0, 3 * i:3 * i + 3, 3 * i:3 * i + 3] = N[i]
    gain = em._block_gains(U.reshape(1, 3 * markers, L), block)[0]
    before = em.mse
    em.observe(U, N)
    assert gain == pytest.approx(before - em.mse, rel=1e-6, abs=1e-9)
    if estimator == "bayes":  # more data never hurts the estimator that knows the noise (the other can lose)
        assert gain > 0
