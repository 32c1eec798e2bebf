"""The example plugin's layout: farthest-point sampling that follows the mocaptools layout contract."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import pdist
from sklearn.base import clone

from mocaptools.errors import LayoutError
from mocaptools.layout import Layout
from mocaptools.sample import make_sample_rig
from mocaptools_fps import FPSLayout


@pytest.fixture(scope="module")
def rig():
    return make_sample_rig(n_vertices_hint=1200)


def test_contract(rig, tmp_path):
    est = FPSLayout(12)
    assert clone(est).get_params() == est.get_params()
    assert est.fit(rig) is est
    lay = est.layout_
    assert isinstance(lay, Layout) and len(lay) == 12 and lay.provenance["method"] == "fps"
    assert np.isin(est.marker_vertices_, est.candidates_).all()
    lay.save(tmp_path / "fps.json")
    assert Layout.load(tmp_path / "fps.json").labels == lay.labels


@pytest.mark.parametrize("metric", ["euclidean", "geodesic"])
def test_spreads_markers_wider_than_random_choices(rig, metric):
    est = FPSLayout(15, metric=metric, motion_power=0.0, min_spacing_mm=None).fit(rig)
    spread = pdist(rig.neutral[est.marker_vertices_]).min()
    rng = np.random.default_rng(0)
    for _ in range(30):
        pick = rng.choice(est.candidates_, size=15, replace=False)
        assert spread > pdist(rig.neutral[pick]).min()


def test_deterministic_and_motion_weighted(rig):
    a = FPSLayout(10).fit(rig).marker_vertices_
    assert np.array_equal(a, FPSLayout(10).fit(rig).marker_vertices_)
    still = FPSLayout(10, motion_power=0.0).fit(rig).marker_vertices_
    assert not np.array_equal(a, still)
    motion = np.linalg.norm(rig.deltas.astype(np.float64), axis=2).max(0)
    assert motion[a].mean() > motion[still].mean()


def test_refuses_what_cannot_be_done(rig):
    with pytest.raises(LayoutError, match="candidate vertices"):
        FPSLayout(100000).fit(rig)
    with pytest.raises(LayoutError, match="do not fit 80 mm apart"):
        FPSLayout(20, min_spacing_mm=80.0).fit(rig)
    with pytest.raises(LayoutError, match="'metric'"):
        FPSLayout(5, metric="manhattan").fit(rig)


def test_registered_in_mocaptools():
    from mocaptools import registry

    if "fps" not in registry.names("mocaptools.layouts"):
        pytest.skip("mocaptools-fps is importable but not installed (pip install -e plugins/mocaptools-fps)")
    assert registry.get("mocaptools.layouts", "fps") is FPSLayout
