"""Rig evaluation, surface points and subsets (paper eq. 1)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mocaptools.errors import MocapError
from mocaptools.rig import Rig


def tiny_rig(n_shapes: int = 3, seed: int = 0) -> Rig:
    rng = np.random.default_rng(seed)
    neutral = rng.normal(size=(6, 3))
    tris = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4], [3, 5, 4]])
    deltas = rng.normal(scale=0.01, size=(n_shapes, 6, 3))
    return Rig(neutral, tris, deltas, [f"s{i}" for i in range(n_shapes)], landmarks={"lm": [0, 5]}, regions={"face": [0, 1, 2, 3]})


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 50), st.just(3)), elements=st.floats(-2, 2)), st.integers(1, 7))
def test_evaluate_is_neutral_plus_weighted_deltas(W, chunk):
    rig = tiny_rig()
    by_hand = rig.neutral[None] + np.einsum("nl,lpx->npx", W, rig.deltas.astype(np.float64))
    got = rig.evaluate(W, dtype=np.float64, chunk=chunk)
    np.testing.assert_allclose(got, by_hand, atol=1e-12)
    got32 = rig.evaluate(W, chunk=chunk)
    assert got32.dtype == np.float32
    np.testing.assert_allclose(got32, by_hand, atol=1e-5)


def test_displacements_avoid_neutral_cancellation():
    rig = tiny_rig()
    rig.neutral += 1000.0  # far from the origin: float32 meshes lose the deltas' low bits
    W = np.full((2, 3), 1e-4)
    d = rig.displacements(W, dtype=np.float64)
    np.testing.assert_allclose(d, np.einsum("nl,lpx->npx", W, rig.deltas.astype(np.float64)), rtol=1e-12)


def test_at_points_matches_barycentric_mix_of_evaluated_vertices():
    rig = tiny_rig()
    tri = np.array([0, 3, 2])
    bary = np.array([[0.2, 0.3, 0.5], [1.0, 0.0, 0.0], [0.1, 0.1, 0.8]])
    x0, D = rig.at_points(tri, bary)
    W = np.random.default_rng(1).uniform(size=(4, 3))
    meshes = rig.evaluate(W, dtype=np.float64)
    want = np.einsum("kc,nkcx->nkx", bary, meshes[:, rig.triangles[tri]])
    got = x0 + np.einsum("nl,lkx->nkx", W, D)
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_moving_vertices_and_subset():
    rig = tiny_rig()
    rig.deltas[:, 5] = 0.0
    rig.__post_init__()
    assert 5 not in rig.moving_vertices(1e-6)
    sub = rig.subset_vertices([0, 1, 2, 3])
    assert sub.n_vertices == 4 and sub.n_triangles == 2
    assert "lm" not in sub.landmarks and sub.regions["face"].tolist() == [0, 1, 2, 3]
    np.testing.assert_array_equal(sub.deltas, rig.deltas[:, :4])


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(deltas=np.zeros((3, 5, 3))), "deltas must be"),
        (dict(shape_names=["a", "b"]), "shape names for 3 shapes"),
        (dict(shape_names=["a", "a", "b"]), "duplicate"),
        (dict(triangles=np.array([[0, 1, 9]])), "outside"),
        (dict(landmarks={"x": [99]}), "landmark set 'x'"),
    ],
)
def test_bad_rigs_are_refused(change, message):
    r = tiny_rig()
    fields = dict(neutral=r.neutral, triangles=r.triangles, deltas=r.deltas, shape_names=r.shape_names) | change
    with pytest.raises(MocapError, match=message):
        Rig(**fields)


def test_weights_of_wrong_width_are_refused():
    with pytest.raises(MocapError, match=r"\(n_frames, 3\)"):
        tiny_rig().evaluate(np.zeros((2, 4)))


@pytest.mark.shared
def test_ict_rig_matches_hand_sum_at_a_real_live_link_frame(ict_rig, shared_data):
    from mocaptools.io import read_curves

    take = read_curves(shared_data / "curves" / "livelinkface_performance.csv").conform(ict_rig.shape_names)
    w = take.weights[1000]
    assert w.max() > 0.2, "pick a frame with a real expression"
    by_hand = ict_rig.neutral.copy()
    for l, name in enumerate(ict_rig.shape_names):
        by_hand += w[l] * ict_rig.deltas[l].astype(np.float64)
    np.testing.assert_allclose(ict_rig.evaluate(w, dtype=np.float64)[0], by_hand, atol=1e-12)
    np.testing.assert_allclose(ict_rig.evaluate(w)[0], by_hand, atol=2e-6)  # float32: < 0.002 mm
