"""The one selection loop (layout/base.py) every error-driven method and the FPS plugin parameterise."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from mocaptools.errors import LayoutError
from mocaptools.layout.base import per_marker, select
from mocaptools.layout.constraints import Picker
from mocaptools.markers import jitter

from test_layout_kmeans import tiny_rig


class Fixed:
    """Scores given once per candidate; a pick changes nothing."""

    def __init__(self, scores):
        self.scores = np.asarray(scores, dtype=float)
        self.taken = []

    def score(self, idx, partner):
        return self.scores[idx]

    def update(self, units):
        self.taken.append(units)


def test_select_takes_the_best_feasible_candidate_under_the_spacing():
    rig = tiny_rig(0)
    cand = np.arange(rig.n_vertices)
    scores = np.random.default_rng(0).random(cand.size)
    seen = []
    picks, best = select(Picker(rig, cand, 15.0), 6, Fixed(scores), method="toy",
                         progress=lambda m, done, total: seen.append((m, done, total)))
    chosen = [p[0] for p in picks]
    assert chosen[0] == int(np.argmax(scores)) and best == sorted(best, reverse=True)
    assert pdist(rig.neutral[chosen]).min() >= 15e-3 - 1e-12
    assert seen[0] == ("toy", 0, 6) and seen[-1] == ("toy", 6, 6)


def test_select_first_on_ties_and_restarts_when_the_criterion_says_so():
    rig = tiny_rig(1)
    cand = np.arange(rig.n_vertices)

    class Restart(Fixed):
        rounds = 0

        def score(self, idx, partner):
            self.rounds += 1
            return None if self.rounds == 2 else np.ones(idx.size)

    crit = Restart(np.ones(cand.size))
    picks, _ = select(Picker(rig, cand, None), 3, crit, method="toy")
    assert [p[0] for p in picks] == [0, 1, 2] and crit.rounds == 4


def test_select_says_which_constraint_bites():
    rig = tiny_rig(0)
    with pytest.raises(LayoutError, match="only .* of 500 markers fit at least 15 mm apart"):
        select(Picker(rig, np.arange(rig.n_vertices), 15.0), 500, Fixed(np.ones(rig.n_vertices)), method="toy")


def test_per_marker_halves_a_pair():
    np.testing.assert_array_equal(per_marker(np.array([4.0, 4.0]), np.array([0, 1]), np.array([0, 5])), [4.0, 2.0])


@pytest.mark.parametrize("module", ["mocaptools.layout.greedy", "mocaptools.layout.robust", "mocaptools_fps.layout"])
def test_the_methods_use_the_one_loop(module):
    import importlib.util

    if module.startswith("mocaptools_fps") and importlib.util.find_spec("mocaptools_fps") is None:
        from optional import missing

        missing("fps-plugin", "example plugin not installed: pip install -e plugins/mocaptools-fps")
    src = inspect.getsource(importlib.import_module(module))
    assert "select(" in src and "while placed <" not in src and "feasible(" not in src


def test_virtual_marker_jitter_is_written_once():
    from mocaptools.simulate.noise import Context, Jitter

    P = np.zeros((50, 4, 3))
    a = Jitter(0.3).apply(P, np.random.default_rng(7), Context(rate=60.0, labels=list("abcd")))
    np.testing.assert_array_equal(a, jitter(P, 0.3, np.random.default_rng(7)))
    assert np.std(a) == pytest.approx(0.3e-3, rel=0.1)
